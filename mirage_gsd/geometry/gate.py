"""The mirage mask's gate: a probability softened into a gate, the gated blend and the ring-plane fill."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from mirage_gsd.geometry.checks import check_map
from mirage_gsd.geometry.morphology import boundary_regions
from mirage_gsd.geometry.planes import eval_planes, fit_planes


def soften_mask(mask: torch.Tensor, dilation: int = 3, sigma: float = 1.0, floor: float = 0.0,
                hard: bool = False) -> torch.Tensor:
    """The gate ``m'`` of a mirage-mask probability ``mask`` (B, 1, H, W) in [0, 1] -> (B, 1, H, W).

    Values under ``floor`` go to 0 (a weak response on a real object would otherwise let the
    student in there) and, with ``hard``, those at or above it to 1 (the student wholly where the
    mask is sure enough, as on the true paint); then a grey dilation by a ``dilation x dilation`` square
    (``kornia.morphology.dilation``; 0 or 1 = none) widens the mask over the ROI's edge and a
    Gaussian blur of ``sigma`` px (``kornia.filters.gaussian_blur2d``, 0 = none) removes the seam
    a hard edge would leave between teacher and student. At 96x128 and a 3x3 square kornia's
    dilation is cheap; the doubling-window OR of :func:`binary_dilate` is for binary masks only.
    """
    import kornia

    check_map(mask, "mask")
    if dilation < 0 or (dilation > 1 and dilation % 2 != 1):
        raise ValueError(f"mask dilation must be 0, 1 or an odd size, got {dilation}")
    if sigma < 0 or not 0.0 <= floor < 1.0:
        raise ValueError(f"mask blur sigma must be >= 0 and floor in [0, 1), got {sigma}, {floor}")
    soft = mask.clamp(0.0, 1.0)
    if hard:
        soft = (soft >= floor).to(soft.dtype)
    elif floor > 0:
        soft = torch.where(soft >= floor, soft, torch.zeros_like(soft))
    if dilation > 1:
        kernel = torch.ones(dilation, dilation, device=mask.device, dtype=mask.dtype)
        soft = kornia.morphology.dilation(soft, kernel, border_type="constant", border_value=0.0)
    if sigma > 0:
        size = 2 * math.ceil(3.0 * sigma) + 1
        soft = kornia.filters.gaussian_blur2d(soft, (size, size), (sigma, sigma), border_type="replicate")
    return soft.clamp(0.0, 1.0)


def gated_blend(teacher: torch.Tensor, student: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """``(1 - gate) * teacher + gate * student``, all (B, 1, H, W); ``gate`` is resized bilinearly
    to the predictions' size when it differs. Disparity in, disparity out (planes are affine there)."""
    check_map(teacher, "teacher")
    check_map(student, "student")
    check_map(gate, "gate")
    if teacher.shape != student.shape:
        raise ValueError(f"teacher and student predictions differ in shape: {tuple(teacher.shape)}, {tuple(student.shape)}")
    if gate.shape[-2:] != teacher.shape[-2:]:
        gate = F.interpolate(gate, teacher.shape[-2:], mode="bilinear", align_corners=False)
    gate = gate.to(teacher.dtype)
    return teacher + gate * (student - teacher)


def ring_plane_fill(disparity: torch.Tensor, gate: torch.Tensor, ring_size: int = 7, cut: float = 0.5) -> torch.Tensor:
    """Detect-and-repair without a student: ``disparity`` (B, 1, H, W) blended by ``gate`` (B, 1, H, W)
    in [0, 1] towards the plane fitted (least squares) on the ring of ``ring_size`` px just outside
    ``gate > cut``: the ground a painting lies on, as the loss's ring planes see it. A sample
    without such a region, or whose ring is empty, is returned as it is."""
    check_map(disparity, "disparity")
    check_map(gate, "gate")
    region = gate > cut
    ring = boundary_regions(region, ring_size, 1)["ring"]
    weights = ring.to(disparity.dtype)
    plane = eval_planes(fit_planes(disparity, weights), disparity.shape[-2], disparity.shape[-1])[:, :1]
    usable = (region.flatten(1).any(1) & (ring.flatten(1).sum(1) >= 3)).view(-1, 1, 1, 1)
    gate = torch.where(usable, gate.to(disparity.dtype), torch.zeros_like(disparity))
    return disparity + gate * (plane - disparity)
