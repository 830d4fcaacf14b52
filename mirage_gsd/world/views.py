"""Views of a Mirage World render like a photo's: the full view and crop views, images and ground truth.

A world is rendered at a native size at least twice the model's input (e.g. 192x256 for 96x128
views), so a crop view is cut from native pixels, as a crop of a photo is, never upsampled from
a low-resolution full render. Images follow the data module's rule (INTER_AREA when both sides
shrink, INTER_LINEAR otherwise); ground truth is resampled bilinearly as disparity (1 / depth),
in which a plane is affine and stays exactly a plane (nearest neighbour left a staircase that
scored DCS 94 on the ground truth itself; OpenCV's INTER_AREA steps at non-integer scales).
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

#: smallest depth (metres) turned into disparity; the world's nearest surface is farther
MIN_DEPTH = 1e-3


def resize_plane(array: np.ndarray, size: tuple[int, int], bilinear: bool = False) -> np.ndarray:
    """(H, W) or (H, W, C) -> ``size`` = (h, w): INTER_AREA when both sides shrink, else INTER_LINEAR;
    ``bilinear``: always INTER_LINEAR (ground truth)."""
    h, w = (int(v) for v in size)
    if array.shape[:2] == (h, w):
        return array.copy()
    shrinks = h <= array.shape[0] and w <= array.shape[1]
    area = shrinks and not bilinear
    return cv2.resize(array, (w, h), interpolation=cv2.INTER_AREA if area else cv2.INTER_LINEAR)


def pixel_box(crop_box: Sequence[float], width: int, height: int) -> tuple[int, int, int, int]:
    """Crop box ``[x1, y1, x2, y2]`` rounded to the pixel slice the data module cuts (end exclusive)."""
    x1, y1, x2, y2 = (int(round(float(v))) for v in crop_box)
    if not (0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height):
        raise ValueError(f"crop_box {list(crop_box)} does not fit inside the {width}x{height} render")
    return x1, y1, x2, y2


def crop_view(array: np.ndarray, crop_box: Sequence[float] | None, size: tuple[int, int],
              bilinear: bool = False) -> np.ndarray:
    """The view of ``crop_box`` (``None``: the whole render) of a native array at ``size`` (h, w)."""
    if crop_box is not None:
        x1, y1, x2, y2 = pixel_box(crop_box, array.shape[1], array.shape[0])
        array = array[y1:y2, x1:x2]
    return resize_plane(np.ascontiguousarray(array), size, bilinear)


def disparity(depth: np.ndarray) -> np.ndarray:
    """Metres -> disparity (1 / depth), float32."""
    return (1.0 / np.maximum(depth.astype(np.float32), MIN_DEPTH)).astype(np.float32)


def disparity_view(depth: np.ndarray, crop_box: Sequence[float] | None, size: tuple[int, int]) -> np.ndarray:
    """Ground-truth disparity of a view: native depth -> disparity -> :func:`crop_view`."""
    return crop_view(disparity(depth), crop_box, size, bilinear=True)
