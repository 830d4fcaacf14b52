"""3D-Mirage instances: seed-deterministic context crops per scene and the ``instances.jsonl`` manifest.

An instance is a full image, its ROI polygons and one crop box ``[x1, y1, x2, y2]`` (int full-image
pixels) whose area is at least ``min_coverage`` ROI (docs/design.md, "Instances"). Each scene draws its
crops from its own generator, seeded by ``(seed, crc32(key), epoch)``, so its boxes do not depend
on the other scenes or their order.

Crop search, cheapest first, every coverage check vectorized with shapely 2 over arrays of boxes:

1. context crops: sides 35-85% of the image's, centred on random ROI points (rejection sampling);
2. ROI-sized crops: sides up to ~1.5x the largest box the ROI area can fill to ``min_coverage``,
   for ROIs too small or thin for context crops;
3. grow: a ``min_side`` square around the pole of inaccessibility (then random interior points)
   grown one side at a time while coverage holds, with random steps and targets so crops differ.

A ROI that no ``min_side`` square can cover enough raises :class:`AnnotationError`.
"""

from __future__ import annotations

import json
import math
import os
import zlib
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.ops import polylabel

from mirage_gsd.io import confined_path, parse_json, read_labelme, read_text
from mirage_gsd.scenes.annotations import AnnotationError, Scene, load_scenes
from mirage_gsd.scenes.protocol import DEFAULT_SEED, MIN_COVERAGE
from mirage_gsd.scenes.split import split_scenes

MIN_SIDE_PX = 32
CONTEXT_SIDE_SHARE = (0.35, 0.85)
CANDIDATE_BATCH = 256
GROW_MAX_STEPS = 400
PROGRESS_MIN_SCENES = 50
#: a ROI of more disjoint parts than this is measured part by part through a tree (:func:`box_coverage`)
TREE_MIN_PARTS = 64
MANIFEST_FIELDS = ("id", "scene", "image", "annotation", "crop_box", "split")
RESOLVED_FIELDS = ("image_path", "annotation_path")


# --------------------------------------------------------------------------------------------- coverage


def _checked_boxes(boxes) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    width, height = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    if ((width <= 0) | (height <= 0)).any():
        bad = boxes[(width <= 0) | (height <= 0)][0].tolist()
        raise ValueError(f"crop boxes need x2 > x1 and y2 > y1, got {bad}")
    return boxes


def box_coverage(roi, boxes: np.ndarray) -> np.ndarray:
    """ROI share of each box: ``boxes`` (K, 4) x1, y1, x2, y2 -> (K,) float64 in [0, 1]."""
    boxes = _checked_boxes(boxes)
    width, height = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    rects = shapely.box(boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3])
    parts = shapely.get_parts(roi)
    if len(parts) > TREE_MIN_PARTS:
        return _area_in_boxes(parts, rects, boxes) / (width * height)
    inside = shapely.area(shapely.intersection(roi, rects))
    return inside / (width * height)


def _area_in_boxes(parts: np.ndarray, rects: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The area of the disjoint ``parts`` inside each of ``rects`` (``boxes`` (K, 4) their bounds).

    A tree of the parts' bounds gives the pairs that can meet; a part whose bounds lie inside the
    box counts whole and only those crossing its edge are intersected, so a ROI of thousands of
    small polygons costs near-linear time, where one intersection with all of them per box did not."""
    box_index, part_index, whole = _meeting_parts(parts, rects, boxes)
    areas = shapely.area(parts)[part_index]
    crossing = ~whole
    areas[crossing] = shapely.area(shapely.intersection(parts[part_index[crossing]], rects[box_index[crossing]]))
    return np.bincount(box_index, weights=areas, minlength=len(rects))


def _meeting_parts(parts: np.ndarray, rects: np.ndarray, boxes: np.ndarray):
    """``(box_index, part_index, whole)``: every pair of a box and a part whose bounds meet (from a
    tree of the parts' bounds), and whether the part's bounds lie wholly inside the box."""
    box_index, part_index = shapely.STRtree(parts).query(rects)
    bounds, outer = shapely.bounds(parts)[part_index], boxes[box_index]
    whole = ((bounds[:, 0] >= outer[:, 0]) & (bounds[:, 1] >= outer[:, 1])
             & (bounds[:, 2] <= outer[:, 2]) & (bounds[:, 3] <= outer[:, 3]))
    return box_index, part_index, whole


def _bounded_area(parts: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(K,) an upper bound of the area of ``parts`` inside each box: per part, the smaller of its
    area and its bounds' overlap with the box."""
    bounds = shapely.bounds(parts)  # (P, 4)
    overlap_w = np.minimum(boxes[:, None, 2], bounds[None, :, 2]) - np.maximum(boxes[:, None, 0], bounds[None, :, 0])
    overlap_h = np.minimum(boxes[:, None, 3], bounds[None, :, 3]) - np.maximum(boxes[:, None, 1], bounds[None, :, 1])
    overlap = np.clip(overlap_w, 0, None) * np.clip(overlap_h, 0, None)
    return np.minimum(overlap, shapely.area(parts)[None, :]).sum(1)


def boxes_covered(roi, boxes: np.ndarray, min_coverage: float) -> np.ndarray:
    """``box_coverage(roi, boxes) >= min_coverage`` as (K,) bool, settled from the parts' bounds
    where they suffice: for a ROI of many parts, the parts wholly inside a box give a lower bound
    and those that reach it an upper one, and only a box between the two is intersected exactly
    (a search among thousands of tiny polygons that no box can cover otherwise takes minutes)."""
    boxes = _checked_boxes(boxes)
    parts = shapely.get_parts(roi)
    if len(parts) <= TREE_MIN_PARTS:
        # each part's area inside a box is at most its bounds' overlap with the box (and its own area):
        # a box that even this cannot cover is refused unintersected (most of a draw's candidates);
        # the margin keeps a near tie for shapely's exact answer
        needed = min_coverage * (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        covered = _bounded_area(parts, boxes) >= needed * (1.0 - 1e-9)
        if covered.any():
            covered[covered] = box_coverage(roi, boxes[covered]) >= min_coverage
        return covered
    rects = shapely.box(boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3])
    box_index, part_index, whole = _meeting_parts(parts, rects, boxes)
    areas = shapely.area(parts)[part_index]
    lower = np.bincount(box_index[whole], weights=areas[whole], minlength=len(boxes))
    upper = np.bincount(box_index, weights=areas, minlength=len(boxes))
    needed = min_coverage * (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    covered = lower >= needed
    undecided = ~covered & (upper >= needed)
    if undecided.any():
        covered[undecided] = box_coverage(roi, boxes[undecided]) >= min_coverage
    return covered


def coverage(scene: Scene, crop_box: Sequence[float]) -> float:
    """ROI area inside ``crop_box`` (exclusions cut out) divided by the box area."""
    return float(box_coverage(scene.roi_geometry(), np.asarray([crop_box]))[0])


# --------------------------------------------------------------------------------------------- sampling


def scene_rng(seed: int, key: str, epoch: int = 0) -> np.random.Generator:
    """A generator for one scene: ``(seed, crc32(key), epoch)`` -> stable across runs and scene sets."""
    return np.random.default_rng([int(seed), zlib.crc32(key.encode("utf-8")), int(epoch)])


def _largest_polygon(roi) -> Polygon:
    parts = [p for p in shapely.get_parts(roi) if isinstance(p, Polygon) and not p.is_empty]
    return max(parts, key=lambda p: p.area)


def _interior_points(roi, rng: np.random.Generator, count: int = 512, rounds: int = 8) -> np.ndarray:
    """Up to ``count`` uniform points inside the ROI, (P, 2); never empty (falls back to the pole)."""
    minx, miny, maxx, maxy = roi.bounds
    found = []
    for _ in range(rounds):
        xs = rng.uniform(minx, maxx, 4 * count)
        ys = rng.uniform(miny, maxy, 4 * count)
        inside = shapely.contains_xy(roi, xs, ys)
        found.append(np.stack([xs[inside], ys[inside]], axis=1))
        if sum(len(f) for f in found) >= count:
            break
    points = np.concatenate(found)[:count]
    if len(points) == 0:
        point = roi.representative_point()
        points = np.array([[point.x, point.y]])
    return points


def _boxes_around(centers: np.ndarray, widths: np.ndarray, heights: np.ndarray, image_w: int, image_h: int) -> np.ndarray:
    """Integer boxes (K, 4) of the given sides centred on ``centers`` (K, 2), shifted inside the image."""
    widths = np.clip(np.rint(widths), 1, image_w).astype(np.int64)
    heights = np.clip(np.rint(heights), 1, image_h).astype(np.int64)
    x1 = np.clip(np.rint(centers[:, 0] - widths / 2), 0, image_w - widths).astype(np.int64)
    y1 = np.clip(np.rint(centers[:, 1] - heights / 2), 0, image_h - heights).astype(np.int64)
    return np.stack([x1, y1, x1 + widths, y1 + heights], axis=1)


class _Picker:
    """Collects distinct accepted boxes in draw order until ``n`` are found."""

    def __init__(self, roi, n: int, min_coverage: float):
        self.roi, self.n, self.min_coverage = roi, n, min_coverage
        self.boxes: list[tuple[int, int, int, int]] = []

    @property
    def full(self) -> bool:
        return len(self.boxes) >= self.n

    def offer(self, candidates: np.ndarray) -> None:
        accepted = candidates[boxes_covered(self.roi, candidates, self.min_coverage)]
        for candidate in map(tuple, accepted.tolist()):
            if self.full:
                return
            if candidate not in self.boxes:
                self.boxes.append(candidate)


def _grow(roi, start: np.ndarray, target: tuple[int, int], image_w: int, image_h: int,
          min_coverage: float, rng: np.random.Generator) -> np.ndarray:
    """Grow ``start`` (4,) one side at a time towards ``target`` (w, h) while coverage holds."""
    current = start.copy()
    for _ in range(GROW_MAX_STEPS):
        width, height = current[2] - current[0], current[3] - current[1]
        step_x = max(1, int(round(rng.uniform(0.03, 0.12) * width)))
        step_y = max(1, int(round(rng.uniform(0.03, 0.12) * height)))
        room_x, room_y = max(0, target[0] - width), max(0, target[1] - height)
        moves = np.array([[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        steps = np.array([min(step_x, room_x), min(step_y, room_y), min(step_x, room_x), min(step_y, room_y)])
        candidates = current + moves * steps[:, None]
        candidates[:, [0, 2]] = np.clip(candidates[:, [0, 2]], 0, image_w)
        candidates[:, [1, 3]] = np.clip(candidates[:, [1, 3]], 0, image_h)
        grown = (candidates != current).any(axis=1)
        if not grown.any():
            break
        candidates = candidates[grown]
        ok = boxes_covered(roi, candidates, min_coverage)
        if not ok.any():
            break
        current = candidates[rng.choice(np.flatnonzero(ok))]  # a random valid side: crops differ
    return current


def sample_crop_boxes(
    scene: Scene,
    n: int = 4,
    rng: np.random.Generator | None = None,
    min_coverage: float = MIN_COVERAGE,
    side_share: tuple[float, float] = CONTEXT_SIDE_SHARE,
    min_side: int = MIN_SIDE_PX,
    tries: int = 1024,
) -> list[list[int]]:
    """``n`` distinct crop boxes ``[x1, y1, x2, y2]`` inside the image, each with ROI coverage >= ``min_coverage``.

    Sides are at least ``min_side`` px (or the image side if smaller) and at most ``side_share[1]``
    of the image side. ``rng`` defaults to ``scene_rng(DEFAULT_SEED, scene.key)``. If fewer than ``n``
    distinct boxes exist, the found ones repeat; if none exists, raises :class:`AnnotationError`.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0.0 < min_coverage <= 1.0:
        raise ValueError(f"min_coverage must lie in (0, 1], got {min_coverage}")
    rng = scene_rng(DEFAULT_SEED, scene.key) if rng is None else rng
    image_w, image_h = scene.width, scene.height
    side_floor = min(min_side, image_w, image_h)
    max_w = max(side_floor, int(side_share[1] * image_w))
    max_h = max(side_floor, int(side_share[1] * image_h))
    roi = scene.roi_geometry()
    # no box of at least side_floor^2 can reach min_coverage with less ROI than this
    if roi.is_empty or roi.area < min_coverage * side_floor**2:
        raise AnnotationError(
            scene.annotation_path,
            f"no crop box with ROI coverage >= {min_coverage:.0%}: ROI area {roi.area:.0f} px^2 is below "
            f"{min_coverage:.0%} of the smallest {side_floor}x{side_floor} crop",
        )
    picker = _Picker(roi, n, min_coverage)
    centers = _interior_points(roi, rng)
    rounds = math.ceil(tries / CANDIDATE_BATCH)  # tries=0 goes straight to the grow fallback

    def draw(low_w: float, high_w: float, low_h: float, high_h: float) -> None:
        for _ in range(rounds):
            if picker.full:
                return
            picks = centers[rng.integers(0, len(centers), CANDIDATE_BATCH)]
            widths = rng.uniform(low_w, high_w, CANDIDATE_BATCH)
            heights = rng.uniform(low_h, high_h, CANDIDATE_BATCH)
            picker.offer(_boxes_around(picks, widths, heights, image_w, image_h))

    # 1. context crops: sides 35-85% of the image, centred on ROI points
    draw(max(side_floor, side_share[0] * image_w), max_w, max(side_floor, side_share[0] * image_h), max_h)
    # 2. ROI-sized crops: a box larger than ~sqrt(area / coverage) cannot be covered enough
    roi_side = 1.5 * math.sqrt(roi.area / min_coverage)
    roi_w, roi_h = float(np.clip(roi_side, side_floor, max_w)), float(np.clip(roi_side, side_floor, max_h))
    draw(side_floor, roi_w, side_floor, roi_h)
    # 3. grow from inside the ROI: the pole first, then random interior points
    if not picker.full:
        pole = polylabel(_largest_polygon(roi), tolerance=1.0)
        starts = np.concatenate([[[pole.x, pole.y]], centers[rng.permutation(len(centers))[: 4 * n]]])
        squares = np.full(len(starts), side_floor)
        seeds = _boxes_around(starts, squares, squares, image_w, image_h)
        seed_ok = boxes_covered(roi, seeds, min_coverage)
        for seed in seeds[seed_ok]:
            if picker.full:
                break
            target = (int(rng.integers(side_floor, max_w + 1)), int(rng.integers(side_floor, max_h + 1)))
            picker.offer(_grow(roi, seed, target, image_w, image_h, min_coverage, rng)[None])
    if not picker.boxes:
        raise AnnotationError(
            scene.annotation_path,
            f"no crop box with ROI coverage >= {min_coverage:.0%} found (ROI area {roi.area:.0f} px^2, "
            f"crops at least {side_floor}x{side_floor} px): the ROI is too small or too thin",
        )
    boxes = [list(b) for b in picker.boxes]
    return [boxes[i % len(boxes)] for i in range(n)]


# --------------------------------------------------------------------------------------------- manifest


def _relative(path: Path, folder: Path) -> str:
    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(folder).resolve())).as_posix()
    except ValueError:  # another drive on Windows: keep it absolute
        return Path(path).resolve().as_posix()


def make_instances(
    root: Path | str,
    seed: int = DEFAULT_SEED,
    crops: int = 4,
    min_coverage: float = MIN_COVERAGE,
    test_share: float = 0.10,
    val_share: float = 0.0,
    on_error: Callable[[AnnotationError], None] | None = None,
    manifest_dir: Path | str | None = None,
    progress: bool | None = None,
) -> list[dict]:
    """Instance records for every valid scene in ``root`` (sorted by scene key, then crop).

    The split is drawn over the scenes that load, before crops are sampled, so a scene whose ROI
    is too small for any crop is skipped without moving the others between splits. Bad scenes go
    to ``on_error(err)`` and are skipped (``on_error=None`` raises on the first one). Paths are
    relative to ``manifest_dir`` (default ``root``). ``progress=None`` shows a bar from 50 scenes.
    """
    root = Path(root)
    manifest_dir = root if manifest_dir is None else Path(manifest_dir)
    errors: list[AnnotationError] = []

    def report(err: AnnotationError) -> None:
        errors.append(err)
        if on_error is None:
            raise err
        on_error(err)

    scenes = load_scenes(root, on_error=report)
    split = split_scenes([s.key for s in scenes], seed=seed, test_share=test_share, val_share=val_share)
    show = len(scenes) >= PROGRESS_MIN_SCENES if progress is None else progress
    if show:
        from rich.progress import track

        scenes_iter: Iterable[Scene] = track(scenes, description="crop boxes", transient=True)
    else:
        scenes_iter = scenes
    records = []
    for scene in scenes_iter:
        try:
            boxes = sample_crop_boxes(scene, n=crops, rng=scene_rng(seed, scene.key), min_coverage=min_coverage)
        except AnnotationError as err:
            report(err)
            continue
        image, annotation = _relative(scene.image_path, manifest_dir), _relative(scene.annotation_path, manifest_dir)
        for index, crop_box in enumerate(boxes):
            records.append({"id": f"{scene.key}_c{index}", "scene": scene.key, "image": image,
                            "annotation": annotation, "crop_box": crop_box, "split": split[scene.key]})
    if not records:
        raise AnnotationError(root, f"no valid 3D-Mirage scene ({len(errors)} bad file(s) skipped)")
    return records


def write_manifest(records: Iterable[dict], path: Path | str) -> Path:
    """Write records as JSONL (manifest fields first; resolved Paths from read_manifest dropped)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for record in records:
        ordered = {k: record[k] for k in MANIFEST_FIELDS if k in record}
        ordered.update({k: v for k, v in record.items() if k not in ordered and k not in RESOLVED_FIELDS})
        lines.append(json.dumps(ordered))
    partial = path.with_name(path.name + ".partial")
    partial.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    partial.replace(path)  # never leave a half-written benchmark behind
    return path


def crop_box_problem(crop_box: Sequence[float], width: int, height: int) -> str | None:
    """Why ``crop_box`` cannot be cut from a ``width`` x ``height`` image (as ``score`` rules), or None."""
    x1, y1, x2, y2 = (float(v) for v in crop_box)
    if 0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height:
        return None
    return f"crop box {list(crop_box)} is outside the {width}x{height} image"


def _check_record(record, where: str) -> None:
    if not isinstance(record, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(record).__name__}")
    missing = [k for k in MANIFEST_FIELDS if k not in record]
    if missing:
        raise ValueError(f"{where}: missing key(s) {', '.join(missing)}")
    for key in ("id", "scene", "image", "annotation", "split"):
        if not isinstance(record[key], str) or not record[key]:
            raise ValueError(f"{where}: {key!r} must be a non-empty string, got {record[key]!r}")
    crop_box = record["crop_box"]
    numbers = isinstance(crop_box, list) and len(crop_box) == 4 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in crop_box)
    if not numbers:
        raise ValueError(f"{where}: crop_box must be 4 finite numbers [x1, y1, x2, y2], got {crop_box!r}")
    x1, y1, x2, y2 = crop_box
    if x2 <= x1 or y2 <= y1 or x1 < 0 or y1 < 0:
        raise ValueError(f"{where}: crop_box {crop_box} needs 0 <= x1 < x2 and 0 <= y1 < y2")


#: what a manifest path outside its data root is told to do
ROOT_HINT = ("a manifest reads files under its data root only: give the folder that holds the data "
             "(score/probe --root DIR, data.root)")


def read_manifest(path: Path | str, root: Path | str | None = None) -> list[dict]:
    """Validated records of an ``instances.jsonl``; blank lines are skipped.

    Each record gets ``image_path`` and ``annotation_path``: absolute Paths resolved against the
    manifest's folder with every link resolved, which must lie under the data ``root`` (default:
    the manifest's folder; files are not opened here). The manifest itself is read by the guarded
    reader (a regular file within :data:`mirage_gsd.io.TEXT_MAX_BYTES`, each line within
    :data:`mirage_gsd.io.JSON_MAX_DEPTH`). Any bad line raises ``ValueError("path:line: ...")``,
    a path that leaves the root included.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: manifest not found")
    text = read_text(path)
    folder = path.resolve().parent
    root = folder if root is None else Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: the data root of {path} is not a folder")
    records, first_line = [], {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        record = parse_json(line, where)
        _check_record(record, where)
        if record["id"] in first_line:
            raise ValueError(f"{where}: duplicate id {record['id']!r} (first on line {first_line[record['id']]})")
        first_line[record["id"]] = number
        for key in ("image", "annotation"):
            record[f"{key}_path"] = confined_path(folder, record[key], root, f"{where}: {key}", ROOT_HINT)
        records.append(record)
    if not records:
        raise ValueError(f"{path}: manifest holds no instance")
    return records


# --------------------------------------------------------------------------------------------- CLI


def write_instances(root: Path | str, out: Path | str | None = None, *, seed: int = DEFAULT_SEED, crops: int = 4,
                    min_coverage: float = MIN_COVERAGE, test_share: float = 0.10, val_share: float = 0.0) -> int:
    """The ``instances`` command: write ``out`` (default ``ROOT/instances.jsonl``) and print a
    one-line summary; returns 1 if nothing is valid."""
    from rich.console import Console
    from rich.markup import escape

    console = Console(highlight=False, soft_wrap=True)  # one line each, whatever the terminal width
    root = Path(root)
    out = Path(out) if out else root / "instances.jsonl"
    skipped: list[AnnotationError] = []
    try:
        records = make_instances(
            root,
            seed=seed,
            crops=crops,
            min_coverage=min_coverage,
            test_share=test_share,
            val_share=val_share,
            on_error=skipped.append,
            manifest_dir=out.parent,
        )
    except (AnnotationError, FileNotFoundError) as err:
        reasons = _write_skip_reasons(skipped, out)
        where = f"; {len(skipped)} skipped, reasons in {reasons}" if reasons else ""
        console.print(f"[red]instances: nothing written[/red]: {escape(str(err))}{escape(where)}")
        return 1
    write_manifest(records, out)
    per_split: dict[str, int] = {}
    for record in records:
        per_split[record["split"]] = per_split.get(record["split"], 0) + 1
    splits = ", ".join(f"{name} {per_split[name]}" for name in ("train", "val", "test") if name in per_split)
    scenes = len({r["scene"] for r in records})
    reasons = _write_skip_reasons(skipped, out)
    left_out = left_out_of(root, scenes, test_share=test_share, val_share=val_share)  # not errors, but not silent
    # a manifest outside the scenes' folder reads them only with a data root that holds them
    elsewhere = not root.resolve().is_relative_to(out.resolve().parent)
    console.print(f"instances: {scenes} scenes -> {len(records)} instances ({splits}), "
                  f"{len(skipped)} skipped{f' (reasons in {reasons})' if reasons else ''} -> {out}"
                  + (f"; left out: {'; '.join(left_out)}" if left_out else "")
                  + (f"; its scenes lie outside its folder: read it with --root {root} (score, probe) or "
                     f"data.root: {root} (fit, test)" if elsewhere else ""), markup=False)
    return 0


def left_out_of(root: Path, scenes: int, test_share: float = 0.10, val_share: float = 0.0) -> list[str]:
    """What a manifest of ``root`` leaves out without an error, each with why: a split whose share
    rounds to no scene, files without an ``illu`` polygon, shapes with another label, and LabelMe
    files in subfolders (the release is one flat folder). Reads the JSON files' labels only."""
    from collections import Counter

    from mirage_gsd.scenes.annotations import ILLUSION_LABEL, find_annotations
    from mirage_gsd.scenes.split import split_counts

    notes = []
    _, n_val, n_test = split_counts(scenes, test_share, val_share)
    for name, share, count in (("test", test_share, n_test), ("val", val_share, n_val)):
        if share > 0 and count == 0:
            notes.append(f"the {name} split is empty (--{name}-share {share:g} of {scenes} scenes rounds to 0)")
    not_scenes, other_labels = [], Counter()
    for path in find_annotations(root):
        try:
            shapes = read_labelme(path)["shapes"]
        except ValueError:
            continue  # a broken or refused file is among the skipped ones, with its reason
        labels = [shape.get("label") for shape in shapes if isinstance(shape, dict)]
        if ILLUSION_LABEL not in labels:
            not_scenes.append(path.name)
        other_labels.update(str(label) for label in labels if label != ILLUSION_LABEL)
    if not_scenes:
        shown = ", ".join(not_scenes[:3]) + (", ..." if len(not_scenes) > 3 else "")
        notes.append(f"{len(not_scenes)} file(s) without an '{ILLUSION_LABEL}' polygon, not scenes ({shown})")
    if other_labels:
        shown = ", ".join(f"{label!r} x{count}" for label, count in other_labels.most_common(4))
        notes.append(f"{sum(other_labels.values())} shape(s) with a label other than '{ILLUSION_LABEL}' ({shown}): "
                     f"only '{ILLUSION_LABEL}' marks an illusion")
    nested = Counter(path.relative_to(root).parts[0] for path in Path(root).rglob("*.json")
                     if path.parent != Path(root) and not path.relative_to(root).parts[0].startswith("."))
    if nested:
        shown = ", ".join(f"{folder}/ ({count})" for folder, count in sorted(nested.items())[:3])
        notes.append(f"{sum(nested.values())} .json file(s) in subfolders, not read ({shown}): the scenes must lie "
                     f"directly in --root")
    return notes


def _write_skip_reasons(skipped: list, manifest: Path) -> Path | None:
    """``<manifest>.skipped.txt`` beside the manifest, one "<file>: <problem>" a line (printed too
    with --verbose); a stale one is removed when nothing was skipped. Returns its path, or None."""
    from mirage_gsd.console import verbose

    path = manifest.with_suffix(".skipped.txt")
    if not skipped:
        path.unlink(missing_ok=True)
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{bad}\n" for bad in skipped), encoding="utf-8")
    if verbose():
        for bad in skipped:
            print(f"  skipped {bad}")
    return path
