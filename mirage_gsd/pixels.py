"""The pixel rules every view follows, for photos and Mirage World renders alike (numpy and OpenCV
only, so the world generator can use them): a crop box rounded to whole pixels inside its image
(:func:`pixel_box`), and one resize rule (:func:`resize_image`): ``cv2.INTER_AREA`` when both sides
shrink, ``cv2.INTER_LINEAR`` otherwise, and always bilinear for ground truth, which keeps a plane a
plane (nearest neighbour left a staircase that scored DCS 94 on the ground truth itself; OpenCV's
INTER_AREA steps at non-integer scales)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np


def pixel_box(crop_box: Sequence[float], width: int, height: int, where: str = "crop_box") -> list[int]:
    """``[x1, y1, x2, y2]`` rounded to whole pixels (the slice ``[y1:y2, x1:x2]``, end exclusive)
    inside the ``width`` x ``height`` image, or a ``ValueError`` naming ``where``."""
    x1, y1, x2, y2 = (int(round(float(v))) for v in crop_box)
    if not (0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height):
        raise ValueError(f"{where}: crop box {list(crop_box)} is outside the {width}x{height} image")
    return [x1, y1, x2, y2]


def resize_image(array: np.ndarray, size: tuple[int, int], bilinear: bool = False) -> np.ndarray:
    """(H, W) or (H, W, C) -> ``size`` = (h, w): INTER_AREA when both sides shrink, else
    INTER_LINEAR; ``bilinear``: always INTER_LINEAR (ground truth)."""
    h, w = (int(v) for v in size)
    shrinks = h <= array.shape[0] and w <= array.shape[1]
    area = shrinks and not bilinear
    return cv2.resize(array, (w, h), interpolation=cv2.INTER_AREA if area else cv2.INTER_LINEAR)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) -> (h, w) bilinearly at pixel centres: exact on planes, so a flat surface stays flat."""
    return resize_image(depth, size, bilinear=True)
