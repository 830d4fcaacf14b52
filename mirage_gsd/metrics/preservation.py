"""The preservation benchmarks' metrics as torchmetrics ``Metric`` classes: ``update(prediction,
batch)`` takes a model's raw prediction and the benchmark batch it was made from (the readers are
:mod:`mirage_gsd.benchmark.preservation`), so one object serves a plain loop and the Lightning test
loop. The tensor functions they share are :mod:`mirage_gsd.metrics.functional.preservation`."""

from __future__ import annotations

from typing import Any

from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from mirage_gsd.metrics.depth import DepthMetrics
from mirage_gsd.metrics.functional.preservation import check_output, ordinal_correct, prediction_map

__all__ = ["GroundTruthMetric", "OrdinalPairMetric"]


class OrdinalPairMetric(Metric):
    """Pairwise ordinal agreement, accumulated per pair (``dist_reduce_fx="cat"``).

    ``update(prediction, batch)`` reads ``batch["image"]`` (for the grid), ``batch["closer"]``
    and ``batch["further"]`` (``(B, P, 2)`` row/col). ``compute()`` returns
    ``{"accuracy": percent correct}`` (DA-2K) or ``{"whdr": share of disagreeing pairs}``
    (DIW; every pair has weight 1, so WHDR is the plain disagreement rate in [0, 1]).
    """

    full_state_update = False
    higher_is_better = None  # accuracy goes up, WHDR down: set by ``report``, not by the class

    def __init__(self, output: str = "disparity", report: str = "accuracy", **kwargs) -> None:
        super().__init__(**kwargs)
        check_output(output)
        if report not in ("accuracy", "whdr"):
            raise ValueError(f"report must be 'accuracy' or 'whdr', got {report!r}")
        self.output = output
        self.report = report
        self.add_state("correct", default=[], dist_reduce_fx="cat")

    def update(self, prediction: Tensor, batch: dict[str, Any]) -> None:
        image = batch["image"]
        pred = prediction_map(prediction, tuple(image.shape[-2:]), image.device)
        correct = ordinal_correct(pred, batch["closer"], batch["further"], self.output)
        self.correct.append(correct.flatten().float())

    def compute(self) -> dict[str, Tensor]:
        agreement = dim_zero_cat(self.correct).mean()
        if self.report == "accuracy":
            return {"accuracy": agreement * 100.0}
        return {"whdr": 1.0 - agreement}


class GroundTruthMetric(DepthMetrics):
    """:class:`DepthMetrics` fed from a benchmark batch: ``update(prediction, batch)``.

    Reads ``batch[target_key]`` and ``batch["valid"]`` (``(B, 1, H, W)``), and
    ``batch[roi_key]`` when a ``roi_key`` is given. ``depth_to_disparity`` turns a depth
    prediction into ``1 / max(depth, 1e-6)`` first (for disparity ground truth).
    """

    def __init__(self, target_key: str, roi_key: str | None = None, depth_to_disparity: bool = False, **kwargs) -> None:
        super().__init__(with_roi=roi_key is not None, **kwargs)
        self.target_key = target_key
        self.roi_key = roi_key
        self.depth_to_disparity = depth_to_disparity

    def update(self, prediction: Tensor, batch: dict[str, Any]) -> None:  # type: ignore[override]
        target = batch[self.target_key]
        pred = prediction_map(prediction, tuple(target.shape[-2:]), target.device)
        if self.depth_to_disparity:
            pred = 1.0 / pred.clamp_min(1e-6)
        roi = batch[self.roi_key] if self.roi_key else None
        self._accumulate(self._measure(pred, target, batch["valid"], roi, None))
