"""Side-by-side worker processes for the studies (``world-study --jobs``, ``mask-views --jobs``).

Each worker is a spawned process with ``threads`` intra-op threads that sleep when idle (this box is
2 shared cores) and oneDNN off on a CPU build (ATen's kernels, as the demo, so a study's baseline
reproduces the demo's student; :func:`mirage_gsd.threads.aten_convolutions`). Between tasks a worker ignores Ctrl-C
and SIGTERM; inside one the signal stops it as it stops a command (a fit at a step's end, with its
``final.ckpt``), and the parent passes a stop on to its workers, cancels what has not started and
waits for the running tasks' own stops. A task that fails is named and left out; the others go on.
A study's phases (mask-views: the base designs, then those reusing their fits) share one pool, each
handed over once the one before has ended: one worker start per study, not per phase.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable

#: in a worker, set by its parent when the study is stopped: a task already handed over does not start
_stopping = None


def init_worker(threads: int, stopping=None) -> None:
    """A worker's start (module docstring): its threads, its signals, ``stopping`` (an Event) kept."""
    global _stopping
    _stopping = stopping
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(threads)
    if not torch.cuda.is_available():
        torch.backends.mkldnn.enabled = False


def interruptible(job: Callable, *args):
    """``job(*args)`` in a worker, Ctrl-C or SIGTERM stopping it as they stop the command."""
    from mirage_gsd import interrupts

    if _stopping is not None and _stopping.is_set():
        return None
    with interrupts.handled(keep_ignored=False):
        return job(*args)


def stop_workers(signum: int) -> None:
    """Pass a stop on to this process's worker processes (a ``kill`` reaches the parent alone; Ctrl-C in a
    terminal reaches every worker too, and they ignore the second): each stops its task at a safe point."""
    import multiprocessing

    for child in multiprocessing.active_children():
        with contextlib.suppress(ProcessLookupError):
            os.kill(child.pid, signum)


def run_in_workers(phases: list[dict[str, tuple[Callable, tuple]]], jobs: int, log: Callable[[str], None],
                   where: Callable[[str], str] = lambda name: "") -> list[str]:
    """Run each phase's tasks (name -> ``(job, args)``, ``job`` picklable) in ``jobs`` spawned workers, a phase
    only once the one before it has ended, all in one pool (a worker's start is seconds of imports); returns the
    names that failed (each logged, with ``where(name)`` pointing at its log)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    threads = max(1, (os.cpu_count() or 1) // max(1, jobs))
    context = multiprocessing.get_context("spawn")
    stopping = context.Event()
    start = time.perf_counter()
    failed: list[str] = []
    with ProcessPoolExecutor(jobs, mp_context=context, initializer=init_worker, initargs=(threads, stopping)) as pool:
        try:
            for tasks in filter(None, phases):
                failed += _run_phase(pool, tasks, f"{jobs} processes x {threads} thread(s)", start, log, where)
        except KeyboardInterrupt as stop:
            stopping.set()
            stop_workers(getattr(stop, "signum", signal.SIGINT))
            pool.shutdown(cancel_futures=True)  # waits for the running tasks' own stops, starts no other
            raise
    return failed


def _run_phase(pool, tasks: dict[str, tuple[Callable, tuple]], workers: str, start: float,
               log: Callable[[str], None], where: Callable[[str], str]) -> list[str]:
    """``tasks`` handed to ``pool`` and waited for; returns the names that failed."""
    from concurrent.futures import as_completed

    futures = {pool.submit(interruptible, job, *args): name for name, (job, args) in tasks.items()}
    log(f"{len(tasks)} tasks in {workers}")
    failed = []
    for k, future in enumerate(as_completed(futures), 1):
        name = futures[future]
        try:
            future.result()
        except Exception as err:  # the others go on; a rerun resumes this one
            failed.append(name)
            log(f"[{k}/{len(tasks)}] {name}: FAILED ({err}){where(name)}")
            continue
        log(f"[{k}/{len(tasks)}] {name}: done ({time.perf_counter() - start:.0f} s so far)")
    return failed


__all__ = ["init_worker", "interruptible", "run_in_workers", "stop_workers"]
