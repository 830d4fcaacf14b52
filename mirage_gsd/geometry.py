"""Pure tensor ops behind the scores and the loss.

Every function takes and returns tensors, batched as ``(B, 1, H, W)`` maps with ``(B, 1, H, W)``
masks (bool or {0, 1} float), does no I/O and keeps no state. Per-sample reductions over masked
pixels are done by sorting with the masked-out entries pushed to the end, so a batch needs no
per-sample Python loop and no host sync.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

EPS_L = 1e-12


def check_map(x: torch.Tensor, name: str = "input", floating: bool = False) -> None:
    """The one shape check of a map: raise a ``ValueError`` naming ``name`` unless ``x`` is a
    ``(B, 1, H, W)`` tensor (and, with ``floating``, of a floating dtype, as metrics require)."""
    if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 1:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (B, 1, H, W) tensor, got {shape}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name} must be a float tensor, got {x.dtype}")


def _as_bool(mask: torch.Tensor) -> torch.Tensor:
    if mask.dtype == torch.bool:
        return mask
    if mask.is_contiguous():  # the same comparison, about twice as fast on a flat view
        return (mask.view(-1) > 0.5).view(mask.shape)
    return mask > 0.5


def mask_to_bool(mask: torch.Tensor) -> torch.Tensor:
    """A mask as bool (nonzero = ``> 0.5`` for float masks), any shape."""
    return _as_bool(mask)


def mask_to_float(mask: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """A mask (bool, or > 0.5) as {0, 1} ``dtype``, any shape; through a uint8 view, which converts
    about 3x faster than a bool tensor's ``.to``."""
    return _as_bool(mask).view(torch.uint8).to(dtype)


def _host_reads_are_free(x: torch.Tensor) -> bool:
    """True on the CPU, where reading a count or compacting a mask costs no device sync.

    Elsewhere every function keeps static shapes and never reads a value back; tests patch this to
    run that path on the CPU.
    """
    return x.device.type == "cpu"


# --- second-order response -------------------------------------------------------------------

def second_differences(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dxx, dyy)`` of ``x`` (B, 1, H, W) with [1, -2, 1] kernels and replicate padding.

    ``kornia.filters.filter2d`` with these kernels and ``border_type="replicate"`` gives the same
    maps (max difference 2.4e-7 in float32, 4.4e-16 in float64; a test checks it) but took 6-21x
    longer on 8x518x686, one thread (float32 24-59 ms here against 518-584 ms;
    ``bench/kornia_ops.py``), so the shifted slices of one replicate-padded copy stay.
    """
    check_map(x, "x")
    padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
    center = padded[..., 1:-1, 1:-1]
    # (next - 2 center) + previous, in place and with one doubled centre: each full-size pass counts
    doubled = 2 * center
    dxx = torch.sub(padded[..., 1:-1, 2:], doubled)
    dxx.add_(padded[..., 1:-1, :-2])
    dyy = doubled.neg_().add_(padded[..., 2:, 1:-1])
    dyy.add_(padded[..., :-2, 1:-1])
    return dxx, dyy


def _magnitude(dxx: torch.Tensor, dyy: torch.Tensor) -> torch.Tensor:
    magnitude = dxx.square()
    return magnitude.add_(dyy.square()).add_(EPS_L).sqrt_()


def _second_difference_adjoint(u: torch.Tensor, dim: int) -> torch.Tensor:
    """The replicate-padded [1, -2, 1] operator along ``dim`` (-1 or -2) is symmetric: apply it to ``u``."""
    padded = torch.cat([u.narrow(dim, 0, 1), u, u.narrow(dim, u.shape[dim] - 1, 1)], dim)
    n = u.shape[dim]
    out = torch.add(padded.narrow(dim, 2, n), padded.narrow(dim, 0, n))
    return out.sub_(u, alpha=2)


class _SecondOrder(torch.autograd.Function):
    """``second_order`` with a hand-written backward: autograd through the padded slices costs a
    zero-filled padded copy per slice, about three times the arithmetic below."""

    @staticmethod
    def forward(ctx, x):
        dxx, dyy = second_differences(x)
        magnitude = _magnitude(dxx, dyy)
        ctx.save_for_backward(dxx, dyy, magnitude)
        return magnitude

    @staticmethod
    def backward(ctx, grad):
        dxx, dyy, magnitude = ctx.saved_tensors
        scale = grad / magnitude
        grad_x = _second_difference_adjoint(scale * dxx, -1)
        return grad_x.add_(_second_difference_adjoint(scale.mul_(dyy), -2))


def second_order(x: torch.Tensor) -> torch.Tensor:
    """Second-order magnitude ``sqrt(dxx^2 + dyy^2 + 1e-12)`` of ``x`` (B, 1, H, W) -> (B, 1, H, W).

    Example: a plane has no response inside (the replicate-padded border shows its slope).

    >>> rows, cols = torch.meshgrid(torch.arange(5.0), torch.arange(6.0), indexing="ij")
    >>> print(round(float(second_order((2 * cols - rows + 3)[None, None])[..., 1:-1, 1:-1].max()), 4))
    0.0
    """
    if torch.is_grad_enabled() and x.requires_grad:
        check_map(x, "x")
        return _SecondOrder.apply(x)
    return _magnitude(*second_differences(x))


# --- masked reductions -----------------------------------------------------------------------


def masked_count(mask: torch.Tensor) -> torch.Tensor:
    """Number of mask pixels per sample: (B, 1, H, W) -> (B,)."""
    check_map(mask, "mask")
    return _as_bool(mask).flatten(1).sum(1)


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
    inside = _as_bool(mask)
    total = torch.where(inside, values, torch.zeros((), dtype=values.dtype, device=values.device)).sum(1)
    count = inside.sum(1)
    mean = total / count.clamp_min(1).to(values.dtype)
    return mean if empty == 0.0 else torch.where(count > 0, mean, torch.full_like(mean, empty))


def masked_std(x: torch.Tensor, mask: torch.Tensor, mean: torch.Tensor | None = None) -> torch.Tensor:
    """Population std of ``x`` over ``mask`` per sample: (B, 1, H, W) -> (B,)."""
    check_map(mask, "mask")
    mean = masked_mean(x, mask) if mean is None else mean
    weight = _as_bool(mask).to(x.dtype).flatten(1)
    var = ((x.flatten(1) - mean[:, None]).square() * weight).sum(1) / weight.sum(1).clamp_min(1.0)
    return var.sqrt()


def _sorted_masked(x: torch.Tensor, mask: torch.Tensor, descending: bool = False):
    """Values of ``x`` over ``mask`` sorted per sample, masked entries last; and counts (B,)."""
    check_map(x, "x")
    check_map(mask, "mask")
    keep = _as_bool(mask).flatten(1)
    fill = -torch.inf if descending else torch.inf
    if _host_reads_are_free(x) and not x.requires_grad:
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


# --- morphology and boundary masks -----------------------------------------------------------


def _running_or(mask: torch.Tensor, size: int, dim: int) -> torch.Tensor:
    """OR over a centred window of ``size`` along ``dim`` with False beyond the border."""
    n = mask.shape[dim]
    pad_shape = list(mask.shape)
    pad_shape[dim] = size // 2
    pad = mask.new_zeros(pad_shape)
    span = torch.cat([pad, mask, pad], dim)
    # doubling windows: after the loop each entry holds the OR of the `width` entries from it on
    width = 1
    while 2 * width <= size:
        length = span.shape[dim] - width
        span = span.narrow(dim, 0, length) | span.narrow(dim, width, length)
        width *= 2
    if width < size:  # two overlapping windows of `width` cover `size`
        length = span.shape[dim] - (size - width)
        span = span.narrow(dim, 0, length) | span.narrow(dim, size - width, length)
    return span.narrow(dim, 0, n)


def binary_dilate(mask: torch.Tensor, size: int) -> torch.Tensor:
    """Binary dilation of ``mask`` (B, C, H, W) by a ``size x size`` square -> bool (B, C, H, W).

    Equal to ``kornia.morphology.dilation`` with a flat square kernel (tests check it against
    kornia and OpenCV), computed on bool maps as a row OR then a column OR over doubling windows:
    each axis costs about log2(size) byte-wide ORs. On 8x518x686 with a 15x15 square, one thread
    (``bench/kornia_ops.py``): 3 ms, against 1.5-1.8 s for a max-pool and 2.8-3.1 s for
    ``kornia.morphology.dilation``. ``size`` is odd; every channel is dilated on its own.
    """
    if not isinstance(mask, torch.Tensor) or mask.ndim != 4:
        shape = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ValueError(f"mask must be a (B, C, H, W) tensor, got {shape}")
    if size % 2 != 1 or size < 1:
        raise ValueError(f"dilation size must be odd, got {size}")
    rows = _running_or(_as_bool(mask), size, -1)
    return _running_or(rows, size, -2)


def dilate(mask: torch.Tensor, size: int) -> torch.Tensor:
    """Binary dilation of ``mask`` (B, 1, H, W) by a ``size x size`` square -> float32 {0, 1}.

    See :func:`binary_dilate`; ``size`` is odd.
    """
    check_map(mask, "mask")
    return binary_dilate(mask, size).to(torch.float32)


def background_mask(roi: torch.Tensor, margin: int = 4) -> torch.Tensor:
    """Pixels outside ``roi`` dilated by ``margin`` px ((2 margin + 1)^2 square): bool (B, 1, H, W)."""
    return dilate(roi, 2 * margin + 1) < 0.5


def boundary_regions(roi: torch.Tensor, ring_size: int = 7, guard_size: int = 3) -> dict[str, torch.Tensor]:
    """Bool ``roi``, ``grown`` (= roi + ring), ``ring``, ``guard`` and ``background``, each (B, 1, H, W).

    ring = dilate(m, 7x7) - m; guard = dilate(m + ring, 3x3) - (m + ring);
    background = (1 - m)(1 - ring)(1 - guard). Around one pixel of a 15x15 map: a ring of
    7x7 - 1 = 48 pixels, a guard of 9x9 - 7x7 = 32, a background of 15x15 - 9x9 = 144.

    >>> roi = torch.zeros(1, 1, 15, 15, dtype=torch.bool)
    >>> roi[0, 0, 7, 7] = True
    >>> [int(boundary_regions(roi)[name].sum()) for name in ("ring", "guard", "background")]
    [48, 32, 144]
    """
    check_map(roi, "roi")
    m = _as_bool(roi)
    grown = binary_dilate(m, ring_size)
    guarded = binary_dilate(grown, guard_size)
    return {"roi": m, "grown": grown, "ring": grown & ~m, "guard": guarded & ~grown, "background": ~guarded}


def boundary_masks(roi: torch.Tensor, ring_size: int = 7, guard_size: int = 3) -> dict[str, torch.Tensor]:
    """Ring, guard and background around ``roi`` (B, 1, H, W), each float {0, 1} (B, 1, H, W).

    The regions of :func:`boundary_regions` (``roi``, ``ring``, ``guard``, ``background``) as floats.
    """
    regions = boundary_regions(roi, ring_size, guard_size)
    return {name: regions[name].to(torch.float32) for name in ("roi", "ring", "guard", "background")}


def edge_seam_regions(ring: torch.Tensor, teacher_response: torch.Tensor, q: float = 0.9) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`edge_seam` as two bool maps (B, 1, H, W)."""
    check_map(ring, "ring")
    check_map(teacher_response, "teacher_response")
    ring_b = _as_bool(ring)
    response = teacher_response.abs()
    threshold = masked_quantile(response, ring_b, q).view(-1, 1, 1, 1)
    edge = ring_b & (response >= threshold)
    return edge, ring_b & ~edge


def edge_seam(ring: torch.Tensor, teacher_response: torch.Tensor, q: float = 0.9) -> tuple[torch.Tensor, torch.Tensor]:
    """Split ``ring`` into edge (``|response|`` >= its ``q`` quantile over the ring) and seam.

    ``ring``, ``teacher_response``: (B, 1, H, W) -> two float {0, 1} maps (B, 1, H, W).
    """
    edge, seam = edge_seam_regions(ring, teacher_response, q)
    return edge.to(torch.float32), seam.to(torch.float32)


def gaussian_kernel1d(sigma: float, size: int, device=None, dtype=torch.float32) -> torch.Tensor:
    half = (size - 1) / 2
    t = torch.arange(size, device=device, dtype=dtype) - half
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return k / k.sum()


def masked_smooth(x: torch.Tensor, mask: torch.Tensor, sigma: float = 4.0, size: int | None = None) -> torch.Tensor:
    """Normalized Gaussian average of ``x`` restricted to ``mask``: (B, 1, H, W) -> (B, 1, H, W).

    ``sum(G * x * m) / sum(G * m)``; kernel ``4 * 3 + 1`` = 13 taps by default (sigma 4).
    Pixels with no mask support in reach keep ``x``.
    """
    check_map(x, "x")
    check_map(mask, "mask")
    size = size or 4 * 3 + 1
    m = _as_bool(mask).to(x.dtype)
    k = gaussian_kernel1d(sigma, size, x.device, x.dtype)
    # separable, zero-padded; numerator and denominator share one pass as a batch of 2B maps
    both = torch.cat([x * m, m], 0)
    both = F.conv2d(both, k.view(1, 1, 1, -1), padding=(0, size // 2))
    both = F.conv2d(both, k.view(1, 1, -1, 1), padding=(size // 2, 0))
    num, den = both[: x.shape[0]], both[x.shape[0] :]
    return torch.where(den > 1e-6, num / den.clamp_min(1e-6), x)


# --- pixel lists -----------------------------------------------------------------------------
#
# Quantities that live on a thin band (the ring around an ROI) are computed on a list of its pixels
# per sample, (B, N). On the CPU the list is compacted to the band; elsewhere it is every pixel with
# the mask as validity, so shapes stay static and nothing is read back from the device.


def mask_samples(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat pixel indices of ``mask`` (B, 1, H, W) per sample, in raster order -> ((B, N), (B, N)).

    Returns ``index`` (long) and ``valid`` (bool). On the CPU, N is the largest count (at least 1)
    and rows are padded with index 0, invalid; elsewhere N = H * W and ``index`` is every pixel.
    """
    check_map(mask, "mask")
    keep = _as_bool(mask).flatten(1)
    b, hw = keep.shape
    if not _host_reads_are_free(keep):
        return torch.arange(hw, device=keep.device).expand(b, hw), keep
    flat = np.flatnonzero(keep.numpy())  # raster order, grouped by sample; several times torch's nonzero
    rows, cols = np.divmod(flat, hw)
    count = np.bincount(rows, minlength=b)
    width = max(int(count.max()), 1) if b else 1
    rank = np.arange(flat.size) - np.repeat(np.cumsum(count) - count, count)
    index = np.zeros((b, width), np.int64)
    index[rows, rank] = cols
    valid = np.arange(width)[None, :] < count[:, None]
    return torch.from_numpy(index), torch.from_numpy(valid)


def take_samples(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Values of ``x`` (B, C, H, W) at the pixels ``index`` (B, N) -> (B, C, N)."""
    b, c = x.shape[:2]
    flat = x.flatten(2)
    if index.shape[1] == flat.shape[2]:  # every pixel in raster order (see mask_samples)
        return flat
    return flat.gather(2, index[:, None, :].expand(b, c, index.shape[1]))


def sample_coords(index: torch.Tensor, height: int, width: int, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """The :func:`pixel_coords` (x, y) in [-1, 1] of the pixels ``index`` (B, N) -> two (B, N)."""
    if _host_reads_are_free(index):  # numpy's integer division and take are several times torch's
        rows, cols = np.divmod(index.numpy(), width)
        # numpy has no bfloat16: the grid in float32 (exact for these values), cast after the take
        grid = dtype if dtype in (torch.float32, torch.float64) else torch.float32
        xs = torch.linspace(-1, 1, width, dtype=grid).numpy()
        ys = torch.linspace(-1, 1, height, dtype=grid).numpy()
        return torch.from_numpy(xs.take(cols)).to(dtype), torch.from_numpy(ys.take(rows)).to(dtype)
    gx, gy = pixel_coords(height, width, index.device, dtype)
    return gx.reshape(-1)[index], gy.reshape(-1)[index]


def put_samples(values: torch.Tensor, index: torch.Tensor, valid: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Scatter list values (B, N) back to maps (B, 1, H, W), zero (False) off the list."""
    b, n = values.shape
    if n == height * width:  # every pixel in raster order
        return torch.where(valid, values, torch.zeros_like(values)).view(b, 1, height, width)
    out = values.new_zeros(b, height * width + 1)
    # padded entries go to a spare last slot, so they never overwrite a listed pixel
    out.scatter_(1, torch.where(valid, index, height * width), values)
    return out[:, :-1].reshape(b, 1, height, width)


def masked_smooth_at(
    x: torch.Tensor, mask: torch.Tensor, index: torch.Tensor, sigma: float = 4.0, size: int | None = None, tile: int = 16
) -> torch.Tensor:
    """:func:`masked_smooth` of ``x`` over ``mask`` (B, 1, H, W), only at the pixels ``index`` (B, N) -> (B, N).

    With a list of every pixel this is the dense smoothing. With a compacted list (a thin band) the
    same separable sums run only on the ``tile`` x ``tile`` tiles that hold a listed pixel, each
    cut out with its kernel margin: a band of a few pixels costs a few percent of the image.
    """
    check_map(x, "x")
    check_map(mask, "mask")
    size = size or 4 * 3 + 1
    b, _, h, w = x.shape
    if index.shape[1] == h * w:
        return masked_smooth(x, mask, sigma, size).flatten(1)
    k = gaussian_kernel1d(sigma, size, x.device, x.dtype)
    half, span = size // 2, tile + 2 * (size // 2)
    tiles_y, tiles_x = -(-h // tile), -(-w // tile)
    ys, xs = torch.div(index, w, rounding_mode="floor"), index % w
    ty, tx = torch.div(ys, tile, rounding_mode="floor"), torch.div(xs, tile, rounding_mode="floor")
    batch = torch.arange(b, device=x.device)[:, None].expand_as(index)
    active = torch.zeros(b, tiles_y, tiles_x, dtype=torch.bool, device=x.device)
    active[batch, ty, tx] = True
    tile_b, tile_y, tile_x = active.nonzero(as_tuple=True)
    slot = torch.zeros(b, tiles_y, tiles_x, dtype=torch.long, device=x.device)
    slot[tile_b, tile_y, tile_x] = torch.arange(tile_b.numel(), device=x.device)
    # each tile with its kernel margin, zero outside the image: (A, span, span)
    offsets = torch.arange(span, device=x.device) - half
    win_y = (tile_y * tile)[:, None, None] + offsets[None, :, None]
    win_x = (tile_x * tile)[:, None, None] + offsets[None, None, :]
    inside = (win_y >= 0) & (win_y < h) & (win_x >= 0) & (win_x < w)
    flat = (tile_b * (h * w))[:, None, None] + win_y.clamp(0, h - 1) * w + win_x.clamp(0, w - 1)
    support = _as_bool(mask).reshape(-1)[flat] & inside
    weight = support.to(x.dtype)
    cut = torch.stack([x.reshape(-1)[flat] * weight, weight], 1)  # (A, 2, span, span): numerator, denominator
    rows = cut[..., 0:tile] * k[0]
    for d in range(1, size):
        rows.add_(cut[..., d : d + tile], alpha=float(k[d]))
    sums = rows[..., 0:tile, :] * k[0]
    for d in range(1, size):
        sums.add_(rows[..., d : d + tile, :], alpha=float(k[d]))
    at = sums[slot[batch, ty, tx], :, ys % tile, xs % tile]  # (B, N, 2)
    num, den = at[..., 0], at[..., 1]
    x_at = take_samples(x, index)[:, 0]
    return torch.where(den > 1e-6, num / den.clamp_min(1e-6), x_at)


# --- normalization ---------------------------------------------------------------------------


def background_zstats(x: torch.Tensor, background: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of ``x`` over ``background``, shaped (B, 1, 1, 1) for broadcasting.

    Falls back to whole-image statistics where the background is empty.
    """
    bg = _as_bool(background)
    empty = (masked_count(bg) == 0).view(-1, 1, 1, 1)
    bg = torch.where(empty, torch.ones_like(bg), bg)
    mu = masked_mean(x, bg)
    sigma = masked_std(x, bg, mu).clamp_min(eps)
    return mu.view(-1, 1, 1, 1), sigma.view(-1, 1, 1, 1)


def zscore(x: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    return (x - mu) / sigma


# --- resampling ------------------------------------------------------------------------------


def resample_to_crop(
    full: torch.Tensor, crop_boxes: torch.Tensor, image_sizes: torch.Tensor, size: tuple[int, int]
) -> torch.Tensor:
    """Sample the full-image prediction inside each crop box at the crop's resolution.

    ``full`` (B, 1, Hf, Wf) is a prediction for images of size ``image_sizes`` (B, 2) as
    (W0, H0); ``crop_boxes`` (B, 4) are ``[x1, y1, x2, y2]`` in image pixels. Positions are
    ``linspace(x1 * Wf / W0, x2 * Wf / W0, w)`` by the same in y, in ``full``'s pixel grid,
    bilinear, clamped at the border. Returns (B, 1, h, w) with ``size = (h, w)``.
    """
    check_map(full, "full")
    h, w = size
    _, _, hf, wf = full.shape
    boxes = crop_boxes.to(full.dtype)
    sizes = image_sizes.to(full.dtype)
    steps_x = torch.linspace(0, 1, w, device=full.device, dtype=full.dtype)
    steps_y = torch.linspace(0, 1, h, device=full.device, dtype=full.dtype)
    x0, x1 = boxes[:, 0:1] * wf / sizes[:, 0:1], boxes[:, 2:3] * wf / sizes[:, 0:1]
    y0, y1 = boxes[:, 1:2] * hf / sizes[:, 1:2], boxes[:, 3:4] * hf / sizes[:, 1:2]
    px = x0 + (x1 - x0) * steps_x[None]  # (B, w)
    py = y0 + (y1 - y0) * steps_y[None]  # (B, h)
    gx = 2 * px / max(wf - 1, 1) - 1
    gy = 2 * py / max(hf - 1, 1) - 1
    grid = torch.stack(torch.broadcast_tensors(gx[:, None, :], gy[:, :, None]), dim=-1)
    return F.grid_sample(full, grid, mode="bilinear", padding_mode="border", align_corners=True)


# --- plane fits ------------------------------------------------------------------------------


def pixel_coords(height: int, width: int, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates scaled to [-1, 1]: two (1, 1, H, W) maps (x, y)."""
    ys = torch.linspace(-1, 1, height, device=device, dtype=dtype)
    xs = torch.linspace(-1, 1, width, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return gx[None, None], gy[None, None]


def fit_planes_at(
    z: torch.Tensor, x: torch.Tensor, y: torch.Tensor, weights: torch.Tensor, ridge: float = 1e-3
) -> torch.Tensor:
    """Ridge least-squares planes ``z = a x + b y + c`` over lists of pixels.

    ``z`` (B, N) values at coordinates ``x``, ``y`` ((B, N) or (1, N), in [-1, 1]); ``weights``
    (B, K, N): K fits per sample. Returns coefficients (B, K, 3) = (a, b, c), solved batched through
    the 3x3 normal equations without a host sync (``solve_ex``; the ridge keeps them regular).
    """
    if z.ndim != 2 or weights.ndim != 3 or weights.shape[0] != z.shape[0] or weights.shape[2] != z.shape[1]:
        raise ValueError(f"fit_planes_at needs z (B, N) and weights (B, K, N), got {tuple(z.shape)} and {tuple(weights.shape)}")
    b, k, n = weights.shape
    w = weights.to(z.dtype)
    basis = torch.stack(torch.broadcast_tensors(x, y, torch.ones_like(x)), -1).to(z.dtype)  # (B or 1, N, 3)
    outer = (basis[..., :, None] * basis[..., None, :]).flatten(-2)  # (B or 1, N, 9)
    # moments by one matmul each: sum_n w_n [x y 1]^T [x y 1] and sum_n w_n z_n [x y 1]
    if outer.shape[0] == 1:
        gram = (w.reshape(b * k, n) @ outer[0]).view(b, k, 3, 3)
    else:
        gram = torch.bmm(w, outer).view(b, k, 3, 3)
    rhs = torch.bmm(w, z[..., None] * basis.expand(b, n, 3))
    gram = gram + ridge * torch.eye(3, device=z.device, dtype=z.dtype)
    # LU has no half-precision kernels (and bf16 normal equations lose the plane): solve in float32
    solve_dtype = torch.promote_types(z.dtype, torch.float32)
    solution = torch.linalg.solve_ex(gram.to(solve_dtype), rhs[..., None].to(solve_dtype))[0][..., 0]
    return solution.to(z.dtype)


def fit_planes(z: torch.Tensor, weights: torch.Tensor, ridge: float = 1e-3) -> torch.Tensor:
    """Ridge least-squares planes ``z = a x + b y + c`` (x, y in [-1, 1]) per weight map.

    ``z`` (B, 1, H, W); ``weights`` (B, K, H, W): K fits per sample, each over its own pixels.
    Returns coefficients (B, K, 3) = (a, b, c); see :func:`fit_planes_at`. Without the ridge a
    plane gives back its own coefficients:

    >>> x, y = pixel_coords(4, 5, dtype=torch.float64)
    >>> [round(float(c), 4) for c in fit_planes(2 * x - y + 3, torch.ones(1, 1, 4, 5), ridge=0.0)[0, 0]]
    [2.0, -1.0, 3.0]
    """
    check_map(z, "z")
    if weights.ndim != 4 or weights.shape[0] != z.shape[0] or weights.shape[2:] != z.shape[2:]:
        raise ValueError(f"weights must be (B, K, H, W) matching z {tuple(z.shape)}, got {tuple(weights.shape)}")
    gx, gy = pixel_coords(z.shape[2], z.shape[3], z.device, z.dtype)
    return fit_planes_at(z.flatten(1), gx.flatten(1), gy.flatten(1), weights.flatten(2), ridge)


def eval_planes(coeffs: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Planes (B, K, 3) evaluated on the [-1, 1] pixel grid -> (B, K, H, W)."""
    gx, gy = pixel_coords(height, width, coeffs.device, coeffs.dtype)
    a, b, c = (coeffs[..., i, None, None] for i in range(3))
    return a * gx[0] + b * gy[0] + c


# --- the mirage mask's gate ------------------------------------------------------------------

def soften_mask(mask: torch.Tensor, dilation: int = 3, sigma: float = 1.0, floor: float = 0.0) -> torch.Tensor:
    """The gate ``m'`` of a mirage-mask probability ``mask`` (B, 1, H, W) in [0, 1] -> (B, 1, H, W).

    Values under ``floor`` go to 0 (a weak response on a real object would otherwise let the
    student in there), then a grey dilation by a ``dilation x dilation`` square
    (``kornia.morphology.dilation``; 0 or 1 = none) widens the mask over the ROI's edge and a
    Gaussian blur of ``sigma`` px (``kornia.filters.gaussian_blur2d``, 0 = none) removes the seam
    a hard edge would leave between teacher and student. At 96x128 and a 3x3 square kornia's
    dilation is cheap; the doubling-window OR of :func:`binary_dilate` is for binary masks only.
    """
    import kornia

    check_map(mask, "mask")
    if dilation < 0 or (dilation > 1 and dilation % 2 != 1):
        raise ValueError(f"mask dilation must be 0, 1 or an odd size, got {dilation}")
    if sigma < 0 or not 0.0 <= floor < 1.0:
        raise ValueError(f"mask blur sigma must be >= 0 and floor in [0, 1), got {sigma}, {floor}")
    soft = mask.clamp(0.0, 1.0)
    if floor > 0:
        soft = torch.where(soft >= floor, soft, torch.zeros_like(soft))
    if dilation > 1:
        kernel = torch.ones(dilation, dilation, device=mask.device, dtype=mask.dtype)
        soft = kornia.morphology.dilation(soft, kernel, border_type="constant", border_value=0.0)
    if sigma > 0:
        size = 2 * math.ceil(3.0 * sigma) + 1
        soft = kornia.filters.gaussian_blur2d(soft, (size, size), (sigma, sigma), border_type="replicate")
    return soft.clamp(0.0, 1.0)


def gated_blend(teacher: torch.Tensor, student: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """``(1 - gate) * teacher + gate * student``, all (B, 1, H, W); ``gate`` is resized bilinearly
    to the predictions' size when it differs. Disparity in, disparity out (planes are affine there)."""
    check_map(teacher, "teacher")
    check_map(student, "student")
    check_map(gate, "gate")
    if teacher.shape != student.shape:
        raise ValueError(f"teacher and student predictions differ in shape: {tuple(teacher.shape)}, {tuple(student.shape)}")
    if gate.shape[-2:] != teacher.shape[-2:]:
        gate = F.interpolate(gate, teacher.shape[-2:], mode="bilinear", align_corners=False)
    gate = gate.to(teacher.dtype)
    return teacher + gate * (student - teacher)


def ring_plane_fill(disparity: torch.Tensor, gate: torch.Tensor, ring_size: int = 7, cut: float = 0.5) -> torch.Tensor:
    """Detect-and-repair without a student: ``disparity`` (B, 1, H, W) blended by ``gate`` (B, 1, H, W)
    in [0, 1] towards the plane fitted (least squares) on the ring of ``ring_size`` px just outside
    ``gate > cut``: the ground a painting lies on, as the loss's ring planes see it. A sample
    without such a region, or whose ring is empty, is returned as it is."""
    check_map(disparity, "disparity")
    check_map(gate, "gate")
    region = gate > cut
    ring = boundary_regions(region, ring_size, 1)["ring"]
    weights = ring.to(disparity.dtype)
    plane = eval_planes(fit_planes(disparity, weights), disparity.shape[-2], disparity.shape[-1])[:, :1]
    usable = (region.flatten(1).any(1) & (ring.flatten(1).sum(1) >= 3)).view(-1, 1, 1, 1)
    gate = torch.where(usable, gate.to(disparity.dtype), torch.zeros_like(disparity))
    return disparity + gate * (plane - disparity)
