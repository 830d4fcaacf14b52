import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.gsd.losses import GSDLoss, GSDWeights

H, W = 48, 64


def plane(a=0.6, b=-0.4, c=2.0, batch=2):
    gx, gy = G.pixel_coords(H, W)
    return (a * gx + b * gy + c).expand(batch, 1, H, W).clone()


def box_roi(batch=2, y=(14, 30), x=(20, 44)):
    roi = torch.zeros(batch, 1, H, W)
    roi[:, :, y[0] : y[1], x[0] : x[1]] = 1
    return roi


def bump(roi):
    gx, gy = G.pixel_coords(H, W)
    return torch.exp(-((gx + 0.05) ** 2 + (gy + 0.08) ** 2) / 0.03) * roi


def negatives(batch=2, value=False):
    return torch.full((batch,), value, dtype=torch.bool)


def test_planar_student_has_no_curvature_and_sits_on_the_ring_plane():
    roi = box_roi()
    teacher = plane() + 0.8 * bump(roi)  # spurious bump inside, a clean plane on the ring
    loss = GSDLoss()
    terms = loss.branch(plane(), teacher, roi, roi.clone(), negatives())
    assert terms["curvature"].abs().max() < 1e-5
    # the ring planes are exact, so the student on the true plane is ~0 from the best hypothesis
    assert terms["anchor"].max() < 1e-3
    # a student that kept the bump is penalized by both HKR terms
    bumpy = loss.branch(teacher, teacher, roi, roi.clone(), negatives())
    assert (bumpy["curvature"] > 100 * terms["curvature"] + 1e-3).all()
    assert (bumpy["anchor"] > 50 * terms["anchor"] + 1e-3).all()


def test_anchor_measures_the_distance_to_the_ring_plane_in_background_units():
    roi = box_roi()
    teacher = plane() + 0.8 * bump(roi)
    loss = GSDLoss()
    mu, sigma = G.background_zstats(teacher, loss.masks(roi)["background"])
    offset = 0.3
    terms = loss.branch(plane() + offset * roi, teacher, roi, roi.clone(), negatives())
    expected = offset / sigma.flatten()
    torch.testing.assert_close(terms["anchor"], expected, rtol=2e-2, atol=1e-3)


def test_student_equal_to_teacher_gives_zero_preservation_terms():
    roi = box_roi()
    torch.manual_seed(0)
    teacher = plane() + 0.3 * torch.randn(2, 1, H, W)
    terms = GSDLoss().branch(teacher.clone(), teacher, roi, roi.clone(), negatives())
    for key in ("bg_depth", "bg_curvature", "edge", "guard"):
        assert terms[key].abs().max() == 0, key
    # the seam term compares to the *smoothed* teacher: zero when the teacher is smooth there
    flat_teacher = torch.full((2, 1, H, W), 3.0) + 0.5 * bump(roi)
    flat_teacher[:, :, :4] += torch.randn(2, 1, 4, W)  # texture far from the ring keeps sigma_B > 0
    terms = GSDLoss().branch(flat_teacher.clone(), flat_teacher, roi, roi.clone(), negatives())
    assert terms["nkp"].abs().max() < 1e-5


def test_negatives_get_exactly_zero_hkr():
    roi = box_roi()
    teacher = plane() + bump(roi)
    student = (teacher + 0.1 * torch.randn_like(teacher)).requires_grad_()
    terms = GSDLoss().branch(student, teacher, roi, roi.clone(), negatives(value=True))
    assert torch.equal(terms["hkr"], torch.zeros(2))
    assert (terms["nkp"] > 0).all()


def test_gradients_reach_the_student_and_the_gate_only():
    roi = box_roi()
    teacher = (plane() + bump(roi)).requires_grad_()
    student = (plane() + 0.5 * bump(roi)).requires_grad_()
    loss = GSDLoss()
    view = {"student": student, "teacher": teacher, "roi": roi, "instances": roi.clone()}
    out = loss(view, view, negatives())
    out["loss"].backward()
    assert student.grad is not None
    assert student.grad.abs().sum() > 0
    assert teacher.grad is None  # the teacher is detached inside the loss
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in loss.gate.parameters())
    assert sum(p.grad.abs().sum() for p in loss.gate.parameters()) > 0


@pytest.mark.parametrize(
    "make_roi",
    [
        lambda: torch.zeros(2, 1, H, W),  # empty ROI
        lambda: box_roi(y=(0, 20), x=(0, 30)),  # touching the border
        lambda: box_roi(y=(20, 21), x=(30, 31)),  # a single pixel
        lambda: torch.ones(2, 1, H, W),  # ROI everywhere: no background
    ],
)
def test_loss_is_finite_on_degenerate_rois(make_roi):
    roi = make_roi()
    teacher = plane() + 0.2 * torch.randn(2, 1, H, W)
    student = (teacher + 0.1).requires_grad_()
    loss = GSDLoss()
    view = {"student": student, "teacher": teacher, "roi": roi, "instances": roi.clone()}
    out = loss(view, view, negatives())
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    assert torch.isfinite(student.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in loss.gate.parameters() if p.grad is not None)


def test_two_instances_are_fitted_on_their_own_rings():
    roi_a = box_roi(y=(8, 20), x=(6, 22))
    roi_b = box_roi(y=(26, 40), x=(36, 58))
    instances = torch.cat([roi_a, roi_b], 1)
    roi = instances.amax(1, keepdim=True)
    gx, _ = G.pixel_coords(H, W)
    # two surfaces: a plane on the left half, another on the right half of the image
    teacher = torch.where(gx < 0, plane(0.5, 0.2, 2.0), plane(-0.7, 0.4, 2.5)) + bump(roi)
    student = torch.where(gx < 0, plane(0.5, 0.2, 2.0), plane(-0.7, 0.4, 2.5))
    loss = GSDLoss()
    terms = loss.branch(student, teacher, roi, instances, negatives())
    assert terms["anchor"].max() < 2e-3  # each ROI sits on its own surface's plane


def test_simple_l1_ablation_has_one_plane_and_no_gate_terms():
    roi = box_roi()
    teacher = plane() + bump(roi)
    loss = GSDLoss(mode="simple_l1")
    terms = loss.branch(plane() + 0.2 * roi, teacher, roi, roi.clone(), negatives())
    assert loss.planes == 1
    assert torch.equal(terms["gate"], torch.zeros(2))
    assert torch.equal(terms["curvature"], torch.zeros(2))
    assert (terms["plane"] > 0).all()


def test_weights_scale_the_terms():
    roi = box_roi()
    teacher = plane() + bump(roi)
    student = plane() + 0.1 * torch.randn(2, 1, H, W)
    base = GSDLoss().branch(student, teacher, roi, roi.clone(), negatives())
    no_nkp = GSDLoss(GSDWeights(bg_depth=0, bg_curvature=0, seam=0, edge=0, guard=0)).branch(
        student, teacher, roi, roi.clone(), negatives()
    )
    assert torch.equal(no_nkp["nkp"], torch.zeros(2))
    torch.testing.assert_close(no_nkp["bg_depth"], base["bg_depth"])


# --- the optimized loss against a straightforward reference -----------------------------------
#
# The reference follows docs/design.md ("The GSD loss") literally: one sample and one
# instance at a time, OpenCV dilations, numpy quantiles, explicit 13x13 Gaussian window sums and
# an explicit normal-equation solve. Only the gate MLP is shared (it holds the parameters).

import math

import cv2
import numpy as np

from mirage_gsd.gsd.losses import GATE_FEATURES


def _ref_dilate(mask: np.ndarray, size: int) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)


def _ref_second_order(x: torch.Tensor) -> torch.Tensor:
    """sqrt(dxx^2 + dyy^2 + 1e-12) of a (H, W) map with edge-replicated neighbours."""
    padded = torch.cat([x[:, :1], x, x[:, -1:]], 1)
    padded = torch.cat([padded[:1], padded, padded[-1:]], 0)
    dxx = padded[1:-1, 2:] - 2 * x + padded[1:-1, :-2]
    dyy = padded[2:, 1:-1] - 2 * x + padded[:-2, 1:-1]
    return torch.sqrt(dxx**2 + dyy**2 + 1e-12)


def _ref_smooth(x: np.ndarray, mask: np.ndarray, sigma=4.0, size=13) -> np.ndarray:
    t = np.arange(size) - size // 2
    k = np.exp(-0.5 * (t / sigma) ** 2)
    kernel = np.outer(k, k) / k.sum() ** 2
    r = size // 2
    px, pm = np.pad(x * mask, r), np.pad(mask.astype(float), r)
    num, den = np.zeros_like(x), np.zeros_like(x)
    h, w = x.shape
    for dy in range(size):
        for dx in range(size):
            num += kernel[dy, dx] * px[dy : dy + h, dx : dx + w]
            den += kernel[dy, dx] * pm[dy : dy + h, dx : dx + w]
    return np.where(den > 1e-6, num / np.maximum(den, 1e-6), x)


def _mean(x: torch.Tensor, mask) -> torch.Tensor:
    mask = torch.as_tensor(np.asarray(mask, dtype=float))
    return (x * mask).sum() / max(float(mask.sum()), 1.0)


def _ref_branch(loss, student, teacher, roi, instances, is_negative, roi_is_illusion, angles):
    """Per-sample terms of docs/design.md's GSD loss, float64; ``angles`` (B, J) split the rings."""
    wt = loss.weights
    b, j, h, w = instances.shape
    k_planes, ridge = loss.planes, loss.ridge
    xs, ys = np.linspace(-1, 1, w), np.linspace(-1, 1, h)
    gx, gy = np.meshgrid(xs, ys)
    out = {key: [] for key in ("bg_depth", "bg_curvature", "seam", "edge", "guard", "curvature", "plane", "anchor", "gate", "hkr", "nkp", "total")}
    for i in range(b):
        positive = not bool(is_negative[i])
        m = (roi[i, 0].numpy() > 0.5) & positive
        ring = _ref_dilate(m, 7) & ~m
        guard = _ref_dilate(m | ring, 3) & ~(m | ring)
        bg = ~(m | ring | guard)
        t = teacher[i, 0].detach().double()
        values = t.numpy()[bg] if bg.any() else t.numpy().ravel()
        mu, sigma = values.mean(), max(values.std(), 1e-6)
        z = (student[i, 0] - mu) / sigma
        z_t = (t - mu) / sigma
        lap, lap_t = _ref_second_order(z), _ref_second_order(z_t)
        response = lap_t.abs().numpy()
        edge = ring & (response >= np.quantile(response[ring], loss.edge_quantile)) if ring.any() else ring
        seam = ring & ~edge
        smooth = torch.from_numpy(_ref_smooth(z_t.numpy(), seam))
        gap = (lap - lap_t).abs()
        nkp_terms = {
            "bg_depth": _mean((z - z_t).abs(), bg),
            "bg_curvature": _mean(gap, bg),
            "seam": _mean((z - smooth).abs(), seam),
            "edge": _mean(gap, edge),
            "guard": _mean(gap, guard),
        }
        plane_sum = anchor_sum = gate_sum = torch.zeros((), dtype=torch.float64)
        for jj in range(j):
            inst = (instances[i, jj].numpy() > 0.5) & m
            if not inst.any():
                continue
            ring_j = _ref_dilate(inst, 7) & ~m
            area = inst.sum()
            cx, cy = gx[inst].mean(), gy[inst].mean()
            side = (gx - cx) * math.cos(angles[i, jj]) + (gy - cy) * math.sin(angles[i, jj])
            supports = [ring_j, ring_j & (side >= 0), ring_j & (side < 0)][:k_planes]
            residuals, gaps = [], []
            for support in supports:
                phi = np.stack([gx[support], gy[support], np.ones(support.sum())], 1)
                coeffs = np.linalg.solve(phi.T @ phi + ridge * np.eye(3), phi.T @ z_t.numpy()[support])
                plane = coeffs[0] * gx + coeffs[1] * gy + coeffs[2]
                residuals.append(np.abs(z_t.numpy() - plane)[ring_j].mean() if ring_j.any() else 0.0)
                gaps.append(_mean((z - torch.from_numpy(plane)).abs(), inst))
            gaps = torch.stack(gaps)
            if loss.mode == "simple_l1":
                plane_sum = plane_sum + gaps[0]
                continue
            residuals = torch.tensor(residuals, dtype=torch.float64)
            zt_in, zt_ring = z_t.numpy()[inst], z_t.numpy()[ring_j]
            seam_j = ring_j & seam
            feats = [area / (h * w), ring_j.sum() / (h * w), zt_in.mean(), math.sqrt(zt_in.var() + 1e-12),
                     zt_ring.mean() if ring_j.any() else 0.0, math.sqrt(zt_ring.var() + 1e-12) if ring_j.any() else 1e-6,
                     abs((z_t.numpy()[seam_j].mean() if seam_j.any() else 0.0) - zt_in.mean()),
                     residuals.min().item(), residuals.max().item(), residuals.mean().item(), *residuals.tolist()]
            assert len(feats) == GATE_FEATURES + k_planes
            logits = loss.gate(torch.tensor(feats, dtype=torch.float64))
            allowed = not bool(roi_is_illusion[i, jj])
            keep = _mean((z - z_t).abs(), inst)
            if not allowed:
                logits = torch.cat([logits[:k_planes], torch.full((1,), -1e4, dtype=torch.float64)])
            mixture = (logits.softmax(-1) * torch.cat([gaps, keep[None]])).sum()
            target = torch.cat([-residuals / loss.temperature, torch.tensor([0.0 if allowed else -1e4], dtype=torch.float64)]).softmax(-1)
            target = (1 - loss.label_smoothing) * target + loss.label_smoothing / (k_planes + allowed)
            if not allowed:
                target[-1] = 0.0
            plane_sum = plane_sum + mixture
            anchor_sum = anchor_sum + gaps.min()
            gate_sum = gate_sum - (target * logits.log_softmax(-1)).sum()
        curvature = _mean(lap.abs(), m) if loss.mode == "gsd" else torch.zeros((), dtype=torch.float64)
        hkr = wt.plane * (plane_sum + wt.anchor * anchor_sum) + wt.gate * gate_sum + wt.curvature * curvature
        hkr = hkr * positive
        nkp = sum(getattr(wt, name) * value for name, value in nkp_terms.items())
        terms = dict(nkp_terms, curvature=curvature, plane=plane_sum, anchor=anchor_sum, gate=gate_sum, hkr=hkr, nkp=nkp, total=hkr + nkp)
        for key, value in terms.items():
            out[key].append(torch.as_tensor(value, dtype=torch.float64))
    return {key: torch.stack(value) for key, value in out.items()}


def _random_case(seed, batch=3, surfaces=2, height=H, width=W):
    """Smooth random teacher/student fields, disjoint box-with-a-bite instances, one negative."""
    g = torch.Generator().manual_seed(seed)

    def smooth(scale):
        coarse = torch.randn(batch, 1, height // 6 + 2, width // 6 + 2, generator=g, dtype=torch.float64)
        return scale * torch.nn.functional.interpolate(coarse, (height, width), mode="bicubic", align_corners=False)

    instances = torch.zeros(batch, surfaces, height, width, dtype=torch.float64)
    for i in range(batch):
        taken = torch.zeros(height, width, dtype=torch.bool)
        for j in range(surfaces - (i == 2)):  # the last sample has a padded (empty) instance
            y0 = int(torch.randint(-2, height - 8, (1,), generator=g))
            x0 = int(torch.randint(-2, width - 8, (1,), generator=g))
            hh, ww = (int(v) for v in torch.randint(5, 16, (2,), generator=g))
            box = torch.zeros(height, width, dtype=torch.bool)
            box[max(y0, 0) : y0 + hh, max(x0, 0) : x0 + ww] = True
            box[max(y0, 0) : y0 + hh // 2, max(x0, 0) : x0 + ww // 3] = False  # not a rectangle
            box &= ~taken
            taken |= box
            instances[i, j] = box.double()
    roi = instances.amax(1, keepdim=True)
    roi[0, 0, 1:3, 1:4] = 1.0  # ROI pixels outside every instance
    teacher = smooth(1.0) + plane(0.7, -0.3, 2.0, batch).double() + 0.02 * torch.randn(batch, 1, height, width, generator=g, dtype=torch.float64)
    teacher = teacher + roi * smooth(0.8)
    student = teacher + smooth(0.3) + 0.01 * torch.randn(batch, 1, height, width, generator=g, dtype=torch.float64)
    is_negative = torch.tensor([False, False, True])[:batch]
    roi_is_illusion = torch.rand(batch, surfaces, generator=g) < 0.5
    return student, teacher, roi, instances, is_negative, roi_is_illusion


def _angles(seed, batch, surfaces):
    torch.manual_seed(seed)
    return (torch.rand(batch, surfaces, dtype=torch.float64) * (2 * math.pi)).numpy()


@pytest.mark.parametrize("mode", ["gsd", "simple_l1"])
@pytest.mark.parametrize("seed", [0, 1])
def test_branch_matches_a_literal_reference(mode, seed):
    student, teacher, roi, instances, is_negative, roi_is_illusion = _random_case(seed)
    torch.manual_seed(100)
    loss = GSDLoss(mode=mode).double()
    student = student.requires_grad_()
    torch.manual_seed(7)  # the split angles are the only random draw inside the loss
    got = loss.branch(student, teacher, roi, instances, is_negative, roi_is_illusion)
    (grad_got,) = torch.autograd.grad((got["total"] * torch.tensor([1.0, 0.7, 1.3], dtype=torch.float64)).sum(), student)
    ref = _ref_branch(loss, student, teacher, roi, instances, is_negative, roi_is_illusion, _angles(7, 3, 2))
    (grad_ref,) = torch.autograd.grad((ref["total"] * torch.tensor([1.0, 0.7, 1.3], dtype=torch.float64)).sum(), student)
    for key, value in ref.items():
        torch.testing.assert_close(got[key], value, rtol=1e-9, atol=1e-11, msg=key)
    torch.testing.assert_close(grad_got, grad_ref, rtol=1e-8, atol=1e-11)
    assert (ref["plane"][:2] > 0).all()
    assert (ref["seam"][:2] > 0).all()


def test_overlapping_instances_are_each_fitted_and_scored_on_their_own_pixels():
    student, teacher, roi, instances, is_negative, roi_is_illusion = _random_case(3)
    instances[:, 1] = torch.maximum(instances[:, 1], instances[:, 0])  # the second one covers the first
    assert (instances[:2].sum(1) > 1).any()
    torch.manual_seed(100)
    loss = GSDLoss().double()
    torch.manual_seed(7)
    got = loss.branch(student, teacher, roi, instances, is_negative, roi_is_illusion)
    ref = _ref_branch(loss, student, teacher, roi, instances, is_negative, roi_is_illusion, _angles(7, 3, 2))
    for key, value in ref.items():
        torch.testing.assert_close(got[key], value, rtol=1e-9, atol=1e-11, msg=key)


# --- the device path: static shapes, nothing read back -----------------------------------------

from torch.utils._python_dispatch import TorchDispatchMode

HOST_READS = {"aten._local_scalar_dense", "aten.item", "aten.nonzero", "aten.masked_select", "aten.lift_fresh",
              "aten.unique", "aten._unique2", "aten.unique_consecutive", "aten.bincount", "aten.repeat_interleave"}


class HostReadLog(TorchDispatchMode):
    """Records every op that reads a value back to the host, or makes a tensor from Python data
    (an implicit host-to-device copy): ``.item()``, ``nonzero``, boolean-mask indexing, ..."""

    def __init__(self):
        super().__init__()
        self.reads = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func.overloadpacket)
        bool_index = name in ("aten.index", "aten.index_put", "aten.index_put_") and any(
            isinstance(t, torch.Tensor) and t.dtype == torch.bool for t in (args[1] if len(args) > 1 else []) if t is not None
        )
        if name in HOST_READS or bool_index:
            self.reads.append(name)
        return func(*args, **(kwargs or {}))


def _run(loss, case, seed=7):
    student, teacher, roi, instances, is_negative, roi_is_illusion = case
    student = student.clone().requires_grad_()
    torch.manual_seed(seed)
    terms = loss.branch(student, teacher, roi, instances, is_negative, roi_is_illusion)
    terms["total"].sum().backward()
    return {**{k: v.detach() for k, v in terms.items()}, "grad": student.grad}


def test_device_path_equals_the_cpu_path_and_reads_nothing_back(monkeypatch):
    case = _random_case(4)
    loss = GSDLoss().double()
    with HostReadLog() as cpu_log:
        on_cpu = _run(loss, case)
    assert "aten.nonzero" in cpu_log.reads  # the CPU path compacts the ring: the log sees it
    # the path every non-CPU device takes, forced on the CPU
    monkeypatch.setattr(G.checks, "host_reads_are_free", lambda x: False)
    with HostReadLog() as device_log:
        on_device = _run(loss, case)
    assert device_log.reads == []
    for key, value in on_cpu.items():
        torch.testing.assert_close(on_device[key], value, rtol=1e-10, atol=1e-12, msg=key)


def test_loss_runs_on_the_meta_device():
    # meta tensors hold no values: .item(), nonzero, boolean indexing and .numpy() all raise there
    b, j = 2, 2
    student = torch.zeros(b, 1, H, W, device="meta", requires_grad=True)
    view = {"student": student, "teacher": torch.zeros(b, 1, H, W, device="meta"),
            "roi": torch.zeros(b, 1, H, W, device="meta"), "instances": torch.zeros(b, j, H, W, device="meta")}
    loss = GSDLoss().to("meta")
    out = loss(view, view, torch.zeros(b, dtype=torch.bool, device="meta"))
    out["loss"].backward()
    assert student.grad.shape == student.shape
    assert student.grad.device.type == "meta"


# --- the fast geometry the loss relies on ---------------------------------------------------------


@pytest.mark.parametrize("size", [3, 7, 9, 13])
def test_binary_dilate_matches_kornia(size):
    import kornia
    g = torch.Generator().manual_seed(size)
    masks = torch.rand(3, 2, 23, 31, generator=g) < 0.03
    masks[0, 0, 0, :3] = masks[0, 1, -1, -1] = masks[1, 0, 5:9, 0] = True  # on the borders
    masks[2, 1] = False  # empty
    expected = kornia.morphology.dilation(masks.double(), torch.ones(size, size, dtype=torch.float64)) > 0.5
    assert torch.equal(G.binary_dilate(masks, size), expected)
    assert torch.equal(G.dilate(masks[:, :1].double(), size), expected[:, :1].float())


@pytest.mark.parametrize("tile", [4, 16])
def test_masked_smooth_at_equals_the_dense_smoothing_on_the_listed_pixels(tile):
    g = torch.Generator().manual_seed(tile)
    x = torch.randn(2, 1, 37, 45, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 1, 37, 45, generator=g) < 0.3
    listed = torch.rand(2, 1, 37, 45, generator=g) < 0.2
    listed[:, :, 0, :] = listed[:, :, :, -1] = True  # borders
    listed[1] = False
    listed[1, 0, 36, 44] = True  # one pixel in the far corner
    index, valid = G.mask_samples(listed)
    assert index.shape[1] == int(listed[0].sum())
    assert valid.sum() == listed.sum()
    got = G.masked_smooth_at(x, mask, index, tile=tile)
    expected = G.take_samples(G.masked_smooth(x, mask), index)[:, 0]
    torch.testing.assert_close(got[valid], expected[valid], rtol=1e-12, atol=1e-12)


def test_pixel_lists_round_trip(monkeypatch):
    g = torch.Generator().manual_seed(3)
    mask = torch.rand(3, 1, 9, 11, generator=g) < 0.25
    mask[2] = False
    for compact in (True, False):
        monkeypatch.setattr(G.checks, "host_reads_are_free", lambda x, compact=compact: compact)
        index, valid = G.mask_samples(mask)
        assert index.shape[1] == (int(mask.flatten(1).sum(1).max()) if compact else 99)
        assert torch.equal(G.put_samples(G.take_samples(mask, index)[:, 0] & valid, index, valid, 9, 11), mask)
        x, y = G.sample_coords(index, 9, 11, torch.float64)
        gx, gy = G.pixel_coords(9, 11, dtype=torch.float64)
        torch.testing.assert_close(x[valid], gx.expand(3, 1, 9, 11)[mask], rtol=0, atol=0)
        torch.testing.assert_close(y[valid], gy.expand(3, 1, 9, 11)[mask], rtol=0, atol=0)


def test_second_order_backward_is_the_autograd_of_its_formula():
    x = torch.randn(2, 1, 7, 9, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(G.second_order, (x,))
    with torch.no_grad():
        plain = G.second_order(x)
    assert torch.equal(G.second_order(x).detach(), plain)  # the differentiable path computes the same values


def test_fit_planes_at_on_a_list_equals_the_map_fit():
    g = torch.Generator().manual_seed(11)
    z = torch.randn(2, 1, 12, 15, generator=g, dtype=torch.float64)
    weights = (torch.rand(2, 3, 12, 15, generator=g) < 0.4).double()
    index, valid = G.mask_samples(torch.ones(2, 1, 12, 15, dtype=torch.bool))
    x, y = G.sample_coords(index, 12, 15, torch.float64)
    on_list = G.fit_planes_at(G.take_samples(z, index)[:, 0], x, y, G.take_samples(weights, index))
    # independent normal equations
    gx, gy = G.pixel_coords(12, 15, dtype=torch.float64)
    phi = torch.stack([gx.flatten(), gy.flatten(), torch.ones(180, dtype=torch.float64)], 1)
    for i in range(2):
        for k in range(3):
            wk = weights[i, k].flatten()
            gram = phi.T @ (phi * wk[:, None]) + 1e-3 * torch.eye(3, dtype=torch.float64)
            torch.testing.assert_close(on_list[i, k], torch.linalg.solve(gram, phi.T @ (wk * z[i, 0].flatten())))
