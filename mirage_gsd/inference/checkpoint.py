"""The one checkpoint -> module loader: a GSD checkpoint (read by
:func:`mirage_gsd.io.read_checkpoint`, ``weights_only``, its structure budgeted) rebuilt as its
:class:`GSDModule` from hyper-parameters checked by :mod:`mirage_gsd.gsd.checkpoint_format` (no
``class_path`` in a checkpoint is ever imported), with the trained student tensors loaded.
``export``, ``probe`` and the Python API all load through it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch is imported inside the functions: `python -m mirage_gsd --help` stays fast
    import torch


def module_from_hparams(hparams: dict[str, Any], source: Path, pretrained: str | None = None,
                        backbone_args: dict[str, Any] | None = None):
    """``GSDModule(**hparams)`` from a checkpoint's hyper-parameters as
    :func:`~mirage_gsd.gsd.checkpoint_format.read_hparams` returns them (checked plain values);
    ``backbone_args`` update the recorded ones and ``pretrained`` replaces the base model it names."""
    from backbones.budget import BudgetExceeded
    from mirage_gsd.gsd.module import GSDModule

    if not hparams:
        raise ValueError(f"{source}: the checkpoint holds no hyper_parameters; pass --config")
    kwargs = dict(hparams)
    if backbone_args:
        kwargs["backbone_args"] = {**(kwargs.get("backbone_args") or {}), **backbone_args}
    if pretrained is not None:
        kwargs["backbone_args"] = {**(kwargs.get("backbone_args") or {}), "pretrained": pretrained}
    try:
        return GSDModule(**kwargs)
    except TypeError as err:  # a recorded value of the wrong type for the backbone's adapter
        raise ValueError(f"{source}: its hyper_parameters do not fit GSDModule ({err}); pass --config") from err
    except BudgetExceeded as err:  # sizes each within bounds that together build too large a model
        raise BudgetExceeded(f"{source}: hyper_parameters.backbone_args: {err}") from None


def module_from_config(config: Path, pretrained: str | None = None):
    """The ``GSDModule`` of a LightningCLI YAML (its ``model`` section), instantiated with jsonargparse;
    ``pretrained`` replaces the config's base model."""
    import yaml
    from jsonargparse import ArgumentParser

    from mirage_gsd.gsd.module import GSDModule

    if not config.is_file():
        raise FileNotFoundError(f"{config}: no such config file")
    document = yaml.safe_load(config.read_text()) or {}
    if not isinstance(document, dict):
        raise ValueError(f"{config}: expected a YAML mapping with a 'model' section")
    model = dict(document.get("model") or {})
    if "class_path" in model:  # a run's saved config.yaml names the model's class (LightningCLI's subclass form)
        if model["class_path"] != f"{GSDModule.__module__}.{GSDModule.__qualname__}":
            raise ValueError(f"{config}: model.class_path: {model['class_path']} is not a GSD model (GSDModule)")
        model = dict(model.get("init_args") or {})
    if pretrained is not None:
        model["backbone_args"] = {**(model.get("backbone_args") or {}), "pretrained": pretrained}
    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(GSDModule, "model")
    parsed = parser.parse_object({"model": model})
    return parser.instantiate_classes(parsed).model


def load_trained_student(module, state_dict: dict[str, torch.Tensor], source: Path) -> int:
    """Load the checkpoint's ``student.*`` tensors; every trained student tensor must be there, and
    every tensor of the file must be one of the model's with its shape
    (:func:`~mirage_gsd.gsd.checkpoint_format.check_state_dict`).

    The gate (``loss.*``) is left out on purpose: it is not exported, and a config that changes
    the loss may change its shape. Returns the number of tensors loaded.
    """
    from mirage_gsd.gsd.checkpoint_format import TRAINING_ONLY_PREFIXES, check_state_dict

    check_state_dict(state_dict, {key: value.shape for key, value in module.state_dict().items()}, str(source),
                     optional=(*TRAINING_ONLY_PREFIXES, "loss."), unchecked=("loss.",))
    student_state = {key: value for key, value in state_dict.items() if key.startswith("student.")}
    trained = {name for name, p in module.named_parameters() if p.requires_grad and name.startswith("student.")}
    missing = trained - set(student_state)
    unknown = set(student_state) - set(module.state_dict())
    if missing or unknown:
        raise KeyError(
            f"{source}: checkpoint does not fit the rebuilt {module.backbone_name!r} student: "
            f"{len(missing)} trained tensors missing (e.g. {sorted(missing)[:2]}), "
            f"{len(unknown)} unknown (e.g. {sorted(unknown)[:2]}); do the LoRA settings or --config match?"
        )
    module.load_state_dict(student_state, strict=False)
    return len(student_state)


def load_module(ckpt: str | Path, config: str | Path | None = None, pretrained: str | None = None,
                backbone_args: dict[str, Any] | None = None, trust: bool | None = None,
                pretrained_option: str = "--pretrained", args_source: str | None = None):
    """The :class:`GSDModule` of ``ckpt`` with its trained student tensors loaded, in eval mode:
    the one checkpoint -> module loader (export, probe, the API).

    The module comes from ``config`` (a LightningCLI YAML) or the checkpoint's hyper-parameters;
    ``backbone_args`` update the recorded ones and ``pretrained`` replaces the base model the
    checkpoint names (a moved base folder). The file is read by :func:`mirage_gsd.io.read_checkpoint`
    (``weights_only`` unless ``trust``). A base model that is not there is refused naming
    ``pretrained_option``, the caller's way to set it (export's ``--pretrained`` by default).
    ``args_source`` names the file ``backbone_args`` come from (a models file): they are then a file's
    arguments, checked against what the checkpoint's backbone declares a file may set
    (:func:`~mirage_gsd.registry.check_file_options`), as the checkpoint's own are by ``read_hparams``.
    """
    from mirage_gsd.gsd.checkpoint_format import read_hparams, run_record
    from mirage_gsd.io import read_checkpoint
    from mirage_gsd.registry import PRETRAINED_FLAG, BaseModelNotFound, resolve_pretrained

    ckpt = Path(ckpt)
    checkpoint = read_checkpoint(ckpt, trust=trust)
    record = run_record(checkpoint, str(ckpt))
    hparams = read_hparams(checkpoint.get("hyper_parameters"), str(ckpt)) if config is None else {}
    if backbone_args and args_source is not None:
        from mirage_gsd.registry import check_file_options

        merged = {**(hparams.get("backbone_args") or {}), **backbone_args}
        check_file_options(hparams.get("backbone", "dpt_dinov2"), merged, args_source)
    recorded = (hparams.get("backbone_args") or {}).get("pretrained")
    pretrained = pretrained or (backbone_args or {}).get("pretrained")
    try:
        if config is None and isinstance(pretrained or recorded, str):
            resolve_pretrained(pretrained or recorded)  # fail before peft, Lightning and the model libraries load
        if config is not None:
            module = module_from_config(Path(config), pretrained)
        else:
            module = module_from_hparams(hparams, ckpt, pretrained, backbone_args)
    except BaseModelNotFound as err:  # the caller's option, not LightningCLI's
        raise BaseModelNotFound(f"{ckpt}: {str(err).replace(PRETRAINED_FLAG, pretrained_option)}") from None
    written_for = record.get("backbone")
    if written_for is not None and written_for != module.backbone_name:
        raise ValueError(f"{ckpt}: written for backbone {written_for!r}, but the model is {module.backbone_name!r}")
    load_trained_student(module, checkpoint["state_dict"], ckpt)
    return module.eval()
