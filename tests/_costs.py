"""What a call costs: :func:`finishes` bounds its time in a thread (a read that blocks for ever
fails the test instead of hanging it), :func:`forked_cost` measures its time and peak memory in
a forked copy of the test process, which shares the imports already made (no fresh interpreter,
no second import of torch); the copy's peak resident memory, read from ``wait4`` when it ends,
is the call's own peak on top of the process it started from."""

from __future__ import annotations

import os
import pickle
import select
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


def finishes(call: Callable[[], Any], seconds: float = 10.0) -> Any:
    """``call()``'s result or the exception it raised, asserting it returned within ``seconds``
    (run in a daemon thread: one stuck for ever is left behind, and the test fails)."""
    outcome: dict = {}

    def run() -> None:
        try:
            outcome["value"] = call()
        except BaseException as err:  # noqa: BLE001 - handed back to the test
            outcome["value"] = err

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(seconds)
    assert not worker.is_alive(), f"still running after {seconds} s"
    return outcome["value"]


@dataclass
class Cost:
    """``value``: what the call returned, or ``error``: ``"<Type>: <message>"`` of what it raised;
    ``peak_bytes``: the anonymous memory it allocated at most, above the process at the fork (library
    code faulted in left out: :func:`_anonymous_peak`); ``seconds`` of wall
    time and ``cpu_seconds`` (user + system: what a loaded machine does not inflate much)."""

    value: Any
    error: str | None
    peak_bytes: int
    seconds: float
    cpu_seconds: float


def _status(*keys: str) -> dict[str, int]:
    """Those ``/proc/self/status`` lines in bytes (``VmHWM``: the resident peak since the last
    ``clear_refs`` reset; ``RssAnon``, ``RssFile``, ``RssShmem``: what is resident now, by kind)."""
    found = {}
    with open("/proc/self/status") as status:
        for line in status:
            key, _, value = line.partition(":")
            if key in keys:
                found[key] = int(value.split()[0]) * 1024
    missing = set(keys) - set(found)
    if missing:
        raise OSError(f"/proc/self/status: no {sorted(missing)} line")
    return found


def _anonymous_peak(start_anonymous: int) -> int:
    """The call's own memory at its peak: the resident peak (``VmHWM``; the rusage maximum a parent
    reads keeps the peak from the fork on) less the file-backed pages resident at the end. A fork
    maps the parent's shared libraries lazily, so the code a call runs is faulted in as it runs
    (18 MiB for a first photo load, more after some tests): file pages only grow, so what is
    resident at the end bounds what was at the peak, and the rest is memory the call allocated."""
    now = _status("VmHWM", "RssFile", "RssShmem")
    return now["VmHWM"] - now["RssFile"] - now["RssShmem"] - start_anonymous


def forked_cost(call: Callable[[], Any], timeout: float = 120.0) -> Cost:
    """Run ``call()`` in a forked child (its result must pickle); a child still running after
    ``timeout`` seconds is killed and fails the test."""
    read_end, write_end = os.pipe()
    start = time.perf_counter()
    pid = os.fork()
    if pid == 0:  # the child: report and leave without running the parent's clean-up
        try:
            os.close(read_end)
            from mirage_gsd.threads import return_freed_memory

            return_freed_memory()  # as a command that is no step loop runs (an earlier test may have run fit)
            with open("/proc/self/clear_refs", "w") as refs:
                refs.write("5")  # the peak starts from here: what the parent kept and the child handed back is no peak
            before = _status("RssAnon")["RssAnon"]  # the child's own start: what it shares with the parent
            try:
                outcome = (call(), None, _anonymous_peak(before))
            except BaseException as err:  # noqa: BLE001 - reported to the parent
                outcome = (None, f"{type(err).__name__}: {err}", _anonymous_peak(before))
            with os.fdopen(write_end, "wb") as pipe:
                pipe.write(pickle.dumps(outcome))
        finally:
            os._exit(0)
    os.close(write_end)
    data = bytearray()
    with os.fdopen(read_end, "rb") as pipe:
        while True:
            left = timeout - (time.perf_counter() - start)
            ready, _, _ = select.select([pipe], [], [], max(left, 0))
            if not ready:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                raise AssertionError(f"still running after {timeout} s")
            chunk = os.read(pipe.fileno(), 1 << 16)
            if not chunk:
                break
            data += chunk
    _, _, usage = os.wait4(pid, 0)
    seconds = time.perf_counter() - start
    value, error, peak = pickle.loads(bytes(data))
    return Cost(value, error, max(peak, 0), seconds, usage.ru_utime + usage.ru_stime)
