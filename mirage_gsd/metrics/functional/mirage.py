"""Reference-free hallucination scores: DCS, CCS and background preservation (BG R^2).

Protocol (docs/design.md, "Scoring protocol"). Per instance, in the crop frame (h, w):
quantile-normalize the crop prediction and the full prediction resampled to the crop over the ROI,
take the second-order magnitude ``L``, then ``t`` = sum of the ceil(10%) largest ``L`` in the ROI
and ``mu`` = mean of the ``L`` values >= their 10% quantile. Over instances:

    DCS = ||mean_i t_i|| + mean_i ||t_i||,           t_i = (t_full, t_crop)
    CCS = |u . mean_i mu_i| + mean_i |u . mu_i|,      u = (1, -1) / sqrt(2)

Each score is available as a functional (``dcs_ccs``, ``background_preservation``) and as a
torchmetrics ``Metric`` that accumulates per-instance values (``dist_reduce_fx="cat"``) so it syncs
across ranks. Both go through the same ``instance_*`` / ``aggregate_*`` pair defined here.

This module is the functional half (torch only); the ``Metric`` classes (``DCSCCS``,
``BackgroundPreservation``) are in :mod:`mirage_gsd.metrics.mirage`, which is kept apart because
importing torchmetrics pulls in its text, audio and plot modules (transformers, matplotlib), which
made ``import mirage_gsd.benchmark.scoring`` 2-3x the cost of ``import torch`` (bench/import_time.py).
"""

from __future__ import annotations

import math

import torch

from mirage_gsd import geometry as G

MIN_ROI_PIXELS = 16
TOP_SHARE = 0.1
MEAN_QUANTILE = 0.1
_U = (1.0 / math.sqrt(2.0), -1.0 / math.sqrt(2.0))


# --- DCS / CCS -------------------------------------------------------------------------------


def _instance_dcs_ccs(full_in_crop: torch.Tensor, crop_pred: torch.Tensor, roi: torch.Tensor):
    """Per-instance ``top10sum`` (B, 2), ``mean10`` (B, 2) as [full, crop], and ``valid`` (B,)."""
    G.check_map(full_in_crop, "full_in_crop")
    G.check_map(crop_pred, "crop_pred")
    G.check_map(roi, "roi")
    if full_in_crop.shape != crop_pred.shape or roi.shape[-2:] != crop_pred.shape[-2:]:
        raise ValueError(
            f"full_in_crop {tuple(full_in_crop.shape)}, crop_pred {tuple(crop_pred.shape)} and roi "
            f"{tuple(roi.shape)} must share (B, 1, h, w)"
        )
    batch = crop_pred.shape[0]
    roi = roi > 0.5 if roi.dtype != torch.bool else roi
    views = torch.cat([full_in_crop, crop_pred])
    # float64 like the reference protocol: CCS is a small full-minus-crop difference, sensitive to
    # float32 rounding (resample in float64 too, see GSDModule._eval_step); MPS has no float64
    if views.device.type != "mps":
        views = views.double()
    masks = torch.cat([roi, roi])
    response = G.second_order(G.quantile_normalize(views, masks))
    top, mean = G.top_sum_and_upper_mean(response, masks, TOP_SHARE, MEAN_QUANTILE)
    valid = G.masked_count(roi) >= MIN_ROI_PIXELS
    return torch.stack([top[:batch], top[batch:]], 1), torch.stack([mean[:batch], mean[batch:]], 1), valid


def _aggregate_dcs_ccs(top10sum: torch.Tensor, mean10: torch.Tensor) -> dict[str, torch.Tensor]:
    """Scores from valid per-instance pairs (N, 2); NaN where N == 0."""
    u = torch.tensor(_U, dtype=mean10.dtype, device=mean10.device)
    n = top10sum.shape[0]
    if n == 0:
        nan = torch.tensor(float("nan"))
        return dict.fromkeys(("dcs", "d_cluster", "d_avg", "ccs", "D_cluster", "D_avg"), nan) | {"n": torch.tensor(0)}
    d_cluster = top10sum.mean(0).norm()
    d_avg = top10sum.norm(dim=1).mean()
    proj = mean10 @ u
    D_cluster = proj.mean().abs()
    D_avg = proj.abs().mean()
    return {
        "dcs": d_cluster + d_avg,
        "d_cluster": d_cluster,
        "d_avg": d_avg,
        "ccs": D_cluster + D_avg,
        "D_cluster": D_cluster,
        "D_avg": D_avg,
        "n": torch.tensor(n),
    }


def instance_dcs_ccs(full_in_crop: torch.Tensor, crop_pred: torch.Tensor, roi: torch.Tensor):
    """Per-instance statistics; see :func:`dcs_ccs`. Returns ``(top10sum, mean10, valid)``."""
    return _instance_dcs_ccs(full_in_crop, crop_pred, roi)


def dcs_ccs(full_in_crop: torch.Tensor, crop_pred: torch.Tensor, roi: torch.Tensor) -> dict[str, torch.Tensor]:
    """DCS, CCS and their components over a batch of instances.

    Args:
        full_in_crop: (B, 1, h, w) full-image prediction resampled to the crop
            (:func:`mirage_gsd.geometry.resample_to_crop`).
        crop_pred: (B, 1, h, w) prediction on the crop image.
        roi: (B, 1, h, w) ROI mask in the crop frame.
    Instances with fewer than 16 ROI pixels are skipped; ``"skipped"`` counts them.

    Example: a constant prediction has no relief to score; a 3x3 ROI is too small to count.

    >>> flat = torch.full((1, 1, 16, 16), 2.0)
    >>> roi = torch.zeros(1, 1, 16, 16, dtype=torch.bool)
    >>> roi[..., 4:12, 4:12] = True
    >>> scores = dcs_ccs(flat, flat, roi)
    >>> print(round(float(scores["dcs"]), 4), round(float(scores["ccs"]), 4), int(scores["n"]))
    0.0 0.0 1
    >>> small = torch.zeros_like(roi)
    >>> small[..., 6:9, 6:9] = True
    >>> print(int(dcs_ccs(flat, flat, small)["skipped"]))
    1
    """
    return aggregate_dcs_ccs(*_instance_dcs_ccs(full_in_crop, crop_pred, roi))


def aggregate_dcs_ccs(top10sum: torch.Tensor, mean10: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """The :func:`dcs_ccs` dict from accumulated per-instance ``(top10sum, mean10, valid)``
    ((N, 2), (N, 2), (N,), as :func:`instance_dcs_ccs` returns them); ``"skipped"`` counts the invalid.

    Example: ``t = (3, 4)`` and ``(0, 0)`` average to ``(1.5, 2)``, norm 2.5, and their norms 5 and 0
    to 2.5, so DCS = 5. ``mu = (1, 0)`` and ``(0, 1)`` project on ``u`` to ``+-1/sqrt(2)``: the cluster
    term cancels, the average keeps 0.7071. An invalid instance is left out and counted.

    >>> top10sum = torch.tensor([[3.0, 4.0], [0.0, 0.0], [9.0, 9.0]])
    >>> mean10 = torch.tensor([[1.0, 0.0], [0.0, 1.0], [9.0, 0.0]])
    >>> scores = aggregate_dcs_ccs(top10sum, mean10, torch.tensor([True, True, False]))
    >>> print(*(round(float(scores[key]), 4) for key in ("d_cluster", "d_avg", "dcs")))
    2.5 2.5 5.0
    >>> print(*(round(float(scores[key]), 4) for key in ("D_cluster", "D_avg", "ccs")))
    0.0 0.7071 0.7071
    >>> print(int(scores["n"]), int(scores["skipped"]))
    2 1
    """
    out = _aggregate_dcs_ccs(top10sum[valid], mean10[valid])
    out["skipped"] = (~valid).sum()
    return out


# --- background preservation -----------------------------------------------------------------


def instance_background(student: torch.Tensor, teacher: torch.Tensor, roi: torch.Tensor, margin: int = 4):
    """Per-instance BG R^2, Pearson r and MAE/IQR of ``student`` against ``teacher`` (B,) each.

    Background = outside the ROI dilated by ``margin`` px. The student is mapped onto the teacher
    by least squares with scale >= 0 and a shift, fitted and scored on background pixels.

    Example: an affine copy of the teacher keeps the background whole (R^2 = 1); a mirrored one
    cannot be mapped back with a scale >= 0 and explains none of it (R^2 = 0, Pearson r = -1).

    >>> teacher = torch.arange(32.0).repeat(32, 1)[None, None]
    >>> roi = torch.zeros(1, 1, 32, 32, dtype=torch.bool)
    >>> roi[..., 14:18, 14:18] = True
    >>> values, valid = instance_background(3 * teacher - 2, teacher, roi)
    >>> print(round(float(values["bg_r2"]), 4), round(float(values["bg_mae_iqr"]), 4), valid.tolist())
    1.0 0.0 [True]
    >>> values, _ = instance_background(-teacher, teacher, roi)
    >>> print(round(float(values["bg_r2"]), 4), round(float(values["bg_pearson"]), 4))
    0.0 -1.0
    """
    G.check_map(student, "student")
    G.check_map(teacher, "teacher")
    if student.shape != teacher.shape:
        raise ValueError(f"student {tuple(student.shape)} and teacher {tuple(teacher.shape)} differ")
    bg = G.background_mask(roi, margin)
    s_mean = G.masked_mean(student, bg)
    t_mean = G.masked_mean(teacher, bg)
    weight = bg.flatten(1).to(student.dtype)
    n = weight.sum(1).clamp_min(1.0)
    ds = (student.flatten(1) - s_mean[:, None]) * weight
    dt = (teacher.flatten(1) - t_mean[:, None]) * weight
    var_s = ds.square().sum(1) / n
    var_t = dt.square().sum(1) / n
    cov = (ds * dt).sum(1) / n
    scale = (cov / var_s.clamp_min(1e-12)).clamp_min(0.0)
    shift = t_mean - scale * s_mean
    fitted = student.flatten(1) * scale[:, None] + shift[:, None]
    residual = (teacher.flatten(1) - fitted) * weight
    ss_res = residual.square().sum(1)
    ss_tot = dt.square().sum(1)
    r2 = 1.0 - ss_res / ss_tot.clamp_min(1e-12)
    pearson = cov / (var_s.sqrt() * var_t.sqrt()).clamp_min(1e-12)
    iqr = G.masked_quantile(teacher, bg, [0.25, 0.75])
    mae_iqr = residual.abs().sum(1) / n / (iqr[:, 1] - iqr[:, 0]).clamp_min(1e-12)
    valid = (G.masked_count(bg) >= MIN_ROI_PIXELS) & (ss_tot > 1e-12)
    return {"bg_r2": r2, "bg_pearson": pearson, "bg_mae_iqr": mae_iqr}, valid


def aggregate_background(values: dict[str, torch.Tensor], valid: torch.Tensor) -> dict[str, torch.Tensor]:
    out = {k: (v[valid].mean() if valid.any() else torch.tensor(float("nan"))) for k, v in values.items()}
    out["bg_n"] = valid.sum()
    return out


def background_preservation(student: torch.Tensor, teacher: torch.Tensor, roi: torch.Tensor, margin: int = 4):
    """Mean BG R^2 (and Pearson r, MAE/IQR) over a batch; see :class:`BackgroundPreservation`.

    ``student``: (B, 1, h, w) student crop prediction; ``teacher``: (B, 1, h, w) teacher full
    prediction resampled to the crop; ``roi``: (B, 1, h, w).
    """
    values, valid = instance_background(student, teacher, roi, margin)
    return aggregate_background(values, valid)
