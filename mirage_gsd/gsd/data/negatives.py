"""Negative images (no illusion): any folder of photos, searched recursively (docs/design.md, "Negatives").

They regularize distillation with the preservation loss only: Penn-Fudan ``PNGImages/``, CamVid
raw stills, Mirage World's real-object scenes. Each item gets a random context crop box (40-80%
of each side by default) drawn from ``scene_rng(seed, item_id, epoch)``, and empty ROI and
instance masks, in the same batch contract as illusion items.

What :func:`mirage_gsd.io.find_images` skips, so a data set's annotations never become photos:

* files with a suffix not in :data:`~mirage_gsd.io.IMAGE_SUFFIXES` (case-insensitive);
* hidden files and anything under a hidden folder (``.git``, ``.ipynb_checkpoints``);
* anything under a folder below ``root`` whose lower-case name contains ``mask`` or ``label``
  (Penn-Fudan ``PedMasks``, ``masks``, ``labels``, CamVid ``LabeledApproved_full``) or is one of
  :data:`~mirage_gsd.io.ANNOTATION_FOLDERS` (``annotations``, ``gt``, ``depth``, VOC ``SegmentationClass``, ...);
* files whose stem ends in one of :data:`~mirage_gsd.io.ANNOTATION_STEM_SUFFIXES` (CamVid ``*_L.png`` label
  images, ``*_mask.png``, ``*_label.png``, ``*_gt.png``).

The folder rules look only below ``root``: a root that is itself called ``labels`` is searched.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from torch.utils.data import Dataset

from mirage_gsd.gsd.data.sampler import SharedEpoch
from mirage_gsd.gsd.data.skips import load_or_replace
from mirage_gsd.io import file_digest, find_images, load_image, load_map
from mirage_gsd.scenes.instances import scene_rng
from mirage_gsd.scenes.protocol import DEFAULT_SEED

if TYPE_CHECKING:
    from mirage_gsd.scenes.views import ViewRenderer

CONTEXT_SIDE_SHARE = (0.4, 0.8)
NEGATIVE_PREFIX = "neg"


def context_box(width: int, height: int, rng: np.random.Generator,
                side_share: tuple[float, float] = CONTEXT_SIDE_SHARE) -> list[int]:
    """A random box ``[x1, y1, x2, y2]`` whose sides are ``side_share`` of the image's, inside it."""
    box_w = int(np.clip(round(rng.uniform(*side_share) * width), 1, width))
    box_h = int(np.clip(round(rng.uniform(*side_share) * height), 1, height))
    x1 = int(rng.integers(0, width - box_w + 1))
    y1 = int(rng.integers(0, height - box_h + 1))
    return [x1, y1, x1 + box_w, y1 + box_h]


class NegativesDataset(Dataset):
    """Items of the batch contract for every photo found under ``roots`` (``is_negative`` True).

    ``views`` renders the full and crop views (and augments them when ``augment``); the crop box
    and the augmentation follow ``scene_rng(seed, item_id, epoch)``, so :meth:`set_epoch` redraws
    them. Item ids are ``"neg/<root folder name>/<path below root>"``.
    """

    def __init__(
        self,
        roots: Sequence[Path | str],
        views: ViewRenderer,
        seed: int = DEFAULT_SEED,
        augment: bool = True,
        side_share: tuple[float, float] = CONTEXT_SIDE_SHARE,
        depth_for: Callable[[Path], Path | None] | None = None,
        exclude: Collection[Path] = (),
    ):
        if isinstance(roots, (str, Path)):
            roots = [roots]
        self.items: list[tuple[str, Path]] = []
        held_out = _ContentSet(exclude)
        self.excluded: list[Path] = []
        for root in map(Path, roots):
            for path in find_images(root):
                if path in held_out:
                    self.excluded.append(path)
                    continue
                relative = path.relative_to(root).as_posix()
                self.items.append((f"{NEGATIVE_PREFIX}/{root.name}/{relative}", path))
        self.views, self.seed, self.augment = views, seed, augment
        self.side_share, self.depth_for = side_share, depth_for
        self.epoch = SharedEpoch()

    def set_epoch(self, epoch: int) -> None:
        self.epoch.set(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        # an unreadable photo is replaced by the next readable one and named (mirage_gsd/gsd/data/skips.py)
        return load_or_replace(self._item, index, len(self))

    def _item(self, index: int) -> dict:
        item_id, path = self.items[index]
        image = load_image(path)
        height, width = image.shape[:2]
        rng = scene_rng(self.seed, item_id, self.epoch.get())
        crop_box = context_box(width, height, rng, self.side_share)
        depth_path = self.depth_for(path) if self.depth_for is not None else None
        depth = load_map(depth_path) if depth_path is not None else None
        return self.views.render(image, crop_box, None, item_id=item_id, scene_key=item_id,
                                 depth=depth, rng=rng if self.augment else None)


class _ContentSet:
    """Membership by content: a path is in the set when it is one of the files or holds the same bytes
    (a hard link, or a copy where linking failed)."""

    def __init__(self, paths: Collection[Path]) -> None:
        self._by_size: dict[int, list[Path]] = {}
        for path in map(Path, paths):
            if path.is_file():
                self._by_size.setdefault(path.stat().st_size, []).append(path)
        self._digests: dict[Path, str] = {}

    def _digest(self, path: Path) -> str:
        if path not in self._digests:
            self._digests[path] = file_digest(path)
        return self._digests[path]

    def __contains__(self, path: Path) -> bool:
        candidates = self._by_size.get(path.stat().st_size, [])
        return any(os.path.samefile(path, other) or self._digest(path) == self._digest(other) for other in candidates)
