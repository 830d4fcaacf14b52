"""The studies' worker pool (mirage_gsd/experiments/studies/jobs.py): phases in order in one pool, a
failure logged while the others go on, and a stop in one phase that starts no later phase. The jobs
live here, and this module imports little: a spawned worker imports the module of what it runs."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from mirage_gsd import interrupts
from mirage_gsd.experiments.studies.jobs import run_in_workers


def record(folder: Path, name: str, needs: str | None = None) -> None:
    """Writes ``name.json``: its pid, and whether ``needs`` (a task of an earlier phase) had finished."""
    seen = None if needs is None else (folder / f"{needs}.json").is_file()
    (folder / f"{name}.json").write_text(json.dumps({"pid": os.getpid(), "saw_earlier": seen}))


def broken(folder: Path) -> None:
    raise RuntimeError("this task fails")


def stop_the_parent(folder: Path) -> None:
    """Sends SIGTERM to the study (as ``kill`` does), then waits up to 60 s for the stop passed on to it."""
    try:
        os.kill(os.getppid(), signal.SIGTERM)  # inside: the stop passed back may come at once
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            time.sleep(0.05)
    except KeyboardInterrupt as stop:
        (folder / "stopped.json").write_text(json.dumps({"signal": signal.Signals(stop.signum).name}))
        raise


@pytest.mark.slow
def test_phases_share_one_pool_in_order_and_a_stop_starts_no_later_phase(tmp_path):
    lines: list[str] = []
    phases = [{"first": (record, (tmp_path, "first")), "broken": (broken, (tmp_path,))},
              {},  # an empty phase is passed over
              {"second": (record, (tmp_path, "second", "first")), "stop": (stop_the_parent, (tmp_path,))},
              {"never": (record, (tmp_path, "never"))}]
    start = time.monotonic()
    with interrupts.handled(), pytest.raises(interrupts.Interrupted) as stop:
        run_in_workers(phases, 1, lines.append)
    assert stop.value.signum == signal.SIGTERM
    assert time.monotonic() - start < 50  # a worker that kept going would wait 60 s
    first, second = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("first", "second"))
    assert second["saw_earlier"] is True  # the second phase started after the first had ended
    assert first["pid"] == second["pid"] != os.getpid()  # one worker process served both phases
    assert json.loads((tmp_path / "stopped.json").read_text())["signal"] == "SIGTERM"  # passed on to the worker
    assert not (tmp_path / "never.json").exists()
    assert any("broken: FAILED (this task fails)" in line for line in lines)  # and the others went on
    assert [line for line in lines if " tasks in " in line] == ["2 tasks in 1 processes x "
                                                                 f"{os.cpu_count() or 1} thread(s)"] * 2
