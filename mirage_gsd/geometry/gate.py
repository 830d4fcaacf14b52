"""The mirage mask's gate: a probability softened into a gate, the gated blend and the ring-plane fill."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from mirage_gsd.geometry.checks import check_map
from mirage_gsd.geometry.morphology import boundary_regions, grey_dilate
from mirage_gsd.geometry.planes import eval_planes, fit_planes


def _dilate_and_blur(soft: torch.Tensor, dilation: int, sigma: float) -> torch.Tensor:
    import kornia

    if dilation > 1:
        soft = grey_dilate(soft, dilation)
    if sigma > 0:
        size = 2 * math.ceil(3.0 * sigma) + 1
        soft = kornia.filters.gaussian_blur2d(soft, (size, size), (sigma, sigma), border_type="replicate")
    return soft


def _odd(value: float) -> int:
    size = int(round(value))
    return size if size <= 1 or size % 2 == 1 else size + 1


def soften_mask(mask: torch.Tensor, dilation: int = 3, sigma: float = 1.0, floor: float = 0.0,
                hard: bool = False, dilation_share: float = 0.0, sigma_share: float = 0.0,
                inside: bool = False) -> torch.Tensor:
    """The gate ``m'`` of a mirage-mask probability ``mask`` (B, 1, H, W) in [0, 1] -> (B, 1, H, W).

    Values under ``floor`` go to 0 (a weak response on a real object would otherwise let the
    student in there) and, with ``hard``, those at or above it to 1 (the student wholly where the
    mask is sure enough, as on the true paint); then a grey dilation by a ``dilation x dilation`` square
    (:func:`~mirage_gsd.geometry.morphology.grey_dilate`, kornia's flat-square dilation computed
    separably; 0 or 1 = none) widens the mask over the ROI's edge and a
    Gaussian blur of ``sigma`` px (``kornia.filters.gaussian_blur2d``, 0 = none) removes the seam
    a hard edge would leave between teacher and student. ``dilation_share`` and ``sigma_share`` add
    that share of each sample's detected region size (the square root of its count of pixels at or
    above ``floor``) to the two, so the margin follows the region's scale in the view (a close-up's
    painting is large); ``inside`` keeps the gate at its pre-dilation value on the detected region,
    so the blur moves the seam outward only.
    """
    check_map(mask, "mask")
    if dilation < 0 or (dilation > 1 and dilation % 2 != 1):
        raise ValueError(f"mask dilation must be 0, 1 or an odd size, got {dilation}")
    if sigma < 0 or not 0.0 <= floor < 1.0 or dilation_share < 0 or sigma_share < 0:
        raise ValueError(f"mask blur sigma and the shares must be >= 0 and floor in [0, 1), got {sigma}, {floor}, "
                         f"{dilation_share}, {sigma_share}")
    soft = mask.clamp(0.0, 1.0)
    detected = soft >= floor
    if hard:
        soft = detected.to(soft.dtype)
    elif floor > 0:
        soft = torch.where(detected, soft, torch.zeros_like(soft))
    if dilation_share > 0 or sigma_share > 0:
        # per sample: the margin is a share of that sample's region (region sizes differ within a batch)
        size = detected.flatten(1).sum(1).double().sqrt().tolist()
        out = torch.cat([_dilate_and_blur(soft[b : b + 1], _odd(dilation + dilation_share * size[b]),
                                          sigma + sigma_share * size[b]) for b in range(soft.shape[0])])
    else:
        out = _dilate_and_blur(soft, dilation, sigma)
    if inside:
        out = torch.maximum(out, soft)
    return out.clamp(0.0, 1.0)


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


def gate_answers(teacher: torch.Tensor, student: torch.Tensor, gate: torch.Tensor) -> dict[str, torch.Tensor]:
    """The two ways a mirage mask's gate ``m'`` (B, 1, H, W) tames a teacher, from the teacher's and
    the student's disparity (B, 1, H, W): ``"gated"``, the student inside the gate and the teacher
    outside (:func:`gated_blend`), and ``"repair"``, the teacher with the gated region filled by the
    plane of the ring around it (:func:`ring_plane_fill`: detect-and-repair, no student)."""
    return {"gated": gated_blend(teacher, student, gate), "repair": ring_plane_fill(teacher, gate)}
