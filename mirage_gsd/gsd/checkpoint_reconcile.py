"""A checkpoint's hyper-parameters meeting a config: what ``--ckpt_path`` sets, keeps or refuses.

What the trained tensors depend on (backbone and its arguments, finetuning mode, LoRA settings, a
separate teacher, the loss's gate shape) comes from the checkpoint; a config that asks for something
else is refused in one line naming the option and both values; everything else (output folders,
evaluation options, loss weights) is the config's. :func:`reconcile_checkpoint` takes the values
:func:`~mirage_gsd.gsd.checkpoint_format.read_hparams` has checked, never a file, and returns the
model options to set: the LightningCLI merges them into its config before anything is built.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

from mirage_gsd.gsd.checkpoint_format import GSD_LOSS_CLASS
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.losses import GSDLoss
from mirage_gsd.io import plain_values
from mirage_gsd.registry import portable_pretrained

#: model options the checkpoint's tensors depend on: taken from the checkpoint, never overridden
FIXED_MODEL_KEYS = ("backbone", "backbone_args", "finetune", "lora", "separate_teacher")
#: loss options that shape the plane gate's tensors
LOSS_SHAPE_KEYS = ("mode", "planes", "gate_hidden")


def _normalized(key: str, value: Any) -> Any:
    """A fixed model option in one form: LoRA settings with their defaults filled in, the base
    model's path as a checkpoint records it."""
    value = plain_values(value)
    if key == "lora":
        return dataclasses.asdict(LoRASettings(**(value or {})))
    if key == "backbone_args":
        value = dict(value or {})
        if isinstance(value.get("pretrained"), str):
            value["pretrained"] = portable_pretrained(value["pretrained"])
        return value
    return value


def _loss_shape(config: Any) -> dict:
    """``class_path`` and the gate-shaping options of a loss config (None = the default GSDLoss)."""
    config = plain_values(config) or {}
    class_path = config.get("class_path", GSD_LOSS_CLASS)
    given = config.get("init_args") or {}
    shape = {"class_path": class_path}
    if class_path == GSD_LOSS_CLASS:
        defaults = inspect.signature(GSDLoss.__init__).parameters
        shape.update({k: given.get(k, defaults[k].default) for k in LOSS_SHAPE_KEYS})
    else:
        shape.update({k: given[k] for k in LOSS_SHAPE_KEYS if k in given})
    return shape


def _first_difference(saved: Any, given: Any, name: str) -> tuple[str, Any, Any]:
    """The dotted option name and the two values where ``saved`` and ``given`` first differ."""
    if isinstance(saved, dict) and isinstance(given, dict):
        for key in sorted(set(saved) | set(given)):
            if saved.get(key) != given.get(key):
                return _first_difference(saved.get(key), given.get(key), f"{name}.{key}")
    return name, saved, given


def _refuse(ckpt_path: str, name: str, saved: Any, given: Any) -> None:
    raise ValueError(f"{name}: {ckpt_path} was trained with {saved!r} but the config asks for {given!r}; "
                     f"drop the option or use a checkpoint trained with it")


def _reconcile_backbone_args(ckpt_path: str, saved_args: Any, given_args: Any, default_args: Any, updates: dict) -> None:
    """``backbone_args`` by the fixed-option rule, except ``pretrained``: where the base weights lie
    may change (a moved clone, a re-downloaded base), so a given one wins over the recorded one."""
    saved, given = _normalized("backbone_args", saved_args), _normalized("backbone_args", given_args)
    location = given.pop("pretrained", None)
    saved_location = saved.pop("pretrained", None)
    default = _normalized("backbone_args", default_args)
    default.pop("pretrained", None)
    if saved != given and given != default:
        _refuse(ckpt_path, *_first_difference(saved, given, "model.backbone_args"))
    if saved != given or (location is not None and location != saved_location):
        merged = plain_values(saved_args) or {}
        if location is not None:
            merged["pretrained"] = plain_values(given_args)["pretrained"]
        updates["backbone_args"] = merged


def reconcile_checkpoint(ckpt_path: str, hparams: dict, model: Any, defaults: Any) -> dict:
    """The model options a checkpoint's ``hparams`` (checked plain values,
    :func:`~mirage_gsd.gsd.checkpoint_format.read_hparams`) must set in the user's ``model`` options
    (``GSDModule``'s arguments as the config gives them, ``defaults`` as its signature does; anything
    with ``.get``: a dict or a jsonargparse ``Namespace``).

    A fixed option left at its default takes the checkpoint's value; one the user set to something
    else is refused (``ValueError`` naming the option and both values). Options that may change
    (output folders, evaluation settings) are never taken from the checkpoint.
    """
    updates: dict[str, Any] = {}
    for key in FIXED_MODEL_KEYS:
        if key not in hparams:
            continue
        if key == "backbone_args":
            _reconcile_backbone_args(ckpt_path, hparams[key], model.get(key), defaults.get(key), updates)
            continue
        saved, given = _normalized(key, hparams[key]), _normalized(key, model.get(key))
        if saved == given:
            continue
        if given == _normalized(key, defaults.get(key)):
            updates[key] = plain_values(hparams[key])
            continue
        _refuse(ckpt_path, *_first_difference(saved, given, f"model.{key}"))
    if "loss" in hparams:
        saved_loss = plain_values(hparams["loss"])
        given_loss = plain_values(model.get("loss"))
        if given_loss is None:  # the default config: the checkpoint's loss, weights and all
            if saved_loss is not None:
                updates["loss"] = saved_loss
        elif _loss_shape(saved_loss) != _loss_shape(given_loss):
            _refuse(ckpt_path, *_first_difference(_loss_shape(saved_loss), _loss_shape(given_loss), "model.loss"))
    return updates


__all__ = ["FIXED_MODEL_KEYS", "LOSS_SHAPE_KEYS", "reconcile_checkpoint"]
