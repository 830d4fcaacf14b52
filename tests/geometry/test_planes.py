"""Ring-plane fits: a known plane recovered, ridge shrinkage, evaluation inverting the fit."""

from __future__ import annotations

import numpy as np
import torch

from mirage_gsd import geometry as G


def unit_grid(height, width):
    xs, ys = np.meshgrid(np.linspace(-1, 1, width), np.linspace(-1, 1, height))
    return xs, ys


def test_fit_planes_recovers_a_known_plane_and_fits_each_weight_map():
    height, width = 16, 20
    xs, ys = unit_grid(height, width)
    left_plane, right_plane = (0.3, -1.2, 0.5), (-2.0, 0.4, 1.5)
    z = np.where(xs < 0, left_plane[0] * xs + left_plane[1] * ys + left_plane[2],
                 right_plane[0] * xs + right_plane[1] * ys + right_plane[2])
    rng = np.random.default_rng(12)
    weights = np.stack([xs < 0, xs >= 0, np.ones_like(xs, bool)]).astype(np.float64)
    soft = rng.random((height, width))
    weights = np.concatenate([weights, soft[None]])  # K = 4, the last one non-binary
    coeffs = G.fit_planes(torch.from_numpy(z)[None, None], torch.from_numpy(weights)[None], ridge=1e-10)
    assert coeffs.shape == (1, 4, 3)
    np.testing.assert_allclose(coeffs[0, 0].numpy(), left_plane, atol=1e-7)
    np.testing.assert_allclose(coeffs[0, 1].numpy(), right_plane, atol=1e-7)
    basis = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1)
    for k in (2, 3):
        root = np.sqrt(weights[k].ravel())[:, None]
        expected = np.linalg.lstsq(basis * root, z.ravel() * root[:, 0], rcond=None)[0]
        np.testing.assert_allclose(coeffs[0, k].numpy(), expected, atol=1e-7)
    assert not np.allclose(coeffs[0, 2].numpy(), coeffs[0, 3].numpy())


def test_fit_planes_ridge_shrinks_towards_zero():
    xs, ys = unit_grid(8, 8)
    z = torch.from_numpy(2 * xs - ys + 3)[None, None]
    weights = torch.ones(1, 1, 8, 8, dtype=torch.float64)
    exact = G.fit_planes(z, weights, ridge=1e-10)
    shrunk = G.fit_planes(z, weights, ridge=50.0)
    assert (shrunk.abs() < exact.abs()).all()


def test_eval_planes_inverts_fit_planes():
    coeffs = torch.tensor([[[0.5, -0.25, 2.0], [1.0, 1.0, -1.0]], [[0.0, 3.0, 0.1], [-2.0, 0.0, 0.0]]], dtype=torch.float64)
    planes = G.eval_planes(coeffs, 11, 13)
    assert planes.shape == (2, 2, 11, 13)
    xs, ys = unit_grid(11, 13)
    np.testing.assert_allclose(planes[0, 0].numpy(), 0.5 * xs - 0.25 * ys + 2.0, atol=1e-12)
    weights = torch.ones(2, 1, 11, 13, dtype=torch.float64)
    for k in range(2):
        refit = G.fit_planes(planes[:, k:k + 1], weights, ridge=1e-10)
        np.testing.assert_allclose(refit[:, 0].numpy(), coeffs[:, k].numpy(), atol=1e-7)
