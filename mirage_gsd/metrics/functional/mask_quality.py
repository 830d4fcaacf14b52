"""How good a mirage mask is, as pure tensor functions (the functional twin of
:class:`mirage_gsd.metrics.mask_quality.MaskQuality`, which accumulates the same sums as synced state).

Paintings: ``iou``, ``recall`` and ``precision`` of the binary mask ``m >= threshold`` against the
ROI over all pixels pooled, and ``paint_mean``, the mean ``m`` on the ROI. Every other group (the
twins' ROIs, i.e. the painted objects made real; the flat controls' ROIs; whole negative images):
``<group>_mean`` (mean ``m``) and ``<group>_share`` (share of pixels with ``m > 0.5``).
"""

from __future__ import annotations

import torch

from mirage_gsd import geometry as G

PAINT_SUMS = ("hit", "predicted", "positive", "mass")
GROUP_SUMS = ("mass", "above", "count")


def paint_sums(mask: torch.Tensor, roi: torch.Tensor, threshold: float) -> dict[str, torch.Tensor]:
    """:data:`PAINT_SUMS` (float64 scalars) of probabilities ``mask`` (B, 1, H, W) on paintings with
    their ``roi`` (B, 1, H, W)."""
    G.check_map(mask, "mask")
    label = G.mask_to_bool(roi)
    predicted = mask >= threshold
    return {"hit": (predicted & label).sum().double(), "predicted": predicted.sum().double(),
            "positive": label.sum().double(), "mass": (mask.double() * label).sum()}


def group_sums(mask: torch.Tensor, where: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """:data:`GROUP_SUMS` of ``mask`` (B, 1, H, W) on images where nothing is painted, inside ``where``
    (B, 1, H, W; default everywhere)."""
    G.check_map(mask, "mask")
    inside = torch.ones_like(mask, dtype=torch.bool) if where is None else G.mask_to_bool(where)
    return {"mass": (mask.double() * inside).sum(), "above": ((mask > 0.5) & inside).sum().double(),
            "count": inside.sum().double()}


def _ratio(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a / b if b > 0 else torch.tensor(float("nan"), dtype=torch.float64)


def quality_from_sums(paint: dict[str, torch.Tensor], groups: dict[str, dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The figures (module docstring) from accumulated :func:`paint_sums` and per-group :func:`group_sums`."""
    hit, predicted, positive = paint["hit"], paint["predicted"], paint["positive"]
    out = {"iou": _ratio(hit, predicted + positive - hit), "recall": _ratio(hit, positive),
           "precision": _ratio(hit, predicted), "paint_mean": _ratio(paint["mass"], positive)}
    for group, sums in groups.items():
        out[f"{group}_mean"] = _ratio(sums["mass"], sums["count"])
        out[f"{group}_share"] = _ratio(sums["above"], sums["count"])
    return out


def mask_quality(paint: tuple[torch.Tensor, torch.Tensor], threshold: float = 0.5,
                 groups: dict[str, tuple[torch.Tensor, torch.Tensor | None]] | None = None) -> dict[str, torch.Tensor]:
    """The mask's figures on one batch: ``paint`` = ``(m, roi)`` of paintings, ``groups`` = name ->
    ``(m, where)`` of images where nothing is painted.

    >>> roi = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    >>> roi[..., :2, :] = True
    >>> m = roi.double() * 0.9
    >>> q = mask_quality((m, roi), 0.5, {"twin": (torch.full((1, 1, 4, 4), 0.2), None)})
    >>> [round(float(q[k]), 2) for k in ("iou", "recall", "precision", "paint_mean", "twin_mean", "twin_share")]
    [1.0, 1.0, 1.0, 0.9, 0.2, 0.0]
    """
    return quality_from_sums(paint_sums(*paint, threshold),
                             {name: group_sums(*value) for name, value in (groups or {}).items()})
