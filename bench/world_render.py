"""What a Mirage World scene's twin and flat control cost: rendered together or as two renders.

Builds the first ``--scenes`` painted layouts of world seed 0 (at the demo's 192x256), then times,
scene after scene and interleaved so load drift hits both alike, ``render_without`` (the flat
control casts, reads materials and tests shadows only inside the painted objects' screen bounds)
against two full ``render`` calls, and checks the results are equal. Prints the summed seconds, the
ratio, and the share of rays the flat control had to recast. Rendering is numpy on one core.
Run: .venv/bin/python bench/world_render.py [--scenes 40]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np


def main() -> None:
    from mirage_gsd.experiments.pipelines.demo import WORLD_SIZE
    from mirage_gsd.world import make_scene
    from mirage_gsd.world.primitives import screen_candidates
    from mirage_gsd.world.rendering import render, render_without

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40)
    args = parser.parse_args()
    together = apart = 0.0
    recast = []
    for index in range(args.scenes):
        scene = make_scene(0, index, WORLD_SIZE)
        layout = scene.layout
        painted = {ill.uid for ill in scene.illusions}
        track = painted | {ill.nested_uid for ill in scene.illusions if ill.nested_uid is not None}
        prims, kept = layout.prims(), layout.prims(exclude=painted)
        start = time.perf_counter()
        pair = render_without(prims, kept, painted, layout.camera, layout.lighting, track)
        together += time.perf_counter() - start
        start = time.perf_counter()
        two = (render(prims, layout.camera, layout.lighting, track),
               render(kept, layout.camera, layout.lighting, track - painted))
        apart += time.perf_counter() - start
        if not all(np.array_equal(a.color, b.color) and np.array_equal(a.depth, b.depth) for a, b in zip(pair, two, strict=True)):
            raise SystemExit(f"scene {index}: the paired render differs from two renders")
        bounds = [c for p, c in zip(prims, screen_candidates(prims, layout.camera), strict=True) if p.uid in painted]
        recast.append(len(np.unique(np.concatenate(bounds))) / (WORLD_SIZE[0] * WORLD_SIZE[1]))
    print(f"twin + flat control of {args.scenes} scenes at {WORLD_SIZE[0]}x{WORLD_SIZE[1]}, numpy on 1 core")
    print(f"two renders      {apart:7.2f} s")
    print(f"render_without   {together:7.2f} s  ({together / apart:.2f}x; the flat control recast "
          f"{np.mean(recast):.0%} of its rays on average)")


if __name__ == "__main__":
    main()
