"""The mirage mask's data: GSD's datamodule, labelled for a per-pixel paint decision.

The label of a view is its ROI mask (``full_roi`` / ``crop_roi``: the ``illu`` polygons with the
nested real-object exclusions cleared, the benchmark's one rasterization rule); twins, flat renders
and negatives carry empty ROIs, so they are all 0. Where the world has twins
(``data.paired_twins``) every painting meets its own twin and, with ``flats``, its flat control
(``flat/<key>.png``: the same ground without the paint) in the same batch, all three with the same
crop box, flip and jitter: the prototype discriminated paint from real only when paired.

Evaluation (val and test) has two loaders: the manifest's instances, with their twins and flat
controls rendered on the same views where the world has them (``val_twins`` / ``flats``), and a
held-out share of the negative images (``held_out_negatives``; never trained on; alternate images go
to validation and to test), for the mask's false-positive rate on real scenes. ``extra_negatives`` are further evaluation-only image folders
(e.g. Penn-Fudan's people, ``data negatives --masks``).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset

from mirage_gsd.gsd.data.datamodule import MirageDataModule, held_out_scenes
from mirage_gsd.gsd.data.datasets import InstanceDataset, TrainDataset, collate_views
from mirage_gsd.gsd.data.negatives import NegativesDataset
from mirage_gsd.gsd.data.paired import DEFAULT_TWIN_PATTERNS, OBJECT_KEYS, PairedTrainDataset
from mirage_gsd.gsd.data.sampler import InterleavedBatchSampler, ResumableLoader, worker_options
from mirage_gsd.gsd.data.skips import drop_unreadable, load_or_replace
from mirage_gsd.io import load_image
from mirage_gsd.pixels import pixel_box
from mirage_gsd.scenes.instances import scene_rng
from mirage_gsd.scenes.views import DepthPattern

# Mirage World's flat control beside each scene: scenes/<key>.png -> flat/<key>.png
DEFAULT_FLAT_PATTERNS = ("{image_dir}/../flat/{stem}.png",)
FLAT_KEYS = ("full_flat", "crop_flat")


class MaskTrainDataset(PairedTrainDataset):
    """:class:`PairedTrainDataset` with the painting's flat control as a third member (``flats``):
    groups of (painting, twin, flat) or three negatives, every member labelled by its own ROI."""

    def __init__(self, train: TrainDataset, flats: bool = True, flat_for=None):
        super().__init__(train)
        self.flats = flats
        self.flat_for = flat_for or DepthPattern(DEFAULT_FLAT_PATTERNS)

    @property
    def group(self) -> int:
        return 3 if self.flats else 2

    def _pair_at(self, index: int) -> list[dict]:
        pair = super()._pair_at(index)
        if not self.flats:
            return pair
        illusions = self.train.illusions
        scene, epoch, crop_box, item_id = illusions.crop_at(index)
        box = pixel_box(crop_box, scene.width, scene.height, item_id)
        flat_path = self.flat_for(scene.image_path)
        if flat_path is None:
            raise ValueError(f"{scene.image_path}: no flat control found (patterns {self.flat_for}); set data.flats: false")
        rng = scene_rng(illusions.seed, f"aug/{item_id}", epoch) if illusions.augment else None  # the painting's draw
        flat = illusions.views.render(load_image(Path(os.path.normpath(flat_path))), box, None,
                                      item_id=f"{item_id}/flat", scene_key=scene.key, rng=rng)
        return [*pair, flat]

    def _pair_of_painting(self, index: int) -> list[dict]:
        # the group is replaced as a whole when any member cannot be read (a painting never meets another's twin)
        loaded = load_or_replace(lambda i: {"group": self._pair_at(i)}, index, self.n_illusion)
        group = loaded["group"]
        group[0]["skipped"] = loaded["skipped"] + group[0].get("skipped", [])
        for item in group[1:]:
            item["skipped"] = []
        return group

    def __getitem__(self, index: int) -> list[dict]:
        if index < self.n_illusion:
            return self._pair_of_painting(index)
        offset = index - self.n_illusion
        step = max(1, self.n_negative // self.group)
        return [self.train[self.n_illusion + (offset + k * step) % self.n_negative] for k in range(self.group)]


def collate_groups(groups: list[list[dict]]) -> dict:
    """Flatten (painting, twin[, flat]) groups into one batch of the views contract, with the real-object
    masks of the paired dataset (``full_objects`` / ``crop_objects``; zeros for a flat control or a
    negative, which carry none) where any member has them: the mask's loss can weigh real objects."""
    items = [item for group in groups for item in group]
    batch = collate_views(items)
    kept, _ = drop_unreadable(items)  # the rows collate_views stacked
    if batch["id"] and any(OBJECT_KEYS[0] in item for item in kept):
        for key in OBJECT_KEYS:
            roi = key.replace("objects", "roi")
            batch[key] = torch.stack([item[key] if key in item else torch.zeros_like(item[roi]).float() for item in kept])
    return batch


class MaskInstanceDataset(InstanceDataset):
    """Val/test instances with their twins (``twin_for``) and flat controls (``flat_for``) on the same views."""

    def __init__(self, base: InstanceDataset, flat_for=None, twin_for=None):
        super().__init__(base.records, base.scenes, base.views, base.depth_for, twin_for=twin_for or base.twin_for)
        self.flat_for = flat_for

    def _item(self, index: int) -> dict:
        item = super()._item(index)
        if self.flat_for is not None:
            item.update(self.companion_views(self.records[index], self.flat_for, "flat", "flat control"))
        return item


def collate_instances(items: list[dict]) -> dict:
    batch = collate_views(items)
    if batch["id"] and all(FLAT_KEYS[0] in item for item in items if "full" in item):
        kept = [item for item in items if "full" in item]
        for key in FLAT_KEYS:
            batch[key] = torch.stack([item[key] for item in kept])
    return batch


def collate_negatives(items: list[dict]) -> dict:
    """Held-out negatives: the views contract, marked so the mask's evaluation knows every pixel is 0."""
    return {**collate_views(items), "kind": "negative"}


class PeopleDataset(Dataset):
    """Real people never trained on (``data negatives --masks DIR``): ``DIR/images/<stem>.png`` with its
    Penn-Fudan mask ``DIR/masks/<stem>_mask.png`` (instance ids, 0 background); full views only, each
    with ``full_people`` (1, H, W) {0, 1}, the pedestrians at the view's size (nearest neighbour)."""

    def __init__(self, root: str | Path, views):
        root = Path(root)
        self.items = [(path, root / "masks" / f"{path.stem}_mask.png") for path in sorted((root / "images").glob("*.png"))]
        missing = [str(mask) for _, mask in self.items if not mask.is_file()]
        if not self.items or missing:
            raise ValueError(f"data.people: {root} needs images/<stem>.png with masks/<stem>_mask.png "
                             f"({'no image found' if not self.items else f'missing {missing[0]}'}); "
                             "write it with `data negatives --pennfudan ZIP --masks DIR`")
        self.views = views

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        from mirage_gsd.gsd.data.paired import label_view
        from mirage_gsd.io import load_binary_mask

        image_path, mask_path = self.items[index]
        image = load_image(image_path)
        height, width = image.shape[:2]
        item = self.views.render(image, [0, 0, width, height], None, item_id=f"people/{image_path.stem}",
                                 scene_key=f"people/{image_path.stem}")
        people = label_view(load_binary_mask(mask_path) > 0, [0, 0, width, height], self.views.full_size)
        item["full_people"] = torch.from_numpy(people.astype("float32"))[None]
        return item


def collate_people(items: list[dict]) -> dict:
    batch = collate_views(items)
    if batch["id"]:
        batch["full_people"] = torch.stack([item["full_people"] for item in items if "full" in item])
    return {**batch, "kind": "people"}


class MaskDataModule(MirageDataModule):
    """:class:`MirageDataModule` for the mirage mask (module docstring).

    Args (beyond the parent's):
        flats: a flat control (``flat/<key>.png``) beside every painting, in training groups and in evaluation.
        held_out_negatives: the share of negative images kept out of training and evaluated for false positives.
        extra_negatives: evaluation-only image folders (real scenes never trained on).
        people: a folder of held-out real people with their masks (``data negatives --masks DIR``): the
            test reports the mask's mean and share > 0.5 inside the pedestrians.
    """

    def __init__(self, *args, flats: bool = False, held_out_negatives: float = 0.1,
                 extra_negatives: list[str] | None = None, people: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.people = people
        if not 0.0 <= held_out_negatives < 1.0:
            raise ValueError(f"data.held_out_negatives must lie in [0, 1), got {held_out_negatives}")
        if flats and not self.paired_twins:
            raise ValueError("data.flats needs data.paired_twins: true (the flat control joins its painting's group)")
        self.flats, self.held_out_negatives = flats, held_out_negatives
        self.extra_negatives = [Path(p) for p in (extra_negatives or [])]
        self.eval_negatives: dict[str, Dataset | None] = {}

    def setup(self, stage: str | None = None) -> None:
        fresh = self.train_dataset is None and stage != "predict"
        super().setup(stage)
        if not fresh:
            return
        flat_for = DepthPattern(DEFAULT_FLAT_PATTERNS) if self.flats else None
        self.val_dataset = MaskInstanceDataset(self.val_dataset, flat_for)
        # the test twins are never trained on (the world's train_twins leave them out): the mask's false positives there
        twin_for = DepthPattern(DEFAULT_TWIN_PATTERNS) if self.val_twins else None
        self.test_dataset = MaskInstanceDataset(self.test_dataset, flat_for, twin_for=twin_for)
        train = self.train_dataset
        held: list[Path] = []
        if train.negatives is not None and self.held_out_negatives > 0:
            paths = {str(path): path for _, path in train.negatives.items}
            keys = held_out_scenes(paths, share=self.held_out_negatives, seed=self.seed)
            held = [paths[k] for k in sorted(keys)]
            train.negatives.items = [(i, p) for i, p in train.negatives.items if str(p) not in keys]
            self.train_dataset = TrainDataset(train.illusions, train.negatives)
        # the held-out images alternate between validation (the gate is chosen there) and test, so the test's
        # false-positive figure is on images the choice never saw; evaluation-only folders are test images
        self.eval_negatives = {}
        for stage, paths in (("val", held[0::2]), ("test", held[1::2])):
            evaluated = NegativesDataset([], self.eval_views, seed=self.seed, augment=False, depth_for=None)
            evaluated.items = [(f"neg/held_out/{p.parent.name}/{p.name}", p) for p in paths]
            for root in self.extra_negatives if stage == "test" else []:
                evaluated.items += NegativesDataset([root], self.eval_views, seed=self.seed, augment=False,
                                                    depth_for=None).items
            # each image's full view and one fixed context crop, never augmented
            self.eval_negatives[stage] = evaluated if evaluated.items else None

    def train_dataloader(self) -> DataLoader:
        if not self.paired_twins:
            return super().train_dataloader()
        self._require_setup()
        num_replicas, rank = self._replicas_and_rank()
        dataset = MaskTrainDataset(self.train_dataset, flats=self.flats)
        if self.batch_size % dataset.group:
            raise ValueError(f"data.batch_size {self.batch_size} must be a multiple of {dataset.group} "
                             "(painting, twin" + (", flat" if self.flats else "") + ")")
        batch_sampler = InterleavedBatchSampler(
            dataset.n_illusion, dataset.n_negative, self.batch_size // dataset.group, ratio=self.negative_ratio,
            shuffle=True, seed=self.seed, num_replicas=num_replicas, rank=rank, on_set_epoch=dataset.set_epoch,
        )
        batch_sampler.set_epoch(self.trainer.current_epoch if self.trainer is not None else 0)
        return ResumableLoader(dataset, batch_sampler=batch_sampler, collate_fn=collate_groups,
                               position=self._trained_batches, persistent_workers=self.num_workers > 0,
                               **self._workers())

    def _workers(self) -> dict:
        # this module's collate functions reach every worker, and it imports Lightning: the fork
        # server loads it once rather than each worker start (every validation restarts them)
        return worker_options(self.num_workers, preload=(__name__,))

    def _eval_loaders(self, instances: Dataset, stage: str) -> list[DataLoader]:
        loaders = [DataLoader(instances, batch_size=self.batch_size, shuffle=False, collate_fn=collate_instances,
                              **self._workers())]
        negatives = self.eval_negatives.get(stage)
        if negatives is not None:
            loaders.append(DataLoader(negatives, batch_size=self.batch_size, shuffle=False,
                                      collate_fn=collate_negatives, **self._workers()))
        if self.people is not None and stage == "test":
            loaders.append(DataLoader(PeopleDataset(self.people, self.eval_views), batch_size=self.batch_size,
                                      shuffle=False, collate_fn=collate_people, **self._workers()))
        return loaders

    def val_dataloader(self) -> list[DataLoader]:
        self._require_setup()
        return self._eval_loaders(self.val_dataset, "val")

    def test_dataloader(self) -> list[DataLoader]:
        self._require_setup()
        return self._eval_loaders(self.test_dataset, "test")


__all__ = ["MaskDataModule", "MaskTrainDataset", "collate_groups", "collate_instances", "FLAT_KEYS"]
