"""The mirage-mask study (mirage_gsd/experiments/mask_study.py): every row on a tiny world, the oracle
rows leave the twins alone, a closed gate is the teacher, and the twin energy change is two-sided."""

import json

import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.experiments.mask_study import ROWS, run_mask_study
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet, save_mask
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.world import generate_world

from _paths import save_trained_checkpoint


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    from mirage_gsd.experiments.demo import ensure_manifest

    root = tmp_path_factory.mktemp("mask_study")
    world = root / "world"
    generate_world(world, scenes=16, seed=3, size=(96, 128), progress=False)
    ensure_manifest(world)
    ckpt = save_trained_checkpoint(GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8)), root / "a.ckpt")
    return root, world, ckpt


def _mask(folder, bias=None):
    torch.manual_seed(0)
    network = MaskUNet(widths=(4, 8), input_size=(48, 64))
    if bias is not None:
        with torch.no_grad():
            network.head.weight.zero_()
            network.head.bias.fill_(bias)
    network.set_gate(GateSettings(0.3, 3, 1.0))
    return save_mask(network, folder)


def test_every_row_is_scored_and_the_oracles_leave_the_twins_alone(setting, tmp_path):
    root, world, ckpt = setting
    report = run_mask_study(ckpt, _mask(tmp_path / "m"), world, (48, 64), tmp_path / "out", draws=20)
    assert set(report["instances"]) >= set(ROWS)
    rows = report["world"]
    for row in ("gated_oracle", "plane_fill_oracle"):
        assert rows[row]["twin_energy_change_pct"] == pytest.approx(0.0, abs=1e-9)  # nothing is painted on a twin
    assert rows["student"]["twin_energy_change_pct"] != pytest.approx(0.0, abs=1e-3)
    assert report["world"]["mask_quality"]["iou"] >= 0
    table = (tmp_path / "out" / "mask_study.md").read_text()
    assert all(f"| {row} |" in table for row in ROWS)
    assert json.loads((tmp_path / "out" / "mask_study.json").read_text())["scenes"] == report["scenes"]
    import csv

    with (tmp_path / "out" / "mask_study.csv").open() as handle:
        rows = {row["row"]: row for row in csv.DictReader(handle)}
    assert set(rows) == set(ROWS)
    assert float(rows["gated_oracle"]["twin_energy_change_pct"]) == pytest.approx(0.0, abs=1e-6)
    assert float(rows["student"]["dcs"]) == pytest.approx(report["instances"]["student"]["dcs"], rel=1e-5)


def test_a_closed_gate_is_the_teacher_in_every_figure(setting, tmp_path):
    root, world, ckpt = setting
    report = run_mask_study(ckpt, _mask(tmp_path / "m", bias=-30.0), world, (48, 64), tmp_path / "out", draws=20)
    teacher, gated = report["instances"]["teacher"], report["instances"]["gated"]
    assert gated["dcs"] == pytest.approx(teacher["dcs"], rel=1e-9)
    assert report["world"]["gated"]["roi_energy"] == pytest.approx(report["world"]["teacher"]["roi_energy"], rel=1e-6)
    assert report["world"]["gated"]["twin_energy_change_pct"] == pytest.approx(0.0, abs=1e-6)


def test_twin_energy_change_counts_a_rise_as_damage():
    from mirage_gsd.experiments.mask_study import _change

    assert _change(1.2, 1.0) == pytest.approx(20.0) and _change(0.8, 1.0) == pytest.approx(-20.0)


def test_ring_plane_fill_puts_the_ground_plane_inside_the_mask():
    gx, gy = G.pixel_coords(30, 40)
    ground = (0.2 * gx + 0.5 * gy + 3.0).expand(1, 1, 30, 40).double()
    gate = torch.zeros(1, 1, 30, 40, dtype=torch.float64)
    gate[..., 10:20, 12:28] = 1.0
    bump = ground + 0.8 * gate  # a hallucinated relief on the painting
    torch.testing.assert_close(G.ring_plane_fill(bump, gate), ground, rtol=0, atol=1e-4)  # the fit's ridge aside
    torch.testing.assert_close(G.ring_plane_fill(bump, torch.zeros_like(gate)), bump)  # nothing masked: unchanged
