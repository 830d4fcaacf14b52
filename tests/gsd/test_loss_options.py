"""GSDLoss options beyond the paper: each is off by default and reaches the loss only when on;
training_step logs every term of every view."""

import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.gsd.losses import GSDLoss, GSDWeights

# written out by hand, not read from the code: a new term must be added here on purpose
TERMS = ("bg_depth", "bg_curvature", "seam", "edge", "guard", "objects", "curvature", "plane", "anchor", "gate",
         "hkr", "nkp", "total")
H, W = 32, 40


def _roi() -> torch.Tensor:
    roi = torch.zeros(1, 1, H, W, dtype=torch.float64)
    roi[..., 10:22, 12:28] = 1.0
    return roi


def _plane() -> torch.Tensor:
    gx, gy = G.pixel_coords(H, W, dtype=torch.float64)
    return (0.8 * gx - 0.5 * gy + 2.0).view(1, 1, H, W)


def _branch(loss, student, teacher, roi, negative=False, objects=None):
    torch.manual_seed(3)  # the split angles of the plane hypotheses
    return loss.branch(student, teacher, roi, roi.clone(), torch.tensor([negative]), None, objects)


def test_defaults_are_the_paper_recipe():
    loss = GSDLoss()
    assert loss.fit_margin == 0
    assert loss.seam_margin == 0
    assert loss.weights.objects == 0.0


@pytest.mark.parametrize("margin", [-1, 3])
def test_margins_must_leave_part_of_the_ring(margin):
    with pytest.raises(ValueError, match="margin"):
        GSDLoss(fit_margin=margin)  # ring_size 7: a 3-px ring


def test_fit_margin_ignores_a_teacher_bump_that_leaks_into_the_ring():
    roi = _roi()
    plane = _plane()
    # the teacher's hallucinated bump leaks one pixel into the ring (a blurred prediction)
    leak = G.binary_dilate(roi.bool(), 3).double()
    teacher = plane + 0.6 * leak
    student = plane.clone()  # the true flat ground
    paper = _branch(GSDLoss().double(), student, teacher, roi)
    margin = _branch(GSDLoss(fit_margin=1).double(), student, teacher, roi)
    # planes fitted on the ring's outer band are the true ground: the flat student sits on them
    assert margin["anchor"].item() < 1e-3
    assert paper["anchor"].item() > 20 * margin["anchor"].item()


def test_seam_margin_frees_the_ring_pixels_next_to_the_roi():
    roi = _roi()
    teacher = _plane() + 0.3 * roi
    inner_band = (G.binary_dilate(roi.bool(), 3) & ~roi.bool()).double()
    moved = teacher + 0.5 * inner_band  # the student departs from the teacher only next to the ROI
    for margin, freed in ((0, False), (1, True)):
        loss = GSDLoss(seam_margin=margin).double()
        same = _branch(loss, teacher.clone(), teacher, roi)["seam"]
        departed = _branch(loss, moved, teacher, roi)["seam"]
        if freed:
            torch.testing.assert_close(departed, same)
        else:
            assert (departed - same).item() > 0.05


def test_object_term_reaches_the_loss_only_when_its_weight_is_on():
    torch.manual_seed(0)
    teacher = _plane() + 0.05 * torch.randn(1, 1, H, W, dtype=torch.float64)
    shift = 0.2
    student = teacher + shift  # a pure shift: |z - z_T| = shift / sigma_B, no curvature change
    roi = torch.zeros_like(teacher)  # a twin: no ROI, preservation only
    objects = torch.zeros_like(teacher)
    objects[..., 5:15, 5:20] = 1.0
    sigma = teacher.std(unbiased=False)
    off = GSDLoss().double()
    without = _branch(off, student, teacher, roi, negative=True)
    with_mask = _branch(off, student, teacher, roi, negative=True, objects=objects)
    torch.testing.assert_close(with_mask["total"], without["total"], rtol=0, atol=0)
    torch.testing.assert_close(with_mask["objects"], (shift / sigma).view(1), rtol=1e-6, atol=1e-9)
    assert without["objects"].item() == 0.0
    on = GSDLoss(GSDWeights(objects=2.0)).double()
    weighted = _branch(on, student, teacher, roi, negative=True, objects=objects)
    torch.testing.assert_close(weighted["total"] - without["total"], 2.0 * (shift / sigma).view(1), rtol=1e-6, atol=1e-9)


def test_training_step_logs_every_term_of_every_view(monkeypatch):
    from mirage_gsd.gsd.module import GSDModule

    torch.manual_seed(0)
    module = GSDModule(lora={"r": 2, "alpha": 4})
    logged = {}
    monkeypatch.setattr(module, "log", lambda name, value, **kw: logged.__setitem__(name, value))
    roi = torch.zeros(2, 1, 42, 56)
    roi[..., 10:30, 15:40] = 1
    batch = {"full": torch.rand(2, 3, 42, 56), "crop": torch.rand(2, 3, 42, 56), "full_roi": roi, "crop_roi": roi,
             "full_instances": roi.clone(), "crop_instances": roi.clone(), "is_negative": torch.tensor([False, True])}
    module.training_step(batch, 0)
    expected = {"train/loss"} | {f"train/{view}/{term}" for view in ("crop", "full") for term in TERMS}
    assert set(logged) == expected
    assert all(torch.isfinite(torch.as_tensor(v)).all() for v in logged.values())


def test_logged_terms_are_window_means_so_illusion_batches_are_seen_between_negative_ones(monkeypatch):
    from types import SimpleNamespace

    from mirage_gsd.gsd.module import GSDModule

    torch.manual_seed(0)
    module = GSDModule(lora={"r": 2, "alpha": 4})
    module._trainer = SimpleNamespace(log_every_n_steps=5)
    logged = {}
    monkeypatch.setattr(module, "log", lambda name, value, **kw: logged.__setitem__(name, float(value)))
    roi = torch.zeros(2, 1, 42, 56)
    roi[..., 10:30, 15:40] = 1

    def batch(negative):
        return {"full": torch.rand(2, 3, 42, 56), "crop": torch.rand(2, 3, 42, 56), "full_roi": roi, "crop_roi": roi,
                "full_instances": roi.clone(), "crop_instances": roi.clone(),
                "is_negative": torch.tensor([negative, negative])}

    curvature = []
    for step, negative in enumerate([False, False, False, False, True]):  # the 4:1 pattern
        module.training_step(batch(negative), step)
        curvature.append(logged["train/crop/curvature"])
    # the value recorded at the negative batch (the only one a period-5 logger would keep) is the
    # mean over the window, not the negative batch's own zero
    assert curvature[-1] > 0
    # the first four are running means of the illusion batches; the negative adds a zero: 4/5 of the last
    assert curvature[-1] == pytest.approx(0.8 * curvature[3], rel=1e-5)
