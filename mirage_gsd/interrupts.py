"""Ctrl-C and SIGTERM as one exception, so that an interrupted command is never taken for a finished one.

:func:`handled` (the CLI's ``main`` runs every command inside it) turns SIGINT and SIGTERM into
:class:`Interrupted`, a ``KeyboardInterrupt``: no ``except Exception`` swallows it, and Lightning's
interrupt path runs the ``on_exception`` callbacks (the final checkpoint) on its way out. ``main``
then exits with :attr:`Interrupted.exit_code`, 128 + the signal's number as shells report it
(130 for Ctrl-C, 143 for SIGTERM), and one line.

A signal that arrives inside :func:`held` (a training step, a checkpoint being written) waits for
its end, so what is saved on the way out is whole and at a step boundary. Signals after the first
are ignored: the stop under way (the final checkpoint, the workers' own stops) runs to its end.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

#: the signals that stop a command: Ctrl-C, and what SLURM, Kubernetes, ``timeout`` and CI send
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The command was stopped by ``signum``; ``checkpoint`` and ``step``: what an interrupted fit
    saved on its way out (set by the callback that wrote it), ``None`` when it saved nothing."""

    def __init__(self, signum: int):
        super().__init__(int(signum))
        self.signum = int(signum)
        self.checkpoint: str | None = None
        self.step: int | None = None

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def __str__(self) -> str:
        return f"interrupted by {self.signal_name}"


class _Stop:
    """One process's record: the first signal, whether it was raised yet, and how deep the holds go."""

    def __init__(self):
        self.pid = os.getpid()
        self.received: Interrupted | None = None
        self.raised = False
        self.holds = 0


_stop = _Stop()


def _on_signal(signum: int, frame) -> None:
    if os.getpid() != _stop.pid:  # a forked worker: its parent stops it (SIGTERM still ends it at once)
        if signum == signal.SIGTERM:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        return
    if _stop.received is not None:  # a stop is under way: let it finish
        return
    _stop.received = Interrupted(signum)
    if _stop.holds == 0:
        _raise()


def _raise() -> None:
    _stop.raised = True
    raise _stop.received


@contextlib.contextmanager
def handled(keep_ignored: bool = True) -> Iterator[None]:
    """Route SIGINT and SIGTERM to :class:`Interrupted` for the duration of one command; the handlers
    and the record from before come back after it (``main`` called in-process, as the tests do,
    leaves the caller's as they were). With ``keep_ignored``, a SIGINT the process was started with
    ignored (a background job of a script) stays ignored, as Python itself leaves it."""
    global _stop
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous, before = {signum: signal.getsignal(signum) for signum in SIGNALS}, _stop
    _stop = _Stop()
    for signum in SIGNALS:
        if not (keep_ignored and signum == signal.SIGINT and previous[signum] == signal.SIG_IGN):
            signal.signal(signum, _on_signal)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
        _stop = before


def received() -> Interrupted | None:
    """The interrupt this process got (raised or still held), ``None`` if none."""
    return _stop.received


def receive(signum: int) -> Interrupted:
    """Record ``signum`` as if it had arrived here (a DDP rank stopping because another rank got it);
    the first signal stays the one recorded. Returns the record."""
    if _stop.received is None:
        _stop.received = Interrupted(signum)
    return _stop.received


def saved(checkpoint: str, step: int) -> None:
    """Record what the interrupted work saved on its way out (the fit's final checkpoint and its
    step), for the line that says how to resume; nothing when no interrupt was received."""
    if _stop.received is not None:
        _stop.received.checkpoint, _stop.received.step = str(checkpoint), int(step)


def hold() -> None:
    """From here a signal waits for the matching :func:`release` (holds nest)."""
    _stop.holds += 1


def release() -> None:
    """End one :func:`hold`; at the outermost, raise the interrupt that arrived meanwhile."""
    _stop.holds = max(0, _stop.holds - 1)
    if _stop.holds == 0:
        raise_pending()


def drop_hold() -> None:
    """End one :func:`hold` without raising (the held work failed: its own error goes on)."""
    _stop.holds = max(0, _stop.holds - 1)


def raise_pending() -> None:
    """Raise the interrupt that arrived while held, if it was not raised yet."""
    if _stop.received is not None and not _stop.raised:
        _raise()


@contextlib.contextmanager
def held() -> Iterator[None]:
    """:func:`hold` around a block (a file being written): a signal inside it is raised at its end."""
    hold()
    try:
        yield
    except BaseException:
        drop_hold()
        raise
    release()
