"""The console: scores as x1e-4 where the paper prints them so, tables that fit 80 columns, a one-line
progress bar, and third-party noise off unless --verbose (in-process filters and a real CLI run)."""

from __future__ import annotations

import io
import logging
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from rich.console import Console

from mirage_gsd import console
from mirage_gsd.gsd.tables import TABLE_KEYS, teacher_student_table

from _logs import LogMessages

REPO = Path(__file__).resolve().parents[1]
# what must never reach a default run's console (the noise docs/usage.md's console section lists)
NOISE = ("No seed found", "Tip:", "tensorboardX", "LeafSpec", "dirpath has changed", "weights_only",
         "Loading weights", "GPU available", "Test metric", "DataLoader 0")


def test_small_scores_are_shown_x1e4_and_the_rest_as_the_tables_print_them():
    assert console.format_score("ccs", 0.00044815) == "4.48"
    assert console.format_score("D_cluster", 0.000858) == "8.58"
    assert console.format_score("dcs", 11.4401) == "11.44"
    assert console.format_score("bg_r2", 0.97312) == "0.973"
    assert console.format_score("roi_absrel", 0.05703) == "0.05703"
    assert console.format_score("ccs", math.nan) == "-"
    assert console.score_label("ccs") == "CCS x1e-4"
    assert console.score_label("dcs") == "DCS"
    assert console.score_label("D_avg", multiline=True) == "D_avg\nx1e-4"
    assert console.format_change(-47.66) == "-47.7%"
    assert console.format_change(math.inf) == "-"


def test_progress_bar_items_are_short_and_scaled():
    shown = console.progress_metrics({"v_num": 3, "train/loss": 1.60812, "val/student/dcs": 94.512,
                                      "val/student/ccs": 0.00072017})
    assert shown == {"loss": "1.608", "DCS": "94.51", "CCS x1e-4": "7.20"}


def test_teacher_student_table_fits_80_columns():
    row = {"d_cluster": 8.12, "d_avg": 3.31, "dcs": 11.44, "D_cluster": 0.00051, "D_avg": 0.00035,
           "ccs": 0.000858, "bg_r2": 0.973}
    table = {"teacher": row, "student": {k: v / 2 for k, v in row.items()}}
    view = teacher_student_table("3D-Mirage test (196 instances)", table, TABLE_KEYS, ["-50.0%"] * len(TABLE_KEYS),
                                 caption="144x192 predictions; full precision: runs/x/mirage_test.json")
    screen = Console(width=80, record=True, file=io.StringIO())
    screen.print(view)
    lines = screen.export_text().splitlines()
    assert max(len(line) for line in lines) <= 80
    text = "\n".join(lines)
    assert "…" not in text
    assert "x1e-4" in text
    assert "8.58" in text
    assert "4.29" in text


@pytest.fixture
def quiet(monkeypatch):
    """Install the filters in a sandbox: warning filters and logging filters are restored after."""
    monkeypatch.delenv("MIRAGE_VERBOSE", raising=False)
    loggers = [logging.getLogger(name) for name in console._LIGHTNING_LOGGERS]
    with warnings.catch_warnings():
        yield
        for logger in loggers:
            logger.removeFilter(console._DROP_NOISE)
            for handler in logger.handlers:
                handler.removeFilter(console._DROP_NOISE)


def test_known_noise_is_filtered_by_message_and_the_rest_still_shows(quiet):
    # a handler on Lightning's package logger, as Lightning installs one: child records reach it directly
    collect = LogMessages()
    package = logging.getLogger("lightning.pytorch")
    package.addHandler(collect)
    level, package.level = package.level, logging.INFO
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("default")
            console.install_noise_filters()  # after simplefilter, as a run has it: filters are prepended
            # stand-ins for the libraries' warnings, raised (and attributed) here
            warnings.warn("No seed found, seed set to 42", stacklevel=1)
            warnings.warn("The dirpath has changed from 'a' to 'b', therefore ...", stacklevel=1)
            warnings.warn("something the user must see", stacklevel=1)
        rank_zero = logging.getLogger("lightning.pytorch.utilities.rank_zero")
        for message in ("💡 Tip: For seamless cloud logging ...", "GPU available: False, used: False",
                        "`Trainer(val_check_interval=1.0)` was configured so validation will run at the end of the training epoch..",
                        "saved runs/checkpoints/final.ckpt"):
            rank_zero.info(message)
    finally:
        package.removeHandler(collect)
        package.level = level
    assert [str(w.message) for w in caught] == ["something the user must see"]
    assert collect.said == ["saved runs/checkpoints/final.ckpt"]


def test_verbose_keeps_everything(monkeypatch):
    monkeypatch.setenv("MIRAGE_VERBOSE", "1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        console.install_noise_filters()
        warnings.warn("No seed found, seed set to 42", stacklevel=1)
    assert len(caught) == 1


# One fresh interpreter runs the piped commands one after another, each through the CLI's ``main`` as
# ``python -m mirage_gsd`` does, a marker line between them: the import-time noise is that of a fresh
# process (world and fit import the libraries first), and torch and Lightning load once, not thrice.
PIPED_PROCESS = """
import json, sys
from mirage_gsd.cli import main
for name, args in json.loads(sys.argv[1]):
    print(f"@@@ {name}", flush=True)
    code = 0
    try:
        main(args)
    except SystemExit as done:
        code = done.code
    sys.stdout.flush()
    sys.stderr.flush()
    print(f"@@@ exit {code}", flush=True)
"""


@pytest.fixture(scope="module")
def piped_runs(tmp_path_factory) -> dict:
    """The CLI run as a job writing to a log (stdout a pipe, stderr into it, 80 columns, a progress
    line at every step): ``world``, then ``fit`` of the tiny run with Lightning's default logger on,
    then ``test`` of its ``last.ckpt``, in one fresh process. Each output as its lines, and the run folder."""
    import json

    from _tiny_runs import make_run_folder

    root = tmp_path_factory.mktemp("piped")
    env = {**os.environ, "COLUMNS": "80", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           console.PROGRESS_SECONDS_ENV: "0",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    env.pop("MIRAGE_VERBOSE", None)
    config = make_run_folder(root)
    runs = root / "runs"
    commands = [("world", ["world", "--out", str(root / "world"), "--scenes", "3", "--size", "72", "96"]),
                ("fit", ["fit", "--config", str(config), f"--trainer.default_root_dir={runs}", "--trainer.logger=true",
                         "--val_images.count=0"]),
                ("test", ["test", "--config", str(config), "--ckpt_path", str(runs / "checkpoints" / "last.ckpt")])]
    done = subprocess.run([sys.executable, "-c", PIPED_PROCESS, json.dumps(commands)], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, env=env, cwd=str(REPO), timeout=600)
    assert done.returncode == 0, done.stdout[-2000:]
    outputs = {}
    for part in done.stdout.split("@@@ ")[1:]:
        head, _, text = part.partition("\n")
        if head.startswith("exit "):
            assert head == "exit 0", done.stdout[-2000:]
        else:
            outputs[head] = text.splitlines()
    assert list(outputs) == [name for name, _ in commands], done.stdout[-2000:]
    return {**outputs, "runs": runs}


@pytest.mark.slow
def test_a_cli_run_prints_no_third_party_noise_and_an_80_column_table(piped_runs):
    for command in ("world", "fit", "test"):
        text = "\n".join(piped_runs[command])
        assert not [noise for noise in NOISE if noise in text], text[-3000:]
    # one checkpoints folder for the run: best, last and final side by side, under a logger too
    runs = piped_runs["runs"]
    final, best, last = sorted(p.name for p in (runs / "checkpoints").iterdir())
    assert (final, last) == ("final.ckpt", "last.ckpt"), best
    assert best.startswith("gsd-epoch=0-"), best
    assert list(runs.rglob("lightning_logs/*"))
    assert not list(runs.rglob("lightning_logs/*/checkpoints"))
    table = [line for line in piped_runs["test"] if line.startswith(("┃", "│", "┏", "└"))]
    assert table
    assert max(len(line) for line in table) <= 80
    assert any("x1e-4" in line for line in table)


def test_score_prints_ccs_x1e4_and_keeps_full_precision_in_json(tmp_path, capsys):
    import json

    from _paths import FIXTURE_ROOT, run_cli

    out = tmp_path / "scores.json"
    run_cli(["score", "--manifest", str(FIXTURE_ROOT / "instances.jsonl"), "--predictions",
             str(FIXTURE_ROOT / "predictions"), "--out", str(out)])
    printed = capsys.readouterr().out
    expected = json.loads((FIXTURE_ROOT / "expected.json").read_text())
    assert "x1e-4" in printed
    assert f"{expected['ccs'] * 1e4:.2f}" in printed
    assert json.loads(out.read_text())["ccs"] == pytest.approx(expected["ccs"], rel=1e-10)


def test_the_torchvision_fallback_note_of_an_export_is_filtered(quiet, tmp_path):
    collect = LogMessages()
    source = logging.getLogger("transformers.utils.import_utils")
    source.addHandler(collect)
    try:
        console.install_noise_filters()
        source.warning("`DPTImageProcessor` requires torchvision (not installed); falling back to `DPTImageProcessorPil`")
        source.warning("a transformers warning that matters")
    finally:
        source.removeHandler(collect)
        source.removeFilter(console._DROP_NOISE)
    assert collect.said == ["a transformers warning that matters"]


@pytest.mark.parametrize(("value", "expected"), [("1", True), ("TRUE", True), (" on ", True), ("yes", True),
                                             ("false", False), ("no", False), ("off", False), ("0", False),
                                             ("", False)])
def test_verbose_reads_the_same_yes_words_as_the_trust_switch(monkeypatch, value, expected):
    from mirage_gsd.console import verbose

    monkeypatch.setenv("MIRAGE_VERBOSE", value)
    assert verbose() is expected


class _Log:
    """A log file as far as ProgressLines can tell: not a terminal."""

    def __init__(self, terminal: bool = False):
        self.text, self.terminal = "", terminal

    def write(self, text: str) -> None:
        self.text += text

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return self.terminal


def test_progress_lines_come_at_the_interval_in_a_log_and_never_on_a_terminal(monkeypatch):
    now = [0.0]
    log = _Log()
    lines = console.ProgressLines("world: rendered", 600, seconds=30, stream=log, clock=lambda: now[0])
    for done in range(1, 601):
        now[0] = done * 0.5  # 2 items a second: 300 s in all, a line every 30 s
        lines.update(done)
    written = log.text.splitlines()
    assert len(written) == 10
    assert written[0] == "world: rendered: 60/600 (10%), 30 s, about 4.5 min left"
    assert written[-1].startswith("world: rendered: 600/600 (100%), 5.0 min")
    assert "left" not in written[-1]
    terminal = _Log(terminal=True)
    quiet = console.ProgressLines("fit", 10, seconds=0, stream=terminal, clock=lambda: now[0])
    assert not any(quiet.update(k) for k in range(10))
    assert terminal.text == ""
    monkeypatch.setenv(console.PROGRESS_SECONDS_ENV, "5")
    assert console.ProgressLines("x").seconds == 5.0
    monkeypatch.setenv(console.PROGRESS_SECONDS_ENV, "soon")
    with pytest.raises(ValueError, match="MIRAGE_PROGRESS_SECONDS='soon'"):
        console.progress_seconds()


@pytest.mark.slow
def test_a_run_writing_to_a_log_shows_progress_before_it_ends(piped_runs):
    """``world`` and ``fit`` with stdout a pipe: the progress lines come while the work runs (before
    the closing summary), not only as a bar at the end."""
    world = piped_runs["world"]
    first = next(k for k, line in enumerate(world) if line.startswith("world: rendered: 1/4 (25%)"))
    assert first < next(k for k, line in enumerate(world) if line.startswith("mirage world: 3 scenes"))
    fit = piped_runs["fit"]
    first = next(k for k, line in enumerate(fit) if line.startswith("fit: epoch 1/1: 1/"))
    assert "step 1" in fit[first]
    assert "loss" in fit[first]
    assert any(line.startswith("fit: validation: 1/") for line in fit)
    assert first < next(k for k, line in enumerate(fit) if "final.ckpt" in line)


def test_rich_bars_of_the_probe_also_write_plain_lines_to_a_log(monkeypatch, capsys):
    import io

    from rich.progress import BarColumn, TextColumn

    monkeypatch.setenv(console.PROGRESS_SECONDS_ENV, "0")
    with console.progress_bars(TextColumn("{task.description}"), BarColumn(), prefix="probe:",
                               console=Console(file=io.StringIO())) as bars:
        task = bars.add_task("predict tiny", total=4, completed=1)
        bars.advance(task, 2)
    assert capsys.readouterr().out.splitlines() == ["probe: predict tiny: 3/4 (75%), 0 s, about 0 s left"]
