"""The contract every depth backbone adapter fulfils.

An adapter owns a model (``self.model``, in the model library's own class so it can be saved with
``save_pretrained``) and turns images ``(B, 3, H, W)`` in ``[0, 1]`` into a prediction
``(B, 1, h, w)``. Preprocessing (resize, normalization) happens on tensors inside the adapter so
that it runs batched on whatever device the images are on.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn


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


def checkpoint_activations(model: nn.Module) -> None:
    """Gradient checkpointing of a transformers or diffusers ``model``: each layer's activations are
    recomputed in backward instead of held (about one layer's worth kept per block; bench/memory.py)."""
    if hasattr(model, "gradient_checkpointing_enable"):  # transformers; non-reentrant works with frozen inputs
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    elif hasattr(model, "enable_gradient_checkpointing"):  # diffusers
        model.enable_gradient_checkpointing()
    else:
        raise ValueError(f"gradient_checkpointing: {type(model).__name__} supports neither transformers' nor diffusers' switch")
