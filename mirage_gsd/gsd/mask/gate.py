"""Gated depth: the teacher outside the mirage mask, the student inside, from one backbone.

``(1 - m') * teacher + m' * student`` in disparity (planes are affine there; a depth backbone's
output is inverted before the blend and after it), ``m'`` the mask's gate
(:meth:`~mirage_gsd.gsd.mask.network.MaskUNet.gate_map`). The teacher is the student's own
weights with the LoRA adapters off (:class:`~mirage_gsd.gsd.lora.FrozenTeacher`), so a gated
model holds one backbone, its adapter and the small mask network.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from mirage_gsd import geometry as G
from mirage_gsd.gsd.mask.network import MaskUNet


def _to_disparity(prediction: torch.Tensor, output: str) -> torch.Tensor:
    return 1.0 / prediction.clamp_min(1e-3) if output == "depth" else prediction


class GatedStudent(nn.Module):
    """A student that answers only inside the mirage mask (module docstring).

    Args:
        student: the backbone adapter with its LoRA on (``GSDModule.student``).
        teacher: the same adapter with it off (``GSDModule.teacher``, or any callable with the teacher's
            answer, e.g. through the evaluation memo); not registered here, it holds no weights of its own.
        mask: the mirage-mask network, its gate settings in its buffers.
        adapter: the backbone adapter whose ``infer`` post-processes (default: ``student``).
    """

    def __init__(self, student: nn.Module, teacher: Callable[[torch.Tensor], torch.Tensor], mask: MaskUNet,
                 adapter: nn.Module | None = None):
        super().__init__()
        self.student = student
        if adapter is not None and adapter is not student:
            self.adapter = adapter  # registered: it holds the weights (the student may be a weightless view of it)
        self._adapter = [adapter or student]
        self._teacher = [teacher]  # a list keeps nn.Module from registering it (a LoRA teacher is the student)
        self.mask = mask
        self.output = getattr(adapter or student, "output", "disparity")

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` (B, 3, H, W) in [0, 1] -> the gated prediction (B, 1, h, w), in the student's output."""
        return self.predict_with_mask(images)[0]

    def predict_with_mask(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(prediction, m)``: the gated prediction and the mask probability at the prediction's size."""
        teacher = self._teacher[0](images)
        student = self.student(images)
        with torch.no_grad():
            mask, gate = self.mask.gate_map(images, size=tuple(student.shape[-2:]))
        blended = G.gated_blend(_to_disparity(teacher.float(), self.output), _to_disparity(student.float(), self.output),
                                gate.to(student.device))
        prediction = _to_disparity(blended, self.output).to(student.dtype)  # the inverse of an inverse: back to depth
        return prediction, mask

    def infer(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`backbones.base.DepthBackbone.infer` of the student's adapter, run with the gated network."""
        return self._adapter[0].infer(images, network=self)

    @torch.no_grad()
    def mirage_mask(self, images: torch.Tensor) -> torch.Tensor:
        """The mask probability ``m`` (B, 1, H, W) at the images' own size."""
        return self.mask.probability(images)


__all__ = ["GatedStudent"]
