"""Depth-Anything v1/v2 (DPT head on a DINOv2 encoder) through transformers.

Wraps ``DepthAnythingForDepthEstimation``: the relative models (S/B/L, v1 and v2) predict
disparity, the metric indoor/outdoor variants (``depth_estimation_type="metric"``, ``max_depth``
20 or 80) predict depth in metres. ``pretrained=None`` builds a tiny random model (the contract
default, used by tests and Mirage World); real weights come only through ``pretrained``.

Preprocessing runs on tensors, batched, on the images' device, and reproduces the official
Depth-Anything image processor (transformers ``DPTImageProcessor`` with ``size=518x518``,
``keep_aspect_ratio=True``, ``ensure_multiple_of=14``, bicubic, ImageNet mean/std):

- size rule: :func:`processed_size`, the processor's "scale as little as possible" rule;
  ``resize_rule="lower_bound"`` gives the original Depth-Anything repository's rule instead
  (both sides >= ``input_size``, rounded up to a multiple of 14);
- bicubic with antialias, as the torchvision backend of the processor does on tensors; the
  processor receives uint8 images and so rounds and clips the resized pixels, this adapter does
  not (float images in [0, 1]); the PIL backend uses PIL's bicubic kernel (a = -0.5 rather than
  torch's -0.75), so its pixels differ slightly while its size is the same.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

from backbones.base import DepthBackbone, checkpoint_activations, load_transformers_model
from backbones.budget import MAX_PROCESSING_SIDE, check_model_bytes, check_side, read_config_file
from backbones.options import PRETRAINED, SEED, Option

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PATCH_SIZE = 14
PRETRAINED_INPUT_SIZE = 518  # the official processors' size for every Depth-Anything checkpoint
TINY_INPUT_SIZE = 56

# Module names inside DepthAnythingForDepthEstimation; ``backbone.`` is the DINOv2 encoder, so
# nothing in ``neck.`` or ``head.`` can match. Both transformers 5.x names and the 4.x ones.
PATCH_EMBEDDING = r"backbone\.embeddings\.patch_embeddings\.projection"
ENCODER_MLP = r"backbone\.encoder\.layer\.\d+\.mlp\.(fc1|fc2|gate_proj|up_proj|down_proj|weights_in|weights_out)"
ENCODER_ATTENTION = (
    r"backbone\.encoder\.layer\.\d+\.attention\."
    r"(q_proj|k_proj|v_proj|o_proj|attention\.query|attention\.key|attention\.value|output\.dense)"
)

# A DINOv2 ViT-S/14 shrunk to 4 layers of width 32: ~0.14M parameters, runs in milliseconds.
TINY_BACKBONE: dict[str, Any] = {
    "model_type": "dinov2",
    "hidden_size": 32,
    "num_hidden_layers": 4,
    "num_attention_heads": 2,
    "mlp_ratio": 4,
    "image_size": TINY_INPUT_SIZE,
    "patch_size": PATCH_SIZE,
    "out_indices": [1, 2, 3, 4],
    "reshape_hidden_states": False,
}
TINY_MODEL: dict[str, Any] = {
    "patch_size": PATCH_SIZE,
    "reassemble_hidden_size": 32,
    "neck_hidden_sizes": [16, 32, 32, 32],
    "fusion_hidden_size": 16,
    "head_hidden_size": 8,
}

# Architecture sizes of the released Depth-Anything-V2 encoders, for building a model of the
# real shape without weights (parameter counts, meta-device checks): ``config=ARCHITECTURES["vitl"]``.
ARCHITECTURES: dict[str, dict[str, Any]] = {
    "vits": {
        "backbone_config": {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6,
                            "image_size": PRETRAINED_INPUT_SIZE, "out_indices": [3, 6, 9, 12]},
        "neck_hidden_sizes": [48, 96, 192, 384], "fusion_hidden_size": 64, "head_hidden_size": 32,
    },
    "vitb": {
        "backbone_config": {"hidden_size": 768, "num_hidden_layers": 12, "num_attention_heads": 12,
                            "image_size": PRETRAINED_INPUT_SIZE, "out_indices": [3, 6, 9, 12]},
        "neck_hidden_sizes": [96, 192, 384, 768], "fusion_hidden_size": 128, "head_hidden_size": 32,
    },
    "vitl": {
        "backbone_config": {"hidden_size": 1024, "num_hidden_layers": 24, "num_attention_heads": 16,
                            "image_size": PRETRAINED_INPUT_SIZE, "out_indices": [5, 12, 18, 24]},
        "neck_hidden_sizes": [256, 512, 1024, 1024], "fusion_hidden_size": 256, "head_hidden_size": 32,
    },
}


# What a file (checkpoint, export record, models.yaml) may set: sizes bounded, so a file cannot ask for a
# model or an image that does not fit; check_model_bytes counts the whole model on top of these.
_WIDTH = Option.integer(1, 4096)
TINY_CONFIG_OPTIONS: dict[str, Option] = {
    "backbone_config": Option.mapping({
        "model_type": Option.choice("dinov2"),
        "hidden_size": _WIDTH,
        "num_hidden_layers": Option.integer(1, 64),
        "num_attention_heads": Option.integer(1, 64),
        "mlp_ratio": Option.number(0.25, 16),
        "image_size": Option.integer(1, MAX_PROCESSING_SIDE),
        "patch_size": Option.integer(1, 64),
        "out_indices": Option.sequence(Option.integer(0, 64), most=8),
        "reshape_hidden_states": Option.flag(),
        "use_swiglu_ffn": Option.flag(),
        "layerscale_value": Option.number(0, 10),
        "drop_path_rate": Option.number(0, 1),
    }),
    "patch_size": Option.integer(1, 64),
    "reassemble_hidden_size": _WIDTH,
    "reassemble_factors": Option.sequence(Option.number(0.0625, 16), most=4, fewest=4),
    "neck_hidden_sizes": Option.sequence(_WIDTH, most=4, fewest=4),
    "fusion_hidden_size": _WIDTH,
    "head_hidden_size": _WIDTH,
    "head_in_index": Option.integer(-4, 3),
    "depth_estimation_type": Option.choice("relative", "metric"),
    "max_depth": Option.number(0, 10_000),
}
#: config attributes a file may override on a pretrained model: its output's kind, not its shapes
PRETRAINED_CONFIG_OPTIONS: dict[str, Option] = {
    "depth_estimation_type": Option.choice("relative", "metric"),
    "max_depth": Option.number(0, 10_000),
}


def _multiple_of(value: float, multiple: int, min_value: int = 0) -> int:
    # Python's round (half to even) on purpose: the processor uses it too
    rounded = round(value / multiple) * multiple
    if rounded < min_value:
        rounded = math.ceil(value / multiple) * multiple
    return int(rounded)


def processed_size(
    height: int,
    width: int,
    input_size: int = PRETRAINED_INPUT_SIZE,
    keep_aspect: bool = True,
    multiple: int = PATCH_SIZE,
    rule: Literal["processor", "lower_bound"] = "processor",
) -> tuple[int, int]:
    """Size ``(h, w)`` an image of ``(height, width)`` is resized to before the encoder.

    ``rule="processor"`` is transformers' DPT rule (``keep_aspect_ratio``/``ensure_multiple_of``):
    of the two scales to ``input_size``, keep the one closer to 1, round each side to the nearest
    multiple. ``rule="lower_bound"`` is the original Depth-Anything rule: the larger scale, so both
    sides reach ``input_size``, each side rounded to the nearest multiple not below it.
    ``keep_aspect=False`` resizes to the square ``input_size`` (rounded to the multiple).
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"dpt_dinov2.processed_size: image size must be positive, got {(height, width)}")
    scale_height, scale_width = input_size / height, input_size / width
    if rule == "processor":
        if keep_aspect:
            scale = scale_width if abs(1 - scale_width) < abs(1 - scale_height) else scale_height
            scale_height = scale_width = scale
        return _multiple_of(scale_height * height, multiple), _multiple_of(scale_width * width, multiple)
    if rule == "lower_bound":
        if keep_aspect:
            scale_height = scale_width = max(scale_height, scale_width)
        return (
            _multiple_of(scale_height * height, multiple, min_value=input_size),
            _multiple_of(scale_width * width, multiple, min_value=input_size),
        )
    raise ValueError(f"dpt_dinov2.processed_size: unknown rule {rule!r}; use 'processor' or 'lower_bound'")


def tiny_config(overrides: dict[str, Any] | None = None) -> DepthAnythingConfig:
    """The tiny default config with ``overrides`` applied (``backbone_config`` merges key by key).

    Widths and depths stay consistent: the neck's input width follows the encoder width and the
    four tapped layers spread over the encoder's depth unless the overrides name them.
    """
    overrides = dict(overrides or {})
    backbone_overrides = dict(overrides.pop("backbone_config", None) or {})
    backbone = {**TINY_BACKBONE, **backbone_overrides}
    layers = backbone["num_hidden_layers"]
    if "out_indices" not in backbone_overrides:
        backbone["out_indices"] = [max(1, round(layers * k / 4)) for k in range(1, 5)]
    fields = {**TINY_MODEL, "reassemble_hidden_size": backbone["hidden_size"], **overrides}
    return DepthAnythingConfig(backbone_config=backbone, **fields)


def _saved_input_size(pretrained: str) -> int | None:
    """The processing size in a local folder's ``preprocessor_config.json``, if there is one, within
    :data:`~backbones.budget.MAX_PROCESSING_SIDE` (a ``ValueError`` naming the file and key)."""
    config = Path(pretrained) / "preprocessor_config.json"
    if not config.is_file():
        return None
    size = read_config_file(config).get("size") or {}
    if not isinstance(size, dict):
        raise ValueError(f"{config}: size: expected a mapping of height/width, got {size!r}")
    key = "height" if size.get("height") is not None else "shortest_edge"
    if size.get(key) is None:
        return None
    return check_side(size[key], f"{config}: size.{key}")


class DPTDinoV2(DepthBackbone):
    """Depth-Anything (v1/v2, relative or metric) as a :class:`DepthBackbone`.

    Args:
        pretrained: local folder or hub id of a ``DepthAnythingForDepthEstimation`` checkpoint;
            ``None`` builds a tiny random model from :func:`tiny_config`.
        config: with ``pretrained=None``, overrides of the tiny config (e.g.
            ``{"depth_estimation_type": "metric", "max_depth": 20}`` or ``ARCHITECTURES["vitl"]``);
            with ``pretrained``, attributes set on the loaded config object (never loader
            arguments: :func:`backbones.base.load_transformers_model`).
        input_size: the processor's target size; ``None`` = 518 for pretrained models, 56 for the
            tiny one (so tests do not upsample 56x70 images to 420x518).
        keep_aspect: keep the aspect ratio when resizing (the official processors do).
        resize_rule: ``"processor"`` (transformers, default) or ``"lower_bound"`` (original repo).
        resize_output: ``True`` resizes the prediction back to the input ``(H, W)`` (bilinear) so
            full and crop predictions align with their images; ``False`` returns it at the
            processed size (multiples of 14).
        local_files_only: never touch the network in ``from_pretrained``.
        head_init_std: re-initialize the head's last conv with weights ~ N(0, std) (also for a
            pretrained model, e.g. a new head on a pretrained encoder).
        gradient_checkpointing: recompute the DINOv2 encoder's layer activations in backward
            instead of holding them (memory for compute; bench/memory.py has the figures).

    Random init: transformers initializes every conv with N(0, 0.02), which shrinks activations
    layer after layer, and the relative head ends in a ReLU, so a random model outputs ~1e-8 and
    mostly exact zeros. For ``pretrained=None`` the neck and head convolutions therefore get
    PyTorch's default (fan-in scaled) init and the last conv's bias starts at 1 (relative head),
    which puts its ReLU in the linear range; the ReLU stays, so a saved and reloaded model
    predicts the same.
    """

    lora_targets = rf"({PATCH_EMBEDDING}|{ENCODER_MLP})"
    file_options = {
        "pretrained": PRETRAINED,
        "config": Option.config(tiny=TINY_CONFIG_OPTIONS, pretrained=PRETRAINED_CONFIG_OPTIONS),
        "input_size": Option.integer(1, MAX_PROCESSING_SIDE, nullable=True),
        "keep_aspect": Option.flag(),
        "resize_rule": Option.choice("processor", "lower_bound"),
        "resize_output": Option.flag(),
        "local_files_only": Option.flag(),
        "head_init_std": Option.number(0, 10, nullable=True),
        "seed": SEED,
        "gradient_checkpointing": Option.flag(),
    }

    def __init__(
        self,
        pretrained: str | None = None,
        config: dict[str, Any] | None = None,
        input_size: int | None = None,
        keep_aspect: bool = True,
        resize_rule: Literal["processor", "lower_bound"] = "processor",
        resize_output: bool = True,
        local_files_only: bool = False,
        head_init_std: float | None = None,
        seed: int = 0,
        gradient_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        if resize_rule not in ("processor", "lower_bound"):
            raise ValueError(f"DPTDinoV2: unknown resize_rule {resize_rule!r}; use 'processor' or 'lower_bound'")
        saved_size = None
        if pretrained is None:
            # a forked RNG: the same random model every time (checkpoints of it can be rebuilt)
            built = tiny_config(config)
            check_model_bytes(lambda: DepthAnythingForDepthEstimation(built), "dpt_dinov2 config", built)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                self.model = DepthAnythingForDepthEstimation(built)
                self._reinit_decoder()
        else:
            saved_size = _saved_input_size(pretrained)  # first: a bad processor config fails before the weights load
            self.model = load_transformers_model(DepthAnythingForDepthEstimation, pretrained, config,
                                                 local_files_only=local_files_only)
        if head_init_std is not None:
            self._reinit_head_output(head_init_std)
        if gradient_checkpointing:
            checkpoint_activations(self.model.backbone)
        default = TINY_INPUT_SIZE if pretrained is None else (saved_size or PRETRAINED_INPUT_SIZE)
        self.input_size = input_size or default
        self.keep_aspect = keep_aspect
        self.resize_rule = resize_rule
        self.resize_output = resize_output
        # an instance attribute: relative vs metric is a property of the loaded checkpoint
        self.output = "depth" if self.model.config.depth_estimation_type == "metric" else "disparity"
        # buffers, so normalization follows the module to the images' device
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def _reinit_decoder(self) -> None:
        for module in itertools.chain(self.model.neck.modules(), self.model.head.modules()):
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                module.reset_parameters()
        last = self.model.head.conv3
        nn.init.constant_(last.bias, 1.0 if self.model.config.depth_estimation_type == "relative" else 0.0)

    def _reinit_head_output(self, std: float) -> None:
        last = self.model.head.conv3
        nn.init.normal_(last.weight, mean=0.0, std=std)
        nn.init.constant_(last.bias, 1.0 if self.model.config.depth_estimation_type == "relative" else 0.0)

    def lora_target_modules(self, include_attention: bool = False) -> str:
        """Patch embedding + every encoder MLP; ``include_attention`` adds q/k/v/output projections."""
        if include_attention:
            return rf"({PATCH_EMBEDDING}|{ENCODER_MLP}|{ENCODER_ATTENTION})"
        return self.lora_targets

    def probe_features(self) -> tuple[nn.Module, int]:
        """The head's first convolution: the fused neck's features, just before the depth decoding."""
        conv = self.model.head.conv1
        # with LoRA on the head (configs/ablations/lora_decoder.yaml) the conv is a wrapper holding it as base_layer
        return conv, getattr(conv, "base_layer", conv).out_channels

    def processed_size(self, height: int, width: int) -> tuple[int, int]:
        """Encoder input size for an image of ``(height, width)``; see :func:`processed_size`."""
        multiple = self.model.config.patch_size
        return processed_size(height, width, self.input_size, self.keep_aspect, multiple, self.resize_rule)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` (B, 3, H, W) in [0, 1] -> normalized pixel values (B, 3, h, w)."""
        self.check_images(images)
        size = self.processed_size(images.shape[-2], images.shape[-1])
        if size != tuple(images.shape[-2:]):
            images = F.interpolate(images, size=size, mode="bicubic", align_corners=False, antialias=True)
        return (images - self.pixel_mean.to(images.dtype)) / self.pixel_std.to(images.dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` (B, 3, H, W) in [0, 1] -> prediction (B, 1, H, W) (or the processed size
        with ``resize_output=False``): disparity for relative models, metres for metric ones."""
        prediction = self.model(pixel_values=self.preprocess(images)).predicted_depth.unsqueeze(1)
        if self.resize_output and prediction.shape[-2:] != images.shape[-2:]:
            prediction = F.interpolate(prediction, size=images.shape[-2:], mode="bilinear", align_corners=False)
        return prediction

    @torch.no_grad()
    def infer(self, images: torch.Tensor, network=None) -> tuple[torch.Tensor, torch.Tensor]:
        """As transformers' ``post_process_depth_estimation``: the prediction at the processing size,
        resized to the photo's bicubically (the bilinear resize of :meth:`forward`, kept for
        training, differs by up to 2.5e-3 relative)."""
        if not self.resize_output:
            return super().infer(images, network)
        with self._setting("resize_output", False):
            native = (network or self)(images)
        return F.interpolate(native, size=images.shape[-2:], mode="bicubic", align_corners=False), native

    def save_pretrained(self, path: str) -> None:
        """The transformers folder plus ``preprocessor_config.json`` with this adapter's input size,
        so ``AutoImageProcessor`` loads it and a reload processes at the same size."""
        from transformers import DPTImageProcessor

        self.model.save_pretrained(path)
        DPTImageProcessor(
            do_resize=True,
            size={"height": self.input_size, "width": self.input_size},
            keep_aspect_ratio=self.keep_aspect,
            ensure_multiple_of=self.model.config.patch_size,
            resample=3,  # bicubic
            image_mean=list(IMAGENET_MEAN),
            image_std=list(IMAGENET_STD),
            do_pad=False,
        ).save_pretrained(path)

    def encoder_parameters(self) -> Iterator[nn.Parameter]:
        """The DINOv2 encoder (embeddings, transformer layers, final norm)."""
        return self.model.backbone.parameters()

    def decoder_parameters(self) -> Iterator[nn.Parameter]:
        """The DPT neck (reassemble + fusion) and the depth head."""
        return itertools.chain(self.model.neck.parameters(), self.model.head.parameters())
