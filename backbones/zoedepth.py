"""ZoeDepth adapter: transformers ``ZoeDepthForDepthEstimation``, metric depth in metres.

Preprocessing follows transformers' ``ZoeDepthImageProcessor`` step by step, on tensors and batched
on the images' device: reflect-pad each side by ``int(sqrt(side / 2) * 3)`` pixels, resize the
padded image bilinearly (``align_corners=True``) towards ``processing_size`` keeping the aspect
ratio (the side whose scale is closer to 1 decides) with both sides rounded to a multiple of
``ensure_multiple_of``, then normalize with ``image_mean`` / ``image_std``. The prediction is
resized back to the padded frame, the padding cut off, and the result resized to ``output_size``.

Differences from the transformers processor, on purpose:

- the prediction is resized bilinearly (the processor's ``post_process_depth_estimation`` uses
  bicubic, which overshoots and can make depth negative near edges); ``output_size`` picks the
  final size, the input ``(H, W)`` by default;
- ``ensure_multiple_of`` defaults to 32 as in the original ZoeDepth and transformers 4.x; the
  transformers 5 processor's class default ``1/32`` rounds to nothing (a value below 1 read from
  a ``preprocessor_config.json`` is replaced by the default);
- a side that rounds to 0 becomes one multiple, and the pad is kept below the side length so
  that reflect padding works on tiny images.

``pretrained=None`` builds a tiny random model (BEiT encoder, 4 layers of width 32, 0.17M
parameters; ``config={"backbone_config": {"model_type": "dinov2"}}`` swaps in a tiny DINOv2).
transformers' own initialization (normal std 0.02, zero biases) shrinks activations layer after
layer until the metric head predicts ``softplus(0) = log 2`` everywhere, so the tiny model is
re-initialized (:func:`spread_init`): Kaiming-normal weights keep spatial variation alive, and the
seed bin centres are spread over the configured depth range.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from copy import deepcopy
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from backbones.base import DepthBackbone, checkpoint_activations, load_transformers_model, resolve_pretrained_file
from backbones.budget import MAX_PROCESSING_SIDE, check_model_bytes, check_side, read_config_file
from backbones.options import PRETRAINED, SEED, Option

PREPROCESSOR_CONFIG = "preprocessor_config.json"

# LoRA attaches to the encoder's patch embedding, attention output and MLP linears; anchored on
# ``backbone.`` so nothing in the neck or the heads matches. Names of transformers 5
# (``layers.N.attention.o_proj``, ``mlp.fc1``) and 4.x (``encoder.layer.N.output.dense``).
LORA_TARGET_PATTERN = (
    r"backbone\.(?:beit\.)?(?:"
    r"embeddings\.patch_embeddings\.projection"
    r"|(?:layers|encoder\.layer)\.\d+\.(?:"
    r"attention\.o_proj|attention\.output\.dense|intermediate\.dense|output\.dense"
    r"|mlp\.(?:fc1|fc2|gate_proj|up_proj|down_proj|weights_in|weights_out)))"
)
ATTENTION_TARGET_PATTERN = (
    r"backbone\.(?:beit\.)?(?:layers|encoder\.layer)\.\d+\.attention\."
    r"(?:q_proj|k_proj|v_proj|attention\.query|attention\.key|attention\.value)"
)

# Preprocessing of the released Intel/zoedepth-* checkpoints.
DEFAULT_PREPROCESSING: dict[str, Any] = {
    "size": (384, 512),
    "keep_aspect_ratio": True,
    "ensure_multiple_of": 32,
    "do_pad": True,
    "image_mean": (0.5, 0.5, 0.5),
    "image_std": (0.5, 0.5, 0.5),
}
TINY_PREPROCESSING: dict[str, Any] = {**DEFAULT_PREPROCESSING, "size": (64, 96), "ensure_multiple_of": 16}

TINY_BACKBONES: dict[str, dict[str, Any]] = {
    "beit": {
        "model_type": "beit",
        "image_size": 64,
        "patch_size": 16,
        "num_hidden_layers": 4,
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_attention_heads": 2,
        "use_relative_position_bias": True,
        "reshape_hidden_states": False,
        "out_features": ["stage1", "stage2", "stage3", "stage4"],
    },
    "dinov2": {
        "model_type": "dinov2",
        "image_size": 56,
        "patch_size": 14,
        "num_hidden_layers": 4,
        "hidden_size": 32,
        "num_attention_heads": 2,
        "mlp_ratio": 2,
        "reshape_hidden_states": False,
        "out_features": ["stage1", "stage2", "stage3", "stage4"],
    },
}
TINY_CONFIG: dict[str, Any] = {
    "neck_hidden_sizes": [8, 16, 32, 32],
    "fusion_hidden_size": 16,
    "bottleneck_features": 16,  # the metric head's bottleneck is the neck's last fused map
    "num_relative_features": 8,
    "bin_embedding_dim": 16,
    "num_attractors": [4, 4, 2, 1],
    "bin_configurations": [{"n_bins": 16, "min_depth": 0.001, "max_depth": 10.0}],
}

OutputSize = Literal["input", "native"] | tuple[int, int]

# What a file (checkpoint, export record, models.yaml) may set: sizes bounded, and the whole model
# counted by check_model_bytes on top of these.
_WIDTH = Option.integer(1, 4096)
_SIDES = Option.sequence(Option.integer(1, MAX_PROCESSING_SIDE), most=2, fewest=2)
TINY_CONFIG_OPTIONS: dict[str, Option] = {
    "backbone_config": Option.mapping({
        "model_type": Option.choice(*TINY_BACKBONES),
        "image_size": Option.integer(1, MAX_PROCESSING_SIDE),
        "patch_size": Option.integer(1, 64),
        "num_hidden_layers": Option.integer(1, 64),
        "hidden_size": _WIDTH,
        "intermediate_size": Option.integer(1, 16_384),
        "num_attention_heads": Option.integer(1, 64),
        "mlp_ratio": Option.number(0.25, 16),
        "use_relative_position_bias": Option.flag(),
        "reshape_hidden_states": Option.flag(),
        "out_features": Option.sequence(Option.choice(*(f"stage{k}" for k in range(65))), most=8),
        "out_indices": Option.sequence(Option.integer(0, 64), most=8),
    }),
    "neck_hidden_sizes": Option.sequence(_WIDTH, most=4, fewest=4),
    "fusion_hidden_size": _WIDTH,
    "bottleneck_features": _WIDTH,
    "num_relative_features": _WIDTH,
    "bin_embedding_dim": _WIDTH,
    "num_attractors": Option.sequence(Option.integer(1, 1024), most=8),
    "bin_configurations": Option.sequence(Option.mapping({
        "n_bins": Option.integer(1, 1024), "min_depth": Option.number(0, 10_000),
        "max_depth": Option.number(0, 10_000), "name": Option.text(most=64),
    }), most=4),
    "bin_centers_type": Option.choice("softplus", "normed"),
    "max_temp": Option.number(0, 1000),
    "min_temp": Option.number(0, 1000),
}


def processing_shape(
    height: int, width: int, size: tuple[int, int], keep_aspect_ratio: bool, multiple: int
) -> tuple[int, int]:
    """Network input size for an (already padded) image of ``height`` x ``width``.

    The ZoeDepth processor rule: scale towards ``size``; with ``keep_aspect_ratio`` both sides use
    the scale closer to 1; each side is rounded to the nearest multiple of ``multiple``.
    """
    scale_height, scale_width = size[0] / height, size[1] / width
    if keep_aspect_ratio:
        if abs(1 - scale_width) < abs(1 - scale_height):
            scale_height = scale_width
        else:
            scale_width = scale_height

    def to_multiple(value: float) -> int:
        return max(multiple, int(round(value / multiple)) * multiple)

    return to_multiple(scale_height * height), to_multiple(scale_width * width)


def reflect_padding(height: int, width: int) -> tuple[int, int]:
    """ZoeDepth's border padding ``int(sqrt(side / 2) * 3)``, kept below the side for reflect mode."""
    pad_height = min(int(math.sqrt(height / 2) * 3), height - 1)
    pad_width = min(int(math.sqrt(width / 2) * 3), width - 1)
    return pad_height, pad_width


def spread_init(model: nn.Module) -> None:
    """Re-initialize a random ZoeDepth so its prediction varies over the image (see module doc)."""
    for module in model.modules():
        if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
            if module.bias is not None:
                nn.init.zeros_(module.bias)
    head = model.metric_head
    if getattr(head, "bin_centers_type", None) == "softplus" and hasattr(head, "seed_bin_regressor"):
        last = head.seed_bin_regressor.conv2
        bins = last.out_channels
        low, high = head.min_depth, head.max_depth
        centers = torch.linspace(low + (high - low) / (2 * bins), high - (high - low) / (2 * bins), bins)
        with torch.no_grad():
            last.bias.copy_(centers + torch.log(-torch.expm1(-centers)))  # inverse softplus


def _check_output_size(output_size: Any) -> OutputSize:
    if output_size in ("input", "native"):
        return output_size
    if isinstance(output_size, (tuple, list)) and len(output_size) == 2:
        return (int(output_size[0]), int(output_size[1]))
    raise ValueError(f"backbones/zoedepth.py: output_size must be 'input', 'native' or (h, w), got {output_size!r}")


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    merged = deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = deepcopy(value)
    return merged


def _tiny_config(overrides: dict[str, Any]) -> dict[str, Any]:
    overrides = deepcopy(overrides)
    backbone_overrides = overrides.pop("backbone_config", None) or {}
    family = backbone_overrides.get("model_type", "beit")
    if family not in TINY_BACKBONES:
        raise ValueError(
            f"backbones/zoedepth.py: no tiny defaults for backbone model_type {family!r}; "
            f"choose one of {sorted(TINY_BACKBONES)} or load a pretrained folder"
        )
    config = _merge(TINY_CONFIG, overrides)
    config["backbone_config"] = _merge(TINY_BACKBONES[family], backbone_overrides)
    return config


def _read_preprocessing(pretrained: str) -> dict[str, Any]:
    """Preprocessing from the checkpoint's ``preprocessor_config.json``, defaults where absent; the file
    read within its budget and each value checked (sides within :data:`~backbones.budget.MAX_PROCESSING_SIDE`),
    a bad one a ``ValueError`` naming the file and key."""
    path = resolve_pretrained_file(pretrained, PREPROCESSOR_CONFIG)
    if path is None:
        return dict(DEFAULT_PREPROCESSING)
    return _checked_preprocessing(read_config_file(path), path)


def _checked_preprocessing(stored: dict[str, Any], path: Path) -> dict[str, Any]:
    """The defaults with each value ``stored`` in ``path`` checked and laid over them."""
    preprocessing = dict(DEFAULT_PREPROCESSING)
    size = stored.get("size")
    if isinstance(size, dict) and "height" in size and "width" in size:
        preprocessing["size"] = (check_side(size["height"], f"{path}: size.height"),
                                 check_side(size["width"], f"{path}: size.width"))
    elif isinstance(size, int):
        preprocessing["size"] = (check_side(size, f"{path}: size"),) * 2
    for key in ("keep_aspect_ratio", "do_pad"):
        if key in stored:
            if not isinstance(stored[key], bool):
                raise ValueError(f"{path}: {key}: expected true or false, got {stored[key]!r}")
            preprocessing[key] = stored[key]
    for key in ("image_mean", "image_std"):
        if key in stored:
            value = stored[key]
            if not (isinstance(value, list) and len(value) == 3
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
                raise ValueError(f"{path}: {key}: expected 3 finite numbers, got {str(value)[:80]}")
            preprocessing[key] = value
    multiple = stored.get("ensure_multiple_of")
    if isinstance(multiple, (int, float)) and not isinstance(multiple, bool) and multiple >= 1:
        preprocessing["ensure_multiple_of"] = check_side(int(multiple), f"{path}: ensure_multiple_of")
    return preprocessing


class ZoeDepth(DepthBackbone):
    """ZoeDepth (BEiT or DINOv2 encoder, DPT neck, metric bins head) predicting metric depth.

    Args:
        pretrained: local folder or hub id of a ``ZoeDepthForDepthEstimation`` checkpoint; a local
            folder loads offline. ``None`` builds a tiny random model from ``config``.
        config: ``ZoeDepthConfig`` overrides of the tiny defaults (``None`` for ``pretrained``);
            ``backbone_config`` is merged into the tiny BEiT, or the tiny DINOv2 when its
            ``model_type`` is ``"dinov2"``.
        processing_size: ``(height, width)`` the processor scales towards; default from the
            checkpoint's ``preprocessor_config.json`` (384 x 512 for Intel's), 64 x 96 when tiny.
        ensure_multiple_of: rounding of the network input sides; default 32 (16 when tiny).
        keep_aspect_ratio: scale both sides alike (default ``True``).
        pad: ZoeDepth's reflect padding against border artifacts (default ``True``).
        output_size: ``"input"`` resizes the prediction to the input ``(H, W)``; ``(h, w)`` to a
            fixed size; ``"native"`` keeps the network's resolution (padding cut off).
        seed: seed of the tiny random model (the global RNG is left untouched).
        gradient_checkpointing: recompute the encoder's (BEiT / DINOv2) layer activations in
            backward instead of holding them (memory for compute).
    """

    output = "depth"
    lora_targets = LORA_TARGET_PATTERN
    file_options = {
        "pretrained": PRETRAINED,
        "config": Option.config(tiny=TINY_CONFIG_OPTIONS),  # a pretrained model takes no overrides
        "processing_size": Option.sequence(Option.integer(1, MAX_PROCESSING_SIDE), most=2, fewest=2, nullable=True),
        "ensure_multiple_of": Option.integer(1, MAX_PROCESSING_SIDE, nullable=True),
        "keep_aspect_ratio": Option.flag(nullable=True),
        "pad": Option.flag(nullable=True),
        "output_size": Option.any_of(Option.choice("input", "native"), _SIDES),
        "seed": SEED,
        "gradient_checkpointing": Option.flag(),
    }

    def __init__(
        self,
        pretrained: str | None = None,
        config: dict[str, Any] | None = None,
        processing_size: tuple[int, int] | None = None,
        ensure_multiple_of: int | None = None,
        keep_aspect_ratio: bool | None = None,
        pad: bool | None = None,
        output_size: OutputSize = "input",
        seed: int = 0,
        gradient_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        from transformers import ZoeDepthConfig, ZoeDepthForDepthEstimation

        if pretrained is not None:
            if config:
                raise ValueError("backbones/zoedepth.py: pass either `pretrained` or `config` overrides, not both")
            preprocessing = _read_preprocessing(pretrained)  # first: a bad processor config fails before the weights load
            self.model = load_transformers_model(ZoeDepthForDepthEstimation, pretrained)
        else:
            built = ZoeDepthConfig(**_tiny_config(config or {}))
            check_model_bytes(lambda: ZoeDepthForDepthEstimation(built), "zoedepth config", built)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                self.model = ZoeDepthForDepthEstimation(built)
                spread_init(self.model)
            preprocessing = dict(TINY_PREPROCESSING)
        self.model.eval()
        if gradient_checkpointing:
            checkpoint_activations(self.model.backbone)

        patch_size = self.model.config.backbone_config.patch_size
        if ensure_multiple_of is None:
            ensure_multiple_of = preprocessing["ensure_multiple_of"]
            if ensure_multiple_of % patch_size:
                ensure_multiple_of = patch_size  # a DINOv2 encoder (patch 14) does not divide 32
        self.processing_size = tuple(processing_size or preprocessing["size"])
        self.ensure_multiple_of = int(ensure_multiple_of)
        self.keep_aspect_ratio = preprocessing["keep_aspect_ratio"] if keep_aspect_ratio is None else keep_aspect_ratio
        self.pad = preprocessing["do_pad"] if pad is None else pad
        self.output_size = _check_output_size(output_size)
        self.register_buffer("image_mean", torch.tensor(preprocessing["image_mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(preprocessing["image_std"]).view(1, 3, 1, 1), persistent=False)

    # ---------------------------------------------------------------- preprocessing
    def preprocess(self, images: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        """``images`` (B, 3, H, W) in [0, 1] -> network input (B, 3, h, w) and the (pad_h, pad_w) used."""
        self.check_images(images)
        height, width = images.shape[-2:]
        padding = reflect_padding(height, width) if self.pad else (0, 0)
        if padding != (0, 0):
            images = F.pad(images, (padding[1], padding[1], padding[0], padding[0]), mode="reflect")
        shape = processing_shape(
            images.shape[-2], images.shape[-1], self.processing_size, self.keep_aspect_ratio, self.ensure_multiple_of
        )
        images = F.interpolate(images, size=shape, mode="bilinear", align_corners=True)
        images = (images - self.image_mean) / self.image_std
        return images, padding

    def postprocess(
        self, depth: torch.Tensor, input_size: tuple[int, int], padding: tuple[int, int]
    ) -> torch.Tensor:
        """Network depth (B, 1, h, w) -> (B, 1, *output size) with the reflect padding removed."""
        height, width = input_size
        pad_height, pad_width = padding
        if self.output_size == "native":
            rows = round(depth.shape[-2] * pad_height / (height + 2 * pad_height))
            cols = round(depth.shape[-1] * pad_width / (width + 2 * pad_width))
            return depth[..., rows : depth.shape[-2] - rows, cols : depth.shape[-1] - cols]
        depth = F.interpolate(
            depth, size=(height + 2 * pad_height, width + 2 * pad_width), mode="bilinear", align_corners=False
        )
        depth = depth[..., pad_height : pad_height + height, pad_width : pad_width + width]
        if isinstance(self.output_size, tuple) and self.output_size != (height, width):
            depth = F.interpolate(depth, size=self.output_size, mode="bilinear", align_corners=False)
        return depth

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` (B, 3, H, W) in [0, 1] -> metric depth (B, 1, *output size), metres."""
        pixel_values, padding = self.preprocess(images)
        dtype = next(self.model.parameters()).dtype
        depth = self.model(pixel_values=pixel_values.to(dtype)).predicted_depth
        return self.postprocess(depth.unsqueeze(1), tuple(images.shape[-2:]), padding)

    # ---------------------------------------------------------------- contract
    @property
    def prediction_size(self) -> tuple[int, int] | None:
        return self.output_size if isinstance(self.output_size, tuple) else None

    def lora_target_modules(self, include_attention: bool = False) -> list[str]:
        """Full names (inside ``self.model``) of the encoder modules LoRA attaches to.

        Names rather than the regex: peft matches a list by suffix, so they still match when LoRA
        is injected into a wrapper of ``self.model``.
        """
        import re

        pattern = LORA_TARGET_PATTERN + (f"|{ATTENTION_TARGET_PATTERN}" if include_attention else "")
        model = self.model.get_base_model() if hasattr(self.model, "get_base_model") else self.model
        layers = (name for name, module in model.named_modules() if isinstance(module, (nn.Linear, nn.Conv2d)))
        names = (name.removesuffix(".base_layer") for name in layers)  # named as before a peft wrap
        return [name for name in names if re.fullmatch(pattern, name)]

    def encoder_parameters(self) -> Iterator[nn.Parameter]:
        """The BEiT / DINOv2 encoder (``model.backbone``)."""
        return self.model.backbone.parameters()

    def decoder_parameters(self) -> Iterator[nn.Parameter]:
        """Everything else: the DPT neck, the relative head and the metric bins head."""
        encoder = {id(parameter) for parameter in self.model.backbone.parameters()}
        return (parameter for parameter in self.model.parameters() if id(parameter) not in encoder)

    def save_pretrained(self, path: str) -> None:
        """Write the transformers checkpoint plus a ``preprocessor_config.json`` of this adapter's settings."""
        self.model.save_pretrained(path)
        preprocessing = {
            "image_processor_type": "ZoeDepthImageProcessor",
            "do_rescale": True,
            "rescale_factor": 1 / 255,
            "do_resize": True,
            "size": {"height": self.processing_size[0], "width": self.processing_size[1]},
            "resample": 2,  # PIL bilinear
            "keep_aspect_ratio": self.keep_aspect_ratio,
            "ensure_multiple_of": self.ensure_multiple_of,
            "do_pad": self.pad,
            "do_normalize": True,
            "image_mean": self.image_mean.flatten().tolist(),
            "image_std": self.image_std.flatten().tolist(),
        }
        (Path(path) / PREPROCESSOR_CONFIG).write_text(json.dumps(preprocessing, indent=2) + "\n")
