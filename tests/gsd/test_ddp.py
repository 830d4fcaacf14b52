"""DDP from the command line: 2 gloo ranks on the CPU fit, write their tables and validation
pictures once, and test to the same scores and instance count as one process (no padded duplicate
is scored); Ctrl-C stops both ranks at one step. One two-rank fit serves the first two tests here,
its ranks forked from this process (``ddp_fork``: the same sharding, gathering and agreement at the
training's end, and rank 0's weights handed back), and so does its two-rank test; the Ctrl-C test's
fit is the ``ddp`` relaunch users get, each rank a fresh ``python -m mirage_gsd``."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import torch

from _paths import run_cli
from _tiny_runs import make_run_folder, manifest_records, read_marks, start_module

DDP = ["--trainer.strategy=ddp", "--trainer.devices=2", "--trainer.accelerator=cpu"]
FORKED = ["--trainer.strategy=ddp_fork", "--trainer.devices=2", "--trainer.accelerator=cpu"]
SCORES = ("d_cluster", "d_avg", "dcs", "D_cluster", "D_avg", "ccs", "bg_r2")


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    return make_run_folder(tmp_path_factory.mktemp("ddp"))


@pytest.fixture(scope="module")
def ddp_fit(config) -> Path:
    """The run folder of a two-rank fit with its ranks forked from this process (``ddp_fork``, as
    ``ddp_spawn`` and notebooks run them): one training batch per rank, then the validation (after the
    sanity check) that draws two pictures, and rank 0's weights handed back to this process in a bare
    state dict, which the checked checkpoint reader must take. The relaunch users get from ``ddp``
    (each rank a fresh ``python -m mirage_gsd``) is the Ctrl-C test's below."""
    root = config.parent / "ddp"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MASTER_PORT", "")  # recorded, so the port the launcher sets here is undone after the fit
        patch.delenv("MASTER_PORT")
        run_cli(["fit", "--config", str(config), *FORKED, f"--trainer.default_root_dir={root}",
                 "--trainer.limit_train_batches=1", "--val_images.count=2"])
    return root


@pytest.mark.slow
def test_two_rank_fit_then_test_equals_one_rank(config, ddp_fit, monkeypatch):
    root = config.parent
    checkpoints = ddp_fit / "checkpoints"
    final = torch.load(checkpoints / "final.ckpt", map_location="cpu", weights_only=True)
    assert final["callbacks"]["FinalCheckpoint"] == {"ended": "finished"}
    assert list(checkpoints.glob("gsd-*.ckpt")), "ModelCheckpoint wrote no best checkpoint under DDP"
    assert len(list(ddp_fit.rglob("mirage_val.json"))) == 1

    # batch 1: each instance goes through the network alone on either layout, so only the sharding differs
    common = ["test", "--config", str(config), "--ckpt_path", str(checkpoints / "final.ckpt"), "--data.batch_size=1"]
    marks = root / "test_marks"
    mark = f'--trainer.callbacks+={{"class_path": "_tiny_runs.StepMarks", "init_args": {{"out": "{marks}"}}}}'
    monkeypatch.setenv("MASTER_PORT", "")  # recorded, so the port the launcher sets here is undone after the test
    monkeypatch.delenv("MASTER_PORT")
    run_cli([*common, *FORKED, f"--model.results_dir={root / 'two'}", mark])
    pids = {pid for rank in (0, 1) for _, pid, _ in read_marks(marks, rank)}
    assert len(pids | {os.getpid()}) == 3, pids  # two forked ranks tested, not this process
    run_cli([*common, f"--model.results_dir={root / 'one'}"])

    one_rank = json.loads((root / "one" / "mirage_test.json").read_text())
    two_ranks = json.loads((root / "two" / "mirage_test.json").read_text())
    test_instances = sum(record["split"] == "test" for record in manifest_records(config))
    assert test_instances % 2 == 1  # odd: a padding sampler would have scored one twice
    for who in ("student", "teacher"):
        assert one_rank[who]["n"] == two_ranks[who]["n"] == test_instances
        for key in SCORES:
            assert two_ranks[who][key] == pytest.approx(one_rank[who][key], rel=1e-6, abs=1e-9), (who, key)


@pytest.mark.slow
def test_rank_zero_writes_the_first_validation_instances_of_the_whole_validation_set(config, ddp_fit):
    # the sharded loader gives rank 0 instances 0 and 2, rank 1 instance 1: the second comes from rank 1
    val_ids = [record["id"] for record in manifest_records(config) if record["split"] == "val"]
    written = sorted(p.stem for p in (ddp_fit / "val_images" / "step_000001").glob("*.png"))
    assert written == sorted(val_ids[:2])
    assert len(list(ddp_fit.rglob("*.png"))) == 2  # rank 1 writes none, and the sanity check none


@pytest.mark.slow
def test_ctrl_c_to_the_launching_rank_stops_both_ranks_at_one_step_and_leaves_no_process(config):
    """A Ctrl-C sent to rank 0 alone (``kill -INT``): the ranks agree at the step's end, both save, the
    command exits 130 with the one resume line, and the rank Lightning launched is gone."""
    root, marks = config.parent / "ddp_stopped", config.parent / "ddp_marks"
    mark = ('--trainer.callbacks+={"class_path": "_tiny_runs.StepMarks", "init_args": '
            f'{{"out": "{marks}", "slow_from": 2, "pause": 0.3}}}}')
    fit = start_module(["fit", "--config", str(config), *DDP, "--trainer.max_epochs=20", "--checkpoint.save_top_k=0",
                        "--checkpoint.monitor=null", f"--trainer.default_root_dir={root}", mark])
    try:
        deadline = time.monotonic() + 300
        while not any(step >= 2 for _, _, step in read_marks(marks)) and fit.poll() is None:
            assert time.monotonic() < deadline, "the fit never reached step 2"
            time.sleep(0.05)
        fit.send_signal(signal.SIGINT)
        _, err = fit.communicate(timeout=120)
    finally:
        fit.kill()
    assert fit.returncode == 130, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    final = root / "checkpoints" / "final.ckpt"
    checkpoint = torch.load(final, map_location="cpu", weights_only=True)
    assert checkpoint["callbacks"]["FinalCheckpoint"] == {"ended": "SIGINT"}
    said = [line for line in err.splitlines() if line.startswith("interrupted")]
    assert len(said) == 1, err[-3000:]
    assert (said[0].startswith(f"interrupted by SIGINT: fit stopped after step {checkpoint['global_step']}, "
                                                 f"its state saved in {final}; resume with: ")), err[-3000:]
    (_, child, _), *_ = read_marks(marks, rank=1)
    deadline = time.monotonic() + 30
    while _running(child):
        assert time.monotonic() < deadline, f"rank 1 (pid {child}) still runs"
        time.sleep(0.1)


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False

