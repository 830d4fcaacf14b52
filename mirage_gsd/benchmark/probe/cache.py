"""Each model's predictions cached in the score layout under ``OUT/cache/<name>/``, so an interrupted probe resumes.

Views are rendered like the datamodule renders them (:class:`mirage_gsd.scenes.views.ViewRenderer`:
the whole image and the ORIGINAL image's crop box, each resized to the probe's size). A file already
in the cache is not recomputed and is written whole or not at all; ``probe.json`` beside the files
records the entry and size that made them, so a cache made by another model or size is refused.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mirage_gsd.benchmark.probe.errors import ProbeError
from mirage_gsd.io import read_json

CACHE_META = "probe.json"

def expected_files(records: Sequence[dict], folder: Path) -> list[Path]:
    """Every prediction file the score layout needs for ``records``: full/<scene>.npy, crop/<id>.npy."""
    scenes = dict.fromkeys(r["scene"] for r in records)
    return [folder / "full" / f"{s}.npy" for s in scenes] + [folder / "crop" / f"{r['id']}.npy" for r in records]


def check_cache_meta(folder: Path, meta: dict) -> None:
    """Record ``meta`` beside a new cache, or :class:`ProbeError` when an existing cache was made by another one."""
    path = folder / CACHE_META
    if path.exists():
        try:
            saved = read_json(path)
        except ValueError:  # unreadable, refused or not JSON: not the meta of this run either
            saved = None
        if saved != meta:
            raise ProbeError(path, f"this cache was made by {saved}, this run asks {meta}; "
                                   f"delete {folder} or pick another --out")
    else:
        folder.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(meta, indent=1))


def _save_atomic(path: Path, array: np.ndarray) -> None:
    # write then rename, so an interrupted run never leaves half a file that counts as done
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    with open(partial, "wb") as handle:
        np.save(handle, array)
    os.replace(partial, path)


def _skip(on_skip: Callable[[str, str], None] | None, records: Sequence[dict], err: Exception) -> None:
    if on_skip is not None:
        for record in records:
            on_skip(record["id"], str(err))


def _by_scene(records: Sequence[dict]) -> dict[str, list[dict]]:
    """``records`` grouped by scene, scenes and records in their first order."""
    groups: dict[str, list[dict]] = {}
    for record in records:
        groups.setdefault(record["scene"], []).append(record)
    return groups


def _missing_views(renderer, scene_key: str, group: list[dict], folder: Path,
                   on_skip: Callable[[str, str], None] | None) -> Iterator[list[tuple[Path, Any]]]:
    """For each record of one scene that is rendered, the (file, view (3, H, W)) pairs it adds: its crop if
    missing, and the scene's full view with the first one if that is missing. Lazily, so that files saved
    between two records count; a scene whose image or annotation cannot be read skips all its records."""
    from mirage_gsd.io import load_image
    from mirage_gsd.scenes.annotations import AnnotationError, load_scene

    full_path = folder / "full" / f"{scene_key}.npy"
    crops = [r for r in group if not (folder / "crop" / f"{r['id']}.npy").exists()]
    if full_path.exists() and not crops:
        return
    try:
        image = load_image(group[0]["image_path"])
        scene = load_scene(group[0]["annotation_path"])
    except (AnnotationError, ValueError) as err:
        _skip(on_skip, group, err)
        return
    full_wanted = not full_path.exists()
    # the full view comes with any rendered item; render the first record if no crop is missing
    for record in crops or group[:1]:
        try:
            item = renderer.render(image, record["crop_box"], scene, item_id=record["id"], scene_key=scene_key)
        except ValueError as err:
            _skip(on_skip, [record], err)
            continue
        added = []
        if full_wanted:
            added.append((full_path, item["full"]))
            full_wanted = False
        if record in crops:
            added.append((folder / "crop" / f"{record['id']}.npy", item["crop"]))
        yield added


def predict_missing(
    net,
    records: Sequence[dict],
    folder: Path,
    size: tuple[int, int],
    device: str = "cpu",
    batch_size: int = 8,
    on_saved: Callable[[int], None] | None = None,
    on_skip: Callable[[str, str], None] | None = None,
) -> int:
    """Predict and save every view of ``records`` whose file is missing under ``folder``; returns the count.

    Views are rendered from the original pixels by the benchmark's :class:`~mirage_gsd.scenes.views.ViewRenderer`
    (``full_size = crop_size = size``); predictions are saved as float32 (h, w).
    """
    import torch

    from mirage_gsd.scenes.views import ViewRenderer

    renderer = ViewRenderer(full_size=size, crop_size=size)
    pending: list[tuple[Path, torch.Tensor]] = []  # (file, rendered view (3, H, W))
    written = 0

    def flush() -> None:
        nonlocal written
        if not pending:
            return
        with torch.no_grad():  # not inference_mode: a model's cached tensors must stay usable by a later fit
            out = net(torch.stack([view for _, view in pending]).to(device))
        if out.ndim != 4 or out.shape[1] != 1:
            raise ValueError(f"model output must be (B, 1, h, w), got {tuple(out.shape)}")
        for (path, _), prediction in zip(pending, out[:, 0].float().cpu().numpy(), strict=True):
            _save_atomic(path, prediction)
        written += len(pending)
        if on_saved is not None:
            on_saved(len(pending))
        pending.clear()

    for scene_key, group in _by_scene(records).items():
        for added in _missing_views(renderer, scene_key, group, folder, on_skip):
            pending.extend(added)
            if len(pending) >= batch_size:
                flush()
    flush()
    return written
