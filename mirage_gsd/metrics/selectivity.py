"""The painting/twin selectivity score as a torchmetrics ``Metric``: the four summed ROI energies
(:func:`mirage_gsd.metrics.functional.selectivity.roi_energy`) as synced state, the scores from
:func:`~mirage_gsd.metrics.functional.selectivity.selectivity_scores` (the functional half)."""

from __future__ import annotations

import torch
from torchmetrics import Metric

from mirage_gsd import geometry as G
from mirage_gsd.metrics.functional.selectivity import ENERGIES, roi_energy, selectivity_scores

__all__ = ["SelectivityScore"]


class SelectivityScore(Metric):
    """Summed ROI energies of student and teacher on paintings and their twins (lower ``selective`` is better)."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for name in ENERGIES:
            self.add_state(name, default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, student_paint: torch.Tensor, teacher_paint: torch.Tensor, student_twin: torch.Tensor,
               teacher_twin: torch.Tensor, roi: torch.Tensor) -> None:
        """Predictions (B, 1, H, W) of a painting and its twin on the same view, the painting's ``roi`` (B, 1, H, W)."""
        roi = G.mask_to_bool(roi)
        present = roi.flatten(1).any(1)  # an empty ROI has no energy to compare
        for name, prediction in zip(ENERGIES, (student_paint, teacher_paint, student_twin, teacher_twin), strict=True):
            energy = roi_energy(prediction.double(), roi)
            setattr(self, name, getattr(self, name) + torch.where(present, energy, torch.zeros_like(energy)).sum())

    def compute(self) -> dict[str, torch.Tensor]:
        return selectivity_scores({name: getattr(self, name) for name in ENERGIES})
