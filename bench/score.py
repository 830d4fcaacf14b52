"""Per-instance scoring time at 518x686 predictions (ROI about 40% of the crop).

Prints the median time of one instance (ROI rasterization, full->crop resampling, DCS/CCS
statistics; prediction loading excluded) and the projected and measured time for 1,872 instances.
Run: .venv/bin/python bench/score.py [--instances 1872] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from mirage_gsd.benchmark.scoring import instance_views
from mirage_gsd.metrics.mirage import DCSCCS
from mirage_gsd.scenes.annotations import Scene, Surface
from mirage_gsd.threads import add_threads_argument, set_threads

H, W = 518, 686


def make_scene(rng: np.random.Generator) -> Scene:
    # An ellipse of about 40% of the crop area, with a small real object cut out of it.
    cx, cy = 640 + rng.uniform(-20, 20), 480 + rng.uniform(-20, 20)
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    outer = np.stack([cx + 380 * np.cos(t), cy + 300 * np.sin(t)], 1)
    hole = np.stack([cx + 40 * np.cos(t), cy + 40 * np.sin(t)], 1)
    return Scene("bench", None, None, 1280, 960, (Surface(outer, (hole,)),))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", type=int, default=1872)
    add_threads_argument(parser)
    args = parser.parse_args()
    args.threads = set_threads(args.threads)
    rng = np.random.default_rng(0)
    scene = make_scene(rng)
    crop_box = [640 - 480, 480 - 362, 640 + 480, 480 + 362]
    full = rng.normal(size=(H, W)).cumsum(0)
    crop = rng.normal(size=(H, W)).cumsum(1)
    views = instance_views(scene, crop_box, full, crop)
    print(f"prediction size {H}x{W}, ROI share of crop {float(views[2].float().mean()):.2f}, threads {args.threads}")

    metric = DCSCCS()
    times = []
    for _ in range(30):
        start = time.perf_counter()
        metric.update(*instance_views(scene, crop_box, full, crop))
        times.append(time.perf_counter() - start)
    per_instance = statistics.median(times)
    print(f"per instance: {per_instance * 1e3:.1f} ms (median of 30; target < 30 ms)")

    metric.reset()
    start = time.perf_counter()
    for _ in range(args.instances):
        metric.update(*instance_views(scene, crop_box, full, crop))
    result = metric.compute()
    total = time.perf_counter() - start
    print(f"{args.instances} instances: {total:.1f} s measured (target < 60 s); DCS {float(result['dcs']):.2f}")


if __name__ == "__main__":
    main()
