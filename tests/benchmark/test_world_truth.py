"""Mirage World's ground-truth report (mirage_gsd/benchmark/world_truth/): ROI energy, the report of a
perfect model, selectivity, the reference rows and figures that discriminate, the probe's reference
rows; and the study report (a callback) scoring the world at the test loop's view size."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.benchmark.world_truth import (
    dcs_rows,
    entry_statistics,
    evaluate_world,
    figures,
    instance_statistics,
    load_world_views,
    reference_predictions,
    selectivity_figures,
    write_truth_predictions,
)
from mirage_gsd.experiments.pipelines.demo import ensure_manifest
from mirage_gsd.metrics.functional.selectivity import roi_energy
from mirage_gsd.world import generate_world

VIEW = (48, 64)  # half the native 96x128 of ``crop_world``: views cut from a render twice their size


@pytest.fixture(scope="module")
def crop_world(tmp_path_factory) -> Path:
    """Big enough for crop boxes (at 64x80 the crop rule finds none in most scenes); 16 scenes of seed 1
    hold two test scenes with crops, as 30 of seed 3 did, in half the render time."""
    out = tmp_path_factory.mktemp("crop_world")
    generate_world(out, scenes=16, seed=1, size=(96, 128), progress=False)
    return out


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


def test_ground_truth_report_of_a_perfect_model(crop_world):
    data = load_world_views(crop_world, size=VIEW)

    class GroundTruth(torch.nn.Module):
        """Looks its images up and answers the true disparity: paint is flat, twins are real."""

        def __init__(self):
            super().__init__()
            self.table = {}
            for view, depth in (("paint", "paint_depth"), ("flat", "paint_depth"), ("twin", "twin_depth")):
                for image, d in zip(data[view], data[depth], strict=True):
                    self.table[image.sum().item()] = 1.0 / d

        def forward(self, images):
            return torch.stack([self.table[i.sum().item()] for i in images])

    report = evaluate_world({"truth": (GroundTruth(), "disparity")}, data)["truth"]
    assert report["roi_gt_absrel"] < 1e-4
    assert report["real_absrel"] < 1e-4
    # ground truth: paint is as flat as the flat control, the real twin has the structure
    assert report["flat_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert report["twin_energy"] > 3 * report["roi_energy"]


def test_selectivity_is_the_difference_of_the_two_drops():
    teacher = {"roi_energy": 2.0, "twin_energy": 4.0}
    student = {"roi_energy": 0.5, "twin_energy": 3.0}
    result = selectivity_figures(student, teacher)
    assert result["paint_energy_drop_pct"] == pytest.approx(75.0)
    assert result["twin_energy_drop_pct"] == pytest.approx(25.0)
    assert result["selectivity_pp"] == pytest.approx(50.0)
    assert result["twin_energy_change_pct"] == pytest.approx(-25.0)  # two-sided: a rise would be positive


@pytest.fixture(scope="module")
def test_batches(crop_world) -> list[dict]:
    import warnings

    from mirage_gsd.gsd.data.datamodule import MirageDataModule

    module = MirageDataModule(root=str(crop_world / "scenes"), manifest=str(ensure_manifest(crop_world)), full_size=VIEW,
                              crop_size=VIEW, batch_size=8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module.setup("test")
    return list(module.test_dataloader())


def test_flat_answer_scores_like_a_plane_and_a_staircase_does_not(test_batches):
    from mirage_gsd.metrics.mirage import dcs_ccs

    rows, scenes = instance_statistics(test_batches, lambda batch: {})
    scores = dcs_rows(rows, scenes, draws=20)
    floor, truth, flat = (scores[k]["dcs"] for k in ("tilted_plane", "ground_truth", "ground_truth_plane"))
    assert scores["ground_truth"]["scenes"] == len(set(scenes)) >= 2
    assert flat == pytest.approx(floor, rel=0.25)  # the ROI's true plane scores the metric's floor
    assert math.isfinite(truth)
    assert truth >= 0.9 * flat
    # the old rule: crop ground truth upsampled nearest-neighbour from a coarse view is a staircase
    batch = test_batches[0]
    full = 1.0 / batch["full_depth"].double()
    coarse = torch.nn.functional.interpolate(1.0 / batch["crop_depth"].double(), scale_factor=0.25, mode="area")
    stairs = torch.nn.functional.interpolate(coarse, size=VIEW, mode="nearest")
    full_in_crop = G.resample_to_crop(full, batch["crop_box"].double(), batch["image_size"].double(), VIEW)
    assert float(dcs_ccs(full_in_crop, stairs, batch["crop_roi"])["dcs"]) > 2 * flat


def test_relief_gain_is_one_for_the_truth_zero_without_objects_and_half_for_half(crop_world):
    data = load_world_views(crop_world, size=VIEW)
    report = evaluate_world({}, data, draws=50)
    truth, oracle = report["ground_truth"], report["no_object_oracle"]
    assert truth["relief_gain"] == pytest.approx(1.0, abs=1e-6)
    assert truth["relief_corr"] == pytest.approx(1.0, abs=1e-6)
    assert abs(oracle["relief_gain"]) < 1e-6
    # seeing no object costs AbsRel on the painted objects' own pixels; the perfect model pays none
    assert truth["object_absrel"] < 1e-5
    assert oracle["object_absrel"] > 0.01
    assert oracle["ci95"]["object_absrel"][0] <= oracle["object_absrel"] <= oracle["ci95"]["object_absrel"][1]
    # half the relief over the flat ground, any scale and shift: gain 0.5, correlation 1
    flat, twin = data["paint_disparity"], data["twin_disparity"]
    half = dict(reference_predictions(data)["ground_truth"], twin=3.0 * (flat + 0.5 * (twin - flat)) + 2.0)
    values = figures(entry_statistics(half, data), np.arange(len(data["keys"])))
    assert values["relief_gain"] == pytest.approx(0.5, abs=1e-4)
    assert values["relief_corr"] == pytest.approx(1.0, abs=1e-4)


def test_probe_prints_the_reference_rows(crop_world, tmp_path):
    from mirage_gsd.benchmark.probe import run_probe

    models = tmp_path / "models.yaml"
    models.write_text("- {name: truth, kind: ground_truth}\n- {name: truth_plane, kind: ground_truth, args: {plane: true}}\n")
    result = run_probe(ensure_manifest(crop_world), models, tmp_path / "probe", size=VIEW, panels=0,
                       write_truth=write_truth_predictions)
    rows = {m["name"]: m for m in result["models"]}
    assert rows["truth"]["n"] == rows["truth_plane"]["n"] > 0
    assert rows["truth_plane"]["scores"]["ccs"] < rows["truth"]["scores"]["ccs"]  # the plane has no relief to clamp
    assert (tmp_path / "probe" / "cache" / "truth_plane" / "full").is_dir()


def test_study_report_scores_the_world_at_the_test_loops_view_size(crop_world, tmp_path):
    import json
    import warnings
    from types import SimpleNamespace

    from mirage_gsd.callbacks.study_report import StudyReport
    from mirage_gsd.gsd.data.datamodule import MirageDataModule

    datamodule = MirageDataModule(root=str(crop_world / "scenes"), manifest=str(ensure_manifest(crop_world)),
                                  full_size=VIEW, crop_size=VIEW, batch_size=8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        datamodule.setup("test")

    class Shading(torch.nn.Module):
        output = "disparity"

        def forward(self, images):
            return 1.0 + images.mean(1, keepdim=True)

    net = Shading()
    module = SimpleNamespace(teacher=net, student=net, last_results={})
    trainer = SimpleNamespace(datamodule=datamodule, log_dir=None, default_root_dir=str(tmp_path))
    StudyReport(str(crop_world), out=str(tmp_path)).on_test_end(trainer, module)
    report = json.loads((tmp_path / "study_test.json").read_text())
    assert report["world_view_size"] == list(VIEW)  # not the 96x128 native render
    refs = report["reference_rows"]
    assert set(refs) == {"tilted_plane", "ground_truth", "ground_truth_plane"}
    assert refs["ground_truth_plane"]["dcs"] < refs["ground_truth"]["dcs"]  # the flat answer is flatter
