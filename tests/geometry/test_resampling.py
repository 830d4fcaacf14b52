"""The full view resampled into the crop box against a numpy bilinear written from the rule text."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G


def bilinear_crop(full: np.ndarray, crop_box, image_size, out_size) -> np.ndarray:
    """From the rule text: positions linspace(x1*Wf/W0, x2*Wf/W0, w) etc., clamped, bilinear."""
    hf, wf = full.shape
    w0, h0 = image_size
    h, w = out_size
    x1, y1, x2, y2 = crop_box
    px = np.clip(np.linspace(x1 * wf / w0, x2 * wf / w0, w), 0, wf - 1)
    py = np.clip(np.linspace(y1 * hf / h0, y2 * hf / h0, h), 0, hf - 1)
    out = np.empty((h, w))
    for r, y in enumerate(py):
        for c, x in enumerate(px):
            xa, ya = int(np.floor(x)), int(np.floor(y))
            xb, yb = min(xa + 1, wf - 1), min(ya + 1, hf - 1)
            fx, fy = x - xa, y - ya
            top = full[ya, xa] * (1 - fx) + full[ya, xb] * fx
            bottom = full[yb, xa] * (1 - fx) + full[yb, xb] * fx
            out[r, c] = top * (1 - fy) + bottom * fy
    return out


def test_resample_to_crop_matches_numpy_bilinear():
    rng = np.random.default_rng(10)
    full = rng.normal(size=(2, 1, 9, 13))
    boxes = [[5, 3, 52, 36], [0, 0, 40, 20]]  # the first reaches the right and bottom edges: clamped
    sizes = [[52, 36], [80, 60]]
    out = G.resample_to_crop(torch.from_numpy(full), torch.tensor(boxes), torch.tensor(sizes), (7, 11))
    assert out.shape == (2, 1, 7, 11)
    for i in range(2):
        expected = bilinear_crop(full[i, 0], boxes[i], sizes[i], (7, 11))
        np.testing.assert_allclose(out[i, 0].numpy(), expected, rtol=1e-9, atol=1e-12)
    # float32 too, and the box corners land on the right samples
    out32 = G.resample_to_crop(torch.from_numpy(full).float(), torch.tensor(boxes), torch.tensor(sizes), (7, 11))
    np.testing.assert_allclose(out32.numpy(), out.numpy(), rtol=1e-4, atol=1e-5)
    assert out[0, 0, -1, -1].item() == pytest.approx(full[0, 0, -1, -1])


def test_resample_to_crop_identity_when_the_crop_is_the_whole_grid():
    full = torch.from_numpy(np.random.default_rng(11).normal(size=(1, 1, 6, 8)))
    # image 8x6 sampled at 8 positions from 0 to 7 (box [0, 0, 7, 5] in a 8x6 image)
    out = G.resample_to_crop(full, torch.tensor([[0, 0, 7, 5]]), torch.tensor([[8, 6]]), (6, 8))
    np.testing.assert_allclose(out.numpy(), full.numpy(), rtol=1e-9, atol=1e-12)
