"""Writing a Mirage World to disk (:func:`generate_world`; the ``world`` command calls it).

Output layout of :func:`generate_world` (keys zero-padded: ``00000``)::

    out/world.json                        seed, size, counts, cue, generator version
    out/scenes/<key>.png, <key>.json      painted scenes; LabelMe with ``illu`` polygons (3D-Mirage format)
    out/twins/<key>.png                   same camera and layout, every painted object real
    out/flat/<key>.png                    same camera and layout, the paintings removed
    out/negatives/<key>.png               real-object scenes without paintings (an image folder only)
    out/depth/scenes/<key>.npy            float32 (H, W) camera-z depth in metres; flat/ shares it
    out/depth/twins/<key>.npy             the same for the twin
    out/depth/negatives/<key>.npy         the same for a negative
    out/masks/{scenes,twins,negatives}/<key>.png   uint8 real structure: 0 flat surface, k object id
    out/masks/paint/<key>.png             uint8 painted pixels: 0 none, j illusion j (1-based)
    out/meta/{scenes,negatives}/<key>.json        camera, sun, objects, illusions, cue, paths

Depth and masks live outside the image folders so that a recursive image search (negatives) or
a LabelMe loader (scenes) sees only images. The flat control's depth equals the scene's: paint
has no relief. Camera pixel ``(row i, col j)`` has its centre at ``(x=j, y=i)``; a crop view of
box ``[x1, y1, x2, y2]`` at ``(h, w)`` samples ``linspace(x1, x2, w)`` by ``linspace(y1, y2, h)``,
the positions the scoring protocol samples ``D_full`` at.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from mirage_gsd.world.paint import PaintCue
from mirage_gsd.world.scenes import (
    DEFAULT_SIZE,
    GENERATOR_VERSION,
    NEGATIVE_STREAM,
    SCENE_STREAM,
    WorldNegative,
    WorldScene,
    make_negative,
    make_scene,
)


def _write_png(path: Path, image: np.ndarray) -> None:
    array = image[..., ::-1] if image.ndim == 3 else image  # OpenCV writes BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(array)):
        raise OSError(f"mirage world: could not write {path}")


def _write_json(path: Path, payload: dict) -> None:
    path.write_text(json.dumps(payload, indent=1, sort_keys=False) + "\n")


def _folders(out: Path) -> None:
    for folder in ("scenes", "twins", "flat", "negatives", "depth/scenes", "depth/twins", "depth/negatives",
                   "masks/scenes", "masks/twins", "masks/negatives", "masks/paint", "meta/scenes", "meta/negatives"):
        (out / folder).mkdir(parents=True, exist_ok=True)


def write_scene(out: Path, scene: WorldScene) -> dict:
    """Write one painted scene (and its twin and flat control) under ``out``; -> its meta."""
    key = scene.key
    paths = {"image": f"scenes/{key}.png", "annotation": f"scenes/{key}.json", "depth": f"depth/scenes/{key}.npy",
             "structure_mask": f"masks/scenes/{key}.png", "paint_mask": f"masks/paint/{key}.png",
             "twin": f"twins/{key}.png", "twin_depth": f"depth/twins/{key}.npy",
             "twin_structure_mask": f"masks/twins/{key}.png", "flat": f"flat/{key}.png",
             "flat_depth": f"depth/scenes/{key}.npy"}
    _write_png(out / paths["image"], scene.painting)
    _write_json(out / paths["annotation"], scene.labelme(f"{key}.png"))
    np.save(out / paths["depth"], scene.depth.astype(np.float32))
    _write_png(out / paths["structure_mask"], scene.structure)
    _write_png(out / paths["paint_mask"], scene.paint_mask)
    _write_png(out / paths["twin"], scene.twin)
    np.save(out / paths["twin_depth"], scene.twin_depth.astype(np.float32))
    _write_png(out / paths["twin_structure_mask"], scene.twin_structure)
    _write_png(out / paths["flat"], scene.flat)
    meta = scene.meta(paths)
    _write_json(out / f"meta/scenes/{key}.json", meta)
    return meta


def write_negative(out: Path, negative: WorldNegative) -> dict:
    key = negative.key
    paths = {"image": f"negatives/{key}.png", "depth": f"depth/negatives/{key}.npy",
             "structure_mask": f"masks/negatives/{key}.png"}
    _write_png(out / paths["image"], negative.image)
    np.save(out / paths["depth"], negative.depth.astype(np.float32))
    _write_png(out / paths["structure_mask"], negative.structure)
    meta = negative.meta(paths)
    _write_json(out / f"meta/negatives/{key}.json", meta)
    return meta


def _make_and_write(job: tuple) -> dict:
    """Worker: one scene or negative -> the few facts the summary counts."""
    out, stream, seed, index, size, cue, nested_share, two_surface_share = job
    if stream == SCENE_STREAM:
        scene = make_scene(seed, index, size, cue, nested_share=nested_share, two_surface_share=two_surface_share)
        write_scene(Path(out), scene)
        return {"stream": stream, "kinds": [ill.kind for ill in scene.illusions],
                "supports": [ill.support.name for ill in scene.illusions], "nested": scene.nested,
                "two_surface": scene.two_surface, "polygons": len(scene.shapes()), "attempts": scene.attempts}
    negative = make_negative(seed, index, size)
    write_negative(Path(out), negative)
    return {"stream": stream, "kinds": [o.kind for o in negative.layout.objects if o.role == "object"],
            "attempts": negative.attempts}


def _count(values) -> dict:
    counts: dict[str, int] = {}
    for value in values:
        counts[value] = counts.get(value, 0) + 1
    return dict(sorted(counts.items()))


def generate_world(out: Path, scenes: int, seed: int, size: tuple[int, int] = DEFAULT_SIZE,
                   negatives: int | None = None, *, cue: PaintCue | None = None, nested_share: float = 0.15,
                   two_surface_share: float = 0.2, workers: int = 1, progress: bool = True,
                   on_rendered: Callable[[int, int], object] | None = None) -> dict:
    """Render a Mirage World under ``out`` (layout in the module docstring); -> summary.

    ``negatives`` defaults to a quarter of ``scenes`` (the 4:1 illusion:negative batches).
    ``workers`` > 1 renders in that many processes; the bytes do not depend on it. ``progress``:
    rich's bar; ``on_rendered(done, total)`` is called after every item (a log's progress lines)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    if scenes < 0 or (negatives is not None and negatives < 0):
        raise ValueError(f"mirage world: counts must be >= 0, got scenes={scenes}, negatives={negatives}")
    height, width = (int(v) for v in size)
    if height < 32 or width < 32:
        raise ValueError(f"mirage world: size {size} is too small (at least 32 x 32)")
    negatives = math.ceil(scenes / 4) if negatives is None else int(negatives)
    cue = cue or PaintCue()
    out = Path(out)
    _folders(out)
    jobs = [(str(out), SCENE_STREAM, seed, i, (height, width), cue, nested_share, two_surface_share)
            for i in range(scenes)]
    jobs += [(str(out), NEGATIVE_STREAM, seed, i, (height, width), cue, nested_share, two_surface_share)
             for i in range(negatives)]
    results: list[dict] = []
    start = time.perf_counter()
    columns = (TextColumn("mirage world"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("render", total=len(jobs))
        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                # one scene a task (as fast as 8 here): on Ctrl-C map cancels the rest, and the pool's exit
                # waits for a scene per worker, not a chunk
                for result in pool.map(_make_and_write, jobs):
                    results.append(result)
                    bar.advance(task)
                    if on_rendered is not None:
                        on_rendered(len(results), len(jobs))
        else:
            for job in jobs:
                results.append(_make_and_write(job))
                bar.advance(task)
                if on_rendered is not None:
                    on_rendered(len(results), len(jobs))
    elapsed = time.perf_counter() - start
    scene_results = [r for r in results if r["stream"] == SCENE_STREAM]
    negative_results = [r for r in results if r["stream"] == NEGATIVE_STREAM]
    world = {
        "generator": "mirage_world", "generator_version": GENERATOR_VERSION, "seed": seed,
        "size": [height, width], "cue": asdict(cue), "nested_share": nested_share,
        "two_surface_share": two_surface_share,
        "counts": {"scenes": scenes, "negatives": negatives,
                   "illusions": sum(len(r["kinds"]) for r in scene_results),
                   "polygons": sum(r["polygons"] for r in scene_results),
                   "nested": sum(r["nested"] for r in scene_results),
                   "two_surface": sum(r["two_surface"] for r in scene_results),
                   "illusion_kinds": _count(k for r in scene_results for k in r["kinds"]),
                   "illusion_supports": _count(s for r in scene_results for s in r["supports"]),
                   "negative_object_kinds": _count(k for r in negative_results for k in r["kinds"])},
        "layout": {"scenes": "scenes/<key>.png|json", "twins": "twins/<key>.png", "flat": "flat/<key>.png",
                   "negatives": "negatives/<key>.png", "depth": "depth/{scenes,twins,negatives}/<key>.npy",
                   "masks": "masks/{scenes,twins,negatives,paint}/<key>.png",
                   "meta": "meta/{scenes,negatives}/<key>.json"},
    }
    _write_json(out / "world.json", world)
    rendered = scenes + negatives
    return {**world, "out": str(out), "elapsed_s": round(elapsed, 3),
            "items_per_s": round(rendered / elapsed, 3) if elapsed > 0 else None,
            "mean_attempts": round(float(np.mean([r["attempts"] for r in results])), 3) if results else None}


