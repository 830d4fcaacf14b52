"""Start-up cost of the scoring code against ``import torch`` (target: at most 1.5x).

Each import runs in a fresh interpreter, alternating ``import torch`` and each module, ``--runs``
times; prints the median wall time of each, the ratio to torch, and the slowest packages that
``python -X importtime`` sees under each module beyond torch (so a new heavy import shows its name).
Run: .venv/bin/python bench/import_time.py [--runs 5] [--modules mirage_gsd.benchmark.scoring mirage_gsd.cli]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time


def _wall(module: str) -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", f"import {module}"], check=True, env=_env())
    return time.perf_counter() - started


def _env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))


def heaviest_beyond_torch(module: str, top: int = 5) -> list[tuple[str, float]]:
    """Top-level packages other than torch (and the module's own) that ``module`` imports, by the
    cumulative seconds of their outermost import (``python -X importtime``)."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-c", f"import {module}"], capture_output=True,
                          text=True, check=True, env=_env())
    own = module.split(".")[0]
    totals: dict[str, float] = {}
    for line in done.stderr.splitlines():
        fields = line.removeprefix("import time:").split("|")
        if not line.startswith("import time:") or len(fields) != 3 or not fields[1].strip().isdigit():
            continue
        package = fields[2].strip().split(".")[0]
        if package not in ("torch", own):
            totals[package] = max(totals.get(package, 0.0), int(fields[1]) / 1e6)  # the outermost is the largest
    return sorted(totals.items(), key=lambda item: -item[1])[:top]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--modules", nargs="+", default=["mirage_gsd.benchmark.scoring"])
    args = parser.parse_args()
    print(f"threads: OMP_NUM_THREADS={_env()['OMP_NUM_THREADS']} (imports only); {args.runs} runs each, fresh interpreters")
    times: dict[str, list[float]] = {name: [] for name in ["torch", *args.modules]}
    for _ in range(args.runs):
        for name in times:
            times[name].append(_wall(name))
    torch_median = statistics.median(times["torch"])
    print(f"{'import':<24} {'median s':>9} {'vs torch':>9}")
    for name, values in times.items():
        print(f"{name:<24} {statistics.median(values):9.2f} {statistics.median(values) / torch_median:8.2f}x")
    for name in args.modules:
        heavy = ", ".join(f"{package} {seconds:.2f}s" for package, seconds in heaviest_beyond_torch(name))
        print(f"{name}: heaviest imports beyond torch: {heavy or 'none'}")


if __name__ == "__main__":
    main()
