"""torchmetrics ``Metric`` classes of the Mirage scores: DCS / CCS and background preservation.

They accumulate the per-instance values of :mod:`mirage_gsd.metrics.functional` as state that
syncs across ranks (``dist_reduce_fx="cat"``) and aggregate them with the same pair as the
functionals there, so the two cannot drift. The functionals are named here too; import them from
:mod:`~mirage_gsd.metrics.functional` where torchmetrics' import cost matters (``score``).
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from mirage_gsd.metrics.functional import (
    MIN_ROI_PIXELS,
    aggregate_background,
    aggregate_dcs_ccs,
    background_preservation,
    dcs_ccs,
    instance_background,
    instance_dcs_ccs,
)


class DCSCCS(Metric):
    """DCS / CCS accumulated over instances; ``compute()`` returns the dict of :func:`dcs_ccs`."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("top10sum", default=[], dist_reduce_fx="cat")
        self.add_state("mean10", default=[], dist_reduce_fx="cat")
        self.add_state("valid", default=[], dist_reduce_fx="cat")

    def update(self, full_in_crop: torch.Tensor, crop_pred: torch.Tensor, roi: torch.Tensor) -> None:
        top, mean, valid = instance_dcs_ccs(full_in_crop, crop_pred, roi)
        self.top10sum.append(top.detach())
        self.mean10.append(mean.detach())
        self.valid.append(valid.detach())

    def _cat(self):
        def cat(state):
            return torch.cat(state) if isinstance(state, list) else state

        if isinstance(self.top10sum, list) and not self.top10sum:
            empty = torch.zeros(0, 2, device=self.device)
            return empty, empty, torch.zeros(0, dtype=torch.bool, device=self.device)
        return cat(self.top10sum), cat(self.mean10), cat(self.valid).bool()

    def per_instance(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """All accumulated ``(top10sum, mean10, valid)`` in update order."""
        return self._cat()

    def compute(self) -> dict[str, torch.Tensor]:
        return aggregate_dcs_ccs(*self._cat())


class BackgroundPreservation(Metric):
    """BG R^2 accumulated over instances (higher is better)."""

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, margin: int = 4, **kwargs):
        super().__init__(**kwargs)
        self.margin = margin
        for name in ("bg_r2", "bg_pearson", "bg_mae_iqr", "valid"):
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(self, student: torch.Tensor, teacher: torch.Tensor, roi: torch.Tensor) -> None:
        values, valid = instance_background(student, teacher, roi, self.margin)
        for name, value in values.items():
            getattr(self, name).append(value.detach())
        self.valid.append(valid.detach())

    def compute(self) -> dict[str, torch.Tensor]:
        def cat(state):
            return torch.cat(state) if isinstance(state, list) else state

        if isinstance(self.valid, list) and not self.valid:
            empty = torch.zeros(0, device=self.device)
            names = ("bg_r2", "bg_pearson", "bg_mae_iqr")
            return aggregate_background(dict.fromkeys(names, empty), empty.bool())
        values = {name: cat(getattr(self, name)) for name in ("bg_r2", "bg_pearson", "bg_mae_iqr")}
        return aggregate_background(values, cat(self.valid).bool())


__all__ = ["BackgroundPreservation", "DCSCCS", "MIN_ROI_PIXELS", "background_preservation", "dcs_ccs",
           "instance_dcs_ccs"]
