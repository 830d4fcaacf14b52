"""Dilations, rings/guards/edges/seams and masked smoothing against OpenCV, numpy and kornia."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G


def cv2_dilate(mask: np.ndarray, size: int) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8))


@pytest.mark.parametrize("size", [3, 7, 9])
def test_dilate_matches_opencv(size, blob_masks):
    masks = blob_masks()
    got = G.dilate(torch.from_numpy(masks), size)
    assert got.shape == masks.shape
    for i in range(masks.shape[0]):
        np.testing.assert_array_equal(got[i, 0].numpy(), cv2_dilate(masks[i, 0], size))
    # float {0, 1} masks are accepted as well as bool
    np.testing.assert_array_equal(G.dilate(torch.from_numpy(masks).double(), size).numpy(), got.numpy())


def test_background_mask_is_outside_a_9x9_dilation(blob_masks):
    masks = blob_masks()
    got = G.background_mask(torch.from_numpy(masks), 4)
    for i in range(masks.shape[0]):
        np.testing.assert_array_equal(got[i, 0].numpy(), cv2_dilate(masks[i, 0], 9) == 0)


def test_boundary_masks_match_opencv_and_partition_the_image(blob_masks):
    masks = blob_masks()
    parts = G.boundary_masks(torch.from_numpy(masks))
    total = sum(parts[name] for name in ("roi", "ring", "guard", "background"))
    np.testing.assert_array_equal(total.numpy(), 1.0)
    for name, part in parts.items():
        assert part.shape == masks.shape
        assert set(np.unique(part.numpy())) <= {0.0, 1.0}, name
    for i in range(masks.shape[0]):
        roi = masks[i, 0].astype(np.uint8)
        ring = cv2_dilate(roi, 7) - roi
        guard = cv2_dilate(roi + ring, 3) - (roi + ring)
        np.testing.assert_array_equal(parts["ring"][i, 0].numpy(), ring)
        np.testing.assert_array_equal(parts["guard"][i, 0].numpy(), guard)
        np.testing.assert_array_equal(parts["background"][i, 0].numpy(), (1 - roi) * (1 - ring) * (1 - guard))
    assert parts["ring"].sum() > 0
    assert parts["guard"].sum() > 0


def test_edge_seam_partition_the_ring(blob_masks):
    masks = blob_masks()
    ring = G.boundary_masks(torch.from_numpy(masks))["ring"]
    response = torch.from_numpy(np.random.default_rng(6).normal(size=masks.shape))
    edge, seam = G.edge_seam(ring, response, 0.9)
    np.testing.assert_array_equal((edge + seam).numpy(), ring.numpy())
    assert (edge * seam).sum() == 0
    for i in range(masks.shape[0]):
        on_ring = ring[i, 0].numpy() > 0
        magnitude = np.abs(response[i, 0].numpy())
        threshold = np.quantile(magnitude[on_ring], 0.9)
        np.testing.assert_array_equal(edge[i, 0].numpy() > 0, on_ring & (magnitude >= threshold))
        assert 0.05 < edge[i, 0].sum().item() / on_ring.sum() < 0.2


def test_masked_smooth_is_restricted_to_the_mask(blob_masks):
    rng = np.random.default_rng(7)
    masks = torch.from_numpy(blob_masks())
    value = 3.25
    garbage = torch.from_numpy(rng.normal(size=masks.shape) * 100)
    x = torch.where(masks, torch.full_like(garbage, value), garbage)  # constant on the mask only
    smooth = G.masked_smooth(x, masks)
    assert smooth.shape == x.shape
    np.testing.assert_allclose(smooth.numpy()[masks.numpy()], value, rtol=1e-9)
    # a constant everywhere stays that constant everywhere the mask reaches
    constant = torch.full(masks.shape, -1.5, dtype=torch.float64)
    np.testing.assert_allclose(G.masked_smooth(constant, masks).numpy(), -1.5, rtol=1e-9)


def test_masked_smooth_matches_a_numpy_normalized_gaussian():
    rng = np.random.default_rng(8)
    x = rng.normal(size=(20, 22))
    mask = rng.random((20, 22)) < 0.4
    t = np.arange(13) - 6.0
    k = np.exp(-0.5 * (t / 4.0) ** 2)
    kernel = np.outer(k, k) / k.sum() ** 2
    padded_x, padded_m = np.pad(x * mask, 6), np.pad(mask.astype(float), 6)
    num = np.zeros_like(x)
    den = np.zeros_like(x)
    for dy in range(13):
        for dx in range(13):
            num += kernel[dy, dx] * padded_x[dy:dy + 20, dx:dx + 22]
            den += kernel[dy, dx] * padded_m[dy:dy + 20, dx:dx + 22]
    got = G.masked_smooth(torch.from_numpy(x)[None, None], torch.from_numpy(mask)[None, None])[0, 0].numpy()
    np.testing.assert_allclose(got, num / den, rtol=1e-7)


@pytest.mark.parametrize("size", [3, 7, 15])
def test_binary_dilate_equals_kornia_morphology_dilation(size):
    import kornia

    masks = torch.rand(2, 1, 31, 40, generator=torch.Generator().manual_seed(size)) > 0.9
    expected = kornia.morphology.dilation(masks.float(), torch.ones(size, size)) > 0.5
    assert torch.equal(G.binary_dilate(masks, size), expected)


@pytest.mark.parametrize("size", [3, 9, 23, 45])
def test_grey_dilate_equals_kornia_with_a_zero_border(size):
    import kornia

    values = torch.rand(3, 2, 31, 40, generator=torch.Generator().manual_seed(size))
    sparse = torch.where(values > 0.8, values, torch.zeros_like(values))  # sparse regions, as a floored gate
    signed = values - 0.5  # below the zero border too: the border still wins where a window crosses it
    for maps in (sparse, signed):
        expected = kornia.morphology.dilation(maps, torch.ones(size, size), border_type="constant", border_value=0.0)
        assert torch.equal(G.grey_dilate(maps, size), expected)


def test_grey_dilate_refuses_an_even_square():
    with pytest.raises(ValueError, match="odd"):
        G.grey_dilate(torch.zeros(1, 1, 5, 5), 4)
