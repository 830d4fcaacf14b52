"""Thread count for the CPU-bound commands (``score``, ``probe``, the benches), chosen on purpose.

On a small shared machine OpenMP's workers busy-wait for siblings that are descheduled: at torch's
default of one thread per core, scoring ran 5-10x slower per instance under load than with one
thread (issue 12). So the default is one thread, and more threads are asked for explicitly, with
OpenMP told to sleep rather than spin while it waits (``OMP_WAIT_POLICY=PASSIVE``), which only
takes effect when set before torch (and its OpenMP runtime) is first imported.
"""

from __future__ import annotations

import os

DEFAULT_THREADS = 1


def add_threads_argument(parser, default: int = DEFAULT_THREADS) -> None:
    """``--threads N`` on an argparse parser."""
    parser.add_argument(
        "--threads", type=int, default=default,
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
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already fixed once any parallel work ran; the intra-op count is what matters
        pass
    return torch.get_num_threads()
