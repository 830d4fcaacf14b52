"""The training-only paint-vs-real probe (mirage_gsd/gsd/paint_head.py): off by default, labels
paint and real pixels only, keeps the student's features (not the LoRA teacher's), reaches the LoRA
weights, and stays out of the student."""

import pytest
import torch

from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.gsd.paint_head import PaintProbe

H, W = 42, 56


def _paired_batch():
    roi = torch.zeros(2, 1, H, W)
    roi[0, :, 10:30, 15:40] = 1  # the painting's ROI
    objects = torch.zeros(2, 1, H, W)
    objects[1, :, 12:28, 18:36] = 1  # its twin's real object
    return {"full": torch.rand(2, 3, H, W), "crop": torch.rand(2, 3, H, W), "full_roi": roi, "crop_roi": roi,
            "full_instances": roi.clone(), "crop_instances": roi.clone(), "is_negative": torch.tensor([False, True]),
            "full_objects": objects, "crop_objects": objects.clone()}


def test_off_by_default_and_the_paper_step_is_unchanged():
    torch.manual_seed(0)
    paper = GSDModule(lora={"r": 2, "alpha": 4})
    assert paper.paint_probe is None
    assert not any("paint_probe" in n for n, _ in paper.named_parameters())
    batch = _paired_batch()
    torch.manual_seed(1)
    expected = paper.training_step(batch, 0)
    torch.manual_seed(0)
    zero = GSDModule(lora={"r": 2, "alpha": 4}, paint_probe=0.0)
    torch.manual_seed(1)
    torch.testing.assert_close(zero.training_step(batch, 0), expected, rtol=0, atol=0)


def test_balanced_loss_labels_paint_and_real_pixels_only():
    features = torch.zeros(1, 1, 4, 4)
    probe = PaintProbe(torch.nn.Identity(), 1)
    roi, objects = torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 4)
    roi[..., :2, :] = 1
    objects[..., 3:, :] = 1
    with torch.no_grad():
        probe.classifier.weight.zero_()
        probe.classifier.bias.fill_(0.0)
    chance = probe.loss(features, roi, objects, torch.tensor([False])).item()
    assert chance == pytest.approx(torch.log(torch.tensor(2.0)).item(), rel=1e-6)  # both classes at p = 0.5
    # a feature that is 1 on paint and -1 on real pixels, and 0 where nothing is labelled
    features = torch.zeros(1, 1, 4, 4)
    features[..., :2, :], features[..., 3:, :] = 1.0, -1.0
    with torch.no_grad():
        probe.classifier.weight.fill_(20.0)
    assert probe.loss(features, roi, objects, torch.tensor([False])).item() < 1e-6
    assert probe.loss(-features, roi, objects, torch.tensor([False])).item() > 10  # inverted: wrong on both
    # a negative image has no paint: its ROI-shaped mask is not labelled paint
    only_real = probe.loss(features, roi, objects, torch.tensor([True])).item()
    assert only_real < 1e-6
    assert probe.loss(-features, roi, objects, torch.tensor([True])).item() > 5


def test_the_probe_sees_the_students_features_and_its_gradient_reaches_the_lora():
    torch.manual_seed(0)
    module = GSDModule(lora={"r": 2, "alpha": 4}, paint_probe=1.0)
    seen = []
    tap = module.paint_probe._tap
    tap.remove()  # re-hook to count the captures
    conv, _ = module.student.probe_features()
    conv.register_forward_hook(lambda m, i, o: seen.append(tap._capturing))
    tap._handle = conv.register_forward_hook(tap._hook)
    logged = {}
    module.log = lambda name, value, **kw: logged.__setitem__(name, value)
    batch = _paired_batch()
    loss = module.training_step(batch, 0)
    # per view: one teacher pass (not captured) then one student pass (captured under the view's name)
    assert seen == [None, "crop", None, "full"]
    assert {"train/crop/paint_probe", "train/full/paint_probe"} <= set(logged)
    probe_terms = logged["train/crop/paint_probe"] + logged["train/full/paint_probe"]
    assert probe_terms > 0
    loss.backward()
    lora = [p for n, p in module.student.named_parameters() if "lora_" in n]
    assert module.paint_probe.classifier.weight.grad.abs().sum() > 0
    # the probe term alone moves the LoRA weights (through the student's features)
    module.zero_grad()
    module._with_probe({"loss": torch.zeros(())}, _capture(module, batch), "crop")["loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in lora)
    # and it is not part of the student (exports and inference)
    assert not any("classifier" in n for n, _ in module.student.named_parameters())


def _capture(module, batch):
    module._branch_inputs(batch, "crop")
    return batch


def test_the_probe_needs_paired_object_masks():
    module = GSDModule(lora={"r": 2, "alpha": 4}, paint_probe=1.0)
    batch = _paired_batch()
    del batch["full_objects"], batch["crop_objects"]
    with pytest.raises(ValueError, match="paired_twins"):
        module.training_step(batch, 0)


def test_sequential_views_take_the_joint_gradient_with_the_probe_on():
    from types import SimpleNamespace

    grads = {}
    for view_backward in ("joint", "sequential"):
        torch.manual_seed(0)
        module = GSDModule(lora={"r": 2, "alpha": 4, "dropout": 0.0}, paint_probe=1.0, view_backward=view_backward)
        module.train()
        strategy = SimpleNamespace(backward=lambda loss, optimizer: loss.backward())
        module._trainer = SimpleNamespace(accumulate_grad_batches=1, optimizers=[], strategy=strategy, log_every_n_steps=1)
        logged = {}
        module.log = lambda name, value, logged=logged, **kw: logged.__setitem__(name, value)
        torch.manual_seed(1)
        module.training_step(_paired_batch(), 0).backward()  # what Lightning backpropagates (the full view's part)
        assert {"train/crop/paint_probe", "train/full/paint_probe"} <= set(logged)
        grads[view_backward] = {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
    assert grads["joint"].keys() == grads["sequential"].keys()
    assert any("classifier" in n for n in grads["joint"])
    for name, grad in grads["joint"].items():
        torch.testing.assert_close(grads["sequential"][name], grad, rtol=1e-4, atol=1e-7, msg=name)
