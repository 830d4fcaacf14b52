"""What a GSD checkpoint keeps, both ways: :func:`hparams_for_checkpoint` writes a
:class:`~mirage_gsd.gsd.module.GSDModule`'s arguments as plain values, :func:`read_hparams` reads a
file's back as checked plain values, :func:`lora_from_plain` and :func:`loss_from_plain` rebuild
the LoRA settings and the loss with the project's own classes, and :func:`check_state_dict`
matches the trained tensors to the rebuilt model.

A checkpoint is data from whoever shared it, so nothing in it names code to run. Its loss's
``class_path`` must be the GSD loss this project ships (:data:`GSD_LOSS_CLASS`) and is compared
as a string: nothing is imported for it and no checkpoint string reaches jsonargparse (which
imports a ``class_path`` before it checks its type). The backbone must be a plugin registered
with :mod:`mirage_gsd.registry`, and its arguments only what that plugin declares a file may set
(:func:`mirage_gsd.registry.check_file_options`: keys, kinds, bounds; never a loader's own
argument). Every key must be one this format defines; an unknown one is refused with the closest
valid name. The values are measured first (:func:`mirage_gsd.io.check_structure`,
a tighter budget than the whole file's), so no check walks a bomb. Every refusal is a
:class:`CheckpointFormatError`, one line naming the file and the key.

Configs are another matter: a YAML config is the user's own code (its ``class_path`` entries are
imported and built by LightningCLI), so :meth:`GSDModule.__init__` takes a config's LoRA and loss
dicts through the same builders but never reads a file here.

Every reader goes through this module: LightningCLI's ``--ckpt_path`` merge
(:mod:`mirage_gsd.experiments.lightning.cli`, by the rule of :mod:`mirage_gsd.gsd.checkpoint_reconcile`),
Lightning's own restore (``GSDModule.on_load_checkpoint``)
and the one checkpoint loader behind ``export``, ``probe`` and ``load_model``
(:mod:`mirage_gsd.inference.checkpoint`).
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
from collections.abc import Iterable
from typing import Any

from backbones.budget import MAX_LORA_RANK
from mirage_gsd.gsd.lora import FINETUNE_MODES, LoRASettings
from mirage_gsd.gsd.losses import GSDLoss, GSDWeights
from mirage_gsd.gsd.mask.network import DEFAULT_INPUT_SIZE, DEFAULT_WIDTHS, check_mask_activations
from mirage_gsd.io import check_structure, plain_values
from mirage_gsd.registry import FileOptionError, check_file_options, get_backbone_class, list_backbones

#: the one loss ``class_path`` a checkpoint may name (how LightningCLI records a config's loss)
GSD_LOSS_CLASS = f"{GSDLoss.__module__}.{GSDLoss.__qualname__}"
#: the budget of a checkpoint's hyper-parameters (a run writes about 40 values, 4 deep)
HPARAMS_MAX_ELEMENTS = 10_000
HPARAMS_MAX_DEPTH = 12
#: keys LightningCLI's ``save_hyperparameters`` adds; never read (Lightning's ``load_from_checkpoint``
#: would import ``_instantiator``; nothing here calls it)
LIGHTNING_PRIVATE_KEYS = ("_instantiator", "_class_path")
#: state-dict prefixes of training-only heads, absent from a model whose config turns them off
TRAINING_ONLY_PREFIXES = ("paint_probe.",)


class CheckpointFormatError(ValueError):
    """A checkpoint whose values do not fit the format; the message names the file and the key."""


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _optional(check):
    return lambda value: value is None or check(value)


def _one_of(*choices: str):
    return lambda value: isinstance(value, str) and value in choices


def _names(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(item, str) for item in value)


#: every GSDModule argument a checkpoint keeps (all but ``optimizer``, a callable), with its check
MODEL_VALUES = {
    "backbone": (lambda v: isinstance(v, str), "a registered backbone name"),
    "backbone_args": (_optional(lambda v: isinstance(v, dict)), "a mapping or null"),
    "finetune": (_one_of(*FINETUNE_MODES), f"one of {', '.join(FINETUNE_MODES)}"),
    "lora": (_optional(lambda v: isinstance(v, (dict, LoRASettings))), "a mapping of LoRA settings or null"),
    "separate_teacher": (lambda v: isinstance(v, bool), "true or false"),
    "loss": (_optional(lambda v: isinstance(v, dict)), "a {class_path, init_args} mapping or null"),
    "loss_space": (_one_of("disparity", "native"), "disparity or native"),
    "results_dir": (_optional(lambda v: isinstance(v, str)), "a folder or null"),
    "view_backward": (_one_of("joint", "sequential"), "joint or sequential"),
    "paint_probe": (_number, "a number"),
    "feature_gap": (_number, "a number"),
    "feature_gap_share": (_number, "a number"),
    "teacher_memo_mb": (_optional(_number), "a number or null"),
    "mask": (_optional(lambda v: isinstance(v, str)), "a mask checkpoint or mirage_mask/ folder, or null"),
    "repair": (_optional(_one_of("plane")), "plane or null"),
    "paper_rows": (_optional(lambda v: isinstance(v, dict) and set(v) <= {"teacher", "student"}
                             and all(isinstance(row, str) for row in v.values())),
                   "a mapping of teacher/student to a paper row id, or null"),
}

#: the largest sizes a checkpoint may ask of the modules built from it (a size is memory: a gate of
#: 10^9 hidden units or a rank-10^9 adapter takes the machine down before any shape is compared);
#: the LoRA rank's bound is the loader budget's, backbones.budget.MAX_LORA_RANK
MAX_LOSS_SIZES = {"planes": 64, "gate_hidden": 4096, "ring_size": 255, "guard_size": 255, "seam_size": 255}


def _size(limit: int):
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 < v <= limit


LORA_VALUES = {
    "r": (_size(MAX_LORA_RANK), f"an integer in [1, {MAX_LORA_RANK}]"),
    "alpha": (_number, "a number"),
    "dropout": (lambda v: _number(v) and 0 <= v < 1, "a number in [0, 1)"),
    "bias": (_one_of("none", "all", "lora_only"), "none, all or lora_only"),
    "include_attention": (lambda v: isinstance(v, bool), "true or false"),
    "target_modules": (_optional(lambda v: isinstance(v, str) or _names(v)), "a regex, a list of names or null"),
    "modules_to_save": (_optional(_names), "a list of names or null"),
}


def _closest(name: Any, valid: Iterable[str], where: str = "") -> str:
    """`` (did you mean ...?)`` with the valid name closest to ``name``: as the command-line flag
    when ``where`` is an option path (``model.lora`` -> ``--model.lora.alpha``), else quoted."""
    close = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.6)
    if not close:
        return ""
    return f" (did you mean --{where}.{close[0]}?)" if where.startswith("model.") else f" (did you mean {close[0]!r}?)"


def _check_keys(given: dict, valid: Iterable[str], where: str) -> None:
    """Refuse a key of ``given`` outside ``valid`` (sorted first), naming the closest valid one."""
    valid = list(valid)
    for key in sorted(given, key=str):
        if not isinstance(key, str) or key not in valid:
            raise CheckpointFormatError(f"{where}: unknown option {key!r}{_closest(key, valid, where)}; "
                                        f"valid: {', '.join(valid)}")


def _check_values(given: dict, checks: dict, where: str) -> None:
    _check_keys(given, checks, where)
    for key, value in given.items():
        check, expected = checks[key]
        if not check(value):
            raise CheckpointFormatError(f"{where}.{key}: expected {expected}, got {_short(value)}")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:77]}..."


# --- LoRA, loss, backbone: rebuilt from plain values by the project's own code --------------------


def lora_from_plain(options: dict | LoRASettings, where: str = "model.lora") -> LoRASettings:
    """:class:`LoRASettings` from a mapping (how a checkpoint and a config keep them); an unknown key
    or a value of the wrong type refused in one line naming ``where``."""
    if isinstance(options, LoRASettings):  # older checkpoints hold the (allow-listed) dataclass itself
        options = dataclasses.asdict(options)
    if not isinstance(options, dict):
        raise CheckpointFormatError(f"{where}: expected a mapping of LoRA settings, got {_short(options)}")
    _check_values(options, LORA_VALUES, where)
    return LoRASettings(**options)


def _loss_arguments() -> dict[str, inspect.Parameter]:
    return {name: p for name, p in inspect.signature(GSDLoss.__init__).parameters.items() if name != "self"}


def check_loss_config(config: dict, where: str = "model.loss") -> dict:
    """``config`` (``{class_path, init_args}``) checked as plain values: the class path must be
    :data:`GSD_LOSS_CLASS`, compared as a string before anything is imported; the arguments must be
    GSDLoss's, of their defaults' types, and ``weights`` GSDWeights' fields. Returns it as plain values."""
    if not isinstance(config, dict):
        raise CheckpointFormatError(f"{where}: expected a {{class_path, init_args}} mapping, got {_short(config)}")
    _check_keys(config, ("class_path", "init_args"), where)
    class_path = config.get("class_path", GSD_LOSS_CLASS)
    if class_path != GSD_LOSS_CLASS:
        raise CheckpointFormatError(f"{where}.class_path: refused {_short(class_path)}: the only loss a checkpoint may "
                                    f"name is {GSD_LOSS_CLASS} (nothing named in a checkpoint is imported)")
    arguments = config.get("init_args") or {}
    if not isinstance(arguments, dict):
        raise CheckpointFormatError(f"{where}.init_args: expected a mapping, got {_short(arguments)}")
    parameters = _loss_arguments()
    _check_keys(arguments, parameters, f"{where}.init_args")
    for key, value in arguments.items():
        default = parameters[key].default
        if key == "weights":
            if value is not None:
                fields = [f.name for f in dataclasses.fields(GSDWeights)]
                if not isinstance(value, dict):
                    raise CheckpointFormatError(f"{where}.init_args.weights: expected a mapping, got {_short(value)}")
                _check_values(value, dict.fromkeys(fields, (_number, "a number")), f"{where}.init_args.weights")
            continue
        if key in MAX_LOSS_SIZES:
            fits, kind = _size(MAX_LOSS_SIZES[key])(value), f"an integer in [1, {MAX_LOSS_SIZES[key]}]"
        elif isinstance(default, str):
            fits, kind = isinstance(value, str), "a string"
        elif isinstance(default, int):
            fits, kind = _number(value) and isinstance(value, int), "an integer"
        else:
            fits, kind = _number(value), "a number"
        if not fits:
            raise CheckpointFormatError(f"{where}.init_args.{key}: expected {kind}, got {_short(value)}")
    return {"class_path": class_path, "init_args": plain_values(arguments)}


def loss_from_plain(config: dict, where: str = "model.loss") -> GSDLoss:
    """The :class:`GSDLoss` a ``{class_path, init_args}`` mapping describes (:func:`check_loss_config`
    first); a value GSDLoss refuses is one line naming ``where``."""
    arguments = dict(check_loss_config(config, where)["init_args"])
    if arguments.get("weights") is not None:
        arguments["weights"] = GSDWeights(**arguments["weights"])
    try:
        return GSDLoss(**arguments)
    except ValueError as err:
        raise CheckpointFormatError(f"{where}: {err}") from None


def check_backbone_args(backbone: str, backbone_args: dict | None, where: str = "model.backbone_args") -> None:
    """Refuse an option the registered ``backbone``'s adapter does not take, in one line naming
    ``where`` and the closest option, before the backbone is built: the check of a user's own config,
    which may set anything the adapter takes (a file's arguments go through
    :func:`~mirage_gsd.registry.check_file_options` instead)."""
    if not backbone_args:
        return
    parameters = inspect.signature(get_backbone_class(backbone).__init__).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return  # the adapter forwards unknown options itself
    known = [name for name in parameters if name != "self"]
    for key in sorted(backbone_args, key=str):
        if key not in known:
            raise CheckpointFormatError(f"{where}: {backbone!r} takes no option {key!r}{_closest(key, known, where)} "
                                        f"(it takes {', '.join(known)})")


# --- the hyper-parameters, both ways -------------------------------------------------------------


def hparams_for_checkpoint(hparams: dict) -> dict:
    """What a checkpoint keeps of a module's hyper-parameters: plain values only (LoRA settings and a
    config's loss as mappings, paths as strings), so the file opens with ``weights_only`` and
    :func:`read_hparams` reads it back."""
    return plain_values(dict(hparams))


def loss_for_checkpoint(config: Any) -> dict | None:
    """What a checkpoint keeps of a config's loss: its ``{class_path, init_args}`` as plain values
    (:func:`read_hparams` reads back only the GSD loss's)."""
    return plain_values(config)


def _bounded_values(hparams: Any, where: str) -> dict:
    """A checkpoint's hyper-parameter mapping within the structure budget (:data:`HPARAMS_MAX_ELEMENTS`,
    :data:`HPARAMS_MAX_DEPTH`, no cycle), LightningCLI's private keys dropped unread; ``{}`` for none."""
    if hparams is None:
        return {}
    if not isinstance(hparams, dict):
        raise CheckpointFormatError(f"{where}: expected a mapping, got a {type(hparams).__name__}")
    try:
        check_structure(hparams, where, HPARAMS_MAX_ELEMENTS, HPARAMS_MAX_DEPTH)
    except ValueError as err:
        raise CheckpointFormatError(str(err)) from None
    return {key: value for key, value in hparams.items() if key not in LIGHTNING_PRIVATE_KEYS}


def read_hparams(hparams: Any, source: str) -> dict:
    """A checkpoint's ``hyper_parameters`` as checked plain values for ``GSDModule(**...)``, or a
    :class:`CheckpointFormatError` naming ``source`` (the file) and the key.

    Checked in this order, so no step walks what an earlier one has not bounded: the structure
    budget (:data:`HPARAMS_MAX_ELEMENTS`, :data:`HPARAMS_MAX_DEPTH`, no cycle), the keys
    (:data:`MODEL_VALUES`; LightningCLI's private keys dropped unread), each value's type, the
    backbone against the registry and its options against what its adapter declares a file may set
    (:func:`~mirage_gsd.registry.check_file_options`), the LoRA settings and the loss
    (:func:`check_loss_config`: no ``class_path`` but the GSD loss's).
    """
    where = f"{source}: hyper_parameters"
    values = _bounded_values(hparams, where)
    _check_values(values, MODEL_VALUES, where)
    if "backbone" in values:
        registered = list_backbones()
        if values["backbone"] not in registered:
            raise CheckpointFormatError(f"{where}.backbone: {values['backbone']!r} is not a registered backbone"
                                        f"{_closest(values['backbone'], registered)}; registered: {', '.join(registered)}")
    if values.get("backbone_args"):
        try:
            check_file_options(values.get("backbone", "dpt_dinov2"), values["backbone_args"], f"{where}.backbone_args")
        except FileOptionError as err:
            raise CheckpointFormatError(str(err)) from None
    if values.get("lora") is not None:
        values["lora"] = dataclasses.asdict(lora_from_plain(values["lora"], f"{where}.lora"))
    if values.get("loss") is not None:
        values["loss"] = check_loss_config(values["loss"], f"{where}.loss")
    return plain_values(values)


# --- the trained tensors ---------------------------------------------------------------------------


def check_state_dict(state_dict: dict, model_shapes: dict, source: str, optional: tuple[str, ...] = TRAINING_ONLY_PREFIXES,
                     unchecked: tuple[str, ...] = ()) -> None:
    """Every tensor of a checkpoint's ``state_dict`` must be one of the rebuilt model's
    (``model_shapes``: name -> shape) with its shape, or a :class:`CheckpointFormatError` naming
    ``source`` and the key. Keys under ``optional`` may be absent from the model (a training-only
    head the config turned off); keys under ``unchecked`` are not compared (what the caller does not load)."""
    for key, tensor in state_dict.items():
        if key.startswith(unchecked):
            continue
        if key not in model_shapes:
            if key.startswith(optional):
                continue
            raise CheckpointFormatError(f"{source}: state_dict key {key!r} is no tensor of the rebuilt model"
                                        f"{_closest(key, model_shapes)}; do the LoRA settings or --config match?")
        if tuple(tensor.shape) != tuple(model_shapes[key]):
            raise CheckpointFormatError(f"{source}: state_dict[{key!r}] has shape {tuple(tensor.shape)}, the rebuilt "
                                        f"model's is {tuple(model_shapes[key])}; do the LoRA settings or --config match?")


#: what ``GSDModule.on_save_checkpoint`` records of the run beside the tensors
RUN_RECORD_VALUES = {
    "backbone": (lambda v: isinstance(v, str), "a backbone name"),
    "finetune": (lambda v: isinstance(v, str), "a finetuning mode"),
    "trained_keys": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "trajectory_seed": (_optional(lambda v: isinstance(v, int) and not isinstance(v, bool)), "an integer or null"),
    # a fast_dev_run try-out's checkpoint, which a later fit into the same folder may replace
    "fast_dev_run": (lambda v: isinstance(v, bool), "true or false"),
}


def run_record(checkpoint: dict, source: str) -> dict:
    """The checkpoint's ``mirage_gsd`` record (backbone, finetuning mode, trained tensor count, the
    trajectory seed), checked; ``{}`` for a file without one."""
    record = checkpoint.get("mirage_gsd")
    if record is None:
        return {}
    if not isinstance(record, dict):
        raise CheckpointFormatError(f"{source}: mirage_gsd: expected a mapping, got {_short(record)}")
    _check_values(record, RUN_RECORD_VALUES, f"{source}: mirage_gsd")
    return record


# --- the mirage mask's checkpoints ---------------------------------------------------------------


def _sizes(low: int, high: int, most: int = 64):
    return lambda v: isinstance(v, list) and 1 <= len(v) <= most and all(_size(high)(x) and x >= low for x in v)


def _fractions(v: Any) -> bool:
    return isinstance(v, list) and 1 <= len(v) <= 64 and all(_number(x) and 0 <= x <= 1 for x in v)


#: every MaskModule argument a mask checkpoint keeps (all but ``optimizer``), with its check; the
#: sizes are memory (a width of 10^9 is refused before a network is built)
MASK_MODEL_VALUES = {
    "widths": (_sizes(1, 1024, 6), "1 to 6 integers in [1, 1024]"),
    "input_size": (lambda v: isinstance(v, list) and len(v) == 2 and all(_size(4096)(x) and x >= 8 for x in v),
                   "two integers in [8, 4096]"),
    "thresholds": (_fractions, "1 to 64 numbers in [0, 1]"),
    "dilations": (_sizes(1, 255), "1 to 64 integers in [1, 255]"),
    "sigmas": (lambda v: isinstance(v, list) and 1 <= len(v) <= 64 and all(_number(x) and 0 <= x <= 64 for x in v),
               "1 to 64 numbers in [0, 64]"),
    "results_dir": (_optional(lambda v: isinstance(v, str)), "a folder or null"),
    "views": (_one_of("alternate", "both"), "alternate or both"),
    "object_weight": (lambda v: _number(v) and 0 < v <= 1000, "a number in (0, 1000]"),
    "zoom_out": (lambda v: _number(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "zoom_in": (lambda v: _number(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "zoom_in_max": (lambda v: _number(v) and 1 <= v <= 16, "a number in [1, 16]"),
    "scales": (lambda v: isinstance(v, list) and 1 <= len(v) <= 4 and all(_number(x) and 0.125 <= x <= 1 for x in v),
               "1 to 4 numbers in [0.125, 1]"),
}


def read_mask_hparams(hparams: Any, source: str) -> dict:
    """A mask checkpoint's ``hyper_parameters`` as checked plain values for ``MaskModule(**...)``,
    in the order :func:`read_hparams` checks a GSD checkpoint's (budget, keys, values)."""
    where = f"{source}: hyper_parameters"
    values = {key: list(value) if isinstance(value, tuple) else value
              for key, value in _bounded_values(hparams, where).items()}
    _check_values(values, MASK_MODEL_VALUES, where)
    try:
        check_mask_activations(values.get("widths", DEFAULT_WIDTHS), values.get("input_size", DEFAULT_INPUT_SIZE),
                               f"{where}.widths")
    except ValueError as err:
        raise CheckpointFormatError(str(err)) from None
    return values


def is_mask_checkpoint(checkpoint: dict) -> bool:
    """Whether a checkpoint is the mirage mask's: it carries its network's record (``mirage_mask``),
    a GSD checkpoint does not."""
    return isinstance(checkpoint.get("mirage_mask"), dict)


def read_task_hparams(checkpoint: dict, source: str) -> dict:
    """The hyper-parameters of either task's checkpoint, checked by its own format
    (:func:`is_mask_checkpoint` tells which)."""
    if is_mask_checkpoint(checkpoint):
        return read_mask_hparams(checkpoint.get("hyper_parameters"), source)
    return read_hparams(checkpoint.get("hyper_parameters"), source)
