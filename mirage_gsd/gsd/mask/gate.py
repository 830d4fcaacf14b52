"""Gated depth: the teacher outside the mirage mask, the student (or a plane) inside, from one backbone.

Two ways a mask tames a teacher, in disparity (planes are affine there; a depth backbone's output
is inverted before and after, :func:`mirage_gsd.geometry.to_disparity`):

- ``repair=None``, the **gated student**: ``(1 - m') * teacher + m' * student`` (the student runs only
  on the images whose gate opens somewhere: elsewhere the answer is the teacher's);
- ``repair="plane"``, **detect-and-repair**: the teacher with the gated region filled by the plane
  of the ring around it (:func:`mirage_gsd.geometry.ring_plane_fill`); no student runs.

``m'`` is the mask's gate (:meth:`~mirage_gsd.gsd.mask.network.MaskUNet.gate_map`). The teacher is
the student's own weights with the LoRA adapters off (:class:`~mirage_gsd.gsd.lora.FrozenTeacher`),
so a gated model holds one backbone, its adapter and the small mask network. The mask runs once per
image: the prediction and the mask written beside it come from the same pass (:meth:`GatedStudent.infer`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from mirage_gsd import geometry as G
from mirage_gsd.gsd.mask.network import MaskUNet

#: what ``repair`` may name: the answer inside the gate instead of the student's
REPAIRS = ("plane",)


def check_repair(repair: str | None, mask: object | None, where: str = "model.repair") -> None:
    """A repair needs a mask (it answers inside the mask's gate) and must be one of :data:`REPAIRS`."""
    if repair is None:
        return
    if repair not in REPAIRS:
        raise ValueError(f"{where}: {repair!r} is no repair; use {', '.join(map(repr, REPAIRS))} or leave it out")
    if mask is None:
        raise ValueError(f"{where}: {repair!r} repairs the teacher inside a mirage mask's gate: give the mask "
                         f"({where.rsplit('.', 1)[0]}.mask)")


class GatedStudent(nn.Module):
    """A model that tames its teacher only inside the mirage mask (module docstring).

    Args:
        student: the backbone adapter with its LoRA on (``GSDModule.student``).
        teacher: the same adapter with it off (``GSDModule.teacher``, or any callable with the teacher's
            answer, e.g. through the evaluation memo); not registered here, it holds no weights of its own.
        mask: the mirage-mask network, its gate settings in its buffers.
        adapter: the backbone adapter whose ``infer`` post-processes (default: ``student``).
        repair: ``None`` (the gated student) or ``"plane"`` (detect-and-repair, no student).
    """

    def __init__(self, student: nn.Module, teacher: Callable[[torch.Tensor], torch.Tensor], mask: MaskUNet,
                 adapter: nn.Module | None = None, repair: str | None = None):
        super().__init__()
        check_repair(repair, mask, "repair")
        self.student = student
        if adapter is not None and adapter is not student:
            self.adapter = adapter  # registered: it holds the weights (the student may be a weightless view of it)
        self._adapter = [adapter or student]
        self._teacher = [teacher]  # a list keeps nn.Module from registering it (a LoRA teacher is the student)
        self.mask = mask
        self.repair = repair
        self.output = getattr(adapter or student, "output", "disparity")

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` (B, 3, H, W) in [0, 1] -> the gated prediction (B, 1, h, w), in the student's output."""
        return self.predict_with_mask(images)[0]

    def predict_with_mask(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(prediction, m, m')``: the prediction and the mask's probability and gate at the prediction's size."""
        teacher = self._teacher[0](images)
        size = tuple(teacher.shape[-2:])
        with torch.no_grad():
            mask, gate = self.mask.gate_map(images, size=size)
        gate = gate.to(teacher.device)
        teacher_disparity = G.to_disparity(teacher.float(), self.output)
        if self.repair == "plane":
            blended = G.ring_plane_fill(teacher_disparity, gate)
        else:
            # the student runs only on the images whose gate opens anywhere: elsewhere the answer is the teacher's
            opened = gate.flatten(1).amax(1) > 0
            blended = teacher_disparity
            if bool(opened.any()):
                chosen = opened.nonzero().flatten()
                student = G.to_disparity(self.student(images[chosen]).float(), self.output)
                blended = teacher_disparity.clone()
                blended[chosen] = G.gated_blend(teacher_disparity[chosen], student, gate[chosen])
        prediction = G.to_disparity(blended, self.output).to(teacher.dtype)  # the inverse of an inverse: back to depth
        return prediction, mask, gate

    def infer(self, images: torch.Tensor, return_mask: bool = False):
        """:meth:`backbones.base.DepthBackbone.infer` of the student's adapter, run with the gated network:
        ``(depth, native)``; with ``return_mask`` also ``(m, m')`` at the images' size, from the same pass."""
        seen: dict[str, torch.Tensor] = {}

        def network(x: torch.Tensor) -> torch.Tensor:
            prediction, seen["mask"], seen["gate"] = self.predict_with_mask(x)
            return prediction

        depth, native = self._adapter[0].infer(images, network=network)
        if not return_mask:
            return depth, native
        size = tuple(images.shape[-2:])
        mask, gate = (F.interpolate(seen[k], size, mode="bilinear", align_corners=False)
                      if tuple(seen[k].shape[-2:]) != size else seen[k] for k in ("mask", "gate"))
        return depth, native, (mask, gate)

    @torch.no_grad()
    def mirage_mask(self, images: torch.Tensor) -> torch.Tensor:
        """The mask probability ``m`` (B, 1, H, W) at the images' own size."""
        return self.mask.probability(images)


__all__ = ["REPAIRS", "GatedStudent", "check_repair"]
