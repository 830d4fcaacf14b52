"""The Mirage World pipeline around the generator: the world teacher's data and loss, the demo's steps."""

from pathlib import Path

import numpy as np
import pytest
import torch

from mirage_gsd.benchmark.world_truth import held_out_scene_keys
from mirage_gsd.experiments.pipelines.demo import ensure_manifest, ensure_train_twins
from mirage_gsd.experiments.pipelines.world_teacher import ssi_loss, train_world_teacher, world_depth_pairs
from mirage_gsd.world import generate_world


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world")
    generate_world(out, scenes=20, seed=3, size=(64, 80), progress=False)
    return out


def test_teacher_never_sees_paintings_or_test_twins(world):
    pairs, held_out = world_depth_pairs(world)
    images = {p.parent.name + "/" + p.stem for p, _ in pairs}
    assert held_out
    assert all(f"twins/{k}" not in images for k in held_out)
    assert not any(name.startswith("scenes/") for name in images)
    assert any(name.startswith("negatives/") for name in images)
    assert len(pairs) == len(list((world / "negatives").glob("*.png"))) + 20 - len(held_out)


def test_ssi_loss_ignores_scale_and_shift_but_not_shape():
    torch.manual_seed(0)
    target = torch.rand(2, 1, 24, 32) + 0.5
    assert ssi_loss(3.0 * target + 7.0, target) < 1e-5
    assert ssi_loss(-target, target) > 0.5  # inverted disparity is not a solution
    assert ssi_loss(target + 0.3 * torch.rand_like(target), target) > 0.05


def test_demo_keeps_test_twins_out_of_the_training_negatives(world):
    manifest = ensure_manifest(world)
    assert manifest.exists()
    twins = ensure_train_twins(world)
    names = {p.stem for p in twins.glob("*.png")}
    held_out = set(held_out_scene_keys(world))
    assert names
    assert not names & held_out
    assert names | held_out == {p.stem for p in (world / "twins").glob("*.png")}


def test_world_teacher_trains_and_saves_a_plain_transformers_folder(world, tmp_path):
    from transformers import DepthAnythingForDepthEstimation

    summary = train_world_teacher(world, tmp_path / "teacher", steps=3, batch_size=4, input_size=56, progress=False)
    assert summary["steps"] == 3
    assert np.isfinite(summary["final_loss"])
    model = DepthAnythingForDepthEstimation.from_pretrained(tmp_path / "teacher")
    assert model.config.backbone_config.hidden_size == 96
