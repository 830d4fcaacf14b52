"""``export``: fold a trained adapter into its backbone and save it in the backbone library's own
format (transformers or diffusers ``save_pretrained``), so it loads without mirage_gsd; beside it a
model card (``README.md``), the adapter alone in peft's format (``adapter/``) and
``mirage_export.json`` with two checks on a seeded random batch: ``max_abs_diff`` (merged against
unmerged: merging is exact up to float rounding) and ``reload.max_abs_diff`` (the folder loaded
back through the adapter with ``reload.backbone_args``, the arguments to predict or train from it).
The module comes from :mod:`mirage_gsd.inference.checkpoint`; a randomly initialized base (tiny test
models) is rebuilt from its arguments, each adapter seeding its own init. The gate is training
machinery and is not exported.

An export folder is data to whoever loads it: :func:`read_export_record` reads the record back
checked (its backbone registered, ``reload.backbone_args`` only what the plugin declares a file may
set, its adapter and mask folders the export's own names), and the export writes no record its
reader would refuse."""

from __future__ import annotations

import inspect
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch is imported inside the functions: `python -m mirage_gsd --help` stays fast
    import torch

EXPORT_RECORD = "mirage_export.json"
MODEL_CARD = "README.md"
ADAPTER_FOLDER = "adapter"
MASK_FOLDER = "mirage_mask"
RESULT_FILES = ("mirage_test.json", "mirage_val.json")
DEFAULT_PROBE_SIZE = (64, 96)
_WEIGHT_SUFFIXES = (".safetensors", ".bin")
_LORA_KEY_MARKERS = ("lora_", ".base_layer.")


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


def saved_tensor_names(folder: Path, skip: tuple[str, ...] = (ADAPTER_FOLDER,)) -> list[str]:
    """Names of every tensor in the ``.safetensors`` / ``.bin`` files under ``folder``, except in
    its subfolders named in ``skip`` (the adapter-only copy)."""
    import torch
    from safetensors import safe_open

    names = []
    for path in sorted(folder.rglob("*")):
        if path.relative_to(folder).parts[0] in skip:
            continue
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
    pretrained: str | None = None,
    mask: str | Path | None = None,
    repair: str | None = None,
) -> dict[str, Any]:
    """Merge the adapter of ``ckpt`` into its backbone and save it to ``out`` (library format),
    with the model card and (LoRA) the adapter alone in ``out/adapter``.

    Returns the record written to ``out/mirage_export.json``: backbone, finetune mode, base model,
    source checkpoint, prediction type, model class, ``max_abs_diff`` (merged vs unmerged student
    on a seeded random batch of ``probe_batch`` images at ``probe_size`` = (H, W)) and ``reload``
    (adapter args for the export and the reloaded model's max abs diff to the merged student).
    ``pretrained`` replaces the base model the checkpoint names. ``mask`` (a mirage-mask checkpoint
    or folder) is written beside the model as ``out/mirage_mask/`` (safetensors + config) and the
    gated blend goes into the model card; :func:`mirage_gsd.inference.api.load_model` on the folder
    then gates the student (its teacher: the merged weights minus the saved adapter); with ``repair``
    (``"plane"``) it repairs the teacher inside the mask's gate instead (detect-and-repair).
    """
    import torch

    with torch.no_grad():
        record = _export(Path(ckpt), Path(out), config, probe_size, probe_batch, seed, pretrained)
        if mask is not None:
            record = _export_mask(Path(out), Path(mask), record, repair)
    return record


def _export_mask(out: Path, mask: Path, record: dict[str, Any], repair: str | None = None) -> dict[str, Any]:
    from mirage_gsd.gsd.mask.gate import check_repair
    from mirage_gsd.gsd.mask.network import load_mask_network, save_mask

    check_repair(repair, mask, "--repair")
    if not record["adapter"]:
        raise ValueError(f"--mask: {record['source_checkpoint']} was trained without LoRA: a gated export needs "
                         "the adapter (its teacher is the merged weights minus it)")
    network = load_mask_network(mask, option="--mask")
    save_mask(network, out / MASK_FOLDER)
    blend = ("the teacher, its disparity inside m' replaced by the plane of the ring around it (no student)"
             if repair == "plane" else "(1 - m') * teacher + m' * student, in disparity")
    record["mirage_mask"] = {"folder": MASK_FOLDER, "source": _portable_path(mask), **network.config(),
                             "repair": repair, "blend": blend}
    (out / EXPORT_RECORD).write_text(json.dumps(record, indent=1) + "\n")
    card = (out / MODEL_CARD).read_text()
    gate = network.gate
    card += "\n".join([
        "", "## Gated inference: the mirage mask", "",
        f"`{MASK_FOLDER}/` holds a small U-Net ({sum(p.numel() for p in network.parameters()):,} parameters, "
        f"RGB at {network.input_size[0]}x{network.input_size[1]}) giving the probability `m` that a pixel is "
        f"painted illusion. The answer: {blend}; `m'` is `m` from {gate.threshold:g} on"
        f"{' (1 there)' if gate.hard else ''}, dilated by a {gate.dilation}x{gate.dilation} square"
        + (f" plus {gate.dilation_share:g} of the detected region's size" if gate.dilation_share else "")
        + f" and blurred with sigma {gate.sigma:g} px" + (f" plus {gate.sigma_share:g} of it" if gate.sigma_share else "")
        + " (chosen on validation scenes); the teacher is this model without the adapter.",
        "", "```python", "from mirage_gsd.api import load_model",
        'model = load_model("EXPORT")              # tamed by the mask: the folder holds mirage_mask/',
        'teacher = load_model("EXPORT", who="teacher")   # the base model: the merged weights minus the adapter',
        'depth, (m, gate) = model.infer(image, return_mask=True)', "```", ""])
    (out / MODEL_CARD).write_text(card)
    return record


def _portable_path(path: Path) -> str:
    """``path`` relative to the working directory when it lies under it, else as given."""
    absolute, here = path.resolve(), Path.cwd().resolve()
    return absolute.relative_to(here).as_posix() if absolute.is_relative_to(here) else str(path)


def _export(ckpt: Path, out: Path, config, probe_size, probe_batch: int, seed: int, pretrained) -> dict[str, Any]:
    import torch

    from mirage_gsd.inference.checkpoint import load_module

    module = load_module(ckpt, config, pretrained)  # first: a missing base fails before peft loads
    from mirage_gsd.gsd.lora import count_trainable, has_lora, merge_lora, save_adapter
    from mirage_gsd.registry import check_file_options, create_backbone, portable_pretrained

    student = module.student
    base_model = (module.hparams.get("backbone_args") or {}).get("pretrained")
    base_model = portable_pretrained(base_model) if isinstance(base_model, str) else None
    generator = torch.Generator().manual_seed(seed)
    images = torch.rand(probe_batch, 3, *probe_size, generator=generator)

    unmerged = student(images)
    trained_parameters = count_trainable(student)[0]
    out.mkdir(parents=True, exist_ok=True)
    adapter = has_lora(student)
    if adapter:
        save_adapter(student, str(out / ADAPTER_FOLDER), base_model)
        # peft's placeholder card names the base by its absolute path; DIR/README.md is the card
        (out / ADAPTER_FOLDER / MODEL_CARD).unlink(missing_ok=True)
        merge_lora(student)
    merged = student(images)

    student.save_pretrained(str(out))
    adapter_leftovers = [n for n in saved_tensor_names(out) if any(m in n for m in _LORA_KEY_MARKERS)]
    if adapter_leftovers:
        raise RuntimeError(f"{out}: the export still holds adapter tensors, e.g. {adapter_leftovers[:2]}")

    arguments = reload_arguments(student, out)
    # what load_model will accept from the record: an export never writes arguments its reader refuses
    check_file_options(module.backbone_name, arguments, f"{out / EXPORT_RECORD}: reload.backbone_args")
    reloaded = create_backbone(module.backbone_name, **arguments).eval()
    arguments["pretrained"] = _portable_path(out)
    record = {
        "backbone": module.backbone_name,
        "finetune": module.finetune,
        "base_model": base_model,
        "adapter": ADAPTER_FOLDER if adapter else None,
        "trained_parameters": trained_parameters,
        "source_checkpoint": _portable_path(ckpt),
        "prediction_type": student.output,
        "model_class": f"{type(student.model).__module__}.{type(student.model).__qualname__}",
        "max_abs_diff": _max_abs_diff(merged, unmerged),
        "prediction_scale": float(unmerged.abs().max()),
        "probe": {"batch": probe_batch, "size": list(probe_size), "seed": seed},
        "reload": {"backbone_args": arguments, "max_abs_diff": _max_abs_diff(reloaded(images), merged)},
        "gate_exported": False,
    }
    (out / EXPORT_RECORD).write_text(json.dumps(record, indent=1) + "\n")
    (out / MODEL_CARD).write_text(model_card(module, record, ckpt))
    return record


# --- reading an export back ------------------------------------------------------------------


def read_export_record(folder: Path) -> dict[str, Any]:
    """``folder/mirage_export.json`` as written by :func:`export_checkpoint`, checked as data before
    anything is built from it: a JSON mapping within the config budget, ``backbone`` a registered
    plugin, ``reload.backbone_args`` what that plugin declares a file may set
    (:func:`~mirage_gsd.registry.check_file_options`), ``adapter`` and ``mirage_mask.folder`` the
    export's own folder names (nothing outside the folder). A refusal is a ``ValueError`` naming the
    file and the key."""
    from backbones.budget import read_config_file
    from mirage_gsd.registry import check_file_options, list_backbones

    path = folder / EXPORT_RECORD
    if not path.is_file():
        raise FileNotFoundError(f"{folder}: not a mirage_gsd export (no {EXPORT_RECORD}); load a plugin by name instead")
    record = read_config_file(path)
    registered = list_backbones()
    if record.get("backbone") not in registered:
        raise ValueError(f"{path}: backbone: {str(record.get('backbone'))[:80]!r} is not a registered backbone "
                         f"({', '.join(registered)})")
    reload = record.get("reload") or {}
    if not isinstance(reload, dict):
        raise ValueError(f"{path}: reload: expected a mapping, got a {type(reload).__name__}")
    check_file_options(record["backbone"], reload.get("backbone_args"), f"{path}: reload.backbone_args")
    if record.get("adapter") not in (None, ADAPTER_FOLDER):
        raise ValueError(f"{path}: adapter: expected {ADAPTER_FOLDER!r} or null, got {str(record['adapter'])[:80]!r}")
    mask = record.get("mirage_mask")
    if mask is not None and (not isinstance(mask, dict) or mask.get("folder") != MASK_FOLDER):
        raise ValueError(f"{path}: mirage_mask.folder: expected {MASK_FOLDER!r}, got {str(mask)[:80]}")
    if mask is not None and mask.get("repair") not in (None, "plane"):
        raise ValueError(f"{path}: mirage_mask.repair: expected 'plane' or null, got {str(mask.get('repair'))[:80]!r}")
    return record


# --- model card ------------------------------------------------------------------------------


def _beside_checkpoint(ckpt: Path, name: str) -> Path | None:
    """``name`` in the checkpoint's folder or the one above, or the newest ``lightning_logs/version_*/name``."""
    for folder in (ckpt.parent, ckpt.parent.parent):
        if (folder / name).is_file():
            return folder / name
        versions = sorted(folder.glob(f"lightning_logs/version_*/{name}"), key=lambda path: path.stat().st_mtime)
        if versions:
            return versions[-1]
    return None


def _sidecar_mapping(path: Path, parse) -> dict:
    """A run folder's side file (``config.yaml``, ``mirage_*.json``) as a mapping, or ``{}`` when it
    cannot be read or is no mapping: the card is written from what it can trust, a folder someone
    else made included (a list or a broken file there must not stop the export). ``parse(text,
    where)`` reads the text (:func:`mirage_gsd.io.parse_json` for JSON: its depth is capped)."""
    from mirage_gsd.io import read_text

    try:
        value = parse(read_text(path), str(path))  # a regular file within the text cap: a FIFO cannot hang the export
    except Exception:  # noqa: BLE001 - any unreadable side file is the same as an absent one
        return {}
    return value if isinstance(value, dict) else {}


def _mapping(value) -> dict:
    return value if isinstance(value, dict) else {}


def results_for(ckpt: Path) -> Path | None:
    """The result file (``mirage_test.json``, else ``mirage_val.json``; the newest of each) beside the
    checkpoint's run folder that scored this very checkpoint: its ``scored.checkpoint.sha256``
    equals the file's. A result of another checkpoint, or of a running fit, is never quoted."""
    from mirage_gsd.io import file_digest, parse_json

    digest = file_digest(ckpt)
    for name in RESULT_FILES:  # the test table first, else a validation table
        candidates = []
        for folder in (ckpt.parent, ckpt.parent.parent):
            candidates += [folder / name, *folder.glob(f"lightning_logs/version_*/{name}")]
        matching = []
        for path in candidates:
            scored = _mapping(_mapping(_sidecar_mapping(path, parse_json).get("scored")).get("checkpoint"))
            if scored.get("sha256") == digest:
                matching.append(path)
        if matching:
            return max(matching, key=lambda path: path.stat().st_mtime)
    return None


def _scores_section(ckpt: Path) -> list[str]:
    from mirage_gsd.console import format_change, format_score, score_label
    from mirage_gsd.io import parse_json

    found = results_for(ckpt)
    if found is None:
        return [f"Not measured: no `mirage_test.json` or `mirage_val.json` beside the run scored `{ckpt.name}` "
                "itself (`python -m mirage_gsd test --ckpt_path CKPT` writes one that records the checkpoint's hash)."]
    table = _sidecar_mapping(found, parse_json)
    keys = ("dcs", "ccs", "bg_r2")
    size = table.get("prediction_size")
    size = size if isinstance(size, list) else None
    scored = table["scored"]
    limit = scored.get("limit_batches")
    limited = "" if limit in (None, 1.0) else f", limited to {limit} batches"
    lines = [
        f"From `{found.name}`: the {scored.get('split', '?')} split, {_mapping(table.get('student')).get('n', '?')} instances"
        f"{limited}, predictions at {'x'.join(map(str, size)) if size else 'an unrecorded size'} "
        f"(DCS/CCS depend on the resolution), scored on this checkpoint ({scored['checkpoint']['sha256'][:19]}...).",
        "",
        "| model | " + " | ".join(score_label(key) for key in keys) + " |",
        "|---|" + "---:|" * len(keys),
    ]
    for who in ("teacher", "student"):
        if isinstance(table.get(who), dict):
            lines.append(f"| {who} | " + " | ".join(format_score(key, _number(table[who].get(key))) for key in keys)
                         + " |")
    if isinstance(table.get("delta_pct"), dict):
        lines.append("| change | " + " | ".join(format_change(_number(table["delta_pct"].get(key))) for key in keys)
                     + " |")
    return lines


def _number(value):
    """A score read from a side file, or None (printed as not measured) when it is not a number."""
    return value if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def describe_base(base_model: str | None, backbone: str) -> str:
    """The base model as a reader of the card can load it: a hub id as is, a package asset with
    where it comes from, a local folder said to be one."""
    if not base_model:
        return f"random init of the `{backbone}` adapter (a test model)"
    if base_model.startswith("mirage_gsd/assets/"):
        asset = base_model.removeprefix("mirage_gsd/")
        return (f"`{base_model}`, shipped inside the mirage-gsd package (`pip install mirage-gsd`; the folder is "
                f"`importlib.resources.files('mirage_gsd') / '{asset}'`)")
    if Path(base_model).expanduser().is_absolute() or Path(base_model).exists():
        return f"`{base_model}`, a local folder of the machine that trained it (not a hub id)"
    return f"`{base_model}` (Hugging Face hub id)"


def _data_section(ckpt: Path) -> list[str]:
    import yaml

    config = _beside_checkpoint(ckpt, "config.yaml")
    data = _mapping(_sidecar_mapping(config, lambda text, _: yaml.safe_load(text)).get("data")) if config else None
    if data and "class_path" in data:  # the data class's values, as LightningCLI's subclass mode saves them
        data = _mapping(data.get("init_args"))
    if not data:
        return ["Training data: not recorded beside the checkpoint (no LightningCLI `config.yaml`)."]
    shown = ("root", "manifest", "negatives", "full_size", "crop_size", "batch_size", "negative_ratio")
    return ["Training data (LightningCLI `config.yaml` of the run):", ""] + [
        f"- `{key}`: `{data[key]}`" for key in shown if data.get(key) is not None
    ]


def model_card(module, record: dict[str, Any], ckpt: Path) -> str:
    """``README.md`` of an export: what it is, how it was trained and measured, how to load it."""
    hparams = module.hparams
    lora = hparams.get("lora") or {}
    lora = lora if isinstance(lora, dict) else vars(lora)
    base = describe_base(record["base_model"], record["backbone"])
    if record["finetune"] == "lora":
        targets = lora.get("target_modules")
        targets = f"`{targets}`" if targets else "the backbone's defaults"
        if lora.get("include_attention"):
            targets += " + attention"
        method = (f"LoRA r={lora.get('r', 16)}, alpha={lora.get('alpha', 32)}, dropout {lora.get('dropout', 0.05)}, "
                  f"bias {lora.get('bias', 'none')}, targets: {targets}")
    else:
        method = f"full finetuning of the {record['finetune']} (no adapter)"
    trainable, total = record["trained_parameters"], sum(p.numel() for p in module.student.parameters())
    library = "diffusers" if record["backbone"] == "unet_diffusion" else "transformers"
    lines = [
        f"# {record['backbone']} GSD student",
        "",
        "Grounded Self-Distillation (mirage-gsd): a student distilled from its frozen teacher to flatten "
        "painted 3D illusions and keep real geometry; the adapter is merged into the base weights.",
        "",
        f"- base model: {base}",
        f"- method: {method}",
        f"- parameters: {total:,} in the exported model; the training changed {trainable:,}" if trainable
        else f"- parameters: {total:,}",
        f"- prediction: {record['prediction_type']} (`{record['model_class']}`)",
        f"- checkpoint: `{Path(record['source_checkpoint']).name}`",
        "",
        *_data_section(ckpt),
        "",
        "## Scores (3D-Mirage: DCS, CCS, background R²)",
        "",
        *_scores_section(ckpt),
        "",
        "## Loading",
        "",
        "```python",
    ]
    if library == "transformers":
        lines += [
            "from transformers import AutoImageProcessor, AutoModelForDepthEstimation, pipeline",
            'model = AutoModelForDepthEstimation.from_pretrained("EXPORT")',
            'depth = pipeline("depth-estimation", model="EXPORT")(image)["predicted_depth"]',
        ]
    else:
        lines += [
            "from diffusers import MarigoldDepthPipeline",
            'pipe = MarigoldDepthPipeline.from_pretrained("EXPORT")',
            "depth = pipe(image, num_inference_steps=1).prediction",
        ]
    lines.append("```")
    if record["backbone"] == "zoedepth":
        lines += ["", "transformers' ZoeDepth post-processing (and so `pipeline`) needs torchvision."]
    if record["backbone"] == "unet_diffusion":
        lines += ["", "`text_encoder/` is the base pipeline's own, or an empty-prompt encoder that only "
                  "reproduces the embedding of `\"\"` (Marigold encodes nothing else)."]
    if record["adapter"]:
        lines += [
            "",
            f"The adapter alone (`{record['adapter']}/`, peft format) applies to the base model:",
            "",
            "```python",
            "from peft import PeftModel",
            f'student = PeftModel.from_pretrained(base, "EXPORT/{record["adapter"]}")  # base: the {library} model of the base',
            "```",
        ]
    return "\n".join(lines) + "\n"
