"""The functional half of the preservation benchmarks' metrics (torch only): what a model predicts
(``output``: ``"disparity"``, larger = closer, or ``"depth"``), a raw prediction brought to the
ground truth's grid, and the ordinal agreement of point pairs (DA-2K, DIW). The ``Metric`` classes
fed from a benchmark batch are :mod:`mirage_gsd.metrics.preservation`."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["OUTPUTS", "check_output", "ordinal_correct", "prediction_map"]

OUTPUTS = ("disparity", "depth")


def check_output(output: str) -> None:
    """Refuse an ``output`` that is neither ``"disparity"`` nor ``"depth"``."""
    if output not in OUTPUTS:
        raise ValueError(f"output must be one of {OUTPUTS}, got {output!r}")


def prediction_map(prediction: Tensor, size: tuple[int, int], device: torch.device) -> Tensor:
    """A raw prediction ``(B, 1, h, w)`` or ``(B, h, w)`` as float ``(B, 1, H, W)`` at ``size``."""
    if not isinstance(prediction, Tensor):
        raise TypeError(f"a prediction must be a Tensor, got {type(prediction).__name__}")
    if prediction.ndim == 3:
        prediction = prediction.unsqueeze(1)
    if prediction.ndim != 4 or prediction.shape[1] != 1:
        raise ValueError(f"a prediction must be (B, 1, h, w) or (B, h, w), got {tuple(prediction.shape)}")
    prediction = prediction.detach().to(device=device, dtype=torch.float32)
    if tuple(prediction.shape[-2:]) != tuple(size):
        prediction = F.interpolate(prediction, size=tuple(size), mode="bilinear", align_corners=False)
    return prediction


def ordinal_correct(pred: Tensor, closer: Tensor, further: Tensor, output: str = "disparity") -> Tensor:
    """Whether ``pred`` orders each point pair like the annotation.

    Args:
        pred: ``(B, 1, H, W)`` prediction at the annotation's pixel grid.
        closer, further: ``(B, P, 2)`` integer ``(row, col)`` of the closer / further point.
        output: ``"disparity"`` (correct when ``pred[closer] > pred[further]``) or ``"depth"``
            (correct when ``pred[closer] < pred[further]``).

    Returns:
        ``(B, P)`` bool. A predicted tie is never correct (as in DIW's evaluator, which tests
        ``(z_A - z_B) * truth > 0``).

    Example: the pixel holding 4 is closer than the one holding 1 in disparity, further in depth.

    >>> pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]]).view(1, 1, 2, 2)
    >>> closer, further = torch.tensor([[[1, 1], [0, 0]]]), torch.tensor([[[0, 0], [0, 0]]])
    >>> ordinal_correct(pred, closer, further).tolist(), ordinal_correct(pred, closer, further, "depth").tolist()
    ([[True, False]], [[False, False]])
    """
    check_output(output)
    if pred.ndim != 4 or pred.shape[1] != 1:
        raise ValueError(f"pred must have shape (B, 1, H, W), got {tuple(pred.shape)}")
    for name, points in (("closer", closer), ("further", further)):
        if points.ndim != 3 or points.shape[0] != pred.shape[0] or points.shape[2] != 2:
            raise ValueError(f"{name} must have shape (B, P, 2), got {tuple(points.shape)}")
    height, width = pred.shape[-2:]
    flat = pred.flatten(1)

    def sample(points: Tensor) -> Tensor:
        rows, cols = points[..., 0].long(), points[..., 1].long()
        if (rows < 0).any() or (rows >= height).any() or (cols < 0).any() or (cols >= width).any():
            raise ValueError(f"a point lies outside the {height}x{width} prediction")
        return flat.gather(1, rows * width + cols)

    closer_value, further_value = sample(closer.to(pred.device)), sample(further.to(pred.device))
    return closer_value > further_value if output == "disparity" else closer_value < further_value
