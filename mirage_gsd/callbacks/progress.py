"""A run's progress: a rich bar that fits one 80-column line on a terminal, and plain lines every
30 s or so where stdout is a log file."""

from __future__ import annotations

from lightning.pytorch.callbacks import Callback, RichProgressBar

from mirage_gsd.console import ProgressLines, progress_metrics

__all__ = ["LoopProgressLines", "QuietProgressBar"]


class QuietProgressBar(RichProgressBar):
    """Rich progress bar with short metric names and scores as the tables print them (CCS x1e-4)."""

    def get_metrics(self, trainer, pl_module):
        return progress_metrics(super().get_metrics(trainer, pl_module))

    def _get_train_description(self, current_epoch: int) -> str:
        # counted from 1, as a reader counts: Lightning's "Epoch 0/0" for a one-epoch fit read as nothing done;
        # a step-bounded run (max_epochs=-1, as world-study fits) has no last epoch to show ("Epoch 0/-2")
        description = f"Epoch {current_epoch + 1}"
        if self.trainer.max_epochs is not None and self.trainer.max_epochs > 0:
            description += f"/{self.trainer.max_epochs}"
        return f"{description:{len(self.validation_description)}}"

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


def _batch_count(count) -> int | None:
    """Lightning's batch count (a number, or one per dataloader), None where unknown (inf)."""
    total = sum(count) if isinstance(count, (list, tuple)) else count
    return int(total) if total is not None and total != float("inf") else None


class LoopProgressLines(Callback):
    """Plain progress lines of the fit, validate, test and predict loops when stdout is not a
    terminal (a log file: the rich bar shows only at the end there), one at most every
    ``MIRAGE_PROGRESS_SECONDS`` (30 s by default) per loop: ``fit: epoch 1/1: 40/77 (52%), 95 s,
    about 1.5 min left, step 40/200, loss 0.512, DCS 9.12``. On a terminal it writes nothing."""

    def __init__(self, seconds: float | None = None):
        self.seconds = seconds
        self._train: ProgressLines | None = None
        self._eval: ProgressLines | None = None

    def _lines(self, what: str, total) -> ProgressLines:
        return ProgressLines(what, _batch_count(total), self.seconds)

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._train = None
        if trainer.is_global_zero:  # one rank speaks under DDP
            epochs = f"/{trainer.max_epochs}" if trainer.max_epochs and trainer.max_epochs > 0 else ""
            self._train = self._lines(f"fit: epoch {trainer.current_epoch + 1}{epochs}", trainer.num_training_batches)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        if self._train is None:
            return
        steps = f"step {trainer.global_step}" + (f"/{trainer.max_steps}" if trainer.max_steps and trainer.max_steps > 0 else "")
        shown = progress_metrics(trainer.progress_bar_metrics)
        self._train.update(batch_idx + 1, extra=", ".join([steps, *(f"{k} {v}" for k, v in shown.items())]))

    def _eval_start(self, trainer, what: str, total) -> None:
        self._eval = None if trainer.sanity_checking or not trainer.is_global_zero else self._lines(what, total)

    def _eval_batch(self) -> None:
        if self._eval is not None:
            self._eval.advance()

    def on_validation_epoch_start(self, trainer, pl_module) -> None:
        self._eval_start(trainer, "fit: validation" if trainer.state.fn == "fit" else "validate", trainer.num_val_batches)

    def on_validation_batch_end(self, *args, **kwargs) -> None:
        self._eval_batch()

    def on_test_epoch_start(self, trainer, pl_module) -> None:
        self._eval_start(trainer, "test", trainer.num_test_batches)

    def on_test_batch_end(self, *args, **kwargs) -> None:
        self._eval_batch()

    def on_predict_epoch_start(self, trainer, pl_module) -> None:
        self._eval_start(trainer, "predict", trainer.num_predict_batches)

    def on_predict_batch_end(self, *args, **kwargs) -> None:
        self._eval_batch()
