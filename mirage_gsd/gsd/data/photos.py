"""The photos ``predict`` reads: one photo, a folder or a glob (:func:`mirage_gsd.io.resolve_images`),
each at its own size with EXIF orientation applied, batched by equal size (no resize, no padding)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from mirage_gsd.io import ImageDecodeError, image_tensor, load_photo, photo_size, resolve_images


class ImageFolderDataset(Dataset):
    """The photos of ``spec`` (:func:`resolve_images`) at their own size, EXIF orientation applied.

    Items: ``image`` (3, H, W) float32 in [0, 1]; ``path`` (str, relative to the base folder);
    ``annotation`` (str: the LabelMe JSON in ``annotations`` for it, ``""`` when there is none);
    ``error`` (str: why the photo could not be decoded, ``""`` when it could).
    """

    def __init__(self, spec: str | Path, annotations: str | Path | None = None):
        self.root, self.paths = resolve_images(spec)
        self.annotations = None if annotations is None else Path(annotations)
        if self.annotations is not None and not self.annotations.is_dir():
            raise FileNotFoundError(f"{self.annotations}: not a folder of LabelMe files (data.predict_annotations)")

    def __len__(self) -> int:
        return len(self.paths)

    def sizes(self) -> list[tuple[int, int]]:
        """(H, W) of every photo after orientation, from the headers (no decoding)."""
        return [photo_size(self.root / relative) for relative in self.paths]

    def annotation_for(self, relative: Path) -> Path | None:
        """``<annotations>/<rel>.json``, else ``<annotations>/<stem>.json`` (a flat LabelMe folder)."""
        if self.annotations is None:
            return None
        for candidate in (self.annotations / relative.with_suffix(".json"), self.annotations / f"{relative.stem}.json"):
            if candidate.is_file():
                return candidate
        return None

    def __getitem__(self, index: int) -> dict[str, Any]:
        relative = self.paths[index]
        annotation = self.annotation_for(relative)
        item = {"path": relative.as_posix(), "annotation": "" if annotation is None else str(annotation), "error": ""}
        try:
            photo = load_photo(self.root / relative)
        except ImageDecodeError as err:
            return {**item, "image": None, "error": err.reason}
        return {**item, "image": image_tensor(photo)}


class SizeBatchSampler(Sampler[list[int]]):
    """Batches of at most ``batch_size`` indices whose photos have the same size, in file order
    (first appearance of each size); ``rank`` takes every ``num_replicas``-th batch."""

    def __init__(self, sizes: Sequence[tuple[int, int]], batch_size: int, num_replicas: int = 1, rank: int = 0):
        groups: dict[tuple[int, int], list[int]] = {}
        for index, size in enumerate(sizes):
            groups.setdefault(tuple(size), []).append(index)
        batches = [group[i : i + batch_size] for group in groups.values() for i in range(0, len(group), batch_size)]
        self.batches = batches[rank::num_replicas]

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def collate_photos(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack the decodable photos of a batch; the others go to ``skipped`` as ``(path, reason)``."""
    good = [item for item in items if not item["error"]]
    sizes = {tuple(item["image"].shape) for item in good}
    if len(sizes) > 1:  # a header that lied about the size: fall back to the first size only
        first = tuple(good[0]["image"].shape)
        good = [item for item in good if tuple(item["image"].shape) == first]
    kept = {item["path"] for item in good}
    if len(good) == 1:  # a batch of one is a view of its photo: stacking would copy it whole (600 MB at 48 MP)
        images = good[0]["image"][None]
    else:
        images = torch.stack([item["image"] for item in good]) if good else torch.zeros(0, 3, 1, 1)
    return {
        "image": images,
        "path": [item["path"] for item in good],
        "annotation": [item["annotation"] for item in good],
        "skipped": [(item["path"], item["error"] or "its size differs from its header's") for item in items
                    if item["path"] not in kept],
    }


def photo_loader(spec: str | Path, batch_size: int = 1, annotations: str | Path | None = None,
                 num_replicas: int = 1, rank: int = 0, **loader_options: Any) -> DataLoader:
    """A DataLoader over :class:`ImageFolderDataset` batching photos of equal size."""
    dataset = ImageFolderDataset(spec, annotations)
    sampler = SizeBatchSampler(dataset.sizes(), batch_size, num_replicas, rank)
    return DataLoader(dataset, batch_sampler=sampler, collate_fn=collate_photos, **loader_options)
