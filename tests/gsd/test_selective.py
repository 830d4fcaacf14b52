"""Selective GSD: the paired difference term, the feature-gap hinge, the val/selective monitor.

Each option is off by default and reaches the loss only when on; the difference term vanishes when the
student's twin-minus-painting difference is the target and pushes the two images apart; the hinge is
zero above its share; the selectivity score picks the selective checkpoint, where the DCS-like score
picks the one that flattens everything."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.gsd.losses import GSDLoss, GSDWeights
from mirage_gsd.gsd.selective import feature_gap_hinge, feature_gap_rows, feature_gap_stats
from mirage_gsd.metrics.selectivity import SelectivityScore

H, W = 32, 40


def _pair():
    """A painting (row 0) and its twin (row 1): ROI on the painting only, the teacher sees a bump on both."""
    gx, gy = G.pixel_coords(H, W, dtype=torch.float64)
    plane = (0.8 * gx - 0.5 * gy + 2.0).view(1, 1, H, W)
    roi = torch.zeros(2, 1, H, W, dtype=torch.float64)
    roi[0, :, 10:22, 12:28] = 1.0
    bump = torch.zeros(1, 1, H, W, dtype=torch.float64)
    bump[..., 12:20, 15:25] = 1.0
    bump = torch.nn.functional.avg_pool2d(bump, 3, 1, 1)
    torch.manual_seed(0)
    noise = 0.01 * torch.randn(2, 1, H, W, dtype=torch.float64)
    teacher = torch.cat([plane + 0.9 * bump, plane + 1.0 * bump]) + noise
    return teacher, roi, torch.tensor([False, True]), torch.tensor([[0, 1]])


def _context(loss, student, teacher, roi, negative):
    context = {}
    torch.manual_seed(3)  # the plane hypotheses' random halves
    loss.branch(student, teacher, roi, roi.clone(), negative, None, None, context)
    return context


def _target_student(loss, teacher, roi, negative, level):
    """A student whose twin-minus-painting difference is the target: any painting, the twin = painting + D*."""
    torch.manual_seed(1)
    paint = teacher[:1] + 0.3 * torch.randn(1, 1, H, W, dtype=torch.float64)  # any painting prediction
    context = _context(loss, torch.cat([paint, paint]), teacher, roi, negative)
    sigma, mu = context["sigma"][0], context["mu"][0]
    on_roi = context["plane_mask"][:1] > 0
    painting_target = torch.where(on_roi, context["plane"][:1], (teacher[:1] - mu) / sigma)  # plane in, teacher out
    z_target = (teacher[1:] - mu) / sigma - painting_target  # D* in z
    twin = paint + sigma * z_target
    return torch.cat([paint, twin]) + level


@pytest.mark.parametrize("level", [0.0, 1.7])
def test_difference_term_is_zero_when_the_students_difference_is_the_target(level):
    teacher, roi, negative, pairs = _pair()
    loss = GSDLoss(GSDWeights(difference=1.0)).double()
    student = _target_student(loss, teacher, roi, negative, level)
    term = loss.pair_difference(_context(loss, student, teacher, roi, negative), pairs)
    assert term.shape == (1,)
    assert term.item() < 1e-9
    # a student that flattens both alike (the twin = the painting) misses the twin's relief
    flat_both = torch.cat([student[:1], student[:1]])
    assert loss.pair_difference(_context(loss, flat_both, teacher, roi, negative), pairs).item() > 0.1


def test_difference_gradient_on_the_two_images_of_a_pair_is_opposite():
    teacher, roi, negative, pairs = _pair()
    loss = GSDLoss(GSDWeights(difference=1.0)).double()
    paint = teacher[:1].clone().requires_grad_(True)
    twin = (teacher[:1] + 0.05).requires_grad_(True)  # flattened like the painting: far from the target
    context = _context(loss, torch.cat([paint, twin]), teacher, roi, negative)
    loss.pair_difference(context, pairs).sum().backward()
    on_roi = roi[0:1].bool()
    assert paint.grad[on_roi].abs().sum() > 0
    torch.testing.assert_close(paint.grad, -twin.grad, rtol=0, atol=1e-12)  # equal and opposite, pixel by pixel
    assert (paint.grad[~G.binary_dilate(on_roi, 5)] == 0).all()  # it lives on the ROI (and L's reach)


def _views(student, teacher, roi):
    return {"student": student, "teacher": teacher, "roi": roi, "instances": roi.clone()}


def test_difference_reaches_the_loss_only_when_its_weight_is_on():
    teacher, roi, negative, pairs = _pair()
    student = teacher + 0.2 * torch.randn_like(teacher)

    def run(weights, with_pairs):
        torch.manual_seed(2)  # the same gate for every loss
        loss = GSDLoss(weights).double()
        torch.manual_seed(3)
        view = _views(student, teacher, roi)
        return loss(view, dict(view), negative, pairs if with_pairs else None)

    assert GSDLoss().weights.difference == 0.0  # the paper's recipe
    paper = run(None, False)
    off = run(None, True)
    assert torch.equal(off["loss"], paper["loss"])
    assert "crop/difference" not in off
    on = run(GSDWeights(difference=2.0), True)
    added = 2.0 * (on["crop/difference"] + on["full/difference"]) / 2  # joins the painting's row of a batch of 2
    torch.testing.assert_close(on["loss"] - paper["loss"], added, rtol=1e-9, atol=1e-12)
    assert on["crop/difference"] > 0


def test_feature_gap_hinge_is_zero_above_its_share_and_positive_below():
    teacher = torch.tensor([1.0, 2.0, 1.0])
    valid = torch.tensor([True, True, True])
    assert feature_gap_hinge(torch.tensor([0.6, 1.0, 0.5]), teacher, valid, 0.5).item() == 0.0
    below = feature_gap_hinge(torch.tensor([0.2, 0.2, 0.5]), teacher, valid, 0.5)
    assert below.item() == pytest.approx((0.3 + 0.4 + 0.0) / 3)
    assert feature_gap_hinge(torch.tensor([0.0]), torch.tensor([1.0]), torch.tensor([False])).item() == 0.0  # no ROI
    student = torch.tensor([0.2], requires_grad=True)
    feature_gap_hinge(student, torch.tensor([1.0]), torch.tensor([True])).backward()
    assert student.grad.item() < 0  # descent widens the student's gap


def test_feature_gap_stats_measure_the_roi_only():
    twin = torch.ones(1, 4, 8, 8)
    paint = twin.clone()
    paint[..., 2:6, 2:6] += 0.5  # differs inside the ROI only: 4 channels x 0.5 -> distance 1, twin norm 2
    paint[..., 0, :] += 10.0  # and far off it, which must not count
    roi = torch.zeros(1, 1, 16, 16)
    roi[..., 4:12, 4:12] = 1
    stats = feature_gap_stats(paint, twin, roi)
    assert stats["valid"].item()
    assert stats["gap"].item() == pytest.approx(1.0, rel=1e-5)
    assert stats["relative"].item() == pytest.approx(0.5, rel=1e-5)



class _OneByOne(torch.nn.Module):
    """A depth network whose probe features are a 1x1 convolution of the image (known in closed form)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(2)
        self.features = torch.nn.Conv2d(3, 4, 1)
        self.head = torch.nn.Conv2d(4, 1, 1)

    def forward(self, images):
        return self.head(self.features(images))

    def probe_features(self):
        return self.features, 4


def test_feature_gap_rows_are_the_gap_of_each_networks_features_on_the_pairs():
    student = _OneByOne()
    # the teacher runs through the same hooked module (as the LoRA teacher is the student, adapters off)
    module = SimpleNamespace(student=student, teacher=lambda images: student(2.0 * images))
    torch.manual_seed(4)
    paint, twin = torch.rand(3, 3, 8, 10), torch.rand(3, 3, 8, 10)
    roi = torch.zeros(3, 1, 8, 10)
    roi[0, :, 2:6, 3:8] = 1.0
    roi[1, :, 1:4, 1:9] = 1.0  # pair 2 has no ROI: left out
    data = {"paint": paint, "twin": twin, "roi": roi}
    rows = feature_gap_rows(module, data, batch_size=2)  # two batches, the second of one pair

    weight = student.features.weight.detach().numpy()[:, :, 0, 0]
    bias = student.features.bias.detach().numpy()

    def features(images):  # (P, 3, H, W) -> (P, 4, H, W)
        return np.einsum("oc,pchw->pohw", weight, images.numpy()) + bias[None, :, None, None]

    for who, scale in (("student", 1.0), ("teacher", 2.0)):
        f_paint, f_twin = features(scale * paint), features(scale * twin)
        gaps, relatives = [], []
        for pair in (0, 1):
            inside = roi[pair, 0].numpy() > 0
            distance = np.linalg.norm(f_paint[pair] - f_twin[pair], axis=0)[inside].mean()
            gaps.append(distance)
            relatives.append(distance / np.linalg.norm(f_twin[pair], axis=0)[inside].mean())
        assert rows[who]["gap"] == pytest.approx(np.mean(gaps), rel=1e-5), who
        assert rows[who]["relative"] == pytest.approx(np.mean(relatives), rel=1e-5), who
    assert rows["kept"] == pytest.approx(rows["student"]["gap"] / rows["teacher"]["gap"], rel=1e-12)
    assert rows["kept"] < 0.9  # the student's features (of x, not 2x) differ less: a gap it did not keep
    # a network that names no probe features has no row
    assert feature_gap_rows(SimpleNamespace(student=torch.nn.Identity(), teacher=torch.nn.Identity()), data) is None

def _paired_module_batch():
    roi = torch.zeros(2, 1, 42, 56)
    roi[0, :, 10:30, 15:40] = 1
    torch.manual_seed(5)
    paint = torch.rand(1, 3, 42, 56)
    twin = paint.clone()
    twin[..., 10:30, 15:40] = torch.rand(1, 3, 20, 25)
    images = torch.cat([paint, twin])
    return {"full": images, "crop": images.clone(), "full_roi": roi, "crop_roi": roi, "full_instances": roi.clone(),
            "crop_instances": roi.clone(), "is_negative": torch.tensor([False, True]), "pairs": torch.tensor([[0, 1]]),
            "full_objects": torch.zeros_like(roi), "crop_objects": torch.zeros_like(roi)}


def _step(monkeypatch, batch, **options):
    from mirage_gsd.gsd.module import GSDModule

    torch.manual_seed(0)
    module = GSDModule(lora={"r": 2, "alpha": 4}, **options)
    logged = {}
    monkeypatch.setattr(module, "log", lambda name, value, **kw: logged.__setitem__(name, float(torch.as_tensor(value).detach())))
    torch.manual_seed(1)
    return module.training_step(batch, 0), logged


def test_feature_gap_reaches_the_loss_only_when_on_and_is_logged(monkeypatch):
    batch = _paired_module_batch()
    unpaired = {k: v for k, v in batch.items() if k != "pairs"}  # no taps at all: the paper's path
    before, _ = _step(monkeypatch, unpaired)
    off, logged = _step(monkeypatch, batch)
    assert torch.equal(off, before)  # bitwise: the hooks only read
    assert logged["train/crop/feature_gap_teacher"] > 0
    assert "train/crop/feature_gap_hinge" not in logged
    assert logged["train/crop/feature_gap_kept"] == pytest.approx(1.0)  # LoRA B starts at zero: the student is the teacher
    # asked to keep twice the teacher's gap, the untrained student falls short by 1.0 in each view
    on, logged = _step(monkeypatch, batch, feature_gap=1.0, feature_gap_share=2.0)
    assert logged["train/crop/feature_gap_hinge"] == pytest.approx(1.0, rel=1e-5)
    torch.testing.assert_close(on - off, torch.tensor(2.0), rtol=1e-5, atol=1e-5)


def test_feature_gap_gradient_reaches_the_lora(monkeypatch):
    from mirage_gsd.gsd.module import GSDModule

    torch.manual_seed(0)
    module = GSDModule(lora={"r": 2, "alpha": 4}, feature_gap=1.0, feature_gap_share=2.0,
                       loss=GSDLoss(GSDWeights(**dict.fromkeys(("curvature", "plane", "bg_depth", "bg_curvature", "seam", "edge", "guard", "gate", "anchor"), 0.0))))
    monkeypatch.setattr(module, "log", lambda *a, **k: None)
    module.training_step(_paired_module_batch(), 0).backward()
    grads = [p.grad for n, p in module.student.named_parameters() if "lora_A" in n or "lora_B" in n]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def _energies_of(candidate, teacher_paint, teacher_twin, roi, plane):
    """A student's (painting, twin) predictions: the teacher's relief over the plane scaled per image."""
    keep_paint, keep_twin = candidate
    return plane + keep_paint * (teacher_paint - plane), plane + keep_twin * (teacher_twin - plane)


def test_the_selectivity_monitor_picks_the_selective_checkpoint(tmp_path):
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import ModelCheckpoint

    from mirage_gsd.metrics.functional.selectivity import roi_energy

    gx, gy = G.pixel_coords(H, W, dtype=torch.float64)
    plane = (0.8 * gx - 0.5 * gy + 2.0).view(1, 1, H, W).expand(3, 1, H, W)
    roi = torch.zeros(3, 1, H, W, dtype=torch.float64)
    roi[..., 8:24, 10:30] = 1
    torch.manual_seed(0)
    bumps = torch.nn.functional.avg_pool2d(torch.rand(3, 1, H, W, dtype=torch.float64), 5, 1, 2) * roi
    teacher_paint, teacher_twin = plane + 2.0 * bumps, plane + 2.2 * bumps
    # epoch 0 flattens both (the lowest painting energy: DCS's choice), 1 is selective, 2 is the
    # teacher, 3 flattens the paint and inflates the twins
    candidates = [(0.05, 0.05), (0.2, 0.9), (1.0, 1.0), (0.1, 2.5)]

    class Candidates(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.weight = torch.nn.Parameter(torch.zeros(()))
            self.score = SelectivityScore()

        def training_step(self, batch, batch_idx):
            return self.weight.square() + batch.sum() * 0

        def validation_step(self, batch, batch_idx):
            paint, twin = _energies_of(candidates[self.current_epoch], teacher_paint, teacher_twin, roi, plane)
            self.score.update(paint, teacher_paint, twin, teacher_twin, roi)
            self.paint_energy = roi_energy(paint, roi).mean()

        def on_validation_epoch_end(self):
            scores = self.score.compute()
            self.log("val/selective", scores["selective"].float())
            self.log("val/paint_energy", self.paint_energy.float())
            self.score.reset()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.0)

    data = torch.utils.data.DataLoader(torch.zeros(1, 1))
    picks = {}
    for monitor in ("val/selective", "val/paint_energy"):
        checkpoint = ModelCheckpoint(dirpath=tmp_path / monitor.replace("/", "_"), monitor=monitor, mode="min",
                                     filename="{epoch}")
        trainer = pl.Trainer(max_epochs=len(candidates), callbacks=[checkpoint], logger=False, enable_progress_bar=False,
                             enable_model_summary=False, num_sanity_val_steps=0, accelerator="cpu")
        trainer.fit(Candidates(), data, data)
        picks[monitor] = checkpoint.best_model_path
    assert picks["val/selective"].endswith("epoch=1.ckpt")
    assert picks["val/paint_energy"].endswith("epoch=0.ckpt")


def test_selectivity_scores_of_the_reference_students():
    gx, gy = G.pixel_coords(H, W, dtype=torch.float64)
    plane = (0.8 * gx - 0.5 * gy + 2.0).view(1, 1, H, W)
    roi = torch.zeros(1, 1, H, W, dtype=torch.float64)
    roi[..., 8:24, 10:30] = 1
    torch.manual_seed(0)
    bump = torch.nn.functional.avg_pool2d(torch.rand(1, 1, H, W, dtype=torch.float64), 5, 1, 2) * roi
    teacher = plane + bump

    def score(keep_paint, keep_twin):
        metric = SelectivityScore()
        paint, twin = _energies_of((keep_paint, keep_twin), teacher, teacher, roi, plane)
        metric.update(paint, teacher, twin, teacher, roi)
        return metric.compute()

    assert score(1.0, 1.0)["selective"].item() == pytest.approx(1.0)  # the teacher
    assert score(0.0, 0.0)["selective"].item() == pytest.approx(1.0, abs=1e-4)  # flattens both alike
    ideal = score(0.0, 1.0)
    assert ideal["selective"].item() == pytest.approx(0.0, abs=1e-4)
    assert ideal["selectivity_pp"].item() == pytest.approx(100.0, abs=0.01)
