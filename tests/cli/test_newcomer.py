"""What a new user tripped on, following the README: model cards quote only their own
checkpoint's scores, a second fit keeps the first run, nothing written is a failure, steps come from
the trainer, errors are one line, validate prints its table, abbreviations are refused, the
progress bar follows Lightning's flag."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from mirage_gsd.cli import main

from _paths import FIXTURE_ROOT
from _tiny_runs import make_run_folder

FIT = ["--trainer.fast_dev_run=true"]


def _exit(args: list[str]) -> int:
    with pytest.raises(SystemExit) as stop:
        main(args)
    return stop.value.code or 0


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("error:")]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("newcomer")
    return root, make_run_folder(root)


def _fit(config: Path, runs: Path, *extra: str) -> int:
    return _exit(["fit", "--config", str(config), f"--trainer.default_root_dir={runs}", *FIT, *extra])


@pytest.fixture(scope="module")
def no_bar_run(folder) -> tuple[Path, int, str]:
    """(run folder, exit code, stdout) of a fast_dev_run fit with Lightning's progress bar flag off:
    the bar's test reads its output, the card's test uses it as a first run (the flag changes no weight)."""
    root, config = folder
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):  # where capsys would read it: the bar writes to sys.stdout
        code = _fit(config, root / "no_bar", "--trainer.enable_progress_bar=false")
    return root / "no_bar", code, printed.getvalue()


def test_a_model_card_quotes_only_its_own_checkpoints_scores(folder, no_bar_run, capsys):
    root, config = folder
    first, other = no_bar_run[0], root / "card_other"
    assert no_bar_run[1] == 0
    assert _fit(config, other, "--seed_everything=11") == 0
    mine, theirs = other / "checkpoints" / "final.ckpt", first / "checkpoints" / "final.ckpt"
    # the trap a newcomer following the docs fell into: the first run's checkpoint tested into the other run's folder
    assert _exit(["test", "--config", str(config), f"--ckpt_path={theirs}", f"--trainer.default_root_dir={other}"]) == 0
    scored = json.loads((other / "mirage_test.json").read_text())["scored"]
    assert scored["checkpoint"]["path"] == str(theirs)
    assert scored["split"] == "test"
    assert _exit(["export", "--ckpt_path", str(mine), "--out", str(root / "export_before")]) == 0
    card = (root / "export_before" / "README.md").read_text()
    assert "Not measured" in card
    assert "| student |" not in card
    assert _exit(["test", "--config", str(config), f"--ckpt_path={mine}", f"--trainer.default_root_dir={other}"]) == 0
    assert _exit(["export", "--ckpt_path", str(mine), "--out", str(root / "export_after")]) == 0
    card = (root / "export_after" / "README.md").read_text()
    assert "scored on this checkpoint" in card
    assert "| student |" in card
    assert "Not measured" not in card
    assert "random init of the `dpt_dinov2` adapter" in card  # the base, as a reader can take it
    capsys.readouterr()


def test_a_second_fit_into_a_finished_run_keeps_it(folder, capsys):
    root, config = folder
    runs = root / "twice"
    trained = ["--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1"]  # not a fast_dev_run try-out
    assert _exit(["fit", "--config", str(config), f"--trainer.default_root_dir={runs}", *trained]) == 0
    final = runs / "checkpoints" / "final.ckpt"
    before = final.read_bytes()
    capsys.readouterr()
    assert _fit(config, runs) == 2
    errors = _error_lines(capsys.readouterr().err)
    assert len(errors) == 1, errors
    assert "finished run" in errors[0], errors
    assert "--overwrite_run=true" in errors[0], errors
    assert final.read_bytes() == before
    assert _fit(config, runs, "--overwrite_run=true") == 0  # the explicit way to replace it
    names = sorted(p.name for p in (runs / "checkpoints").glob("*.ckpt"))
    assert "final.ckpt" in names, names
    assert not [n for n in names if "-v" in n], names  # no last-v1.ckpt beside old files


def test_predict_that_wrote_nothing_fails(folder, tmp_path, capsys):
    root, config = folder
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)  # a PNG signature, no image
    code = _exit(["predict", "--config", str(config), f"--data.predict_root={photos}",
                  f"--writer.out={tmp_path / 'out'}"])
    assert code != 0
    errors = _error_lines(capsys.readouterr().err)
    assert len(errors) == 1
    assert "no depth map written" in errors[0]
    assert "1 photo(s) skipped" in errors[0]


def test_world_study_counts_steps_from_the_trainer(tmp_path):
    from lightning.pytorch.callbacks import RichProgressBar

    from mirage_gsd.callbacks.progress import QuietProgressBar
    from mirage_gsd.experiments.studies import world_study

    (tmp_path / "checkpoints").mkdir()
    torch.save({"state_dict": {}, "global_step": 2}, tmp_path / "checkpoints" / "final.ckpt")
    assert world_study._steps_of(tmp_path) == 2  # no metrics.csv row was logged in 2 steps
    bar = QuietProgressBar()
    bar._trainer = SimpleNamespace(max_epochs=-1)  # a step-bounded fit, as world-study runs them
    assert bar._get_train_description(0).strip() == "Epoch 1"
    bar._trainer = SimpleNamespace(max_epochs=1)  # the demo's one epoch: Lightning's own bar reads "Epoch 0/0"
    assert RichProgressBar._get_train_description(bar, 0).strip() == "Epoch 0/0"
    assert bar._get_train_description(0).strip() == "Epoch 1/1"
    bar._trainer = SimpleNamespace(max_epochs=3)
    assert bar._get_train_description(1).strip() == "Epoch 2/3"
    assert len(bar._get_train_description(1)) == len(RichProgressBar._get_train_description(bar, 1))  # same padding


@pytest.mark.parametrize(("args", "expected"), [
    (["--bogus"], ["python -m mirage_gsd:", "--bogus"]),
    (["score", "--manifest", "m", "--predictions", "p", "--thread", "2"], ["--thread", "did you mean --threads?"]),
    (["fit", "--trainer.max_stepz=5"], ["python -m mirage_gsd fit --help", "did you mean --trainer.max_steps?"]),
    (["fit", "--trainer.max_step=5"], ["--trainer.max_step=5", "did you mean --trainer.max_steps?"]),  # no abbreviation
    # a misspelt required flag: argparse itself reports only the missing --manifest
    (["score", "--manifst", "m", "--predictions", "p"], ["--manifst is not an option", "did you mean --manifest?"]),
    (["fit", "--model.backbone_args.input_sise=56"], ["'input_sise'", "did you mean --model.backbone_args.input_size?"]),
    # an init arg of a class option: jsonargparse's answer is a paragraph on every subtype of the Union
    (["fit", "--model.loss.init_args.planez=3"], ["'planez'", "did you mean --model.loss.init_args.planes?"]),
    (["fit", "--model.lora.alpah=8"], ["'alpah'", "did you mean --model.lora.alpha?"]),
    # the model is chosen by class: its options are listed by --model.help, not --help
    (["fit", "--model.backbon=x"], ["'backbon'", "did you mean --model.backbone?", "fit --model.help GSDModule"]),
])
def test_a_bad_flag_is_one_line_naming_it(folder, capsys, args, expected):
    root, config = folder
    if args[0] == "fit":
        args = ["fit", "--config", str(config), *args[1:], *FIT]
    assert _exit(args) == 2
    err = capsys.readouterr().err
    assert "usage:" not in err
    assert "__main__.py" not in err
    errors = _error_lines(err)
    assert len(errors) == 1, err[-1500:]
    assert len(err.strip().splitlines()) == 1, err[-1500:]
    assert "Union" not in errors[0]
    assert "Subtypes" not in errors[0]
    for text in expected:
        assert text in errors[0], (text, errors[0])


def test_score_names_a_missing_folder_and_sums_up_its_skips(tmp_path, capsys):
    manifest = FIXTURE_ROOT / "instances.jsonl"
    assert _exit(["score", "--manifest", str(manifest), "--predictions", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert _error_lines(err) == [line for line in err.splitlines() if line.startswith("error:")]
    assert len(_error_lines(err)) == 1
    assert "nowhere: no such predictions folder" in _error_lines(err)[0]
    assert "prediction file not found" not in err
    predictions = tmp_path / "predictions"
    shutil.copytree(FIXTURE_ROOT / "predictions", predictions)
    for crop in sorted((predictions / "crop").glob("*.npy"))[:5]:
        crop.unlink()
    out = tmp_path / "scores.json"
    assert _exit(["score", "--manifest", str(manifest), "--predictions", str(predictions), "--split", "all",
                  "--out", str(out)]) == 0
    err = capsys.readouterr().err
    skip_lines = [line for line in err.splitlines() if "skipped" in line]
    assert len(skip_lines) == 1, err
    assert "skipped 5 of" in skip_lines[0], err
    assert len(json.loads(out.read_text())["skipped_instances"]) == 5


def test_validate_prints_its_table_and_where_it_went(folder, capsys):
    root, config = folder
    assert _exit(["validate", "--config", str(config), f"--trainer.default_root_dir={root / 'validated'}"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "3D-Mirage validation" in out
    assert "mirage_val.json" in out
    assert (root / "validated" / "mirage_val.json").is_file()


def test_fit_with_lightnings_progress_bar_flag_off(no_bar_run):
    runs, code, printed = no_bar_run
    assert code == 0
    assert (runs / "checkpoints" / "final.ckpt").is_file()
    assert "Epoch 1" not in printed


def test_a_budget_that_ends_before_the_first_validation_writes_no_unscored_best(folder, caplog):
    """A step budget under one epoch (a short world-study) validates nothing: Lightning used to warn
    in 700 characters that the monitored key was missing and save an unscored "best" checkpoint."""
    import warnings

    root, config = folder
    runs = root / "short_budget"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _exit(["fit", "--config", str(config), f"--trainer.default_root_dir={runs}", "--trainer.max_steps=1",
                      "--trainer.max_epochs=-1", "--val_images.count=0"]) == 0
    assert not [w for w in caught if "monitored key" in str(w.message)]
    assert sorted(p.name for p in (runs / "checkpoints").glob("*.ckpt")) == ["final.ckpt", "last.ckpt"]
    assert "ended at step 1, before its first validation: no best checkpoint on val/student/dcs" in caplog.text


def test_the_readme_tiny_plugin_command_runs(folder):
    """docs/plugins.md 'Try a plugin without weights', on zoedepth."""
    root, config = folder
    runs = root / "try_zoedepth"
    assert _fit(config, runs, "--model.backbone=zoedepth", "--model.backbone_args={}") == 0
    assert (runs / "checkpoints" / "final.ckpt").is_file()


def test_evaluation_runs_under_no_grad_not_inference_mode(folder):
    """A tensor a backbone caches while evaluating under inference_mode cannot be saved for backward
    later (BEiT's relative-position index in ZoeDepth broke a gradient step after a test loop in
    the same process); the project's trainer evaluates under no_grad."""
    from mirage_gsd.experiments.lightning.cli import MirageCLI

    root, config = folder
    cli = MirageCLI(args=["--config", str(config)], run=False)
    assert cli.trainer.test_loop.inference_mode is False
    assert cli.trainer.predict_loop.inference_mode is False


@pytest.mark.parametrize("command", ["score", "export"])
def test_verbose_shows_the_traceback_of_score_and_export(tmp_path, monkeypatch, command):
    monkeypatch.setenv("MIRAGE_VERBOSE", "")  # recorded, so the "1" that --verbose sets is undone after the test
    monkeypatch.delenv("MIRAGE_VERBOSE")
    args = {"score": ["score", "--manifest", str(FIXTURE_ROOT / "instances.jsonl"), "--predictions", str(tmp_path / "no")],
            "export": ["export", "--ckpt_path", str(tmp_path / "no.ckpt"), "--out", str(tmp_path / "out")]}[command]
    with pytest.raises((OSError, ValueError)):  # the exception itself, not a one-line exit
        main(["--verbose", *args])
