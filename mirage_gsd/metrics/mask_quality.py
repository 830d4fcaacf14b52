"""How good a mirage mask is, on held-out images: overlap with the painted ROIs and the mask's
response where nothing is painted.

Paintings: ``iou``, ``recall`` and ``precision`` of the binary mask ``m >= threshold`` against the
ROI, over all pixels pooled. Everywhere else (a group: the twins' ROIs, i.e. the painted objects
made real; the flat controls' ROIs; whole negative images): ``mean`` (mean ``m``) and ``share``
(share of pixels with ``m > 0.5``). :class:`MaskQuality` keeps the sums as synced state.
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from mirage_gsd import geometry as G

PAINT_SUMS = ("hit", "predicted", "positive")
GROUP_SUMS = ("mass", "above", "count")


class MaskQuality(Metric):
    """Pooled overlap on paintings and per-group false-positive figures of a probability mask.

    Args:
        groups: names of the all-zero groups (``twin``, ``flat``, ``negative``, ...).
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, groups: tuple[str, ...] = ("twin", "flat", "negative"), **kwargs):
        super().__init__(**kwargs)
        self.groups = tuple(groups)
        for name in PAINT_SUMS:
            self.add_state(f"paint_{name}", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        for group in self.groups:
            for name in GROUP_SUMS:
                self.add_state(f"{group}_{name}", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, group: str, mask: torch.Tensor, region: torch.Tensor | None, threshold: float = 0.5) -> None:
        """``group`` ``"paint"``: ``region`` is the ROI; any other group: where to measure (None: everywhere)."""
        if group == "paint":
            self.update_paintings(mask, region, threshold)
        else:
            self.update_group(group, mask, region)

    def update_paintings(self, mask: torch.Tensor, roi: torch.Tensor, threshold: float) -> None:
        """``mask`` (B, 1, H, W) probabilities, ``roi`` (B, 1, H, W) the painted ROI."""
        G.check_map(mask, "mask")
        label = G.mask_to_bool(roi)
        predicted = mask >= threshold
        self.paint_hit += (predicted & label).sum().double()
        self.paint_predicted += predicted.sum().double()
        self.paint_positive += label.sum().double()

    def update_group(self, group: str, mask: torch.Tensor, where: torch.Tensor | None = None) -> None:
        """``mask`` (B, 1, H, W) on images of ``group`` (nothing painted), inside ``where`` (default: everywhere)."""
        G.check_map(mask, "mask")
        inside = torch.ones_like(mask, dtype=torch.bool) if where is None else G.mask_to_bool(where)
        mask = mask.double()
        setattr(self, f"{group}_mass", getattr(self, f"{group}_mass") + (mask * inside).sum())
        setattr(self, f"{group}_above", getattr(self, f"{group}_above") + ((mask > 0.5) & inside).sum().double())
        setattr(self, f"{group}_count", getattr(self, f"{group}_count") + inside.sum().double())

    def compute(self) -> dict[str, torch.Tensor]:
        nan = torch.tensor(float("nan"), dtype=torch.float64)

        def ratio(a, b):
            return a / b if b > 0 else nan

        hit, predicted, positive = self.paint_hit, self.paint_predicted, self.paint_positive
        out = {"iou": ratio(hit, predicted + positive - hit), "recall": ratio(hit, positive),
               "precision": ratio(hit, predicted)}
        for group in self.groups:
            count = getattr(self, f"{group}_count")
            out[f"{group}_mean"] = ratio(getattr(self, f"{group}_mass"), count)
            out[f"{group}_share"] = ratio(getattr(self, f"{group}_above"), count)
        return out


__all__ = ["MaskQuality"]
