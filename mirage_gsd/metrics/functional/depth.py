"""Ground-truth depth and disparity metrics after scale/shift alignment.

Used by Mirage World (which has ground truth) and by the preservation benchmarks
(NYUv2/KITTI-style folders, the 3DVI disparity protocol). Pure tensor functions: maps are
``(B, 1, H, W)`` float, masks ``(B, 1, H, W)`` bool, every metric comes back per sample as a
``(B,)`` tensor so a caller can average it or a :class:`mirage_gsd.metrics.depth.DepthMetrics` can
cat-accumulate it. This module is the functional half (torch only).

Alignments (``alignment=``):

* ``"lsq"``: least-squares scale and shift of the prediction onto the target, in the target's
  space (closed-form 2x2 normal equations, batched).
* ``"lsq_disparity"``: Marigold's protocol for disparity-output models: the target depth is
  turned into disparity ``1/depth``, the prediction (a disparity) is fitted to it by least
  squares, the fitted disparity is clamped to ``>= min_disparity`` and turned back into depth.
* ``"median_mad"``: ``(pred - med_p) / mad_p * mad_t + med_t`` with the median and the mean
  absolute deviation from it, both taken over the fit mask (3DVI: non-illusion pixels).
* ``"none"``: the prediction is scored as it is (metric models).

Conventions: a pixel is scored only where ``valid`` holds and the target is finite and > 0.
A per-sample value over an empty region is NaN (and :class:`DepthMetrics` averages with
``nanmean``). Per-image values are averaged over images (the NYUv2/KITTI convention), so the
data-set RMSE is the mean of per-image RMSEs. Medians are torch's: the lower of the two middle
values for an even count.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mirage_gsd import geometry as G

__all__ = [
    "ALIGNMENTS",
    "DEPTH_METRIC_NAMES",
    "DISPARITY_METRIC_NAMES",
    "align_least_squares",
    "align_least_squares_disparity",
    "align_median_mad",
    "apply_scale_shift",
    "depth_metrics",
    "disparity_metrics",
    "masked_median",
    "metric_keys",
    "plane_residual",
    "planarity_error",
    "roi_plane_error",
]

ALIGNMENTS = ("lsq", "lsq_disparity", "median_mad", "none")
DEPTH_METRIC_NAMES = ("absrel", "rmse", "delta1")
DISPARITY_METRIC_NAMES = ("epe", "bad2", "bad3", "bad5", "absrel", "rmse", "delta1")
REGION_SUFFIXES = ("", "_roi", "_nonroi")
BAD_THRESHOLDS = {"bad2": 2.0, "bad3": 3.0, "bad5": 5.0}
DELTA1_THRESHOLD = 1.25
_MAD_FLOOR = 1e-8
#: what a metric over an empty region is (geometry.flat_masked_mean's ``empty``): no value
EMPTY_VALUE = float("nan")


# --------------------------------------------------------------------------- checks and reductions
def _check_mask(name: str, mask: Tensor, like: Tensor) -> None:
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor of shape {tuple(like.shape)}")
    if mask.shape != like.shape:
        raise ValueError(f"{name} must have shape {tuple(like.shape)}, got {tuple(mask.shape)}")


def masked_median(values: Tensor, mask: Tensor) -> Tensor:
    """Median of ``values`` over ``mask`` per sample: ``(B, ...)`` -> ``(B,)``; NaN where empty.

    Masked entries become NaN and ``torch.nanmedian`` skips them: one call for the batch, the
    lower middle value for an even count (torch's convention).

    Example:

    >>> values = torch.tensor([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 100.0]])
    >>> masked_median(values, torch.tensor([[True, True, True, True], [True, True, True, False]])).tolist()
    [2.0, 2.0]
    """
    nan = torch.full((), float("nan"), dtype=values.dtype, device=values.device)
    flat = torch.where(mask.flatten(1), values.flatten(1), nan)
    return torch.nanmedian(flat, dim=1).values


def _per_sample(x: Tensor) -> Tensor:
    return x.view(-1, 1, 1, 1)


# --------------------------------------------------------------------------- alignments
def align_least_squares(pred: Tensor, target: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Least-squares ``scale, shift`` minimising ``sum_mask (scale * pred + shift - target)^2``.

    Args:
        pred: ``(B, 1, H, W)`` prediction.
        target: ``(B, 1, H, W)`` target, in the space the fit is made in.
        mask: ``(B, 1, H, W)`` bool, pixels the fit uses.

    Returns:
        ``scale, shift``: ``(B,)`` each, in ``pred``'s dtype. The 2x2 normal equations are solved
        in closed form (centred, float64) for the whole batch. A constant prediction gets
        ``scale = 0, shift = mean(target)``; an empty mask gets NaN.

    Example:

    >>> pred = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 1, 2, 2)
    >>> scale, shift = align_least_squares(pred, 2 * pred + 1, torch.ones_like(pred, dtype=torch.bool))
    >>> print(round(float(scale), 4), round(float(shift), 4))
    2.0 1.0
    """
    G.check_map(pred, "pred", floating=True)
    G.check_map(target, "target", floating=True)
    _check_mask("mask", mask, pred)
    weight = mask.flatten(1).double()
    zero = torch.zeros((), dtype=torch.float64, device=pred.device)
    flat_pred = torch.where(mask.flatten(1), pred.flatten(1).double(), zero)
    flat_target = torch.where(mask.flatten(1), target.flatten(1).double(), zero)
    count = weight.sum(1)
    mean_pred = flat_pred.sum(1) / count.clamp_min(1)
    mean_target = flat_target.sum(1) / count.clamp_min(1)
    # centring keeps the normal equations well conditioned when depths sit far from zero
    centred_pred = (flat_pred - mean_pred[:, None]) * weight
    centred_target = (flat_target - mean_target[:, None]) * weight
    variance = (centred_pred * centred_pred).sum(1)
    covariance = (centred_pred * centred_target).sum(1)
    degenerate = variance <= 1e-12 * (flat_pred * flat_pred).sum(1)
    scale = torch.where(degenerate, zero, covariance / torch.where(degenerate, torch.ones_like(variance), variance))
    shift = mean_target - scale * mean_pred
    empty = count == 0
    nan = torch.full_like(scale, float("nan"))
    scale, shift = torch.where(empty, nan, scale), torch.where(empty, nan, shift)
    return scale.to(pred.dtype), shift.to(pred.dtype)


def apply_scale_shift(pred: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
    """``scale * pred + shift`` with per-sample ``(B,)`` coefficients; ``(B, 1, H, W)`` out."""
    G.check_map(pred, "pred", floating=True)
    return _per_sample(scale) * pred + _per_sample(shift)


def align_least_squares_disparity(
    pred: Tensor, target_depth: Tensor, mask: Tensor, min_disparity: float = 1e-3
) -> Tensor:
    """Marigold's ``least_square_disparity`` alignment: fit in disparity, score in depth.

    Args:
        pred: ``(B, 1, H, W)`` predicted (relative) disparity.
        target_depth: ``(B, 1, H, W)`` ground-truth depth.
        mask: ``(B, 1, H, W)`` bool; the fit uses ``mask & target_depth > 0 & pred > 0``.
        min_disparity: the fitted disparity is clamped to at least this (in ``1/target`` units,
            1e-3 = 1 km for metres, as in Marigold) before inversion.

    Returns:
        ``(B, 1, H, W)`` aligned depth ``1 / max(scale * pred + shift, min_disparity)``.
    """
    G.check_map(pred, "pred", floating=True)
    G.check_map(target_depth, "target_depth", floating=True)
    _check_mask("mask", mask, pred)
    positive_target = target_depth > 0
    target_disparity = torch.where(positive_target, 1.0 / torch.where(positive_target, target_depth, 1.0), 0.0)
    fit = mask & positive_target & (pred > 0)
    scale, shift = align_least_squares(pred, target_disparity, fit)
    aligned_disparity = apply_scale_shift(pred, scale, shift).clamp_min(min_disparity)
    return 1.0 / aligned_disparity


def align_median_mad(pred: Tensor, target: Tensor, fit_mask: Tensor) -> Tensor:
    """Median / mean-absolute-deviation alignment fitted on ``fit_mask``.

    ``pred' = (pred - med_p) / mad_p * mad_t + med_t`` where ``med`` is the median over
    ``fit_mask`` and ``mad`` the mean of ``|x - med|`` over ``fit_mask``, per sample. In the
    3DVI protocol ``fit_mask`` holds the non-illusion pixels, so a hallucinated bump cannot
    drag the alignment.

    Args:
        pred, target: ``(B, 1, H, W)``.
        fit_mask: ``(B, 1, H, W)`` bool.

    Returns:
        ``(B, 1, H, W)`` aligned prediction (NaN for a sample with an empty fit mask).

    Example: an affine copy of the target is mapped back onto it.

    >>> target = torch.tensor([10.0, 20.0, 30.0, 40.0]).view(1, 1, 2, 2)
    >>> align_median_mad(10 * target + 5, target, torch.ones_like(target, dtype=torch.bool)).flatten().tolist()
    [10.0, 20.0, 30.0, 40.0]
    """
    G.check_map(pred, "pred", floating=True)
    G.check_map(target, "target", floating=True)
    _check_mask("fit_mask", fit_mask, pred)
    median_pred = masked_median(pred, fit_mask)
    median_target = masked_median(target, fit_mask)
    fit = fit_mask.flatten(1)
    mad_pred = G.flat_masked_mean((pred - _per_sample(median_pred)).abs().flatten(1), fit, empty=EMPTY_VALUE)
    mad_target = G.flat_masked_mean((target - _per_sample(median_target)).abs().flatten(1), fit, empty=EMPTY_VALUE)
    # a constant prediction maps onto the target's median instead of dividing by zero
    normalised = (pred - _per_sample(median_pred)) / _per_sample(mad_pred.clamp_min(_MAD_FLOOR))
    return normalised * _per_sample(mad_target) + _per_sample(median_target)


def _align(pred: Tensor, target: Tensor, fit: Tensor, alignment: str, min_disparity: float) -> Tensor:
    if alignment == "lsq":
        return apply_scale_shift(pred, *align_least_squares(pred, target, fit))
    if alignment == "lsq_disparity":
        return align_least_squares_disparity(pred, target, fit, min_disparity=min_disparity)
    if alignment == "median_mad":
        return align_median_mad(pred, target, fit)
    if alignment == "none":
        return pred
    raise ValueError(f"unknown alignment {alignment!r}; expected one of {ALIGNMENTS}")


# --------------------------------------------------------------------------- metrics
def metric_keys(protocol: str = "depth", with_roi: bool = False) -> tuple[str, ...]:
    """Keys returned by :func:`depth_metrics` (``"depth"``) or :func:`disparity_metrics` (``"disparity"``)."""
    if protocol not in ("depth", "disparity"):
        raise ValueError(f"unknown protocol {protocol!r}; expected 'depth' or 'disparity'")
    names = DEPTH_METRIC_NAMES if protocol == "depth" else DISPARITY_METRIC_NAMES
    suffixes = REGION_SUFFIXES if with_roi else ("",)
    return tuple(f"{name}{suffix}" for suffix in suffixes for name in names)


def _scored_mask(target: Tensor, valid: Tensor) -> Tensor:
    return valid & torch.isfinite(target) & (target > 0)


def _regions(scored: Tensor, roi: Tensor | None) -> dict[str, Tensor]:
    if roi is None:
        return {"": scored}
    return {"": scored, "_roi": scored & roi, "_nonroi": scored & ~roi}


def _error_maps(aligned: Tensor, target: Tensor, names: tuple[str, ...]) -> dict[str, Tensor]:
    safe_target = torch.where(target > 0, target, torch.ones_like(target))
    error = aligned - target
    maps: dict[str, Tensor] = {}
    for name in names:
        if name == "absrel":
            maps[name] = error.abs() / safe_target
        elif name == "rmse":
            maps[name] = error * error
        elif name == "delta1":
            positive = aligned > 0
            safe_aligned = torch.where(positive, aligned, torch.ones_like(aligned))
            ratio = torch.maximum(safe_aligned / safe_target, safe_target / safe_aligned)
            # a non-positive prediction never counts as within the threshold
            maps[name] = (positive & (ratio < DELTA1_THRESHOLD)).to(aligned.dtype)
        elif name == "epe":
            maps[name] = error.abs()
        elif name in BAD_THRESHOLDS:
            maps[name] = (error.abs() > BAD_THRESHOLDS[name]).to(aligned.dtype) * 100.0
        else:
            raise ValueError(f"unknown metric {name!r}")
    return maps


def _region_metrics(
    aligned: Tensor, target: Tensor, scored: Tensor, roi: Tensor | None, names: tuple[str, ...]
) -> dict[str, Tensor]:
    maps = _error_maps(aligned, target, names)
    out: dict[str, Tensor] = {}
    for suffix, region in _regions(scored, roi).items():
        for name in names:
            value = G.flat_masked_mean(maps[name].flatten(1), region.flatten(1), empty=EMPTY_VALUE)
            out[f"{name}{suffix}"] = value.sqrt() if name == "rmse" else value
    return out


def depth_metrics(
    pred: Tensor,
    target: Tensor,
    valid: Tensor,
    roi: Tensor | None = None,
    alignment: str = "lsq",
    fit_mask: Tensor | None = None,
    depth_range: tuple[float, float] | None = None,
    min_disparity: float = 1e-3,
) -> dict[str, Tensor]:
    """AbsRel, RMSE and delta1 of ``pred`` against ground-truth depth, after alignment.

    Args:
        pred: ``(B, 1, H, W)`` prediction: depth for ``"lsq"``/``"median_mad"``/``"none"``,
            disparity for ``"lsq_disparity"``.
        target: ``(B, 1, H, W)`` ground-truth depth.
        valid: ``(B, 1, H, W)`` bool; scored pixels are ``valid & isfinite(target) & target > 0``.
        roi: optional ``(B, 1, H, W)`` bool; adds ``*_roi`` and ``*_nonroi`` keys.
        alignment: one of :data:`ALIGNMENTS`.
        fit_mask: optional ``(B, 1, H, W)`` bool restricting the alignment fit (always
            intersected with the scored pixels); default: all scored pixels.
        depth_range: optional ``(min, max)`` clamp of the aligned depth (Marigold clamps to the
            data set's range).
        min_disparity: floor of the fitted disparity for ``"lsq_disparity"``.

    Returns:
        ``{"absrel", "rmse", "delta1"}`` (+ ``_roi`` / ``_nonroi`` variants), each ``(B,)``.
        AbsRel = mean ``|p - t| / t``; RMSE = sqrt of mean ``(p - t)^2``; delta1 = share of
        pixels with ``max(p / t, t / p) < 1.25`` (a fraction in [0, 1]).

    Example: an affine copy is exact after the least-squares alignment; unaligned, 2.2 against
    2 is 10% off (within delta1's 1.25), 3 against 2 is 50% off (outside it).

    >>> target = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 1, 2, 2)
    >>> valid = torch.ones_like(target, dtype=torch.bool)
    >>> {name: round(float(value), 4) for name, value in depth_metrics(0.5 * target + 7, target, valid).items()}
    {'absrel': 0.0, 'rmse': 0.0, 'delta1': 1.0}
    >>> two = torch.full((1, 1, 2, 2), 2.0)
    >>> for guess in (2.2, 3.0):
    ...     metrics = depth_metrics(torch.full_like(two, guess), two, valid, alignment="none")
    ...     print({name: round(float(value), 4) for name, value in metrics.items()})
    {'absrel': 0.1, 'rmse': 0.2, 'delta1': 1.0}
    {'absrel': 0.5, 'rmse': 1.0, 'delta1': 0.0}
    """
    G.check_map(pred, "pred", floating=True)
    G.check_map(target, "target", floating=True)
    _check_mask("valid", valid, pred)
    if roi is not None:
        _check_mask("roi", roi, pred)
    scored = _scored_mask(target, valid)
    fit = scored
    if fit_mask is not None:
        _check_mask("fit_mask", fit_mask, pred)
        fit = scored & fit_mask
    aligned = _align(pred, target, fit, alignment, min_disparity)
    if depth_range is not None:
        aligned = aligned.clamp(depth_range[0], depth_range[1])
    return _region_metrics(aligned, target, scored, roi, DEPTH_METRIC_NAMES)


def disparity_metrics(
    pred_disp: Tensor,
    target_disp: Tensor,
    valid: Tensor,
    roi: Tensor | None = None,
    fit_mask: Tensor | None = None,
    alignment: str = "median_mad",
) -> dict[str, Tensor]:
    """The 3DVI protocol: disparity errors after median/MAD alignment on non-illusion pixels.

    Args:
        pred_disp: ``(B, 1, H, W)`` predicted disparity.
        target_disp: ``(B, 1, H, W)`` ground-truth disparity in pixels.
        valid: ``(B, 1, H, W)`` bool; scored pixels are ``valid & isfinite & target_disp > 0``.
        roi: optional ``(B, 1, H, W)`` bool illusion mask; adds ``*_roi`` / ``*_nonroi`` keys.
        fit_mask: pixels the alignment is fitted on; default: scored pixels outside ``roi``
            (all scored pixels without a roi).
        alignment: ``"median_mad"`` (the protocol), ``"lsq"`` or ``"none"``.

    Returns:
        ``epe`` (mean ``|p - t|``, px), ``bad2``/``bad3``/``bad5`` (percentage of pixels with
        ``|p - t|`` above 2/3/5 px), and ``absrel``, ``rmse``, ``delta1`` computed on the
        disparities themselves, over all / roi / non-roi pixels; each ``(B,)``.

    Example: every pixel 3 px off is a bad2 pixel and not (strictly) a bad3 one; relative to
    10, 20, 30 and 40 px that is 0.3, 0.15, 0.1 and 0.075, mean 0.1562, and only the first ratio
    (1.3) fails delta1.

    >>> target = torch.tensor([10.0, 20.0, 30.0, 40.0]).view(1, 1, 2, 2)
    >>> metrics = disparity_metrics(target + 3, target, torch.ones_like(target, dtype=torch.bool), alignment="none")
    >>> {name: round(float(value), 4) for name, value in metrics.items()}
    {'epe': 3.0, 'bad2': 100.0, 'bad3': 0.0, 'bad5': 0.0, 'absrel': 0.1562, 'rmse': 3.0, 'delta1': 0.75}
    """
    G.check_map(pred_disp, "pred_disp", floating=True)
    G.check_map(target_disp, "target_disp", floating=True)
    _check_mask("valid", valid, pred_disp)
    if alignment not in ("median_mad", "lsq", "none"):
        raise ValueError(f"disparity alignment must be 'median_mad', 'lsq' or 'none', got {alignment!r}")
    if roi is not None:
        _check_mask("roi", roi, pred_disp)
    scored = _scored_mask(target_disp, valid)
    if fit_mask is not None:
        _check_mask("fit_mask", fit_mask, pred_disp)
        fit = scored & fit_mask
    else:
        fit = scored & ~roi if roi is not None else scored
    aligned = _align(pred_disp, target_disp, fit, alignment, min_disparity=0.0)
    return _region_metrics(aligned, target_disp, scored, roi, DISPARITY_METRIC_NAMES)


# --------------------------------------------------------------------------- planarity
def _plane_design(height: int, width: int, device: torch.device) -> Tensor:
    # coordinates in [-1, 1] keep the 3x3 normal equations well conditioned at any size
    ys = torch.linspace(-1.0, 1.0, height, dtype=torch.float64, device=device)
    xs = torch.linspace(-1.0, 1.0, width, dtype=torch.float64, device=device)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x, grid_y, torch.ones_like(grid_x)], dim=-1).reshape(-1, 3)


def plane_residual(x: Tensor, roi: Tensor) -> Tensor:
    """Mean absolute residual of the least-squares plane ``a*u + b*v + c`` fitted to ``x`` on ``roi``.

    ``u, v`` are the column / row coordinates mapped to [-1, 1]. The 3x3 normal equations of
    the whole batch are solved with a pseudo-inverse (float64), so a degenerate ROI (one row of
    pixels) gets the minimum-norm plane instead of an error.

    Args:
        x: ``(B, 1, H, W)`` map (disparity is the natural space: a ground plane is affine there).
        roi: ``(B, 1, H, W)`` bool.

    Returns:
        ``(B,)`` mean ``|x - plane|`` over ``roi``, in ``x``'s units; 0 for a plane, NaN for an
        empty roi.

    Example: on a 2x2 map with one corner raised to 1 the best plane is ``(u + v + 1) / 4``,
    off by 1/4 at every pixel.

    >>> everywhere = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    >>> corner = torch.tensor([[0.0, 0.0], [0.0, 1.0]]).view(1, 1, 2, 2)
    >>> print(round(float(plane_residual(corner, everywhere)), 4))
    0.25
    >>> tilted = torch.tensor([[1.0, 3.0], [2.0, 4.0]]).view(1, 1, 2, 2)  # 1 + 2 col + row
    >>> print(round(float(plane_residual(tilted, everywhere)), 4))
    0.0
    """
    G.check_map(x, "x", floating=True)
    _check_mask("roi", roi, x)
    batch, _, height, width = x.shape
    design = _plane_design(height, width, x.device)  # (H*W, 3)
    weight = roi.flatten(1).double()  # (B, H*W)
    values = torch.where(roi.flatten(1), x.flatten(1).double(), torch.zeros((), dtype=torch.float64, device=x.device))
    normal = torch.einsum("bn,ni,nj->bij", weight, design, design)  # (B, 3, 3)
    rhs = torch.einsum("bn,ni,bn->bi", weight, design, values)  # (B, 3)
    coefficients = (torch.linalg.pinv(normal) @ rhs.unsqueeze(-1)).squeeze(-1)  # (B, 3)
    plane = coefficients @ design.T  # (B, H*W)
    residual = (values - plane).abs()
    return G.flat_masked_mean(residual.flatten(1), roi.flatten(1), empty=EMPTY_VALUE).to(x.dtype)


def _masked_range(x: Tensor, mask: Tensor) -> Tensor:
    flat_mask = mask.flatten(1)
    flat = x.flatten(1)
    high = torch.where(flat_mask, flat, torch.full_like(flat, float("-inf"))).amax(1)
    low = torch.where(flat_mask, flat, torch.full_like(flat, float("inf"))).amin(1)
    return torch.where(flat_mask.any(1), high - low, torch.full_like(high, float("nan")))


def roi_plane_error(pred: Tensor, target: Tensor, roi: Tensor, valid: Tensor | None = None) -> Tensor:
    """ROI error against the ground truth's own surface, relative to the target's ROI range.

    ``pred`` is aligned to ``target`` by least squares over the valid pixels (the whole image,
    so the ROI cannot pull the fit), then ``mean_roi |aligned - target| / (max_roi target -
    min_roi target)``. For an illusion painted on flat ground the target ROI is a plane, so
    this reads "how far the hallucinated relief strays from the true plane, in units of the
    plane's own depth span". The range is floored at 1e-6: a fronto-parallel target plane
    (zero span) gives huge values; use :func:`plane_residual` there.

    Args:
        pred, target: ``(B, 1, H, W)``, same space (both disparity, say).
        roi: ``(B, 1, H, W)`` bool.
        valid: optional ``(B, 1, H, W)`` bool for the fit and the ROI; default: finite target.

    Returns:
        ``(B,)``; NaN for an empty roi.
    """
    G.check_map(pred, "pred", floating=True)
    G.check_map(target, "target", floating=True)
    _check_mask("roi", roi, pred)
    scored = torch.isfinite(target)
    if valid is not None:
        _check_mask("valid", valid, pred)
        scored = scored & valid
    aligned = apply_scale_shift(pred, *align_least_squares(pred, target, scored))
    inside = roi & scored
    error = G.flat_masked_mean((aligned - target).abs().flatten(1), inside.flatten(1), empty=EMPTY_VALUE)
    return error / _masked_range(target, inside).clamp_min(1e-6)


def planarity_error(pred: Tensor, roi: Tensor, target: Tensor | None = None, valid: Tensor | None = None) -> Tensor:
    """ROI planarity: :func:`roi_plane_error` against ``target`` when given, else :func:`plane_residual`."""
    if target is None:
        return plane_residual(pred, roi)
    return roi_plane_error(pred, target, roi, valid=valid)
