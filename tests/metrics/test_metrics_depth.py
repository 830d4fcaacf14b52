"""Ground-truth depth metrics: hand-made cases whose answers are worked out in the comments."""

import math

import pytest
import torch

from mirage_gsd.metrics.depth import DepthMetrics
from mirage_gsd.metrics.functional.depth import (
    align_least_squares,
    align_least_squares_disparity,
    align_median_mad,
    depth_metrics,
    disparity_metrics,
    masked_median,
    metric_keys,
    planarity_error,
    plane_residual,
    roi_plane_error,
)


def _map(rows):
    """A (1, 1, H, W) float64 map from nested lists."""
    return torch.tensor(rows, dtype=torch.float64)[None, None]


def _all(x):
    return torch.ones_like(x, dtype=torch.bool)


@pytest.fixture
def depth():
    torch.manual_seed(0)
    return 1.0 + 4.0 * torch.rand(2, 1, 6, 7, dtype=torch.float64)


# --------------------------------------------------------------------------- perfect predictions
@pytest.mark.parametrize("alignment", ["none", "lsq", "median_mad"])
def test_perfect_depth_prediction(depth, alignment):
    out = depth_metrics(depth.clone(), depth, _all(depth), alignment=alignment)
    assert set(out) == {"absrel", "rmse", "delta1"}
    for value in out.values():
        assert value.shape == (2,)
    torch.testing.assert_close(out["absrel"], torch.zeros(2, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(out["rmse"], torch.zeros(2, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(out["delta1"], torch.ones(2, dtype=torch.float64))


def test_affine_disparity_is_perfect_after_lsq_disparity(depth):
    disparity = 3.0 / depth + 0.2  # any affine map of the true disparity
    out = depth_metrics(disparity, depth, _all(depth), alignment="lsq_disparity")
    torch.testing.assert_close(out["absrel"], torch.zeros(2, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(out["delta1"], torch.ones(2, dtype=torch.float64))


# --------------------------------------------------------------------------- least squares
def test_lsq_recovers_known_scale_and_shift_per_sample(depth):
    # target = scale * pred + shift on the mask, with different coefficients per sample
    pred = torch.rand_like(depth)
    target = torch.stack([2.5 * pred[0] - 0.7, 0.5 * pred[1] + 3.0])
    mask = _all(depth)
    mask[:, :, 0, :] = False
    target[:, :, 0, :] = 1e6  # outliers outside the mask must not matter
    scale, shift = align_least_squares(pred, target, mask)
    torch.testing.assert_close(scale, torch.tensor([2.5, 0.5], dtype=torch.float64))
    torch.testing.assert_close(shift, torch.tensor([-0.7, 3.0], dtype=torch.float64))


def test_lsq_two_points_by_hand():
    # pred (0, 2) -> target (1, 5): the line through both points, scale 2, shift 1
    scale, shift = align_least_squares(_map([[0.0, 2.0]]), _map([[1.0, 5.0]]), torch.ones(1, 1, 1, 2, dtype=torch.bool))
    assert scale.item() == pytest.approx(2.0)
    assert shift.item() == pytest.approx(1.0)


def test_lsq_constant_prediction_and_empty_mask():
    pred, target = _map([[3.0, 3.0, 3.0]]), _map([[1.0, 2.0, 6.0]])
    scale, shift = align_least_squares(pred, target, _all(pred))
    assert scale.item() == 0.0
    assert shift.item() == pytest.approx(3.0)
    scale, shift = align_least_squares(pred, target, torch.zeros_like(pred, dtype=torch.bool))
    assert math.isnan(scale.item())
    assert math.isnan(shift.item())


def test_lsq_disparity_clamps_before_inversion():
    # fit pixels: disparity (1, 2) for depths (1, 0.5) -> scale 1, shift 0; the third pixel is
    # outside the fit and its disparity -4 is clamped to min_disparity 0.01 -> depth 100
    pred = _map([[1.0, 2.0, -4.0]])
    target = _map([[1.0, 0.5, 7.0]])
    fit = torch.tensor([[[[True, True, False]]]])
    aligned = align_least_squares_disparity(pred, target, fit, min_disparity=0.01)
    torch.testing.assert_close(aligned, _map([[1.0, 0.5, 100.0]]))


# --------------------------------------------------------------------------- hand-computed errors
def test_constant_overestimate_gives_absrel_and_rmse_by_hand():
    target = _map([[1.0, 2.0, 3.0, 4.0]])
    out = depth_metrics(1.1 * target, target, _all(target), alignment="none")
    assert out["absrel"].item() == pytest.approx(0.1)
    # errors 0.1, 0.2, 0.3, 0.4 -> sqrt((0.01 + 0.04 + 0.09 + 0.16) / 4) = sqrt(0.075)
    assert out["rmse"].item() == pytest.approx(math.sqrt(0.075))
    assert out["delta1"].item() == 1.0  # 1.1 < 1.25


def test_delta1_threshold_and_negative_prediction():
    target = _map([[2.0, 2.0, 2.0, 2.0]])
    # ratios 1.3 (out), 1/1.3 (out: t/p = 1.3), 1.2 (in), and a negative prediction (out)
    pred = _map([[2.6, 2.0 / 1.3, 2.4, -2.0]])
    out = depth_metrics(pred, target, _all(target), alignment="none")
    assert out["delta1"].item() == pytest.approx(0.25)


def test_invalid_and_nonpositive_targets_are_not_scored():
    target = _map([[2.0, 0.0, float("nan"), 4.0]])
    pred = _map([[2.2, 100.0, 100.0, 4.0]])
    valid = torch.tensor([[[[True, True, True, False]]]])
    out = depth_metrics(pred, target, valid, alignment="none")
    # only the first pixel counts: |2.2 - 2| / 2
    assert out["absrel"].item() == pytest.approx(0.1)


def test_roi_and_nonroi_split():
    target = _map([[1.0, 1.0, 1.0, 1.0]])
    pred = _map([[1.0, 1.0, 1.2, 1.4]])
    roi = torch.tensor([[[[False, False, True, True]]]])
    out = depth_metrics(pred, target, _all(target), roi=roi, alignment="none")
    assert out["absrel_roi"].item() == pytest.approx(0.3)
    assert out["absrel_nonroi"].item() == pytest.approx(0.0)
    assert out["absrel"].item() == pytest.approx(0.15)
    assert out["delta1_roi"].item() == pytest.approx(0.5)  # 1.2 in, 1.4 out


def test_empty_region_is_nan():
    target = _map([[1.0, 2.0]])
    out = depth_metrics(target, target, _all(target), roi=torch.zeros_like(target, dtype=torch.bool), alignment="none")
    assert math.isnan(out["absrel_roi"].item())
    assert out["absrel_nonroi"].item() == 0.0


# --------------------------------------------------------------------------- median / MAD
def test_median_mad_by_hand():
    # pred: median 2, MAD mean(|-2, -1, 0, 1, 8|) = 2.4; target: median 30, MAD 12
    # -> pred' = (p - 2) / 2.4 * 12 + 30 = 5 (p - 2) + 30
    pred = _map([[0.0, 1.0, 2.0, 3.0, 10.0]])
    target = _map([[10.0, 20.0, 30.0, 40.0, 50.0]])
    aligned = align_median_mad(pred, target, _all(pred))
    torch.testing.assert_close(aligned, _map([[20.0, 25.0, 30.0, 35.0, 70.0]]))


def test_median_mad_uses_only_the_fit_mask():
    # fit on the first three pixels: pred median 1, MAD 2/3; target median 20, MAD 20/3
    # -> pred' = (p - 1) * 10 + 20
    pred = _map([[0.0, 1.0, 2.0, 3.0, 10.0]])
    target = _map([[10.0, 20.0, 30.0, -5.0, 999.0]])
    fit = torch.tensor([[[[True, True, True, False, False]]]])
    aligned = align_median_mad(pred, target, fit)
    torch.testing.assert_close(aligned, _map([[10.0, 20.0, 30.0, 40.0, 110.0]]))


def test_masked_median_batched_lower_middle():
    values = torch.tensor([[5.0, 1.0, 3.0, 100.0], [4.0, 2.0, 8.0, 6.0]])
    mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    # sample 0: median of (5, 1, 3) = 3; sample 1: even count (2, 4, 6, 8) -> lower middle 4
    torch.testing.assert_close(masked_median(values, mask), torch.tensor([3.0, 4.0]))


# --------------------------------------------------------------------------- disparity protocol
def test_bad_thresholds_and_epe_on_hand_made_error_map():
    target = torch.full((1, 1, 4, 5), 10.0, dtype=torch.float64)
    errors = torch.zeros(20, dtype=torch.float64)
    errors[:3] = 4.0  # > 2, > 3
    errors[3:5] = 2.5  # > 2 only
    errors[5] = 6.0  # > 2, > 3, > 5
    errors[6] = 3.0  # > 2, exactly 3 is not > 3
    pred = target + errors.view(1, 1, 4, 5)
    out = disparity_metrics(pred, target, _all(target), alignment="none")
    assert out["bad2"].item() == pytest.approx(35.0)  # 7 / 20
    assert out["bad3"].item() == pytest.approx(20.0)  # 4 / 20
    assert out["bad5"].item() == pytest.approx(5.0)  # 1 / 20
    assert out["epe"].item() == pytest.approx(26.0 / 20.0)  # (12 + 5 + 6 + 3) / 20


def test_3dvi_alignment_fits_on_non_illusion_pixels():
    # non-illusion row: pred = 2 t + 5 -> median 65, MAD 24 vs target median 30, MAD 12,
    # so aligned = (p - 65) / 2 + 30: exact there; the illusion row carries a +10 bump in pred,
    # i.e. +5 px after alignment at one of its five pixels
    target = _map([[10.0, 20.0, 30.0, 40.0, 50.0], [30.0, 30.0, 30.0, 30.0, 30.0]])
    pred = 2.0 * target + 5.0
    pred[0, 0, 1, 2] += 10.0
    roi = torch.zeros_like(target, dtype=torch.bool)
    roi[0, 0, 1] = True
    out = disparity_metrics(pred, target, _all(target), roi=roi)
    assert set(out) == set(metric_keys("disparity", with_roi=True))
    assert out["epe_nonroi"].item() == pytest.approx(0.0, abs=1e-12)
    assert out["epe_roi"].item() == pytest.approx(1.0)
    assert out["epe"].item() == pytest.approx(0.5)
    assert out["bad3_roi"].item() == pytest.approx(20.0)
    assert out["bad5_roi"].item() == pytest.approx(0.0)  # 5 is not > 5
    assert out["absrel_roi"].item() == pytest.approx(5.0 / 30.0 / 5.0)


# --------------------------------------------------------------------------- planarity
def test_plane_residual_is_zero_on_a_plane():
    rows, cols = torch.meshgrid(torch.arange(6.0), torch.arange(8.0), indexing="ij")
    plane = (2.0 * cols - 3.0 * rows + 1.0)[None, None].double()
    roi = torch.zeros_like(plane, dtype=torch.bool)
    roi[..., 1:5, 2:7] = True
    assert plane_residual(plane, roi).item() == pytest.approx(0.0, abs=1e-9)


def test_plane_residual_of_a_bump_by_hand():
    # a 3x3 ROI, zero but a centre value 1: by symmetry the plane is the mean 1/9;
    # residuals 8 x 1/9 and 8/9 -> mean (16/9) / 9 = 16/81
    bump = torch.zeros(1, 1, 5, 5, dtype=torch.float64)
    bump[0, 0, 2, 2] = 1.0
    roi = torch.zeros_like(bump, dtype=torch.bool)
    roi[..., 1:4, 1:4] = True
    assert plane_residual(bump, roi).item() == pytest.approx(16.0 / 81.0)
    assert planarity_error(bump, roi).item() == pytest.approx(16.0 / 81.0)


def test_roi_plane_error_zero_for_affine_copy_and_scale_free():
    rows, cols = torch.meshgrid(torch.arange(6.0), torch.arange(6.0), indexing="ij")
    target = (0.5 * rows + 1.0)[None, None].double()  # a ground plane in disparity
    roi = torch.zeros_like(target, dtype=torch.bool)
    roi[..., 2:5, 1:5] = True
    assert roi_plane_error(3.0 * target - 2.0, target, roi).item() == pytest.approx(0.0, abs=1e-9)
    bumped = target.clone()
    bumped[..., 3, 2:4] += 1.0
    error = roi_plane_error(bumped, target, roi)
    assert error.item() > 0.05
    # the same scene in other units scores the same
    assert roi_plane_error(10.0 * bumped, 10.0 * target, roi).item() == pytest.approx(error.item())
    assert planarity_error(bumped, roi, target=target).item() == pytest.approx(error.item())


# --------------------------------------------------------------------------- batching, checks
def test_batched_equals_one_sample_at_a_time(depth):
    torch.manual_seed(1)
    pred = depth * (1.0 + 0.2 * torch.rand_like(depth))
    roi = torch.rand_like(depth) > 0.5
    batched = depth_metrics(pred, depth, _all(depth), roi=roi, alignment="median_mad")
    for index in range(2):
        one = slice(index, index + 1)
        single = depth_metrics(pred[one], depth[one], _all(depth[one]), roi=roi[one], alignment="median_mad")
        for key, value in single.items():
            torch.testing.assert_close(batched[key][index : index + 1], value)


def test_shape_and_dtype_checks():
    good = torch.ones(1, 1, 3, 3)
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        depth_metrics(torch.ones(1, 3, 3), torch.ones(1, 3, 3), torch.ones(1, 3, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="bool"):
        depth_metrics(good, good, torch.ones(1, 1, 3, 3))
    with pytest.raises(ValueError, match="alignment"):
        depth_metrics(good, good, good.bool(), alignment="affine")
    # the one shape check (geometry.check_map) names the argument; metrics also ask for a float map
    with pytest.raises(ValueError, match=r"^target must be a float tensor, got torch.int64$"):
        depth_metrics(good, torch.ones(1, 1, 3, 3, dtype=torch.long), good.bool())
    with pytest.raises(ValueError, match=r"^pred must be a \(B, 1, H, W\) tensor, got list$"):
        depth_metrics([1.0], good, good.bool())


def test_an_empty_region_has_no_value_and_the_others_are_unchanged():
    # the metrics' masked mean is geometry's with empty=NaN: an empty ROI is NaN, the rest as before
    target = torch.tensor([[1.0, 2.0], [4.0, 8.0]])[None, None]
    pred = 1.5 * target
    roi = torch.zeros(1, 1, 2, 2, dtype=torch.bool)
    out = depth_metrics(pred, target, _all(target), roi=roi, alignment="none")
    assert math.isnan(out["absrel_roi"].item())
    assert out["absrel"].item() == pytest.approx(0.5)
    assert out["absrel_nonroi"].item() == pytest.approx(0.5)


# --------------------------------------------------------------------------- Metric
def test_depth_metric_accumulates_per_sample_means():
    target = _map([[1.0, 2.0], [4.0, 8.0]]).float()
    metric = DepthMetrics(alignment="none")
    metric.update(1.1 * target, target, _all(target))  # absrel 0.1
    metric.update(torch.cat([1.3 * target, target]), torch.cat([target, target]), _all(target).repeat(2, 1, 1, 1))  # 0.3, 0
    out = metric.compute()
    assert set(out) == {"absrel", "rmse", "delta1"}
    assert out["absrel"].item() == pytest.approx((0.1 + 0.3 + 0.0) / 3)
    assert out["delta1"].item() == pytest.approx((1.0 + 0.0 + 1.0) / 3)
    assert sum(v.numel() for v in metric.absrel) == 3  # per-sample state, catted on sync


def test_depth_metric_with_roi_skips_empty_regions_and_needs_roi():
    target = _map([[1.0, 1.0]]).float()
    metric = DepthMetrics(protocol="disparity", alignment="none", with_roi=True)
    roi = torch.tensor([[[[True, False]]]])
    metric.update(_map([[5.0, 1.0]]).float(), target, _all(target), roi=roi)  # roi error 4 px
    metric.update(target, target, _all(target), roi=torch.zeros_like(roi))  # roi empty: NaN, skipped
    out = metric.compute()
    assert out["epe_roi"].item() == pytest.approx(4.0)
    assert out["bad3_roi"].item() == pytest.approx(100.0)
    assert out["epe_nonroi"].item() == pytest.approx(0.0)
    assert out["epe"].item() == pytest.approx((2.0 + 0.0) / 2)
    with pytest.raises(ValueError, match="roi"):
        metric.update(target, target, _all(target))
