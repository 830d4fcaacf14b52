"""The Mirage World pipeline around the generator: teacher data and loss, ground-truth report, demo steps."""

from pathlib import Path

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.world import generate_world
from mirage_gsd.demo import ensure_manifest, ensure_train_twins
from mirage_gsd.world.report import evaluate_world, load_world_test_set, roi_energy, selectivity, held_out_scene_keys
from mirage_gsd.world.teacher import ssi_loss, train_world_teacher, world_depth_pairs


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world")
    generate_world(out, scenes=20, seed=3, size=(64, 80), progress=False)
    return out


def test_teacher_never_sees_paintings_or_test_twins(world):
    pairs, held_out = world_depth_pairs(world)
    images = {p.parent.name + "/" + p.stem for p, _ in pairs}
    assert held_out and all(f"twins/{k}" not in images for k in held_out)
    assert not any(name.startswith("scenes/") for name in images)
    assert any(name.startswith("negatives/") for name in images)
    assert len(pairs) == len(list((world / "negatives").glob("*.png"))) + 20 - len(held_out)


def test_ssi_loss_ignores_scale_and_shift_but_not_shape():
    torch.manual_seed(0)
    target = torch.rand(2, 1, 24, 32) + 0.5
    assert ssi_loss(3.0 * target + 7.0, target) < 1e-5
    assert ssi_loss(-target, target) > 0.5  # inverted disparity is not a solution
    assert ssi_loss(target + 0.3 * torch.rand_like(target), target) > 0.05


def test_roi_energy_is_zero_for_a_plane_and_grows_with_a_bump():
    gx, gy = G.pixel_coords(40, 50)
    plane = (0.3 * gx + 0.7 * gy + 2.0).expand(1, 1, 40, 50)
    roi = torch.zeros(1, 1, 40, 50, dtype=torch.bool)
    roi[..., 10:30, 15:35] = True
    bump = plane + 0.5 * torch.exp(-(gx**2 + gy**2) / 0.05) * roi
    flat = roi_energy(plane, roi)
    assert flat < 1e-4
    assert roi_energy(bump, roi) > 100 * flat + 1e-3
    # invariant to the prediction's scale and shift (background median / MAD normalization)
    torch.testing.assert_close(roi_energy(4.0 * bump + 1.0, roi), roi_energy(bump, roi), rtol=1e-4, atol=1e-7)


def test_ground_truth_report_of_a_perfect_model(world):
    data = load_world_test_set(world)

    class GroundTruth(torch.nn.Module):
        """Looks its images up and answers the true disparity: paint is flat, twins are real."""

        def __init__(self):
            super().__init__()
            self.table = {}
            for view, depth in (("paint", "paint_depth"), ("flat", "paint_depth"), ("twin", "twin_depth")):
                for image, d in zip(data[view], data[depth]):
                    self.table[image.sum().item()] = 1.0 / d

        def forward(self, images):
            return torch.stack([self.table[i.sum().item()] for i in images])

    report = evaluate_world({"truth": (GroundTruth(), "disparity")}, data)["truth"]
    assert report["roi_gt_absrel"] < 1e-4 and report["real_absrel"] < 1e-4
    # ground truth: paint is as flat as the flat control, the real twin has the structure
    assert report["flat_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert report["twin_energy"] > 3 * report["roi_energy"]


def test_selectivity_is_the_difference_of_the_two_drops():
    report = {
        "teacher": {"roi_energy": 2.0, "twin_energy": 4.0},
        "student": {"roi_energy": 0.5, "twin_energy": 3.0},
    }
    result = selectivity(report)
    assert result["paint_energy_drop_pct"] == pytest.approx(75.0)
    assert result["twin_energy_drop_pct"] == pytest.approx(25.0)
    assert result["selectivity_pp"] == pytest.approx(50.0)


def test_demo_keeps_test_twins_out_of_the_training_negatives(world):
    manifest = ensure_manifest(world)
    assert manifest.exists()
    twins = ensure_train_twins(world)
    names = {p.stem for p in twins.glob("*.png")}
    held_out = set(held_out_scene_keys(world))
    assert names and not names & held_out
    assert names | held_out == {p.stem for p in (world / "twins").glob("*.png")}


def test_world_teacher_trains_and_saves_a_plain_transformers_folder(world, tmp_path):
    from transformers import DepthAnythingForDepthEstimation

    summary = train_world_teacher(world, tmp_path / "teacher", steps=3, batch_size=4, input_size=56, progress=False)
    assert summary["steps"] == 3 and np.isfinite(summary["final_loss"])
    model = DepthAnythingForDepthEstimation.from_pretrained(tmp_path / "teacher")
    assert model.config.backbone_config.hidden_size == 96
