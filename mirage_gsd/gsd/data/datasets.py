"""The datasets behind GSD's loaders: train illusions with crop boxes redrawn every epoch, the
manifest's fixed val/test instances, their 4:1 concatenation with negatives, and the collate rule
that stacks rendered views into the batch contract (see :mod:`mirage_gsd.gsd.data.datamodule`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch.utils.data import ConcatDataset, Dataset

from mirage_gsd.gsd.data.negatives import NegativesDataset
from mirage_gsd.gsd.data.sampler import SharedEpoch
from mirage_gsd.gsd.data.skips import drop_unreadable, load_or_mark, load_or_replace
from mirage_gsd.io import load_image
from mirage_gsd.scenes.annotations import AnnotationError, Scene
from mirage_gsd.scenes.instances import sample_crop_boxes, scene_rng
from mirage_gsd.scenes.protocol import DEFAULT_SEED, MIN_COVERAGE
from mirage_gsd.scenes.views import DEPTH_KEYS, IMAGE_KEYS, INSTANCE_KEYS, MASK_KEYS, ViewRenderer, load_depth

TWIN_KEYS = ("full_twin", "crop_twin")  # val items with data.val_twins: the twin's views


def collate_views(items: list[dict]) -> dict:
    """Stack rendered items into the batch contract; instances zero-padded to the largest J (>= 1).

    Unreadable evaluation items are left out and the items' skip messages gathered in
    ``skipped`` (only when there are some); a batch of unreadable items only is
    ``{"id": [], "scene": [], "skipped": [...]}``.
    """
    if not items:
        raise ValueError("collate_views needs at least one item")
    items, skipped = drop_unreadable(items)
    if not items:
        return {"id": [], "scene": [], "skipped": skipped}
    batch = {key: torch.stack([item[key] for item in items]) for key in (*IMAGE_KEYS, *MASK_KEYS, "crop_box", "image_size")}
    surfaces = max(1, max(item["full_instances"].shape[0] for item in items))
    for key in INSTANCE_KEYS:
        padded = []
        for item in items:
            masks = item[key]
            padding = masks.new_zeros((surfaces - masks.shape[0], *masks.shape[1:]))
            padded.append(torch.cat([masks, padding]))
        batch[key] = torch.stack(padded)
    for key in (*DEPTH_KEYS, *TWIN_KEYS):
        if all(key in item for item in items):
            batch[key] = torch.stack([item[key] for item in items])
    batch["is_negative"] = torch.tensor([bool(item["is_negative"]) for item in items], dtype=torch.bool)
    batch["id"] = [item["id"] for item in items]
    batch["scene"] = [item["scene"] for item in items]
    if skipped:
        batch["skipped"] = skipped
    return batch


# --------------------------------------------------------------------------------------------- datasets


class SceneCropsDataset(Dataset):
    """Train illusions: ``crops_per_scene`` items per scene whose crop boxes are redrawn every epoch.

    Item ``i`` is crop ``i % crops_per_scene`` of scene ``i // crops_per_scene`` among
    ``sample_crop_boxes(scene, crops_per_scene, scene_rng(seed, key, epoch), min_coverage)``;
    its id is ``"<scene>_e<epoch>_<k>"``. If an epoch's draw finds no box, the scene's
    ``fallback_boxes`` (its manifest boxes) are used.
    """

    def __init__(
        self,
        scenes: Sequence[Scene],
        views: ViewRenderer,
        crops_per_scene: int = 4,
        seed: int = DEFAULT_SEED,
        min_coverage: float = MIN_COVERAGE,
        fallback_boxes: dict[str, list[list[float]]] | None = None,
        augment: bool = True,
        depth_for: Callable[[Path], Path | None] | None = None,
    ):
        if crops_per_scene < 1:
            raise ValueError(f"crops_per_scene must be >= 1, got {crops_per_scene}")
        self.scenes, self.views = list(scenes), views
        self.crops_per_scene, self.seed, self.min_coverage = crops_per_scene, seed, min_coverage
        self.fallback_boxes = fallback_boxes or {}
        self.augment, self.depth_for = augment, depth_for
        self.epoch = SharedEpoch()
        self._boxes: dict[str, list[list[float]]] = {}
        self._boxes_epoch = -1

    def set_epoch(self, epoch: int) -> None:
        self.epoch.set(epoch)

    def __len__(self) -> int:
        return len(self.scenes) * self.crops_per_scene

    def crop_boxes(self, scene: Scene, epoch: int) -> list[list[float]]:
        """This epoch's boxes for ``scene`` (cached per process for the current epoch)."""
        if epoch != self._boxes_epoch:
            self._boxes, self._boxes_epoch = {}, epoch
        if scene.key not in self._boxes:
            rng = scene_rng(self.seed, scene.key, epoch)
            try:
                boxes = sample_crop_boxes(scene, self.crops_per_scene, rng, min_coverage=self.min_coverage)
            except AnnotationError:
                if scene.key not in self.fallback_boxes:
                    raise
                fallback = self.fallback_boxes[scene.key]
                boxes = [fallback[k % len(fallback)] for k in range(self.crops_per_scene)]
            self._boxes[scene.key] = boxes
        return self._boxes[scene.key]

    def __getitem__(self, index: int) -> dict:
        return load_or_replace(self._item, index, len(self))

    def crop_at(self, index: int) -> tuple[Scene, int, list[float], str]:
        """Item ``index``'s scene, epoch, crop box (original pixels) and id (``<scene>_e<epoch>_<crop>``):
        what a companion image of the item (its twin, its flat control) is cut with."""
        scene, crop = self.scenes[index // self.crops_per_scene], index % self.crops_per_scene
        epoch = self.epoch.get()
        return scene, epoch, self.crop_boxes(scene, epoch)[crop], f"{scene.key}_e{epoch}_{crop}"

    def _item(self, index: int) -> dict:
        scene, epoch, crop_box, item_id = self.crop_at(index)
        rng = scene_rng(self.seed, f"aug/{item_id}", epoch) if self.augment else None
        return self.views.render(load_image(scene.image_path), crop_box, scene, item_id=item_id, scene_key=scene.key,
                                 depth=load_depth(self.depth_for, scene.image_path), rng=rng)


class InstanceDataset(Dataset):
    """Val/test: the manifest's instances with their fixed crop boxes, never augmented.

    ``twin_for`` (beyond the paper, ``data.val_twins``): finds each scene's real twin image; every item
    then also holds ``full_twin`` / ``crop_twin``, the twin rendered with the same views (a missing or
    unreadable twin makes the item unreadable, as a bad image does).
    """

    def __init__(self, records: Sequence[dict], scenes: dict[str, Scene], views: ViewRenderer,
                 depth_for: Callable[[Path], Path | None] | None = None,
                 twin_for: Callable[[Path], Path | None] | None = None):
        missing = sorted({r["scene"] for r in records} - set(scenes))
        if missing:
            raise ValueError(f"instances refer to scene(s) that are not loaded: {missing[:5]}")
        self.records, self.scenes, self.views, self.depth_for = list(records), scenes, views, depth_for
        self.twin_for = twin_for

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        return load_or_mark(self._item, index, self.records[index]["id"])

    def _item(self, index: int) -> dict:
        record = self.records[index]
        image_path = Path(record["image_path"])
        item = self.views.render(load_image(image_path), record["crop_box"], self.scenes[record["scene"]],
                                 item_id=record["id"], scene_key=record["scene"],
                                 depth=load_depth(self.depth_for, image_path))
        if self.twin_for is not None:
            item.update(self.companion_views(record, self.twin_for, "twin", "twin image"))
        return item

    def companion_views(self, record: dict, path_for: Callable[[Path], Path | None], suffix: str, what: str) -> dict:
        """The image views of a companion of ``record``'s image (its twin, its flat control), cut with
        the record's crop box and keyed ``<key>_<suffix>``; a companion that cannot be found is a
        ``ValueError`` naming the image and the pattern."""
        image_path = Path(record["image_path"])
        path = path_for(image_path)
        if path is None:
            raise ValueError(f"{image_path}: no {what} found ({path_for})")
        views = self.views.render(load_image(path), record["crop_box"], None, item_id=f"{record['id']}/{suffix}",
                                  scene_key=record["scene"])
        return {f"{key}_{suffix}": views[key] for key in IMAGE_KEYS}


class TrainDataset(ConcatDataset):
    """Illusion items ``[0, n_illusion)`` then negatives: the index space of :class:`InterleavedBatchSampler`."""

    def __init__(self, illusions: SceneCropsDataset, negatives: NegativesDataset | None = None):
        super().__init__([illusions] if negatives is None else [illusions, negatives])
        self.illusions, self.negatives = illusions, negatives

    @property
    def n_illusion(self) -> int:
        return len(self.illusions)

    @property
    def n_negative(self) -> int:
        return 0 if self.negatives is None else len(self.negatives)

    def set_epoch(self, epoch: int) -> None:
        for dataset in self.datasets:
            dataset.set_epoch(epoch)


