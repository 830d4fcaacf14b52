"""The callbacks every LightningCLI run carries: the final checkpoint (also after a crash), the
best adapter in the run's own ``checkpoints`` folder, one summary line of the data an epoch skipped,
and a progress bar that fits one 80-column line."""

from __future__ import annotations

import os
from pathlib import Path

from lightning.pytorch.callbacks import Callback, ModelCheckpoint, RichProgressBar
from lightning.pytorch.utilities import rank_zero_info

from mirage_gsd.console import progress_metrics

__all__ = ["BadDataReport", "FinalCheckpoint", "QuietProgressBar", "RunCheckpoint"]


class FinalCheckpoint(Callback):
    """Write ``<default_root_dir>/checkpoints/final.ckpt`` when fit ends or is interrupted.

    ModelCheckpoint keeps the best validation adapter; this keeps the last state too, also under
    ``fast_dev_run`` (where Lightning writes nothing) and after a crash or Ctrl-C.
    """

    def _save(self, trainer) -> None:
        path = Path(trainer.default_root_dir) / "checkpoints" / "final.ckpt"
        trainer.save_checkpoint(path, weights_only=False)  # the full state: fit resumes from it exactly
        rank_zero_info(f"saved {path}")

    def on_fit_end(self, trainer, pl_module) -> None:
        self._save(trainer)

    def on_exception(self, trainer, pl_module, exception) -> None:
        if trainer.state.fn == "fit" and trainer.global_step > 0:
            self._save(trainer)


class RunCheckpoint(ModelCheckpoint):
    """ModelCheckpoint writing to ``<default_root_dir>/checkpoints`` unless ``dirpath`` is set: the
    best, last and final adapters of a run in one folder (not also ``lightning_logs/version_N/``)."""

    def setup(self, trainer, pl_module, stage: str) -> None:
        if self.dirpath is None:
            self.dirpath = os.path.realpath(os.path.join(trainer.default_root_dir, "checkpoints"))
        super().setup(trainer, pl_module, stage)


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


class QuietProgressBar(RichProgressBar):
    """Rich progress bar with short metric names and scores as the tables print them (CCS x1e-4)."""

    def get_metrics(self, trainer, pl_module):
        return progress_metrics(super().get_metrics(trainer, pl_module))

    def _get_train_description(self, current_epoch: int) -> str:
        # a step-bounded run (max_epochs=-1, as world-study fits) has no last epoch to show: "Epoch 0/-2" read as a bug
        if self.trainer.max_epochs is not None and self.trainer.max_epochs < 0:
            return f"{f'Epoch {current_epoch}':{len(self.validation_description)}}"
        return super()._get_train_description(current_epoch)

    def configure_columns(self, trainer) -> list:
        # a 10-cell bar and elapsed time only, so "Epoch 2/2 ... loss DCS CCS" fits one 80-column line
        from lightning.pytorch.callbacks.progress.rich_progress import BatchesProcessedColumn, CustomBarColumn
        from rich.progress import TextColumn, TimeElapsedColumn

        return [
            TextColumn("[progress.description]{task.description}"),
            CustomBarColumn(bar_width=10, complete_style=self.theme.progress_bar,
                            finished_style=self.theme.progress_bar_finished, pulse_style=self.theme.progress_bar_pulse),
            BatchesProcessedColumn(style=self.theme.batch_progress),
            TimeElapsedColumn(),
        ]
