"""Grounded Self-Distillation losses (DESIGN.md, "Grounded Self-Distillation").

Per branch (the crop view and the full view), with student ``s``, frozen teacher ``t`` and the ROI
``m``:

- normalize both by the teacher's background statistics: ``z = (s - mu_B) / sigma_B``;
- masks: ring = dilate(m, 7) - m, guard = dilate(m + ring, 3) - (m + ring), background = rest;
  edge = ring pixels where ``|L(z_T)|`` is in its top 10% over the ring, seam = ring - edge;
- **HKR** (inside the ROI): curvature ``mean_m |L(z)|`` plus a gated mixture over K plane
  hypotheses fitted to ``z_T`` on each ROI instance's own ring, a cross-entropy that teaches the gate
  which plane the ring supports, and an anchor to the best plane;
- **NKP** (outside the ROI): keep the teacher's values and curvature on the background, a smooth
  continuation of the teacher on the seam, and its curvature on the edge and the guard band.

Everything is batched: ROI instances are padded into ``(B, J, H, W)`` masks, plane fits are solved
as batched 3x3 systems, and empty masks give zero terms, so the step holds no ``.item()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mirage_gsd import geometry as G


@dataclass
class GSDWeights:
    """Loss weights; defaults are the paper's (a1..a7 = 1.0, 0.4, 1.0, 0.5, 0.3, 0.8, 0.3)."""

    curvature: float = 1.0  # a1: mean_m |L(z)|
    plane: float = 0.4  # a2: gated plane mixture (and the anchor, scaled by `anchor`)
    bg_depth: float = 1.0  # a3: mean_bg |z - z_T|
    bg_curvature: float = 0.5  # a4: mean_bg |L(z) - L(z_T)|
    seam: float = 0.3  # a5: mean_seam |z - smooth(z_T)|
    edge: float = 0.8  # a6: mean_edge |L(z) - L(z_T)|
    guard: float = 0.3  # a7: mean_guard |L(z) - L(z_T)|
    gate: float = 0.1  # weight of CE(w, q) that trains the gate
    anchor: float = 1.0  # anchor min_k l_jk, added inside the a2 term with this relative weight
    crop_view: float = 1.0  # lambda_C
    full_view: float = 1.0  # lambda_F


GATE_FEATURES = 10  # per-instance statistics, plus the K residuals (see _gate_features)


class PlaneGate(nn.Module):
    """Small MLP: ROI/ring statistics -> K + 1 logits (K planes, then "keep the teacher")."""

    def __init__(self, planes: int = 3, hidden: int = 32):
        super().__init__()
        self.planes = planes
        self.net = nn.Sequential(
            nn.Linear(GATE_FEATURES + planes, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, planes + 1)
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


def _masked_mean_maps(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` along the last two axes; 0 for an empty mask: (..., H, W) -> (...)."""
    return (x * mask).sum((-2, -1)) / mask.sum((-2, -1)).clamp_min(1.0)


def _masked_std_maps(x: torch.Tensor, mask: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    var = ((x - mean[..., None, None]).square() * mask).sum((-2, -1)) / mask.sum((-2, -1)).clamp_min(1.0)
    return (var + 1e-12).sqrt()


class GSDLoss(nn.Module):
    """Grounded Self-Distillation objective; holds the plane gate (the only parameters here).

    Args:
        weights: the loss weights (:class:`GSDWeights`).
        planes: K plane hypotheses per ROI instance: one fitted on the whole ring, the others on
            random halves of it (split by a random line through the instance's centroid).
        mode: ``"gsd"`` (the method) or ``"simple_l1"`` (ablation: ROI L1 to the one plane
            fitted on the whole ring, no curvature term, no gate).
        ring_size, guard_size: square structuring elements of the ring and guard band.
        edge_quantile: ring pixels with ``|L(z_T)|`` above this quantile are edges.
        seam_sigma, seam_size: normalized Gaussian smoothing of the teacher on the seam.
        temperature, label_smoothing: gate targets ``q = softmax(-sigma / T)`` smoothed.
        ridge: ridge of the plane fits (x, y in [-1, 1]).
    """

    def __init__(
        self,
        weights: GSDWeights | None = None,
        planes: int = 3,
        mode: str = "gsd",
        ring_size: int = 7,
        guard_size: int = 3,
        edge_quantile: float = 0.9,
        seam_sigma: float = 4.0,
        seam_size: int = 13,
        temperature: float = 0.1,
        label_smoothing: float = 0.05,
        ridge: float = 1e-3,
        gate_hidden: int = 32,
    ):
        super().__init__()
        if mode not in ("gsd", "simple_l1"):
            raise ValueError(f"mode must be 'gsd' or 'simple_l1', got {mode!r}")
        self.weights = weights or GSDWeights()
        self.planes = 1 if mode == "simple_l1" else planes
        self.mode = mode
        self.ring_size, self.guard_size = ring_size, guard_size
        self.edge_quantile = edge_quantile
        self.seam_sigma, self.seam_size = seam_sigma, seam_size
        self.temperature, self.label_smoothing = temperature, label_smoothing
        self.ridge = ridge
        self.gate = PlaneGate(self.planes, gate_hidden)

    # --- masks and normalization -------------------------------------------------------------

    def masks(self, roi: torch.Tensor) -> dict[str, torch.Tensor]:
        """roi / ring / guard / background, each float (B, 1, H, W)."""
        return G.boundary_masks(roi, self.ring_size, self.guard_size)

    # --- plane hypotheses --------------------------------------------------------------------

    def _instance_rings(self, instances: torch.Tensor, roi: torch.Tensor) -> torch.Tensor:
        """Each instance's own ring (B, J, H, W), never inside any ROI."""
        b, j, h, w = instances.shape
        grown = G.dilate(instances.reshape(b * j, 1, h, w), self.ring_size).reshape(b, j, h, w)
        return grown * (1.0 - instances) * (1.0 - roi)

    def _hypothesis_weights(self, rings: torch.Tensor, instances: torch.Tensor) -> torch.Tensor:
        """Fit supports (B, J, K, H, W): the whole ring, then complementary random halves."""
        b, j, h, w = rings.shape
        if self.planes == 1:
            return rings[:, :, None]
        gx, gy = G.pixel_coords(h, w, rings.device, rings.dtype)
        area = instances.sum((-2, -1)).clamp_min(1.0)
        cx = (instances * gx[0]).sum((-2, -1)) / area
        cy = (instances * gy[0]).sum((-2, -1)) / area
        supports = [rings]
        for _ in range((self.planes - 1 + 1) // 2):
            angle = torch.rand(b, j, device=rings.device, dtype=rings.dtype) * (2 * math.pi)
            side = (gx[0] - cx[..., None, None]) * angle.cos()[..., None, None] + (gy[0] - cy[..., None, None]) * angle.sin()[..., None, None]
            supports += [rings * (side >= 0), rings * (side < 0)]
        return torch.stack(supports[: self.planes], dim=2)

    def _gate_features(self, z_t, instances, rings, seam, residuals) -> torch.Tensor:
        """Per-instance statistics for the gate: (B, J, GATE_FEATURES + K)."""
        hw = instances.shape[-1] * instances.shape[-2]
        roi_mean = _masked_mean_maps(z_t, instances)
        ring_mean = _masked_mean_maps(z_t, rings)
        seam_j = rings * seam
        feats = [
            instances.sum((-2, -1)) / hw,
            rings.sum((-2, -1)) / hw,
            roi_mean,
            _masked_std_maps(z_t, instances, roi_mean),
            ring_mean,
            _masked_std_maps(z_t, rings, ring_mean),
            (_masked_mean_maps(z_t, seam_j) - roi_mean).abs(),  # seam gap: ring level vs ROI level
            residuals.min(-1).values,
            residuals.max(-1).values,
            residuals.mean(-1),
        ]
        return torch.cat([torch.stack(feats, -1), residuals], -1)

    # --- one branch --------------------------------------------------------------------------

    def branch(
        self,
        student: torch.Tensor,
        teacher: torch.Tensor,
        roi: torch.Tensor,
        instances: torch.Tensor,
        is_negative: torch.Tensor,
        roi_is_illusion: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-sample loss terms (B,) for one view.

        Args:
            student, teacher: (B, 1, H, W) predictions (teacher without gradient).
            roi: (B, 1, H, W) ROI mask; instances: (B, J, H, W) one mask per ROI instance.
            is_negative: (B,) bool; negatives get NKP only.
            roi_is_illusion: (B, J) bool; where False the gate may "keep the teacher".
        """
        G.check_map(student, "student")
        G.check_map(teacher, "teacher")
        w = self.weights
        teacher = teacher.detach()
        roi = roi.to(student.dtype) * (~is_negative).to(student.dtype).view(-1, 1, 1, 1)
        instances = instances.to(student.dtype) * roi
        masks = self.masks(roi)
        mu, sigma = G.background_zstats(teacher, masks["background"])
        z = G.zscore(student, mu, sigma)
        z_t = G.zscore(teacher, mu, sigma)
        resp = G.second_order(z)
        resp_t = G.second_order(z_t)
        edge, seam = G.edge_seam(masks["ring"], resp_t, self.edge_quantile)
        smooth_t = G.masked_smooth(z_t, seam, self.seam_sigma, self.seam_size)
        curvature_gap = (resp - resp_t).abs()

        def mean(x, mask):
            return G.masked_mean(x, mask)

        terms = {
            "bg_depth": mean((z - z_t).abs(), masks["background"]),
            "bg_curvature": mean(curvature_gap, masks["background"]),
            "seam": mean((z - smooth_t).abs(), seam),
            "edge": mean(curvature_gap, edge),
            "guard": mean(curvature_gap, masks["guard"]),
        }
        nkp = (
            w.bg_depth * terms["bg_depth"]
            + w.bg_curvature * terms["bg_curvature"]
            + w.seam * terms["seam"]
            + w.edge * terms["edge"]
            + w.guard * terms["guard"]
        )
        hkr_terms = self._hkr(z, z_t, resp, roi, instances, seam, roi_is_illusion)
        terms.update(hkr_terms)
        hkr = w.plane * (hkr_terms["plane"] + w.anchor * hkr_terms["anchor"]) + w.gate * hkr_terms["gate"]
        if self.mode == "gsd":
            hkr = hkr + w.curvature * hkr_terms["curvature"]
        hkr = hkr * (~is_negative).to(hkr.dtype)
        terms["hkr"] = hkr
        terms["nkp"] = nkp
        terms["total"] = hkr + nkp
        return terms

    def _hkr(self, z, z_t, resp, roi, instances, seam, roi_is_illusion) -> dict[str, torch.Tensor]:
        b, j, h, w = instances.shape
        present = (instances.sum((-2, -1)) > 0).to(z.dtype)  # (B, J)
        rings = self._instance_rings(instances, roi)
        supports = self._hypothesis_weights(rings, instances)  # (B, J, K, H, W)
        k = supports.shape[2]
        coeffs = G.fit_planes(z_t, supports.reshape(b, j * k, h, w), self.ridge)
        planes = G.eval_planes(coeffs, h, w).reshape(b, j, k, h, w)
        inst = instances[:, :, None]
        ring_k = rings[:, :, None]
        # residual of each hypothesis on the instance's whole ring (comparable across k)
        with torch.no_grad():
            residuals = _masked_mean_maps((z_t[:, :, None] - planes).abs(), ring_k)  # (B, J, K)
        plane_gaps = _masked_mean_maps((z[:, :, None] - planes).abs(), inst)  # l_jk
        zeros = torch.zeros(b, device=z.device, dtype=z.dtype)
        if self.mode == "simple_l1":
            plane = (plane_gaps[..., 0] * present).sum(1)
            return {"curvature": zeros, "plane": plane, "anchor": zeros, "gate": zeros}

        keep_gap = _masked_mean_maps((z - z_t).abs(), instances)  # "keep the teacher" hypothesis
        features = self._gate_features(z_t.detach(), instances, rings, seam, residuals.detach())
        logits = self.gate(features)  # (B, J, K + 1)
        if roi_is_illusion is None:
            roi_is_illusion = torch.ones(b, j, dtype=torch.bool, device=z.device)
        keep_allowed = ~roi_is_illusion
        # masked with a large negative, not -inf, so empty (padded) instances stay finite
        logits = torch.cat([logits[..., :k], torch.where(keep_allowed, logits[..., k], torch.full_like(logits[..., k], -1e4))[..., None]], -1)
        gate_w = logits.softmax(-1)
        gaps = torch.cat([plane_gaps, keep_gap[..., None]], -1)
        mixture = (gate_w * gaps).sum(-1)
        # targets: planes that explain the teacher's ring best; keep-teacher only where allowed
        target_logits = torch.cat([-residuals.detach() / self.temperature, torch.zeros_like(keep_gap)[..., None]], -1)
        target_logits = torch.cat(
            [target_logits[..., :k], torch.where(keep_allowed, target_logits[..., k], torch.full_like(keep_gap, -1e4))[..., None]], -1
        )
        q = target_logits.softmax(-1)
        choices = 1.0 + keep_allowed.to(z.dtype) + (k - 1)
        q = (1 - self.label_smoothing) * q + self.label_smoothing / choices[..., None]
        q = torch.where(torch.cat([torch.ones_like(plane_gaps, dtype=torch.bool), keep_allowed[..., None]], -1), q, torch.zeros_like(q))
        gate_ce = -(q * logits.log_softmax(-1)).sum(-1)
        anchor = plane_gaps.min(-1).values
        return {
            "curvature": G.masked_mean(resp.abs(), roi),
            "plane": (mixture * present).sum(1),
            "anchor": (anchor * present).sum(1),
            "gate": (gate_ce * present).sum(1),
        }

    # --- both branches -----------------------------------------------------------------------

    def forward(self, crop: dict, full: dict, is_negative: torch.Tensor) -> dict[str, torch.Tensor]:
        """Dual-view loss. ``crop`` / ``full``: dicts with student, teacher, roi, instances.

        Returns ``loss`` (scalar, mean over the batch) and per-term batch means for logging
        (``crop/<term>``, ``full/<term>``).
        """
        w = self.weights
        out = {}
        total = 0.0
        for name, view, weight in (("crop", crop, w.crop_view), ("full", full, w.full_view)):
            if view is None or weight == 0:
                continue
            terms = self.branch(
                view["student"], view["teacher"], view["roi"], view["instances"], is_negative, view.get("roi_is_illusion")
            )
            total = total + weight * terms["total"].mean()
            for key, value in terms.items():
                out[f"{name}/{key}"] = value.mean().detach()
        out["loss"] = total if isinstance(total, torch.Tensor) else torch.zeros((), requires_grad=True)
        return out


__all__ = ["GSDLoss", "GSDWeights", "PlaneGate", "F"]
