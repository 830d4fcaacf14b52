"""The paper path as docs/paper_path.md writes it (data -> instances -> probe -> fit -> test), with
tiny random plugins in place of the hub ids, and what a run keeps: another run's checkpoint never
replaces a finished run's ``final.ckpt``, a ``fast_dev_run`` try-out can be repeated, a table scored
without a checkpoint says the student is untrained, a device this torch lacks is one line."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from mirage_gsd.cli import main

from _paths import FIXTURE_ROOT
from _tiny_runs import REPO, make_run_folder, one_line_error

FIT = ["--trainer.fast_dev_run=true"]
#: a real (not fast_dev_run) but short fit: two training batches, then the epoch's validation
SHORT_FIT = ["--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1"]


def _exit(args: list[str]) -> int:
    with pytest.raises(SystemExit) as stop:
        main([str(a) for a in args])
    return stop.value.code or 0


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("paper_path")
    return root, make_run_folder(root)


# --- docs/paper_path.md's five commands, on tiny plugins --------------------------------------------


def _pennfudan_zip(path: Path) -> Path:
    rng = np.random.default_rng(0)
    with zipfile.ZipFile(path, "w") as archive:
        for index in range(3):
            ok, png = cv2.imencode(".png", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
            archive.writestr(f"PennFudanPed/PNGImages/FudanPed{index:05d}.png", png.tobytes())
        archive.writestr("PennFudanPed/PedMasks/FudanPed00000_mask.png", b"not a photo")
    return path


def test_the_readme_paper_path_runs_from_data_to_the_test_table(tmp_path, capsys, monkeypatch):
    """Each docs/paper_path.md step as written, with paths here, a tiny random network for each hub id, 42x56
    views and a two-batch epoch; the test table quotes the paper's rows its config names."""
    monkeypatch.chdir(REPO)  # configs/... as docs/paper_path.md gives them
    data, negatives = tmp_path / "3d-mirage", tmp_path / "negatives"
    # 1. the data (a 6-scene copy of the release: --allow-partial), the negatives from their archive
    assert _exit(["data", "3d-mirage", "--out", data, "--source", FIXTURE_ROOT / "images", "--allow-partial"]) == 0
    assert _exit(["data", "negatives", "--pennfudan", _pennfudan_zip(tmp_path / "PennFudanPed.zip"),
                  "--out", negatives]) == 0
    # 2. the benchmark
    assert _exit(["instances", "--root", data, "--val-share", 0.2]) == 0
    manifest = data / "instances.jsonl"
    # 3. Table 1: configs/probe_paper.yaml's layout with tiny plugins for the hub ids, its predictions rows absent
    paper_list = yaml.safe_load((REPO / "configs" / "probe_paper.yaml").read_text())
    kept = {"dav1-small", "dav2-large", "zoedepth", "depth-pro", "depthfm"}  # a few of each kind, to keep it fast
    tiny = [{**entry, "args": {}} if entry["kind"] == "plugin" else entry for entry in paper_list if entry["name"] in kept]
    models = tmp_path / "configs" / "models.yaml"
    models.parent.mkdir()
    models.write_text(yaml.safe_dump(tiny))
    assert {e["kind"] for e in tiny} == {"plugin", "predictions"}
    assert _exit(["probe", "--manifest", manifest, "--models", models, "--size", 42, 56, "--device", "cpu",
                  "--out", tmp_path / "probe" / "paper", "--panels", 0]) == 0
    probed = json.loads((tmp_path / "probe" / "paper" / "scores.json").read_text())
    assert [m["name"] for m in probed["models"]] == [e["name"] for e in tiny if e["kind"] == "plugin"]
    assert [m["name"] for m in probed["not_run"]] == [e["name"] for e in tiny if e["kind"] == "predictions"]
    assert all(m["paper"] and m["n"] > 0 for m in probed["models"])
    # 4. GSD on DAv2-L's recipe (a tiny dpt_dinov2), 5. the test table of its best checkpoint
    runs = tmp_path / "runs" / "dav2_large_gsd"
    tiny_recipe = ["--model.backbone_args={}", f"--data.root={data}", f"--data.manifest={manifest}",
                   f"--data.negatives=[{negatives}]", "--data.batch_size=2", "--data.num_workers=0",
                   "--data.full_size=[42,56]", "--data.crop_size=[42,56]", f"--trainer.default_root_dir={runs}",
                   "--trainer.accelerator=cpu", "--trainer.enable_model_summary=false"]
    capsys.readouterr()
    assert _exit(["fit", "--config", "configs/dav2_large_gsd.yaml", *tiny_recipe, *SHORT_FIT]) == 0
    best = sorted((runs / "checkpoints").glob("gsd-*.ckpt"))
    assert len(best) == 1
    assert _exit(["test", "--config", "configs/dav2_large_gsd.yaml", *tiny_recipe, f"--ckpt_path={best[0]}"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "3D-Mirage test" in out
    assert "the paper's rows (teacher: dav2l_teacher, student: dav2l_gsd)" in out
    assert "untrained" not in out
    table = json.loads(next(runs.rglob("mirage_test.json")).read_text())
    assert table["paper"]["student"]["dcs"] == pytest.approx(58.64)
    assert table["paper_ratio"]["student"]["dcs"] == pytest.approx(table["student"]["dcs"] / 58.64)


# --- the test table -----------------------------------------------------------------------------


def test_test_without_a_checkpoint_says_the_student_is_untrained(folder, capsys):
    root, config = folder
    results = root / "untrained"
    assert _exit(["test", "--config", config, f"--trainer.default_root_dir={results}",
                  "--model.paper_rows={teacher: zoedepth_teacher, student: zoedepth_gsd}"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "student untrained (no --ckpt_path given)" in out
    table = json.loads((results / "mirage_test.json").read_text())
    assert table["scored"]["student"] == "untrained (no --ckpt_path given)"
    # the paper's transfer rows beside the measured ones, measured / paper printed as the JSON has it
    assert table["paper"]["teacher"] == {"row": "zoedepth_teacher", "dcs": 589.27, "ccs": 1.505e-3}
    ratio = table["paper_ratio"]["teacher"]["dcs"]
    assert ratio == pytest.approx(table["teacher"]["dcs"] / 589.27)
    assert f"{ratio:.2f}" in out
    assert "589.27" in out
    assert "335.12" in out


def test_an_unknown_paper_row_is_one_line(folder, capsys):
    root, config = folder
    line = one_line_error(["test", "--config", str(config), "--model.paper_rows={teacher: dav2l_teachr}"], capsys)
    assert "model.paper_rows.teacher" in line
    assert "did you mean 'dav2l_teacher'?" in line


# --- runs that keep what they made ----------------------------------------------------------------


def _fit(config: Path, runs: Path, *extra: str) -> int:
    return _exit(["fit", "--config", str(config), f"--trainer.default_root_dir={runs}", *extra])


@pytest.fixture(scope="module")
def finished_run(folder) -> Path:
    """A trained (not fast_dev_run) run folder, fitted once for the tests that guard one."""
    root, config = folder
    assert _fit(config, root / "mine", *SHORT_FIT) == 0
    return root / "mine"


def test_another_runs_checkpoint_never_replaces_a_finished_runs_final(folder, finished_run, capsys):
    root, config = folder
    mine, other = finished_run, root / "other"
    assert _fit(config, other, *SHORT_FIT, "--seed_everything=11") == 0
    final = mine / "checkpoints" / "final.ckpt"
    before = _sha256(final)
    capsys.readouterr()
    line = one_line_error(["fit", "--config", str(config), f"--trainer.default_root_dir={mine}", *SHORT_FIT,
                           f"--ckpt_path={other / 'checkpoints' / 'final.ckpt'}"], capsys)
    assert "finished run" in line
    assert "another run's checkpoint" in line
    assert _sha256(final) == before
    # a resume of the folder's own run may write there
    assert _fit(config, mine, *SHORT_FIT, f"--ckpt_path={mine / 'checkpoints' / 'last.ckpt'}") == 0


def test_a_fast_dev_run_try_out_can_be_repeated(folder, finished_run, capsys):
    """docs/plugins.md's plugin try-out, twice: fast_dev_run's final.ckpt is a smoke test, marked as one,
    which the next fit replaces; a trained run stays protected from a try-out."""
    root, config = folder
    try_out = root / "try_zoedepth"
    plugin = ["--model.backbone=zoedepth", "--model.backbone_args={}", *FIT]
    assert _fit(config, try_out, *plugin) == 0
    assert _fit(config, try_out, *plugin) == 0
    names = sorted(p.name for p in (try_out / "checkpoints").glob("*.ckpt"))
    assert "final.ckpt" in names, names
    assert not [n for n in names if "-v" in n], names  # the try-out's files replaced
    trained = finished_run
    final = trained / "checkpoints" / "final.ckpt"
    before = _sha256(final)
    capsys.readouterr()
    line = one_line_error(["fit", "--config", str(config), f"--trainer.default_root_dir={trained}", *FIT], capsys)
    assert "finished run" in line
    assert _sha256(final) == before


# --- a device this torch does not have --------------------------------------------------------------


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a torch without CUDA")
@pytest.mark.parametrize("command", ["probe", "fit", "test", "predict"])
@pytest.mark.parametrize("device", ["cuda", "gpu"])
def test_a_cuda_device_on_a_cpu_torch_is_one_line(folder, capsys, command, device):
    root, config = folder
    manifest = yaml.safe_load(config.read_text())["data"]["manifest"]
    if command == "probe":
        models = root / "tiny_models.yaml"
        models.write_text(yaml.safe_dump([{"name": "tiny", "kind": "plugin", "backbone": "dpt_dinov2"}]))
        args = ["probe", "--manifest", manifest, "--models", str(models), "--device", device, "--out", str(root / "p")]
        flag = "--device"
    else:
        args = [command, "--config", str(config), f"--trainer.accelerator={device}"]
        if command == "predict":
            args += [f"--data.predict_root={root / 'negatives'}", f"--writer.out={root / 'predicted'}"]
        flag = "--trainer.accelerator"
    line = one_line_error(args, capsys)
    assert f"{flag}={device}" in line
    assert "without CUDA" in line
    assert "available: cpu" in line
