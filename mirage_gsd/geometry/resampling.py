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


def crop_pair(full: torch.Tensor, crop: torch.Tensor, crop_boxes: torch.Tensor, image_sizes: torch.Tensor,
              size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The two maps an instance is scored on, both (B, 1, h, w) at ``size`` = the crop view's (h, w):
    the full view's map resampled into the crop box (:func:`resample_to_crop`) and the crop view's
    map, resized bilinearly where the network answered at another size.

    >>> full = torch.arange(16.0).view(1, 1, 4, 4)
    >>> box, image = torch.tensor([[0.0, 0.0, 3.0, 3.0]]), torch.tensor([[4.0, 4.0]])
    >>> in_crop, crop = crop_pair(full, full, box, image, (4, 4))
    >>> bool(torch.allclose(in_crop, full)), tuple(crop.shape)
    (True, (1, 1, 4, 4))
    """
    check_map(crop, "crop")
    size = (int(size[0]), int(size[1]))
    full_in_crop = resample_to_crop(full, crop_boxes, image_sizes, size)
    if tuple(crop.shape[-2:]) != size:
        crop = F.interpolate(crop, size, mode="bilinear", align_corners=False)
    return full_in_crop, crop


def zoom(maps: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor, mode: str = "bilinear",
         size: tuple[int, int] | None = None) -> torch.Tensor:
    """``maps`` (B, C, H, W) seen through a zoom about the view's centre: the content shrinks by
    ``scale`` (B, 2) as (x, y) (> 1 zooms out, < 1 zooms in) and moves by ``shift`` (B, 2), in units
    of the half view (``[-1, 1]`` spans it). Outside the source the view continues mirrored (a zoomed-out
    view sits in a reflected canvas, so no border tells where it was placed). ``mode``: ``"bilinear"``
    for images, ``"nearest"`` for labels, so both stay aligned pixel for pixel. ``size`` (h, w): the
    output's (default the input's); ``scale`` is relative to the output's frame, so a source already
    shrunk to ``size / scale`` is placed pixel for pixel.

    >>> labels = torch.zeros(1, 1, 8, 8)
    >>> labels[..., 2:6, 2:6] = 1.0
    >>> same = zoom(labels, torch.ones(1, 2), torch.zeros(1, 2), mode="nearest")
    >>> bool(torch.equal(same, labels))
    True
    >>> half = zoom(labels, torch.full((1, 2), 2.0), torch.zeros(1, 2), mode="nearest")
    >>> half[0, 0, 2:6, 2:6].int().tolist()  # the 4x4 square shrunk to 2x2 in the middle
    [[0, 0, 0, 0], [0, 1, 1, 0], [0, 1, 1, 0], [0, 0, 0, 0]]
    """
    if maps.ndim != 4:
        raise ValueError(f"zoom: maps must be (B, C, H, W), got {tuple(maps.shape)}")
    batch = maps.shape[0]
    if tuple(scale.shape) != (batch, 2) or tuple(shift.shape) != (batch, 2):
        raise ValueError(f"zoom: scale and shift must be ({batch}, 2), got {tuple(scale.shape)} and {tuple(shift.shape)}")
    dtype = maps.dtype if maps.is_floating_point() else torch.float32
    theta = torch.zeros(batch, 2, 3, dtype=dtype, device=maps.device)
    # output position p samples the source at scale * (p - shift): the content shrinks by `scale`
    theta[:, 0, 0], theta[:, 1, 1] = scale[:, 0].to(dtype), scale[:, 1].to(dtype)
    theta[:, :, 2] = -(scale * shift).to(dtype)
    height, width = (maps.shape[-2], maps.shape[-1]) if size is None else (int(size[0]), int(size[1]))
    grid = F.affine_grid(theta, [batch, maps.shape[1], height, width], align_corners=False)
    out = F.grid_sample(maps.to(dtype), grid, mode=mode, padding_mode="reflection", align_corners=False)
    return out.to(maps.dtype)
