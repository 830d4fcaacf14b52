"""Masked reductions over ``(B, 1, H, W)`` maps: means, spreads, quantiles, top shares, batched by sorting."""

from __future__ import annotations

import numpy as np
import torch

from mirage_gsd.geometry import checks  # host_reads_are_free looked up there, so a test can switch it
from mirage_gsd.geometry.checks import as_bool, check_map


def masked_count(mask: torch.Tensor) -> torch.Tensor:
    """Number of mask pixels per sample: (B, 1, H, W) -> (B,)."""
    check_map(mask, "mask")
    return as_bool(mask).flatten(1).sum(1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor, empty: float = 0.0) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` per sample: (B, 1, H, W) -> (B,); ``empty`` where the mask is empty
    (:func:`flat_masked_mean` after the shape check)."""
    check_map(x, "x")
    check_map(mask, "mask")
    return flat_masked_mean(x.flatten(1), mask.flatten(1), empty)


def flat_masked_mean(values: torch.Tensor, mask: torch.Tensor, empty: float = 0.0) -> torch.Tensor:
    """The one masked mean: ``values`` and ``mask`` (B, N) -> (B,), ``empty`` where the mask is empty.

    Losses keep the default 0 (an empty region adds nothing), metrics pass ``empty=float("nan")``
    (an empty region has no value). Values outside the mask never reach the sum, not even a NaN
    or inf there: ``[1, 2, nan]`` over ``[1, 1, 0]`` is 1.5, an empty row 0 by default.

    >>> values, mask = torch.tensor([[1.0, 2.0, float("nan")], [5.0, 6.0, 7.0]]), torch.tensor([[1, 1, 0], [0, 0, 0]])
    >>> flat_masked_mean(values, mask).tolist()
    [1.5, 0.0]
    """
    if values.shape != mask.shape or values.ndim != 2:
        raise ValueError(f"values and mask must both be (B, N), got {tuple(values.shape)} and {tuple(mask.shape)}")
    inside = as_bool(mask)
    total = torch.where(inside, values, torch.zeros((), dtype=values.dtype, device=values.device)).sum(1)
    count = inside.sum(1)
    mean = total / count.clamp_min(1).to(values.dtype)
    return mean if empty == 0.0 else torch.where(count > 0, mean, torch.full_like(mean, empty))


def masked_std(x: torch.Tensor, mask: torch.Tensor, mean: torch.Tensor | None = None) -> torch.Tensor:
    """Population std of ``x`` over ``mask`` per sample: (B, 1, H, W) -> (B,)."""
    check_map(mask, "mask")
    mean = masked_mean(x, mask) if mean is None else mean
    weight = as_bool(mask).to(x.dtype).flatten(1)
    var = ((x.flatten(1) - mean[:, None]).square() * weight).sum(1) / weight.sum(1).clamp_min(1.0)
    return var.sqrt()


def _sorted_masked(x: torch.Tensor, mask: torch.Tensor, descending: bool = False):
    """Values of ``x`` over ``mask`` sorted per sample, masked entries last; and counts (B,)."""
    check_map(x, "x")
    check_map(mask, "mask")
    keep = as_bool(mask).flatten(1)
    fill = -torch.inf if descending else torch.inf
    if checks.host_reads_are_free(x) and not x.requires_grad:
        # numpy's SIMD sort is an order of magnitude faster than torch's on the CPU, and sorting
        # only the masked pixels halves the work; reading the counts costs no device sync there.
        flat, keep_np = x.detach().flatten(1).numpy(), keep.numpy()
        count = torch.from_numpy(np.count_nonzero(keep_np, axis=1).astype(np.int64))
        width = max(int(count.max()), 1) if flat.shape[0] else 1
        values = np.full((flat.shape[0], width), fill, dtype=flat.dtype)
        for i in range(flat.shape[0]):
            row = np.sort(flat[i][keep_np[i]])
            values[i, : row.size] = row[::-1] if descending else row
        return torch.from_numpy(values), count
    values = torch.where(keep, x.flatten(1), torch.full_like(x.flatten(1), fill))
    return values.sort(dim=1, descending=descending).values, keep.sum(1)


def _quantiles_of_sorted(values: torch.Tensor, count: torch.Tensor, q: list[float]) -> torch.Tensor:
    """Linear-interpolation quantiles (numpy's default) of ascending ``values`` (B, N) -> (B, Q)."""
    last = (count - 1).clamp_min(0).to(torch.float64)
    # Positions in float64 whatever the data: a float32 q = 0.1 puts 10% of 5041 just past an
    # element and drops it from ">= quantile" sets.
    # products with Python floats, not a tensor made from the list: that would be a host-to-device copy
    pos = torch.stack([last * share for share in q], 1)
    lo = pos.floor().long()
    hi = pos.ceil().long()
    frac = (pos - lo.to(torch.float64)).to(values.dtype)
    v_lo = values.gather(1, lo)
    v_hi = values.gather(1, hi)
    out = v_lo + (v_hi - v_lo) * frac
    return torch.where(count[:, None] > 0, out, torch.zeros_like(out))


def sample_quantiles(values: torch.Tensor, valid: torch.Tensor, q: list[float]) -> torch.Tensor:
    """Per-row quantiles (linear interpolation) of list values (B, N) where ``valid`` -> (B, Q);
    the :func:`masked_quantile` of a pixel list (:func:`mask_samples`), zeros for an empty row."""
    ordered = torch.where(valid, values, torch.full_like(values, torch.inf)).sort(1).values
    return _quantiles_of_sorted(ordered, valid.sum(1), q)


def masked_quantile(x: torch.Tensor, mask: torch.Tensor, q: float | list[float]) -> torch.Tensor:
    """Per-sample quantiles of ``x`` over ``mask`` (linear interpolation): (B, 1, H, W) -> (B, Q).

    Samples with an empty mask get zeros.
    """
    values, count = _sorted_masked(x, mask)
    return _quantiles_of_sorted(values, count, q if isinstance(q, (list, tuple)) else [q])


def top_share_sum(x: torch.Tensor, mask: torch.Tensor, share: float = 0.1) -> torch.Tensor:
    """Sum of the ``ceil(share * n)`` largest values of ``x`` over ``mask``: (B, 1, H, W) -> (B,)."""
    return top_sum_and_upper_mean(x, mask, share, None)[0]


def mean_above_quantile(x: torch.Tensor, mask: torch.Tensor, q: float = 0.9) -> torch.Tensor:
    """Mean of the values of ``x`` over ``mask`` that are >= their ``q`` quantile: -> (B,)."""
    return top_sum_and_upper_mean(x, mask, None, q)[1]


def top_sum_and_upper_mean(
    x: torch.Tensor, mask: torch.Tensor, share: float | None = 0.1, q: float | None = 0.1
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Both reductions of the scores from one sort of the masked values: -> ((B,), (B,)).

    ``top``: sum of the ``ceil(share * n)`` largest values; ``upper_mean``: mean of the values
    >= their ``q`` quantile (linear interpolation). Either is ``None`` when its argument is.
    """
    values, count = _sorted_masked(x, mask)
    finite = torch.where(torch.isfinite(values), values, torch.zeros_like(values))
    csum = torch.cat([torch.zeros_like(finite[:, :1]), finite.cumsum(1)], 1)  # csum[:, i] = sum of first i
    total = csum.gather(1, count[:, None])[:, 0]
    top = upper_mean = None
    if share is not None:
        k = torch.ceil(count.to(torch.float64) * share).long()
        top = total - csum.gather(1, (count - k)[:, None])[:, 0]
    if q is not None:
        threshold = _quantiles_of_sorted(values, count, [q])
        first = torch.searchsorted(values, threshold.contiguous(), right=False)[:, 0].clamp_max(count)
        upper = total - csum.gather(1, first[:, None])[:, 0]
        upper_mean = upper / (count - first).clamp_min(1).to(x.dtype)
    return top, upper_mean


def quantile_normalize(
    x: torch.Tensor, mask: torch.Tensor, low: float = 0.01, high: float = 0.99, eps: float = 1e-6, min_pixels: int = 32
) -> torch.Tensor:
    """``(x - q_low) / (q_high - q_low + eps)`` clamped to [0, 1], quantiles over ``mask``.

    ``x``, ``mask``: (B, 1, H, W) -> (B, 1, H, W). Samples with fewer than ``min_pixels`` mask
    pixels are all zeros. A constant map normalizes to zeros:

    >>> print(float(quantile_normalize(torch.full((1, 1, 8, 8), 3.0), torch.ones(1, 1, 8, 8)).abs().max()))
    0.0
    """
    qs = masked_quantile(x, mask, [low, high])
    q_low, q_high = qs[:, 0].view(-1, 1, 1, 1), qs[:, 1].view(-1, 1, 1, 1)
    out = ((x - q_low) / (q_high - q_low + eps)).clamp(0.0, 1.0)
    enough = (masked_count(mask) >= min_pixels).view(-1, 1, 1, 1)
    return torch.where(enough, out, torch.zeros_like(out))
