import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.losses import GSDLoss, GSDWeights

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
    assert student.grad is not None and student.grad.abs().sum() > 0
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
    assert torch.equal(terms["gate"], torch.zeros(2)) and torch.equal(terms["curvature"], torch.zeros(2))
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
