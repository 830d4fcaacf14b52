"""How good a mirage mask is, on held-out images, as a ``Metric`` whose sums sync across ranks; the
figures and the sums are :mod:`mirage_gsd.metrics.functional.mask_quality`'s, so the two cannot drift."""

from __future__ import annotations

import torch
from torchmetrics import Metric

from mirage_gsd.metrics.functional.mask_quality import GROUP_SUMS, PAINT_SUMS, group_sums, paint_sums, quality_from_sums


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
        for name, value in paint_sums(mask, roi, threshold).items():
            setattr(self, f"paint_{name}", getattr(self, f"paint_{name}") + value)

    def update_group(self, group: str, mask: torch.Tensor, where: torch.Tensor | None = None) -> None:
        """``mask`` (B, 1, H, W) on images of ``group`` (nothing painted), inside ``where`` (default: everywhere)."""
        for name, value in group_sums(mask, where).items():
            setattr(self, f"{group}_{name}", getattr(self, f"{group}_{name}") + value)

    def compute(self) -> dict[str, torch.Tensor]:
        paint = {name: getattr(self, f"paint_{name}") for name in PAINT_SUMS}
        groups = {group: {name: getattr(self, f"{group}_{name}") for name in GROUP_SUMS} for group in self.groups}
        return quality_from_sums(paint, groups)


__all__ = ["MaskQuality"]
