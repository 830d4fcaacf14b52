"""Background z-statistics against numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G


def test_background_zstats(masked_values):
    rng = np.random.default_rng(9)
    x = torch.from_numpy(rng.normal(size=(2, 1, 10, 11)) * 3 + 1)
    background = torch.from_numpy(rng.random((2, 1, 10, 11)) < 0.5)
    background[1] = False  # empty background: whole-image statistics
    mu, sigma = G.background_zstats(x, background)
    assert mu.shape == sigma.shape == (2, 1, 1, 1)
    values = masked_values(x, background, 0)
    assert mu[0].item() == pytest.approx(values.mean())
    assert sigma[0].item() == pytest.approx(values.std())
    whole = x[1, 0].numpy()
    assert mu[1].item() == pytest.approx(whole.mean())
    assert sigma[1].item() == pytest.approx(whole.std())
    z = G.zscore(x, mu, sigma)
    assert masked_values(z, background, 0).mean() == pytest.approx(0.0, abs=1e-12)
    assert masked_values(z, background, 0).std() == pytest.approx(1.0)
    # a constant background has std clamped, not zero
    _, flat_sigma = G.background_zstats(torch.ones(1, 1, 4, 4), torch.ones(1, 1, 4, 4, dtype=torch.bool))
    assert flat_sigma.item() == pytest.approx(1e-6)
