"""Plane hypotheses ``z = a x + b y + c`` fitted by ridge least squares, and their evaluation."""

from __future__ import annotations

import torch

from mirage_gsd.geometry.checks import check_map


def pixel_coords(height: int, width: int, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates scaled to [-1, 1]: two (1, 1, H, W) maps (x, y)."""
    ys = torch.linspace(-1, 1, height, device=device, dtype=dtype)
    xs = torch.linspace(-1, 1, width, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return gx[None, None], gy[None, None]


def fit_planes_at(
    z: torch.Tensor, x: torch.Tensor, y: torch.Tensor, weights: torch.Tensor, ridge: float = 1e-3
) -> torch.Tensor:
    """Ridge least-squares planes ``z = a x + b y + c`` over lists of pixels.

    ``z`` (B, N) values at coordinates ``x``, ``y`` ((B, N) or (1, N), in [-1, 1]); ``weights``
    (B, K, N): K fits per sample. Returns coefficients (B, K, 3) = (a, b, c), solved batched through
    the 3x3 normal equations without a host sync (``solve_ex``; the ridge keeps them regular).
    """
    if z.ndim != 2 or weights.ndim != 3 or weights.shape[0] != z.shape[0] or weights.shape[2] != z.shape[1]:
        raise ValueError(f"fit_planes_at needs z (B, N) and weights (B, K, N), got {tuple(z.shape)} and {tuple(weights.shape)}")
    b, k, n = weights.shape
    w = weights.to(z.dtype)
    basis = torch.stack(torch.broadcast_tensors(x, y, torch.ones_like(x)), -1).to(z.dtype)  # (B or 1, N, 3)
    outer = (basis[..., :, None] * basis[..., None, :]).flatten(-2)  # (B or 1, N, 9)
    # moments by one matmul each: sum_n w_n [x y 1]^T [x y 1] and sum_n w_n z_n [x y 1]
    if outer.shape[0] == 1:
        gram = (w.reshape(b * k, n) @ outer[0]).view(b, k, 3, 3)
    else:
        gram = torch.bmm(w, outer).view(b, k, 3, 3)
    rhs = torch.bmm(w, z[..., None] * basis.expand(b, n, 3))
    gram = gram + ridge * torch.eye(3, device=z.device, dtype=z.dtype)
    # LU has no half-precision kernels (and bf16 normal equations lose the plane): solve in float32
    solve_dtype = torch.promote_types(z.dtype, torch.float32)
    solution = torch.linalg.solve_ex(gram.to(solve_dtype), rhs[..., None].to(solve_dtype))[0][..., 0]
    return solution.to(z.dtype)


def fit_planes(z: torch.Tensor, weights: torch.Tensor, ridge: float = 1e-3) -> torch.Tensor:
    """Ridge least-squares planes ``z = a x + b y + c`` (x, y in [-1, 1]) per weight map.

    ``z`` (B, 1, H, W); ``weights`` (B, K, H, W): K fits per sample, each over its own pixels.
    Returns coefficients (B, K, 3) = (a, b, c); see :func:`fit_planes_at`. Without the ridge a
    plane gives back its own coefficients:

    >>> x, y = pixel_coords(4, 5, dtype=torch.float64)
    >>> [round(float(c), 4) for c in fit_planes(2 * x - y + 3, torch.ones(1, 1, 4, 5), ridge=0.0)[0, 0]]
    [2.0, -1.0, 3.0]
    """
    check_map(z, "z")
    if weights.ndim != 4 or weights.shape[0] != z.shape[0] or weights.shape[2:] != z.shape[2:]:
        raise ValueError(f"weights must be (B, K, H, W) matching z {tuple(z.shape)}, got {tuple(weights.shape)}")
    gx, gy = pixel_coords(z.shape[2], z.shape[3], z.device, z.dtype)
    return fit_planes_at(z.flatten(1), gx.flatten(1), gy.flatten(1), weights.flatten(2), ridge)


def eval_planes(coeffs: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Planes (B, K, 3) evaluated on the [-1, 1] pixel grid -> (B, K, H, W)."""
    gx, gy = pixel_coords(height, width, coeffs.device, coeffs.dtype)
    a, b, c = (coeffs[..., i, None, None] for i in range(3))
    return a * gx[0] + b * gy[0] + c
