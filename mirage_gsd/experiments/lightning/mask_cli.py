"""The mirage mask's LightningCLI: ``fit`` / ``validate`` / ``test`` of a config that says ``task: mask``.

``python -m mirage_gsd fit --config configs/mask_world.yaml`` reaches :class:`MaskCLI` instead of
GSD's (:func:`task_of` reads ``task`` from the command line or the ``--config`` files); the flags,
the one-line errors, the run folder and the progress bar are GSD's (:class:`MirageCLI`), the module
and data are :class:`~mirage_gsd.gsd.mask.module.MaskModule` and
:class:`~mirage_gsd.gsd.mask.data.MaskDataModule`, and the best checkpoint is the validation's
highest mask IoU (``mask-{epoch}-{step}.ckpt``), the gate chosen on that validation inside it.
"""

from __future__ import annotations

from pathlib import Path

import yaml

TASKS = ("gsd", "mask")


def task_of(argv: list[str]) -> str:
    """``gsd`` or ``mask``: ``--task X`` / ``--task=X`` on the command line, else the last ``--config``
    file that names one (a config that cannot be read is left to the CLI to report)."""
    task = None
    for k, arg in enumerate(argv):
        if arg == "--config" and k + 1 < len(argv):
            try:
                config = yaml.safe_load(Path(argv[k + 1]).read_text())
            except (OSError, yaml.YAMLError):
                continue
            if isinstance(config, dict) and config.get("task") is not None:
                task = str(config["task"])
        elif arg.startswith("--config="):
            return task_of(["--config", arg.split("=", 1)[1], *argv[k + 1:]]) if task is None else task
    for k, arg in enumerate(argv):
        if arg == "--task" and k + 1 < len(argv):
            task = argv[k + 1]
        elif arg.startswith("--task="):
            task = arg.split("=", 1)[1]
    task = task or "gsd"
    if task not in TASKS:
        raise ValueError(f"task: {task!r} is not a task (use one of {', '.join(TASKS)})")
    return task


def add_task_argument(parser) -> None:
    """``--task`` on every subcommand: the dispatcher reads it, the parser must accept it."""
    parser.add_argument("--task", type=str, default="gsd", help="gsd (default) or mask: which model a config trains")


def mask_cli_class(base: type) -> type:
    """:class:`MaskCLI` on ``base`` (GSD's ``MirageCLI``: its flags, errors, folders and progress bar)."""

    class MaskCLI(base):
        def add_arguments_to_parser(self, parser) -> None:
            super().add_arguments_to_parser(parser)
            parser.set_defaults({
                "checkpoint.monitor": "val/mask_iou",
                "checkpoint.mode": "max",
                "checkpoint.filename": "mask-{epoch}-{step}",
                "val_images.count": 0,  # teacher/student panels: GSD's; the mask has none
                "task": "mask",
            })

        def _parse_ckpt_path(self) -> None:
            """A mask checkpoint's settings are its own tensors and buffers: nothing to reconcile."""

        def _instantiate_trainer(self, config: dict, callbacks: list):
            from mirage_gsd.callbacks.mask_pictures import MaskPictures

            # the mask's own pictures at each validation (GSD's teacher/student panels are off)
            return super()._instantiate_trainer(config, [*callbacks, MaskPictures()])

        def before_instantiate_classes(self) -> None:
            if self.config.get("subcommand") == "predict":
                raise ValueError("predict: a mask config predicts through GSD: "
                                 "python -m mirage_gsd predict --config GSD.yaml --model.mask MASK.ckpt ...")
            super().before_instantiate_classes()

        def after_instantiate_classes(self) -> None:
            super(base, self).after_instantiate_classes()  # GSD's hook records its loss settings: none here

    return MaskCLI


__all__ = ["add_task_argument", "mask_cli_class", "task_of"]
