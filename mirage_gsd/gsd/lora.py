"""What the student trains, and the frozen teacher it is distilled against.

The paper's recipe is LoRA on the encoder (r=16, alpha=32, dropout 0.05, bias none, targets the
backbone names in ``lora_target_modules``), injected with peft into ``backbone.model`` in place:
``backbone.model`` keeps its library class, so the adapter's own code and
``backbone.model.save_pretrained`` keep working. The peft wrapper that owns the adapters is kept
beside it (not as a submodule, so the weights are not registered twice) and gives:

- the teacher without a copy: :func:`adapters_disabled` (peft ``disable_adapter``);
- export: :func:`merge_lora` (peft ``merge_and_unload``) leaves plain modules behind, so
  ``backbone.model.save_pretrained(folder)`` writes an ordinary transformers/diffusers checkpoint;
- small checkpoints: :func:`lora_state_dict` / :func:`load_lora_state_dict` (adapter weights only).
- sharing the adapter alone: :func:`save_adapter` (peft ``save_pretrained``), and attaching one back
  (:func:`attach_saved_adapter`) from settings the project reads itself (:func:`read_adapter_config`):
  peft never reads a file's config, where keys such as ``megatron_core`` (a module to import) or
  ``init_lora_weights`` (an SVD of every weight) would choose code and memory.

Every adapter is sized before peft builds it (:func:`check_adapter_budget`: its rank and its
parameters within :mod:`backbones.budget`).

Ablations finetune the whole encoder or decoder instead (``mode="encoder" | "decoder"``); the
student's own weights then move, so the teacher must be a frozen copy taken before training:
:func:`make_teacher` builds the right one for each mode.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import torch
from peft import LoraConfig, PeftModel, get_peft_model, get_peft_model_state_dict, set_peft_model_state_dict
from torch import nn

from backbones.base import DepthBackbone, lora_parameter_count
from backbones.budget import MAX_ADAPTER_PARAMETERS, MAX_LORA_RANK, BudgetExceeded, read_config_file

FinetuneMode = Literal["lora", "encoder", "decoder"]
FINETUNE_MODES = ("lora", "encoder", "decoder")
_PEFT_ATTRIBUTE = "_lora_peft_model"
_LORA_MARKERS = ("lora_A", "lora_B", "lora_embedding_A", "lora_embedding_B", "lora_magnitude_vector")


@dataclass
class LoRASettings:
    """LoRA hyper-parameters; the defaults are the paper's."""

    r: int = 16
    alpha: int = 32
    dropout: float = 0.05
    bias: Literal["none", "all", "lora_only"] = "none"
    include_attention: bool = False
    #: overrides the backbone's own targets (peft form: a regex string or a list of name suffixes)
    target_modules: list[str] | str | None = None
    #: (beyond the paper) modules trained in full (peft ``modules_to_save``: a trainable copy beside the
    #: original, which the teacher keeps), e.g. the patch embedding; name suffixes
    modules_to_save: list[str] | None = None

    def lora_config(self, backbone: DepthBackbone) -> LoraConfig:
        targets = self.target_modules
        if targets is None:
            targets = backbone.lora_target_modules(include_attention=self.include_attention)
        if not targets:
            raise ValueError(f"mirage_gsd/gsd/lora.py: {type(backbone).__name__} names no LoRA target modules")
        return LoraConfig(
            r=self.r, lora_alpha=self.alpha, lora_dropout=self.dropout, bias=self.bias, target_modules=targets,
            modules_to_save=self.modules_to_save,
        )


# Checkpoints written from Python keep LoRASettings in their hyper-parameters; let
# `torch.load(weights_only=True)` (LightningCLI's --ckpt_path) accept it.
torch.serialization.add_safe_globals([LoRASettings])


def is_lora_parameter(name: str) -> bool:
    """Whether a parameter name (from ``named_parameters``) belongs to a LoRA adapter."""
    return any(f".{marker}." in f".{name}" for marker in _LORA_MARKERS)


def has_lora(backbone: DepthBackbone) -> bool:
    return _peft_model(backbone, required=False) is not None


def _peft_model(backbone: DepthBackbone, required: bool = True) -> PeftModel | None:
    peft_model = backbone.__dict__.get(_PEFT_ATTRIBUTE)
    if peft_model is None and required:
        raise RuntimeError(f"mirage_gsd/gsd/lora.py: {type(backbone).__name__} has no LoRA adapters; call apply_lora first")
    return peft_model


def adapter_parameters(model: nn.Module, config: LoraConfig) -> int:
    """The parameters peft would add to ``model`` for ``config``: LoRA's ``r (in + out)`` on every
    targeted Linear (``r (in k k + out)`` on a Conv2d) plus the full copy of each ``modules_to_save``,
    counted from the modules' shapes before anything is built."""
    from peft.tuners.tuners_utils import check_target_module_exists

    targets = [name for name, module in model.named_modules()
               if name and isinstance(module, (nn.Linear, nn.Conv2d)) and check_target_module_exists(config, name)]
    saved = sum(parameter.numel() for name, module in model.named_modules()
                if name and any(name == kept or name.endswith(f".{kept}") for kept in config.modules_to_save or ())
                for parameter in module.parameters())
    return lora_parameter_count(model, targets, config.r) + saved


def check_adapter_budget(model: nn.Module, config: LoraConfig, where: str) -> None:
    """Refuse, naming ``where``, an adapter whose rank passes :data:`~backbones.budget.MAX_LORA_RANK`
    or whose parameters (:func:`adapter_parameters`) pass :data:`~backbones.budget.MAX_ADAPTER_PARAMETERS`."""
    if not 1 <= config.r <= MAX_LORA_RANK:
        raise BudgetExceeded(f"{where}: r = {config.r} is outside [1, {MAX_LORA_RANK}] (backbones.budget.MAX_LORA_RANK)")
    count = adapter_parameters(model, config)
    if count > MAX_ADAPTER_PARAMETERS:
        raise BudgetExceeded(f"{where}: r = {config.r} on its targets is {count:,} adapter parameters, over the budget "
                             f"of {MAX_ADAPTER_PARAMETERS:,} (backbones.budget.MAX_ADAPTER_PARAMETERS)")


def apply_lora(backbone: DepthBackbone, settings: LoRASettings | None = None) -> DepthBackbone:
    """Inject LoRA adapters into ``backbone.model`` in place and freeze everything else.

    Returns the same ``backbone``; only LoRA weights (and biases if ``settings.bias`` says so)
    require grad afterwards. The adapter is sized first (:func:`check_adapter_budget`).
    """
    if has_lora(backbone):
        raise RuntimeError(f"mirage_gsd/gsd/lora.py: {type(backbone).__name__} already has LoRA adapters")
    settings = settings or LoRASettings()
    model = backbone.model
    config = settings.lora_config(backbone)
    check_adapter_budget(model, config, "model.lora")
    backbone.requires_grad_(False)  # non-model parameters of the adapter, if any, stay frozen too
    peft_model = get_peft_model(model, config)
    if peft_model.base_model.model is not model:
        raise RuntimeError("mirage_gsd/gsd/lora.py: peft did not inject into backbone.model in place")
    # plain attribute, not a submodule: the wrapper holds the same weights as backbone.model
    object.__setattr__(backbone, _PEFT_ATTRIBUTE, peft_model)
    # peft creates its dropout modules in training mode; follow the backbone's current mode
    backbone.train(backbone.training)
    return backbone


@contextmanager
def adapters_disabled(backbone: DepthBackbone) -> Iterator[DepthBackbone]:
    """Run ``backbone`` as the frozen base model (the teacher) inside the ``with`` block."""
    with _peft_model(backbone).disable_adapter():
        yield backbone


def merge_lora(backbone: DepthBackbone) -> DepthBackbone:
    """Fold the adapters into the base weights and remove every LoRA module (for export).

    Afterwards ``backbone.model`` holds plain library modules (its parameters stay frozen) and
    ``backbone.model.save_pretrained(folder)`` writes an ordinary checkpoint.
    """
    peft_model = _peft_model(backbone)
    backbone.model = peft_model.merge_and_unload()
    del backbone.__dict__[_PEFT_ATTRIBUTE]
    return backbone


def save_adapter(backbone: DepthBackbone, folder: str, base_model: str | None = None) -> None:
    """The adapter alone in peft's format (``adapter_config.json`` + ``adapter_model.safetensors``),
    for ``PeftModel.from_pretrained(base, folder)``; ``base_model`` is the name the config records."""
    peft_model = _peft_model(backbone)
    config = peft_model.peft_config[peft_model.active_adapter]
    recorded = config.base_model_name_or_path
    config.base_model_name_or_path = base_model  # not the absolute folder the base happened to load from
    try:
        # no token embeddings are adapted; "auto" would ask the hub about the base model's config
        peft_model.save_pretrained(folder, safe_serialization=True, save_embedding_layers=False)
    finally:
        config.base_model_name_or_path = recorded


#: the settings of an ``adapter_config.json`` the project reads (what :func:`save_adapter` writes), each with its check
ADAPTER_SETTINGS = {
    "r": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "lora_alpha": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
    "lora_dropout": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1,
                     "a number in [0, 1)"),
    "bias": (lambda v: v in ("none", "all", "lora_only"), "none, all or lora_only"),
    "target_modules": (lambda v: isinstance(v, str) or (isinstance(v, list) and all(isinstance(n, str) for n in v)),
                       "a regex or a list of names"),
    "modules_to_save": (lambda v: v is None or (isinstance(v, list) and all(isinstance(n, str) for n in v)),
                        "a list of names or null"),
}
#: keys that describe the adapter and configure nothing: read past, never handed on
ADAPTER_RECORD_KEYS = ("base_model_name_or_path", "revision", "peft_version", "inference_mode", "auto_mapping",
                       "task_type", "peft_type")


def read_adapter_config(folder: str) -> LoraConfig:
    """The :class:`LoraConfig` of a saved adapter, built by the project from ``folder/adapter_config.json``
    read as data (within the config budget): ``peft_type`` LORA, the settings of
    :data:`ADAPTER_SETTINGS` checked, every other key at peft's default (a file that sets
    ``megatron_core``, ``init_lora_weights``, ``rank_pattern``, ... is refused naming the key);
    a refusal is a ``ValueError`` naming the file."""
    path = f"{folder}/adapter_config.json"
    stored = read_config_file(path)
    if stored.get("peft_type", "LORA") != "LORA" or stored.get("task_type") is not None:
        raise ValueError(f"{path}: peft_type/task_type: expected a plain LORA adapter, got "
                         f"{str(stored.get('peft_type'))[:40]!r}/{str(stored.get('task_type'))[:40]!r}")
    defaults = {key: sorted(value) if isinstance(value, set) else value for key, value in LoraConfig().to_dict().items()}
    for key in sorted(stored, key=str):
        if key in ADAPTER_SETTINGS:
            check, expected = ADAPTER_SETTINGS[key]
            if not check(stored[key]):
                raise ValueError(f"{path}: {key}: expected {expected}, got {repr(stored[key])[:80]}")
        elif key not in ADAPTER_RECORD_KEYS and (key not in defaults or stored[key] != defaults[key]):
            raise ValueError(f"{path}: {key}: refused {repr(stored[key])[:80]}: an adapter of this project sets it "
                             f"at peft's default ({defaults.get(key, 'not a LoRA setting')!r})")
    settings = {key: stored[key] for key in ADAPTER_SETTINGS if key in stored}
    return LoraConfig(**settings)


def _check_saved_ranks(folder: str, rank: int) -> None:
    """The saved LoRA matrices have the config's rank (``lora_A`` (r, in), ``lora_B`` (out, r)), read
    from the safetensors header: a mismatch is one line, not peft's size-mismatch traceback."""
    from pathlib import Path

    from mirage_gsd.io import check_safetensors_file

    weights = Path(folder) / "adapter_model.safetensors"
    if not weights.is_file():
        return
    for name, (_, shape) in check_safetensors_file(weights).items():
        axis = 0 if ".lora_A." in name else 1 if ".lora_B." in name else None
        if axis is not None and (len(shape) < 2 or shape[axis] != rank):
            raise ValueError(f"{weights}: tensor {name!r} has shape {list(shape)}, not of rank {rank} "
                             "as adapter_config.json says")


def attach_saved_adapter(backbone: DepthBackbone, folder: str, sign: float = 1.0) -> DepthBackbone:
    """Attach the adapter ``save_adapter`` wrote to ``folder`` to ``backbone.model``, frozen, its
    update multiplied by ``sign``: ``-1`` on a merged export gives back the base model with the
    adapter on and the merged student with it off, one set of weights for a gated student.

    The folder is checked as data first (:func:`mirage_gsd.io.check_pretrained_folder`), its settings
    read by :func:`read_adapter_config` and the adapter sized (:func:`check_adapter_budget`) before
    peft builds it from that config (peft reads only the weights: safetensors, or ``.bin`` with
    ``weights_only``)."""
    from peft import PeftModel

    from mirage_gsd.io import check_pretrained_folder

    if has_lora(backbone):
        raise RuntimeError(f"mirage_gsd/gsd/lora.py: {type(backbone).__name__} already has LoRA adapters")
    model = backbone.model
    check_pretrained_folder(folder, adapter=True)
    config = read_adapter_config(folder)
    check_adapter_budget(model, config, f"{folder}/adapter_config.json")
    _check_saved_ranks(folder, config.r)
    peft_model = PeftModel.from_pretrained(model, folder, config=config, is_trainable=False)
    if peft_model.base_model.model is not model:
        raise RuntimeError("mirage_gsd/gsd/lora.py: peft did not inject into backbone.model in place")
    if sign != 1.0:
        with torch.no_grad():
            for name, parameter in peft_model.named_parameters():
                if ".lora_B." in name:
                    parameter.mul_(sign)
    backbone.requires_grad_(False)
    object.__setattr__(backbone, _PEFT_ATTRIBUTE, peft_model)
    backbone.train(backbone.training)
    return backbone


def lora_state_dict(backbone: DepthBackbone) -> dict[str, torch.Tensor]:
    """The adapter weights only (peft's key format), detached copies."""
    state = get_peft_model_state_dict(_peft_model(backbone))
    return {key: value.detach().clone() for key, value in state.items()}


def load_lora_state_dict(backbone: DepthBackbone, state_dict: dict[str, torch.Tensor]) -> None:
    """Load :func:`lora_state_dict` output into a backbone that has the same adapters."""
    peft_model = _peft_model(backbone)
    expected = set(get_peft_model_state_dict(peft_model))
    unknown, missing = set(state_dict) - expected, expected - set(state_dict)
    if unknown or missing:
        raise KeyError(
            f"mirage_gsd/gsd/lora.py: LoRA state dict does not fit {type(backbone).__name__}: "
            f"{len(unknown)} unknown keys (e.g. {sorted(unknown)[:2]}), {len(missing)} missing (e.g. {sorted(missing)[:2]})"
        )
    set_peft_model_state_dict(peft_model, state_dict)


def count_trainable(module: nn.Module) -> tuple[int, int]:
    """``(trainable, total)`` parameter counts, shared parameters counted once."""
    trainable = total = 0
    for parameter in module.parameters():
        total += parameter.numel()
        trainable += parameter.numel() if parameter.requires_grad else 0
    return trainable, total


def trainable_summary(module: nn.Module, label: str = "LoRA") -> str:
    """One line, e.g. ``"LoRA: 1,234 trainable of 56,789 (2.17%)"``."""
    trainable, total = count_trainable(module)
    share = 100.0 * trainable / total if total else 0.0
    return f"{label}: {trainable:,} trainable of {total:,} ({share:.2f}%)"


def configure_finetuning(
    backbone: DepthBackbone, mode: FinetuneMode = "lora", settings: LoRASettings | None = None
) -> DepthBackbone:
    """Make the student: LoRA on the encoder (the paper), or full finetuning of one group.

    ``mode="encoder"`` / ``"decoder"`` unfreeze exactly ``backbone.encoder_parameters()`` /
    ``backbone.decoder_parameters()``; build the teacher with :func:`make_teacher` before training.
    """
    if mode == "lora":
        return apply_lora(backbone, settings)
    if mode not in FINETUNE_MODES:
        raise ValueError(f"mirage_gsd/gsd/lora.py: unknown finetuning mode {mode!r}; use one of {FINETUNE_MODES}")
    backbone.requires_grad_(False)
    group = backbone.encoder_parameters() if mode == "encoder" else backbone.decoder_parameters()
    for parameter in group:
        parameter.requires_grad_(True)
    return backbone


class FrozenTeacher(nn.Module):
    """The teacher's prediction, never trained, always in eval mode and without gradients.

    ``mode="lora"``: the student itself with its adapters disabled; it holds no weights of its own
    (the student is referenced, not registered, so a checkpoint stores it once).
    ``mode="encoder" | "decoder"``: a frozen deep copy taken at construction; it is a registered
    submodule, so it moves with the LightningModule to the student's device.
    """

    def __init__(self, backbone: DepthBackbone, mode: FinetuneMode = "lora") -> None:
        super().__init__()
        if mode not in FINETUNE_MODES:
            raise ValueError(f"mirage_gsd/gsd/lora.py: unknown finetuning mode {mode!r}; use one of {FINETUNE_MODES}")
        self.mode = mode
        if mode == "lora":
            _peft_model(backbone)  # fail now, not at the first batch
            self._student = [backbone]  # a list keeps nn.Module from registering the student here
            self.frozen = None
        else:
            self._student = []
            self.frozen = copy.deepcopy(backbone).requires_grad_(False).eval()
        self.output = backbone.output

    def train(self, mode: bool = True) -> FrozenTeacher:
        return super().train(False)  # dropout off and norm statistics fixed, whatever the caller says

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` (B, 3, H, W) in [0, 1] -> the teacher's prediction (B, 1, h, w)."""
        if self.frozen is not None:
            return self.frozen(images)
        student = self._student[0]
        was_training = student.training
        student.eval()
        try:
            with adapters_disabled(student):
                return student(images)
        finally:
            student.train(was_training)


    def infer(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`DepthBackbone.infer` of the adapter behind this teacher, run with the teacher's weights."""
        adapter = self.frozen if self.frozen is not None else self._student[0]
        return adapter.infer(images, network=self)


def make_teacher(backbone: DepthBackbone, mode: FinetuneMode = "lora") -> FrozenTeacher:
    """Teacher for ``mode``; for ``"encoder"``/``"decoder"`` call it before the first optimizer step."""
    return FrozenTeacher(backbone, mode)
