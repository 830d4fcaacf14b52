"""Marigold-style diffusion adapter: diffusers VAE + UNet, one denoising step, affine-invariant depth.

The forward pass is the single-step Marigold recipe, batched on the images' device:

1. images [0, 1] -> [-1, 1], resized so the longer side equals ``processing_resolution``
   (bilinear, antialiased; ``0`` keeps the input size), replicate-padded on the bottom/right to a
   multiple of the VAE's downscaling factor (what diffusers' ``MarigoldDepthPipeline`` does);
2. image latent = mean of the VAE posterior times ``scaling_factor`` (the VAE encoder runs without
   gradients: it is frozen and nothing upstream of it trains);
3. depth latent = zeros, or seeded Gaussian noise (``depth_latent_init="noise"``): the same field
   for every image of a given size, so a batch, a crop view and a full view are comparable;
4. one UNet call at the scheduler's one-step timestep (``T - 1`` for Marigold's
   ``timestep_spacing="trailing"``) on the concatenation ``[image latent, depth latent]``
   (8 channels), conditioned on the empty-prompt text embedding;
5. the scheduler's single step, in closed form so that gradients flow: ``x0`` from the model
   output by ``prediction_type`` (``v_prediction``, ``epsilon`` or ``sample``), then DDIM's
   ``sqrt(a_prev) x0 + sqrt(1 - a_prev) eps`` with ``a_prev`` its final alpha (1 with
   ``set_alpha_to_one``; Marigold v1-1 ships ``false``, which adds 3% of ``eps``) or LCM's
   ``c_out x0 + c_skip x_t``; ``clip_sample`` / thresholding are not applied;
6. VAE decode, mean over the 3 channels, clip to [-1, 1] (``clip_prediction``, as the pipeline),
   affine to [0, 1], padding cut, resized (bilinear) to ``output_size``, the input size by default.

``output == "depth"``: Marigold predicts affine-invariant depth in [0, 1] (0 near, 1 far), not
disparity; scale and shift are unknown.

The empty-text conditioning is the registered buffer ``empty_text_embedding`` of shape
``(1, sequence, cross_attention_dim)`` (``(1, 2, 1024)`` for Marigold), broadcast over the batch, so
no text encoder is needed at run time. Loading a folder takes it, in this order, from the
``empty_text_embedding`` argument (a ``.pt`` file), ``empty_text_embedding.pt`` in the folder
(written by :meth:`UNetDiffusion.save_pretrained`), or the folder's ``text_encoder/`` + ``tokenizer/``
run once on ``""`` (what the pipeline computes) and then dropped.

:meth:`UNetDiffusion.save_pretrained` writes a folder ``MarigoldDepthPipeline.from_pretrained``
loads with no extra arguments. Its ``text_encoder/`` + ``tokenizer/`` are the base folder's own
when the embedding came from them; otherwise (a tiny random model, an embedding file or override)
they are an *empty-prompt encoder* (:func:`empty_prompt_encoder`): a 0-layer CLIP text model and a
2-token tokenizer whose output for ``""`` is exactly the embedding, and meaningless for any other
prompt (Marigold only ever encodes ``""``).

Agreement with ``MarigoldDepthPipeline`` (same folder, ``num_inference_steps=1``,
``ensemble_size=1``, the same ``processing_resolution``): equal to float rounding when the
pipeline starts from the same depth latent: ``latents=torch.zeros(...)`` for
``depth_latent_init="zeros"`` (this adapter's default), or
``generator=torch.Generator().manual_seed(noise_seed)`` for ``depth_latent_init="noise"`` and one
image a call. The pipeline's own default is fresh noise (``generator=None``): a different depth
latent every call, so its prediction moves from call to call and away from the zeros start.

Parameter groups: ``self.model`` is the UNet, the part LoRA adapts. ``encoder_parameters()`` is
the UNet's contracting half (``conv_in``, time embedding, down blocks, mid block) and
``decoder_parameters()`` its expanding half (up blocks, output norm and conv): a partition of the
UNet. The VAE is the fixed latent codec: frozen (``requires_grad=False``) and in neither group.

LoRA targets: every ``nn.Linear`` and ``nn.Conv2d`` of the UNet except the timestep-embedding
layers (``time_embedding.*`` and each resnet's ``time_emb_proj``). With a single fixed timestep
those layers see a constant input, so an adapter on them is only a bias change; leaving them out
is also what reproduces the 3D-Mirage paper's count for Marigold (16.2M parameters, 1.87%, at
r=16; see :func:`marigold_lora_parameter_count`). ``include_time_embedding=True`` adds them.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from copy import deepcopy
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from backbones.base import (
    DepthBackbone,
    checkpoint_activations,
    load_diffusers_model,
    load_transformers_model,
    lora_parameter_count,
    resolve_pretrained_file,
)
from backbones.budget import MAX_PROCESSING_SIDE, check_model_bytes, check_side, read_config_file
from backbones.options import PRETRAINED, SEED, Option

EMPTY_TEXT_FILE = "empty_text_embedding.pt"
MODEL_INDEX = "model_index.json"
DEFAULT_PROCESSING_RESOLUTION = 768  # Marigold's recommended value
TIME_EMBEDDING_NAMES = ("time_embedding.", "time_emb_proj")
ENCODER_CHILDREN = (
    "conv_in", "time_proj", "time_embedding", "class_embedding", "add_embedding", "down_blocks", "mid_block"
)

TINY_VAE: dict[str, Any] = {
    "in_channels": 3,
    "out_channels": 3,
    "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D"],
    "up_block_types": ["UpDecoderBlock2D", "UpDecoderBlock2D"],
    "block_out_channels": [8, 16],
    "layers_per_block": 1,
    "latent_channels": 4,
    "norm_num_groups": 4,
    "sample_size": 64,
}
TINY_UNET: dict[str, Any] = {
    "sample_size": 32,
    "in_channels": 8,  # image latent + depth latent
    "out_channels": 4,
    "down_block_types": ["DownBlock2D", "CrossAttnDownBlock2D"],
    "up_block_types": ["CrossAttnUpBlock2D", "UpBlock2D"],
    "block_out_channels": [16, 32],
    "layers_per_block": 1,
    "cross_attention_dim": 16,
    "attention_head_dim": 4,
    "norm_num_groups": 8,
    "use_linear_projection": True,
}
# Marigold v1-1's scheduler, with set_alpha_to_one so that diffusers' one-step DDIM lands on x0.
TINY_SCHEDULER: dict[str, Any] = {
    "num_train_timesteps": 1000,
    "beta_schedule": "scaled_linear",
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "prediction_type": "v_prediction",
    "timestep_spacing": "trailing",
    "rescale_betas_zero_snr": True,
    "clip_sample": False,
    "set_alpha_to_one": True,
}
TINY_TEXT_SEQUENCE = 2  # Marigold's empty prompt is [BOS, EOS]
TINY_PROCESSING_RESOLUTION = 64

# Marigold's UNet: Stable Diffusion 2 with an 8-channel input.
MARIGOLD_UNET: dict[str, Any] = {
    "sample_size": 96,
    "in_channels": 8,
    "out_channels": 4,
    "down_block_types": ["CrossAttnDownBlock2D"] * 3 + ["DownBlock2D"],
    "up_block_types": ["UpBlock2D"] + ["CrossAttnUpBlock2D"] * 3,
    "block_out_channels": [320, 640, 1280, 1280],
    "layers_per_block": 2,
    "cross_attention_dim": 1024,
    "attention_head_dim": [5, 10, 20, 20],
    "use_linear_projection": True,
    "norm_num_groups": 32,
}

OutputSize = Literal["input", "native"] | tuple[int, int]

#: the one-step schedulers :func:`_one_step_scales` has a closed form for: a scheduler config may name no other
SCHEDULERS = ("DDIMScheduler", "LCMScheduler")
#: scheduler sizes that allocate (tables of that many timesteps), bounded wherever they are read
SCHEDULER_STEP_KEYS = ("num_train_timesteps", "original_inference_steps")
MAX_SCHEDULER_STEPS = 10_000

# What a file (checkpoint, export record, models.yaml) may set: sizes bounded, and the whole model
# counted by check_model_bytes on top of these.
_WIDTH = Option.integer(1, 4096)
_CHANNELS = Option.integer(1, 64)
_DOWN_BLOCKS = Option.choice("DownBlock2D", "CrossAttnDownBlock2D", "DownEncoderBlock2D")
_UP_BLOCKS = Option.choice("UpBlock2D", "CrossAttnUpBlock2D", "UpDecoderBlock2D")
_BLOCKS = {
    "down_block_types": Option.sequence(_DOWN_BLOCKS, most=8),
    "up_block_types": Option.sequence(_UP_BLOCKS, most=8),
    "block_out_channels": Option.sequence(_WIDTH, most=8),
    "layers_per_block": Option.integer(1, 8),
    "norm_num_groups": Option.integer(1, 256),
    "sample_size": Option.integer(1, MAX_PROCESSING_SIDE),
    "in_channels": _CHANNELS,
    "out_channels": _CHANNELS,
}
TINY_CONFIG_OPTIONS: dict[str, Option] = {
    "unet": Option.mapping({
        **_BLOCKS,
        "cross_attention_dim": _WIDTH,
        "attention_head_dim": Option.any_of(Option.integer(1, 1024), Option.sequence(Option.integer(1, 1024), most=8)),
        "use_linear_projection": Option.flag(),
    }),
    "vae": Option.mapping({**_BLOCKS, "latent_channels": _CHANNELS, "scaling_factor": Option.number(0, 100)}),
    "scheduler": Option.mapping({
        "num_train_timesteps": Option.integer(1, MAX_SCHEDULER_STEPS),
        "beta_schedule": Option.choice("linear", "scaled_linear", "squaredcos_cap_v2"),
        "beta_start": Option.number(0, 1),
        "beta_end": Option.number(0, 1),
        "prediction_type": Option.choice("v_prediction", "epsilon", "sample"),
        "timestep_spacing": Option.choice("leading", "trailing", "linspace"),
        "rescale_betas_zero_snr": Option.flag(),
        "clip_sample": Option.flag(),
        "set_alpha_to_one": Option.flag(),
        "steps_offset": Option.integer(0, MAX_SCHEDULER_STEPS),
    }),
    "text_sequence": Option.integer(1, 77),
}


def unwrap(model: nn.Module) -> nn.Module:
    """The library model inside a peft wrapper (``PeftModel``), or ``model`` itself."""
    return model.get_base_model() if hasattr(model, "get_base_model") else model


def lora_target_names(unet: nn.Module, include_time_embedding: bool = False) -> list[str]:
    """Names of the UNet's ``nn.Linear`` / ``nn.Conv2d`` modules LoRA attaches to (see module doc).

    Layers already wrapped by peft are named as before wrapping (``.base_layer`` dropped, the
    adapters' own ``lora_*`` layers skipped).
    """
    names = []
    for name, module in unwrap(unet).named_modules():
        if not isinstance(module, (nn.Linear, nn.Conv2d)) or "lora_" in name:
            continue
        if not include_time_embedding and any(part in name for part in TIME_EMBEDDING_NAMES):
            continue
        names.append(name.removesuffix(".base_layer"))
    return names


def marigold_lora_parameter_count(rank: int = 16, include_time_embedding: bool = False) -> tuple[int, int]:
    """(LoRA parameters, UNet parameters) of Marigold's UNet, built on the meta device (no memory)."""
    from diffusers import UNet2DConditionModel

    with torch.device("meta"):
        unet = UNet2DConditionModel(**MARIGOLD_UNET)
    targets = lora_target_names(unet, include_time_embedding)
    return lora_parameter_count(unet, targets, rank), sum(p.numel() for p in unet.parameters())


def _merge(base: dict[str, Any], overrides: dict[str, Any] | None) -> dict[str, Any]:
    merged = deepcopy(base)
    merged.update(deepcopy(overrides or {}))
    return merged


def _scheduler_from_pretrained(pretrained: str):
    """The folder's scheduler: its config read within budget, its class one of :data:`SCHEDULERS` (a file
    names no other code), its step tables bounded by :data:`MAX_SCHEDULER_STEPS`, built from the checked config."""
    import diffusers

    config_file = resolve_pretrained_file(pretrained, "scheduler/scheduler_config.json")
    if config_file is None:
        raise FileNotFoundError(f"{pretrained}: no scheduler/scheduler_config.json (a diffusers Marigold folder has one)")
    config = read_config_file(config_file)
    class_name = config.get("_class_name", "DDIMScheduler")
    if class_name not in SCHEDULERS:
        raise ValueError(f"{config_file}: _class_name: {str(class_name)[:80]!r} is not a one-step scheduler this "
                         f"adapter runs ({', '.join(SCHEDULERS)})")
    for key in SCHEDULER_STEP_KEYS:
        if key in config:
            value = config[key]
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_SCHEDULER_STEPS:
                raise ValueError(f"{config_file}: {key}: expected an integer in [1, {MAX_SCHEDULER_STEPS}], got {value!r}")
    return getattr(diffusers, class_name).from_config(config)


def _empty_text_from_encoder(pretrained: str) -> torch.Tensor | None:
    """The pipeline's empty-prompt embedding, from ``text_encoder/`` + ``tokenizer/`` if present."""
    if resolve_pretrained_file(pretrained, "text_encoder/config.json") is None:
        return None
    from transformers import AutoTokenizer, CLIPTextModel

    # trust_remote_code=False: a tokenizer_config.json's auto_map never names code to run
    tokenizer = AutoTokenizer.from_pretrained(pretrained, subfolder="tokenizer", trust_remote_code=False)
    text_encoder = load_transformers_model(CLIPTextModel, pretrained, subfolder="text_encoder").eval()
    tokens = tokenizer("", padding="do_not_pad", return_tensors="pt")  # [BOS, EOS]: nothing to truncate
    with torch.no_grad():
        return text_encoder(tokens.input_ids)[0].float()


def _one_step_scales(scheduler, timestep: int) -> tuple[float, float, float]:
    """``(x0, eps, x_t)`` weights of a one-step schedule's final latent (DDIM with eta 0, or LCM)."""
    if hasattr(scheduler, "get_scalings_for_boundary_condition_discrete"):  # LCM: c_out x0 + c_skip x_t
        c_skip, c_out = scheduler.get_scalings_for_boundary_condition_discrete(timestep)
        return float(c_out), 0.0, float(c_skip)
    final_alpha = float(getattr(scheduler, "final_alpha_cumprod", 1.0))
    return final_alpha**0.5, (1.0 - final_alpha) ** 0.5, 0.0


def _alternating_unit(size: int) -> torch.Tensor:
    """A vector of ``size`` >= 2 with mean 0, variance 1 and no zero entry."""
    pattern = [1.0, -1.0] * (size // 2) if size % 2 == 0 else [1.0, -1.0] * ((size - 3) // 2) + [2.0, -1.0, -1.0]
    vector = torch.tensor(pattern, dtype=torch.float64)
    return vector / vector.pow(2).mean().sqrt()


def empty_prompt_encoder(embedding: torch.Tensor, folder: str | Path) -> None:
    """Write ``folder/text_encoder`` + ``folder/tokenizer``: a CLIP text model whose output for the
    empty prompt ``""`` (tokens [BOS, EOS]) is ``embedding`` (1, 2, D), to float32 rounding.

    No transformer layer: the output is the final LayerNorm of the two token embeddings. With
    them set to ``+c u`` and ``-c u`` (``u`` zero-mean, unit variance), LayerNorm gives ``w u + b``
    and ``-w u + b``, so ``b`` = the mean of the two targets and ``w`` = half their difference / ``u``.
    """
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    if embedding.ndim != 3 or embedding.shape[:2] != (1, 2) or embedding.shape[-1] < 2:
        raise ValueError(
            f"backbones/unet_diffusion.py: an empty-prompt encoder needs a (1, 2, D) embedding, got {tuple(embedding.shape)}"
        )
    width = embedding.shape[-1]
    first, second = embedding[0, 0].double(), embedding[0, 1].double()
    unit = _alternating_unit(width)
    config = CLIPTextConfig(
        vocab_size=2, hidden_size=width, intermediate_size=width, num_hidden_layers=0, num_attention_heads=1,
        max_position_embeddings=2, bos_token_id=0, eos_token_id=1, pad_token_id=1, layer_norm_eps=1e-12,
    )
    encoder = CLIPTextModel(config)
    spread = 1e3  # token vectors of variance 1e6 make LayerNorm's epsilon vanish
    text_model = getattr(encoder, "text_model", encoder)  # transformers 4.x nests the modules one level deeper
    with torch.no_grad():
        embeddings = text_model.embeddings
        embeddings.position_embedding.weight.zero_()
        embeddings.token_embedding.weight.copy_(torch.stack([spread * unit, -spread * unit]))
        norm = text_model.final_layer_norm
        norm.weight.copy_((first - second) / (2 * unit))
        norm.bias.copy_((first + second) / 2)
    root = Path(folder)
    encoder.save_pretrained(root / "text_encoder")
    vocabulary = root / "tokenizer"
    vocabulary.mkdir(parents=True, exist_ok=True)
    (vocabulary / "vocab.json").write_text(json.dumps({"<|startoftext|>": 0, "<|endoftext|>": 1}))
    (vocabulary / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(vocabulary / "vocab.json"), str(vocabulary / "merges.txt"), model_max_length=2)
    tokenizer.save_pretrained(vocabulary)


def _copy_text_encoder(source: str, folder: Path) -> None:
    """The base pipeline's own ``text_encoder/`` + ``tokenizer/`` into ``folder`` (copied, or loaded from the hub)."""
    import shutil

    if Path(source).is_dir():
        for part in ("text_encoder", "tokenizer"):
            shutil.copytree(Path(source) / part, folder / part, dirs_exist_ok=True)
        return
    from transformers import AutoTokenizer, CLIPTextModel

    load_transformers_model(CLIPTextModel, source, subfolder="text_encoder").save_pretrained(folder / "text_encoder")
    AutoTokenizer.from_pretrained(source, subfolder="tokenizer", trust_remote_code=False).save_pretrained(folder / "tokenizer")


def _load_embedding(path: str | Path) -> torch.Tensor:
    embedding = torch.load(path, map_location="cpu", weights_only=True)
    if not torch.is_tensor(embedding):
        raise ValueError(f"backbones/unet_diffusion.py: {path} holds a {type(embedding).__name__}, not a tensor")
    return embedding


class UNetDiffusion(DepthBackbone):
    """Single-step Marigold: VAE + 8-channel UNet, predicting affine-invariant depth in [0, 1].

    Args:
        pretrained: local folder or hub id in diffusers layout (``unet/``, ``vae/``, ``scheduler/``,
            optional ``text_encoder/`` + ``tokenizer/``); a local folder loads offline. ``None``
            builds a tiny random model.
        config: overrides of the tiny model, ``{"unet": {...}, "vae": {...}, "scheduler": {...},
            "text_sequence": int}`` (``None`` for ``pretrained``).
        processing_resolution: longer side of the processed image; ``0`` = input size. Default:
            ``default_processing_resolution`` of the folder's ``model_index.json``, else 768; 64 when tiny.
        output_size: ``"input"`` (default), a fixed ``(h, w)``, or ``"native"`` (processing size).
        depth_latent_init: ``"zeros"`` or ``"noise"`` (Gaussian drawn from ``noise_seed``).
        noise_seed: seed of the noise depth latent.
        clip_prediction: clip the decoded depth to [-1, 1] before the affine map (as the pipeline).
        empty_text_embedding: path of a ``.pt`` tensor overriding the folder's empty-text embedding.
        seed: seed of the tiny random model (the global RNG is left untouched).
        gradient_checkpointing: recompute the UNet's block activations in backward instead of
            holding them (memory for compute; the frozen VAE is not checkpointed).
    """

    output = "depth"
    file_options = {
        "pretrained": PRETRAINED,
        "config": Option.config(tiny=TINY_CONFIG_OPTIONS),  # a pretrained model takes no overrides
        "processing_resolution": Option.integer(0, MAX_PROCESSING_SIDE, nullable=True),
        "output_size": Option.any_of(Option.choice("input", "native"),
                                     Option.sequence(Option.integer(1, MAX_PROCESSING_SIDE), most=2, fewest=2)),
        "depth_latent_init": Option.choice("zeros", "noise"),
        "noise_seed": SEED,
        "clip_prediction": Option.flag(),
        # a .pt read with torch.load(weights_only=True): tensors only, nothing unpickled
        "empty_text_embedding": Option.text(nullable=True),
        "seed": SEED,
        "gradient_checkpointing": Option.flag(),
    }

    def __init__(
        self,
        pretrained: str | None = None,
        config: dict[str, Any] | None = None,
        processing_resolution: int | None = None,
        output_size: OutputSize = "input",
        depth_latent_init: Literal["zeros", "noise"] = "zeros",
        noise_seed: int = 0,
        clip_prediction: bool = True,
        empty_text_embedding: str | None = None,
        seed: int = 0,
        gradient_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        if pretrained is not None:
            if config:
                raise ValueError("backbones/unet_diffusion.py: pass either `pretrained` or `config` overrides, not both")
            embedding, default_resolution = self._load_pretrained(pretrained, empty_text_embedding)
        else:
            embedding, default_resolution = self._build_tiny(config or {}, seed, empty_text_embedding)
        self._register_empty_text(embedding)
        self._freeze_codec(gradient_checkpointing)
        self._set_one_step_schedule()
        self._set_run_options(default_resolution if processing_resolution is None else int(processing_resolution),
                              output_size, depth_latent_init, noise_seed, clip_prediction)

    # ---------------------------------------------------------------- construction, in __init__'s order
    def _load_pretrained(self, pretrained: str, empty_text_embedding: str | None) -> tuple[torch.Tensor, int]:
        """UNet, VAE and scheduler from a diffusers folder or hub id; returns the empty-text embedding and
        the folder's default processing resolution."""
        from diffusers import AutoencoderKL, UNet2DConditionModel

        index_file = resolve_pretrained_file(pretrained, MODEL_INDEX)  # first: a bad index fails before the weights load
        index = read_config_file(index_file) if index_file else {}
        resolution = index.get("default_processing_resolution")
        if resolution is not None:
            resolution = check_side(resolution, f"{index_file}: default_processing_resolution", low=0)
        self.scheduler = _scheduler_from_pretrained(pretrained)
        self.model = load_diffusers_model(UNet2DConditionModel, pretrained, "unet")
        self.vae = load_diffusers_model(AutoencoderKL, pretrained, "vae")
        embedding = self._pretrained_empty_text(pretrained, empty_text_embedding)
        has_encoder = resolve_pretrained_file(pretrained, "tokenizer/tokenizer_config.json") is not None and (
            resolve_pretrained_file(pretrained, "text_encoder/config.json") is not None
        )
        # exports carry the base's own text encoder when the embedding is what it computes
        self.text_encoder_source = pretrained if has_encoder and empty_text_embedding is None else None
        return embedding, resolution or DEFAULT_PROCESSING_RESOLUTION

    def _build_tiny(self, config: dict[str, Any], seed: int, empty_text_embedding: str | None) -> tuple[torch.Tensor, int]:
        """A tiny random UNet and VAE drawn from ``seed`` (the global RNG left alone), with ``config``'s
        overrides; returns the empty-text embedding (random unless a file is given) and the tiny resolution."""
        from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

        unknown = set(config) - {"unet", "vae", "scheduler", "text_sequence"}
        if unknown:
            raise ValueError(f"backbones/unet_diffusion.py: unknown config keys {sorted(unknown)}")
        vae, unet = _merge(TINY_VAE, config.get("vae")), _merge(TINY_UNET, config.get("unet"))
        check_model_bytes(lambda: AutoencoderKL(**vae), "unet_diffusion config.vae", vae)
        check_model_bytes(lambda: UNet2DConditionModel(**unet), "unet_diffusion config.unet", unet)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.vae = AutoencoderKL(**vae)
            self.model = UNet2DConditionModel(**unet)
            text_shape = (1, config.get("text_sequence", TINY_TEXT_SEQUENCE), self.model.config.cross_attention_dim)
            embedding = torch.randn(text_shape)
        if empty_text_embedding is not None:
            embedding = _load_embedding(empty_text_embedding)
        self.scheduler = DDIMScheduler(**_merge(TINY_SCHEDULER, config.get("scheduler")))
        self.text_encoder_source = None
        return embedding, TINY_PROCESSING_RESOLUTION

    def _register_empty_text(self, embedding: torch.Tensor) -> None:
        """The empty-prompt conditioning as the ``(1, sequence, cross_attention_dim)`` buffer (a 2-D one gains the 1)."""
        if embedding.ndim == 2:
            embedding = embedding.unsqueeze(0)
        cross_dim = self.model.config.cross_attention_dim
        if embedding.ndim != 3 or embedding.shape[0] != 1 or embedding.shape[-1] != cross_dim:
            raise ValueError(
                f"backbones/unet_diffusion.py: empty-text embedding must be (1, sequence, {cross_dim}), "
                f"got {tuple(embedding.shape)}"
            )
        self.register_buffer("empty_text_embedding", embedding.to(self.model.dtype))

    def _freeze_codec(self, gradient_checkpointing: bool) -> None:
        """The VAE frozen, both in eval mode, and the latent sizes cached; the UNet must take image + depth latents."""
        self.vae.requires_grad_(False)  # the latent codec stays fixed; only the UNet is adapted
        self.vae.eval()
        self.model.eval()
        if gradient_checkpointing:
            checkpoint_activations(self.model)
        # Cached so forward keeps working when a LoRA wrapper replaces self.model.
        self.latent_channels = self.vae.config.latent_channels
        self.scaling_factor = self.vae.config.scaling_factor
        self.vae_scale_factor = 2 ** (len(self.vae.config.block_out_channels) - 1)
        if self.model.config.in_channels != 2 * self.latent_channels:
            raise ValueError(
                f"backbones/unet_diffusion.py: the UNet takes {self.model.config.in_channels} channels; "
                f"image + depth latents need {2 * self.latent_channels}"
            )

    def _set_one_step_schedule(self) -> None:
        """The one timestep and the closed-form scales of the single denoising step."""
        self.scheduler.set_timesteps(1)  # the pipeline's one-step schedule: T - 1 with "trailing" spacing
        self.timestep = int(self.scheduler.timesteps[0])
        self.prediction_type = self.scheduler.config.prediction_type
        alpha_bar = float(self.scheduler.alphas_cumprod[self.timestep])
        if self.prediction_type not in ("v_prediction", "epsilon", "sample"):
            raise ValueError(f"backbones/unet_diffusion.py: unsupported prediction_type {self.prediction_type!r}")
        if self.prediction_type == "epsilon" and alpha_bar <= 1e-8:
            raise ValueError(
                "backbones/unet_diffusion.py: an epsilon-prediction UNet cannot give x0 at a zero-SNR last timestep"
            )
        self.signal_scale, self.noise_scale = alpha_bar**0.5, (1.0 - alpha_bar) ** 0.5
        self.step_scales = _one_step_scales(self.scheduler, self.timestep)

    def _set_run_options(self, processing_resolution: int, output_size: OutputSize, depth_latent_init: str,
                         noise_seed: int, clip_prediction: bool) -> None:
        """The forward pass's options, each checked."""
        self.processing_resolution = processing_resolution
        if self.processing_resolution < 0:
            raise ValueError("backbones/unet_diffusion.py: processing_resolution must be >= 0 (0 = input size)")
        if depth_latent_init not in ("zeros", "noise"):
            raise ValueError(
                f"backbones/unet_diffusion.py: depth_latent_init must be 'zeros' or 'noise', got {depth_latent_init!r}"
            )
        if output_size in ("input", "native"):
            self.output_size = output_size
        elif isinstance(output_size, (tuple, list)) and len(output_size) == 2:
            self.output_size = (int(output_size[0]), int(output_size[1]))
        else:
            raise ValueError(
                f"backbones/unet_diffusion.py: output_size must be 'input', 'native' or (h, w), got {output_size!r}"
            )
        self.depth_latent_init = depth_latent_init
        self.noise_seed = noise_seed
        self.clip_prediction = clip_prediction

    @staticmethod
    def _pretrained_empty_text(pretrained: str, override: str | None) -> torch.Tensor:
        if override is not None:
            return _load_embedding(override)
        saved = resolve_pretrained_file(pretrained, EMPTY_TEXT_FILE)
        if saved is not None:
            return _load_embedding(saved)
        encoded = _empty_text_from_encoder(pretrained)
        if encoded is None:
            raise FileNotFoundError(
                f"backbones/unet_diffusion.py: {pretrained} has neither {EMPTY_TEXT_FILE} nor text_encoder/ + "
                "tokenizer/; pass empty_text_embedding='path/to/embedding.pt' (a (1, sequence, dim) tensor)"
            )
        return encoded

    @property
    def unet(self) -> nn.Module:
        return self.model

    # ---------------------------------------------------------------- forward
    def processing_shape(self, height: int, width: int) -> tuple[int, int]:
        """Size the images are resized to before padding: longer side = ``processing_resolution``."""
        if self.processing_resolution == 0:
            return height, width
        longer = max(height, width)
        new_height = height * self.processing_resolution // longer
        new_width = width * self.processing_resolution // longer
        if new_height == 0 or new_width == 0:
            raise ValueError(f"backbones/unet_diffusion.py: extreme aspect ratio {height} x {width}")
        return new_height, new_width

    def initial_depth_latent(self, image_latent: torch.Tensor) -> torch.Tensor:
        """Depth latent (B, C, h, w) the single step starts from: zeros or one seeded noise field."""
        if self.depth_latent_init == "zeros":
            return torch.zeros_like(image_latent)
        generator = torch.Generator().manual_seed(self.noise_seed)  # on CPU: the same field on every device
        noise = torch.randn((1, *image_latent.shape[1:]), generator=generator)
        return noise.to(image_latent).expand_as(image_latent)

    def predicted_original(self, model_output: torch.Tensor, depth_latent: torch.Tensor) -> torch.Tensor:
        """x0 from the UNet output at ``t = T - 1`` by the scheduler's ``prediction_type``."""
        if self.prediction_type == "v_prediction":
            return self.signal_scale * depth_latent - self.noise_scale * model_output
        if self.prediction_type == "epsilon":
            return (depth_latent - self.noise_scale * model_output) / self.signal_scale
        return model_output

    def scheduler_step(self, model_output: torch.Tensor, depth_latent: torch.Tensor) -> torch.Tensor:
        """The scheduler's single step from ``depth_latent`` (the start latent) to the final latent."""
        original = self.predicted_original(model_output, depth_latent)
        original_scale, noise_scale, sample_scale = self.step_scales
        final = original_scale * original
        if noise_scale:
            noise = (depth_latent - self.signal_scale * original) / self.noise_scale  # the step's predicted eps
            final = final + noise_scale * noise
        if sample_scale:
            final = final + sample_scale * depth_latent
        return final

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` (B, 3, H, W) in [0, 1] -> affine-invariant depth (B, 1, *output size) in [0, 1]."""
        self.check_images(images)
        batch, _, height, width = images.shape
        dtype = self.empty_text_embedding.dtype
        pixels = images.to(dtype) * 2.0 - 1.0
        processed = self.processing_shape(height, width)
        if processed != (height, width):
            pixels = F.interpolate(pixels, size=processed, mode="bilinear", antialias=True)
        pad_height, pad_width = -processed[0] % self.vae_scale_factor, -processed[1] % self.vae_scale_factor
        pixels = F.pad(pixels, (0, pad_width, 0, pad_height), mode="replicate")

        with torch.no_grad():
            image_latent = self.vae.encode(pixels).latent_dist.mean * self.scaling_factor
        depth_latent = self.initial_depth_latent(image_latent)
        timestep = torch.full((batch,), self.timestep, device=images.device, dtype=torch.long)
        text = self.empty_text_embedding.expand(batch, -1, -1)
        model_output = self.model(
            torch.cat([image_latent, depth_latent], dim=1), timestep, encoder_hidden_states=text, return_dict=False
        )[0]
        depth_latent = self.scheduler_step(model_output, depth_latent)
        decoded = self.vae.decode(depth_latent / self.scaling_factor, return_dict=False)[0]
        depth = decoded.mean(dim=1, keepdim=True)
        if self.clip_prediction:
            depth = depth.clamp(-1.0, 1.0)
        depth = (depth + 1.0) / 2.0
        depth = depth[..., : processed[0], : processed[1]]

        target = {"input": (height, width), "native": processed}.get(self.output_size, self.output_size)
        if tuple(depth.shape[-2:]) != tuple(target):
            depth = F.interpolate(depth, size=target, mode="bilinear", align_corners=False)
        return depth

    @torch.no_grad()
    def infer(self, images: torch.Tensor, network=None) -> tuple[torch.Tensor, torch.Tensor]:
        """As diffusers' Marigold pipeline: the prediction at the processing size, resized to the
        photo's bilinearly."""
        if self.output_size != "input":
            return super().infer(images, network)
        with self._setting("output_size", "native"):
            native = (network or self)(images)
        return F.interpolate(native, size=images.shape[-2:], mode="bilinear", align_corners=False), native

    # ---------------------------------------------------------------- contract
    @property
    def prediction_size(self) -> tuple[int, int] | None:
        return self.output_size if isinstance(self.output_size, tuple) else None

    def lora_target_modules(self, include_attention: bool = False, include_time_embedding: bool = False) -> list[str]:
        """Every Linear / Conv2d of the UNet (attention included anyway), timestep embedding on request."""
        return lora_target_names(self.model, include_time_embedding)

    def _unet_halves(self, encoder: bool) -> Iterator[nn.Parameter]:
        for name, child in unwrap(self.model).named_children():
            if (name in ENCODER_CHILDREN) == encoder:
                yield from child.parameters()

    def encoder_parameters(self) -> Iterator[nn.Parameter]:
        """The UNet's contracting half: ``conv_in``, time embedding, down blocks, mid block."""
        return self._unet_halves(encoder=True)

    def decoder_parameters(self) -> Iterator[nn.Parameter]:
        """The UNet's expanding half: up blocks, ``conv_norm_out``, ``conv_out`` (the VAE is in neither)."""
        return self._unet_halves(encoder=False)

    def save_pretrained(self, path: str) -> None:
        """Write a ``MarigoldDepthPipeline`` folder: ``unet/``, ``vae/``, ``scheduler/``, ``text_encoder/`` +
        ``tokenizer/`` (see the module doc), ``empty_text_embedding.pt`` and ``model_index.json`` with the
        processing resolution and one denoising step."""
        import diffusers

        root = Path(path)
        root.mkdir(parents=True, exist_ok=True)
        self.model.save_pretrained(root / "unet")
        self.vae.save_pretrained(root / "vae")
        self.scheduler.save_pretrained(root / "scheduler")
        for config_file in root.glob("*/*config.json"):  # where the base loaded from is no part of the export
            settings = json.loads(config_file.read_text())
            if settings.pop("_name_or_path", None) is not None:
                config_file.write_text(json.dumps(settings, indent=2, sort_keys=True) + "\n")
        embedding = self.empty_text_embedding.detach().cpu().clone()
        torch.save(embedding, root / EMPTY_TEXT_FILE)
        if self.text_encoder_source is not None:
            _copy_text_encoder(self.text_encoder_source, root)
        else:
            empty_prompt_encoder(embedding.float(), root)
        index = {
            "_class_name": "MarigoldDepthPipeline",
            "_diffusers_version": diffusers.__version__,
            "unet": ["diffusers", type(self.model).__name__],
            "vae": ["diffusers", type(self.vae).__name__],
            "scheduler": ["diffusers", type(self.scheduler).__name__],
            "text_encoder": ["transformers", "CLIPTextModel"],
            "tokenizer": ["transformers", "CLIPTokenizer"],
            "prediction_type": "depth",
            "scale_invariant": True,
            "shift_invariant": True,
            "default_denoising_steps": 1,
            "default_processing_resolution": self.processing_resolution,
        }
        (root / MODEL_INDEX).write_text(json.dumps(index, indent=2) + "\n")
