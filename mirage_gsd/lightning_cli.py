"""LightningCLI for ``fit``, ``validate``, ``test`` and ``predict``.

Configs inject the backbone, LoRA settings, loss weights, optimizer and data (``class_path`` /
``init_args``); an ablation is a YAML file. Defaults that reproduce the paper: AdamW 1e-4 with
weight decay 0.01 (the module's default optimizer), gradient clipping at 1.0, one epoch, a rich
progress bar and the best checkpoint chosen on the validation split's student DCS.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from lightning.pytorch.callbacks import Callback, ModelCheckpoint, RichProgressBar
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.utilities import rank_zero_info

from mirage_gsd.console import install_noise_filters, progress_metrics, verbose
from mirage_gsd.data.datamodule import MirageDataModule
from mirage_gsd.module import GSDModule
from mirage_gsd.predict import PredictionWriter, check_output_folder, resolve_images


class FinalCheckpoint(Callback):
    """Write ``<default_root_dir>/checkpoints/final.ckpt`` when fit ends or is interrupted.

    ModelCheckpoint keeps the best validation adapter; this keeps the last state too, also under
    ``fast_dev_run`` (where Lightning writes nothing) and after a crash or Ctrl-C.
    """

    def _save(self, trainer) -> None:
        path = Path(trainer.default_root_dir) / "checkpoints" / "final.ckpt"
        trainer.save_checkpoint(path)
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


class QuietProgressBar(RichProgressBar):
    """Rich progress bar with short metric names and scores as the tables print them (CCS x1e-4)."""

    def get_metrics(self, trainer, pl_module):
        return progress_metrics(super().get_metrics(trainer, pl_module))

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


class MirageCLI(LightningCLI):
    def add_arguments_to_parser(self, parser) -> None:
        # the best adapter is chosen on the validation split, never on a training batch
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")
        # --writer.out / --writer.who: inert outside `predict` (it only hooks prediction batches)
        parser.add_lightning_class_args(PredictionWriter, "writer")
        parser.set_defaults(
            {
                "checkpoint.monitor": "val/student/dcs",
                "checkpoint.mode": "min",
                "checkpoint.filename": "gsd-{epoch}-{step}",
                "checkpoint.save_last": True,
                "checkpoint.save_top_k": 1,
                "trainer.max_epochs": 1,
                "trainer.gradient_clip_val": 1.0,
                # the 4:1 batch sampler shards by rank itself
                "trainer.use_distributed_sampler": False,
            }
        )

    def before_instantiate_classes(self) -> None:
        if self.subcommand == "predict":
            config = self.config["predict"]
            # a bad --writer.out or --data.predict_root fails before the model loads
            check_output_folder(config["writer"]["out"])
            if config["data"].get("predict_root") is not None:
                resolve_images(config["data"]["predict_root"])
            # predicting writes depth maps only: no lightning_logs/version_N, no config.yaml
            config["trainer"]["logger"] = False
            self.save_config_callback = None

    def validate(self, model, datamodule=None, **kwargs):
        """``trainer.validate`` without Lightning's metric table (ours is printed), unless --verbose."""
        return self.trainer.validate(model, datamodule=datamodule, **{**kwargs, "verbose": verbose()})

    def test(self, model, datamodule=None, **kwargs):
        """``trainer.test`` without Lightning's metric table (ours is printed), unless --verbose."""
        return self.trainer.test(model, datamodule=datamodule, **{**kwargs, "verbose": verbose()})

    def predict(self, model, datamodule=None, return_predictions=None, **kwargs):
        """``trainer.predict`` keeping no predictions in memory unless asked: the writer has the files."""
        return self.trainer.predict(model, datamodule=datamodule, return_predictions=bool(return_predictions), **kwargs)


def run_lightning_cli(argv: list[str]) -> MirageCLI:
    install_noise_filters()
    # LightningCLI warns when both `args` and sys.argv carry arguments; ours come only from `argv`
    saved, sys.argv = sys.argv, sys.argv[:1]
    try:
        return MirageCLI(
            GSDModule,
            MirageDataModule,
            args=argv,
            trainer_defaults={"callbacks": [QuietProgressBar(), FinalCheckpoint()]},
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )
    finally:
        sys.argv = saved
