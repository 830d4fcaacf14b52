"""Masked means, spreads, counts and quantiles against numpy, on both sort paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G


def random_masks(rng, batch, height, width, shares=(0.3, 0.6, 0.9)):
    """(B, 1, H, W) bool masks with different pixel counts per sample."""
    masks = np.stack([rng.random((height, width)) < shares[i % len(shares)] for i in range(batch)])
    return torch.from_numpy(masks[:, None])


# both code paths: numpy sort on CPU tensors, torch sort when autograd (or a GPU) is involved
PATHS = ["numpy_sort", "torch_sort"]


def _maybe_grad(x, path):
    return x.clone().requires_grad_(True) if path == "torch_sort" else x


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_masked_quantile_matches_numpy(dtype, path, masked_values):
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(3, 1, 23, 29))).to(dtype)
    mask = random_masks(rng, 3, 23, 29)
    qs = [0.0, 0.01, 0.1, 0.25, 0.5, 0.9, 0.99, 1.0]
    got = G.masked_quantile(_maybe_grad(x, path), mask, qs).detach()
    assert got.shape == (3, len(qs))
    for i in range(3):
        values = masked_values(x, mask, i)
        np.testing.assert_allclose(got[i].numpy(), np.quantile(values, qs), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("path", PATHS)
def test_masked_quantile_q_point_one_on_5041_pixels_float32(path, masked_values):
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.random((2, 1, 71, 71)).astype(np.float32))
    mask = torch.ones(2, 1, 71, 71, dtype=torch.bool)
    mask[1, 0, 0, 0] = False  # 5040 pixels next to 5041
    got = G.masked_quantile(_maybe_grad(x, path), mask, 0.1).detach()
    for i in range(2):
        values = masked_values(x, mask, i)
        assert got[i, 0].item() == pytest.approx(float(np.quantile(values, 0.1)), rel=1e-6)
    # the exact 10% element must stay in the ">= quantile" set
    upper = G.mean_above_quantile(_maybe_grad(x, path), mask, 0.1).detach()
    for i in range(2):
        values = masked_values(x, mask, i)
        expected = values[values >= np.quantile(values, 0.1)]
        assert upper[i].item() == pytest.approx(float(expected.mean()), rel=1e-6)


def test_masked_quantile_empty_mask_gives_zeros():
    x = torch.randn(2, 1, 5, 6)
    mask = torch.zeros(2, 1, 5, 6, dtype=torch.bool)
    mask[1, 0, 2, 3] = True
    got = G.masked_quantile(x, mask, [0.1, 0.9])
    np.testing.assert_array_equal(got[0].numpy(), 0.0)
    np.testing.assert_allclose(got[1].numpy(), x[1, 0, 2, 3].item())


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("ties", [False, True], ids=["distinct", "ties"])
def test_top_share_sum_and_mean_above_quantile_match_numpy(dtype, path, ties, masked_values):
    rng = np.random.default_rng(2)
    data = rng.random((3, 1, 31, 37)) * 4
    data = np.round(data) if ties else data  # heavy ties: ">=" must keep every tied value
    x = torch.from_numpy(data).to(dtype)
    mask = random_masks(rng, 3, 31, 37)
    top = G.top_share_sum(_maybe_grad(x, path), mask, 0.1).detach()
    upper_01 = G.mean_above_quantile(_maybe_grad(x, path), mask, 0.1).detach()
    upper_09 = G.mean_above_quantile(_maybe_grad(x, path), mask, 0.9).detach()
    both = G.top_sum_and_upper_mean(_maybe_grad(x, path), mask, 0.1, 0.1)
    rtol = 1e-5 if dtype == torch.float32 else 1e-10
    for i in range(3):
        values = masked_values(x, mask, i).astype(np.float64)
        k = math.ceil(0.1 * values.size)
        assert top[i].item() == pytest.approx(np.sort(values)[::-1][:k].sum(), rel=rtol)
        for q, got in ((0.1, upper_01), (0.9, upper_09)):
            threshold = np.quantile(masked_values(x, mask, i), q)
            assert got[i].item() == pytest.approx(values[values >= threshold].mean(), rel=rtol)
    np.testing.assert_allclose(both[0].detach().numpy(), top.numpy(), rtol=1e-12)
    np.testing.assert_allclose(both[1].detach().numpy(), upper_01.numpy(), rtol=1e-12)


def test_masked_mean_std_count(masked_values):
    rng = np.random.default_rng(3)
    x = torch.from_numpy(rng.normal(size=(3, 1, 8, 9)))
    mask = random_masks(rng, 3, 8, 9)
    mask[2] = False
    counts = G.masked_count(mask)
    means = G.masked_mean(x, mask)
    stds = G.masked_std(x, mask)
    for i in range(2):
        values = masked_values(x, mask, i)
        assert counts[i].item() == values.size
        assert means[i].item() == pytest.approx(values.mean())
        assert stds[i].item() == pytest.approx(values.std())
    assert (counts[2].item(), means[2].item()) == (0, 0.0)


def test_quantile_normalize(masked_values):
    rng = np.random.default_rng(4)
    x = torch.from_numpy(rng.normal(size=(3, 1, 12, 12)) * 5 + 2)
    mask = torch.zeros(3, 1, 12, 12, dtype=torch.bool)
    mask[0, 0, :4, :8] = True  # 32 pixels: enough
    mask[1, 0].view(-1)[:31] = True  # 31 pixels: too few -> zeros
    mask[2] = torch.from_numpy(rng.random((12, 12)) < 0.5)
    out = G.quantile_normalize(x, mask)
    assert out.shape == x.shape
    assert out.min() >= 0.0
    assert out.max() <= 1.0
    np.testing.assert_array_equal(out[1].numpy(), 0.0)
    for i in (0, 2):
        q1, q99 = np.quantile(masked_values(x, mask, i), [0.01, 0.99])
        expected = np.clip((x[i, 0].numpy() - q1) / (q99 - q1 + 1e-6), 0, 1)
        np.testing.assert_allclose(out[i, 0].numpy(), expected, rtol=1e-9, atol=1e-12)
        assert 0.0 < out[i, 0].numpy()[mask[i, 0].numpy()].mean() < 1.0
