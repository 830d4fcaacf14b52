"""Ground-truth depth and disparity metrics as a torchmetrics ``Metric``: per-sample values of
:func:`~mirage_gsd.metrics.functional.depth.depth_metrics` / ``disparity_metrics`` (the functional
half, where the alignments and conventions are written down) accumulated as synced state."""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from mirage_gsd.metrics.functional.depth import ALIGNMENTS, depth_metrics, disparity_metrics, metric_keys

__all__ = ["DepthMetrics"]


class DepthMetrics(Metric):
    """Accumulates per-sample :func:`depth_metrics` / :func:`disparity_metrics` and averages them.

    State: one list per key, per-sample ``(B,)`` values, ``dist_reduce_fx="cat"`` (syncs across
    ranks); ``compute()`` returns ``{key: nanmean}`` (a sample whose region is empty does not
    count for that key).

    Args:
        protocol: ``"depth"`` (:func:`depth_metrics`) or ``"disparity"`` (:func:`disparity_metrics`).
        alignment: default ``"lsq"`` for depth, ``"median_mad"`` for disparity.
        with_roi: also keep ``*_roi`` / ``*_nonroi`` keys; ``update`` then needs ``roi``.
        depth_range: clamp of the aligned depth (depth protocol only).
    """

    full_state_update = False
    higher_is_better = None  # mixed: delta1 up, the errors down

    def __init__(
        self,
        protocol: str = "depth",
        alignment: str | None = None,
        with_roi: bool = False,
        depth_range: tuple[float, float] | None = None,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.result_keys = metric_keys(protocol, with_roi)
        self.protocol = protocol
        self.alignment = alignment or ("lsq" if protocol == "depth" else "median_mad")
        if self.alignment not in ALIGNMENTS:
            raise ValueError(f"unknown alignment {self.alignment!r}; expected one of {ALIGNMENTS}")
        self.with_roi = with_roi
        self.depth_range = depth_range
        for key in self.result_keys:
            self.add_state(key, default=[], dist_reduce_fx="cat")

    def _measure(
        self, pred: Tensor, target: Tensor, valid: Tensor, roi: Tensor | None, fit_mask: Tensor | None
    ) -> dict[str, Tensor]:
        if self.with_roi and roi is None:
            raise ValueError("this DepthMetrics was built with with_roi=True: update() needs roi")
        roi = roi if self.with_roi else None
        if self.protocol == "depth":
            return depth_metrics(
                pred, target, valid, roi=roi, alignment=self.alignment, fit_mask=fit_mask, depth_range=self.depth_range
            )
        return disparity_metrics(pred, target, valid, roi=roi, fit_mask=fit_mask, alignment=self.alignment)

    def _accumulate(self, values: dict[str, Tensor]) -> None:
        for key in self.result_keys:
            getattr(self, key).append(values[key].detach().float())

    def update(
        self, pred: Tensor, target: Tensor, valid: Tensor, roi: Tensor | None = None, fit_mask: Tensor | None = None
    ) -> None:
        """Add a batch: ``(B, 1, H, W)`` prediction, target, valid (and roi / fit_mask) masks."""
        self._accumulate(self._measure(pred, target, valid, roi, fit_mask))

    def compute(self) -> dict[str, Tensor]:
        return {key: torch.nanmean(dim_zero_cat(getattr(self, key))) for key in self.result_keys}
