"""Grounded Self-Distillation losses (docs/design.md, "The GSD loss").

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
- beyond the paper (off by default): the ``objects`` term keeps the teacher on a paired twin's
  real-object pixels, and the paired ``difference`` term (:meth:`GSDLoss.pair_difference`) asks the
  student's twin-minus-painting difference to be the teacher's twin relief over the painting's ring
  plane, so that a painting and its own real twin are pushed apart, not flattened alike.

Everything is batched: ROI instances are padded into ``(B, J, H, W)`` masks, plane fits are solved
as batched 3x3 systems, and empty masks give zero terms, so the step holds no ``.item()``.

Cost: full-size maps are touched only by the terms that live on them (normalization, L(z),
background and guard terms, each a matmul with a stack of at most two region masks: larger stacks
exceed glibc's mmap threshold and page-fault on every call). The thin ring (edge threshold, seam
smoothing, plane fits, residuals) and each instance's own pixels (plane gaps) are pixel lists:
compacted on the CPU, where reading a count is free, and every pixel elsewhere, so shapes stay
static and the device path reads nothing back (tests run it on the CPU and on the meta device).
"""

from __future__ import annotations

import contextlib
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
    # beyond the paper (off by default): keep the teacher on real-object pixels (paired twins)
    objects: float = 0.0  # mean_obj |z - z_T| + mean_obj |L(z) - L(z_T)|, inside NKP
    # beyond the paper (off by default): painting/twin pairs (GSDLoss.pair_difference), added to the painting's row
    difference: float = 0.0  # mean_roi |D - D*| + mean_roi |L(D) - L(D*)|, D = z(twin) - z(painting)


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


def _region_sums(values: torch.Tensor, regions: torch.Tensor) -> torch.Tensor:
    """Sums of a value map over each region: (B, 1, N) x (B, R, N) -> (B, R), one matmul: no
    ``values * mask`` temporary forward, one fused pass backward."""
    return torch.bmm(values, regions.transpose(1, 2))[:, 0]


def _background_zstats(x: torch.Tensor, background: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`mirage_gsd.geometry.background_zstats` of ``x`` (B, 1, H, W) over a float
    ``background`` (B, HW) by dot products: (B, 1, 1, 1) each; whole-image statistics where the
    background is empty."""
    flat = x.flatten(1)
    count = background.sum(1)
    empty = count == 0
    count = count.clamp_min(1.0)
    mu = torch.where(empty, flat.mean(1), torch.linalg.vecdot(flat, background) / count)
    deviation = (flat - mu[:, None]).square_()
    var = torch.where(empty, deviation.mean(1), torch.linalg.vecdot(deviation, background) / count)
    return mu.view(-1, 1, 1, 1), var.sqrt().clamp_min(eps).view(-1, 1, 1, 1)


def _normalize(x: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``(x - mu) / sigma`` as one fused pass ``x * (1 / sigma) - mu / sigma``, for student and teacher alike."""
    scale = 1.0 / sigma
    return torch.addcmul(-mu * scale, x, scale)


class _PixelList:
    """Pixels of a mask per sample, (B, N), with their [-1, 1] coordinates: a compacted list on the
    CPU, every pixel elsewhere (see :func:`mirage_gsd.geometry.mask_samples`)."""

    def __init__(self, mask: torch.Tensor, dtype: torch.dtype):
        h, w = mask.shape[-2:]
        self.index, self.valid = G.mask_samples(mask)
        self.x, self.y = G.sample_coords(self.index, h, w, dtype)

    def take(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, N); differentiable."""
        return G.take_samples(x, self.index)

    def take_mask(self, mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """A bool mask (B, C, H, W) on the list as {0, 1} ``dtype`` (B, C, N), zero on padding."""
        return G.mask_to_float(G.take_samples(mask, self.index) & self.valid[:, None], dtype)


class _InstanceRows:
    """One row of pixels per ROI instance, (B, J, M), padded to the largest: the plane terms of an
    instance touch only its own pixels (M is the largest instance on the CPU, H * W elsewhere)."""

    def __init__(self, instances: torch.Tensor, dtype: torch.dtype):
        b, j, h, w = instances.shape
        index, valid = G.mask_samples(instances.reshape(b * j, 1, h, w))
        self.shape = (b, j, index.shape[1])
        self.index = index.reshape(b, -1)
        self.valid = G.mask_to_float(valid, dtype).view(self.shape)
        x, y = G.sample_coords(index, h, w, dtype)
        self.x, self.y = x.view(self.shape), y.view(self.shape)

    def take(self, x: torch.Tensor) -> torch.Tensor:
        """A map (B, 1, H, W) on the rows: (B, J, M); differentiable."""
        return G.take_samples(x, self.index).view(self.shape)


class _RingSide:
    """Teacher-side data on the ring list: z_T (B, 1, N), each instance's own ring (B, J, N) and
    the seam (B, N), as {0, 1} floats that are zero on padding."""

    def __init__(self, pixels, z_t, instance_rings, seam):
        self.pixels, self.z_t, self.instance_rings, self.seam = pixels, z_t, instance_rings, seam


def _edge_seam_on(ring: _PixelList, teacher_response: torch.Tensor, q: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`mirage_gsd.geometry.edge_seam` on the ring list: bool edge and seam (B, N)."""
    response = G.take_samples(teacher_response, ring.index)[:, 0].abs()
    threshold = G.sample_quantiles(response, ring.valid, [q])
    edge = ring.valid & (response >= threshold)
    return edge, ring.valid & ~edge


def _mean_std(values: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean and std (eps 1e-12 under the root) of ``values`` (B, 1, N) per weight row (B, J, N)."""
    count = weights.sum(-1).clamp_min(1.0)
    mean = (values * weights).sum(-1) / count
    var = ((values - mean[..., None]).square() * weights).sum(-1) / count
    return mean, (var + 1e-12).sqrt()


def _at_least_float32(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 if it is in a lower precision (autocast outputs), else unchanged."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def autocast_disabled(device_type: str):
    """A context with autocast disabled on ``device_type`` (a no-op where autocast does not exist, e.g. meta)."""
    if torch.amp.is_autocast_available(device_type):
        return torch.autocast(device_type, enabled=False)
    return contextlib.nullcontext()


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
        fit_margin: (off at 0, beyond the paper) the plane fits and the gate's residuals skip ring
            pixels within this many px of the ROI, where a blurred teacher's hallucination leaks
            into the ring; at most ``ring_size // 2 - 1``.
        seam_margin: (off at 0, beyond the paper) the seam and edge terms skip ring pixels within
            this many px of the ROI, so a flattened ROI is not tied to the teacher's step there.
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
        fit_margin: int = 0,
        seam_margin: int = 0,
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
        for name, margin in (("fit_margin", fit_margin), ("seam_margin", seam_margin)):
            if not 0 <= margin < ring_size // 2:
                raise ValueError(f"{name} must lie in [0, {ring_size // 2}) for ring_size {ring_size}, got {margin}")
        self.fit_margin, self.seam_margin = fit_margin, seam_margin
        self.gate = PlaneGate(self.planes, gate_hidden)

    # --- masks and normalization -------------------------------------------------------------

    def masks(self, roi: torch.Tensor) -> dict[str, torch.Tensor]:
        """roi / ring / guard / background, each float (B, 1, H, W)."""
        return G.boundary_masks(roi, self.ring_size, self.guard_size)

    # --- one branch --------------------------------------------------------------------------

    def branch(
        self,
        student: torch.Tensor,
        teacher: torch.Tensor,
        roi: torch.Tensor,
        instances: torch.Tensor,
        is_negative: torch.Tensor,
        roi_is_illusion: torch.Tensor | None = None,
        objects: torch.Tensor | None = None,
        context: dict | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-sample loss terms (B,) for one view, computed in float32 (or float64 inputs' float64)
        with autocast off, whatever precision the predictions come in.

        Args:
            student, teacher: (B, 1, H, W) predictions (teacher without gradient).
            roi: (B, 1, H, W) ROI mask; instances: (B, J, H, W) one mask per ROI instance (masks
                are binary, > 0.5; instances are disjoint surfaces: a pixel in several counts
                for the first).
            is_negative: (B,) bool; negatives get NKP only.
            roi_is_illusion: (B, J) bool; where False the gate may "keep the teacher".
            objects: (B, 1, H, W) real-object mask (a paired twin's), or None; its ``objects``
                term enters NKP with ``weights.objects`` (0 by default).
            context: a dict to fill with what :meth:`pair_difference` needs (the float32 predictions,
                the teacher's background statistics, each positive's whole-ring plane as a map); None
                (the default) computes none of it.

        Full-size maps are touched only by the terms that need them; teacher-side statistics of
        the thin ring (edge threshold, seam smoothing, plane fits, residuals) run on a list of ring
        pixels (:func:`mirage_gsd.geometry.mask_samples`), and masked means are one matmul of the
        value maps with a stack of region masks.
        """
        G.check_map(student, "student")
        G.check_map(teacher, "teacher")
        # bf16/fp16 maps lose the plane fits and the z-statistics, and autocast would run the
        # matmuls below in half precision: upcast the predictions and keep autocast out
        with autocast_disabled(student.device.type):
            return self._branch(_at_least_float32(student), _at_least_float32(teacher), roi, instances, is_negative,
                                roi_is_illusion, objects, context)

    def _near_roi(self, roi: torch.Tensor, ring: _PixelList, margin: int) -> torch.Tensor:
        """Ring pixels within ``margin`` px of the bool ``roi`` (B, 1, H, W), as a {0, 1} float (B, N)."""
        near = G.binary_dilate(roi, 2 * margin + 1)
        return ring.take_mask(near, ring.x.dtype)[:, 0]

    def _branch(self, student, teacher, roi, instances, is_negative, roi_is_illusion, objects=None,
                context=None) -> dict[str, torch.Tensor]:
        if instances.ndim != 4 or instances.shape[0] != student.shape[0] or instances.shape[2:] != student.shape[2:]:
            raise ValueError(f"instances must be (B, J, H, W) matching student {tuple(student.shape)}, got {tuple(instances.shape)}")
        w = self.weights
        dtype = student.dtype
        b, _, h, wd = student.shape
        teacher = teacher.detach()
        with torch.no_grad():
            positive = ~is_negative.view(-1, 1, 1, 1)
            regions = G.boundary_regions(G.mask_to_bool(roi) & positive, self.ring_size, self.guard_size)
            roi_b = regions["roi"]
            inst_b = G.mask_to_bool(instances) & roi_b
            # guard and background as one stack of two maps (three or more cost page faults per call)
            outer = torch.empty(b, 2, h * wd, dtype=dtype, device=student.device)
            outer[:, 0] = G.mask_to_float(regions["guard"].flatten(1), dtype)
            outer[:, 1] = G.mask_to_float(regions["background"].flatten(1), dtype)
            mu, sigma = _background_zstats(teacher, outer[:, 1])
            z_t = _normalize(teacher, mu, sigma)
            resp_t = G.second_order(z_t)
            ring = _PixelList(regions["ring"], dtype)
            edge, seam = _edge_seam_on(ring, resp_t, self.edge_quantile)  # (B, N) bool each
            # the curvature target: the teacher's outside the ROI, zero inside (|L(z)| there)
            curvature_target = resp_t.masked_fill_(roi_b, 0.0)
            roi_f = G.mask_to_float(roi_b.flatten(1), dtype)[:, None]
        z = _normalize(student, mu, sigma)
        curvature_gap = (G.second_order(z) - curvature_target).abs().flatten(1)[:, None]  # (B, 1, HW)
        outer_means = _region_sums(curvature_gap, outer) / outer.sum(-1).clamp_min(1.0)  # guard, background
        curvature = _region_sums(curvature_gap, roi_f)[:, 0] / roi_f.sum(-1)[:, 0].clamp_min(1.0)
        background = outer[:, 1:]
        bg_depth = _region_sums((z - z_t).abs().flatten(1)[:, None], background)[:, 0] / background.sum(-1)[:, 0].clamp_min(1.0)

        with torch.no_grad():
            seam_map = G.put_samples(seam, ring.index, ring.valid, h, wd)
            smooth_t = G.masked_smooth_at(z_t, seam_map, ring.index, self.seam_sigma, self.seam_size)
            edge_f, seam_f = edge.to(dtype), seam.to(dtype)
            kept_f = 1.0 - self._near_roi(roi_b, ring, self.seam_margin) if self.seam_margin else None
            edge_w, seam_w = (edge_f, seam_f) if kept_f is None else (edge_f * kept_f, seam_f * kept_f)
        seam_gap = (ring.take(z)[:, 0] - smooth_t).abs()
        edge_gap = G.take_samples(curvature_gap, ring.index)[:, 0]
        terms = {
            "bg_depth": bg_depth,
            "bg_curvature": outer_means[:, 1],
            "seam": (seam_gap * seam_w).sum(1) / seam_w.sum(1).clamp_min(1.0),
            "edge": (edge_gap * edge_w).sum(1) / edge_w.sum(1).clamp_min(1.0),
            "guard": outer_means[:, 0],
            "objects": self._object_term(z, z_t, curvature_gap, roi_b, objects),
        }
        nkp = (
            w.bg_depth * terms["bg_depth"]
            + w.bg_curvature * terms["bg_curvature"]
            + w.seam * terms["seam"]
            + w.edge * terms["edge"]
            + w.guard * terms["guard"]
        )
        if w.objects:
            nkp = nkp + w.objects * terms["objects"]
        with torch.no_grad():
            own_rings = G.binary_dilate(inst_b, self.ring_size) & ~roi_b  # each instance's own ring
            own_rings_f = ring.take_mask(own_rings, dtype)
            if self.fit_margin:  # fit the planes on the ring's outer band only
                own_rings_f = own_rings_f * (1.0 - self._near_roi(roi_b, ring, self.fit_margin))[:, None]
            ring_sides = _RingSide(ring, ring.take(z_t), own_rings_f, seam_f)
        if context is not None:
            context.update(student=student, teacher=teacher, mu=mu, sigma=sigma)
        hkr_terms = self._hkr(z, z_t, inst_b, ring_sides, roi_is_illusion, context)
        hkr_terms["curvature"] = curvature if self.mode == "gsd" else torch.zeros_like(nkp)
        terms.update(hkr_terms)
        hkr = w.plane * (hkr_terms["plane"] + w.anchor * hkr_terms["anchor"]) + w.gate * hkr_terms["gate"]
        if self.mode == "gsd":
            hkr = hkr + w.curvature * hkr_terms["curvature"]
        hkr = hkr * (~is_negative).to(hkr.dtype)
        terms["hkr"] = hkr
        terms["nkp"] = nkp
        terms["total"] = hkr + nkp
        return terms

    @staticmethod
    def _object_term(z, z_t, curvature_gap, roi_b, objects) -> torch.Tensor:
        """mean_obj |z - z_T| + mean_obj |L(z) - L(z_T)| on real-object pixels outside the ROI: (B,);
        zeros without a mask."""
        if objects is None:
            return torch.zeros(z.shape[0], device=z.device, dtype=z.dtype)
        with torch.no_grad():
            on_object = G.mask_to_float((G.mask_to_bool(objects) & ~roi_b).flatten(1), z.dtype)[:, None]
        count = on_object.sum(-1)[:, 0].clamp_min(1.0)
        depth_gap = _region_sums((z - z_t).abs().flatten(1)[:, None], on_object)[:, 0]
        return (depth_gap + _region_sums(curvature_gap, on_object)[:, 0]) / count

    # --- plane hypotheses --------------------------------------------------------------------

    def _hypothesis_weights(self, ring: _RingSide, centroid: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """Fit supports on the ring list (B, J, K, N): each instance's whole ring, then random halves."""
        rings = ring.instance_rings
        b, j, _ = rings.shape
        if self.planes == 1:
            return rings[:, :, None]
        cx, cy = centroid
        x, y = ring.pixels.x[:, None], ring.pixels.y[:, None]
        supports = [rings]
        for _ in range((self.planes - 1 + 1) // 2):
            angle = torch.rand(b, j, device=rings.device, dtype=rings.dtype) * (2 * math.pi)
            side = (x - cx[..., None]) * angle.cos()[..., None] + (y - cy[..., None]) * angle.sin()[..., None]
            supports += [rings * (side >= 0), rings * (side < 0)]
        return torch.stack(supports[: self.planes], dim=2)

    def _hkr(self, z, z_t, instances, ring, roi_is_illusion, context=None) -> dict[str, torch.Tensor]:
        """Plane terms, on one row of pixels per instance: ``instances`` bool (B, J, H, W); ``context``:
        receives ``plane`` and ``plane_mask`` (:meth:`_plane_map`) when given."""
        b, j = instances.shape[:2]
        dtype = z.dtype
        rows = _InstanceRows(instances, dtype)
        with torch.no_grad():
            members = rows.valid  # (B, J, M)
            area = members.sum(-1)
            present = (area > 0).to(dtype)  # (B, J)
            area = area.clamp_min(1.0)
            z_t_in = rows.take(z_t)
            centroid = ((members * rows.x).sum(-1) / area, (members * rows.y).sum(-1) / area)
            supports = self._hypothesis_weights(ring, centroid)  # (B, J, K, N_ring)
            k = supports.shape[2]
            coeffs = G.fit_planes_at(ring.z_t[:, 0], ring.pixels.x, ring.pixels.y, supports.reshape(b, j * k, -1), self.ridge)
            a, slope_y, c = (coeffs.view(b, j, k, 3)[..., i, None] for i in range(3))
            planes = torch.addcmul(torch.addcmul(c, a, rows.x[:, :, None]), slope_y, rows.y[:, :, None])  # (B, J, K, M)
            if context is not None:
                context["plane"], context["plane_mask"] = self._plane_map(planes[:, :, 0], rows, *z.shape[-2:])
        z_in = rows.take(z)
        plane_gaps = torch.linalg.vecdot((z_in[:, :, None] - planes).abs(), members[:, :, None]) / area[..., None]  # l_jk
        zeros = torch.zeros(b, device=z.device, dtype=dtype)
        if self.mode == "simple_l1":
            plane = (plane_gaps[..., 0] * present).sum(1)
            return {"plane": plane, "anchor": zeros, "gate": zeros}

        keep_gap = torch.linalg.vecdot((z_in - z_t_in).abs(), members) / area  # the "keep the teacher" hypothesis
        with torch.no_grad():
            a, slope_y, c = (coeffs.view(b, j, k, 3)[..., i, None] for i in range(3))
            on_ring = a * ring.pixels.x[:, None, None] + slope_y * ring.pixels.y[:, None, None] + c  # (B, J, K, N_ring)
            ring_weight = ring.instance_rings[:, :, None]
            # residual of each hypothesis on the instance's whole ring (comparable across k)
            residuals = ((ring.z_t[:, None] - on_ring).abs() * ring_weight).sum(-1) / ring_weight.sum(-1).clamp_min(1.0)
            features = self._gate_features(z_t_in, members, ring, residuals, z.shape[-1] * z.shape[-2])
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
        target_logits = torch.cat([-residuals / self.temperature, torch.zeros_like(keep_gap)[..., None]], -1)
        target_logits = torch.cat(
            [target_logits[..., :k], torch.where(keep_allowed, target_logits[..., k], torch.full_like(keep_gap, -1e4))[..., None]], -1
        )
        q = target_logits.softmax(-1)
        choices = 1.0 + keep_allowed.to(dtype) + (k - 1)
        q = (1 - self.label_smoothing) * q + self.label_smoothing / choices[..., None]
        q = torch.where(torch.cat([torch.ones_like(plane_gaps, dtype=torch.bool), keep_allowed[..., None]], -1), q, torch.zeros_like(q))
        gate_ce = -(q * logits.log_softmax(-1)).sum(-1)
        anchor = plane_gaps.min(-1).values
        return {
            "plane": (mixture * present).sum(1),
            "anchor": (anchor * present).sum(1),
            "gate": (gate_ce * present).sum(1),
        }

    @staticmethod
    def _plane_map(values: torch.Tensor, rows: _InstanceRows, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Each instance's plane on its own pixels as maps: values (B, J, M) -> ``plane`` (B, 1, H, W)
        (the mean where instances overlap) and ``plane_mask`` {0, 1} (B, 1, H, W)."""
        b = values.shape[0]
        weights = rows.valid.reshape(b, -1)
        total = values.new_zeros(b, height * width).scatter_add_(1, rows.index, values.reshape(b, -1) * weights)
        count = values.new_zeros(b, height * width).scatter_add_(1, rows.index, weights)
        plane = total / count.clamp_min(1.0)
        return plane.view(b, 1, height, width), (count > 0).to(values.dtype).view(b, 1, height, width)

    # --- painting/twin pairs (beyond the paper) --------------------------------------------------

    @staticmethod
    def pair_difference(context: dict, pairs: torch.Tensor) -> torch.Tensor:
        """The paired difference term per (painting, twin) pair: (P,).

        ``context``: what :meth:`branch` filled for the batch; ``pairs`` (P, 2) long, the batch rows of
        each painting and its twin (same crop, flip and jitter: :mod:`mirage_gsd.gsd.data.paired`).
        Both images are normalized by the painting's teacher background statistics (the twin's
        background is the painting's, up to the real objects' shadows). The target is
        target(twin) - target(painting): the twin's target is the teacher's twin prediction, the
        painting's is the plane HKR fits on each ROI instance's own ring (whole-ring hypothesis)
        inside the instance and the teacher outside the ROI (what NKP keeps), so
        ``D* = z_T(twin) - where(roi, pi, z_T(painting))``. With the student difference
        ``D = z_S(twin) - z_S(painting)``, on the pixels of the painting's ROI instances::

            mean_roi |D - D*| + mean_roi |L(D) - L(D*)|

        It is zero when the student's difference equals the target, whatever the common level of the
        two images, and its gradient on the two images is equal and opposite: the twin's pixel is
        held by ``weight / N_roi`` per pixel (z part) and the painting's pulled by the same amount the
        other way. HKR pulls a painting's pixel with ``plane * (mixture + anchor) / N_roi`` (0.8 / N_roi
        at the paper's weights), while NKP holds a twin's ROI pixel only as background, with
        ``bg_depth / N_background`` (0.04x of that pull in the full view, 0.38x in the crop view, as
        as measured on the world's paired batches): so the difference term at weight w holds the twin's ROI
        pixel with w / 0.8 times HKR's depth pull on the painting's (3.75x at w = 3).
        """
        if pairs.numel() == 0:
            return context["student"].new_zeros(0)
        paint, twin = pairs[:, 0], pairs[:, 1]
        mu, sigma = context["mu"][paint], context["sigma"][paint]
        z_paint = _normalize(context["student"][paint], mu, sigma)
        z_twin = _normalize(context["student"][twin], mu, sigma)
        with torch.no_grad():
            plane_mask = context["plane_mask"][paint]
            painting_target = torch.where(plane_mask > 0, context["plane"][paint],
                                          _normalize(context["teacher"][paint], mu, sigma))
            target = _normalize(context["teacher"][twin], mu, sigma) - painting_target
            target_response = G.second_order(target)
            on_roi = plane_mask.flatten(1)
        difference = z_twin - z_paint
        depth_gap = G.flat_masked_mean((difference - target).abs().flatten(1), on_roi)
        curvature_gap = G.flat_masked_mean((G.second_order(difference) - target_response).abs().flatten(1), on_roi)
        return depth_gap + curvature_gap

    def _gate_features(self, z_t_in, members, ring, residuals, pixels: int) -> torch.Tensor:
        """Per-instance statistics for the gate: (B, J, GATE_FEATURES + K)."""
        roi_mean, roi_std = _mean_std(z_t_in, members)  # on each instance's row
        rings = ring.instance_rings
        ring_mean, ring_std = _mean_std(ring.z_t, rings)
        seam_mean, _ = _mean_std(ring.z_t, rings * ring.seam[:, None])
        feats = [
            members.sum(-1) / pixels,
            rings.sum(-1) / pixels,
            roi_mean,
            roi_std,
            ring_mean,
            ring_std,
            (seam_mean - roi_mean).abs(),  # seam gap: ring level vs ROI level
            residuals.min(-1).values,
            residuals.max(-1).values,
            residuals.mean(-1),
        ]
        return torch.cat([torch.stack(feats, -1), residuals], -1)

    # --- both branches -----------------------------------------------------------------------

    def forward(self, crop: dict, full: dict, is_negative: torch.Tensor,
                pairs: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Dual-view loss. ``crop`` / ``full``: dicts with student, teacher, roi, instances.

        ``pairs`` (P, 2): the (painting, twin) rows of a paired batch; with ``weights.difference`` on,
        each pair's :meth:`pair_difference` joins its painting's row (so the batch mean keeps HKR's scale).
        Returns ``loss`` (scalar, mean over the batch) and per-term batch means for logging
        (``crop/<term>``, ``full/<term>``; ``<view>/difference`` is the mean over pairs).
        """
        w = self.weights
        out = {}
        total = 0.0
        paired = bool(w.difference) and pairs is not None and pairs.numel() > 0
        for name, view, weight in (("crop", crop, w.crop_view), ("full", full, w.full_view)):
            if view is None or weight == 0:
                continue
            context = {} if paired else None
            terms = self.branch(
                view["student"], view["teacher"], view["roi"], view["instances"], is_negative, view.get("roi_is_illusion"),
                view.get("objects"), context,
            )
            if paired:
                pairs = pairs.to(terms["total"].device)
                difference = self.pair_difference(context, pairs)
                terms["total"] = terms["total"].index_add(0, pairs[:, 0], w.difference * difference)
            total = total + weight * terms["total"].mean()
            for key, value in terms.items():
                out[f"{name}/{key}"] = value.mean().detach()
            if paired:
                out[f"{name}/difference"] = difference.mean().detach()
        out["loss"] = total if isinstance(total, torch.Tensor) else torch.zeros((), requires_grad=True)
        return out


__all__ = ["GSDLoss", "GSDWeights", "PlaneGate", "F", "autocast_disabled"]
