"""The mirage mask's quality as a pure tensor function: the pooled soft IoU of a gate against the
painted-illusion labels (the :class:`~mirage_gsd.metrics.mask_quality.MaskQuality` metric accumulates
the counts behind IoU, recall and precision over batches)."""

from __future__ import annotations

import torch

from mirage_gsd import geometry as G


def soft_iou(gate: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Pooled soft IoU ``sum(g y) / sum(g + y - g y)`` of a gate (B, 1, H, W) in [0, 1] against {0, 1} labels."""
    label = G.mask_to_float(label, gate.dtype)
    overlap = (gate * label).sum()
    return overlap / (gate.sum() + label.sum() - overlap).clamp_min(1e-12)


__all__ = ["soft_iou"]
