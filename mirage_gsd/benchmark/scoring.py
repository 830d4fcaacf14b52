"""Score saved predictions against a 3D-Mirage manifest (the ``score`` command).

This is how a model that is not a plugin (a closed API, DepthPro, ...) is scored: predictions
saved as ``full/<scene>.npy`` and ``crop/<id>.npy`` (float (H, W) at any resolution) are read,
checked, and scored instance by instance with exactly the protocol of
:mod:`mirage_gsd.metrics.mirage`. A bad instance is skipped with its reason; the rest is scored.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mirage_gsd.geometry import resample_to_crop
from mirage_gsd.metrics.functional import MIN_ROI_PIXELS, aggregate_dcs_ccs, instance_dcs_ccs
from mirage_gsd.scenes.annotations import AnnotationError, Scene, load_scene

SCORE_KEYS = ("dcs", "d_cluster", "d_avg", "ccs", "D_cluster", "D_avg")


class PredictionError(ValueError):
    """A prediction file that cannot be scored; ``str(err)`` is ``"<file>: <problem>"``."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")


def load_prediction(path: Path | str) -> np.ndarray:
    """A saved prediction as float64 (H, W); singleton leading/trailing axes are dropped."""
    path = Path(path)
    if not path.exists():
        raise PredictionError(path, "prediction file not found")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise PredictionError(path, f"unreadable .npy ({err})") from None
    if array.size == 0:
        raise PredictionError(path, f"empty prediction (shape {array.shape})")
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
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
    return squeezed.astype(np.float64)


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


def instance_views(scene: Scene, crop_box: list[float], full: np.ndarray, crop: np.ndarray):
    """``(full_in_crop, crop_pred, roi)``, each (1, 1, h, w), for one instance at the crop's size."""
    check_crop_box(scene, crop_box)
    h, w = crop.shape
    roi = torch.from_numpy(scene.roi_mask(crop_box, (h, w))).bool()[None, None]
    full_t = torch.from_numpy(full)[None, None]
    full_in_crop = resample_to_crop(
        full_t, torch.tensor([crop_box], dtype=full_t.dtype), torch.tensor([[scene.width, scene.height]]), (h, w)
    )
    return full_in_crop, torch.from_numpy(crop)[None, None], roi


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
    """
    predictions = Path(predictions)
    chosen = [r for r in records if split in (None, "all") or r.get("split") == split]
    scenes: dict[Path, Scene | AnnotationError] = {}
    full_cache: dict[str, np.ndarray | PredictionError] = {}
    # per-instance statistics, aggregated once: the functionals, so scoring never imports torchmetrics
    per_instance: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    report = ScoreReport(scores={}, n=0)
    scored: list[tuple[str, tuple[int, int]]] = []

    def skip(instance_id: str, reason: str) -> None:
        report.skipped.append({"id": instance_id, "reason": reason})
        if on_skip is not None:
            on_skip(instance_id, reason)

    for record in progress(chosen) if progress else chosen:
        annotation = Path(record["annotation_path"])
        if annotation not in scenes:
            try:
                scenes[annotation] = load_scene(annotation)
            except AnnotationError as err:
                scenes[annotation] = err
        scene = scenes[annotation]
        if record["scene"] not in full_cache:
            try:
                full_cache[record["scene"]] = load_prediction(predictions / "full" / f"{record['scene']}.npy")
            except PredictionError as err:
                full_cache[record["scene"]] = err
        full = full_cache[record["scene"]]
        try:
            if isinstance(scene, Exception):
                raise scene
            if isinstance(full, Exception):
                raise full
            crop = load_prediction(predictions / "crop" / f"{record['id']}.npy")
            views = instance_views(scene, record["crop_box"], full, crop)
        except (AnnotationError, PredictionError) as err:
            skip(record["id"], str(err))
            continue
        if int(views[2].sum()) < MIN_ROI_PIXELS:
            skip(record["id"], f"{annotation}: fewer than {MIN_ROI_PIXELS} ROI pixels in crop {record['crop_box']} at {crop.shape}")
            continue
        per_instance.append(instance_dcs_ccs(*views))
        scored.append((record["id"], tuple(crop.shape)))
    for (instance_id, size), (top, mean, _) in zip(scored, per_instance, strict=True):
        report.instances.append(InstanceScore(instance_id, tuple(top[0].tolist()), tuple(mean[0].tolist()), size))
    if report.instances:
        result = aggregate_dcs_ccs(*(torch.cat(column) for column in zip(*per_instance, strict=True)))
        report.scores = {k: float(result[k]) for k in SCORE_KEYS}
        report.n = int(result["n"])
    else:
        report.scores = {k: float("nan") for k in SCORE_KEYS}
    return report


def write_report(report: ScoreReport, path: Path | str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report.to_json(), indent=1))
