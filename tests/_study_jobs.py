"""A ``world-study --jobs`` worker stand-in, in a module of its own: a spawned worker imports the
module of the function it is handed, and this one needs only the study module and torch (the
world-study test module imports the report callbacks, and Lightning behind them: seconds of CPU
per worker for nothing the stand-in runs)."""

from __future__ import annotations

import json
import os

import torch

from mirage_gsd.experiments.studies import world_study as study


def fake_job(variant, spec, args, paths):
    """Records where it ran and with how many threads, then caches a result; ``broken`` fails."""
    if variant["name"] == "broken":
        raise RuntimeError("this variant fails")
    folder = args.out / "variants" / variant["name"]
    folder.mkdir(parents=True, exist_ok=True)
    fingerprint = study.variant_fingerprint(variant, spec, spec["max_steps"], study._inputs(args))
    result = {"name": variant["name"], "fingerprint": fingerprint, "pid": os.getpid(),
              "threads": torch.get_num_threads()}
    (folder / "result.json").write_text(json.dumps(result))
    return variant["name"]


def stoppable_job(variant, spec, args, paths):
    """Marks that it started, then runs for up to 90 s; stopped by a signal, it records which one
    (and its pid) before the stop goes on, as a variant's fit saves its final checkpoint."""
    import signal
    import time

    folder = args.out / "variants" / variant["name"]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "started").write_text(str(os.getpid()))
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            time.sleep(0.05)
    except KeyboardInterrupt as stop:
        name = signal.Signals(stop.signum).name if hasattr(stop, "signum") else "KeyboardInterrupt"
        (folder / "stopped").write_text(json.dumps({"signal": name, "pid": os.getpid()}))
        raise
    return variant["name"]
