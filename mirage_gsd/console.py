"""What the console shows: score formatting (CCS and its D terms as x1e-4, as the paper prints
them), the filters that keep known third-party noise off unless ``--verbose`` is given, and the
plain progress lines a log file gets where a terminal has bars (:class:`ProgressLines`).

Every table, progress bar, README figure and plot goes through :func:`format_score` and
:func:`score_label`, so a score reads the same everywhere; JSON files keep full precision.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import time
import warnings
from collections.abc import Callable
from typing import TextIO

#: scores printed in units of 1e-4 (the paper's CCS column); their raw values are ~1e-4..1e-3
SCALED_KEYS = frozenset({"ccs", "D_cluster", "D_avg"})
SCALE = 1e4
SCALE_SUFFIX = "x1e-4"

#: short display names (column headers) of the score keys
LABELS = {
    "dcs": "DCS",
    "ccs": "CCS",
    "d_cluster": "d_cluster",
    "d_avg": "d_avg",
    "D_cluster": "D_cluster",
    "D_avg": "D_avg",
    "bg_r2": "BG R²",
}


def score_label(key: str, multiline: bool = False) -> str:
    """Display name of a score key, with its unit for the x1e-4 ones: ``"CCS x1e-4"``
    (``"CCS\\nx1e-4"`` with ``multiline``: a two-line table header that keeps the column narrow)."""
    name = LABELS.get(key, key)
    if key not in SCALED_KEYS:
        return name
    return f"{name}{chr(10) if multiline else ' '}{SCALE_SUFFIX}"


def scaled(key: str, value: float) -> float:
    """``value`` in the unit :func:`score_label` names (x1e-4 for CCS and the D terms)."""
    return value * SCALE if key in SCALED_KEYS else value


def format_ratio(value: float | None) -> str:
    """A measured / reported ratio as the tables print it (``0.87``), ``"-"`` where there is none."""
    return "-" if value is None or not math.isfinite(value) else f"{value:.2f}"


def format_score(key: str, value: float) -> str:
    """A score as the tables print it: CCS/D terms x1e-4 with 2 decimals (``0.00044815`` ->
    ``"4.48"``), DCS and its d terms with 2, BG R^2 with 3, anything else with 4 significant
    digits; ``"-"`` for NaN/inf."""
    if value is None or not math.isfinite(value):
        return "-"
    if key == "bg_r2":
        return f"{value:.3f}"
    if key in LABELS:
        return f"{scaled(key, value):.2f}"
    return f"{value:.4g}"


def format_change(value: float) -> str:
    """A relative change in percent, signed, one decimal: ``"-47.7%"``; ``"-"`` for NaN/inf."""
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:+.1f}%"


# --- third-party noise ---------------------------------------------------------------------------

#: warnings that say nothing about this run (matched at the start of the message, one by one)
NOISY_WARNINGS = (
    r"No seed found",  # configs set seed_everything; a random seed is still logged by Lightning
    r"Starting from v1\.9\.0, `tensorboardX` has been removed",  # the CSV/TensorBoard choice is ours
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",  # Lightning's _pytree against torch >= 2.9
    r"The dirpath has changed from",  # --ckpt_path from another run's folder: expected when testing
    r"You are using a custom batch sampler `SizeBatchSampler`",  # predict's equal-size batches keep every photo
)
#: Lightning log lines that are tips or environment banners, and transformers' note that an
#: image processor falls back to its PIL twin without torchvision (export saves one): not about the run
NOISY_LOG_LINES = re.compile(
    r"^(💡 Tip:|(GPU|TPU|HPU|IPU) available:|Seed set to |"
    r"You are using a CUDA device .* that has Tensor Cores|`\w+ImageProcessor` requires torchvision \(not installed\)|"
    r"`Trainer\(\w+=1(\.0)?\)` was configured so |"  # Lightning echoing a config value back
    # its notes on a stop, which the CLI's one line says (Ctrl-C or SIGTERM alike, and how to resume)
    r"(\[rank: \d+\] )?Received SIGTERM: |\s*Detected KeyboardInterrupt, attempting graceful shutdown)"
)
# the loggers those lines are logged on (a logger's filter sees its own records, whoever imports
# first), and the package loggers whose handlers also see their children's
_LIGHTNING_LOGGERS = (
    "lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero", "lightning.fabric.utilities.seed",
    "lightning.pytorch.trainer.connectors.checkpoint_connector", "lightning.pytorch", "lightning.fabric",
    "transformers.utils.import_utils",
)


def verbose() -> bool:
    """``python -m mirage_gsd --verbose ...`` (``MIRAGE_VERBOSE=1``): show everything. The same
    yes-words as ``MIRAGE_TRUST_CHECKPOINT`` (``1/true/yes/on``, any case): ``false`` is no."""
    return os.environ.get("MIRAGE_VERBOSE", "").strip().lower() in ("1", "true", "yes", "on")


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not NOISY_LOG_LINES.match(record.getMessage())


_DROP_NOISE = _DropNoise()


def install_noise_filters() -> None:
    """Turn off the known third-party noise (unless :func:`verbose`): the warnings in
    :data:`NOISY_WARNINGS`, Lightning's tips and banners, transformers/diffusers/hub loading bars.
    Filters are narrow (by message), so any other warning still shows."""
    if verbose():
        return
    for message in NOISY_WARNINGS:
        warnings.filterwarnings("ignore", message=message)
    for name in _LIGHTNING_LOGGERS:
        logger = logging.getLogger(name)
        if _DROP_NOISE not in logger.filters:
            logger.addFilter(_DROP_NOISE)
        for handler in logger.handlers:  # records of child loggers reach these handlers directly
            if _DROP_NOISE not in handler.filters:
                handler.addFilter(_DROP_NOISE)
    # the "Loading weights" / "Writing model shards" bars: transformers reads this when imported
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    if "transformers" in sys.modules:  # imported already: tell it directly
        from transformers.utils import logging as transformers_logging

        transformers_logging.disable_progress_bar()


# --- progress in a log file ----------------------------------------------------------------------

#: seconds between two plain progress lines when stdout is not a terminal (0: every update)
PROGRESS_SECONDS_ENV = "MIRAGE_PROGRESS_SECONDS"
DEFAULT_PROGRESS_SECONDS = 30.0


def say(who: str, message: str) -> None:
    """One progress line on stderr, prefixed with who says it (``demo``, ``world-study``, ``mask-views``)."""
    from rich.console import Console

    Console(stderr=True).print(f"[bold cyan]{who}[/bold cyan] {message}", highlight=False)


def progress_seconds() -> float:
    """The interval of :class:`ProgressLines`: ``MIRAGE_PROGRESS_SECONDS`` (default 30 s)."""
    text = os.environ.get(PROGRESS_SECONDS_ENV, "").strip()
    try:
        seconds = float(text) if text else DEFAULT_PROGRESS_SECONDS
    except ValueError:
        raise ValueError(f"{PROGRESS_SECONDS_ENV}={text!r}: expected a number of seconds") from None
    if not math.isfinite(seconds) or seconds < 0:
        raise ValueError(f"{PROGRESS_SECONDS_ENV}={text!r}: expected a number of seconds >= 0")
    return seconds


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 100 else f"{seconds / 60:.1f} min"


class ProgressLines:
    """Plain progress lines for a log file: ``"<what>: 120/600 (20%), 35 s, about 2.3 min left"``,
    at most one every ``seconds`` (default :func:`progress_seconds`).

    A terminal has the rich bars, which redraw in place; a file or pipe (SLURM, CI, ``> log``) gets
    nothing from them until the end, so these lines are written only when ``stream`` (default
    stdout) is not a terminal. Loops call :meth:`update` with what is done; the Lightning loops get
    the same lines from :class:`mirage_gsd.callbacks.progress.LoopProgressLines`.
    """

    def __init__(self, what: str, total: int | None = None, seconds: float | None = None,
                 stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic):
        self.what, self.total = what, total
        self.seconds = progress_seconds() if seconds is None else float(seconds)
        self._stream, self._clock = stream, clock
        self.start = self._last = clock()
        self.done = 0

    @property
    def stream(self) -> TextIO:
        return self._stream or sys.stdout

    def active(self) -> bool:
        isatty = getattr(self.stream, "isatty", None)
        return not (isatty and isatty())

    def restart(self, what: str | None = None, total: int | None = None) -> None:
        """A new stage on the same clock rules: the next line comes ``seconds`` from now."""
        self.what = what or self.what
        self.total, self.done = total, 0
        self.start = self._last = self._clock()

    def update(self, done: int, total: int | None = None, extra: str = "", force: bool = False) -> bool:
        """``done`` of ``total`` (default the one given before); writes a line if one is due (or
        ``force``) and stdout is not a terminal. Returns whether a line was written."""
        self.done = done
        if total is not None:
            self.total = total
        now = self._clock()
        if not force and now - self._last < self.seconds:
            return False
        if not self.active():
            return False
        self._last = now
        elapsed = now - self.start
        parts = [f"{done}/{self.total} ({100 * done / self.total:.0f}%)" if self.total else f"{done}", _duration(elapsed)]
        if self.total and 0 < done < self.total:
            parts.append(f"about {_duration(elapsed * (self.total - done) / done)} left")
        if extra:
            parts.append(extra)
        print(f"{self.what}: {', '.join(parts)}", file=self.stream, flush=True)
        return True

    def advance(self, count: int = 1, extra: str = "") -> bool:
        return self.update(self.done + count, extra=extra)


def progress_bars(*columns, prefix: str, **kwargs):
    """A ``rich.progress.Progress`` whose tasks also write :class:`ProgressLines` (``"<prefix>
    <task description>: ..."``) when stdout is not a terminal: the same bars, readable in a log."""
    from rich.progress import Progress

    class LoggedProgress(Progress):
        def __init__(self):
            super().__init__(*columns, **kwargs)
            self.lines: dict = {}

        def add_task(self, description: str, *args, **task_kwargs):
            task = super().add_task(description, *args, **task_kwargs)
            self.lines[task] = ProgressLines(f"{prefix} {description}", task_kwargs.get("total"))
            self.lines[task].done = int(task_kwargs.get("completed", 0))
            return task

        def advance(self, task_id, advance: float = 1) -> None:
            super().advance(task_id, advance)
            self.lines[task_id].advance(int(advance))

    return LoggedProgress()


def stage_progress(bars):
    """``progress(what, done, total)`` for work in stages on ``bars`` (:func:`progress_bars`): one bar
    per ``what``, created when the stage first reports, advanced to ``done``."""
    tasks: dict[str, list] = {}  # what -> [task id, done so far]

    def progress(what: str, done: int, total: int | None) -> None:
        if what not in tasks:
            tasks[what] = [bars.add_task(what, total=total), 0]
        task, before = tasks[what]
        if done > before:
            bars.advance(task, done - before)
            tasks[what][1] = done

    return progress


# --- the progress bar ----------------------------------------------------------------------------


def progress_metrics(metrics: dict) -> dict[str, str]:
    """Lightning's progress-bar metrics as short, formatted items: ``val/student/ccs`` ->
    ``{"CCS x1e-4": "4.48"}``, ``train/loss`` -> ``{"loss": "0.512"}``; ``v_num`` dropped (the
    run folder says it), so the bar stays on one line at 80 columns."""
    shown: dict[str, str] = {}
    for name, value in metrics.items():
        if name == "v_num":
            continue
        key = str(name).rsplit("/", 1)[-1]
        try:
            number = float(value)
        except (TypeError, ValueError):
            shown[key] = str(value)
            continue
        shown[score_label(key) if key in LABELS else key] = format_score(key, number) if key in LABELS else f"{number:.3f}"
    return shown


def relative_change(student: float, teacher: float) -> float:
    """Percent change of the student against the teacher (negative = lower)."""
    if not math.isfinite(student) or not math.isfinite(teacher) or teacher == 0:
        return float("nan")
    return 100.0 * (student - teacher) / abs(teacher)
