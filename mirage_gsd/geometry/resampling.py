"""The full prediction resampled into a crop box (the scoring protocol's step)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mirage_gsd.geometry.checks import check_map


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
