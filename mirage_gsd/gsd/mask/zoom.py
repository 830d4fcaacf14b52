"""Scale augmentation of the mirage mask's training views: the painting at every scale it meets.

A crop view shows its box magnified: ``m = (crop side / box side) / (full side / image side)``
per axis (2-4x on the world's crops). A mask trained on the two views as they come learns each
scale apart and, on a close-up, misses much of a painting it finds in the whole picture. Here a
share of a step's samples is seen at another scale: a crop *zoomed out* by a factor drawn
log-uniformly between 1 and its ``m`` (at ``m`` it shows the painting as the full view does; the
view continues mirrored around it), a full view *zoomed in* by a factor up to ``zoom_in_max`` (as a
close-up would show it). Images are resampled bilinearly (antialiased when shrunk), labels and
real-object weights nearest-neighbour with the same transform, so they stay aligned.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mirage_gsd import geometry as G


def crop_magnification(batch: dict) -> torch.Tensor:
    """(B, 2) the crop view's magnification over the full view, as (x, y), from the batch's crop boxes."""
    box, image = batch["crop_box"].double(), batch["image_size"].double()
    full_h, full_w = batch["full"].shape[-2:]
    crop_h, crop_w = batch["crop"].shape[-2:]
    box_w, box_h = (box[:, 2] - box[:, 0]).clamp_min(1.0), (box[:, 3] - box[:, 1]).clamp_min(1.0)
    return torch.stack([(crop_w / box_w) / (full_w / image[:, 0]), (crop_h / box_h) / (full_h / image[:, 1])], 1)


def draw_zoom(batch: dict, view: str, zoom_out: float, zoom_in: float, zoom_in_max: float,
              generator: torch.Generator | None = None) -> torch.Tensor | None:
    """(B, 2) content scale factors for ``view``'s samples (> 1 shrinks, < 1 magnifies, 1 keeps), or
    ``None`` when no sample is zoomed: crops zoom out with probability ``zoom_out``, full views zoom in
    with probability ``zoom_in`` (module docstring)."""
    share = zoom_out if view == "crop" else zoom_in
    if share <= 0:
        return None
    count = batch[view].shape[0]
    chosen = torch.rand(count, generator=generator, dtype=torch.float64) < share
    if not bool(chosen.any()):
        return None
    power = torch.rand(count, 1, generator=generator, dtype=torch.float64)
    if view == "crop":
        scale = crop_magnification(batch).clamp_min(1.0) ** power  # from 1 to the full view's scale, log-uniform
    else:
        scale = torch.full((count, 2), 1.0 / zoom_in_max, dtype=torch.float64) ** power
    return torch.where(chosen[:, None], scale, torch.ones_like(scale))


def zoom_views(images: torch.Tensor, maps: list[torch.Tensor | None], scale: torch.Tensor,
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, list[torch.Tensor | None]]:
    """``images`` (B, 3, H, W) and label-like ``maps`` (each (B, 1, H, W) or ``None``) zoomed by ``scale``
    (B, 2): a shrunk sample is resized (antialiased) to its smaller size and placed in a mirrored canvas
    of the view's size at a random position, a magnified one is a random window enlarged; samples at
    scale 1 are returned as they are."""
    height, width = images.shape[-2:]
    out_images, out_maps = images.clone(), [None if m is None else m.clone() for m in maps]
    for b in torch.nonzero((scale != 1.0).any(1)).flatten().tolist():
        sx, sy = (float(v) for v in scale[b])
        # the largest shift that keeps the shrunk content in view (or the window inside the source)
        reach = torch.tensor([abs(1.0 - 1.0 / sx), abs(1.0 - 1.0 / sy)], dtype=torch.float64)
        shift = (2.0 * torch.rand(2, generator=generator, dtype=torch.float64) - 1.0) * reach
        if sx > 1.0 or sy > 1.0:
            small = (max(1, round(height / sy)), max(1, round(width / sx)))
            source = F.interpolate(images[b : b + 1].float(), small, mode="bilinear", align_corners=False, antialias=True)
            sources = [None if m is None else F.interpolate(m[b : b + 1].float(), small, mode="nearest") for m in maps]
            factor = torch.tensor([[width / small[1], height / small[0]]], dtype=torch.float64)
        else:
            source, sources = images[b : b + 1].float(), [None if m is None else m[b : b + 1].float() for m in maps]
            factor = torch.tensor([[sx, sy]], dtype=torch.float64)
        out_images[b : b + 1] = G.zoom(source, factor, shift[None], size=(height, width)).to(images.dtype)
        for k, value in enumerate(sources):
            if value is not None:
                zoomed = G.zoom(value, factor, shift[None], mode="nearest", size=(height, width))
                out_maps[k][b : b + 1] = zoomed.to(out_maps[k].dtype)
    return out_images, out_maps
