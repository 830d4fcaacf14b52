"""The readers' conversions: images to float RGB in [0, 1] (gray, alpha, 16-bit), scalar maps
(16-bit PNG with a scale, .npy, .pfm; 8-bit refused), masks from any colour channel."""

import cv2
import numpy as np
import pytest

from mirage_gsd.io import load_binary_mask, load_image, load_map


def test_load_image_grayscale(tmp_path):
    path = tmp_path / "gray.png"
    cv2.imwrite(str(path), np.full((3, 4), 51, np.uint8))
    image = load_image(path)
    assert image.shape == (3, 4, 3)
    assert image.dtype == np.float32
    np.testing.assert_allclose(image, 51 / 255)


def test_load_image_rgba_drops_alpha_and_swaps_to_rgb(tmp_path):
    path = tmp_path / "rgba.png"
    pixels = np.zeros((2, 2, 4), np.uint8)
    pixels[..., 0], pixels[..., 1], pixels[..., 2], pixels[..., 3] = 10, 20, 30, 40  # B, G, R, A
    cv2.imwrite(str(path), pixels)
    image = load_image(path)
    assert image.shape == (2, 2, 3)
    np.testing.assert_allclose(image[0, 0], np.array([30, 20, 10]) / 255, rtol=1e-6)


def test_load_image_16bit(tmp_path):
    path = tmp_path / "deep.png"
    pixels = np.array([[0, 65535], [13107, 32768]], np.uint16)
    cv2.imwrite(str(path), pixels)
    image = load_image(path)
    np.testing.assert_allclose(image[..., 0], np.array([[0.0, 1.0], [0.2, 32768 / 65535]]), rtol=1e-6)
    colour = tmp_path / "deep_rgb.png"
    cv2.imwrite(str(colour), np.dstack([np.full((2, 2), v, np.uint16) for v in (0, 0, 65535)]))  # B, G, R
    np.testing.assert_allclose(load_image(colour)[0, 0], [1.0, 0.0, 0.0])


def test_load_image_errors_name_the_file(tmp_path):
    missing = tmp_path / "nothere.png"
    with pytest.raises(ValueError, match="nothere.png"):
        load_image(missing)
    broken = tmp_path / "broken.png"
    broken.write_text("not an image")
    with pytest.raises(ValueError, match="broken.png"):
        load_image(broken)


def test_load_map_png_scale_npy_pfm_and_8bit_refusal(tmp_path):
    png = tmp_path / "depth.png"
    cv2.imwrite(str(png), np.array([[1000, 2500]], np.uint16))
    np.testing.assert_allclose(load_map(png, png_scale=1000.0), [[1.0, 2.5]])
    npy = tmp_path / "depth.npy"
    np.save(npy, np.array([[[0.5, 7.0]]], np.float64))  # (1, H, W) is squeezed
    np.testing.assert_allclose(load_map(npy), [[0.5, 7.0]])
    pfm = tmp_path / "disp.pfm"
    rows = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], np.float32)
    # PFM: header, size, negative scale = little endian, rows stored bottom first
    pfm.write_bytes(b"Pf\n3 2\n-1.0\n" + rows[::-1].astype("<f4").tobytes())
    np.testing.assert_allclose(load_map(pfm), rows)
    eight = tmp_path / "vis.png"
    cv2.imwrite(str(eight), np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="vis.png.*8-bit"):
        load_map(eight)


def test_load_mask_any_colour_channel(tmp_path):
    path = tmp_path / "mask.png"
    pixels = np.zeros((2, 2, 4), np.uint8)
    pixels[..., 3] = 255  # opaque alpha must not count
    pixels[0, 1, 2] = 255
    cv2.imwrite(str(path), pixels)
    np.testing.assert_array_equal(load_binary_mask(path), [[False, True], [False, False]])
