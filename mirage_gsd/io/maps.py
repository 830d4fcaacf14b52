"""Scalar maps and binary masks: :func:`load_map` reads depth or disparity as float32 ``(H, W)``
from ``.npy``, ``.pfm`` or a 16-bit PNG divided by a scale (1000 for NYUv2 millimetres, 256 for
KITTI); :func:`load_binary_mask` reads bool ``(H, W)``, True where any colour channel is non-zero. Image
files go through the guarded decoder, ``.npy`` files through the guarded reader; every failure is
a ``ValueError`` naming the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mirage_gsd.io.files import read_npy
from mirage_gsd.io.images import PathLike, decode_image


def load_map(path: PathLike, png_scale: float = 1.0, allow_8bit: bool = False) -> np.ndarray:
    """Read a scalar map (depth, disparity) as float32 ``(H, W)``.

    * ``.npy``: taken as is (already in metres / pixels); ``(H, W)``, ``(1, H, W)`` or
      ``(H, W, 1)`` accepted; read by :func:`mirage_gsd.io.read_npy` (numeric, within its budget).
    * ``.pfm``: taken as is (Scene Flow-style disparity).
    * image files (PNG, TIFF): integer values divided by ``png_scale`` (NYUv2 1000: mm -> m;
      KITTI 256). An 8-bit file is refused unless ``allow_8bit``: it is almost always a
      colour-mapped visualisation, not data.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        values = read_npy(path)  # a regular file whose header is within the per-array budget
        if values.ndim == 3 and values.shape[0] == 1:
            values = values[0]
        elif values.ndim == 3 and values.shape[-1] == 1:
            values = values[..., 0]
        if values.ndim != 2:
            raise ValueError(f"{path}: expected a (H, W) array, got shape {values.shape}")
        return values.astype(np.float32, copy=False)
    if suffix == ".pfm":
        # OpenCV reads PFM (either byte order, rows stored bottom to top); a colour PF keeps its first channel
        pixels = decode_image(path)
        return np.ascontiguousarray(pixels[:, :, -1] if pixels.ndim == 3 else pixels, dtype=np.float32)
    pixels = decode_image(path)
    if pixels.ndim == 3:
        if pixels.shape[2] != 1:
            raise ValueError(f"{path}: a scalar map must have one channel, got {pixels.shape[2]}")
        pixels = pixels[:, :, 0]
    if pixels.dtype == np.uint8 and not allow_8bit:
        raise ValueError(f"{path}: 8-bit map (a visualisation?); expected 16-bit PNG, .npy or .pfm")
    if pixels.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise ValueError(f"{path}: unsupported pixel type {pixels.dtype}")
    return np.divide(pixels, np.float32(png_scale), dtype=np.float32)  # one float32 copy, not two


def load_binary_mask(path: PathLike) -> np.ndarray:
    """Read a binary mask as bool ``(H, W)``: True where any colour channel is non-zero (alpha ignored).

    ``.npy`` masks are accepted too (non-zero is True).
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        values = load_map(path)
        return values != 0
    pixels = decode_image(path)
    if pixels.ndim == 3:
        # alpha is opaque everywhere in most files: only the colour channels carry the mask
        pixels = pixels[:, :, :3].max(axis=2)
    return pixels != 0
