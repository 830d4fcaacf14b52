"""Second differences and the second-order response against hand-made arrays and kornia."""

from __future__ import annotations

import math

import numpy as np
import torch

from mirage_gsd import geometry as G


def grid(height, width, dtype=torch.float64):
    """Pixel index maps (1, 1, H, W): x = column, y = row."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    return xs[None, None], ys[None, None]


def test_second_order_of_a_plane_is_eps_inside_and_slope_on_the_border():
    a, b, c = 0.7, -1.3, 4.0
    xs, ys = grid(9, 12)
    plane = a * xs + b * ys + c
    response = G.second_order(plane)[0, 0].numpy()
    assert response.shape == (9, 12)
    np.testing.assert_allclose(response[1:-1, 1:-1], math.sqrt(1e-12), rtol=1e-3)
    # replicate padding: at the left column dxx = x[1] - x[0] = a, at the right -a; rows likewise
    np.testing.assert_allclose(response[1:-1, 0], abs(a), rtol=1e-9)
    np.testing.assert_allclose(response[1:-1, -1], abs(a), rtol=1e-9)
    np.testing.assert_allclose(response[0, 1:-1], abs(b), rtol=1e-9)
    np.testing.assert_allclose(response[-1, 1:-1], abs(b), rtol=1e-9)
    np.testing.assert_allclose(response[[0, 0, -1, -1], [0, -1, 0, -1]], math.hypot(a, b), rtol=1e-9)


def test_second_order_replicate_border_on_a_hand_made_array():
    x = np.array([[1.0, 4.0, 2.0, 7.0], [0.0, -3.0, 5.0, 1.0], [2.0, 2.0, 9.0, -1.0]])
    padded = np.pad(x, 1, mode="edge")
    dxx = padded[1:-1, 2:] - 2 * x + padded[1:-1, :-2]
    dyy = padded[2:, 1:-1] - 2 * x + padded[:-2, 1:-1]
    # spot-check the border rule by hand: (0, 0) has dxx = 4 - 1 = 3, dyy = 0 - 1 = -1
    assert (dxx[0, 0], dyy[0, 0]) == (3.0, -1.0)
    expected = np.sqrt(dxx**2 + dyy**2 + 1e-12)
    got_dxx, got_dyy = G.second_differences(torch.from_numpy(x)[None, None])
    np.testing.assert_allclose(got_dxx[0, 0].numpy(), dxx)
    np.testing.assert_allclose(got_dyy[0, 0].numpy(), dyy)
    np.testing.assert_allclose(G.second_order(torch.from_numpy(x)[None, None])[0, 0].numpy(), expected)


def test_second_order_of_a_parabola():
    xs, _ = grid(7, 10)
    dxx, dyy = G.second_differences(xs.square())
    np.testing.assert_allclose(dxx[0, 0, :, 1:-1].numpy(), 2.0)
    np.testing.assert_allclose(dyy[0, 0].numpy(), 0.0)
    np.testing.assert_allclose(G.second_order(xs.square())[0, 0, :, 1:-1].numpy(), 2.0, rtol=1e-9)


def test_second_differences_equal_kornia_filter2d_with_replicate_border():
    # the design card's library op, kept out of the hot path only for speed (bench/kornia_ops.py)
    import kornia

    x = torch.rand(3, 1, 17, 23, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    along_x = torch.tensor([[[0.0, 0.0, 0.0], [1.0, -2.0, 1.0], [0.0, 0.0, 0.0]]], dtype=torch.float64)
    dxx, dyy = G.second_differences(x)
    torch.testing.assert_close(dxx, kornia.filters.filter2d(x, along_x, border_type="replicate"), rtol=0, atol=1e-14)
    torch.testing.assert_close(dyy, kornia.filters.filter2d(x, along_x.transpose(1, 2), border_type="replicate"),
                               rtol=0, atol=1e-14)
