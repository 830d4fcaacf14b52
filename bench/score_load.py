"""``score`` per-instance cost on a loaded machine, by thread setting (target: within 2x of OMP_NUM_THREADS=1).

Makes ``--instances`` instances from the shared fixture's scenes (its 24 crops repeated) with random
smooth predictions at ``--size``, starts ``--load`` busy Python loops, then runs
``python -m mirage_gsd score`` as a user would: with its default ``--threads``, with
``OMP_NUM_THREADS=1`` in the environment, and with ``--threads N`` for each ``--compare`` count.
Per-instance cost = (wall of the run - wall of the same command on an empty split) / instances,
so interpreter start-up is not counted; the median of ``--runs`` runs.
Run: .venv/bin/python bench/score_load.py [--instances 96] [--load 2] [--compare 2] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(os.environ.get("MIRAGE_FIXTURES", REPO.parent / "shared" / "fixtures")) / "mirage_small"


def _busy() -> None:
    while True:
        pass


def make_benchmark(folder: Path, instances: int, size: tuple[int, int]) -> Path:
    """A manifest of ``instances`` test instances over the fixture's scenes, with predictions."""
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    images = folder / "images"
    if not images.exists():
        shutil.copytree(FIXTURE / "images", images)
    base = [json.loads(line) for line in (FIXTURE / "instances.jsonl").read_text().splitlines() if line.strip()]
    rng = np.random.default_rng(0)
    ys, xs = np.mgrid[0 : size[0], 0 : size[1]] / max(size)
    predictions = folder / "predictions"
    (predictions / "full").mkdir(parents=True, exist_ok=True)
    (predictions / "crop").mkdir(parents=True, exist_ok=True)

    def smooth() -> np.ndarray:
        a, b, c, d = rng.uniform(0.5, 2.0, 4)
        return (a + b * xs + c * ys + 0.2 * np.sin(6 * d * xs) * np.cos(5 * ys)).astype(np.float32)

    records = []
    for i in range(instances):
        record = dict(base[i % len(base)])
        record["id"] = f"{record['id']}_r{i // len(base)}"
        record["split"] = "test"
        record["image"] = f"images/{Path(record['image']).name}"
        record["annotation"] = f"images/{Path(record['annotation']).name}"
        records.append(record)
        np.save(predictions / "crop" / f"{record['id']}.npy", smooth())
        if not (predictions / "full" / f"{record['scene']}.npy").exists():
            np.save(predictions / "full" / f"{record['scene']}.npy", smooth())
    manifest = folder / "instances.jsonl"
    manifest.write_text("".join(json.dumps(r) + "\n" for r in records))
    return manifest


def _score_seconds(manifest: Path, predictions: Path, split: str, extra: list[str], env: dict) -> float:
    command = [sys.executable, "-m", "mirage_gsd", "score", "--manifest", str(manifest), "--predictions",
               str(predictions), "--split", split, *extra]
    started = time.perf_counter()
    subprocess.run(command, env=env, cwd=REPO, capture_output=True)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", type=int, default=96)
    parser.add_argument("--size", type=int, nargs=2, default=[518, 686], metavar=("H", "W"), help="prediction size")
    parser.add_argument("--load", type=int, default=2, help="busy Python loops running meanwhile (default 2)")
    parser.add_argument("--compare", type=int, nargs="*", default=[2], help="also run with --threads N for these N")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--work", type=Path, default=Path("/tmp/score_load"))
    args = parser.parse_args()
    manifest = make_benchmark(args.work, args.instances, tuple(args.size))
    predictions = args.work / "predictions"
    clean = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY")}
    settings = {"default --threads": ([], clean), "OMP_NUM_THREADS=1": ([], dict(clean, OMP_NUM_THREADS="1"))}
    for n in args.compare:
        settings[f"--threads {n}"] = (["--threads", str(n)], clean)
    loads = [multiprocessing.Process(target=_busy, daemon=True) for _ in range(args.load)]
    for process in loads:
        process.start()
    try:
        cost: dict[str, list[float]] = {name: [] for name in settings}
        for _ in range(args.runs):
            for name, (extra, env) in settings.items():
                full = _score_seconds(manifest, predictions, "test", extra, env)
                empty = _score_seconds(manifest, predictions, "val", extra, env)  # no val instances: start-up only
                cost[name].append((full - empty) / args.instances)
    finally:
        for process in loads:
            process.terminate()
    print(f"{args.instances} instances, predictions {args.size[0]}x{args.size[1]}, {args.load} busy loops, "
          f"{os.cpu_count()} CPUs, median of {args.runs}")
    reference = statistics.median(cost["OMP_NUM_THREADS=1"])
    for name, values in cost.items():
        print(f"{name:<20} {1000 * statistics.median(values):7.1f} ms per instance  ({statistics.median(values) / reference:.2f}x)")


if __name__ == "__main__":
    main()
