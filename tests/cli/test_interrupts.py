"""Interrupted means not done: SIGTERM ends every command with exit status 143 and Ctrl-C with 130,
never 0 and never a traceback, with one line saying what stopped and how to go on; a fit saves
``final.ckpt`` at a step boundary and its resume line continues it; the demo does not test after an
interrupted fit and its rerun resumes the fit; ``world-study --jobs`` stops its workers; ``world
--workers`` stops rendering. One fresh ``python -m mirage_gsd fit`` (SIGTERM); every other command
runs in-process, its slow step sending the signal to the process itself."""

from __future__ import annotations

import json
import os
import shlex
import signal
import threading
import time
from pathlib import Path

import pytest
import torch

from mirage_gsd import interrupts
from mirage_gsd.cli import main

from _paths import run_cli
from _tiny_runs import make_run_folder, one_line_error, read_marks, start_module


def _interrupted(args: list[str], capsys, code: int) -> str:
    """``main(args)`` in-process, expected to stop on a signal: exit ``code``, no traceback, exactly
    one ``interrupted by`` line on stderr, which is returned."""
    with pytest.raises(SystemExit) as stop:
        main(args)
    err = capsys.readouterr().err
    assert stop.value.code == code, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("interrupted by")]
    assert len(lines) == 1, err[-3000:]
    return lines[0]


def _signalling(signum: int, again: list | None = None, progress: bool = False):
    """A stand-in for a command's slow step: it sends ``signum`` to this process (after one step of its
    ``progress(what, done, total)`` callback with ``progress``: a live bar) and would take 30 s more if the
    signal did not stop it. With ``again``, Ctrl-C comes once more while it cleans up (during the
    shutdown), and the clean-up appends to ``again`` once it has run to its end."""

    def slow_step(*args, **kwargs):
        if progress:
            kwargs["progress"]("gates scored", 1, 4)
        assert callable(signal.getsignal(signum)), "no handler: the signal would end the test process"
        try:
            os.kill(os.getpid(), signum)
            time.sleep(30)
        finally:
            if again is not None:
                os.kill(os.getpid(), signal.SIGINT)
                again.append("cleaned up")
        raise AssertionError("the signal did not stop the command")

    return slow_step


# every non-Lightning command: its arguments and the library function its handler calls
COMMANDS = {
    "instances": (["--root", "{tmp}"], "mirage_gsd.scenes.instances", "write_instances"),
    "score": (["--manifest", "{tmp}/m.jsonl", "--predictions", "{tmp}"], "mirage_gsd.scenes.instances", "read_manifest"),
    "probe": (["--manifest", "{tmp}/m.jsonl", "--models", "{tmp}/models.yaml", "--out", "{tmp}/probe"],
              "mirage_gsd.benchmark.probe", "run_probe"),
    "plot": (["--scores", "{tmp}/scores.json", "--out", "{tmp}/plot"], "mirage_gsd.benchmark.probe", "scores_for_plot"),
    "data 3d-mirage": (["--out", "{tmp}/mirage"], "mirage_gsd.benchmark.datasets", "fetch_3d_mirage"),
    "data negatives": (["--out", "{tmp}/negatives"], "mirage_gsd.benchmark.datasets", "unpack_negatives"),
    "export": (["--ckpt_path", "{tmp}/a.ckpt", "--out", "{tmp}/export"], "mirage_gsd.inference.export",
               "export_checkpoint"),
    "world-teacher": (["--world", "{tmp}", "--out", "{tmp}/teacher"], "mirage_gsd.experiments.pipelines.world_teacher",
                      "run_world_teacher"),
    "world-study": (["--out", "{tmp}/study"], "mirage_gsd.experiments.studies.world_study", "run_world_study"),
    "mask-study": (["--ckpt_path", "{tmp}/a.ckpt", "--mask", "{tmp}/m", "--out", "{tmp}/ms"],
                   "mirage_gsd.experiments.studies.mask_study", "run_mask_study"),
    "mask-gate": (["--ckpt_path", "{tmp}/a.ckpt", "--mask", "{tmp}/m", "--out", "{tmp}/mg"],
                  "mirage_gsd.experiments.studies.mask_gate", "run_mask_gate"),
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_every_command_stops_on_a_signal_with_its_exit_status_and_one_line(command, signum, tmp_path, monkeypatch,
                                                                          capsys):
    import importlib

    flags, module, function = COMMANDS[command]
    shutdown: list[str] = []
    monkeypatch.setattr(importlib.import_module(module), function,
                        _signalling(signum, again=shutdown, progress=command == "mask-gate"))
    args = [*command.split(), *(flag.format(tmp=tmp_path) for flag in flags)]
    line = _interrupted(args, capsys, 128 + signum)
    assert shutdown == ["cleaned up"]  # a second Ctrl-C while stopping does not cut the shutdown short
    assert line.startswith(f"interrupted by {signal.Signals(signum).name}: {args[0]} stopped; "), line
    assert line.endswith(": " + shlex.join(["python", "-m", "mirage_gsd", *args])), line  # the command to run again
    assert signal.getsignal(signum) is not interrupts._on_signal  # the caller's handlers are back


def test_a_plain_keyboard_interrupt_is_ctrl_c_and_verbose_shows_its_traceback(tmp_path, monkeypatch, capsys):
    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("mirage_gsd.scenes.instances.write_instances", ctrl_c)
    assert _interrupted(["instances", "--root", str(tmp_path)], capsys, 130).startswith("interrupted by SIGINT")
    monkeypatch.setenv("MIRAGE_VERBOSE", "")  # recorded, so the flag's variable is undone after the test
    with pytest.raises(SystemExit) as stop:
        main(["--verbose", "instances", "--root", str(tmp_path)])
    err = capsys.readouterr().err
    assert stop.value.code == 130, err[-2000:]
    assert "Traceback" in err, err[-2000:]
    assert "ctrl_c" in err, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("interrupted by SIGINT: instances stopped")


def test_a_checkpoint_being_written_is_written_whole_before_the_stop(tmp_path, monkeypatch):
    from lightning.pytorch.plugins.io import TorchCheckpointIO

    from mirage_gsd.experiments.lightning.restore import CheckedCheckpointIO

    write = TorchCheckpointIO.save_checkpoint

    def ctrl_c_midway(self, checkpoint, path, storage_options=None):
        os.kill(os.getpid(), signal.SIGINT)
        write(self, checkpoint, path, storage_options)

    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", ctrl_c_midway)
    path = tmp_path / "last.ckpt"
    with interrupts.handled(), pytest.raises(interrupts.Interrupted):
        CheckedCheckpointIO().save_checkpoint({"state_dict": {"w": torch.ones(3)}}, path)
    assert torch.equal(torch.load(path, weights_only=True)["state_dict"]["w"], torch.ones(3))


def test_a_misspelt_command_is_one_line_naming_the_closest(capsys):
    for given, said in (("fti", "did you mean fit?"), ("world-studdy", "did you mean world-study?"),
                        ("zzzz", "python -m mirage_gsd --help lists the commands")):
        with pytest.raises(SystemExit) as stop:
            main([given, "--config", "x.yaml"])
        assert stop.value.code == 2
        assert capsys.readouterr().err == f"error: unknown command {given!r} ({said})\n"


def test_an_interrupted_world_render_stops_at_the_items_under_way(tmp_path, monkeypatch, capsys):
    from mirage_gsd.console import ProgressLines

    def first_rendered(self, done, total=None, **kwargs):  # the progress line after the first item
        if done == 1:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(ProgressLines, "update", first_rendered)
    out = tmp_path / "world"
    line = _interrupted(["world", "--out", str(out), "--scenes", "400", "--negatives", "0", "--size", "48", "64",
                         "--workers", "2"], capsys, 130)
    assert line.startswith("interrupted by SIGINT: world stopped; it wrote no world.json"), line
    assert not (out / "world.json").exists()
    rendered = len(list((out / "scenes").glob("*.png")))
    assert 0 < rendered < 20, rendered  # the scenes under way, not the 400 a full wait would render


def test_an_interrupted_world_study_stops_its_workers_and_starts_no_other_variant(tmp_path):
    from _study_jobs import stoppable_job

    from mirage_gsd.experiments.studies import world_study as study

    spec = {"base": str(tmp_path / "base.yaml"), "max_steps": 5}
    options = study.StudyOptions(out=tmp_path, world=tmp_path, teacher=None)
    todo = [{"name": name} for name in ("first", "second", "third", "fourth")]
    started = [tmp_path / "variants" / name / "started" for name in ("first", "second")]

    def send_sigterm_once_both_run():
        deadline = time.monotonic() + 240
        while not all(p.exists() for p in started) and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)  # the parent alone, as `kill` or Kubernetes sends it

    sender = threading.Thread(target=send_sigterm_once_both_run, daemon=True)
    start = time.monotonic()
    with interrupts.handled():
        sender.start()
        with pytest.raises(interrupts.Interrupted) as stop:
            study.run_variants_in_parallel(todo, spec, options, [], 2, 0.0, job=stoppable_job)
    assert stop.value.signum == signal.SIGTERM
    assert time.monotonic() - start < 80  # a worker that kept going would run for 90 s
    pids = []
    for name in ("first", "second"):
        record = json.loads((tmp_path / "variants" / name / "stopped").read_text())
        assert record["signal"] == "SIGTERM", record  # the worker got the parent's signal
        pids.append(record["pid"])
    assert not any((tmp_path / "variants" / name).exists() for name in ("third", "fourth"))
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists() or Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"


def test_an_interrupted_demo_fit_ends_the_demo_and_its_rerun_resumes_the_fit(tmp_path, monkeypatch, capsys):
    from mirage_gsd.experiments.lightning import cli as lightning_cli
    from mirage_gsd.experiments.pipelines import demo

    runs = tmp_path / "runs"
    final = runs / "checkpoints" / "final.ckpt"
    monkeypatch.setattr(demo, "ensure_world", lambda *args: {})
    monkeypatch.setattr(demo, "ensure_manifest", lambda world: world / "instances.jsonl")
    monkeypatch.setattr(demo, "ensure_train_twins", lambda world: world / "train_twins")
    monkeypatch.setattr(demo, "ensure_teacher", lambda *args: tmp_path / "teacher")
    calls: list[list[str]] = []

    def fake_cli(argv):
        calls.append(argv)
        if argv[0] == "fit" and not final.exists():  # the first fit: stopped after 5 steps, as a real one saves it
            final.parent.mkdir(parents=True)
            torch.save({"state_dict": {}, "global_step": 5, "callbacks": {"FinalCheckpoint": {"ended": "SIGINT"}}}, final)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(30)

    monkeypatch.setattr(lightning_cli, "run_lightning_cli", fake_cli)
    args = ["demo", "--config", "configs/quickstart.yaml", "--world", str(tmp_path / "world"), "--runs", str(runs)]
    line = _interrupted(args, capsys, 130)
    assert line.startswith("interrupted by SIGINT: demo stopped; the same command resumes it"), line
    assert [argv[0] for argv in calls] == ["fit"]  # no test of a half-trained student
    assert "--overwrite_run=true" in calls[0]

    run_cli(args)
    assert [argv[0] for argv in calls] == ["fit", "fit", "test"]
    assert f"--ckpt_path={final}" in calls[1]
    assert "--overwrite_run=true" not in calls[1]
    assert f"--ckpt_path={final}" in calls[2]


def test_a_finished_demo_fit_is_replaced_by_the_next_demo(tmp_path):
    from mirage_gsd.experiments.pipelines.demo import fit_start

    final = tmp_path / "checkpoints" / "final.ckpt"
    assert fit_start(tmp_path) == ["--overwrite_run=true"]  # no run yet
    final.parent.mkdir()
    for ended, start in (("finished", ["--overwrite_run=true"]), ("SIGTERM", [f"--ckpt_path={final}"]),
                         ("RuntimeError", [f"--ckpt_path={final}"])):
        torch.save({"state_dict": {}, "global_step": 5, "callbacks": {"FinalCheckpoint": {"ended": ended}}}, final)
        assert fit_start(tmp_path) == start, ended


# --- a fit in a fresh process ----------------------------------------------------------------------

# two epochs of 4 steps; after step 2 each step takes 0.3 s more, so the signal lands mid-run
TWO_EPOCHS = ["--trainer.max_epochs=2", "--checkpoint.monitor=null", "--checkpoint.save_top_k=0"]


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    return make_run_folder(tmp_path_factory.mktemp("interrupts"))


def test_sigterm_stops_validate_in_one_line_and_writes_no_table(config, capsys):
    results = config.parent / "validated"
    stop = '--trainer.callbacks+={"class_path": "_tiny_runs.SignalInEvaluation", "init_args": {"signum": 15}}'
    args = ["validate", "--config", str(config), f"--model.results_dir={results}", stop]
    line = _interrupted(args, capsys, 143)
    assert line == ("interrupted by SIGTERM: validate stopped; its outputs are missing or incomplete; run it again: "
                    + shlex.join(["python", "-m", "mirage_gsd", *args]))
    assert not (results / "mirage_val.json").exists()


@pytest.mark.slow
def test_sigterm_stops_a_fresh_fit_mid_run_and_its_resume_line_continues_it(config, capsys):
    tmp_path = config.parent
    root, marks = tmp_path / "stopped", tmp_path / "marks"
    mark = ('--trainer.callbacks+={"class_path": "_tiny_runs.StepMarks", "init_args": '
            f'{{"out": "{marks}", "slow_from": 2, "pause": 0.3}}}}')
    args = ["fit", "--config", str(config), *TWO_EPOCHS, f"--trainer.default_root_dir={root}", mark]
    fit = start_module(args)
    try:
        deadline = time.monotonic() + 300
        while not any(step >= 2 for _, _, step in read_marks(marks)) and fit.poll() is None:
            assert time.monotonic() < deadline, "the fit never reached step 2"
            time.sleep(0.05)
        fit.send_signal(signal.SIGTERM)
        _, err = fit.communicate(timeout=120)
    finally:
        fit.kill()
    assert fit.returncode == 143, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    final = root / "checkpoints" / "final.ckpt"
    checkpoint = torch.load(final, map_location="cpu", weights_only=True)
    step = checkpoint["global_step"]
    assert 2 <= step < 8
    assert checkpoint["callbacks"]["FinalCheckpoint"] == {"ended": "SIGTERM"}
    resume = shlex.join(["python", "-m", "mirage_gsd", *args, "--ckpt_path", str(final)])
    said = [line for line in err.splitlines() if line.startswith("interrupted")]
    assert said == [f"interrupted by SIGTERM: fit stopped after step {step}, its state saved in {final}; "
                    f"resume with: {resume}"], err[-3000:]

    # the folder holds a run to resume, which a plain rerun is told, not a finished one
    refused = one_line_error(args, capsys)
    assert f"holds a run stopped by SIGTERM after step {step}" in refused
    assert f"--ckpt_path {final}" in refused

    before = len(read_marks(marks))
    run_cli(shlex.split(resume)[3:])
    resumed = read_marks(marks)[before:]
    assert resumed[0][2] == step  # the resumed fit started where the stopped one ended, not at 0
    assert [s for _, _, s in resumed[1:]] == list(range(step + 1, 9))
    finished = torch.load(final, map_location="cpu", weights_only=True)
    assert finished["global_step"] == 8
    assert finished["callbacks"]["FinalCheckpoint"] == {"ended": "finished"}
