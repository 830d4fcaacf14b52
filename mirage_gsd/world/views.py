"""Views of a Mirage World render like a photo's: the full view and crop views, images and ground truth.

A world is rendered at a native size at least twice the model's input (e.g. 192x256 for 96x128
views), so a crop view is cut from native pixels, as a crop of a photo is, never upsampled from
a low-resolution full render. Images follow the one resize rule (:mod:`mirage_gsd.pixels`: INTER_AREA when both
sides shrink, INTER_LINEAR otherwise); ground truth is resampled bilinearly as disparity (1 / depth),
in which a plane is affine and stays exactly a plane (nearest neighbour left a staircase that
scored DCS 94 on the ground truth itself; OpenCV's INTER_AREA steps at non-integer scales).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mirage_gsd.pixels import pixel_box, resize_image

#: smallest depth (metres) turned into disparity; the world's nearest surface is farther
MIN_DEPTH = 1e-3


def crop_view(array: np.ndarray, crop_box: Sequence[float] | None, size: tuple[int, int],
              bilinear: bool = False) -> np.ndarray:
    """The view of ``crop_box`` (``None``: the whole render) of a native array at ``size`` (h, w)."""
    if crop_box is not None:
        x1, y1, x2, y2 = pixel_box(crop_box, array.shape[1], array.shape[0], "render")
        array = array[y1:y2, x1:x2]
    return resize_image(np.ascontiguousarray(array), size, bilinear)


def disparity(depth: np.ndarray) -> np.ndarray:
    """Metres -> disparity (1 / depth), float32."""
    return (1.0 / np.maximum(depth.astype(np.float32), MIN_DEPTH)).astype(np.float32)


def disparity_view(depth: np.ndarray, crop_box: Sequence[float] | None, size: tuple[int, int]) -> np.ndarray:
    """Ground-truth disparity of a view: native depth -> disparity -> :func:`crop_view`."""
    return crop_view(disparity(depth), crop_box, size, bilinear=True)
