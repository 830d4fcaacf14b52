"""``python -m mirage_gsd export``: fold a trained adapter into its backbone, save it in the library's format.

    python -m mirage_gsd export --ckpt ADAPTER.ckpt --out DIR [--config CONFIG.yaml] [--probe-size H W]

A GSD checkpoint holds only what training changed (LoRA tensors or the finetuned group, and the
plane gate) plus Lightning's ``hyper_parameters``. Export rebuilds the :class:`GSDModule` from
those hyper-parameters (or from ``--config``, a LightningCLI YAML whose ``model`` section is used),
loads the trained student tensors, merges LoRA into the base weights (peft ``merge_and_unload``;
``finetune: encoder | decoder`` has nothing to merge) and calls the adapter's ``save_pretrained``:
DIR is an ordinary transformers (``config.json`` + ``model.safetensors``) or diffusers
(``unet/``, ``vae/``, ...) folder that loads without importing mirage_gsd. The gate is training
machinery and is not exported.

Two checks run on a seeded random batch and are printed and written to ``DIR/mirage_export.json``:

- ``max_abs_diff``: max |merged - unmerged| of the student's prediction (merging must be exact
  up to float rounding);
- ``reload.max_abs_diff``: the exported folder loaded back through the adapter with
  ``reload.backbone_args`` (``pretrained: DIR`` plus the adapter's resolved preprocessing
  settings) against the merged student; these are the args to give
  ``model.backbone_args`` to predict with, or keep training from, the export.

A backbone built from random init (no ``pretrained``; tiny test models) is rebuilt from its
arguments, so the checkpoint only fits if the rebuild gives the same base: zoedepth and
unet_diffusion take a ``seed``; dpt_dinov2 draws from the global torch RNG.
"""

from __future__ import annotations

import inspect
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch is imported inside the functions: `python -m mirage_gsd --help` stays fast
    import torch

EXPORT_RECORD = "mirage_export.json"
DEFAULT_PROBE_SIZE = (64, 96)
_WEIGHT_SUFFIXES = (".safetensors", ".bin")
_LORA_KEY_MARKERS = ("lora_", ".base_layer.")


# --- rebuilding the module -------------------------------------------------------------------


def _read_checkpoint(ckpt: Path) -> dict:
    import torch

    if not ckpt.is_file():
        raise FileNotFoundError(f"{ckpt}: no such checkpoint")
    checkpoint = torch.load(ckpt, map_location="cpu", weights_only=False)
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise ValueError(f"{ckpt}: not a Lightning checkpoint (no 'state_dict')")
    return checkpoint


def module_from_hparams(hparams: dict[str, Any] | None, source: Path):
    """``GSDModule(**hparams)`` from a checkpoint's ``hyper_parameters`` (LightningCLI keys dropped)."""
    from mirage_gsd.lora import LoRASettings
    from mirage_gsd.module import GSDModule

    if not hparams:
        raise ValueError(f"{source}: the checkpoint holds no hyper_parameters; pass --config")
    # LightningCLI adds private keys (``_instantiator``, ``_class_path``) that are not init args
    kwargs = {key: value for key, value in dict(hparams).items() if not key.startswith("_")}
    if isinstance(kwargs.get("lora"), dict):
        kwargs["lora"] = LoRASettings(**kwargs["lora"])  # LightningCLI stores the dataclass as a dict
    try:
        return GSDModule(**kwargs)
    except TypeError as err:
        raise ValueError(f"{source}: its hyper_parameters do not fit GSDModule ({err}); pass --config") from err


def module_from_config(config: Path):
    """The ``GSDModule`` of a LightningCLI YAML (its ``model`` section), instantiated with jsonargparse."""
    import yaml
    from jsonargparse import ArgumentParser

    from mirage_gsd.module import GSDModule

    if not config.is_file():
        raise FileNotFoundError(f"{config}: no such config file")
    document = yaml.safe_load(config.read_text()) or {}
    if not isinstance(document, dict):
        raise ValueError(f"{config}: expected a YAML mapping with a 'model' section")
    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(GSDModule, "model")
    parsed = parser.parse_object({"model": document.get("model") or {}})
    return parser.instantiate_classes(parsed).model


def load_trained_student(module, state_dict: dict[str, torch.Tensor], source: Path) -> int:
    """Load the checkpoint's ``student.*`` tensors; every trained student tensor must be there.

    The gate (``loss.*``) is left out on purpose: it is not exported, and a config that changes
    the loss may change its shape. Returns the number of tensors loaded.
    """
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


def load_module(ckpt: str | Path, config: str | Path | None = None):
    """The :class:`GSDModule` of ``ckpt`` with its trained student tensors loaded, in eval mode."""
    ckpt = Path(ckpt)
    checkpoint = _read_checkpoint(ckpt)
    if config is not None:
        module = module_from_config(Path(config))
    else:
        module = module_from_hparams(checkpoint.get("hyper_parameters"), ckpt)
    written_for = checkpoint.get("mirage_gsd", {}).get("backbone")
    if written_for is not None and written_for != module.backbone_name:
        raise ValueError(f"{ckpt}: written for backbone {written_for!r}, but the model is {module.backbone_name!r}")
    load_trained_student(module, checkpoint["state_dict"], ckpt)
    return module.eval()


# --- checks ----------------------------------------------------------------------------------


def _json_value(value: Any) -> bool:
    if isinstance(value, (bool, int, float, str)) or value is None:
        return True
    return isinstance(value, (list, tuple)) and all(_json_value(v) for v in value)


def reload_arguments(backbone, folder: Path) -> dict[str, Any]:
    """Adapter kwargs that rebuild ``backbone`` from ``folder``: ``pretrained`` + its resolved settings.

    Every ``__init__`` argument the adapter keeps as a same-named plain attribute (sizes, flags,
    output size) is taken from the instance, so a model whose defaults depend on ``pretrained``
    (e.g. a tiny dpt_dinov2's input size) keeps its preprocessing. Weight-building arguments
    (``config``, ``seed``, re-inits) are not attributes and do not travel.
    """
    arguments: dict[str, Any] = {"pretrained": str(folder)}
    for name in inspect.signature(type(backbone).__init__).parameters:
        if name in ("self", "pretrained", "config") or name not in backbone.__dict__:
            continue
        value = backbone.__dict__[name]
        if _json_value(value):
            arguments[name] = list(value) if isinstance(value, tuple) else value
    return arguments


def saved_tensor_names(folder: Path) -> list[str]:
    """Names of every tensor in the ``.safetensors`` / ``.bin`` files under ``folder``."""
    import torch
    from safetensors import safe_open

    names = []
    for path in sorted(folder.rglob("*")):
        if path.suffix == ".safetensors":
            with safe_open(str(path), framework="pt") as handle:
                names.extend(handle.keys())
        elif path.suffix == ".bin":
            names.extend(torch.load(path, map_location="cpu", weights_only=True))
    return names


def _max_abs_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    if a.shape != b.shape:
        return math.inf
    return float((a.double() - b.double()).abs().max())


# --- export ----------------------------------------------------------------------------------


def export_checkpoint(
    ckpt: str | Path,
    out: str | Path,
    config: str | Path | None = None,
    probe_size: tuple[int, int] = DEFAULT_PROBE_SIZE,
    probe_batch: int = 2,
    seed: int = 0,
) -> dict[str, Any]:
    """Merge the adapter of ``ckpt`` into its backbone and save it to ``out`` (library format).

    Returns the record written to ``out/mirage_export.json``: backbone, finetune mode, source
    checkpoint, prediction type, model class, ``max_abs_diff`` (merged vs unmerged student on a
    seeded random batch of ``probe_batch`` images at ``probe_size`` = (H, W)) and ``reload``
    (adapter args for the export and the reloaded model's max abs diff to the merged student).
    """
    import torch

    with torch.no_grad():
        return _export(Path(ckpt), Path(out), config, probe_size, probe_batch, seed)


def _export(ckpt: Path, out: Path, config, probe_size, probe_batch: int, seed: int) -> dict[str, Any]:
    import torch

    from mirage_gsd.lora import has_lora, merge_lora
    from mirage_gsd.registry import create_backbone

    module = load_module(ckpt, config)
    student = module.student
    generator = torch.Generator().manual_seed(seed)
    images = torch.rand(probe_batch, 3, *probe_size, generator=generator)

    unmerged = student(images)
    if has_lora(student):
        merge_lora(student)
    merged = student(images)

    out.mkdir(parents=True, exist_ok=True)
    student.save_pretrained(str(out))
    adapter_leftovers = [n for n in saved_tensor_names(out) if any(m in n for m in _LORA_KEY_MARKERS)]
    if adapter_leftovers:
        raise RuntimeError(f"{out}: the export still holds adapter tensors, e.g. {adapter_leftovers[:2]}")

    arguments = reload_arguments(student, out)
    reloaded = create_backbone(module.backbone_name, **arguments).eval()
    record = {
        "backbone": module.backbone_name,
        "finetune": module.finetune,
        "source_checkpoint": str(ckpt.resolve()),
        "prediction_type": student.output,
        "model_class": f"{type(student.model).__module__}.{type(student.model).__qualname__}",
        "max_abs_diff": _max_abs_diff(merged, unmerged),
        "prediction_scale": float(unmerged.abs().max()),
        "probe": {"batch": probe_batch, "size": list(probe_size), "seed": seed},
        "reload": {"backbone_args": arguments, "max_abs_diff": _max_abs_diff(reloaded(images), merged)},
        "gate_exported": False,
    }
    (out / EXPORT_RECORD).write_text(json.dumps(record, indent=1) + "\n")
    return record


# --- command line ----------------------------------------------------------------------------


def add_export_parser(subparsers) -> None:
    """Register ``export`` on the ``python -m mirage_gsd`` sub-command parsers."""
    p = subparsers.add_parser(
        "export",
        help="merge a trained LoRA into its backbone and save it as a plain transformers/diffusers model",
        description=(
            "Rebuild the model from the checkpoint's hyper-parameters (or --config), merge the adapter "
            f"and save the backbone with save_pretrained; DIR/{EXPORT_RECORD} records the checks."
        ),
    )
    p.add_argument("--ckpt", required=True, type=Path, help="adapter checkpoint written by `fit`")
    p.add_argument("--out", required=True, type=Path, help="folder to write the exported model to")
    p.add_argument("--config", type=Path, default=None, help="LightningCLI YAML whose model section rebuilds the module")
    p.add_argument("--probe-size", nargs=2, type=int, default=DEFAULT_PROBE_SIZE, metavar=("H", "W"),
                   help=f"image size of the random check batch (default {DEFAULT_PROBE_SIZE[0]} {DEFAULT_PROBE_SIZE[1]})")
    p.set_defaults(handler=_run_export)


def _run_export(args) -> int:
    from rich.console import Console

    console = Console(stderr=True)
    try:
        record = export_checkpoint(args.ckpt, args.out, args.config, probe_size=tuple(args.probe_size))
    except (OSError, KeyError, ValueError, RuntimeError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err  # KeyError's str() adds quotes
        console.print(f"error: {message}", style="red", highlight=False, markup=False, soft_wrap=True)
        return 2
    print(f"max |merged - unmerged| = {record['max_abs_diff']:.3g} (prediction scale {record['prediction_scale']:.3g})")
    print(f"max |reloaded - merged| = {record['reload']['max_abs_diff']:.3g}")
    print(f"exported {record['backbone']} ({record['prediction_type']}) to {args.out}")
    return 0
