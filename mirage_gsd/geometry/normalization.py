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
