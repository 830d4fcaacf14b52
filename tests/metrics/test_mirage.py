"""DCS/CCS as a functional and as a torchmetrics Metric: per-instance statistics from the rule text,
two halves equal one call and the functional, reset, mixed crop sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mirage_gsd.metrics.mirage import DCSCCS, dcs_ccs, instance_dcs_ccs

from _mirage_reference import SCORE_KEYS, aggregate, assert_scores

torch.set_num_threads(1)


def protocol_instance(full_in_crop: np.ndarray, crop_pred: np.ndarray, roi: np.ndarray):
    """(top10sum, mean10) as [full, crop] for one instance, from the rule text, in numpy."""
    stats = []
    for view in (full_in_crop, crop_pred):
        q1, q99 = np.quantile(view[roi], [0.01, 0.99])
        normalized = np.clip((view - q1) / (q99 - q1 + 1e-6), 0, 1) if roi.sum() >= 32 else np.zeros_like(view)
        padded = np.pad(normalized, 1, mode="edge")
        dxx = padded[1:-1, 2:] - 2 * normalized + padded[1:-1, :-2]
        dyy = padded[2:, 1:-1] - 2 * normalized + padded[:-2, 1:-1]
        response = np.sqrt(dxx**2 + dyy**2 + 1e-12)[roi]
        top = np.sort(response)[::-1][: math.ceil(0.1 * response.size)].sum()
        mean = response[response >= np.quantile(response, 0.1)].mean()
        stats.append((top, mean))
    return [stats[0][0], stats[1][0]], [stats[0][1], stats[1][1]]


def synthetic_batch(batch=6, height=20, width=24, seed=0):
    """Smooth-ish random views and rectangle ROIs; the last instance has a 3x3 ROI (< 16 px)."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width] / 10.0
    full, crop, roi = [], [], np.zeros((batch, height, width), bool)
    for i in range(batch):
        bump = rng.normal(size=3)
        full.append(bump[0] * xs + bump[1] * ys**2 + 0.1 * rng.normal(size=(height, width)))
        crop.append(bump[2] * np.sin(3 * xs) + 0.1 * rng.normal(size=(height, width)))
        x1, y1 = rng.integers(0, 8), rng.integers(0, 6)
        roi[i, y1 : y1 + 10 + i, x1 : x1 + 12] = True
    roi[-1] = False
    roi[-1, 5:8, 5:8] = True
    as_tensor = lambda a: torch.from_numpy(np.asarray(a, np.float32))[:, None]
    return as_tensor(full), as_tensor(crop), torch.from_numpy(roi)[:, None]


def test_instance_statistics_follow_the_protocol():
    full, crop, roi = synthetic_batch()
    tops, means, valid = instance_dcs_ccs(full, crop, roi)
    assert tops.shape == means.shape == (6, 2)
    assert valid.tolist() == [True] * 5 + [False]
    for i in range(5):
        top, mean = protocol_instance(full[i, 0].double().numpy(), crop[i, 0].double().numpy(), roi[i, 0].numpy())
        assert tops[i].tolist() == pytest.approx(top, rel=1e-4)
        assert means[i].tolist() == pytest.approx(mean, rel=1e-4)


def _as_floats(result: dict) -> dict:
    return {k: float(v) for k, v in result.items()}


def test_metric_in_two_halves_equals_one_call_and_the_functional():
    full, crop, roi = synthetic_batch()
    whole = DCSCCS()
    whole.update(full, crop, roi)
    halves = DCSCCS()
    halves.update(full[:3], crop[:3], roi[:3])
    halves.update(full[3:], crop[3:], roi[3:])
    one, two, functional = _as_floats(whole.compute()), _as_floats(halves.compute()), _as_floats(dcs_ccs(full, crop, roi))
    for key in (*SCORE_KEYS, "n", "skipped"):
        assert two[key] == pytest.approx(one[key], rel=1e-6), key
        assert functional[key] == pytest.approx(one[key], rel=1e-6), key
    assert (one["n"], one["skipped"]) == (5, 1)

    tops, means, valid = instance_dcs_ccs(full, crop, roi)
    assert_scores(one, aggregate(tops[valid].double().numpy(), means[valid].double().numpy()))


def test_metric_reset_and_mixed_crop_sizes():
    full, crop, roi = synthetic_batch()
    metric = DCSCCS()
    metric.update(full, crop, roi)
    metric.reset()
    metric.update(full[:2], crop[:2], roi[:2])
    after_reset, fresh = _as_floats(metric.compute()), _as_floats(dcs_ccs(full[:2], crop[:2], roi[:2]))
    for key in (*SCORE_KEYS, "n", "skipped"):
        assert after_reset[key] == pytest.approx(fresh[key], rel=1e-6), key

    # instances of another crop size accumulate alongside (state is per instance, not per pixel)
    other_full, other_crop, other_roi = synthetic_batch(batch=3, height=15, width=18, seed=1)
    metric.update(other_full[:2], other_crop[:2], other_roi[:2])
    tops = torch.cat([instance_dcs_ccs(full[:2], crop[:2], roi[:2])[0], instance_dcs_ccs(other_full[:2], other_crop[:2], other_roi[:2])[0]])
    means = torch.cat([instance_dcs_ccs(full[:2], crop[:2], roi[:2])[1], instance_dcs_ccs(other_full[:2], other_crop[:2], other_roi[:2])[1]])
    result = _as_floats(metric.compute())
    assert result["n"] == 4
    assert_scores(result, aggregate(tops.double().numpy(), means.double().numpy()))
