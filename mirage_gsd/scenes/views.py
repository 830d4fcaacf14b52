"""The views every model sees of a benchmark item, one rule for training, evaluation and probing.

Every item is rendered twice from the ORIGINAL pixels: the whole image resized to ``full_size``
and the crop box region resized to ``crop_size`` (both ``(H, W)``, aspect not kept, as the
paper's 640x480 processing). Images are resized with ``cv2.INTER_AREA`` when both sides shrink,
``cv2.INTER_LINEAR`` otherwise (:func:`resize_image`); masks are never resized but rasterized at
the target size (``Scene.roi_mask``'s int32-truncation + ``cv2.fillPoly`` rule); ground-truth depth
is resampled bilinearly (:func:`resize_depth`), which keeps a plane a plane (nearest neighbour left
a staircase that scored DCS 94 on the ground truth itself; OpenCV's INTER_AREA steps at
non-integer scales). The resize and crop-box rules are :mod:`mirage_gsd.pixels`, shared with the
world's renders.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from mirage_gsd.io import image_tensor, load_map
from mirage_gsd.pixels import pixel_box, resize_depth, resize_image
from mirage_gsd.scenes.annotations import Scene
from mirage_gsd.scenes.protocol import PAPER_VIEW_SIZE

# Mirage World keeps depth/<image folder>/<key>.npy beside its image folders; a flat depth/<key>.npy also works
DEFAULT_DEPTH_PATTERNS = ("{image_dir}/../depth/{folder}/{stem}.npy", "{image_dir}/../depth/{stem}.npy")
IMAGE_KEYS = ("full", "crop")
MASK_KEYS = ("full_roi", "crop_roi")
INSTANCE_KEYS = ("full_instances", "crop_instances")
DEPTH_KEYS = ("full_depth", "crop_depth")

__all__ = ["DepthPattern", "ViewRenderer", "surface_masks"]


# --------------------------------------------------------------------------------------------- depth


class DepthPattern:
    """``depth_for(image_path) -> Path | None``: the first existing file among ``patterns``.

    Fields: ``{image_dir}`` (the image's folder), ``{folder}`` (its name), ``{stem}``, ``{name}``.
    The default finds Mirage World's ``depth/scenes/<key>.npy`` for ``scenes/<key>.png``. A class,
    not a closure, so DataLoader workers can be spawned with it.
    """

    def __init__(self, patterns: str | Sequence[str] = DEFAULT_DEPTH_PATTERNS):
        self.patterns = (patterns,) if isinstance(patterns, str) else tuple(patterns)

    def __call__(self, image_path: Path | str) -> Path | None:
        image_path = Path(image_path)
        fields = {"image_dir": image_path.parent, "folder": image_path.parent.name,
                  "stem": image_path.stem, "name": image_path.name}
        for pattern in self.patterns:
            candidate = Path(pattern.format(**fields))
            if candidate.is_file():
                return candidate
        return None

    def __repr__(self) -> str:
        return f"DepthPattern({self.patterns!r})"


def depth_lookup(depth: str | Sequence[str] | Callable[[Path], Path | None] | None) -> Callable[[Path], Path | None] | None:
    if depth is None or callable(depth):
        return depth
    return DepthPattern(depth)


def load_depth(depth_for: Callable[[Path], Path | None] | None, image_path: Path) -> np.ndarray | None:
    path = depth_for(image_path) if depth_for is not None else None
    return load_map(path) if path is not None else None


# --------------------------------------------------------------------------------------------- rendering


def surface_masks(scene: Scene, crop_box: Sequence[float] | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
    """One mask per illusion surface, (J, h, w) uint8: :meth:`Scene.surface_masks`."""
    return scene.surface_masks(crop_box, size)


def mirror_box(crop_box: Sequence[float], width: float) -> list[float]:
    """``[x1, y1, x2, y2]`` of the same region in the horizontally flipped image."""
    x1, y1, x2, y2 = crop_box
    return [width - x2, y1, width - x1, y2]


def _gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB -> (H, W) luma with the ITU-R 601 weights (0.299, 0.587, 0.114)."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def color_jitter(views: list[np.ndarray], factors: Sequence[float]) -> list[np.ndarray]:
    """Brightness, contrast, saturation ``factors`` applied identically to every (H, W, 3) view.

    Clipped to [0, 1] after each step, in this order. Contrast pivots on the first view's mean
    gray (the full image), not on each view's own, so both views see the same colour transform.
    """
    brightness, contrast, saturation = (float(f) for f in factors)
    views = [np.clip(v * brightness, 0.0, 1.0).astype(np.float32) for v in views]
    pivot = float(_gray(views[0]).mean())
    for view in views:
        view -= pivot
        view *= contrast
        view += pivot
        np.clip(view, 0.0, 1.0, out=view)
        gray = _gray(view)[..., None]
        view -= gray
        view *= saturation
        view += gray
        np.clip(view, 0.0, 1.0, out=view)
    return views


def plane_tensor(plane: np.ndarray) -> torch.Tensor:
    """(h, w) or (J, h, w) -> float32 tensor with a channel axis: (1, h, w) or (J, h, w)."""
    plane = plane[None] if plane.ndim == 2 else plane
    return torch.from_numpy(np.ascontiguousarray(plane, dtype=np.float32))


@dataclass(frozen=True)
class ViewRenderer:
    """Renders one item's full and crop views, masks and depth; augments when given an ``rng``.

    Augmentation draws, in this order, a flip (probability ``hflip``) and three factors
    ``U(1 - jitter, 1 + jitter)`` (brightness, contrast, saturation), shared by both views.
    A flip mirrors every rendered array and the crop box (``[W0 - x2, y1, W0 - x1, y2]``).
    """

    full_size: tuple[int, int] = PAPER_VIEW_SIZE
    crop_size: tuple[int, int] = PAPER_VIEW_SIZE
    hflip: float = 0.0
    jitter: float = 0.0

    def __post_init__(self):
        for name in ("full_size", "crop_size"):
            size = tuple(int(v) for v in getattr(self, name))
            if len(size) != 2 or min(size) < 1:
                raise ValueError(f"{name} must be (H, W) with positive sides, got {getattr(self, name)}")
            object.__setattr__(self, name, size)
        if not 0.0 <= self.hflip <= 1.0:
            raise ValueError(f"hflip must be a probability in [0, 1], got {self.hflip}")
        if not 0.0 <= self.jitter < 1.0:
            raise ValueError(f"jitter must lie in [0, 1), got {self.jitter}")

    def render(
        self,
        image: np.ndarray,
        crop_box: Sequence[float],
        scene: Scene | None,
        *,
        item_id: str,
        scene_key: str,
        depth: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> dict:
        """``image`` (H0, W0, 3) float32 in [0, 1]; ``scene=None`` is a negative (empty masks)."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{item_id}: expected an (H, W, 3) image, got shape {image.shape}")
        height, width = image.shape[:2]
        box = pixel_box(crop_box, width, height, item_id)
        x1, y1, x2, y2 = box
        views = {"full": resize_image(image, self.full_size), "crop": resize_image(image[y1:y2, x1:x2], self.crop_size)}
        if scene is None:
            views["full_roi"], views["crop_roi"] = np.zeros(self.full_size, np.uint8), np.zeros(self.crop_size, np.uint8)
            views["full_instances"] = np.zeros((0, *self.full_size), np.uint8)
            views["crop_instances"] = np.zeros((0, *self.crop_size), np.uint8)
        else:
            if (scene.width, scene.height) != (width, height):
                raise ValueError(f"{scene.image_path}: image is {width}x{height} but its scene says "
                                 f"{scene.width}x{scene.height}")
            views["full_roi"], views["crop_roi"] = scene.roi_mask(None, self.full_size), scene.roi_mask(box, self.crop_size)
            views["full_instances"] = surface_masks(scene, None, self.full_size)
            views["crop_instances"] = surface_masks(scene, box, self.crop_size)
        if depth is not None:
            if depth.shape != (height, width):
                depth = resize_depth(depth, (height, width))
            views["full_depth"] = resize_depth(depth, self.full_size)
            views["crop_depth"] = resize_depth(depth[y1:y2, x1:x2], self.crop_size)

        if rng is not None:
            flip = rng.random() < self.hflip
            factors = rng.uniform(1.0 - self.jitter, 1.0 + self.jitter, size=3)
            if flip:
                views = {key: value[..., ::-1, :] if key in IMAGE_KEYS else value[..., ::-1] for key, value in views.items()}
                box = mirror_box(box, width)
            if self.jitter > 0:
                views["full"], views["crop"] = color_jitter([views["full"], views["crop"]], factors)

        item = {key: image_tensor(views[key]) for key in IMAGE_KEYS}
        item.update({key: plane_tensor(value) for key, value in views.items() if key not in IMAGE_KEYS})
        item["crop_box"] = torch.tensor(box, dtype=torch.float32)
        item["image_size"] = torch.tensor([width, height], dtype=torch.float32)
        item["is_negative"] = scene is None
        item["id"], item["scene"] = item_id, scene_key
        return item
