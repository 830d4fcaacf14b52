"""A tiny run folder for the long-run tests (DDP, resume, bad data, precedence, user errors):
the shared fixture's 6 scenes with 3 crops each (an odd 3 test instances), 3 random negatives, a
random 0.16M-parameter dpt_dinov2 at 42x56, and helpers to run the CLI in-process or as
``python -m mirage_gsd`` (DDP ranks are relaunched that way)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml
from lightning.pytorch.callbacks import Callback

from _paths import split_benchmark

REPO = Path(__file__).resolve().parents[1]


def make_run_folder(root: Path, crops: int = 3, **data) -> Path:
    """Scenes, manifest, negatives and ``tiny.yaml`` under ``root``; returns the config path."""
    import shutil

    from mirage_gsd.scenes.instances import make_instances, write_manifest

    images, manifest = split_benchmark(root)
    write_manifest(make_instances(images, crops=crops, val_share=0.2, manifest_dir=root), manifest)
    negatives = root / "negatives"
    if negatives.exists():
        shutil.rmtree(negatives)
    negatives.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(negatives / f"street_{i}.png"), rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    config = {
        "seed_everything": 7,
        "model": {"backbone": "dpt_dinov2", "lora": {"r": 4, "alpha": 8}},
        "data": {
            "manifest": str(manifest),
            "negatives": [str(negatives)],
            "batch_size": 2,
            "full_size": [42, 56],
            "crop_size": [42, 56],
            "crops_per_scene": 1,
            "negative_ratio": 1,
            **data,
        },
        "trainer": {
            "accelerator": "cpu",
            "default_root_dir": str(root / "runs"),
            "enable_model_summary": False,
            "logger": False,
            "max_epochs": 1,
        },
    }
    path = root / "tiny.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def manifest_records(config: Path) -> list[dict]:
    manifest = Path(yaml.safe_load(config.read_text())["data"]["manifest"])
    return [json.loads(line) for line in manifest.read_text().splitlines() if line.strip()]


def run_module(args: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m mirage_gsd ARGS`` in a fresh process, one thread per process."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "mirage_gsd", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=str(REPO))


def start_module(args: list[str]) -> subprocess.Popen:
    """``python -m mirage_gsd ARGS`` started in a fresh process as :func:`run_module` runs it (``tests/``
    importable, for the callbacks here), stdout dropped, stderr piped; Ctrl-C reaches it live even in a
    suite started in the background (``conftest.py`` turns an inherited ignored SIGINT back on)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), env.get("PYTHONPATH", "")])
    return subprocess.Popen([sys.executable, "-m", "mirage_gsd", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=str(REPO))


def trained_tensors(checkpoint: Path) -> dict[str, torch.Tensor]:
    """The adapters and gate a checkpoint holds."""
    return torch.load(checkpoint, map_location="cpu", weights_only=True)["state_dict"]


def assert_same_tensors(first: dict[str, torch.Tensor], second: dict[str, torch.Tensor]) -> None:
    assert first.keys() == second.keys()
    assert first
    for key in first:
        assert torch.equal(first[key], second[key]), key



class SignalMidStep(Callback):
    """Sends ``signum`` (Ctrl-C by default) to this process in the middle of the training step that
    follows ``step`` optimizer steps, between its backward pass and its optimizer update. Refuses
    (AssertionError) where no handler of the project would catch it: it would end the test process."""

    def __init__(self, step: int, signum: int = 2):
        self.step, self.signum, self.sent = step, signum, False

    def on_before_optimizer_step(self, trainer, *args) -> None:
        import signal

        if trainer.global_step != self.step or self.sent:
            return
        handler = signal.getsignal(self.signum)
        assert callable(handler), f"no handler for {self.signum}: {handler}"
        assert handler is not signal.default_int_handler, f"no handler for {self.signum}: {handler}"
        self.sent = True
        os.kill(os.getpid(), self.signum)


class SignalInEvaluation(Callback):
    """Sends ``signum`` (SIGTERM by default) to this process at the first batch of a validation, test or
    predict loop that is not the sanity check; refuses where no handler of the project would catch it."""

    def __init__(self, signum: int = 15):
        self.signum, self.sent = signum, False

    def _send(self, trainer, *args) -> None:
        import signal

        if self.sent or trainer.sanity_checking:
            return
        handler = signal.getsignal(self.signum)
        assert callable(handler), f"no handler for {self.signum}: {handler}"
        assert handler is not signal.default_int_handler, f"no handler for {self.signum}: {handler}"
        self.sent = True
        os.kill(os.getpid(), self.signum)

    on_validation_batch_start = on_test_batch_start = on_predict_batch_start = _send


def one_line_error(args: list[str], capsys) -> str:
    """``python -m mirage_gsd ARGS`` in-process, expected to fail as a user error: exit 2, no
    traceback, exactly one ``error:`` line on stderr, which is returned."""
    import pytest

    from mirage_gsd.cli import main

    with pytest.raises(SystemExit) as stop:
        main(args)
    assert stop.value.code == 2, args
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err[-2000:]
    return errors[0]


class StepMarks(Callback):
    """Writes ``<rank> <pid> <global step>`` lines to ``out`` (one file per rank: ``out.<rank>``): a
    line at the training (or test) start and one after every step, then sleeps ``pause`` seconds after each
    step from ``slow_from`` on, so that a signal sent once ``out`` shows that step lands mid-run. A fit
    resumed from a checkpoint (``--ckpt_path``) is sent no signal: it marks its steps without pausing."""

    def __init__(self, out: str, slow_from: int = 2, pause: float = 0.5):
        self.out, self.slow_from, self.pause = out, slow_from, pause

    def _mark(self, trainer) -> None:
        with open(f"{self.out}.{trainer.global_rank}", "a") as handle:
            handle.write(f"{trainer.global_rank} {os.getpid()} {trainer.global_step}\n")

    def on_train_start(self, trainer, pl_module) -> None:
        self._mark(trainer)

    def on_test_start(self, trainer, pl_module) -> None:
        self._mark(trainer)  # which processes ran the ranks

    def on_train_batch_end(self, trainer, *args) -> None:
        self._mark(trainer)
        if trainer.global_step >= self.slow_from and trainer.ckpt_path is None:
            import time

            time.sleep(self.pause)


def read_marks(out: Path, rank: int = 0) -> list[tuple[int, int, int]]:
    """The ``(rank, pid, step)`` lines :class:`StepMarks` wrote for ``rank`` so far."""
    path = Path(f"{out}.{rank}")
    if not path.is_file():
        return []
    return [tuple(int(v) for v in line.split()) for line in path.read_text().splitlines() if line.count(" ") == 2]
