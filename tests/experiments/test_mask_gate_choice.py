"""Choosing a mask's gate for its student (mirage_gsd/experiments/studies/mask_gate.py): on validation scenes
only, both views scored, an open hard gate is the student and a closed one the teacher, the choice is
the best worse view within the DCS limit, and the written mask carries the chosen gate."""

import json

import pytest
import torch

from mirage_gsd.benchmark.world_truth import held_out_scene_keys, instance_records, load_world_views
from mirage_gsd.experiments.studies.mask_gate import (
    GateLandscape,
    choose_gate,
    landscape_lines,
    run_mask_gate,
    validation_scene_keys,
)
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet, gate_grid, load_mask_network, save_mask
from mirage_gsd.gsd.module import GSDModule

from _paths import save_trained_checkpoint, world_with_validation

SIZE = (48, 64)


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    root = tmp_path_factory.mktemp("mask_gate")
    world = world_with_validation(root, scenes=10)  # 3 validation scenes and a test one: every split the gate reads
    torch.manual_seed(0)
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8))
    ckpt = save_trained_checkpoint(module, root / "a.ckpt")  # its LoRA B random: a student unlike its teacher
    return root, world, ckpt


def _mask(folder, bias):
    network = MaskUNet(widths=(4, 8), input_size=SIZE)
    with torch.no_grad():
        network.head.weight.zero_()
        network.head.bias.fill_(bias)
    return save_mask(network, folder)


def test_the_gate_is_chosen_on_validation_scenes_never_on_test(setting, tmp_path):
    _, world, _ = setting
    val = validation_scene_keys(world)
    assert val
    assert not set(val) & set(held_out_scene_keys(world))
    manifest = tmp_path / "w" / "instances.jsonl"
    manifest.parent.mkdir()
    manifest.write_text("\n".join(line for line in (world / "instances.jsonl").read_text().splitlines()
                                  if json.loads(line)["split"] != "val"))
    with pytest.raises(ValueError, match="no 'val' instances"):
        validation_scene_keys(manifest.parent)


def test_choice_is_the_best_two_sided_row_within_the_dcs_limit():
    rows = [{"two_sided_pp": 40.0, "dcs": 50.0}, {"two_sided_pp": 30.0, "dcs": 20.0}, {"two_sided_pp": 10.0, "dcs": 9.0}]
    assert choose_gate(rows, 25.0) is rows[1]
    assert choose_gate(rows, None) is rows[0]
    assert choose_gate(rows, 5.0) is rows[2]  # none within the limit: the most consistent


def test_open_and_closed_gates_are_the_student_and_the_teacher_on_both_views(setting, tmp_path):
    from mirage_gsd.gsd.data.datamodule import MirageDataModule
    from mirage_gsd.inference.checkpoint import load_module

    _, world, ckpt = setting
    module = load_module(ckpt).eval()
    views = {"full": load_world_views(world, SIZE, "full", validation_scene_keys(world)),
             "crop": load_world_views(world, SIZE, "crop", records=instance_records(world, "val"))}
    assert len(views["crop"]["keys"]) > len(views["full"]["keys"])
    datamodule = MirageDataModule(manifest=str(world / "instances.jsonl"), full_size=SIZE, crop_size=SIZE,
                                  batch_size=8, depth=None)
    datamodule.setup("validate")
    batches = list(datamodule.val_dataloader())
    rows = {}
    for name, bias in (("open", 30.0), ("closed", -30.0)):
        mask = load_mask_network(_mask(tmp_path / name, bias))
        landscape = GateLandscape(module.student, module.teacher, mask, module.student.output, views, batches)
        rows[name] = landscape.score(GateSettings(0.5, 1, 1.0, hard=True))
    student_dcs = landscape.dcs(lambda t, s, m: s)
    teacher_dcs = landscape.dcs(lambda t, s, m: t)
    assert student_dcs != pytest.approx(teacher_dcs, rel=1e-3)
    assert rows["open"]["dcs"] == pytest.approx(student_dcs, rel=1e-6)
    assert rows["closed"]["dcs"] == pytest.approx(teacher_dcs, rel=1e-9)
    for view in ("full", "crop"):
        assert rows["closed"][view]["paint_drop_pct"] == pytest.approx(0.0, abs=1e-9)
        assert rows["closed"][view]["twin_energy_change_pct"] == pytest.approx(0.0, abs=1e-9)
        assert rows["open"][view]["twin_energy_change_pct"] != pytest.approx(0.0, abs=1e-3)  # the student changes twins
        assert rows["open"][view]["two_sided_pp"] == pytest.approx(
            rows["open"][view]["paint_drop_pct"] - abs(rows["open"][view]["twin_energy_change_pct"]))
    assert rows["open"]["two_sided_pp"] == min(rows["open"][view]["two_sided_pp"] for view in ("full", "crop"))


def test_run_mask_gate_writes_the_mask_with_the_chosen_gate(setting, tmp_path):
    _, world, ckpt = setting
    torch.manual_seed(1)
    network = MaskUNet(widths=(4, 8), input_size=SIZE)
    source = save_mask(network, tmp_path / "m")
    candidates = gate_grid(thresholds=(0.3, 0.6), dilations=(1, 3), sigmas=(1.0,), shares=((0.3, 0.1),))
    report = run_mask_gate(ckpt, source, world, SIZE, tmp_path / "out", candidates=candidates)
    assert len(report["rows"]) == len(candidates) == 10
    chosen = GateSettings(**report["chosen"]["gate"])
    assert load_mask_network(tmp_path / "out" / "mirage_mask").gate == chosen
    # the default limit is twice the flat answer's DCS on the validation instances
    assert report["max_dcs"] == pytest.approx(2 * report["references"]["flat_dcs"])
    allowed = [row for row in report["rows"] if row["dcs"] <= report["max_dcs"]]
    expected = max(allowed, key=lambda row: row["two_sided_pp"]) if allowed else min(report["rows"], key=lambda r: r["dcs"])
    assert report["chosen"] == expected
    table = (tmp_path / "out" / "mask_gate.md").read_text()
    assert "**chosen**" in table
    assert "**own**" in table
    saved = json.loads((tmp_path / "out" / "mask_gate.json").read_text())
    assert saved["chosen"]["gate"] == report["chosen"]["gate"]
    lines = landscape_lines(report, top=len(candidates))
    assert max(len(line) for line in lines) <= 80
    # every shown gate over the limit is marked, and none within it
    shown = [report["chosen"], report["mask_gate"], *sorted(report["rows"], key=lambda r: -r["two_sided_pp"])]
    marks = [line.rstrip().endswith("*") for line in lines[1 : 1 + len(shown)]]
    assert marks == [row["dcs"] > report["max_dcs"] for row in shown]
    assert (tmp_path / "out" / "mask_gate.png").stat().st_size > 1000


def test_cli_refuses_a_bad_dcs_limit_in_one_line(setting, capsys):
    from mirage_gsd.cli import main

    _, world, ckpt = setting
    with pytest.raises(SystemExit) as exit_:
        main(["mask-gate", "--ckpt_path", str(ckpt), "--mask", "m", "--out", "o", "--max-dcs", "lots"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "--max-dcs" in err[0]


def test_cli_scores_the_whole_grid_and_writes_the_mask(setting, tmp_path, capsys):
    from mirage_gsd.cli import main

    _, world, ckpt = setting
    torch.manual_seed(2)
    source = save_mask(MaskUNet(widths=(4, 8), input_size=SIZE), tmp_path / "m")
    with pytest.raises(SystemExit) as exit_:
        main(["mask-gate", "--ckpt_path", str(ckpt), "--mask", str(source), "--world", str(world), "--size", "48", "64",
              "--out", str(tmp_path / "out"), "--max-dcs", "none", "--threads", "1"])
    assert exit_.value.code == 0
    report = json.loads((tmp_path / "out" / "mask_gate.json").read_text())
    assert len(report["rows"]) == len(gate_grid())
    assert report["max_dcs"] is None
    assert report["chosen"]["two_sided_pp"] == max(row["two_sided_pp"] for row in report["rows"])  # no DCS limit
    assert load_mask_network(tmp_path / "out" / "mirage_mask").gate == GateSettings(**report["chosen"]["gate"])
    assert "chosen on" in capsys.readouterr().err  # the console is stderr; stdout stays for data
