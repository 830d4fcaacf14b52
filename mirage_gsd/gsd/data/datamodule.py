"""Dual-view batches for Grounded Self-Distillation: 3D-Mirage scenes and negatives, 4:1 (docs/design.md, "A training run, batch by batch").

Every item is rendered twice from the ORIGINAL pixels, the full view and the crop view, by the
benchmark's one view rule (:class:`mirage_gsd.scenes.views.ViewRenderer`).

The batch contract (a dict, see :func:`collate_views`):

``full`` (B, 3, Hf, Wf) / ``crop`` (B, 3, Hc, Wc) float32 in [0, 1]; ``full_roi`` (B, 1, Hf, Wf)
/ ``crop_roi`` (B, 1, Hc, Wc) float {0, 1}; ``full_instances`` (B, J, Hf, Wf) / ``crop_instances``
(B, J, Hc, Wc), one mask per illusion surface, zero-padded to the batch's largest J (J >= 1);
``crop_box`` (B, 4) float32 ``[x1, y1, x2, y2]`` in original pixels (mirrored on a flip);
``image_size`` (B, 2) float32 ``(W0, H0)``; ``is_negative`` (B,) bool; ``id`` and ``scene``
lists of str; ``full_depth`` / ``crop_depth`` (B, 1, H, W) float32 only when every item has depth.

Splits: train items are train SCENES, ``crops_per_scene`` items each, with crop boxes redrawn
every epoch from ``scene_rng(seed, key, epoch)`` (epoch 0 with the default seed reproduces the
manifest's boxes); val/test items are the manifest's instances with their fixed boxes, never
augmented. Epochs reach the datasets through the batch sampler: Lightning calls
``batch_sampler.sampler.set_epoch`` at each epoch start, the sampler forwards it to
``TrainDataset.set_epoch``, which writes a shared-memory counter the workers read.

Under DDP the Trainer needs ``use_distributed_sampler=False`` (the project's configs set it): the
train batch sampler shards by rank itself, and val/test are sharded by :class:`ShardSampler`,
which never pads, so scores synced across ranks count every instance once and equal one
device's. The train loader resumes mid-epoch (:class:`ResumableLoader`).

Bad items (:mod:`mirage_gsd.gsd.data.skips`): an unreadable training image is replaced by the next
readable item, an unreadable val/test image or a crop box outside its image leaves its instance
out; each is named once and counted in a summary at the end of every epoch (:attr:`MirageDataModule.skip_log`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch import LightningDataModule
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch.utils.data import DataLoader

from mirage_gsd.gsd.data.datasets import InstanceDataset, SceneCropsDataset, TrainDataset, collate_views
from mirage_gsd.gsd.data.negatives import NegativesDataset
from mirage_gsd.gsd.data.paired import DEFAULT_TWIN_PATTERNS, PairedTrainDataset, collate_pairs
from mirage_gsd.gsd.data.sampler import InterleavedBatchSampler, ResumableLoader, ShardSampler, worker_options
from mirage_gsd.gsd.data.skips import SkipLog
from mirage_gsd.scenes.annotations import AnnotationError, Scene, load_scene
from mirage_gsd.scenes.instances import crop_box_problem, make_instances, read_manifest
from mirage_gsd.scenes.protocol import DEFAULT_SEED, MIN_COVERAGE, PAPER_VIEW_SIZE
from mirage_gsd.scenes.views import DEFAULT_DEPTH_PATTERNS, DepthPattern, ViewRenderer, depth_lookup

# the benchmark split (and the val hold-out) never follow the training seed
SPLIT_SEED = DEFAULT_SEED
VAL_FALLBACK_SHARE = 0.10

__all__ = ["MirageDataModule", "held_out_scenes"]


# --------------------------------------------------------------------------------------------- datamodule


def held_out_scenes(keys: Sequence[str], share: float = VAL_FALLBACK_SHARE, seed: int = SPLIT_SEED) -> set[str]:
    """A deterministic ``share`` of ``keys`` (at least one, never all): the split's permutation rule."""
    ordered = sorted(keys)
    if len(ordered) < 2:
        return set()
    count = min(len(ordered) - 1, max(1, round(share * len(ordered))))
    order = np.random.RandomState(seed).permutation(len(ordered))
    return {ordered[i] for i in order[:count]}


class MirageDataModule(LightningDataModule):
    """3D-Mirage scenes (+ negative folders interleaved ``negative_ratio``:1) as dual-view batches.

    ``manifest`` (an ``instances.jsonl``) fixes the split and the val/test crop boxes; without it
    the instances are made from ``root`` with the released split and seed. With both, ``root`` is
    the data root: every path the manifest names must lie under it (by default, under the
    manifest's folder). A manifest without
    ``val_split`` instances gives a deterministic 10% of its train scenes to validation (with a
    warning): checkpoints are never chosen on the test split. Bad scenes are reported in one line
    each and skipped (their messages are kept in :attr:`skipped`).
    """

    def __init__(
        self,
        root: str | None = None,
        manifest: str | None = None,
        negatives: list[str] | None = None,
        batch_size: int = 8,
        num_workers: int = 0,
        full_size: tuple[int, int] = PAPER_VIEW_SIZE,
        crop_size: tuple[int, int] = PAPER_VIEW_SIZE,
        negative_ratio: int = 4,
        hflip: float = 0.5,
        jitter: float = 0.05,
        seed: int = DEFAULT_SEED,
        val_split: str = "val",
        test_split: str = "test",
        min_coverage: float = MIN_COVERAGE,
        crops_per_scene: int = 4,
        depth: str | Sequence[str] | Callable[[Path], Path | None] | None = DEFAULT_DEPTH_PATTERNS,
        predict_root: str | None = None,
        predict_annotations: str | None = None,
        paired_twins: bool = False,
        val_twins: bool = False,
    ):
        super().__init__()
        if root is None and manifest is None and predict_root is None:
            raise ValueError("MirageDataModule needs a 3D-Mirage folder (root), an instances.jsonl (manifest) "
                             "or, to predict only, a folder of images (predict_root)")
        if val_split == test_split:
            raise ValueError(f"val_split and test_split are both {val_split!r}: checkpoints must not be chosen on test")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if paired_twins and batch_size % 2:
            raise ValueError(f"paired_twins needs an even batch_size (painting + twin), got {batch_size}")
        # beyond the paper: a painting and its own real twin in every illusion batch (mirage_gsd/gsd/data/paired.py)
        self.paired_twins = paired_twins
        # beyond the paper: val items carry their scene's real twin, for the val/selective checkpoint monitor
        self.val_twins = val_twins
        self.root = None if root is None else Path(root)
        self.manifest = None if manifest is None else Path(manifest)
        self.negative_roots = [Path(p) for p in (negatives or [])]
        self.batch_size, self.num_workers = batch_size, num_workers
        self.negative_ratio, self.seed = negative_ratio, seed
        self.val_split, self.test_split = val_split, test_split
        self.min_coverage, self.crops_per_scene = min_coverage, crops_per_scene
        self.depth_for = depth_lookup(depth)
        # predict: any folder of images (mirage_gsd/callbacks/predict_writer.py), LabelMe files optional
        self.predict_root, self.predict_annotations = predict_root, predict_annotations
        self.train_views = ViewRenderer(full_size, crop_size, hflip=hflip, jitter=jitter)
        self.eval_views = ViewRenderer(full_size, crop_size)
        self.skipped: list[str] = []
        self.skip_log = SkipLog()
        self.train_dataset: TrainDataset | None = None
        self.val_dataset: InstanceDataset | None = None
        self.test_dataset: InstanceDataset | None = None

    # ----------------------------------------------------------------------------------- setup

    def _report(self, err: AnnotationError) -> None:
        self.skipped.append(str(err))
        rank_zero_warn(f"skipping scene: {err}")

    def _records(self) -> list[dict]:
        if self.manifest is not None:  # root, when given, is the data root the manifest's paths must lie under
            return read_manifest(self.manifest, self.root)
        records = make_instances(self.root, seed=SPLIT_SEED, crops=self.crops_per_scene,
                                 min_coverage=self.min_coverage, on_error=self._report)
        for record in records:
            record["image_path"] = (self.root / record["image"]).resolve()
            record["annotation_path"] = (self.root / record["annotation"]).resolve()
        return records

    def _load_scenes(self, records: list[dict]) -> dict[str, Scene]:
        scenes: dict[str, Scene] = {}
        failed: set[str] = set()
        for record in records:
            key = record["scene"]
            if key in scenes or key in failed:
                continue
            try:
                scene = load_scene(record["annotation_path"])
            except AnnotationError as err:
                failed.add(key)
                self._report(err)
                continue
            for warning in scene.warnings:
                rank_zero_warn(warning)
            scenes[key] = scene
        return scenes

    def _inside_images(self, records: list[dict], scenes: dict[str, Scene], stage: str) -> list[dict]:
        """``records`` whose crop box lies inside its image; the others named once and left out."""
        kept = []
        for record in records:
            scene = scenes[record["scene"]]
            problem = crop_box_problem(record["crop_box"], scene.width, scene.height)
            if problem is None:
                kept.append(record)
            else:
                announce = self.trainer is None or self.trainer.global_rank == 0  # every rank finds the same
                self.skip_log.record_standing(stage, f"{record['id']}: {scene.annotation_path}: {problem}", announce)
        return kept

    def on_before_batch_transfer(self, batch, dataloader_idx: int):
        """Hand each batch's skip messages to :attr:`skip_log` (here, in the main process: workers cannot print once)."""
        if isinstance(batch, dict) and "skipped" in batch and self.trainer is not None and not self.trainer.predicting:
            stage = "train" if self.trainer.training else "test" if self.trainer.testing else "val"
            if not self.trainer.sanity_checking:
                self.skip_log.record(stage, batch.pop("skipped"))
            else:
                batch.pop("skipped")
        return batch

    def setup(self, stage: str | None = None) -> None:
        if self.trainer is not None:
            self.skip_log.rank = self.trainer.global_rank
        if stage == "predict" or self.train_dataset is not None:
            return  # predict reads only predict_root; scenes and splits are fixed for the module's life
        records = self._records()
        scenes = self._load_scenes(records)
        by_split: dict[str, list[dict]] = defaultdict(list)
        for record in records:
            if record["scene"] in scenes:
                by_split[record["split"]].append(record)
        train_records = by_split["train"]
        val_records = by_split[self.val_split]
        if not val_records:
            held = held_out_scenes({r["scene"] for r in train_records})
            rank_zero_warn(f"no {self.val_split!r} instances in the manifest: holding out {len(held)} of "
                           f"{len({r['scene'] for r in train_records})} train scenes for validation "
                           f"(never {self.test_split!r})")
            val_records = [r for r in train_records if r["scene"] in held]
            train_records = [r for r in train_records if r["scene"] not in held]
        train_keys = sorted({r["scene"] for r in train_records})
        if not train_keys:
            source = self.manifest or self.root
            raise ValueError(f"{source}: no train scene left to train on ({len(self.skipped)} bad scene(s) skipped)")
        fallback_boxes: dict[str, list] = defaultdict(list)
        for record in self._inside_images(train_records, scenes, "train"):
            fallback_boxes[record["scene"]].append(record["crop_box"])

        illusions = SceneCropsDataset([scenes[k] for k in train_keys], self.train_views, self.crops_per_scene,
                                      seed=self.seed, min_coverage=self.min_coverage,
                                      fallback_boxes=dict(fallback_boxes), depth_for=self.depth_for)
        negatives = None
        twin_for = DepthPattern(DEFAULT_TWIN_PATTERNS) if self.val_twins else None
        if self.negative_roots:
            # a validation twin among the negatives would be trained on: "twins kept" would score training data
            val_twins = [twin_for(scenes[k].image_path) for k in sorted({r["scene"] for r in val_records})] if twin_for else []
            negatives = NegativesDataset(self.negative_roots, self.train_views, seed=self.seed, depth_for=self.depth_for,
                                         exclude=[p for p in val_twins if p is not None])
            if negatives.excluded:
                rank_zero_info(f"data.val_twins: {len(negatives.excluded)} negative image(s) are validation twins "
                               f"(e.g. {negatives.excluded[0]}) and stay out of training")
        elif stage in (None, "fit"):  # where nothing trains (test, validate, a study) there is nothing to warn of
            rank_zero_warn("no negative folders given: every train batch is an illusion batch")
        self.train_dataset = TrainDataset(illusions, negatives)
        self.val_dataset = InstanceDataset(self._inside_images(val_records, scenes, "val"), scenes,
                                           self.eval_views, self.depth_for,
                                           twin_for=twin_for)
        self.test_dataset = InstanceDataset(self._inside_images(by_split[self.test_split], scenes, "test"), scenes,
                                            self.eval_views, self.depth_for)

    # ----------------------------------------------------------------------------------- loaders

    def _replicas_and_rank(self) -> tuple[int | None, int | None]:
        """The trainer's world size and rank when attached; else the sampler asks torch.distributed."""
        if self.trainer is None:
            return None, None
        return self.trainer.world_size, self.trainer.global_rank

    def _lightning_injects_sampler(self) -> bool:
        trainer = self.trainer
        if trainer is None or trainer.world_size == 1:
            return False
        # Trainer(use_distributed_sampler=...) is only kept on the (private) accelerator connector
        return bool(getattr(getattr(trainer, "_accelerator_connector", None), "use_distributed_sampler", True))

    def _require_setup(self) -> None:
        if self.train_dataset is None:
            self.setup()

    def train_dataloader(self) -> DataLoader:
        self._require_setup()
        if self._lightning_injects_sampler():
            raise MisconfigurationException(
                "MirageDataModule shards train batches by rank with its own interleaving batch sampler: "
                "build the Trainer with use_distributed_sampler=False (--trainer.use_distributed_sampler false)"
            )
        num_replicas, rank = self._replicas_and_rank()
        dataset, collate, batch_size = self.train_dataset, collate_views, self.batch_size
        if self.paired_twins:
            dataset, collate, batch_size = PairedTrainDataset(dataset), collate_pairs, self.batch_size // 2
        batch_sampler = InterleavedBatchSampler(
            dataset.n_illusion, dataset.n_negative, batch_size, ratio=self.negative_ratio, shuffle=True,
            seed=self.seed, num_replicas=num_replicas, rank=rank, on_set_epoch=dataset.set_epoch,
        )
        # Lightning creates the first epoch's iterator before its first set_epoch: start at the trainer's epoch
        batch_sampler.set_epoch(self.trainer.current_epoch if self.trainer is not None else 0)
        return ResumableLoader(dataset, batch_sampler=batch_sampler, collate_fn=collate, position=self._trained_batches,
                               persistent_workers=self.num_workers > 0, **worker_options(self.num_workers))

    def _trained_batches(self) -> int:
        """Batches of the current epoch whose training step finished, counted as Lightning resumes them.

        Saved during ``on_train_batch_end`` (ModelCheckpoint, an interrupt there), the batch is
        processed but not yet completed, and Lightning's restart counts it done; otherwise it
        restarts after the last completed batch.
        """
        if self.trainer is None:
            return 0
        progress = self.trainer.fit_loop.epoch_loop.batch_progress.current
        if progress.ready == progress.started == progress.processed == progress.completed + 1:
            return progress.processed
        return progress.completed

    def _eval_dataloader(self, dataset: InstanceDataset) -> DataLoader:
        sampler = None
        num_replicas, rank = self._replicas_and_rank()
        if num_replicas is not None and num_replicas > 1 and not self._lightning_injects_sampler():
            sampler = ShardSampler(len(dataset), num_replicas=num_replicas, rank=rank)
        return DataLoader(dataset, batch_size=self.batch_size, shuffle=False, sampler=sampler,
                          collate_fn=collate_views,
                          **worker_options(self.num_workers))

    def val_dataloader(self) -> DataLoader:
        self._require_setup()
        return self._eval_dataloader(self.val_dataset)

    def test_dataloader(self) -> DataLoader:
        self._require_setup()
        return self._eval_dataloader(self.test_dataset)

    def predict_dataloader(self) -> DataLoader:
        """``predict_root``'s photos (one, a folder or a glob) at their own size, ``batch_size``
        photos of equal size a batch (:func:`mirage_gsd.gsd.data.photos.photo_loader`)."""
        from mirage_gsd.gsd.data.photos import photo_loader

        if self.predict_root is None:
            raise ValueError("MirageDataModule: set the photos to predict with --data.predict_root PHOTO|FOLDER|GLOB")
        num_replicas, rank = self._replicas_and_rank()
        return photo_loader(self.predict_root, self.batch_size, self.predict_annotations,
                            num_replicas=num_replicas or 1, rank=rank or 0, **worker_options(self.num_workers))
