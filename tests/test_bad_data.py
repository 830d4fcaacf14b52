"""Bad images are errors naming the file (not grey pixels), and a run skips, counts and names them."""

from __future__ import annotations

import io as bytes_io

import cv2
import numpy as np
import pytest
from PIL import Image

from mirage_gsd.io import ImageDecodeError, load_image


def _pixels(height: int = 60, width: int = 80) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (rng.random((height, width, 3)) * 255).astype(np.uint8)


def _truncate(path, keep: float = 0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_truncated_image_is_an_error_naming_the_file(tmp_path, suffix):
    path = tmp_path / f"cut{suffix}"
    cv2.imwrite(str(path), _pixels())
    _truncate(path)
    with pytest.raises(ImageDecodeError, match="truncated") as info:
        load_image(path)
    assert str(info.value).startswith(str(path))
    assert info.value.path == path
    assert isinstance(info.value, ValueError)  # callers catching ValueError keep working


def test_opencv_alone_returns_pixels_for_a_truncated_jpeg(tmp_path):
    # the reason for the end-marker check: without it a cut JPEG trains on grey rows
    path = tmp_path / "cut.jpg"
    cv2.imwrite(str(path), _pixels())
    assert cv2.imread(str(_truncate(path)), cv2.IMREAD_UNCHANGED) is not None


def _jpeg_bytes(options: dict) -> bytes:
    image = Image.fromarray(_pixels())
    buffer = bytes_io.BytesIO()
    if options.get("thumbnail"):
        # an EXIF block holding a thumbnail JPEG: its own scan and end marker sit before the main scan
        thumbnail = bytes_io.BytesIO()
        Image.fromarray(_pixels(8, 8)).save(thumbnail, "JPEG")
        exif = Image.Exif()
        exif[0x010E] = "a scene"
        image.save(buffer, "JPEG", exif=exif.tobytes() + thumbnail.getvalue())
    else:
        image.save(buffer, "JPEG", **options)
    return buffer.getvalue()


def test_truncated_jpeg_with_a_thumbnail_is_an_error(tmp_path):
    path = tmp_path / "cut.jpg"
    path.write_bytes(_jpeg_bytes({"thumbnail": True}))
    with pytest.raises(ImageDecodeError, match="truncated"):
        load_image(_truncate(path, keep=0.8))


@pytest.mark.parametrize("options", [{}, {"progressive": True}, {"thumbnail": True}])
def test_complete_jpegs_load(tmp_path, options):
    buffer = bytes_io.BytesIO(_jpeg_bytes(options))
    path = tmp_path / "ok.jpg"
    path.write_bytes(buffer.getvalue() + b"appended trailer")  # data after EOI (motion photos) is allowed
    loaded = load_image(path)
    assert loaded.shape == (60, 80, 3)
    reference = np.asarray(Image.open(bytes_io.BytesIO(buffer.getvalue())).convert("RGB"), dtype=np.float32) / 255
    assert np.abs(loaded - reference).max() < 4 / 255  # same decode up to libjpeg's IDCT rounding


def test_complete_png_loads_exactly(tmp_path):
    path = tmp_path / "ok.png"
    pixels = _pixels()
    cv2.imwrite(str(path), pixels[:, :, ::-1])
    np.testing.assert_array_equal(load_image(path), pixels.astype(np.float32) / 255)


def test_missing_empty_and_garbage_files_are_decode_errors(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "garbage.jpg").write_bytes(b"not an image at all")
    for name in ("missing.png", "empty.png", "garbage.jpg"):
        with pytest.raises(ImageDecodeError) as info:
            load_image(tmp_path / name)
        assert str(info.value).startswith(str(tmp_path / name))
