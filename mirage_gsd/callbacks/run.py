"""The callbacks every LightningCLI run carries: the final checkpoint (also after a crash or an
interrupt, saying which), the stop at a training step's end on Ctrl-C or SIGTERM, the best adapter
in the run's own ``checkpoints`` folder and one summary line of the data an epoch skipped (the
progress bar and lines are :mod:`mirage_gsd.callbacks.progress`)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.utilities import rank_zero_info

from mirage_gsd import interrupts

__all__ = ["BadDataReport", "FinalCheckpoint", "RunCheckpoint", "StopAtStepEnd", "fit_ended"]

#: how a fit ended, as its ``final.ckpt`` records it (Lightning's callback state ``FinalCheckpoint``)
FINISHED = "finished"


class FinalCheckpoint(Callback):
    """Write ``<default_root_dir>/checkpoints/final.ckpt`` when fit ends or is interrupted.

    ModelCheckpoint keeps the best validation adapter; this keeps the last state too, also under
    ``fast_dev_run`` (where Lightning writes nothing) and after a crash, Ctrl-C or SIGTERM. The file
    records how the fit ended (:func:`fit_ended`: ``"finished"``, the signal's name, or the error's
    type), so a later fit tells a finished run from one to resume.
    """

    def __init__(self):
        self._ended: str | None = None

    def state_dict(self) -> dict:
        return {"ended": self._ended}  # None in the checkpoints written while the fit runs

    def load_state_dict(self, state_dict: dict) -> None:
        self._ended = None  # a resumed fit runs again

    def _save(self, trainer, ended: str) -> Path:
        self._ended = ended
        path = Path(trainer.default_root_dir) / "checkpoints" / "final.ckpt"
        trainer.save_checkpoint(path, weights_only=False)  # the full state: fit resumes from it exactly
        rank_zero_info(f"saved {path}")
        return path

    def on_fit_end(self, trainer, pl_module) -> None:
        self._save(trainer, FINISHED)

    def on_exception(self, trainer, pl_module, exception) -> None:
        if trainer.state.fn == "fit" and trainer.global_step > 0:
            stop = interrupts.received()
            if stop is None and isinstance(exception, KeyboardInterrupt):  # raised by code, not by a signal
                stop = interrupts.receive(signal.SIGINT)
            path = self._save(trainer, stop.signal_name if stop is not None else type(exception).__name__)
            interrupts.saved(str(path), trainer.global_step)


def fit_ended(checkpoint: dict) -> str | None:
    """How the fit that wrote ``checkpoint`` ended, as :class:`FinalCheckpoint` recorded it:
    ``"finished"``, ``"SIGINT"``/``"SIGTERM"``, an error's type, or ``None`` (a checkpoint written
    while it ran, or by a version that did not record it)."""
    state = (checkpoint.get("callbacks") or {}).get(FinalCheckpoint.__qualname__)
    ended = state.get("ended") if isinstance(state, dict) else None
    return ended if isinstance(ended, str) else None


class StopAtStepEnd(Callback):
    """Ctrl-C or SIGTERM during a training step stops the fit at that step's end: the step and its
    optimizer update complete, so :class:`FinalCheckpoint` saves a step boundary and a resumed fit
    repeats the uninterrupted one (:mod:`mirage_gsd.interrupts` holds the signal meanwhile). One
    during the restore of ``--ckpt_path`` or the sanity check waits for the training to start.

    Under DDP a rank that stopped alone would leave the others waiting in a collective: the signal
    is held for the whole fit, validation included, and at every step's end the ranks agree whether
    any of them got one; then all stop there together.
    """

    def __init__(self):
        self._holding = False

    def _hold(self) -> None:
        if not self._holding:
            interrupts.hold()
            self._holding = True

    def _release(self, trainer) -> None:
        if not self._holding:
            return
        self._holding = False
        if trainer.world_size > 1:
            import torch

            stop = interrupts.received()
            signum = torch.tensor(stop.signum if stop is not None else 0, device=trainer.strategy.root_device)
            agreed = int(trainer.strategy.reduce(signum, reduce_op="max"))
            if agreed:
                interrupts.receive(agreed)
        interrupts.release()

    def on_fit_start(self, trainer, pl_module) -> None:
        # through the restore and the sanity check too: a stop there would save a half-restored state as final.ckpt
        self._hold()

    def on_train_start(self, trainer, pl_module) -> None:
        if trainer.world_size == 1:
            self._release(trainer)

    def on_train_batch_start(self, trainer, *args) -> None:
        self._hold()

    def on_train_batch_end(self, trainer, *args) -> None:
        self._release(trainer)
        if trainer.world_size > 1:
            self._hold()

    def on_train_end(self, trainer, pl_module) -> None:
        self._release(trainer)

    def on_exception(self, trainer, pl_module, exception) -> None:
        if self._holding:  # the step failed or was stopped otherwise: its own exception goes on
            self._holding = False
            interrupts.drop_hold()


class RunCheckpoint(ModelCheckpoint):
    """ModelCheckpoint writing to ``<default_root_dir>/checkpoints`` unless ``dirpath`` is set: the
    best, last and final adapters of a run in one folder (not also ``lightning_logs/version_N/``).

    A fit whose step budget ends before its first validation (``--trainer.max_steps`` under an
    epoch, as a short world-study budget) has no score to rank by: no "best" checkpoint is written
    (Lightning would save an unscored one under the best's name, after a warning the length of its
    metric list), and one line at the end says so; ``last.ckpt`` and ``final.ckpt`` hold the weights.
    A monitor that is still missing after a validation ran is a misnamed key: Lightning's error stands.
    """

    def setup(self, trainer, pl_module, stage: str) -> None:
        if self.dirpath is None:
            self.dirpath = os.path.realpath(os.path.join(trainer.default_root_dir, "checkpoints"))
        self._validated = self._unscored = False
        super().setup(trainer, pl_module, stage)

    def on_validation_end(self, trainer, pl_module) -> None:
        if not trainer.sanity_checking:
            self._validated = True
        super().on_validation_end(trainer, pl_module)

    def _save_topk_checkpoint(self, trainer, monitor_candidates: dict) -> None:
        if self.monitor is not None and self.monitor not in monitor_candidates and not self._validated:
            self._unscored = True
            return
        super()._save_topk_checkpoint(trainer, monitor_candidates)

    def on_fit_end(self, trainer, pl_module) -> None:
        if self._unscored and not self.best_model_path:
            rank_zero_info(f"checkpoint: the fit ended at step {trainer.global_step}, before its first validation: "
                           f"no best checkpoint on {self.monitor} (last.ckpt and final.ckpt hold the weights)")
        super().on_fit_end(trainer, pl_module)


class BadDataReport(Callback):
    """At each epoch's end, one summary line of the items the datamodule skipped (each was named once)."""

    def _summarize(self, trainer, stage: str) -> None:
        log = getattr(trainer.datamodule, "skip_log", None)
        if log is not None:
            log.summarize(stage, trainer.current_epoch)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._summarize(trainer, "train")

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if not trainer.sanity_checking:
            self._summarize(trainer, "val")

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        self._summarize(trainer, "test")
