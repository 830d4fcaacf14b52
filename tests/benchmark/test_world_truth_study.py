"""The world study's additions to a variant's report: the ROI border band's part of DCS, scored
like the metric, and the report's bootstrap selectivity in the study table's keys."""

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.benchmark.world_truth import bootstrap
from mirage_gsd.benchmark.world_truth.study import (
    border_band_rows,
    border_band_share,
    dcs_of_top_sums,
    study_selectivity,
)
from mirage_gsd.metrics.functional import dcs_ccs, instance_dcs_ccs

H, W = 40, 48


def _roi(batch=1):
    roi = torch.zeros(batch, 1, H, W)
    roi[..., 8:32, 10:38] = 1.0
    return roi


def test_top_sums_and_dcs_are_the_metrics_own():
    torch.manual_seed(0)
    full, crop = torch.rand(3, 1, H, W), torch.rand(3, 1, H, W)
    roi = _roi(3)
    out = border_band_share(full, crop, roi)
    top10sum, _, valid = instance_dcs_ccs(full, crop, roi)
    torch.testing.assert_close(out["t"], top10sum.double())
    assert out["valid"].tolist() == valid.tolist()
    assert dcs_of_top_sums(out["t"].numpy()) == pytest.approx(float(dcs_ccs(full, crop, roi)["dcs"]), rel=1e-9)
    assert ((out["t_band"] >= 0) & (out["t_band"] <= out["t"] + 1e-12)).all()


def test_a_bump_in_the_middle_has_no_band_share_and_a_step_at_the_edge_has_most_of_it():
    roi = _roi()
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    bump = torch.exp(-((ys - 20.0) ** 2 + (xs - 24.0) ** 2) / 8.0).view(1, 1, H, W)  # 12+ px from the ROI's edge
    middle = border_band_share(bump, bump, roi)
    assert middle["t"].min() > 0
    assert middle["t_band"].abs().max() == 0
    # a one-pixel rim raised at the ROI's edge: the curvature sits on the band
    inner = torch.zeros_like(roi)
    inner[..., 9:31, 11:37] = 1.0
    rim = roi - inner
    edge = border_band_share(rim, rim, roi)
    assert (edge["t_band"] / edge["t"]).min() > 0.5


def test_band_rows_score_teacher_student_and_ground_truth_like_the_metric():
    torch.manual_seed(0)
    roi = _roi(2)
    depth = 1.0 + torch.rand(2, 1, H, W)
    batch = {"full": torch.rand(2, 3, H, W), "crop": torch.rand(2, 3, H, W), "crop_roi": roi, "full_depth": depth,
             "crop_box": torch.tensor([[3.0, 2.0, W - 5.0, H - 4.0]] * 2),
             "image_size": torch.tensor([[W, H]] * 2, dtype=torch.float)}
    # the student answers at half the crop's size: its crop map is resized to the crop view, as scored
    nets = {"teacher": lambda x: x[:, :1] + 1.0,
            "student": lambda x: torch.nn.functional.avg_pool2d(x[:, 1:2] + 1.0, 2)}
    rows = border_band_rows([batch], nets)
    assert set(rows) == {"teacher", "student", "ground_truth"}

    def in_crop(full):  # the protocol's resampling of a full view into the crop box
        return G.resample_to_crop(full.double(), batch["crop_box"].double(), batch["image_size"].double(), (H, W))

    truth = in_crop(1.0 / depth)  # ground truth: both views from the full render
    student_crop = torch.nn.functional.interpolate(nets["student"](batch["crop"]).double(), (H, W), mode="bilinear")
    for who, (full, crop) in {"teacher": (in_crop(nets["teacher"](batch["full"])), nets["teacher"](batch["crop"])),
                              "student": (in_crop(nets["student"](batch["full"])), student_crop),
                              "ground_truth": (truth, truth)}.items():
        expected = dcs_ccs(full, crop.double(), roi)
        assert rows[who]["dcs"] == pytest.approx(float(expected["dcs"]), rel=1e-6), who
        assert rows[who]["ccs"] == pytest.approx(float(expected["ccs"]), rel=1e-6, abs=1e-12), who


STAT_KEYS = ("e_paint", "e_twin", "e_flat", "e_paint_in", "e_twin_in", "roi_gt_absrel", "real_absrel",
             "object_absrel", "s_pt", "s_tt", "s_pp", "s_p", "s_t", "s_n")


def _world(paint_factor, twin_factor, n=30, seed=0, paint_noise=None, draws=200):
    """The world report's bootstrap over per-scene stats where the student scales the teacher's
    ROI energies by ``paint_factor`` on paintings and ``twin_factor`` on twins."""
    rng = np.random.default_rng(seed)
    teacher = {key: np.ones(n) for key in STAT_KEYS}
    teacher["e_paint"], teacher["e_twin"] = rng.uniform(1, 2, n), rng.uniform(1, 2, n)
    student = dict(teacher)
    student["e_paint"] = paint_factor * teacher["e_paint"] * (1.0 if paint_noise is None else paint_noise)
    student["e_twin"] = twin_factor * teacher["e_twin"]
    return bootstrap({"teacher": teacher, "student": student}, draws=draws)


def test_study_selectivity_of_a_uniform_scaling_is_exact():
    out = study_selectivity(_world(0.4, 0.9), 200)
    assert out["paint_drop_pct"] == pytest.approx(60.0)
    assert out["twin_drop_pct"] == pytest.approx(10.0)
    assert out["selectivity_pp"] == pytest.approx(50.0)
    assert out["selectivity_ci95"] == pytest.approx([50.0, 50.0])
    assert out["scenes"] == 30
    assert out["draws"] == 200


def test_bootstrap_interval_widens_with_scene_noise_and_holds_the_estimate():
    noise = np.random.default_rng(1).uniform(0.2, 1.8, 30)
    out = study_selectivity(_world(0.5, 0.5, paint_noise=noise, draws=500), 500)
    low, high = out["selectivity_ci95"]
    assert low < out["selectivity_pp"] < high
    assert high - low > 5.0
