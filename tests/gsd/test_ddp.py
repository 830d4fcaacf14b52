"""DDP from the command line: 2 gloo ranks on the CPU fit, write their tables once, and test to the
same scores and instance count as one process (no padded duplicate is scored)."""

from __future__ import annotations

import json

import pytest

from _paths import run_cli
from _tiny_runs import make_run_folder, manifest_records, run_module

DDP = ["--trainer.strategy=ddp", "--trainer.devices=2", "--trainer.accelerator=cpu"]
SCORES = ("d_cluster", "d_avg", "dcs", "D_cluster", "D_avg", "ccs", "bg_r2")


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    return make_run_folder(tmp_path_factory.mktemp("ddp"))


@pytest.mark.slow
def test_two_rank_fit_then_test_equals_one_rank(config):
    root = config.parent
    fit = run_module(["fit", "--config", str(config), *DDP, f"--trainer.default_root_dir={root / 'ddp'}"])
    assert fit.returncode == 0, fit.stderr[-3000:]
    checkpoints = root / "ddp" / "checkpoints"
    assert (checkpoints / "final.ckpt").is_file()
    assert list(checkpoints.glob("gsd-*.ckpt")), "ModelCheckpoint wrote no best checkpoint under DDP"
    assert len(list((root / "ddp").rglob("mirage_val.json"))) == 1

    # batch 1: each instance goes through the network alone on either layout, so only the sharding differs
    common = ["test", "--config", str(config), "--ckpt_path", str(checkpoints / "final.ckpt"), "--data.batch_size=1"]
    two = run_module([*common, *DDP, f"--model.results_dir={root / 'two'}"])
    assert two.returncode == 0, two.stderr[-3000:]
    run_cli([*common, f"--model.results_dir={root / 'one'}"])

    one_rank = json.loads((root / "one" / "mirage_test.json").read_text())
    two_ranks = json.loads((root / "two" / "mirage_test.json").read_text())
    test_instances = sum(record["split"] == "test" for record in manifest_records(config))
    assert test_instances % 2 == 1  # odd: a padding sampler would have scored one twice
    for who in ("student", "teacher"):
        assert one_rank[who]["n"] == two_ranks[who]["n"] == test_instances
        for key in SCORES:
            assert two_ranks[who][key] == pytest.approx(one_rank[who][key], rel=1e-6, abs=1e-9), (who, key)
