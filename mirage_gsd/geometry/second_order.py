"""The protocol's second-order response ``L = sqrt(dxx^2 + dyy^2 + eps)`` with its own backward."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mirage_gsd.geometry.checks import EPS_L, check_map


def second_differences(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dxx, dyy)`` of ``x`` (B, 1, H, W) with [1, -2, 1] kernels and replicate padding.

    ``kornia.filters.filter2d`` with these kernels and ``border_type="replicate"`` gives the same
    maps (max difference 2.4e-7 in float32, 4.4e-16 in float64; a test checks it) but took 6-21x
    longer on 8x518x686, one thread (float32 24-59 ms here against 518-584 ms;
    ``bench/kornia_ops.py``), so the shifted slices of one replicate-padded copy stay.
    """
    check_map(x, "x")
    padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
    center = padded[..., 1:-1, 1:-1]
    # (next - 2 center) + previous, in place and with one doubled centre: each full-size pass counts
    doubled = 2 * center
    dxx = torch.sub(padded[..., 1:-1, 2:], doubled)
    dxx.add_(padded[..., 1:-1, :-2])
    dyy = doubled.neg_().add_(padded[..., 2:, 1:-1])
    dyy.add_(padded[..., :-2, 1:-1])
    return dxx, dyy


def _magnitude(dxx: torch.Tensor, dyy: torch.Tensor) -> torch.Tensor:
    magnitude = dxx.square()
    return magnitude.add_(dyy.square()).add_(EPS_L).sqrt_()


def _second_difference_adjoint(u: torch.Tensor, dim: int) -> torch.Tensor:
    """The replicate-padded [1, -2, 1] operator along ``dim`` (-1 or -2) is symmetric: apply it to ``u``."""
    padded = torch.cat([u.narrow(dim, 0, 1), u, u.narrow(dim, u.shape[dim] - 1, 1)], dim)
    n = u.shape[dim]
    out = torch.add(padded.narrow(dim, 2, n), padded.narrow(dim, 0, n))
    return out.sub_(u, alpha=2)


class _SecondOrder(torch.autograd.Function):
    """``second_order`` with a hand-written backward: autograd through the padded slices costs a
    zero-filled padded copy per slice, about three times the arithmetic below."""

    @staticmethod
    def forward(ctx, x):
        dxx, dyy = second_differences(x)
        magnitude = _magnitude(dxx, dyy)
        ctx.save_for_backward(dxx, dyy, magnitude)
        return magnitude

    @staticmethod
    def backward(ctx, grad):
        dxx, dyy, magnitude = ctx.saved_tensors
        scale = grad / magnitude
        grad_x = _second_difference_adjoint(scale * dxx, -1)
        return grad_x.add_(_second_difference_adjoint(scale.mul_(dyy), -2))


def second_order(x: torch.Tensor) -> torch.Tensor:
    """Second-order magnitude ``sqrt(dxx^2 + dyy^2 + 1e-12)`` of ``x`` (B, 1, H, W) -> (B, 1, H, W).

    Example: a plane has no response inside (the replicate-padded border shows its slope).

    >>> rows, cols = torch.meshgrid(torch.arange(5.0), torch.arange(6.0), indexing="ij")
    >>> print(round(float(second_order((2 * cols - rows + 3)[None, None])[..., 1:-1, 1:-1].max()), 4))
    0.0
    """
    if torch.is_grad_enabled() and x.requires_grad:
        check_map(x, "x")
        return _SecondOrder.apply(x)
    return _magnitude(*second_differences(x))
