"""Pixel lists: the masked pixels of a batch as padded index lists, and values taken from and put back at them."""

from __future__ import annotations

import numpy as np
import torch

from mirage_gsd.geometry import checks  # host_reads_are_free looked up there, so a test can switch it
from mirage_gsd.geometry.checks import as_bool, check_map
from mirage_gsd.geometry.morphology import gaussian_kernel1d, masked_smooth
from mirage_gsd.geometry.planes import pixel_coords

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
    keep = as_bool(mask).flatten(1)
    b, hw = keep.shape
    if not checks.host_reads_are_free(keep):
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
    if checks.host_reads_are_free(index):  # numpy's integer division and take are several times torch's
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
    support = as_bool(mask).reshape(-1)[flat] & inside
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
