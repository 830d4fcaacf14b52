"""Exact resume: a run interrupted mid-epoch (Ctrl-C inside a training step, which finishes first)
or stopped at an epoch's end and resumed ends with the uninterrupted run's adapters bit for bit,
and num_workers does not change the weights."""

from __future__ import annotations

import signal

import pytest
import torch

from mirage_gsd import interrupts
from mirage_gsd.experiments.lightning.cli import run_lightning_cli

from _paths import run_cli
from _tiny_runs import assert_same_tensors, make_run_folder, trained_tensors

# two epochs of 4 steps (2 illusion + 2 negative batches); a checkpoint at every epoch's end
TWO_EPOCHS = ["--trainer.max_epochs=2", "--checkpoint.monitor=null", "--checkpoint.save_top_k=-1",
              "--checkpoint.every_n_epochs=1"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    config = make_run_folder(root)

    def fit(name: str, *extra: str) -> object:
        run_cli(["fit", "--config", str(config), *TWO_EPOCHS, f"--trainer.default_root_dir={root / name}", *extra])
        return root / name / "checkpoints"

    fit("straight")
    return root, config, fit


def test_resume_after_a_ctrl_c_mid_step_is_exact(runs):
    root, config, fit = runs
    # Ctrl-C between the third step's backward pass and its optimizer update: the step completes first
    interrupt = '--trainer.callbacks+={"class_path": "_tiny_runs.SignalMidStep", "init_args": {"step": 2}}'
    # as the demo and the world study run a fit: the interrupt reaches the caller (not Lightning's sys.exit(1))
    with interrupts.handled(), pytest.raises(interrupts.Interrupted) as stop:
        run_lightning_cli(["fit", "--config", str(config), *TWO_EPOCHS,
                           f"--trainer.default_root_dir={root / 'interrupted'}", interrupt])
    saved = root / "interrupted" / "checkpoints" / "final.ckpt"
    assert (stop.value.signum, stop.value.checkpoint, stop.value.step) == (signal.SIGINT, str(saved), 3)
    checkpoint = torch.load(saved, map_location="cpu", weights_only=True)
    assert checkpoint["global_step"] == 3  # the step the signal came in finished, its update included
    assert checkpoint["callbacks"]["FinalCheckpoint"] == {"ended": "SIGINT"}
    assert trained_tensors(saved).keys()
    fit("resumed_mid_epoch", f"--ckpt_path={saved}")
    assert_same_tensors(trained_tensors(root / "straight" / "checkpoints" / "final.ckpt"),
                        trained_tensors(root / "resumed_mid_epoch" / "checkpoints" / "final.ckpt"))


def test_resume_from_an_epoch_end_checkpoint_is_exact(runs):
    root, config, fit = runs
    epoch_end = root / "straight" / "checkpoints" / "gsd-epoch=0-step=4.ckpt"
    assert epoch_end.is_file(), sorted(p.name for p in epoch_end.parent.iterdir())
    fit("resumed_epoch_end", f"--ckpt_path={epoch_end}")
    assert_same_tensors(trained_tensors(root / "straight" / "checkpoints" / "final.ckpt"),
                        trained_tensors(root / "resumed_epoch_end" / "checkpoints" / "final.ckpt"))


@pytest.mark.slow
def test_num_workers_do_not_change_the_weights(runs):
    root, config, fit = runs
    # one epoch without validation (each worker start imports torch: seconds on 2 cores), against
    # the 0-worker run's epoch-end checkpoint
    fit("two_workers", "--data.num_workers=2", "--trainer.max_epochs=1", "--trainer.limit_val_batches=0")
    assert_same_tensors(trained_tensors(root / "straight" / "checkpoints" / "gsd-epoch=0-step=4.ckpt"),
                        trained_tensors(root / "two_workers" / "checkpoints" / "final.ckpt"))
