"""The mirage-mask study (mirage_gsd/experiments/studies/mask_study.py) on a tiny world, both views: every
answer is scored on the full views and the crops, an open gate is the student and a closed one the
teacher in every figure, the oracles leave the twins alone, detect-and-repair puts the ring's plane
inside the gate, and the tables carry what the JSON holds."""

import csv
import json

import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.experiments.studies.mask_study import CSV_COLUMNS, ROWS, run_mask_study, study_lines
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet, save_mask
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.world import generate_world

from _paths import save_trained_checkpoint

SIZE = (48, 64)


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    from mirage_gsd.experiments.pipelines.demo import ensure_manifest

    root = tmp_path_factory.mktemp("mask_study")
    world = root / "world"
    generate_world(world, scenes=16, seed=3, size=(96, 128), progress=False)
    ensure_manifest(world)
    torch.manual_seed(0)
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8))
    ckpt = save_trained_checkpoint(module, root / "a.ckpt")  # its LoRA B random: a student unlike its teacher
    return root, world, ckpt


SOFT_GATE = GateSettings(0.3, 3, 1.0)


def _mask(folder, bias=None, gate=SOFT_GATE):
    torch.manual_seed(0)
    network = MaskUNet(widths=(4, 8), input_size=SIZE)
    if bias is not None:
        with torch.no_grad():
            network.head.weight.zero_()
            network.head.bias.fill_(bias)
    network.set_gate(gate)
    return save_mask(network, folder)


@pytest.fixture(scope="module")
def studies(setting, tmp_path_factory):
    """The study of one learned-looking mask, of a mask open everywhere (hard) and of one closed everywhere."""
    root, world, ckpt = setting
    out = tmp_path_factory.mktemp("studies")
    masks = {"some": _mask(out / "m_some"), "open": _mask(out / "m_open", 30.0, GateSettings(0.5, 1, 0.0, hard=True)),
             "closed": _mask(out / "m_closed", -30.0)}
    return {name: (run_mask_study(ckpt, mask, world, SIZE, out / name, draws=20), out / name)
            for name, mask in masks.items()}


def test_every_answer_is_scored_on_both_views_and_the_oracles_leave_the_twins_alone(studies):
    report, _ = studies["some"]
    assert set(report["views"]) == {"full", "crop"}
    assert set(report["mask_quality"]) == {"full", "crop"}
    assert report["views"]["crop"]["teacher"]["n"] > report["views"]["full"]["teacher"]["n"]  # several crops a scene
    for view in ("full", "crop"):
        rows = report["views"][view]
        assert set(ROWS) <= set(rows)
        for row in ("gated_oracle", "repair_oracle"):  # nothing is painted on a twin: the true paint gates nothing there
            assert rows[row]["selectivity"]["twin_energy_change_pct"] == pytest.approx(0.0, abs=1e-9)
        assert rows["student"]["selectivity"]["twin_energy_change_pct"] != pytest.approx(0.0, abs=1e-3)
    assert set(report["reference_rows"]) >= set(ROWS) | {"ground_truth", "ground_truth_plane"}


def test_open_and_closed_gates_are_the_student_and_the_teacher_in_every_figure(studies):
    opened, closed = studies["open"][0], studies["closed"][0]
    for view in ("full", "crop"):
        for key in ("roi_energy", "twin_energy", "object_absrel", "relief_gain"):
            assert opened["views"][view]["gated"][key] == pytest.approx(opened["views"][view]["student"][key], rel=1e-5)
            assert closed["views"][view]["gated"][key] == pytest.approx(closed["views"][view]["teacher"][key], rel=1e-6)
            assert closed["views"][view]["repair"][key] == pytest.approx(closed["views"][view]["teacher"][key], rel=1e-6)
        assert closed["views"][view]["gated"]["selectivity"]["paint_energy_drop_pct"] == pytest.approx(0.0, abs=1e-6)
        assert closed["mask_quality"][view]["recall"] == 0.0
        assert opened["mask_quality"][view]["recall"] == 1.0
    assert opened["reference_rows"]["gated"]["dcs"] == pytest.approx(opened["reference_rows"]["student"]["dcs"], rel=1e-6)
    assert closed["reference_rows"]["gated"]["dcs"] == pytest.approx(closed["reference_rows"]["teacher"]["dcs"], rel=1e-9)
    # an open hard gate repairs the whole view: the ring is empty, so the teacher stays
    assert opened["reference_rows"]["repair"]["dcs"] == pytest.approx(opened["reference_rows"]["teacher"]["dcs"], rel=1e-9)


def test_the_dcs_rows_split_into_each_views_share(studies):
    rows = studies["some"][0]["reference_rows"]
    for row in rows.values():
        assert row["t_full"] > 0
        assert row["t_crop"] > 0
        # d_cluster is the norm of the mean (t_full, t_crop) pair
        assert row["d_cluster"] == pytest.approx((row["t_full"] ** 2 + row["t_crop"] ** 2) ** 0.5, rel=1e-9)


def test_the_files_carry_the_report(studies):
    report, out = studies["some"]
    assert json.loads((out / "mask_study.json").read_text())["scenes"] == report["scenes"]
    table = (out / "mask_study.md").read_text()
    assert all(f"| {view} | {row} |" in table for view in ("full", "crop") for row in ROWS)
    with (out / "mask_study.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == 2 * len(ROWS)
    by_key = {(r["view"], r["row"]): r for r in rows}
    crop_gated = report["views"]["crop"]["gated"]["selectivity"]
    assert float(by_key["crop", "gated"]["selectivity_pp"]) == pytest.approx(crop_gated["selectivity_pp"], rel=1e-5)
    assert float(by_key["full", "student"]["dcs"]) == pytest.approx(report["reference_rows"]["student"]["dcs"], rel=1e-5)
    assert float(by_key["crop", "gated"]["mask_recall"]) == pytest.approx(report["mask_quality"]["crop"]["recall"], rel=1e-5)
    assert (out / "mask_study.png").stat().st_size > 1000
    assert max(len(line) for line in study_lines(report)) <= 80


def test_ring_plane_fill_puts_the_ground_plane_inside_the_mask():
    gx, gy = G.pixel_coords(30, 40)
    ground = (0.2 * gx + 0.5 * gy + 3.0).expand(1, 1, 30, 40).double()
    gate = torch.zeros(1, 1, 30, 40, dtype=torch.float64)
    gate[..., 10:20, 12:28] = 1.0
    bump = ground + 0.8 * gate  # a hallucinated relief on the painting
    torch.testing.assert_close(G.ring_plane_fill(bump, gate), ground, rtol=0, atol=1e-4)  # the fit's ridge aside
    torch.testing.assert_close(G.ring_plane_fill(bump, torch.zeros_like(gate)), bump)  # nothing masked: unchanged


def test_a_mask_given_as_the_gsd_checkpoint_is_named_in_one_line(setting, tmp_path, capsys):
    from mirage_gsd.cli import main
    from mirage_gsd.gsd.mask.module import MaskModule

    _, world, ckpt = setting
    mask_ckpt = tmp_path / "mask.ckpt"
    module = MaskModule(widths=(4, 8), input_size=SIZE)
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, mask_ckpt)
    for command in ("mask-study", "mask-gate"):
        with pytest.raises(SystemExit) as exit_:
            main([command, "--ckpt_path", str(mask_ckpt), "--mask", str(mask_ckpt), "--world", str(world),
                  "--out", str(tmp_path / command)])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert "is a mirage mask" in err[0]
        assert "--mask" in err[0]
