"""Dilations and the boundary masks (ring, guard, edge, seam) of an ROI, and the masked Gaussian smoothing."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mirage_gsd.geometry.checks import as_bool, check_map
from mirage_gsd.geometry.reductions import masked_quantile


def _running_reduce(values: torch.Tensor, size: int, dim: int, combine) -> torch.Tensor:
    """``combine`` (OR, max) over a centred window of ``size`` along ``dim``, zeros (False) beyond the border."""
    n = values.shape[dim]
    pad_shape = list(values.shape)
    pad_shape[dim] = size // 2
    pad = values.new_zeros(pad_shape)
    span = torch.cat([pad, values, pad], dim)
    # doubling windows: after the loop each entry holds the reduction of the `width` entries from it on
    width = 1
    while 2 * width <= size:
        length = span.shape[dim] - width
        span = combine(span.narrow(dim, 0, length), span.narrow(dim, width, length))
        width *= 2
    if width < size:  # two overlapping windows of `width` cover `size`
        length = span.shape[dim] - (size - width)
        span = combine(span.narrow(dim, 0, length), span.narrow(dim, size - width, length))
    return span.narrow(dim, 0, n)


def _running_or(mask: torch.Tensor, size: int, dim: int) -> torch.Tensor:
    return _running_reduce(mask, size, dim, torch.logical_or)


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
    rows = _running_or(as_bool(mask), size, -1)
    return _running_or(rows, size, -2)


def grey_dilate(values: torch.Tensor, size: int) -> torch.Tensor:
    """Grey dilation of ``values`` (B, C, H, W) by a flat ``size x size`` square, zero beyond the border.

    Equal to ``kornia.morphology.dilation`` with a ones kernel and ``border_type="constant",
    border_value=0`` (a test checks it, negative values included: the zero padding of each pass is
    the 2-D zero border), as a row max then a column max over doubling windows: the
    mirage mask's gate widens each detected region by a share of its size, squares of 20-40 px at
    96x128, where kornia's unfolded windows cost seconds a batch. ``size`` is odd.
    """
    if not isinstance(values, torch.Tensor) or values.ndim != 4:
        shape = tuple(values.shape) if isinstance(values, torch.Tensor) else type(values).__name__
        raise ValueError(f"values must be a (B, C, H, W) tensor, got {shape}")
    if size % 2 != 1 or size < 1:
        raise ValueError(f"dilation size must be odd, got {size}")
    return _running_reduce(_running_reduce(values, size, -1, torch.maximum), size, -2, torch.maximum)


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
    m = as_bool(roi)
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
    ring_b = as_bool(ring)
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
    m = as_bool(mask).to(x.dtype)
    k = gaussian_kernel1d(sigma, size, x.device, x.dtype)
    # separable, zero-padded; numerator and denominator share one pass as a batch of 2B maps
    both = torch.cat([x * m, m], 0)
    both = F.conv2d(both, k.view(1, 1, 1, -1), padding=(0, size // 2))
    both = F.conv2d(both, k.view(1, 1, -1, 1), padding=(size // 2, 0))
    num, den = both[: x.shape[0]], both[x.shape[0] :]
    return torch.where(den > 1e-6, num / den.clamp_min(1e-6), x)
