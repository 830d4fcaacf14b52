"""Pure tensor ops behind the scores and the loss.

Every function takes and returns tensors, batched as ``(B, 1, H, W)`` maps with ``(B, 1, H, W)``
masks (bool or {0, 1} float), does no I/O and keeps no state. Per-sample reductions over masked
pixels are done by sorting with the masked-out entries pushed to the end, so a batch needs no
per-sample Python loop and no host sync.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

EPS_L = 1e-12


def check_map(x: torch.Tensor, name: str = "input") -> None:
    """Raise unless ``x`` is a ``(B, 1, H, W)`` tensor."""
    if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 1:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (B, 1, H, W) tensor, got {shape}")


def _as_bool(mask: torch.Tensor) -> torch.Tensor:
    return mask if mask.dtype == torch.bool else mask > 0.5


# --- second-order response -------------------------------------------------------------------

def second_differences(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dxx, dyy)`` of ``x`` (B, 1, H, W) with [1, -2, 1] kernels and replicate padding."""
    check_map(x, "x")
    # Shifted slices of one replicate-padded copy: the same as a 3-tap filter2d, several times faster.
    padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
    center = padded[..., 1:-1, 1:-1]
    dxx = padded[..., 1:-1, 2:] - 2 * center + padded[..., 1:-1, :-2]
    dyy = padded[..., 2:, 1:-1] - 2 * center + padded[..., :-2, 1:-1]
    return dxx, dyy


def second_order(x: torch.Tensor) -> torch.Tensor:
    """Second-order magnitude ``sqrt(dxx^2 + dyy^2 + 1e-12)`` of ``x`` (B, 1, H, W) -> (B, 1, H, W)."""
    dxx, dyy = second_differences(x)
    return torch.sqrt(dxx.square() + dyy.square() + EPS_L)


# --- masked reductions -----------------------------------------------------------------------


def masked_count(mask: torch.Tensor) -> torch.Tensor:
    """Number of mask pixels per sample: (B, 1, H, W) -> (B,)."""
    check_map(mask, "mask")
    return _as_bool(mask).flatten(1).sum(1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` per sample, 0 where the mask is empty: (B, 1, H, W) -> (B,)."""
    check_map(x, "x")
    check_map(mask, "mask")
    weight = _as_bool(mask).to(x.dtype).flatten(1)
    return (x.flatten(1) * weight).sum(1) / weight.sum(1).clamp_min(1.0)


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
    count = keep.sum(1)
    fill = -torch.inf if descending else torch.inf
    if x.device.type == "cpu" and not x.requires_grad:
        # numpy's SIMD sort is an order of magnitude faster than torch's on the CPU, and sorting
        # only the masked pixels halves the work; reading the counts costs no device sync there.
        flat, keep_np = x.detach().flatten(1).numpy(), keep.numpy()
        width = max(int(count.max()), 1) if flat.shape[0] else 1
        values = np.full((flat.shape[0], width), fill, dtype=flat.dtype)
        for i in range(flat.shape[0]):
            row = np.sort(flat[i][keep_np[i]])
            values[i, : row.size] = row[::-1] if descending else row
        return torch.from_numpy(values), count
    values = torch.where(keep, x.flatten(1), torch.full_like(x.flatten(1), fill))
    return values.sort(dim=1, descending=descending).values, count


def _quantiles_of_sorted(values: torch.Tensor, count: torch.Tensor, q: list[float]) -> torch.Tensor:
    """Linear-interpolation quantiles (numpy's default) of ascending ``values`` (B, N) -> (B, Q)."""
    last = (count - 1).clamp_min(0).to(torch.float64)
    # Positions in float64 whatever the data: a float32 q = 0.1 puts 10% of 5041 just past an
    # element and drops it from ">= quantile" sets.
    pos = torch.tensor(q, dtype=torch.float64, device=values.device)[None, :] * last[:, None]
    lo = pos.floor().long()
    hi = pos.ceil().long()
    frac = (pos - lo.to(torch.float64)).to(values.dtype)
    v_lo = values.gather(1, lo)
    v_hi = values.gather(1, hi)
    out = v_lo + (v_hi - v_lo) * frac
    return torch.where(count[:, None] > 0, out, torch.zeros_like(out))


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
    pixels are all zeros.
    """
    qs = masked_quantile(x, mask, [low, high])
    q_low, q_high = qs[:, 0].view(-1, 1, 1, 1), qs[:, 1].view(-1, 1, 1, 1)
    out = ((x - q_low) / (q_high - q_low + eps)).clamp(0.0, 1.0)
    enough = (masked_count(mask) >= min_pixels).view(-1, 1, 1, 1)
    return torch.where(enough, out, torch.zeros_like(out))


# --- morphology and boundary masks -----------------------------------------------------------


def dilate(mask: torch.Tensor, size: int) -> torch.Tensor:
    """Binary dilation of ``mask`` (B, 1, H, W) by a ``size x size`` square -> float {0, 1}.

    Equal to ``kornia.morphology.dilation`` with a flat square kernel (a test checks it), computed
    as a stride-1 max-pool, which is about 100x faster at 518x686 on the CPU. ``size`` is odd.
    """
    check_map(mask, "mask")
    if size % 2 != 1:
        raise ValueError(f"dilation size must be odd, got {size}")
    m = _as_bool(mask).to(torch.float32)
    # a square is separable: a row max then a column max (2k compares a pixel instead of k^2)
    rows = F.max_pool2d(m, (1, size), stride=1, padding=(0, size // 2))
    return F.max_pool2d(rows, (size, 1), stride=1, padding=(size // 2, 0))


def background_mask(roi: torch.Tensor, margin: int = 4) -> torch.Tensor:
    """Pixels outside ``roi`` dilated by ``margin`` px ((2 margin + 1)^2 square): bool (B, 1, H, W)."""
    return dilate(roi, 2 * margin + 1) < 0.5


def boundary_masks(roi: torch.Tensor, ring_size: int = 7, guard_size: int = 3) -> dict[str, torch.Tensor]:
    """Ring, guard and background around ``roi`` (B, 1, H, W), each float {0, 1} (B, 1, H, W).

    ring = dilate(m, 7x7) - m; guard = dilate(m + ring, 3x3) - (m + ring);
    background = (1 - m)(1 - ring)(1 - guard).
    """
    m = _as_bool(roi).to(torch.float32)
    grown = dilate(m, ring_size)
    ring = grown - m
    guarded = dilate(grown, guard_size)
    guard = guarded - grown
    background = 1.0 - guarded
    return {"roi": m, "ring": ring, "guard": guard, "background": background}


def edge_seam(ring: torch.Tensor, teacher_response: torch.Tensor, q: float = 0.9) -> tuple[torch.Tensor, torch.Tensor]:
    """Split ``ring`` into edge (``|response|`` >= its ``q`` quantile over the ring) and seam.

    ``ring``, ``teacher_response``: (B, 1, H, W) -> two float {0, 1} maps (B, 1, H, W).
    """
    ring_b = _as_bool(ring)
    response = teacher_response.abs()
    threshold = masked_quantile(response, ring_b, q).view(-1, 1, 1, 1)
    edge = ring_b & (response >= threshold)
    return edge.to(torch.float32), (ring_b & ~edge).to(torch.float32)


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


def fit_planes(z: torch.Tensor, weights: torch.Tensor, ridge: float = 1e-3) -> torch.Tensor:
    """Ridge least-squares planes ``z = a x + b y + c`` (x, y in [-1, 1]) per weight map.

    ``z`` (B, 1, H, W); ``weights`` (B, K, H, W): K fits per sample, each over its own pixels.
    Returns coefficients (B, K, 3) = (a, b, c). Solved batched through the 3x3 normal equations.
    """
    check_map(z, "z")
    if weights.ndim != 4 or weights.shape[0] != z.shape[0] or weights.shape[2:] != z.shape[2:]:
        raise ValueError(f"weights must be (B, K, H, W) matching z {tuple(z.shape)}, got {tuple(weights.shape)}")
    gx, gy = pixel_coords(z.shape[2], z.shape[3], z.device, z.dtype)
    basis = torch.stack([gx, gy, torch.ones_like(gx)], dim=-1).flatten(0, 3)  # (HW, 3)
    b, k = weights.shape[:2]
    w = weights.reshape(b * k, -1).to(z.dtype)
    # moments by one matmul each: sum_n w_n [x y 1]^T [x y 1] and sum_n w_n z_n [x y 1]
    outer = (basis[:, :, None] * basis[:, None, :]).flatten(1)  # (HW, 9)
    gram = (w @ outer).view(b, k, 3, 3)
    zw = (w.view(b, k, -1) * z.flatten(1)[:, None, :]).reshape(b * k, -1)
    rhs = (zw @ basis).view(b, k, 3)
    gram = gram + ridge * torch.eye(3, device=z.device, dtype=z.dtype)
    return torch.linalg.solve(gram, rhs)


def eval_planes(coeffs: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Planes (B, K, 3) evaluated on the [-1, 1] pixel grid -> (B, K, H, W)."""
    gx, gy = pixel_coords(height, width, coeffs.device, coeffs.dtype)
    a, b, c = (coeffs[..., i, None, None] for i in range(3))
    return a * gx[0] + b * gy[0] + c
