"""LightningCLI for ``fit``, ``validate``, ``test`` and ``predict``.

Configs inject the backbone, LoRA settings, loss weights, optimizer and data (``class_path`` /
``init_args``); an ablation is a YAML file. Defaults that reproduce the paper: AdamW 1e-4 with
weight decay 0.01 (the module's default optimizer), gradient clipping at 1.0, one epoch, a rich
progress bar and the best checkpoint chosen on the validation split's student DCS.

With ``--ckpt_path`` the checkpoint and the config meet by the rule of
:mod:`mirage_gsd.gsd.checkpoint_reconcile`: what the trained tensors depend on comes from the
checkpoint, a config that asks for something else is refused in one line naming both values, the
rest is the config's. The loss settings travel in the checkpoint's hyper-parameters.
A checkpoint's values are data: they are checked by :mod:`mirage_gsd.gsd.checkpoint_format` (no
``class_path`` but the GSD loss's, registered backbones only, known keys) before they meet the
config, and Lightning's own restore reads the file through the same checks
(:class:`CheckedCheckpointIO`).

Under DDP, Lightning relaunches ``python -m mirage_gsd`` once per extra rank with ``sys.argv``:
:func:`run_lightning_cli` puts the user's arguments there for the run.
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

from lightning.pytorch.callbacks import ProgressBar
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.plugins.io import TorchCheckpointIO

from mirage_gsd import interrupts
from mirage_gsd.callbacks.predict_writer import PredictionWriter, check_output_folder
from mirage_gsd.callbacks.progress import LoopProgressLines, QuietProgressBar
from mirage_gsd.callbacks.run import (
    FINISHED,
    BadDataReport,
    FinalCheckpoint,
    RunCheckpoint,
    StopAtStepEnd,
    fit_ended,
)
from mirage_gsd.callbacks.second_order_plot import SecondOrderPlot
from mirage_gsd.callbacks.val_images import ValidationImages
from mirage_gsd.console import install_noise_filters, verbose
from mirage_gsd.experiments.lightning.mask_cli import add_task_argument, mask_cli_class, task_of
from mirage_gsd.gsd.checkpoint_format import loss_for_checkpoint, read_hparams, read_task_hparams
from mirage_gsd.gsd.checkpoint_reconcile import reconcile_checkpoint
from mirage_gsd.gsd.data.datamodule import MirageDataModule
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.io import (
    check_writable_folder,
    read_checkpoint,
    resolve_images,
    trust_checkpoints,
    unsafe_checkpoint,
)
from mirage_gsd.threads import check_device


class CheckedCheckpointIO(TorchCheckpointIO):
    """Lightning's own ``--ckpt_path`` restore reads the file as every other reader does: through
    :func:`mirage_gsd.io.read_checkpoint` (``weights_only`` unless trusted, the structure budget, one
    line for a bad file) and :func:`~mirage_gsd.gsd.checkpoint_format.read_hparams`."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict:
        from mirage_gsd import io

        checkpoint = io.read_checkpoint(path, option="ckpt_path", trust=None if weights_only is None else not weights_only)
        read_task_hparams(checkpoint, f"ckpt_path: {path}")
        return checkpoint

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        with interrupts.held():  # Ctrl-C waits for the file to be whole: half a checkpoint would pass for one
            super().save_checkpoint(checkpoint, path, storage_options)


def _restore_errors_in_one_line(trainer) -> None:
    """Whatever Lightning's restore meets in a malformed checkpoint (loop or optimizer state of the
    wrong shape, a missing version key) becomes one line naming the file: the connector's two
    restore steps are wrapped on this trainer; errors of the run after the restore are untouched."""
    import functools

    connector = getattr(trainer, "_checkpoint_connector", None)
    for name in ("_restore_modules_and_callbacks", "restore_training_state"):
        step = getattr(connector, name, None)
        if step is None:
            continue

        @functools.wraps(step)
        def checked(*args, _step=step, **kwargs):
            try:
                return _step(*args, **kwargs)
            except Exception as error:  # noqa: BLE001 - any failure here is the file's
                path = connector._ckpt_path
                text = " ".join(str(error.args[0] if isinstance(error, KeyError) and error.args else error).split())
                if path is None or (isinstance(error, (ValueError, KeyError)) and text.startswith("ckpt_path:")):
                    raise  # not a checkpoint restore, or already the project's one line naming the file
                raise ValueError(f"ckpt_path: {path}: cannot be restored ({type(error).__name__}: {text[:160]})") from None

        setattr(connector, name, checked)


#: ``--ckpt_path`` values Lightning resolves inside the run's own folder
LIGHTNING_CKPT_NAMES = ("last", "best", "hpc", "registry")


def _resumes_own_run(root: Path, ckpt_path: str | None) -> bool:
    """Whether ``--ckpt_path`` continues the run of the folder ``root`` (a file inside it, or a name
    Lightning looks up there), not another run's checkpoint."""
    if not ckpt_path:
        return False
    if str(ckpt_path) in LIGHTNING_CKPT_NAMES:
        return True
    return Path(root).resolve() in Path(ckpt_path).resolve().parents


def final_state(final: Path) -> dict:
    """What a run's ``final.ckpt`` says of its fit: ``ended`` (:func:`~mirage_gsd.callbacks.run.fit_ended`:
    ``"finished"``, the signal or error that stopped it, ``None`` when not recorded), ``step`` and
    ``try_out`` (written by a ``fast_dev_run``: a smoke test of the set-up, not a run worth keeping);
    ``{}`` when it cannot be read."""
    try:
        checkpoint = read_checkpoint(final)
    except (OSError, ValueError):
        return {}  # unreadable: kept, the user decides
    return {"ended": fit_ended(checkpoint), "step": checkpoint.get("global_step"),
            "try_out": bool(checkpoint.get("mirage_gsd", {}).get("fast_dev_run"))}


def _keep_finished_run(root: Path, ckpt_path: str | None, overwrite: bool) -> None:
    """A fit into a folder that holds a run (``checkpoints/final.ckpt``) is refused in one line
    unless it resumes that run (``--ckpt_path`` to a checkpoint of that folder: another run's
    checkpoint would replace this one's ``final.ckpt``) or ``--overwrite_run=true`` replaces it.
    The line says whether the run finished or was stopped (Ctrl-C, SIGTERM, an error) and how to
    resume the latter.

    A ``fast_dev_run`` try-out (one batch, docs/plugins.md's plugin check) leaves a ``final.ckpt`` marked
    as such: the next fit replaces it without a flag, so a try-out can be repeated, while a trained
    run stays protected from a try-out too. When a run is replaced, its checkpoints go first
    (Lightning would write ``last-v1.ckpt`` beside them)."""
    checkpoints = root / "checkpoints"
    final = checkpoints / "final.ckpt"
    if not final.is_file() or _resumes_own_run(root, ckpt_path):
        return
    state = final_state(final)
    if not overwrite and not state.get("try_out"):
        other = f" (--ckpt_path {ckpt_path} is another run's checkpoint)" if ckpt_path else ""
        ended = state.get("ended")
        if ended not in (None, FINISHED):
            raise ValueError(f"trainer.default_root_dir: {root} holds a run stopped by {ended} after step "
                             f"{state.get('step')} ({final}){other}; resume it with --ckpt_path {final}, pick another "
                             "--trainer.default_root_dir, or replace it with --overwrite_run=true")
        raise ValueError(f"trainer.default_root_dir: {root} holds a finished run ({final}){other}; "
                         "pick another --trainer.default_root_dir, resume it with --ckpt_path to its own "
                         "checkpoints, or replace it with --overwrite_run=true")
    for old in checkpoints.glob("*.ckpt"):
        old.unlink()


class MirageCLI(LightningCLI):
    def __init__(self, *args, read_checkpoints: dict[str, dict] | None = None, **kwargs):
        """LightningCLI's arguments; ``read_checkpoints``: checkpoints already read and checked, by
        the path the command line gave (see :func:`read_command_line_checkpoint`)."""
        self._read_checkpoints = dict(read_checkpoints or {})
        given = kwargs.get("args")
        given = sys.argv[1:] if given is None else given
        named = given[0] if isinstance(given, (list, tuple)) and given else None
        every = LightningCLI.subcommands()
        self._subcommands = {named: every[named]} if named in every else every
        # the options of a subcommand that gets no parser would reach the main parser
        kwargs["parser_kwargs"] = {key: value for key, value in (kwargs.get("parser_kwargs") or {}).items()
                                   if key not in every or key in self._subcommands}
        super().__init__(*args, **kwargs)

    def subcommands(self) -> dict[str, set[str]]:
        """Lightning's subcommands, cut to the one this run names: a parser of every Trainer,
        model, data and callback option for each of the four took most of a command's start."""
        return self._subcommands

    def add_arguments_to_parser(self, parser) -> None:
        # the best adapter is chosen on the validation split, never on a training batch
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")
        # --writer.out / --writer.who: inert outside `predict` (it only hooks prediction batches)
        parser.add_lightning_class_args(PredictionWriter, "writer")
        if issubclass(self.model_class, GSDModule):  # predict's network, given once: the writer's choice is the module's
            parser.link_arguments("writer.who", "model.predict_who", apply_on="parse")
        parser.add_argument("--overwrite_run", type=bool, default=False,
                            help="fit: replace the finished run in trainer.default_root_dir (its checkpoints/*.ckpt); "
                                 "without it a fit into a folder holding checkpoints/final.ckpt is refused unless it "
                                 "resumes that folder's own checkpoint (a fast_dev_run try-out's is replaced)")
        # teacher vs student pictures of the first validation instances; --val_images.count=0 turns them off
        parser.add_lightning_class_args(ValidationImages, "val_images")
        add_task_argument(parser)  # `task: mask` trains the mirage mask instead (experiments/mask_cli.py)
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
                # evaluation under no_grad, not inference_mode: a backbone's cached tensors made during a
                # validation (BEiT's relative-position index in ZoeDepth) stay usable by the next training step
                "trainer.inference_mode": False,
            }
        )

    def parse_arguments(self, parser, args) -> None:
        """Parse as LightningCLI does; a bad flag is one line naming it and its closest valid
        spelling (not argparse's usage dump of every option), abbreviations are never expanded."""
        import argparse

        try:
            super().parse_arguments(parser, args)
        except argparse.ArgumentError as error:
            raise ValueError(_one_line_parse_error(parser, str(error))) from None

    def _parse_ckpt_path(self) -> None:
        """Merge ``--ckpt_path``'s hyper-parameters into the config by the module docstring's rule
        (Lightning's own version lets the checkpoint override every model option silently)."""
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        ckpt_path = self.config[subcommand].get("ckpt_path")
        if not ckpt_path:
            return
        # popped: a run does not hold a second copy of the file's tensors while it trains
        checkpoint = self._read_checkpoints.pop(str(ckpt_path), None) or read_checkpoint(ckpt_path, option="ckpt_path")
        # checked before any of it meets jsonargparse, which would import a class_path it names
        hparams = read_hparams(checkpoint.get("hyper_parameters"), f"ckpt_path: {ckpt_path}")
        if not hparams:
            return
        defaults = self._subcommand_parsers[subcommand].get_defaults().model
        updates = reconcile_checkpoint(str(ckpt_path), hparams, self.config[subcommand].model, defaults)
        if updates:
            self.config = self.parser.parse_object({subcommand: {"model": updates}}, self.config)

    def before_instantiate_classes(self) -> None:
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        config = self.config[subcommand]
        accelerator = config["trainer"].get("accelerator")
        if isinstance(accelerator, str):  # Lightning's own refusal is a MisconfigurationException traceback
            check_device(accelerator, "--trainer.accelerator")
        model = config.get("model") or {}
        if subcommand != "fit" and model.get("mask") and not model.get("repair") and not config.get("ckpt_path"):
            # the gated student of an untrained student is the teacher under another name
            raise ValueError(f"{subcommand}: --model.mask gates a trained student: give its checkpoint (--ckpt_path "
                             "CKPT), or --model.repair plane, which repairs the teacher inside the mask and needs none")
        if subcommand == "predict":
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
            _keep_finished_run(root, config.get("ckpt_path"), overwrite=bool(config.get("overwrite_run")))
        if config.model.get("results_dir"):
            check_writable_folder(config.model.results_dir, "model.results_dir")

    def after_instantiate_classes(self) -> None:
        super().after_instantiate_classes()
        subcommand = self.config.get("subcommand")
        if subcommand and self.model is not None:
            # the loss settings travel in the checkpoint: `test` rebuilds the gate the adapters were trained with
            self.model.hparams["loss"] = loss_for_checkpoint(self.config[subcommand].model.get("loss"))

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
        (Lightning refuses a progress-bar callback then)."""
        if config.get("enable_progress_bar") is False:  # nor its plain lines for a log
            defaults = self.trainer_defaults.get("callbacks", [])
            self.trainer_defaults = {**self.trainer_defaults, "callbacks": [
                c for c in defaults if not isinstance(c, (ProgressBar, LoopProgressLines))]}
        trainer = super()._instantiate_trainer(config, callbacks)
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:  # a plugin the config chose is kept
            trainer.strategy.checkpoint_io = CheckedCheckpointIO()
        _restore_errors_in_one_line(trainer)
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


PROG = "python -m mirage_gsd"
SUBCOMMANDS = ("fit", "validate", "test", "predict")


def _parser_kwargs() -> dict:
    """Every parser raises instead of printing its usage, takes no abbreviation
    (``--trainer.max_step`` is not ``--trainer.max_steps``) and is named as the user runs it."""
    common = {"exit_on_error": False, "allow_abbrev": False}
    return {**common, "prog": PROG, **{name: {**common, "prog": f"{PROG} {name}"} for name in SUBCOMMANDS}}


def _one_line_parse_error(parser, message: str) -> str:
    """``message`` on one line, with the closest valid option for an unknown one."""
    import difflib
    import re

    text = " ".join(message.split())
    subcommand = next((a for a in sys.argv[1:] if a in SUBCOMMANDS), None)
    action = getattr(parser, "_subcommands_action", None)
    sub_parser = action._name_parser_map.get(subcommand) if action is not None and subcommand else None
    unknown = re.search(r"(--[\w.\-]+)", text)
    hint = ""
    if sub_parser is not None and unknown and ("nrecognized" in text or "not expected" in text or "No action" in text):
        options = [o for a in sub_parser._actions for o in a.option_strings if o.startswith("--")]
        close = difflib.get_close_matches(unknown.group(1), options, n=1, cutoff=0.75)
        hint = f" (did you mean {close[0]}?)" if close else ""
    where = f"{PROG} {subcommand}" if subcommand else PROG
    rejected = _rejected_init_arg(text)
    if rejected is not None:  # jsonargparse's paragraph on a Union of class types, for one misspelt init arg
        return f"{subcommand or 'command'}: {rejected}; {where} --help lists the options"
    return f"{subcommand or 'command'}: {text}{hint}; {where} --help lists the options"


def _rejected_init_arg(text: str) -> str | None:
    """``--model.loss.init_args.planez``: jsonargparse says every subtype of the Union failed, with
    "Option 'planez' is not accepted" inside; this says that alone, with the class's closest parameter."""
    import difflib
    import importlib
    import re

    key = re.search(r'Parser key "([\w.]+)"', text)
    class_path = re.search(r"class_path '([\w.]+)'", text)
    option = re.search(r"Option '([\w.]+)' is not accepted", text)
    if not (key and class_path and option):
        return None
    module, _, name = class_path.group(1).rpartition(".")
    try:
        parameters = [p for p in inspect.signature(getattr(importlib.import_module(module), name).__init__).parameters
                      if p not in ("self", "args", "kwargs")]
    except (ImportError, AttributeError, TypeError, ValueError):
        parameters = []
    close = difflib.get_close_matches(option.group(1), parameters, n=1, cutoff=0.6)
    hint = f" (did you mean --{key.group(1)}.init_args.{close[0]}?)" if close else ""
    return f"{key.group(1)}: {class_path.group(1)} takes no option {option.group(1)!r}{hint}"


def read_command_line_checkpoint(argv: list[str]) -> dict[str, dict]:
    """``{path: checkpoint}`` for the ``--ckpt_path`` of a GSD command line, read and its
    hyper-parameters checked before LightningCLI builds its parser: a file the checkpoint format
    refuses is refused at once, with the message the parsed config would give.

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
    read_hparams(checkpoint.get("hyper_parameters"), f"ckpt_path: {path}")
    return {path: checkpoint}


def run_lightning_cli(argv: list[str]) -> MirageCLI:
    """Run one LightningCLI subcommand with ``argv`` (``["fit", "--config", ...]``).

    ``sys.argv`` holds ``argv`` for the run: Lightning's DDP launcher starts the other ranks as
    ``python -m mirage_gsd`` with ``sys.argv[1:]``, and LightningCLI then reads only that.
    """
    install_noise_filters()
    mask = task_of(argv) == "mask"
    saved, sys.argv = sys.argv, [sys.argv[0], *argv]
    try:
        if mask:
            from mirage_gsd.gsd.mask.data import MaskDataModule
            from mirage_gsd.gsd.mask.module import MaskModule

            cli, module, datamodule, checked = mask_cli_class(MirageCLI), MaskModule, MaskDataModule, {}
        else:
            cli, module, datamodule = MirageCLI, GSDModule, MirageDataModule
            checked = read_command_line_checkpoint(argv)
        return cli(
            module,
            datamodule,
            # the stop first: a signal is held from the first batch-start hook to the first batch-end hook
            trainer_defaults={"callbacks": [StopAtStepEnd(), QuietProgressBar(), LoopProgressLines(), FinalCheckpoint(),
                                            BadDataReport(), SecondOrderPlot()]},
            save_config_kwargs={"overwrite": True},
            parser_kwargs=_parser_kwargs(),
            auto_configure_optimizers=False,
            read_checkpoints=checked,
        )
    finally:
        sys.argv = saved
