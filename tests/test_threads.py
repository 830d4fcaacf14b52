"""Thread counts of the CPU-bound commands, and what importing the scoring code pulls in."""

import argparse
import subprocess
import sys

import pytest
import torch

from mirage_gsd.threads import add_threads_argument, set_threads

from _paths import FIXTURE_ROOT, run_cli


def test_set_threads_sets_torch_and_returns_the_count():
    before = torch.get_num_threads()
    try:
        assert set_threads(1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_threads_below_one_is_a_one_line_argparse_error(value, capsys):
    parser = argparse.ArgumentParser()
    add_threads_argument(parser)
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(["--threads", value])
    assert exit_.value.code == 2
    assert "--threads" in capsys.readouterr().err


def test_score_prints_its_thread_count(capsys):
    before = torch.get_num_threads()
    try:
        run_cli(["score", "--manifest", str(FIXTURE_ROOT / "instances.jsonl"),
                 "--predictions", str(FIXTURE_ROOT / "predictions"), "--split", "all"])
    finally:
        torch.set_num_threads(before)
    assert "threads: 1" in capsys.readouterr().err


def test_importing_the_scoring_code_leaves_torchmetrics_transformers_and_matplotlib_out():
    # torchmetrics' text/audio/plot modules pulled in transformers and matplotlib: 2x torch's import time
    code = "import sys, mirage_gsd.scoring; print(sorted(m for m in ('torchmetrics', 'transformers', 'matplotlib') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout


def test_metric_classes_still_load_from_the_functional_module():
    from mirage_gsd.metrics import mirage, mirage_metric

    assert mirage.DCSCCS is mirage_metric.DCSCCS and mirage.BackgroundPreservation is mirage_metric.BackgroundPreservation
    with pytest.raises(AttributeError):
        mirage.NoSuchMetric  # noqa: B018 - the lazy lookup must not swallow typos
