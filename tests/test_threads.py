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
        assert set_threads(1) == 1
        assert torch.get_num_threads() == 1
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
    code = "import sys, mirage_gsd.benchmark.scoring; print(sorted(m for m in ('torchmetrics', 'transformers', 'matplotlib') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout


def test_metric_classes_and_functionals_share_one_pair():
    from mirage_gsd.metrics import functional, mirage

    # the classes' module names the functionals it aggregates with: one implementation, two doors
    assert mirage.dcs_ccs is functional.dcs_ccs
    assert mirage.instance_dcs_ccs is functional.instance_dcs_ccs
    assert not hasattr(functional, "DCSCCS")  # the functional half never loads torchmetrics


def test_aten_convolutions_switches_onednn_off_inside_only():
    """The world runs turn oneDNN off for their own duration; the process keeps its setting after,
    also when the run fails (it leaked into later code when it was a process-wide switch)."""
    import torch

    from mirage_gsd.threads import aten_convolutions

    seen = []

    @aten_convolutions
    def run(fail: bool):
        seen.append(torch.backends.mkldnn.enabled)
        if fail:
            raise RuntimeError("inside")

    before = torch.backends.mkldnn.enabled
    run(False)
    with pytest.raises(RuntimeError):
        run(True)
    inside = before if torch.cuda.is_available() else False  # on a GPU machine the switch is left alone
    assert seen == [inside, inside]
    assert torch.backends.mkldnn.enabled == before
