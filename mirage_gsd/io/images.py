"""The one guarded image decoder and the one image-to-tensor conversion.

Every reader of the project (scenes, photos, negatives, archives, the world, the probe) goes
through :func:`decode_image`: the header is read first (PIL reads width and height without
decoding) and an image over the pixel budget (:func:`pixel_budget`, 50 MP unless
``--max-image-pixels`` / ``MIRAGE_MAX_IMAGE_PIXELS`` raise it), a file larger than its pixels can
need, or one that is no image at all is an :class:`ImageDecodeError` before a byte is decoded.

Everything is read with OpenCV (``cv2.IMREAD_UNCHANGED``) so bit depth and alpha survive the
read, then converted here, once: :func:`load_image` gives float32 ``(H, W, 3)`` RGB in [0, 1],
whatever the file holds (grayscale, BGR, BGRA, 8- or 16-bit). A file that cannot be turned into
pixels (missing, undecodable, truncated) raises :class:`ImageDecodeError` (a ``ValueError`` whose
message starts with the path), so a loop over many images can skip that one and go on. OpenCV
decodes a truncated JPEG into grey rows without an error, so JPEG and PNG files are checked for
their end marker (EOI, IEND) before decoding. ``IMREAD_UNCHANGED`` ignores EXIF orientation:
pixels come back as stored, which is what point annotations made on the stored pixels (DA-2K,
DIW) expect (:func:`mirage_gsd.io.photos.load_photo` turns a photo upright).
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

PathLike = str | os.PathLike

_JPEG_START, _JPEG_SCAN, _JPEG_END = b"\xff\xd8", b"\xff\xda", b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class ImageDecodeError(ValueError):
    """An image file that cannot be read as pixels; ``path`` names it, the message starts with it."""

    def __init__(self, path: PathLike, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


def _jpeg_problem(data: bytes) -> str | None:
    """Why a JPEG byte string is incomplete, or None.

    Header segments are skipped by their lengths (an EXIF thumbnail carries its own EOI); after
    the first scan, byte stuffing keeps ``FF D9`` out of the entropy-coded data, so the first one
    found is the image's end (bytes appended after it, as in motion photos, are allowed).
    """
    position = 2
    while True:
        if position + 4 > len(data):
            return "truncated JPEG (ends inside its header)"
        if data[position] != 0xFF:
            return f"malformed JPEG (no marker at byte {position})"
        marker = data[position + 1]
        if marker == 0xFF:  # fill bytes before a marker
            position += 1
            continue
        if marker == 0xDA:
            break
        if marker == 0xD9:
            return "malformed JPEG (ends before its first scan)"
        position += 2 + int.from_bytes(data[position + 2 : position + 4], "big")
    if data.find(_JPEG_END, position + 2) < 0:
        return "truncated JPEG (no end-of-image marker after its scan data)"
    return None


def _png_problem(data: bytes) -> str | None:
    """Why a PNG byte string is incomplete (chunks walked by their lengths up to IEND), or None."""
    position = len(_PNG_SIGNATURE)
    while position + 8 <= len(data):
        length = int.from_bytes(data[position : position + 4], "big")
        kind = data[position + 4 : position + 8]
        end = position + 12 + length  # length, type, data, CRC
        if end > len(data):
            return f"truncated PNG (its {kind.decode('latin-1')!r} chunk runs past the end of the file)"
        if kind == b"IEND":
            return None
        position = end
    return "truncated PNG (no IEND chunk)"


def check_complete(path: PathLike, data: bytes) -> None:
    """Raise :class:`ImageDecodeError` if ``data`` (the bytes of ``path``) is a JPEG or PNG cut short.

    Other formats pass: OpenCV refuses those it cannot decode itself.
    """
    if data.startswith(_JPEG_START):
        problem = _jpeg_problem(data)
    elif data.startswith(_PNG_SIGNATURE):
        problem = _png_problem(data)
    else:
        problem = None
    if problem is not None:
        raise ImageDecodeError(path, problem)


# --- the guarded decoder: the header is checked before any pixel is decoded ------------------

#: top-level flag and environment variable that set the pixel budget of every image read
PIXEL_BUDGET_FLAG = "--max-image-pixels"
PIXEL_BUDGET_ENV = "MIRAGE_MAX_IMAGE_PIXELS"
#: 50 MP admits every phone camera's photo (12-50 MP) and 45-50 MP full-frame cameras; decoded as
#: float32 RGB (12 bytes a pixel) such a photo already takes 600 MB of a data-loader worker
DEFAULT_PIXEL_BUDGET = 50_000_000
#: no encoding read here needs more than 32 bytes a pixel (4 channels of float64, uncompressed);
#: the slack holds metadata, ICC profiles and the video a motion photo appends after its image
MAX_BYTES_PER_PIXEL = 32
FILE_SLACK_BYTES = 8 << 20


def pixel_budget() -> int:
    """The most pixels (width x height) an image may have: ``MIRAGE_MAX_IMAGE_PIXELS`` (set by
    ``python -m mirage_gsd --max-image-pixels N``), else :data:`DEFAULT_PIXEL_BUDGET`.

    Raises ``ValueError`` naming the variable when it is not a positive whole number.
    """
    text = os.environ.get(PIXEL_BUDGET_ENV, "").strip()
    if not text:
        return DEFAULT_PIXEL_BUDGET
    try:
        number = float(text)  # 60000000, 60_000_000 and 6e7 all say the same
    except ValueError:
        number = float("nan")
    if not (number.is_integer() and number >= 1):
        raise ValueError(f"{PIXEL_BUDGET_ENV}={text!r}: the pixel budget must be a positive whole number "
                         f"(width x height, e.g. {DEFAULT_PIXEL_BUDGET}); set it with python -m mirage_gsd "
                         f"{PIXEL_BUDGET_FLAG} N")
    return int(number)


def _megapixels(pixels: int) -> str:
    return f"{pixels / 1e6:.1f} MP"


# the EXIF Orientation tag (1 = as stored)
EXIF_ORIENTATION = 0x0112


@dataclass(frozen=True)
class ImageHeader:
    """What an image file says about itself before decoding: PIL's ``format`` name, the stored
    ``width`` x ``height`` and the EXIF ``orientation`` (1 = as stored)."""

    format: str
    width: int
    height: int
    orientation: int = 1

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def byte_limit(self) -> int:
        """The largest file (or archive member) an image of this size can honestly take."""
        return self.pixels * MAX_BYTES_PER_PIXEL + FILE_SLACK_BYTES


def image_header(path: PathLike, data: bytes | BinaryIO | None = None, budget: int | None = None) -> ImageHeader:
    """The header of the image ``path`` (or of ``data``: its first bytes, or the file already
    open), checked against the pixel budget (default :func:`pixel_budget`) without decoding a pixel.

    Raises :class:`ImageDecodeError` naming ``path`` when it is missing, not an image PIL knows
    (JPEG, PNG, WebP, BMP, TIFF, PPM/PFM, ...), or over the budget (a decompression bomb: a few
    hundred bytes of PNG can claim 30000x30000 pixels).
    """
    import io as bytes_io
    import warnings

    from PIL import Image, UnidentifiedImageError

    budget = pixel_budget() if budget is None else budget
    limit = Image.MAX_IMAGE_PIXELS
    if limit is not None and budget > limit:
        # PIL refuses above twice its own limit whatever the caller allows: a budget raised past it
        # lifts PIL's limit to the budget for the rest of the process
        Image.MAX_IMAGE_PIXELS = budget
    if data is None:
        if not Path(path).is_file():
            raise ImageDecodeError(path, "no such file" if not Path(path).exists() else "not a regular file")
        if Path(path).stat().st_size == 0:
            raise ImageDecodeError(path, "empty file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the budget below decides
            source = Path(path) if data is None else bytes_io.BytesIO(data) if isinstance(data, bytes) else data
            with Image.open(source) as image:  # a file object given stays open
                width, height = image.size
                name = image.format or "image"
                # PNG's getexif decodes the whole image to look for a late eXIf chunk: only an early one counts
                has_exif = name != "PNG" or "exif" in image.info
                try:
                    orientation = int(image.getexif().get(EXIF_ORIENTATION, 1)) if has_exif else 1
                except Exception:  # noqa: BLE001 - a broken EXIF block means "as stored"
                    orientation = 1
    except Image.DecompressionBombError as error:
        # PIL's own check, at twice its limit, came first: its message holds the pixel count
        claimed = re.search(r"\((\d+) pixels\)", str(error))
        size = f"{_megapixels(int(claimed.group(1)))}, " if claimed else ""
        raise ImageDecodeError(path, f"a decompression bomb ({size}over the pixel budget of {_megapixels(budget)} "
                                     f"and PIL's limit; refused from its header, not decoded)") from None
    except UnidentifiedImageError:
        raise ImageDecodeError(path, "not an image (no JPEG, PNG, WebP, BMP, TIFF or other header PIL knows)") from None
    except (OSError, ValueError, SyntaxError, EOFError, struct.error) as error:
        raise ImageDecodeError(path, f"unreadable image header ({error})") from None
    header = ImageHeader(name, int(width), int(height), orientation)
    if header.pixels > budget:
        raise ImageDecodeError(
            path, f"{width}x{height} = {_megapixels(header.pixels)} is over the pixel budget of "
                  f"{_megapixels(budget)} (refused from its header, not decoded; raise it with python -m "
                  f"mirage_gsd {PIXEL_BUDGET_FLAG} N or {PIXEL_BUDGET_ENV}=N)")
    return header


def decode_image(path: PathLike, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """The one guarded image decoder: the pixels of ``path`` as OpenCV decodes them (``flags``:
    as stored by default; bit depth and alpha kept).

    Before decoding: :func:`image_header` (an image, within the pixel budget), the file no larger
    than such an image can be, and :func:`check_complete` (no truncated JPEG/PNG). Every failure is
    an :class:`ImageDecodeError` naming the file, so a loop over many images skips that one.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageDecodeError(path, "no such file" if not path.exists() else "not a regular file")
    try:
        with open(path, "rb") as handle:  # one open for the header and the bytes
            size = os.fstat(handle.fileno()).st_size
            if size == 0:
                raise ImageDecodeError(path, "empty file")
            header = image_header(path, handle)
            if size > header.byte_limit:
                raise ImageDecodeError(path, f"{size} bytes, more than a {header.width}x{header.height} "
                                             f"{header.format} can take ({header.byte_limit})")
            handle.seek(0)
            data = handle.read()
    except OSError as error:
        raise ImageDecodeError(path, f"cannot be read ({error.strerror or error})") from None
    check_complete(path, data)
    # decode from the bytes already read: one read, and non-ASCII paths work on every platform
    pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if pixels is None:
        raise ImageDecodeError(path, "OpenCV cannot decode it as an image")
    if flags == cv2.IMREAD_UNCHANGED and pixels.shape[:2] != (header.height, header.width):
        raise ImageDecodeError(path, f"decoded as {pixels.shape[1]}x{pixels.shape[0]}, its header says "
                                     f"{header.width}x{header.height}")
    return pixels


#: what an integer image is divided by to reach [0, 1]
_UNIT_SCALE = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}


def _rgb_view(path: PathLike, pixels: np.ndarray) -> np.ndarray:
    """``pixels`` as decoded (gray, BGR or BGRA) seen as (H, W, 3) RGB without a copy: gray
    broadcast to three channels, BGR(A) read backwards (alpha dropped, not composited)."""
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    if pixels.ndim == 2:
        return np.broadcast_to(pixels[:, :, None], (*pixels.shape, 3))
    if pixels.ndim == 3 and pixels.shape[2] in (3, 4):
        return pixels[:, :, 2::-1]
    raise ImageDecodeError(path, f"unsupported image layout {pixels.shape}")


def rgb_float(pixels: np.ndarray, path: PathLike) -> np.ndarray:
    """Decoded ``pixels`` (gray, BGR or BGRA; 8- or 16-bit or float, as :func:`decode_image` gives
    them) as float32 (H, W, 3) RGB in [0, 1]: 8-bit divided by 255, 16-bit by 65535, float clipped.

    Written straight into the one float32 array it returns: a 48-MP photo peaks at its decoded
    pixels plus that array (about 600 MB for 8-bit), where a channel swap, a cast and a division
    one after another held four full copies (1.7 GB for a 16-bit one)."""
    rgb = _rgb_view(path, pixels)
    out = np.empty(rgb.shape, np.float32)
    if pixels.dtype in _UNIT_SCALE:
        np.divide(rgb, np.float32(_UNIT_SCALE[pixels.dtype]), out=out, dtype=np.float32)
    elif pixels.dtype in (np.float32, np.float64):
        # float images (EXR/TIFF) are taken as already in [0, 1]; clip the overshoot of HDR files
        np.clip(rgb, 0.0, 1.0, out=out, casting="same_kind")
    else:
        raise ImageDecodeError(path, f"unsupported pixel type {pixels.dtype} (expected uint8, uint16 or float)")
    return out


def load_image(path: PathLike) -> np.ndarray:
    """Read an image as float32 RGB in [0, 1], shape ``(H, W, 3)``.

    Grayscale is repeated to three channels, alpha is dropped (not composited), 16-bit files
    are divided by 65535, 8-bit by 255 (:func:`rgb_float`). Raises :class:`ImageDecodeError` for
    a missing, undecodable or truncated file.
    """
    return rgb_float(decode_image(path), path)


def image_tensor(image: np.ndarray):
    """(H, W, C) image -> (C, H, W) float32 tensor: the one image-to-tensor conversion
    (:func:`kornia.utils.image_to_tensor` on a contiguous float32 copy)."""
    from kornia.utils import image_to_tensor

    return image_to_tensor(np.ascontiguousarray(image, dtype=np.float32), keepdim=True)
