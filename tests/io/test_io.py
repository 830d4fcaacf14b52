"""The one guarded image decoder: the pixel budget is checked from the header before a pixel is
decoded, and what is over it, a decompression bomb, or no image at all is an error naming the file."""

from __future__ import annotations

import tracemalloc

import cv2
import numpy as np
import pytest

from mirage_gsd.io import (
    DEFAULT_PIXEL_BUDGET,
    PIXEL_BUDGET_ENV,
    ImageDecodeError,
    decode_image,
    exif_orientation,
    image_header,
    load_image,
    load_photo,
    photo_size,
    pixel_budget,
)

from _bad_files import bomb_png, zeros_png


def _peak_bytes(call) -> tuple[int, BaseException | None]:
    """Peak traced allocation (numpy's and OpenCV's arrays included) while ``call`` runs, and what it raised."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    raised = None
    try:
        call()
    except Exception as error:  # noqa: BLE001 - the caller checks what was raised
        raised = error
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak, raised


@pytest.mark.parametrize(("side", "words"), [(30000, "decompression bomb"), (13000, "over the pixel budget")],
                         ids=["over-PILs-limit", "under-PILs-limit"])
def test_a_header_only_bomb_is_refused_from_its_header(tmp_path, side, words):
    path = tmp_path / "bomb.png"
    path.write_bytes(bomb_png(side, side))
    assert path.stat().st_size < 200
    for read in (load_image, load_photo, decode_image):
        peak, raised = _peak_bytes(lambda read=read: read(path))
        assert isinstance(raised, ImageDecodeError), raised
        assert str(raised).startswith(f"{path}: "), raised
        assert words in raised.reason, raised
        assert "50.0 MP" in raised.reason
        assert "\n" not in str(raised)
        assert peak < 2 << 20, peak
    # the header readers that only size a batch or turn a photo do not raise: load_photo names it later
    assert photo_size(path) == (0, 0)
    assert exif_orientation(path) == 1


def test_the_budget_stops_the_allocation_a_decode_would_make(tmp_path, monkeypatch):
    path = tmp_path / "zeros.png"
    path.write_bytes(zeros_png(2000, 2000))  # 4 MP, a few KB on disk
    monkeypatch.setenv(PIXEL_BUDGET_ENV, "1000000")
    peak, raised = _peak_bytes(lambda: load_image(path))
    assert isinstance(raised, ImageDecodeError)
    assert "2000x2000 = 4.0 MP is over the pixel budget of 1.0 MP" in str(raised)
    assert peak < 1 << 20, peak
    monkeypatch.setenv(PIXEL_BUDGET_ENV, "4000000")  # the same file within the budget: decoded, and traced
    peak, raised = _peak_bytes(lambda: load_image(path))
    assert raised is None
    assert peak > 4_000_000 * 12


def test_a_raised_budget_lets_a_large_header_through_to_the_decoder(tmp_path, monkeypatch):
    path = tmp_path / "bomb.png"
    path.write_bytes(bomb_png(15000, 15000))  # 225 MP: PIL itself calls that a bomb (over twice its limit)
    monkeypatch.setenv(PIXEL_BUDGET_ENV, "3e8")
    header = image_header(path)
    assert (header.format, header.width, header.height) == ("PNG", 15000, 15000)
    with pytest.raises(ImageDecodeError, match="OpenCV cannot decode it"):  # its 4 KB of data end early
        decode_image(path)


def test_the_budget_comes_from_the_environment_or_the_default(monkeypatch):
    monkeypatch.delenv(PIXEL_BUDGET_ENV, raising=False)
    assert pixel_budget() == DEFAULT_PIXEL_BUDGET == 50_000_000
    for text, value in (("60000000", 60_000_000), ("60_000_000", 60_000_000), ("6e7", 60_000_000), (" 12 ", 12)):
        monkeypatch.setenv(PIXEL_BUDGET_ENV, text)
        assert pixel_budget() == value
    for text in ("abc", "0", "-5", "1.5", "nan", "inf"):
        monkeypatch.setenv(PIXEL_BUDGET_ENV, text)
        with pytest.raises(ValueError, match=rf"^{PIXEL_BUDGET_ENV}=.*positive whole number.*--max-image-pixels N$"):
            pixel_budget()


def test_files_that_are_no_image_or_larger_than_their_pixels_are_refused(tmp_path):
    text = tmp_path / "notes.png"
    text.write_text("this is a text file named like a photo\n")
    with pytest.raises(ImageDecodeError, match="notes.png: not an image"):
        load_image(text)
    padded = tmp_path / "padded.png"
    ok, encoded = cv2.imencode(".png", np.zeros((2, 2, 3), np.uint8))
    padded.write_bytes(encoded.tobytes() + bytes(9 << 20))  # 9 MB after the image's end
    with pytest.raises(ImageDecodeError, match=r"padded.png: \d+ bytes, more than a 2x2 PNG can take"):
        load_image(padded)
    folder = tmp_path / "a_folder.png"
    folder.mkdir()
    with pytest.raises(ImageDecodeError, match="not a regular file"):
        load_image(folder)


def test_header_and_decode_agree_on_ordinary_images(tmp_path):
    pixels = np.random.default_rng(0).integers(0, 65535, (30, 50, 4), dtype=np.uint16)
    for name in ("deep.png", "deep.tif"):
        cv2.imwrite(str(tmp_path / name), pixels)
        header = image_header(tmp_path / name)
        assert (header.width, header.height) == (50, 30)
        np.testing.assert_array_equal(decode_image(tmp_path / name), pixels)
    cv2.imwrite(str(tmp_path / "photo.jpg"), pixels[..., :3].astype(np.uint8))
    assert image_header(tmp_path / "photo.jpg").format == "JPEG"
    assert load_image(tmp_path / "photo.jpg").shape == (30, 50, 3)
