"""The contract every depth backbone adapter fulfils.

An adapter owns a model (``self.model``, in the model library's own class so it can be saved with
``save_pretrained``) and turns images ``(B, 3, H, W)`` in ``[0, 1]`` into a prediction
``(B, 1, h, w)``. Preprocessing (resize, normalization) happens on tensors inside the adapter so
that it runs batched on whatever device the images are on.

What a *file* may set for an adapter (a checkpoint's ``backbone_args``, an export record, a
``models.yaml`` entry's ``args``) is declared by the adapter as :attr:`DepthBackbone.file_options`, in
the plain vocabulary of :class:`Option`, and checked by the framework before the adapter is called;
a user's own config or code may pass anything ``__init__`` takes.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from backbones.budget import check_model_bytes
from backbones.options import Option, apply_config_overrides


class DepthBackbone(nn.Module):
    """Base class of backbone adapters.

    Subclasses set the class attributes and implement :meth:`forward`,
    :meth:`encoder_parameters` and :meth:`decoder_parameters`.

    Args (convention every adapter follows):
        pretrained: local folder or hub id for ``from_pretrained``; ``None`` builds the model
            from ``config`` (small random models for tests and Mirage World).
        config: overrides of the model config when ``pretrained`` is ``None``.
    """

    #: what the prediction is: ``"disparity"`` (larger = closer) or ``"depth"``.
    output: ClassVar[Literal["disparity", "depth"]] = "disparity"
    #: default LoRA target module names (regex or suffix list in peft's ``target_modules`` form).
    lora_targets: ClassVar[list[str] | str] = []
    #: the ``__init__`` arguments a file may set, each with its :class:`Option` (kind and bounds);
    #: ``None``: undeclared, and a file may set only ``pretrained`` and plain bounded scalars
    #: (:data:`mirage_gsd.registry.UNDECLARED_RULE`)
    file_options: ClassVar[Mapping[str, Option] | None] = None

    model: nn.Module

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        """``images`` (B, 3, H, W) in [0, 1] -> prediction (B, 1, h, w)."""
        raise NotImplementedError

    @torch.no_grad()
    def infer(self, images: torch.Tensor, network: Callable[[torch.Tensor], torch.Tensor] | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference on photos: ``images`` (B, 3, H, W) in [0, 1] at their own size ->
        ``(depth, native)``: ``depth`` (B, 1, H, W) post-processed back to the photos' size the way
        the model's library pipeline does it, ``native`` (B, 1, h, w) the network's output at its
        processing size (what a second-order map is taken on).

        ``network`` runs in place of this adapter's ``forward`` (a teacher: this very adapter with
        its LoRA off, or its frozen copy). The default resizes a prediction of another size
        bilinearly (then ``native`` is that resized map); adapters whose library post-processes
        differently override this.
        """
        return infer_resized(network or self, images)

    @contextlib.contextmanager
    def _setting(self, name: str, value: Any) -> Iterator[None]:
        """This adapter's attribute ``name`` set to ``value`` inside the block (its own post-processing
        switch, e.g. a native-size output for :meth:`infer`)."""
        saved = getattr(self, name)
        setattr(self, name, value)
        try:
            yield
        finally:
            setattr(self, name, saved)

    def encoder_parameters(self) -> Iterator[nn.Parameter]:  # pragma: no cover - abstract
        raise NotImplementedError

    def decoder_parameters(self) -> Iterator[nn.Parameter]:  # pragma: no cover - abstract
        raise NotImplementedError

    def lora_target_modules(self, include_attention: bool = False) -> list[str] | str:
        """Module names LoRA attaches to; adapters may widen the set with ``include_attention``."""
        return self.lora_targets

    def probe_features(self) -> tuple[nn.Module, int] | None:
        """A module whose output is a per-pixel feature map (B, C, h, w) and its C, for training-only
        probes (``model.paint_probe``); ``None``: this adapter names none."""
        return None

    @property
    def prediction_size(self) -> tuple[int, int] | None:
        """Fixed output size if the adapter has one, else ``None`` (follows the input)."""
        return None

    def save_pretrained(self, path: str) -> None:
        """Save the wrapped model in its library's own format."""
        self.model.save_pretrained(path)

    @staticmethod
    def check_images(images: torch.Tensor) -> None:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")


@torch.no_grad()
def infer_resized(network: Callable[[torch.Tensor], torch.Tensor], images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The contract's default inference for any ``network`` (B, 3, H, W) -> (B, 1, h, w): a prediction
    of another size resized bilinearly to the images' (H, W), returned as both ``depth`` and ``native``."""
    depth = network(images)
    if tuple(depth.shape[-2:]) != tuple(images.shape[-2:]):  # a fixed output size
        depth = F.interpolate(depth, size=images.shape[-2:], mode="bilinear", align_corners=False)
    return depth, depth


def lora_parameter_count(model: nn.Module, target_names: list[str], rank: int) -> int:
    """LoRA parameters for ``target_names`` at ``rank``: r(in + out) per Linear, r(in k k + out) per Conv2d."""
    modules = dict(model.named_modules())
    count = 0
    for name in target_names:
        module = modules[name]
        if isinstance(module, nn.Linear):
            count += rank * (module.in_features + module.out_features)
        elif isinstance(module, nn.Conv2d):
            kernel_height, kernel_width = module.kernel_size
            count += rank * (module.in_channels // module.groups * kernel_height * kernel_width + module.out_channels)
        else:
            raise TypeError(f"backbones/base.py: {name} is a {type(module).__name__}, not Linear/Conv2d")
    return count


def checkpoint_activations(model: nn.Module) -> None:
    """Gradient checkpointing of a transformers or diffusers ``model``: each layer's activations are
    recomputed in backward instead of held (about one layer's worth kept per block; bench/memory.py)."""
    if hasattr(model, "gradient_checkpointing_enable"):  # transformers; non-reentrant works with frozen inputs
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    elif hasattr(model, "enable_gradient_checkpointing"):  # diffusers
        model.enable_gradient_checkpointing()
    else:
        raise ValueError(f"gradient_checkpointing: {type(model).__name__} supports neither transformers' nor diffusers' switch")


# --- loading a pretrained model with the project's arguments only ----------------------------------


def load_transformers_model(model_class: type, pretrained: str, overrides: Mapping[str, Any] | None = None,
                            **own: Any) -> nn.Module:
    """``model_class.from_pretrained(pretrained)`` (a transformers ``PreTrainedModel``) with the
    project's loader arguments and nothing else: ``own`` are the adapter's own explicit ones
    (``local_files_only``, ``subfolder``), ``overrides`` are set on the loaded config object
    (:func:`~backbones.options.apply_config_overrides`), never passed as keyword arguments.

    The config is read first and the model's size counted on the meta device
    (:func:`~backbones.budget.check_model_bytes`), so a ``config.json`` asking for terabytes is
    refused before a tensor exists. Then, for transformers 5.x:

    - ``config=``: that checked object, so no key of a file reaches ``from_pretrained``, which
      treats unknown keys as loader options (``weights_only``, ``dtype``, ``device_map``, ...);
    - ``dtype=torch.float32``: explicit, because ``"auto"`` with no dtype in ``config.json`` makes
      transformers open the first weights file to guess one (a pickle ``.bin`` under
      ``weights_only=False`` runs there, before the real load);
    - ``weights_only=True``: the default, forced: a ``.bin`` goes through torch's weights-only
      unpickler, which refuses any object but tensors (a pickle's code never runs);
    - ``use_safetensors=None``: safetensors where the folder has them, a ``.bin`` only where it has
      none (``True`` would refuse legitimate ``.bin``-only hub models; with ``weights_only`` such a
      file cannot run code, and a local folder's pickles are refused before this by the framework);
    - no ``trust_remote_code``: a concrete model class never runs code from the hub;
    - and no ``adapter_config.json`` beside the model (refused here, for a hub repo too): transformers
      would follow it to the base model it names and build a peft config of the file's choosing,
      whose ``megatron_core`` peft imports.
    """
    import torch
    from transformers.utils.peft_utils import find_adapter_config_file

    where = f"{pretrained}/{own['subfolder']}" if own.get("subfolder") else str(pretrained)
    if find_adapter_config_file(pretrained, **own) is not None:
        raise ValueError(f"{where}: holds an adapter_config.json, which transformers would follow to another base model "
                         "and peft settings of the file's choosing; an export keeps its adapter in adapter/")
    config = model_class.config_class.from_pretrained(pretrained, **own)
    apply_config_overrides(config, overrides, f"{model_class.__name__} from {where}")
    check_model_bytes(lambda: model_class(config), f"{where}/config.json", config)
    return model_class.from_pretrained(pretrained, config=config, dtype=torch.float32, weights_only=True,
                                       use_safetensors=None, **own)


def load_diffusers_model(model_class: type, pretrained: str, subfolder: str) -> nn.Module:
    """``model_class.from_pretrained(pretrained, subfolder=...)`` (a diffusers ``ModelMixin``) with the
    project's loader arguments only, its size counted first on the meta device from the part's
    ``config.json`` (:func:`~backbones.budget.check_model_bytes`). For diffusers 0.3x-0.4x:
    ``torch_dtype=torch.float32`` explicit (nothing guessed from the file); ``use_safetensors=None``:
    safetensors first, a ``.bin`` only without them, which diffusers always opens with
    ``torch.load(weights_only=True)`` (there is no switch to turn that off)."""
    import torch

    config = model_class.load_config(pretrained, subfolder=subfolder)
    check_model_bytes(lambda: model_class.from_config(config), f"{pretrained}/{subfolder}/config.json", config)
    return model_class.from_pretrained(pretrained, subfolder=subfolder, torch_dtype=torch.float32, use_safetensors=None)


def resolve_pretrained_file(pretrained: str, filename: str) -> Path | None:
    """``filename`` inside a local folder or a hub repository (the hub's cache or a download), ``None``
    where it is not there (a local folder without it, a repository without it, no network)."""
    local = Path(pretrained) / filename
    if local.is_file():
        return local
    if Path(pretrained).is_dir():
        return None
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError

    try:
        return Path(hf_hub_download(pretrained, filename))
    except (EntryNotFoundError, LocalEntryNotFoundError, OSError):
        return None
