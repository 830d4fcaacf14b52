"""Gated inference (mirage_gsd/gsd/mask/gate.py): the teacher outside the mirage mask, the student
inside, one backbone; through the API, predict (the mask written and shaded) and the test loop."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import yaml

from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.mask.gate import GatedStudent
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet, save_mask
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.inference.api import load_model

from _paths import run_cli, save_trained_checkpoint


def _mask(bias: float | None = None, seed: int = 0) -> MaskUNet:
    torch.manual_seed(seed)
    network = MaskUNet(widths=(4, 8), input_size=(24, 32))
    if bias is not None:  # a constant answer: the head's weights off, its bias alone
        with torch.no_grad():
            network.head.weight.zero_()
            network.head.bias.fill_(bias)
    network.set_gate(GateSettings(0.3, 3, 1.0))
    return network.eval()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("gate")
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8))
    ckpt = save_trained_checkpoint(module, root / "adapter.ckpt")
    return root, ckpt, module.eval()


def test_a_gate_of_zero_is_the_teacher_and_of_one_the_student(trained):
    _, _, module = trained
    images = torch.rand(2, 3, 42, 56)
    with torch.no_grad():
        teacher, student = module.teacher(images), module.student(images)
        assert (teacher - student).abs().max() > 1e-3  # the adapters change the answer
        off = GatedStudent(module.student, module.teacher, _mask(bias=-30.0))(images)
        on = GatedStudent(module.student, module.teacher, _mask(bias=30.0))(images)
    torch.testing.assert_close(off, teacher)
    torch.testing.assert_close(on, student)


def test_a_partial_gate_blends_pixel_by_pixel_between_teacher_and_student(trained):
    _, _, module = trained
    images = torch.rand(1, 3, 42, 56)
    gated = GatedStudent(module.student, module.teacher, _mask(seed=3))
    with torch.no_grad():
        prediction, probability, used = gated.predict_with_mask(images)
        teacher, student = module.teacher(images), module.student(images)
        _, gate = gated.mask.gate_map(images, size=tuple(student.shape[-2:]))
    torch.testing.assert_close(prediction, teacher + gate * (student - teacher))
    torch.testing.assert_close(used, gate)
    assert probability.shape == student.shape
    assert 0 < gate.mean() < 1


def test_the_api_gates_a_checkpoint_and_returns_the_mask(trained, tmp_path):
    root, ckpt, module = trained
    folder = save_mask(_mask(seed=4), tmp_path / "mirage_mask")
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 255, (45, 60, 3), dtype=np.uint8)
    model = load_model(ckpt, mask=folder)
    depth, (mask, gate) = model.infer(photo, return_mask=True)
    assert depth.shape == mask.shape == gate.shape == (45, 60)
    assert 0 <= mask.min() <= mask.max() <= 1
    # the U-Net runs once: the depth and the mask come from the same pass
    calls = []
    hook = model.mask.register_forward_hook(lambda *_: calls.append(1))
    model.infer(photo, return_mask=True)
    hook.remove()
    assert len(calls) == 1
    plain = load_model(ckpt).infer(photo)
    teacher = load_model(ckpt, who="teacher").infer(photo)
    # a pixel the gate leaves shut is the teacher's, a fully open one the student's
    assert not np.allclose(depth, plain)
    assert not np.allclose(depth, teacher)
    lower, upper = np.minimum(plain, teacher) - 1e-5, np.maximum(plain, teacher) + 1e-5
    assert ((depth >= lower) & (depth <= upper)).mean() > 0.95  # a blend lies between its two ends (resize aside)
    with pytest.raises(ValueError, match="no mirage mask"):
        load_model(ckpt).infer(photo, return_mask=True)


def test_predict_writes_the_mask_and_shades_the_preview(trained, tmp_path):
    root, ckpt, _ = trained
    folder = save_mask(_mask(seed=5), tmp_path / "mirage_mask")
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(1)
    cv2.imwrite(str(photos / "street.png"), rng.integers(0, 255, (45, 60, 3), dtype=np.uint8))
    config = tmp_path / "predict.yaml"
    config.write_text(yaml.safe_dump({"model": {"backbone": "dpt_dinov2"},
                                      "trainer": {"accelerator": "cpu", "default_root_dir": str(tmp_path / "runs")}}))
    outputs = {}
    for name, extra in (("plain", []), ("gated", ["--model.mask", str(folder)])):
        out = tmp_path / name
        run_cli(["predict", "--config", str(config), "--ckpt_path", str(ckpt), "--data.predict_root", str(photos),
                 "--writer.out", str(out), *extra])
        outputs[name] = out
    gated = outputs["gated"]
    mask = np.load(gated / "mask" / "street.npy")
    expected = load_model(ckpt, mask=folder).infer(str(photos / "street.png"), return_mask=True)
    np.testing.assert_allclose(mask, expected[1][0], atol=1e-5)
    np.testing.assert_allclose(np.load(gated / "gate" / "street.npy"), expected[1][1], atol=1e-5)
    np.testing.assert_allclose(np.load(gated / "raw" / "street.npy"), expected[0], rtol=1e-5, atol=1e-6)
    png = cv2.imread(str(gated / "mask" / "street.png"), cv2.IMREAD_UNCHANGED)
    assert png.shape == (45, 60)
    assert abs(png / 255.0 - mask).max() <= 0.5 / 255 + 1e-6
    assert not (outputs["plain"] / "mask").exists()
    preview_plain = cv2.imread(str(outputs["plain"] / "preview" / "street.png")).astype(float)
    preview_gated = cv2.imread(str(gated / "preview" / "street.png")).astype(float)
    assert np.abs(preview_plain - preview_gated).mean() > 1.0  # the mask is drawn on it
    sidecar = json.loads((gated / "depth" / "street.json").read_text())
    assert sidecar["mirage_mask"] == "mask/street.png"
    assert "gated" in sidecar
    assert sidecar["mirage_gate"] == "gate/street.png"
    assert sidecar["gate_threshold"] == pytest.approx(0.3)


def _tested(ckpt, config, results, mask=None) -> dict:
    """The test loop's table of ``ckpt`` on the tiny run's test split, gated by ``mask``, in-process
    (the CLI's ``--model.mask`` is the repair's and the gated variant's test)."""
    from lightning.pytorch import Trainer

    from mirage_gsd.gsd.data.datamodule import MirageDataModule

    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8), mask=None if mask is None else str(mask),
                       results_dir=str(results))
    trainer = Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
                      default_root_dir=str(results))
    data = MirageDataModule(**yaml.safe_load(config.read_text())["data"])
    trainer.test(module, datamodule=data, ckpt_path=str(ckpt), weights_only=True, verbose=False)
    return json.loads((results / "mirage_test.json").read_text())


def test_the_test_loop_scores_the_gated_student(trained, tmp_path):
    from _tiny_runs import make_run_folder

    _, ckpt, _ = trained
    config = make_run_folder(tmp_path, crops=1)
    results = {name: _tested(ckpt, config, tmp_path / name, save_mask(mask, tmp_path / f"mask_{name}"))
               for name, mask in (("closed", _mask(bias=-30.0)), ("open", _mask(bias=30.0)))}
    plain = _tested(ckpt, config, tmp_path / "plain")
    # a closed gate scores the teacher as the student; an open one the plain student
    assert results["closed"]["student"]["dcs"] == pytest.approx(results["closed"]["teacher"]["dcs"], rel=1e-9)
    assert results["open"]["student"]["dcs"] == pytest.approx(plain["student"]["dcs"], rel=1e-6)
    assert plain["student"]["dcs"] != pytest.approx(plain["teacher"]["dcs"], rel=1e-6)
    # the mask's own quality on the test paintings: an everywhere-open mask finds every ROI pixel, precisely the ROI share
    for view in ("full", "crop"):  # the mask's quality by view
        opened = results["open"]["mirage_mask"][view]
        assert opened["recall"] == pytest.approx(1.0)
        assert 0 < opened["precision"] < 1
        assert "mirage_mask" not in plain
        assert results["closed"]["mirage_mask"][view]["recall"] == pytest.approx(0.0)
        assert "twin_mean" not in opened  # no validation twins in a test: left out, not NaN


def test_an_export_with_its_mask_reproduces_the_gated_predictions(trained, tmp_path):
    from mirage_gsd.inference.export import export_checkpoint

    _, ckpt, _ = trained
    folder = save_mask(_mask(seed=6), tmp_path / "mask")
    export = tmp_path / "export"
    record = export_checkpoint(ckpt, export, mask=folder)
    assert (export / "mirage_mask" / "model.safetensors").is_file()
    assert record["mirage_mask"]["gate"]["dilation"] == 3
    assert "Gated inference" in (export / "README.md").read_text()
    rng = np.random.default_rng(2)
    photo = rng.integers(0, 255, (45, 60, 3), dtype=np.uint8)
    expected_depth, (expected_mask, _) = load_model(ckpt, mask=folder).infer(photo, return_mask=True)
    depth, (mask, _) = load_model(export).infer(photo, return_mask=True)
    scale = np.abs(expected_depth).max()
    assert np.abs(depth - expected_depth).max() <= 1e-5 * scale
    np.testing.assert_allclose(mask, expected_mask, atol=1e-6)
    # the merged student alone (no gating) is still what the folder's library loads
    plain = load_model(ckpt).infer(photo)
    assert np.abs(depth - plain).max() > 1e-4 * scale


def test_real_people_kept_compares_plain_and_gated_students_inside_the_pedestrians(trained, tmp_path):
    from mirage_gsd.gsd.mask.people import people_kept
    from mirage_gsd.scenes.views import ViewRenderer

    root, ckpt, _ = trained
    people = tmp_path / "people"
    (people / "images").mkdir(parents=True)
    (people / "masks").mkdir()
    rng = np.random.default_rng(3)
    for k in range(3):
        cv2.imwrite(str(people / "images" / f"p{k}.png"), rng.integers(0, 255, (42, 56, 3), dtype=np.uint8))
        pedestrian = np.zeros((42, 56), np.uint8)
        pedestrian[8:36, 20 + k:32 + k] = 1
        cv2.imwrite(str(people / "masks" / f"p{k}_mask.png"), pedestrian)
    views = ViewRenderer((42, 56), (42, 56))
    from mirage_gsd.inference.checkpoint import load_module

    module = load_module(ckpt)
    plain = people_kept(module, people, views)
    assert plain["people"] == 3
    assert "kept_gated" not in plain
    assert plain["kept_plain"] != pytest.approx(1.0, abs=1e-3)
    module.mirage_mask = _mask(bias=-30.0)  # a mask that never fires: the gated student is the teacher there
    closed = people_kept(module, people, views)
    assert closed["kept_gated"] == pytest.approx(1.0, rel=1e-6)
    assert closed["mask_mean"] < 1e-6
    assert closed["kept_plain"] == pytest.approx(plain["kept_plain"], rel=1e-9)


def test_a_gated_variant_fits_and_tests_with_its_mask_and_keeps_the_mask_out_of_its_checkpoint(tmp_path):
    """A world-study variant passes its own arguments to its fit and its test (tests/experiments/test_world_study.py):
    ``args: [--model.mask=PATH]`` is a gated variant. The fit trains the adapter alone (the mask is frozen
    and never saved in the GSD checkpoint) and the test gates the student it tested."""
    from _tiny_runs import make_run_folder

    config = make_run_folder(tmp_path, crops=1)
    folder = save_mask(_mask(bias=-30.0), tmp_path / "mask_closed")
    run_cli(["fit", "--config", str(config), "--model.mask", str(folder), "--trainer.max_steps=2",
             "--trainer.limit_val_batches=1"])
    ckpt = tmp_path / "runs" / "checkpoints" / "final.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]
    assert state
    assert not any(key.startswith("mirage_mask") for key in state)
    run_cli(["test", "--config", str(config), "--model.mask", str(folder), "--ckpt_path", str(ckpt),
             "--model.results_dir", str(tmp_path / "gated")])
    result = json.loads((tmp_path / "gated" / "mirage_test.json").read_text())
    assert result["mirage_mask"]["crop"]["recall"] == pytest.approx(0.0)  # the closed mask gated this test
    assert result["student"]["dcs"] == pytest.approx(result["teacher"]["dcs"], rel=1e-9)


# --- detect-and-repair: the teacher with a ring-plane fill inside the gate, on every path ---------


def _ring_plane(teacher: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """An independent ring-plane fill: a least-squares plane on the ring of a 7x7 dilation outside
    ``gate > 0.5`` (numpy, no ridge), blended in by the gate."""
    out = teacher.clone().double()
    for b in range(teacher.shape[0]):
        region = (gate[b, 0] > 0.5).numpy()
        grown = cv2.dilate(region.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        ring = grown & ~region
        if not region.any() or ring.sum() < 3:
            continue
        h, w = region.shape
        ys, xs = np.nonzero(ring)
        gx, gy = xs / (w - 1) * 2 - 1, ys / (h - 1) * 2 - 1  # the planes' [-1, 1] coordinates
        design = np.stack([gx, gy, np.ones_like(gx)], 1)
        coef = np.linalg.lstsq(design, teacher[b, 0].double().numpy()[ys, xs], rcond=None)[0]
        yy, xx = np.meshgrid(np.arange(h) / (h - 1) * 2 - 1, np.arange(w) / (w - 1) * 2 - 1, indexing="ij")
        plane = torch.from_numpy(coef[0] * xx + coef[1] * yy + coef[2])
        out[b, 0] = out[b, 0] + gate[b, 0].double() * (plane - out[b, 0])
    return out


def test_repair_is_the_teacher_with_the_rings_plane_inside_the_gate(trained):
    _, _, module = trained
    images = torch.rand(2, 3, 42, 56)
    mask = _mask(seed=3)
    mask.set_gate(GateSettings(0.4, 3, 1.0, hard=True))  # a region a fraction of the view, a plane fill to check
    repaired = GatedStudent(module.student, module.teacher, mask, repair="plane")
    calls = []
    hook = module.student.register_forward_hook(lambda *_: calls.append(1))
    with torch.no_grad():
        prediction, _, gate = repaired.predict_with_mask(images)
    hook.remove()
    with torch.no_grad():
        teacher = module.teacher(images)
    # the LoRA teacher is the student's module with its adapters off: the hook counts its pass too
    assert 0.05 < float((gate > 0.5).float().mean()) < 0.95
    torch.testing.assert_close(prediction.double(), _ring_plane(teacher, gate), rtol=0, atol=2e-4 * float(teacher.abs().max()))
    assert len(calls) == 1  # the teacher's pass alone: no student runs
    closed = GatedStudent(module.student, module.teacher, _mask(bias=-30.0), repair="plane")
    with torch.no_grad():
        torch.testing.assert_close(closed(images), teacher)


def test_repair_reaches_the_api_predict_test_probe_and_the_export(trained, tmp_path):
    from mirage_gsd.benchmark import probe
    from mirage_gsd.inference.export import export_checkpoint
    from mirage_gsd.inference.probe_loader import probe_network

    from _tiny_runs import make_run_folder

    root, ckpt, module = trained
    network = _mask(seed=4)
    network.set_gate(GateSettings(0.4, 3, 1.0, hard=True))  # a region to repair, not the whole view
    folder = save_mask(network, tmp_path / "mirage_mask")
    photo = np.random.default_rng(5).integers(0, 255, (45, 60, 3), dtype=np.uint8)
    model = load_model(ckpt, mask=folder, repair="plane")
    depth, (mask, gate) = model.infer(photo, return_mask=True)
    assert 0.05 < float((gate > 0.5).mean()) < 0.95
    gated = load_model(ckpt, mask=folder).infer(photo)
    teacher = load_model(ckpt, who="teacher").infer(photo)
    assert not np.allclose(depth, gated)
    assert not np.allclose(depth, teacher)
    # the API's repaired depth is the teacher's network output repaired, post-processed alike
    network = GatedStudent(module.student, module.teacher, load_model(ckpt, mask=folder).mask, repair="plane")
    from mirage_gsd.inference.api import to_tensor

    with torch.no_grad():
        expected = network.infer(to_tensor(photo))[0][0, 0].numpy()
    np.testing.assert_allclose(depth, expected, rtol=1e-5, atol=1e-6)
    # a backbone by name repairs with no student at all
    plugin = load_model("dpt_dinov2", mask=folder, repair="plane")
    assert isinstance(plugin.network, GatedStudent)
    assert plugin.network.repair == "plane"
    with pytest.raises(ValueError, match="mirage mask"):
        load_model(ckpt, repair="plane")
    with pytest.raises(ValueError, match="teacher is the base model"):
        load_model(ckpt, who="teacher", mask=folder, repair="plane")
    # the export records the repair and load_model honours it; its teacher is the base, not the merged student
    export = tmp_path / "export"
    record = export_checkpoint(ckpt, export, mask=folder, repair="plane")
    assert record["mirage_mask"]["repair"] == "plane"
    assert "ring around it" in (export / "README.md").read_text()
    exported = load_model(export)
    assert exported.network.repair == "plane"
    scale = np.abs(depth).max()
    assert np.abs(exported.infer(photo) - depth).max() <= 1e-4 * scale
    assert np.abs(load_model(export, who="teacher").infer(photo) - teacher).max() <= 1e-4 * scale
    # probe: a checkpoint entry with mask + repair, and the export entry as load_model reads it
    models = tmp_path / "models.yaml"
    models.write_text(yaml.safe_dump([
        {"name": "repaired", "kind": "checkpoint", "path": str(ckpt), "mask": str(folder), "repair": "plane"},
        {"name": "exported", "kind": "export", "path": str(export)},
        {"name": "exported-teacher", "kind": "export", "path": str(export), "who": "teacher"}]))
    entries = {entry.name: entry for entry in probe.read_models(models)}
    images = to_tensor(photo)
    with torch.no_grad():
        answers = {name: probe.load_model(entry, load_checkpoint=probe_network)(images) for name, entry in entries.items()}
        base = module.teacher(images)
    torch.testing.assert_close(answers["repaired"], network(images))
    assert (answers["exported"] - answers["repaired"]).abs().max() <= 1e-4 * float(answers["repaired"].abs().max())
    assert (answers["exported-teacher"] - base).abs().max() <= 1e-4 * float(base.abs().max())
    models.write_text(yaml.safe_dump([{"name": "r", "kind": "checkpoint", "path": str(ckpt), "repair": "plane"}]))
    with pytest.raises(probe.ProbeError, match="give 'mask'"):
        probe.read_models(models)
    # test: the table's student row is the repaired teacher
    config = make_run_folder(tmp_path / "run", crops=1)
    run_cli(["test", "--config", str(config), "--ckpt_path", str(ckpt), "--model.mask", str(folder),
             "--model.repair", "plane", "--model.backbone_args", "{}", "--model.lora", "{r: 4, alpha: 8}",
             "--model.results_dir", str(tmp_path / "repaired")])
    table = json.loads((tmp_path / "repaired" / "mirage_test.json").read_text())
    assert table["mirage_mask"]["student"].startswith("repaired")
    assert table["student"]["dcs"] != pytest.approx(table["teacher"]["dcs"], rel=1e-6)


def test_a_gated_run_without_a_trained_student_and_a_try_out_mask_are_refused(trained, tmp_path, capsys):
    from mirage_gsd.cli import main
    from mirage_gsd.gsd.mask.module import MaskModule
    from mirage_gsd.gsd.mask.network import load_mask_network

    from _tiny_runs import make_run_folder

    _, ckpt, _ = trained
    folder = save_mask(_mask(seed=4), tmp_path / "mirage_mask")
    config = make_run_folder(tmp_path / "run", crops=1)
    with pytest.raises(SystemExit) as exit_:
        main(["test", "--config", str(config), "--model.mask", str(folder)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "--ckpt_path" in err[0]
    assert "--model.repair plane" in err[0]
    # a fast_dev_run try-out of a mask fit is no mask
    module = MaskModule(widths=(4, 8), input_size=(24, 32))
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}
    module.on_save_checkpoint(checkpoint)
    checkpoint["mirage_mask_fit"]["fast_dev_run"] = True
    torch.save(checkpoint, tmp_path / "try.ckpt")
    with pytest.raises(ValueError, match="fast_dev_run try-out"):
        load_mask_network(tmp_path / "try.ckpt")
    checkpoint["mirage_mask_fit"]["fast_dev_run"] = False
    torch.save(checkpoint, tmp_path / "real.ckpt")
    assert load_mask_network(tmp_path / "real.ckpt").widths == (4, 8)


def test_the_student_runs_only_on_images_whose_gate_opens(trained):
    _, _, module = trained
    images = torch.rand(3, 3, 42, 56)
    mask = _mask(seed=3)
    seen = []
    hook = module.student.register_forward_hook(lambda _m, inputs, _o: seen.append(inputs[0].shape[0]))
    closed_one = GatedStudent(module.student, module.teacher, mask)
    original = mask.gate_map

    def gate_map(x, size=None, soften=True):  # the middle image's gate stays shut
        m, g = original(x, size, soften)
        g = g.clone()
        g[1] = 0.0
        return m, g

    mask.gate_map = gate_map
    with torch.no_grad():
        out = closed_one(images)
        teacher = module.teacher(images)
    hook.remove()
    torch.testing.assert_close(out[1], teacher[1])
    assert 2 in seen  # the student saw the two images whose gate opens, not the third
