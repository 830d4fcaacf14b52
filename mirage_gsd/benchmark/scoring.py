"""Score saved predictions against a 3D-Mirage manifest (the ``score`` command).

This is how a model that is not a plugin (a closed API, DepthPro, ...) is scored: predictions
saved as ``full/<scene>.npy`` and ``crop/<id>.npy`` (float (H, W) at any resolution) are read,
checked, and scored instance by instance with exactly the protocol of
:mod:`mirage_gsd.metrics.mirage`. A bad instance is skipped with its reason; the rest is scored.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mirage_gsd.geometry import crop_pair
from mirage_gsd.io import FileRefused, read_npy
from mirage_gsd.metrics.functional import MIN_ROI_PIXELS, aggregate_dcs_ccs, instance_dcs_ccs
from mirage_gsd.scenes.annotations import AnnotationError, Scene, load_scene

SCORE_KEYS = ("dcs", "d_cluster", "d_avg", "ccs", "D_cluster", "D_avg")


class PredictionError(ValueError):
    """A prediction file that cannot be scored; ``str(err)`` is ``"<file>: <problem>"``."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")


def load_prediction(path: Path | str) -> np.ndarray:
    """A saved prediction as float (H, W); singleton leading/trailing axes are dropped.

    Read by :func:`mirage_gsd.io.read_npy` (its header checked against the per-array budget before
    anything is allocated) and kept as float32 where that holds every value exactly (float16,
    float32, 8- and 16-bit integers), else as float64: the functional computes in float64 itself,
    so a float32 map is not copied to float64 whole (:func:`instance_views` converts the part it samples).
    """
    path = Path(path)
    if not path.exists():
        raise PredictionError(path, "prediction file not found")
    try:
        array = read_npy(path)
    except FileRefused as err:
        raise PredictionError(path, err.reason) from None
    if array.size == 0:
        raise PredictionError(path, f"empty prediction (shape {array.shape})")
    if not np.issubdtype(array.dtype, np.number):
        raise PredictionError(path, f"not a real-valued array (dtype {array.dtype})")
    squeezed = array
    while squeezed.ndim > 2 and squeezed.shape[0] == 1:
        squeezed = squeezed[0]
    while squeezed.ndim > 2 and squeezed.shape[-1] == 1:
        squeezed = squeezed[..., 0]
    if squeezed.ndim != 2:
        raise PredictionError(path, f"expected a 2-D (H, W) prediction, got shape {array.shape}")
    if min(squeezed.shape) < 3:
        raise PredictionError(path, f"prediction of shape {squeezed.shape} is too small to score")
    bad = ~np.isfinite(squeezed)
    if bad.any():
        raise PredictionError(path, f"holds {int(bad.sum())} NaN/inf values")
    return squeezed.astype(np.result_type(squeezed.dtype, np.float32), copy=False)


def check_crop_box(scene: Scene, crop_box: list[float]) -> None:
    x1, y1, x2, y2 = crop_box
    if not (0 <= x1 < x2 <= scene.width and 0 <= y1 < y2 <= scene.height):
        raise AnnotationError(
            scene.annotation_path, f"crop box {list(crop_box)} is outside the {scene.width}x{scene.height} image"
        )


@dataclass
class InstanceScore:
    id: str
    top10sum: tuple[float, float]
    mean10: tuple[float, float]
    crop_size: tuple[int, int]


@dataclass
class ScoreReport:
    scores: dict[str, float]
    n: int
    instances: list[InstanceScore] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            **self.scores,
            "n": self.n,
            "skipped": len(self.skipped),
            "per_instance": [
                {"id": s.id, "top10sum": list(s.top10sum), "mean10": list(s.mean10), "crop_size": list(s.crop_size)}
                for s in self.instances
            ],
            "skipped_instances": self.skipped,
        }


def _sampled_window(full: np.ndarray, crop_box: list[float], width: int, height: int):
    """The rows and columns of ``full`` (Hf, Wf) that the crop's samples fall between, as float64
    ``(1, 1, h', w')``, with the crop box and image size that address them as the whole map did.

    :func:`~mirage_gsd.geometry.resample_to_crop` samples ``x * Wf / W0`` for x in the box, so the
    columns ``c0..c1`` around them are the image strip ``c0 W0 / Wf`` wide ``(c1 - c0 + 1) W0 / Wf``;
    one column more on each side keeps the rounding of the sample positions inside the window,
    and the last column stays the border the samples clamp to."""
    rows, columns = full.shape
    x1, y1, x2, y2 = (float(v) for v in crop_box)

    def span(low: float, high: float, image_side: int, side: int) -> tuple[int, int]:
        first = max(0, math.floor(low * side / image_side) - 1)
        last = min(side - 1, math.floor(high * side / image_side) + 2)
        return first, max(last, min(first + 1, side - 1))

    c0, c1 = span(x1, x2, width, columns)
    r0, r1 = span(y1, y2, height, rows)
    window = torch.from_numpy(np.ascontiguousarray(full[r0 : r1 + 1, c0 : c1 + 1], dtype=np.float64))[None, None]
    scale_x, scale_y = width / columns, height / rows  # image pixels per map pixel
    box = [x1 - c0 * scale_x, y1 - r0 * scale_y, x2 - c0 * scale_x, y2 - r0 * scale_y]
    size = [(c1 - c0 + 1) * scale_x, (r1 - r0 + 1) * scale_y]
    return window, torch.tensor([box], dtype=torch.float64), torch.tensor([size], dtype=torch.float64)


def instance_views(scene: Scene, crop_box: list[float], full: np.ndarray, crop: np.ndarray):
    """``(full_in_crop, crop_pred, roi)``, each (1, 1, h, w), for one instance at the crop's size:
    the protocol's pair (:func:`~mirage_gsd.geometry.crop_pair`, the crop map already at its own size).

    The full prediction is resampled in float64 from the window of it that the crop box covers, so
    a float32 map is never copied to float64 whole; ``crop_pred`` is float64 too."""
    check_crop_box(scene, crop_box)
    h, w = crop.shape
    roi = torch.from_numpy(scene.roi_mask(crop_box, (h, w))).bool()[None, None]
    window, box, size = _sampled_window(full, crop_box, scene.width, scene.height)
    crop_pred = torch.from_numpy(np.asarray(crop, dtype=np.float64))[None, None]
    return (*crop_pair(window, crop_pred, box, size, (h, w)), roi)


def _by_scene(records: list[dict]) -> list[int]:
    """Indices of ``records``, those of one scene together, scenes in their first order."""
    groups: dict[str, list[int]] = {}
    for index, record in enumerate(records):
        groups.setdefault(record["scene"], []).append(index)
    return [index for group in groups.values() for index in group]


def score_predictions(
    records: Iterable[dict],
    predictions: Path | str,
    split: str | None = None,
    on_skip: Callable[[str, str], None] | None = None,
    progress: Callable[[list], Iterable] | None = None,
) -> ScoreReport:
    """Score every manifest record (``split`` filters) from a predictions folder.

    ``records`` are manifest entries with ``annotation_path`` resolved (see
    :func:`mirage_gsd.scenes.instances.read_manifest`). ``on_skip(id, reason)`` hears each skip.

    Scene by scene: one scene's full prediction and annotation are held while its instances are
    scored, then dropped, and only per-instance statistics are kept, so memory does not grow
    with the number of scenes. The report lists instances and skips in the records' order.
    """
    predictions = Path(predictions)
    chosen = [r for r in records if split in (None, "all") or r.get("split") == split]
    order = _by_scene(chosen)
    # per record index: (top10sum, mean10, valid, crop size), or the reason it was skipped
    outcomes: dict[int, tuple | str] = {}
    scene_key, full, scenes = None, None, {}

    for index in progress(order) if progress else order:
        record = chosen[index]
        if record["scene"] != scene_key:  # the previous scene's prediction and annotations are let go here
            scene_key, scenes = record["scene"], {}
            try:
                full = load_prediction(predictions / "full" / f"{scene_key}.npy")
            except PredictionError as err:
                full = err
        annotation = Path(record["annotation_path"])
        if annotation not in scenes:
            try:
                scenes[annotation] = load_scene(annotation)
            except AnnotationError as err:
                scenes[annotation] = err
        outcomes[index] = _instance_outcome(record, scenes[annotation], full, predictions)
        if isinstance(outcomes[index], str) and on_skip is not None:
            on_skip(record["id"], outcomes[index])
    del full, scenes
    return _report(chosen, outcomes)


def _instance_outcome(record: dict, scene: Scene | AnnotationError, full: np.ndarray | PredictionError,
                      predictions: Path) -> tuple | str:
    """(top10sum, mean10, valid, crop size) of one record's instance, or the reason it is skipped
    (a scene or full prediction that failed to load is passed as its error)."""
    try:
        if isinstance(scene, Exception):
            raise scene
        if isinstance(full, Exception):
            raise full
        crop = load_prediction(predictions / "crop" / f"{record['id']}.npy")
        views = instance_views(scene, record["crop_box"], full, crop)
    except (AnnotationError, PredictionError) as err:
        return str(err)
    if int(views[2].sum()) < MIN_ROI_PIXELS:
        return (f"{Path(record['annotation_path'])}: fewer than {MIN_ROI_PIXELS} ROI pixels in crop "
                f"{record['crop_box']} at {crop.shape}")
    return (*instance_dcs_ccs(*views), tuple(crop.shape))


def _report(chosen: list[dict], outcomes: dict[int, tuple | str]) -> ScoreReport:
    """The report of ``chosen`` records in their order: skips with reasons, instances, the aggregate."""
    report = ScoreReport(scores={}, n=0)
    per_instance = []
    for index, record in enumerate(chosen):
        outcome = outcomes[index]
        if isinstance(outcome, str):
            report.skipped.append({"id": record["id"], "reason": outcome})
            continue
        top, mean, valid, size = outcome
        report.instances.append(InstanceScore(record["id"], tuple(top[0].tolist()), tuple(mean[0].tolist()), size))
        per_instance.append((top, mean, valid))
    if report.instances:
        # per-instance statistics, aggregated once: the functionals, so scoring never imports torchmetrics
        result = aggregate_dcs_ccs(*(torch.cat(column) for column in zip(*per_instance, strict=True)))
        report.scores = {k: float(result[k]) for k in SCORE_KEYS}
        report.n = int(result["n"])
    else:
        report.scores = {k: float("nan") for k in SCORE_KEYS}
    return report


def write_report(report: ScoreReport, path: Path | str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report.to_json(), indent=1))
