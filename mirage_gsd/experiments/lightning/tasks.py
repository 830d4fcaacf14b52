"""The two tasks ``fit`` / ``validate`` / ``test`` run, told apart by the config's model and data
classes (LightningCLI's subclass mode): GSD, :class:`~mirage_gsd.gsd.module.GSDModule` on
:class:`~mirage_gsd.gsd.data.datamodule.MirageDataModule`, and the mirage mask,
:class:`~mirage_gsd.gsd.mask.module.MaskModule` on :class:`~mirage_gsd.gsd.mask.data.MaskDataModule`.

Each task brings the parser's defaults (:data:`TASK_DEFAULTS`): its classes, so a config without
``class_path`` builds GSD, and its checkpoint rule. GSD's are the parser's own; a command line whose
model is the mask's is parsed again with the mask's (``MirageCLI.parse_arguments``), so what the
config sets always wins and ``--print_config`` and the run's ``config.yaml`` say what runs.
"""

from __future__ import annotations

import importlib
from typing import Any

from mirage_gsd.gsd.data.datamodule import MirageDataModule
from mirage_gsd.gsd.mask.data import MaskDataModule
from mirage_gsd.gsd.mask.module import MaskModule
from mirage_gsd.gsd.module import GSDModule


def class_path(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


#: each task's model class and the data class it trains on
TASKS = {"gsd": (GSDModule, MirageDataModule), "mask": (MaskModule, MaskDataModule)}
#: each task's parser defaults. GSD: the best adapter is the validation split's lowest student DCS,
#: never a training batch's. The mask: the validation's highest mask IoU (the gate chosen on that
#: validation is inside it); GSD's teacher/student pictures off, the mask draws its own
TASK_DEFAULTS = {
    "gsd": {"model": {"class_path": class_path(GSDModule)}, "data": {"class_path": class_path(MirageDataModule)},
            "checkpoint.monitor": "val/student/dcs", "checkpoint.mode": "min",
            "checkpoint.filename": "gsd-{epoch}-{step}"},
    "mask": {"model": {"class_path": class_path(MaskModule)}, "data": {"class_path": class_path(MaskDataModule)},
             "checkpoint.monitor": "val/mask_iou", "checkpoint.mode": "max",
             "checkpoint.filename": "mask-{epoch}-{step}", "val_images.count": 0},
}


def configured_class(config: Any, key: str) -> type:
    """The class a parsed config's ``model`` or ``data`` names (jsonargparse has imported it)."""
    module, _, name = str(config[key]["class_path"]).rpartition(".")
    return getattr(importlib.import_module(module), name)


def task_of(config: Any) -> str:
    """``"gsd"`` or ``"mask"``: the task of a parsed (sub)command config, by its model class; a model
    that is neither, or a data class that is not its task's (the mask's batches are painting, twin
    and flat groups; GSD's are illusions and negatives), is refused in one line."""
    model, data = configured_class(config, "model"), configured_class(config, "data")
    for name, (module_class, data_class) in TASKS.items():
        if not issubclass(model, module_class):
            continue
        # MaskDataModule extends MirageDataModule: GSD on the mask's data is the other task's data too
        others = [d for task, (_, d) in TASKS.items() if task != name and issubclass(d, data_class)]
        if not issubclass(data, data_class) or any(issubclass(data, d) for d in others):
            raise ValueError(f"data.class_path: {class_path(data)} is not the data {model.__name__} trains on; use "
                             f"data: {{class_path: {class_path(data_class)}, init_args: ...}}")
        return name
    known = ", ".join(class_path(module_class) for module_class, _ in TASKS.values())
    raise ValueError(f"model.class_path: {class_path(model)} is not a model this command runs (one of {known})")


def retired_task_key(args: list[str]) -> str | None:
    """The one-line refusal of a ``task:`` key (a ``--config`` file's top level) or a ``--task``
    flag, which an earlier form of these configs used to pick the mask, saying what to write instead;
    None when the command line has neither. Read only once a parse has failed: the parser itself
    knows no ``task``."""
    from pathlib import Path

    import yaml

    found = None
    for k, arg in enumerate(args):
        if arg in ("--task", "--config") and k + 1 < len(args):
            name, value = arg, args[k + 1]
        elif arg.startswith(("--task=", "--config=")):
            name, value = arg.split("=", 1)
        else:
            continue
        if name == "--task":
            found = ("--task", value)
            continue
        try:
            document = yaml.safe_load(Path(value).read_text())
        except (OSError, yaml.YAMLError):
            continue  # the parser's own error says what is wrong with that file
        if isinstance(document, dict) and "task" in document:
            found = (f"{value}: task", document["task"])
    if found is None:
        return None
    where, task = found
    kind = "flag" if where == "--task" else "key"
    mask = ", ".join(f"{key}: {{class_path: {class_path(cls)}, init_args: {{...}}}}"
                     for key, cls in zip(("model", "data"), TASKS["mask"], strict=True))
    if str(task) == "mask":
        return f"{where}: mask is no longer a {kind}: name the mask's classes instead, {mask} (as configs/mask_world.yaml does)"
    return f"{where}: {task} is no longer a {kind}: a config names its classes ({mask} for the mask); one without class_path is GSD"


__all__ = ["TASKS", "TASK_DEFAULTS", "class_path", "configured_class", "retired_task_key", "task_of"]
