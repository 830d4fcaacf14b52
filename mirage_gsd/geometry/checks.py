"""Shape checks and mask conversions every geometry function starts with, and the rule for when a host read is free."""

from __future__ import annotations

import torch

EPS_L = 1e-12


def check_map(x: torch.Tensor, name: str = "input", floating: bool = False) -> None:
    """The one shape check of a map: raise a ``ValueError`` naming ``name`` unless ``x`` is a
    ``(B, 1, H, W)`` tensor (and, with ``floating``, of a floating dtype, as metrics require)."""
    if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 1:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (B, 1, H, W) tensor, got {shape}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name} must be a float tensor, got {x.dtype}")


def as_bool(mask: torch.Tensor) -> torch.Tensor:
    if mask.dtype == torch.bool:
        return mask
    if mask.is_contiguous():  # the same comparison, about twice as fast on a flat view
        return (mask.view(-1) > 0.5).view(mask.shape)
    return mask > 0.5


def mask_to_bool(mask: torch.Tensor) -> torch.Tensor:
    """A mask as bool (nonzero = ``> 0.5`` for float masks), any shape."""
    return as_bool(mask)


def mask_to_float(mask: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """A mask (bool, or > 0.5) as {0, 1} ``dtype``, any shape; through a uint8 view, which converts
    about 3x faster than a bool tensor's ``.to``."""
    return as_bool(mask).view(torch.uint8).to(dtype)


def host_reads_are_free(x: torch.Tensor) -> bool:
    """True on the CPU, where reading a count or compacting a mask costs no device sync.

    Elsewhere every function keeps static shapes and never reads a value back; tests patch this to
    run that path on the CPU.
    """
    return x.device.type == "cpu"
