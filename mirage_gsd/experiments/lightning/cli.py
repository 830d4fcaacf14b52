"""LightningCLI for ``fit``, ``validate``, ``test`` and ``predict``: :class:`MirageCLI` and
:func:`run_lightning_cli`.

Configs inject the backbone, LoRA settings, loss weights, optimizer and data (``class_path`` /
``init_args``); an ablation is a YAML file. The model and the data are chosen by class (LightningCLI's
subclass mode): a config without ``class_path`` builds GSD, ``GSDModule`` on ``MirageDataModule``; one
naming ``MaskModule`` and ``MaskDataModule`` trains the mirage mask (:mod:`.tasks`). Defaults that
reproduce the paper: AdamW 1e-4 with weight decay 0.01 (the module's default optimizer), gradient
clipping at 1.0, one epoch, a rich progress bar and the best checkpoint chosen on the validation
split's student DCS.

With ``--ckpt_path`` the checkpoint and the config meet by the rule of
:mod:`mirage_gsd.gsd.checkpoint_reconcile`: what the trained tensors depend on comes from the
checkpoint, a config that asks for something else is refused in one line naming both values, the
rest is the config's. The loss settings travel in the checkpoint's hyper-parameters.
A checkpoint's values are data: they are checked by :mod:`mirage_gsd.gsd.checkpoint_format` (no
``class_path`` but the GSD loss's, registered backbones only, known keys) before they meet the
config, and Lightning's own restore reads the file through the same checks
(:class:`~mirage_gsd.experiments.lightning.restore.CheckedCheckpointIO`).

Under DDP, Lightning relaunches ``python -m mirage_gsd`` once per extra rank with ``sys.argv``:
:func:`run_lightning_cli` puts the user's arguments there for the run.
"""

from __future__ import annotations

import sys
from pathlib import Path

from jsonargparse import Namespace
from lightning.pytorch.callbacks import ProgressBar
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.plugins.io import TorchCheckpointIO

from mirage_gsd.callbacks.mask_pictures import MaskPictures
from mirage_gsd.callbacks.predict_writer import PredictionWriter, check_output_folder
from mirage_gsd.callbacks.progress import LoopProgressLines, QuietProgressBar
from mirage_gsd.callbacks.run import (
    BadDataReport,
    FinalCheckpoint,
    RunCheckpoint,
    StopAtStepEnd,
)
from mirage_gsd.callbacks.second_order_plot import SecondOrderPlot
from mirage_gsd.callbacks.val_images import ValidationImages
from mirage_gsd.console import install_noise_filters, verbose
from mirage_gsd.experiments.lightning.parsing import one_line_parse_error, parser_kwargs
from mirage_gsd.experiments.lightning.restore import CheckedCheckpointIO, restore_errors_in_one_line
from mirage_gsd.experiments.lightning.run_folder import keep_finished_run
from mirage_gsd.experiments.lightning.tasks import TASK_DEFAULTS, retired_task_key, task_of
from mirage_gsd.gsd.checkpoint_format import (
    is_mask_checkpoint,
    loss_for_checkpoint,
    read_hparams,
    read_mask_hparams,
    read_task_hparams,
)
from mirage_gsd.gsd.checkpoint_reconcile import reconcile_checkpoint
from mirage_gsd.gsd.data.datamodule import MirageDataModule
from mirage_gsd.gsd.mask.module import MaskModule
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.io import (
    check_writable_folder,
    read_checkpoint,
    resolve_images,
    trust_checkpoints,
    unsafe_checkpoint,
)
from mirage_gsd.threads import check_device

#: how a refusal names each task's checkpoints
TASK_NAMES = {"gsd": "GSD", "mask": "mirage mask"}
#: the options that print and exit while parsing (argparse's help, jsonargparse's --print_config[=flags])
HELP_FLAGS = ("-h", "--help")
PRINT_CONFIG = "--print_config"
#: how jsonargparse begins the paragraph it wraps around an error of a Union type's class
UNION_ERROR = "Does not validate against any of the Union subtypes"


class MirageCLI(LightningCLI):
    """LightningCLI with the model and the data chosen by class, GSD's the defaults (module docstring)."""

    def __init__(self, read_checkpoints: dict[str, dict] | None = None, **kwargs):
        """LightningCLI's keyword arguments but the model and data classes, which are any
        ``LightningModule`` and any ``MirageDataModule`` (:mod:`.tasks` keeps the two pairs it runs);
        ``read_checkpoints``: checkpoints already read and checked, by the path the command line gave
        (see :func:`read_command_line_checkpoint`)."""
        self._read_checkpoints = dict(read_checkpoints or {})
        self.task: str | None = None
        given = kwargs.get("args")
        given = sys.argv[1:] if given is None else given
        named = given[0] if isinstance(given, (list, tuple)) and given else None
        every = LightningCLI.subcommands()
        self._subcommands = {named: every[named]} if named in every else every
        # the options of a subcommand that gets no parser would reach the main parser
        kwargs["parser_kwargs"] = {key: value for key, value in (kwargs.get("parser_kwargs") or {}).items()
                                   if key not in every or key in self._subcommands}
        super().__init__(None, MirageDataModule, subclass_mode_model=True, subclass_mode_data=True, **kwargs)

    def subcommands(self) -> dict[str, set[str]]:
        """Lightning's subcommands, cut to the one this run names: a parser of every Trainer,
        model, data and callback option for each of the four took most of a command's start."""
        return self._subcommands

    def add_arguments_to_parser(self, parser) -> None:
        # the best adapter is chosen on the validation split, never on a training batch
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")
        # --writer.out / --writer.who: inert outside `predict` (it only hooks prediction batches)
        parser.add_lightning_class_args(PredictionWriter, "writer")
        parser.add_argument("--overwrite_run", type=bool, default=False,
                            help="fit: replace the finished run in trainer.default_root_dir (its checkpoints/*.ckpt); "
                                 "without it a fit into a folder holding checkpoints/final.ckpt is refused unless it "
                                 "resumes that folder's own checkpoint (a fast_dev_run try-out's is replaced)")
        # teacher vs student pictures of the first validation instances; --val_images.count=0 turns them off
        parser.add_lightning_class_args(ValidationImages, "val_images")
        parser.set_defaults(
            {
                # a config without class_path builds GSD (the mask's are set when a config names its classes)
                **TASK_DEFAULTS["gsd"],
                "checkpoint.save_last": True,
                "checkpoint.save_top_k": 1,
                "trainer.max_epochs": 1,
                "trainer.gradient_clip_val": 1.0,
                # the 4:1 batch sampler shards by rank itself
                "trainer.use_distributed_sampler": False,
                # evaluation under no_grad, not inference_mode: a backbone's cached tensors made during a
                # validation (BEiT's relative-position index in ZoeDepth) stay usable by the next training step
                "trainer.inference_mode": False,
            }
        )

    def parse_arguments(self, parser, args) -> None:
        """Parse as LightningCLI does, with the defaults of the task the parsed model class names
        (:mod:`.tasks`): a command line whose model is not GSD's is parsed again with its task's
        defaults, its own options winning as ever. The first parse prints nothing: ``--help`` and
        ``--print_config`` are left to the parse with the task's defaults (or to the plain parse, when
        the first one fails). A bad flag is one line naming it and its closest valid spelling (not
        argparse's usage dump of every option); abbreviations are never expanded."""
        if isinstance(args, (dict, Namespace)):  # LightningCLI's Python-side form: nothing prints
            self.config = parser.parse_object(args)
            self.task = self._task_of_config()
            return
        args = list(sys.argv[1:] if args is None else args)
        quiet = [arg for arg in args if not (arg in HELP_FLAGS or arg == PRINT_CONFIG or arg.startswith(f"{PRINT_CONFIG}="))]
        try:
            self._parse(parser, quiet)
            self.task = self._task_of_config()
        except ValueError:
            if len(quiet) == len(args):
                raise
            self._parse(parser, args)  # the help or the printed config, with GSD's defaults
            raise
        if self.task != "gsd":
            subcommand = self.config.get("subcommand")
            (self._subcommand_parsers[subcommand] if subcommand else parser).set_defaults(TASK_DEFAULTS[self.task])
        if self.task != "gsd" or len(quiet) != len(args):
            self._parse(parser, args)
            self.task = self._task_of_config()

    def _parse(self, parser, args: list[str]) -> None:
        import argparse

        try:
            self.config = parser.parse_args(args)
        except argparse.ArgumentError as error:
            raise ValueError(retired_task_key(args) or one_line_parse_error(parser, str(error))) from None

    def _task_of_config(self) -> str:
        subcommand = self.config.get("subcommand")
        return task_of(self.config[subcommand] if subcommand else self.config)

    def _parse_ckpt_path(self) -> None:
        """Merge ``--ckpt_path``'s hyper-parameters into the config by the module docstring's rule
        (Lightning's own version lets the checkpoint override every model option silently). A mask
        checkpoint's settings are its own tensors and buffers: checked, nothing to merge; a checkpoint
        of the other task than the config's model is refused in one line."""
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        ckpt_path = self.config[subcommand].get("ckpt_path")
        if not ckpt_path:
            return
        # popped: a run does not hold a second copy of the file's tensors while it trains
        checkpoint = self._read_checkpoints.pop(str(ckpt_path), None) or read_checkpoint(ckpt_path, option="ckpt_path")
        saved_task = "mask" if is_mask_checkpoint(checkpoint) else "gsd"
        if saved_task != self.task:
            model = self.config[subcommand].model.class_path
            raise ValueError(f"ckpt_path: {ckpt_path} is a {TASK_NAMES[saved_task]} checkpoint but the config's model is "
                             f"{model}; give the config it was trained with")
        if self.task == "mask":
            read_mask_hparams(checkpoint.get("hyper_parameters"), f"ckpt_path: {ckpt_path}")
            return
        # checked before any of it meets jsonargparse, which would import a class_path it names
        hparams = read_hparams(checkpoint.get("hyper_parameters"), f"ckpt_path: {ckpt_path}")
        if not hparams:
            return
        defaults = self._subcommand_parsers[subcommand].get_defaults().model.init_args
        updates = reconcile_checkpoint(str(ckpt_path), hparams, self.config[subcommand].model.init_args, defaults)
        if updates:
            self.config = self.parser.parse_object({subcommand: {"model": {"init_args": updates}}}, self.config)

    def before_instantiate_classes(self) -> None:
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        config = self.config[subcommand]
        if self.task == "mask" and subcommand == "predict":
            raise ValueError("predict: a mask config predicts through GSD: "
                             "python -m mirage_gsd predict --config GSD.yaml --model.mask MASK.ckpt ...")
        accelerator = config["trainer"].get("accelerator")
        if isinstance(accelerator, str):  # Lightning's own refusal is a MisconfigurationException traceback
            check_device(accelerator, "--trainer.accelerator")
        model = config.model.init_args
        if subcommand != "fit" and model.get("mask") and not model.get("repair") and not config.get("ckpt_path"):
            # the gated student of an untrained student is the teacher under another name
            raise ValueError(f"{subcommand}: --model.mask gates a trained student: give its checkpoint (--ckpt_path "
                             "CKPT), or --model.repair plane, which repairs the teacher inside the mask and needs none")
        if subcommand == "predict":
            # predict's network, given once: the writer's choice is the module's (the model class is
            # the config's, so this is not a parser link, which every model class would have to take)
            who = model.get("predict_who")
            if who not in (None, "student", config["writer"]["who"]):
                raise ValueError(f"model.predict_who: {who!r} is set by --writer.who (the sidecars name the network)")
            model["predict_who"] = config["writer"]["who"]
            # a bad --writer.out or --data.predict_root fails before the model loads
            check_output_folder(config["writer"]["out"])
            if config["data"].get("predict_root") is not None:
                resolve_images(config["data"]["predict_root"])
            # predicting writes depth maps only: no lightning_logs/version_N, no config.yaml
            config["trainer"]["logger"] = False
            self.save_config_callback = None
            return
        root = check_writable_folder(config.trainer.get("default_root_dir") or Path.cwd(), "trainer.default_root_dir")
        if subcommand == "fit":
            keep_finished_run(root, config.get("ckpt_path"), overwrite=bool(config.get("overwrite_run")))
        if model.get("results_dir"):
            check_writable_folder(model.results_dir, "model.results_dir")

    def instantiate_classes(self) -> None:
        """LightningCLI's, with a model's or data module's own refusal (its ``__init__``'s one line)
        raised as itself: jsonargparse wraps an error in a class of a Union type (subclass mode) in a
        paragraph on every subtype."""
        try:
            super().instantiate_classes()
        except ValueError as error:
            cause = error
            while str(cause).startswith(UNION_ERROR) and isinstance(cause.__cause__, (ValueError, KeyError, OSError)):
                cause = cause.__cause__
            if cause is error:
                raise
            raise cause from None

    def after_instantiate_classes(self) -> None:
        super().after_instantiate_classes()
        subcommand = self.config.get("subcommand")
        if subcommand and isinstance(self.model, GSDModule):
            # the loss settings travel in the checkpoint: `test` rebuilds the gate the adapters were trained with
            self.model.hparams["loss"] = loss_for_checkpoint(self.config[subcommand].model.init_args.get("loss"))

    def _restore_safely(self, run, **kwargs):
        """Run a trainer method with Lightning's checkpoint restore limited to ``weights_only``
        (tensors, plain values, the project's allow-listed classes) unless the user trusts the file;
        a refusal there is the same one line as :func:`mirage_gsd.io.read_checkpoint`'s."""
        import pickle

        trusted = trust_checkpoints()
        if kwargs.pop("weights_only", None) is False and not trusted:  # Lightning's own subcommand flag
            raise ValueError("--weights_only=false: the opt-in for every checkpoint reader is "
                             "python -m mirage_gsd --trust-checkpoint <command> ...")
        try:
            return run(**kwargs, weights_only=not trusted)
        except pickle.UnpicklingError as error:
            if trusted or not kwargs.get("ckpt_path"):
                raise
            raise unsafe_checkpoint(f"ckpt_path: {kwargs['ckpt_path']}", error) from None
        except SystemExit as stop:
            # Lightning ends its Ctrl-C path (callbacks' on_exception, teardown) in sys.exit(1): the interrupt
            # goes on instead, so that the command exits 130/143 and the demo does not go on to test
            if isinstance(stop.__context__, KeyboardInterrupt):
                raise stop.__context__ from None
            raise

    def fit(self, model, datamodule=None, **kwargs):
        """``trainer.fit``; a ``--ckpt_path`` to resume from is restored with ``weights_only``."""
        return self._restore_safely(self.trainer.fit, model=model, datamodule=datamodule, **kwargs)

    def _instantiate_trainer(self, config: dict, callbacks: list):
        """The trainer, without the project's progress bar when ``--trainer.enable_progress_bar=false``
        (Lightning refuses a progress-bar callback then); a mask run draws the mask's own pictures
        at each validation."""
        if isinstance(self.model, MaskModule):
            callbacks = [*callbacks, MaskPictures()]
        if config.get("enable_progress_bar") is False:  # nor its plain lines for a log
            defaults = self.trainer_defaults.get("callbacks", [])
            self.trainer_defaults = {**self.trainer_defaults, "callbacks": [
                c for c in defaults if not isinstance(c, (ProgressBar, LoopProgressLines))]}
        trainer = super()._instantiate_trainer(config, callbacks)
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:  # a plugin the config chose is kept
            trainer.strategy.checkpoint_io = CheckedCheckpointIO()
        restore_errors_in_one_line(trainer)
        return trainer

    def validate(self, model, datamodule=None, **kwargs):
        """``trainer.validate`` without Lightning's metric table (ours is printed), unless --verbose."""
        return self._restore_safely(self.trainer.validate, model=model, datamodule=datamodule,
                                    **{**kwargs, "verbose": verbose()})

    def test(self, model, datamodule=None, **kwargs):
        """``trainer.test`` without Lightning's metric table (ours is printed), unless --verbose."""
        return self._restore_safely(self.trainer.test, model=model, datamodule=datamodule,
                                    **{**kwargs, "verbose": verbose()})

    def predict(self, model, datamodule=None, return_predictions=None, **kwargs):
        """``trainer.predict`` keeping no predictions in memory unless asked: the writer has the files.
        A run that wrote no depth map at all is a failure (one line, exit 2), not a success."""
        result = self._restore_safely(self.trainer.predict, model=model, datamodule=datamodule,
                                      return_predictions=bool(return_predictions), **kwargs)
        writers = [c for c in self.trainer.callbacks if isinstance(c, PredictionWriter)]
        if writers:
            import torch

            # every rank's count: under DDP rank zero's own shard may hold no photo at all
            counts = torch.tensor([sum(w.written for w in writers), sum(len(w.skipped) for w in writers)])
            written, skipped = (int(v) for v in self.trainer.strategy.reduce(counts, reduce_op="sum"))
            if written == 0:
                raise ValueError(f"predict: no depth map written ({skipped} photo(s) skipped, each named above)")
        return result


def read_command_line_checkpoint(argv: list[str]) -> dict[str, dict]:
    """``{path: checkpoint}`` for the ``--ckpt_path`` of a command line, read and its
    hyper-parameters checked by its own task's format before LightningCLI builds its parser: a file
    the checkpoint format refuses is refused at once, with the message the parsed config would give.

    Nothing when the command line names no file, or when a ``--config`` after the last
    ``--ckpt_path`` may replace it: a ``ckpt_path`` from a config is read once the config is parsed.
    """
    path, after = None, False
    for k, arg in enumerate(argv):
        if arg == "--ckpt_path" and k + 1 < len(argv):
            path, after = argv[k + 1], False
        elif arg.startswith("--ckpt_path="):
            path, after = arg.split("=", 1)[1], False
        elif arg == "--config" or arg.startswith("--config="):
            after = True
    if not path or after or path in ("null", "None"):
        return {}
    checkpoint = read_checkpoint(path, option="ckpt_path")
    read_task_hparams(checkpoint, f"ckpt_path: {path}")
    return {path: checkpoint}


def run_lightning_cli(argv: list[str]) -> MirageCLI:
    """Run one LightningCLI subcommand with ``argv`` (``["fit", "--config", ...]``).

    ``sys.argv`` holds ``argv`` for the run: Lightning's DDP launcher starts the other ranks as
    ``python -m mirage_gsd`` with ``sys.argv[1:]``, and LightningCLI then reads only that.
    """
    install_noise_filters()
    saved, sys.argv = sys.argv, [sys.argv[0], *argv]
    try:
        checked = read_command_line_checkpoint(argv)
        return MirageCLI(
            # the stop first: a signal is held from the first batch-start hook to the first batch-end hook
            trainer_defaults={"callbacks": [StopAtStepEnd(), QuietProgressBar(), LoopProgressLines(), FinalCheckpoint(),
                                            BadDataReport(), SecondOrderPlot()]},
            save_config_kwargs={"overwrite": True},
            parser_kwargs=parser_kwargs(),
            auto_configure_optimizers=False,
            read_checkpoints=checked,
        )
    finally:
        sys.argv = saved
