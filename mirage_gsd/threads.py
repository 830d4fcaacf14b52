"""Thread count for the CPU-bound commands (``score``, ``probe``, the benches), chosen on purpose.

On a small shared machine OpenMP's workers busy-wait for siblings that are descheduled: at torch's
default of one thread per core, scoring ran 5-10x slower per instance under load than with one
thread (`bench/score_load.py` measures it). So the default is one thread, and more threads are asked for explicitly, with
OpenMP told to sleep rather than spin while it waits (``OMP_WAIT_POLICY=PASSIVE``), which only
takes effect when set before torch (and its OpenMP runtime) is first imported.

The device a command asks for is checked here too (:func:`check_device`): a CUDA device on a torch
without one is one line naming the flag and what this torch has, not a 50-line assertion; and freed
memory is kept for reuse rather than returned to the system at every step (:func:`keep_freed_memory`).
"""

from __future__ import annotations

import contextlib
import functools
import os

DEFAULT_THREADS = 1


def _thread_count(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number of at least 1, got {text!r}")
    return value


def add_threads_argument(parser, default: int = DEFAULT_THREADS) -> None:
    """``--threads N`` (N >= 1) on an argparse parser; call :func:`set_threads` before importing torch."""
    parser.add_argument(
        "--threads", type=_thread_count, default=default,
        help=f"CPU threads for torch (default {default}: spinning OpenMP workers slow a shared machine down)",
    )


def set_threads(threads: int) -> int:
    """Use ``threads`` intra-op threads (and one inter-op thread where torch still allows it); returns the count.

    Raises ``ValueError`` for a count below 1.
    """
    if threads < 1:
        raise ValueError(f"--threads must be at least 1, got {threads}")
    # read by OpenMP when torch loads it: effective only where torch is not imported yet
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(threads)
    # already fixed once any parallel work ran; the intra-op count is what matters
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
    return torch.get_num_threads()


#: glibc's mallopt parameters, and the largest mmap threshold it takes on a 64-bit system (32 MiB)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MMAP_THRESHOLD_MAX = 32 << 20


def keep_freed_memory() -> bool:
    """Keep freed blocks in the process for the next step instead of handing them back to the system.

    glibc serves a block over its mmap threshold (128 KiB to start) with a fresh mapping and unmaps it
    when freed, and trims the heap's top once 128 KiB are free: a training step's activations (a few
    MB each) are then mapped, page-faulted in page by page and unmapped again every step. Measured on
    30 steps of the mirage mask's fit (``fit --config configs/mask_world.yaml --trainer.max_steps 30``,
    one thread, the 2-core CPU machine under load, ``/usr/bin/time -v``): 3.77 M minor page faults and
    9.5 s of system time by default, 0.28 M and 1.7 s with blocks up to 32 MiB kept on the heap and the
    heap never trimmed (user time 97 -> 93 s). Returns whether the settings took (glibc only)."""
    return _mallopt(((_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX), (_M_TRIM_THRESHOLD, 1 << 30), (_M_TOP_PAD, 64 << 20)))


def return_freed_memory() -> bool:
    """glibc's starting rules again (blocks over 128 KiB mapped and unmapped, the heap trimmed past
    128 KiB free) and what is kept now handed back (``malloc_trim``): for work whose peak memory
    matters more than its page faults (a huge photo's predict), and for measuring that peak as a
    command run without :func:`keep_freed_memory` has it (kept pages would be reused unseen)."""
    done = _mallopt(((_M_MMAP_THRESHOLD, 128 << 10), (_M_TRIM_THRESHOLD, 128 << 10), (_M_TOP_PAD, 128 << 10)))
    trim = getattr(_libc(), "malloc_trim", None)
    if done and trim is not None:
        trim(0)
    return done


def _libc():
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name) if name else None
    except OSError:
        return None


def _mallopt(settings) -> bool:
    mallopt = getattr(_libc(), "mallopt", None)
    if mallopt is None:  # not glibc (macOS, musl): their allocators keep their own rules
        return False
    return all(mallopt(option, value) == 1 for option, value in settings)


def aten_convolutions(function):
    """Run ``function`` with oneDNN off on a CPU-only machine and restore the switch afterwards.

    The world's published figures (the demo's table, the world study, the shipped mask's record)
    were computed with ATen's convolution kernels, and oneDNN's round differently, so the world runs
    keep ATen's to reproduce them digit for digit. It is not the faster choice everywhere: on this
    project's 2-core machine oneDNN ran the quickstart's fit steps about 1.5x faster
    (docs/measured.md). A process-wide switch leaked into whatever ran next in the same process
    (tests compared numbers across processes that did and did not flip it), hence the restore."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        import torch

        if torch.cuda.is_available():
            return function(*args, **kwargs)
        # the one switch by hand: torch.backends.mkldnn.flags() also resets TF32 and warns about it on CPU builds
        saved, torch.backends.mkldnn.enabled = torch.backends.mkldnn.enabled, False
        try:
            return function(*args, **kwargs)
        finally:
            torch.backends.mkldnn.enabled = saved

    return wrapper


def available_devices() -> list[str]:
    """The torch device types this process can use: ``cpu``, then ``cuda`` / ``mps`` where present."""
    import torch

    found = ["cpu"]
    if torch.cuda.is_available():
        found.append(f"cuda ({torch.cuda.device_count()} device(s))")
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        found.append("mps")
    return found


def check_device(device: str, option: str) -> str:
    """``device`` (a torch device, or Lightning's accelerator ``gpu``) when this torch can use it;
    otherwise ``ValueError`` naming ``option``, why (a CPU-only build, no visible device) and what is
    available. ``auto``, ``cpu`` and accelerators this does not know pass as they are."""
    import torch

    kind, _, index = str(device).partition(":")
    available = available_devices()
    mps = getattr(torch.backends, "mps", None)
    has_mps = mps is not None and mps.is_available()
    if kind == "gpu" and (torch.cuda.is_available() or has_mps):
        return device
    if kind in ("cuda", "gpu"):
        if not torch.cuda.is_available():
            why = (f"this torch ({torch.__version__}) is built without CUDA" if torch.version.cuda is None
                   else f"this torch (CUDA {torch.version.cuda}) sees no CUDA device")
            raise ValueError(f"{option}={device}: {why}; available: {', '.join(available)}")
        if index and (not index.isdigit() or int(index) >= torch.cuda.device_count()):
            raise ValueError(f"{option}={device}: no such CUDA device; available: {', '.join(available)}")
    if kind == "mps" and not has_mps:
        raise ValueError(f"{option}={device}: this torch has no MPS device; available: {', '.join(available)}")
    return device
