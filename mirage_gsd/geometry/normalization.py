"""Background statistics and the z-score the GSD loss normalizes by."""

from __future__ import annotations

import torch

from mirage_gsd.geometry.checks import as_bool
from mirage_gsd.geometry.reductions import masked_count, masked_mean, masked_std


def background_zstats(x: torch.Tensor, background: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of ``x`` over ``background``, shaped (B, 1, 1, 1) for broadcasting.

    Falls back to whole-image statistics where the background is empty.
    """
    bg = as_bool(background)
    empty = (masked_count(bg) == 0).view(-1, 1, 1, 1)
    bg = torch.where(empty, torch.ones_like(bg), bg)
    mu = masked_mean(x, bg)
    sigma = masked_std(x, bg, mu).clamp_min(eps)
    return mu.view(-1, 1, 1, 1), sigma.view(-1, 1, 1, 1)


def zscore(x: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    return (x - mu) / sigma


#: the smallest depth turned into disparity (metres or the model's unit): a zero in a depth map stays finite
MIN_DEPTH = 1e-3


def to_disparity(prediction: torch.Tensor, output: str = "disparity") -> torch.Tensor:
    """A prediction as disparity: ``1 / max(d, 1e-3)`` for a depth model's ``output == "depth"``, the
    map itself for a disparity model (planes are affine in disparity, so every blend, fill and score
    of this project works there). The one conversion: the inverse of an inverse gives depth back.

    >>> to_disparity(torch.tensor([[[[2.0, 0.0]]]], dtype=torch.float64), "depth").flatten().tolist()
    [0.5, 1000.0]
    """
    if output not in ("depth", "disparity"):
        raise ValueError(f"to_disparity: output must be 'depth' or 'disparity', got {output!r}")
    return 1.0 / prediction.clamp_min(MIN_DEPTH) if output == "depth" else prediction
