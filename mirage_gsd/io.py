"""File readers shared by the data sets and benchmarks: images, scalar maps, binary masks.

Everything is read with OpenCV (``cv2.IMREAD_UNCHANGED``) so bit depth and alpha survive the
read, then converted here, once, to what the rest of the code expects:

* :func:`load_image`: float32 ``(H, W, 3)`` RGB in [0, 1], whatever the file holds (grayscale,
  BGR, BGRA, 8- or 16-bit).
* :func:`load_map`: float32 ``(H, W)`` scalar map (depth, disparity) from ``.npy``, ``.pfm`` or a
  16-bit PNG divided by a scale (1000 for NYUv2 millimetres, 256 for KITTI).
* :func:`load_mask`: bool ``(H, W)``, True where any colour channel is non-zero.

Every failure is a ``ValueError`` whose message starts with the offending path.
``IMREAD_UNCHANGED`` ignores EXIF orientation: pixels come back as stored, which is what
point annotations made on the stored pixels (DA-2K, DIW) expect.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

PathLike = str | os.PathLike

__all__ = ["load_image", "load_map", "load_mask"]


def _read_unchanged(path: PathLike) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    pixels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise ValueError(f"{path}: OpenCV cannot decode it as an image")
    return pixels


def _to_unit_range(path: PathLike, pixels: np.ndarray) -> np.ndarray:
    if pixels.dtype == np.uint8:
        return pixels.astype(np.float32) / 255.0
    if pixels.dtype == np.uint16:
        return pixels.astype(np.float32) / 65535.0
    if pixels.dtype in (np.float32, np.float64):
        # float images (EXR/TIFF) are taken as already in [0, 1]; clip the overshoot of HDR files
        return np.clip(pixels.astype(np.float32), 0.0, 1.0)
    raise ValueError(f"{path}: unsupported pixel type {pixels.dtype} (expected uint8, uint16 or float)")


def load_image(path: PathLike) -> np.ndarray:
    """Read an image as float32 RGB in [0, 1], shape ``(H, W, 3)``.

    Grayscale is repeated to three channels, alpha is dropped (not composited), 16-bit files
    are divided by 65535, 8-bit by 255.
    """
    pixels = _read_unchanged(path)
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    if pixels.ndim == 2:
        rgb = np.repeat(pixels[:, :, None], 3, axis=2)
    elif pixels.ndim == 3 and pixels.shape[2] == 3:
        rgb = cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    elif pixels.ndim == 3 and pixels.shape[2] == 4:
        rgb = cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGB)
    else:
        raise ValueError(f"{path}: unsupported image layout {pixels.shape}")
    return np.ascontiguousarray(_to_unit_range(path, rgb))


def _read_pfm(path: Path) -> np.ndarray:
    with open(path, "rb") as handle:
        header = handle.readline().strip()
        if header not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file (header {header[:8]!r})")
        size = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", handle.readline())
        scale_line = handle.readline().strip()
        if size is None:
            raise ValueError(f"{path}: malformed PFM size line")
        try:
            scale = float(scale_line)
        except ValueError:
            raise ValueError(f"{path}: malformed PFM scale line {scale_line[:16]!r}") from None
        width, height = int(size.group(1)), int(size.group(2))
        channels = 3 if header == b"PF" else 1
        # a negative scale marks little-endian samples
        dtype = np.dtype("<f4" if scale < 0 else ">f4")
        data = np.frombuffer(handle.read(), dtype=dtype)
    if data.size != width * height * channels:
        raise ValueError(f"{path}: PFM holds {data.size} samples, expected {width * height * channels}")
    # PFM rows are stored bottom to top
    data = data.reshape(height, width, channels)[::-1, :, 0]
    return np.ascontiguousarray(data, dtype=np.float32)


def load_map(path: PathLike, png_scale: float = 1.0, allow_8bit: bool = False) -> np.ndarray:
    """Read a scalar map (depth, disparity) as float32 ``(H, W)``.

    * ``.npy``: taken as is (already in metres / pixels); ``(H, W)``, ``(1, H, W)`` or
      ``(H, W, 1)`` accepted.
    * ``.pfm``: taken as is (Scene Flow-style disparity).
    * image files (PNG, TIFF): integer values divided by ``png_scale`` (NYUv2 1000: mm -> m;
      KITTI 256). An 8-bit file is refused unless ``allow_8bit``: it is almost always a
      colour-mapped visualisation, not data.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        try:
            values = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise ValueError(f"{path}: cannot be read as a .npy array ({error})") from None
        if values.ndim == 3 and values.shape[0] == 1:
            values = values[0]
        elif values.ndim == 3 and values.shape[-1] == 1:
            values = values[..., 0]
        if values.ndim != 2:
            raise ValueError(f"{path}: expected a (H, W) array, got shape {values.shape}")
        return values.astype(np.float32)
    if suffix == ".pfm":
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        return _read_pfm(path)
    pixels = _read_unchanged(path)
    if pixels.ndim == 3:
        if pixels.shape[2] != 1:
            raise ValueError(f"{path}: a scalar map must have one channel, got {pixels.shape[2]}")
        pixels = pixels[:, :, 0]
    if pixels.dtype == np.uint8 and not allow_8bit:
        raise ValueError(f"{path}: 8-bit map (a visualisation?); expected 16-bit PNG, .npy or .pfm")
    if pixels.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise ValueError(f"{path}: unsupported pixel type {pixels.dtype}")
    return pixels.astype(np.float32) / np.float32(png_scale)


def load_mask(path: PathLike) -> np.ndarray:
    """Read a binary mask as bool ``(H, W)``: True where any colour channel is non-zero (alpha ignored).

    ``.npy`` masks are accepted too (non-zero is True).
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        values = load_map(path)
        return values != 0
    pixels = _read_unchanged(path)
    if pixels.ndim == 3:
        # alpha is opaque everywhere in most files: only the colour channels carry the mask
        pixels = pixels[:, :, :3].max(axis=2)
    return pixels != 0
