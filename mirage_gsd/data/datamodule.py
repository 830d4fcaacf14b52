"""Dual-view batches for Grounded Self-Distillation: 3D-Mirage scenes and negatives, 4:1 (DESIGN.md).

Every item is rendered twice from the ORIGINAL pixels: the whole image resized to ``full_size``
and the crop box region resized to ``crop_size`` (both ``(H, W)``, aspect not kept, as the
paper's 640x480 processing). Images are resized with ``cv2.INTER_AREA`` when both sides shrink,
``cv2.INTER_LINEAR`` otherwise; masks are never resized but rasterized at the target size
(``Scene.roi_mask``'s int32-truncation + ``cv2.fillPoly`` rule); ground-truth depth is resampled
bilinearly (``INTER_LINEAR``), which keeps a plane a plane (nearest neighbour left a staircase
that scored DCS 94 on the ground truth itself; OpenCV's INTER_AREA steps at non-integer scales).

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

Bad items (:mod:`mirage_gsd.data.skips`): an unreadable training image is replaced by the next
readable item, an unreadable val/test image or a crop box outside its image leaves its instance
out; each is named once and counted in a summary at the end of every epoch (:attr:`MirageDataModule.skip_log`).
"""

from __future__ import annotations

import multiprocessing as mp

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch import LightningDataModule
from lightning.pytorch.utilities import rank_zero_warn
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from mirage_gsd.annotations import AnnotationError, Scene, load_scene
from mirage_gsd.data.instances import (DEFAULT_SEED, crop_box_problem, make_instances, read_manifest,
                                       sample_crop_boxes, scene_rng)
from mirage_gsd.data.negatives import NegativesDataset
from mirage_gsd.data.sampler import InterleavedBatchSampler, ResumableLoader, ShardSampler, SharedEpoch
from mirage_gsd.data.skips import SkipLog, drop_unreadable, load_or_mark, load_or_replace
from mirage_gsd.io import load_image, load_map

# Mirage World keeps depth/<image folder>/<key>.npy beside its image folders; a flat depth/<key>.npy also works
DEFAULT_DEPTH_PATTERNS = ("{image_dir}/../depth/{folder}/{stem}.npy", "{image_dir}/../depth/{stem}.npy")
# the benchmark split (and the val hold-out) never follow the training seed
SPLIT_SEED = DEFAULT_SEED
VAL_FALLBACK_SHARE = 0.10
IMAGE_KEYS = ("full", "crop")
MASK_KEYS = ("full_roi", "crop_roi")
INSTANCE_KEYS = ("full_instances", "crop_instances")
DEPTH_KEYS = ("full_depth", "crop_depth")

__all__ = [
    "DepthPattern", "InstanceDataset", "MirageDataModule", "SceneCropsDataset", "TrainDataset",
    "ViewRenderer", "collate_views", "surface_masks",
]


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


def _depth_lookup(depth: str | Sequence[str] | Callable[[Path], Path | None] | None) -> Callable[[Path], Path | None] | None:
    if depth is None or callable(depth):
        return depth
    return DepthPattern(depth)


def _load_depth(depth_for: Callable[[Path], Path | None] | None, image_path: Path) -> np.ndarray | None:
    path = depth_for(image_path) if depth_for is not None else None
    return load_map(path) if path is not None else None


# --------------------------------------------------------------------------------------------- rendering


def surface_masks(scene: Scene, crop_box: Sequence[float] | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
    """One mask per illusion surface, (J, h, w) uint8: :meth:`Scene.surface_masks`."""
    return scene.surface_masks(crop_box, size)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, C) or (H, W) -> ``size`` = (h, w): INTER_AREA when both sides shrink, INTER_LINEAR otherwise."""
    h, w = size
    shrinks = h <= image.shape[0] and w <= image.shape[1]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrinks else cv2.INTER_LINEAR)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) -> (h, w) bilinearly at pixel centres: exact on planes, so a flat surface stays flat."""
    h, w = size
    return cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)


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


def _pixel_box(crop_box: Sequence[float], width: int, height: int, where: str) -> list[int]:
    x1, y1, x2, y2 = (int(round(float(v))) for v in crop_box)
    if not (0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height):
        raise ValueError(f"{where}: crop_box {list(crop_box)} does not fit inside the {width}x{height} image")
    return [x1, y1, x2, y2]


def _hwc_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32))


def _plane_tensor(plane: np.ndarray) -> torch.Tensor:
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

    full_size: tuple[int, int] = (480, 640)
    crop_size: tuple[int, int] = (480, 640)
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
        box = _pixel_box(crop_box, width, height, item_id)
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

        item = {key: _hwc_tensor(views[key]) for key in IMAGE_KEYS}
        item.update({key: _plane_tensor(value) for key, value in views.items() if key not in IMAGE_KEYS})
        item["crop_box"] = torch.tensor(box, dtype=torch.float32)
        item["image_size"] = torch.tensor([width, height], dtype=torch.float32)
        item["is_negative"] = scene is None
        item["id"], item["scene"] = item_id, scene_key
        return item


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
    for key in DEPTH_KEYS:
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
        seed: int = 1337,
        min_coverage: float = 0.4,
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

    def _item(self, index: int) -> dict:
        scene, crop = self.scenes[index // self.crops_per_scene], index % self.crops_per_scene
        epoch = self.epoch.get()
        crop_box = self.crop_boxes(scene, epoch)[crop]
        item_id = f"{scene.key}_e{epoch}_{crop}"
        rng = scene_rng(self.seed, f"aug/{item_id}", epoch) if self.augment else None
        return self.views.render(load_image(scene.image_path), crop_box, scene, item_id=item_id, scene_key=scene.key,
                                 depth=_load_depth(self.depth_for, scene.image_path), rng=rng)


class InstanceDataset(Dataset):
    """Val/test: the manifest's instances with their fixed crop boxes, never augmented."""

    def __init__(self, records: Sequence[dict], scenes: dict[str, Scene], views: ViewRenderer,
                 depth_for: Callable[[Path], Path | None] | None = None):
        missing = sorted({r["scene"] for r in records} - set(scenes))
        if missing:
            raise ValueError(f"instances refer to scene(s) that are not loaded: {missing[:5]}")
        self.records, self.scenes, self.views, self.depth_for = list(records), scenes, views, depth_for

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        return load_or_mark(self._item, index, self.records[index]["id"])

    def _item(self, index: int) -> dict:
        record = self.records[index]
        image_path = Path(record["image_path"])
        return self.views.render(load_image(image_path), record["crop_box"], self.scenes[record["scene"]],
                                 item_id=record["id"], scene_key=record["scene"],
                                 depth=_load_depth(self.depth_for, image_path))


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


# --------------------------------------------------------------------------------------------- datamodule


def _worker_options(num_workers: int) -> dict:
    """DataLoader worker settings. Workers start from a fork server, not a fork of this process:
    a fork taken after OpenCV's or OpenMP's thread pools ran can deadlock in the worker (seen in
    the test suite); the fork server has no threads of its own."""
    if num_workers <= 0:
        return {"num_workers": 0}
    context = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    return {"num_workers": num_workers, "worker_init_fn": _init_worker, "multiprocessing_context": context}


def _init_worker(worker_id: int) -> None:
    # torch already limits each worker to one thread; OpenCV would otherwise take every core per worker
    cv2.setNumThreads(1)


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
    the instances are made from ``root`` with the released split and seed. A manifest without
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
        full_size: tuple[int, int] = (480, 640),
        crop_size: tuple[int, int] = (480, 640),
        negative_ratio: int = 4,
        hflip: float = 0.5,
        jitter: float = 0.05,
        seed: int = 1337,
        val_split: str = "val",
        test_split: str = "test",
        min_coverage: float = 0.4,
        crops_per_scene: int = 4,
        depth: str | Sequence[str] | Callable[[Path], Path | None] | None = DEFAULT_DEPTH_PATTERNS,
        predict_root: str | None = None,
        predict_annotations: str | None = None,
        paired_twins: bool = False,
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
        # beyond the paper: a painting and its own real twin in every illusion batch (mirage_gsd/data/paired.py)
        self.paired_twins = paired_twins
        self.root = None if root is None else Path(root)
        self.manifest = None if manifest is None else Path(manifest)
        self.negative_roots = [Path(p) for p in (negatives or [])]
        self.batch_size, self.num_workers = batch_size, num_workers
        self.negative_ratio, self.seed = negative_ratio, seed
        self.val_split, self.test_split = val_split, test_split
        self.min_coverage, self.crops_per_scene = min_coverage, crops_per_scene
        self.depth_for = _depth_lookup(depth)
        # predict: any folder of images (mirage_gsd/predict.py), LabelMe files optional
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
        if self.manifest is not None:
            return read_manifest(self.manifest)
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
        if self.negative_roots:
            negatives = NegativesDataset(self.negative_roots, self.train_views, seed=self.seed, depth_for=self.depth_for)
        else:
            rank_zero_warn("no negative folders given: every train batch is an illusion batch")
        self.train_dataset = TrainDataset(illusions, negatives)
        self.val_dataset = InstanceDataset(self._inside_images(val_records, scenes, "val"), scenes,
                                           self.eval_views, self.depth_for)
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
            from mirage_gsd.data.paired import PairedTrainDataset, collate_pairs

            dataset, collate, batch_size = PairedTrainDataset(dataset), collate_pairs, self.batch_size // 2
        batch_sampler = InterleavedBatchSampler(
            dataset.n_illusion, dataset.n_negative, batch_size, ratio=self.negative_ratio, shuffle=True,
            seed=self.seed, num_replicas=num_replicas, rank=rank, on_set_epoch=dataset.set_epoch,
        )
        # Lightning creates the first epoch's iterator before its first set_epoch: start at the trainer's epoch
        batch_sampler.set_epoch(self.trainer.current_epoch if self.trainer is not None else 0)
        return ResumableLoader(dataset, batch_sampler=batch_sampler, collate_fn=collate, position=self._trained_batches,
                               persistent_workers=self.num_workers > 0, **_worker_options(self.num_workers))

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
                          **_worker_options(self.num_workers))

    def val_dataloader(self) -> DataLoader:
        self._require_setup()
        return self._eval_dataloader(self.val_dataset)

    def test_dataloader(self) -> DataLoader:
        self._require_setup()
        return self._eval_dataloader(self.test_dataset)

    def predict_dataloader(self) -> DataLoader:
        """``predict_root``'s photos (one, a folder or a glob) at their own size, ``batch_size``
        photos of equal size a batch (:func:`mirage_gsd.predict.photo_loader`)."""
        from mirage_gsd.predict import photo_loader

        if self.predict_root is None:
            raise ValueError("MirageDataModule: set the photos to predict with --data.predict_root PHOTO|FOLDER|GLOB")
        num_replicas, rank = self._replicas_and_rank()
        return photo_loader(self.predict_root, self.batch_size, self.predict_annotations,
                            num_replicas=num_replicas or 1, rank=rank or 0, **_worker_options(self.num_workers))
