"""Paired train batches: every painting meets its own real twin in the same step (for selectivity: docs/world_study/selective.md).

Mirage World gives each painted scene a real twin: the same camera and layout with the painted
objects real (``twins/<key>.png``) and the twin's real-structure mask (``masks/twins/<key>.png``).
:class:`PairedTrainDataset` wraps the datamodule's :class:`~mirage_gsd.gsd.data.datamodule.TrainDataset`
so that item ``i`` is a list of two rendered items:

- an illusion index gives the painting (exactly the item the train dataset renders) and then its
  twin, rendered with the same crop box, flip and colour jitter as a negative (no ROI: the twin is
  under preservation only);
- a negative index gives that negative and a partner negative, so every batch keeps its size.

A painting, twin or object mask that cannot be read (or a twin that is missing) replaces the whole
pair by the next readable pair (:func:`~mirage_gsd.gsd.data.skips.load_or_replace`): a painting never
meets another scene's twin, and the bad file is named in the painting's ``skipped`` messages.

Every item also carries ``full_objects`` / ``crop_objects`` (1, H, W) float {0, 1}: the image's
real-structure mask in each view (twins and paintings: the world's structure masks; negatives:
zeros), which ``GSDLoss``'s ``objects`` term uses when its weight is on. :func:`collate_pairs`
flattens the pairs (painting, twin, painting, twin, ...) into the ordinary batch contract and lists
the (painting, twin) rows as ``pairs``, for the paired difference and feature-gap terms.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from mirage_gsd.gsd.data.datasets import TrainDataset, collate_views
from mirage_gsd.gsd.data.skips import load_or_replace
from mirage_gsd.io import load_binary_mask, load_image
from mirage_gsd.pixels import pixel_box
from mirage_gsd.scenes.instances import scene_rng
from mirage_gsd.scenes.views import DepthPattern, mirror_box

OBJECT_KEYS = ("full_objects", "crop_objects")
# Mirage World's layout: scenes/<key>.png beside twins/<key>.png and masks/{scenes,twins}/<key>.png
DEFAULT_TWIN_PATTERNS = ("{image_dir}/../twins/{stem}.png",)
DEFAULT_OBJECT_PATTERNS = ("{image_dir}/../masks/{folder}/{stem}.png",)


def label_view(mask: np.ndarray, box: Sequence[int], size: tuple[int, int]) -> np.ndarray:
    """A label mask's full and crop views at ``size`` (nearest neighbour: labels are not blended)."""
    x1, y1, x2, y2 = box
    h, w = size
    return cv2.resize(mask[y1:y2, x1:x2].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST_EXACT)


class PairedTrainDataset(Dataset):
    """Items of ``train`` as pairs: a painting and its own twin, or two negatives (module docstring).

    Args:
        train: the datamodule's train dataset (illusions first, then negatives).
        twin_for: finds a painting's twin image (default: Mirage World's ``twins/<key>.png``).
        objects_for: finds an image's real-structure mask (default: ``masks/<folder>/<key>.png``).
    """

    def __init__(self, train: TrainDataset, twin_for=None, objects_for=None):
        self.train = train
        self.twin_for = twin_for or DepthPattern(DEFAULT_TWIN_PATTERNS)
        self.objects_for = objects_for or DepthPattern(DEFAULT_OBJECT_PATTERNS)

    @property
    def n_illusion(self) -> int:
        return self.train.n_illusion

    @property
    def n_negative(self) -> int:
        return self.train.n_negative

    def set_epoch(self, epoch: int) -> None:
        self.train.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.train)

    def _objects(self, image_path: Path, box: Sequence[int], flip: bool, views) -> dict[str, torch.Tensor]:
        path = self.objects_for(image_path)
        mask = load_binary_mask(path) if path is not None else None
        out = {}
        for key, size in zip(OBJECT_KEYS, (views.full_size, views.crop_size), strict=True):
            if mask is None:
                plane = np.zeros(size, np.uint8)
            else:
                plane = label_view(mask, [0, 0, mask.shape[1], mask.shape[0]] if key == "full_objects" else box, size)
            plane = plane[:, ::-1] if flip else plane
            out[key] = torch.from_numpy(np.ascontiguousarray(plane, dtype=np.float32))[None]
        return out

    def _pair_of_painting(self, index: int) -> list[dict]:
        pair = load_or_replace(lambda i: {"pair": self._pair_at(i)}, index, self.n_illusion)
        painting, twin = pair["pair"]
        painting["skipped"] = pair["skipped"] + painting.get("skipped", [])
        twin["skipped"] = []
        return [painting, twin]

    def _pair_at(self, index: int) -> list[dict]:
        """Painting ``index`` and its twin; a ValueError naming the file when one cannot be read."""
        illusions = self.train.illusions
        painting = illusions._item(index)  # no per-item replacement: the pair is replaced as a whole
        scene, epoch, crop_box, item_id = illusions.crop_at(index)
        box = pixel_box(crop_box, scene.width, scene.height, item_id)
        twin_path = self.twin_for(scene.image_path)
        if twin_path is None:
            raise ValueError(f"{scene.image_path}: no twin image found (patterns {self.twin_for})")
        twin_path = Path(os.path.normpath(twin_path))  # scenes/../twins/k.png -> twins/k.png in messages
        # the same seed as the painting's: the twin gets the same flip and colour jitter
        rng = scene_rng(illusions.seed, f"aug/{item_id}", epoch) if illusions.augment else None
        twin = illusions.views.render(load_image(twin_path), box, None, item_id=f"{item_id}/twin",
                                      scene_key=scene.key, rng=rng)
        # the renderer draws the flip first (ViewRenderer's documented order): replay that draw
        probe = scene_rng(illusions.seed, f"aug/{item_id}", epoch) if illusions.augment else None
        flip = probe is not None and probe.random() < illusions.views.hflip
        if flip and twin["crop_box"].tolist() != mirror_box(box, scene.width):
            raise RuntimeError(f"{item_id}: twin flip replay disagrees with the renderer")
        painting.update(self._objects(Path(scene.image_path), box, flip, illusions.views))
        twin.update(self._objects(twin_path, box, flip, illusions.views))
        return [painting, twin]

    def _negative(self, index: int) -> dict:
        item = self.train[index]
        views = self.train.illusions.views
        sizes = (views.full_size, views.crop_size)
        item.update({key: torch.zeros(1, *size) for key, size in zip(OBJECT_KEYS, sizes, strict=True)})
        return item

    def __getitem__(self, index: int) -> list[dict]:
        if index < self.n_illusion:
            return self._pair_of_painting(index)
        offset = index - self.n_illusion
        partner = self.n_illusion + (offset + max(1, self.n_negative // 2)) % self.n_negative
        return [self._negative(index), self._negative(partner)]


def collate_pairs(pairs: list[list[dict]]) -> dict:
    """Flatten pairs into one batch (:func:`~mirage_gsd.gsd.data.datamodule.collate_views`) with the object masks,
    and ``pairs`` (P, 2) long: the batch rows of each (painting, twin) pair (negative pairs are not listed)."""
    items = [item for pair in pairs for item in pair]
    batch = collate_views(items)
    for key in OBJECT_KEYS:
        batch[key] = torch.stack([item[key] for item in items])
    rows = [[2 * k, 2 * k + 1] for k, pair in enumerate(pairs) if not pair[0]["is_negative"]]
    batch["pairs"] = torch.tensor(rows, dtype=torch.long).view(-1, 2)
    return batch


__all__ = ["PairedTrainDataset", "collate_pairs", "OBJECT_KEYS"]
