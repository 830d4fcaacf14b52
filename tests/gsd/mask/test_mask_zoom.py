"""Scale augmentation of the mask's training (mirage_gsd/gsd/mask/zoom.py, geometry.zoom): image and
label stay aligned at every scale, a crop zooms out at most to its full view's scale, a full view zooms
in at most by ``zoom_in_max``, and a training step with zoom runs and trains."""

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G
from mirage_gsd.gsd.mask.zoom import crop_magnification, draw_zoom, zoom_views


def _square_scene(height=96, width=128):
    """An image that is bright exactly on its label: a square, and its label."""
    label = torch.zeros(1, 1, height, width)
    label[..., 30:62, 40:88] = 1.0
    image = label.expand(1, 3, height, width).clone() * 0.8 + 0.1
    return image, label


def _centroid(values: torch.Tensor) -> np.ndarray:
    weights = values[0, 0].double().numpy()
    ys, xs = np.mgrid[: weights.shape[0], : weights.shape[1]]
    return np.array([(weights * ys).sum(), (weights * xs).sum()]) / weights.sum()


@pytest.mark.parametrize("scale", [(2.0, 2.0), (3.0, 1.5), (0.5, 0.5), (0.7, 0.4)])
def test_image_and_label_stay_aligned_at_every_scale(scale):
    image, label = _square_scene()
    generator = torch.Generator().manual_seed(0)
    zoomed, (zlabel,) = zoom_views(image, [label], torch.tensor([scale], dtype=torch.float64), generator)
    bright = (zoomed[:, :1] > 0.5).float()
    assert zlabel.sum() > 0
    # the bright pixels and the labelled ones are the same pixels but for a one-pixel antialiased rim
    disagree = (bright != zlabel).float().sum() / zlabel.sum()
    assert float(disagree) < 0.15
    np.testing.assert_allclose(_centroid(bright), _centroid(zlabel), atol=0.75)
    if scale[0] > 1:  # zoomed out: the square is smaller by the scale (its mirrored copies, whole or cut, beside it)
        import cv2

        _, _, stats, _ = cv2.connectedComponentsWithStats(zlabel[0, 0].numpy().astype(np.uint8))
        areas = stats[1:, cv2.CC_STAT_AREA]
        assert float(areas.max()) == pytest.approx(32 * 48 / (scale[0] * scale[1]), rel=0.2)
    else:  # zoomed in: a window of the view, magnified
        assert float(zlabel.mean()) >= float(label.mean()) * 0.5


def test_scale_one_returns_the_sample_untouched():
    image, label = _square_scene()
    zoomed, (zlabel,) = zoom_views(image, [label], torch.ones(1, 2, dtype=torch.float64))
    assert torch.equal(zoomed, image)
    assert torch.equal(zlabel, label)


def test_draws_stay_within_the_crops_full_view_scale_and_the_zoom_in_bound():
    batch = {"full": torch.zeros(64, 3, 96, 128), "crop": torch.zeros(64, 3, 96, 128),
             "crop_box": torch.tensor([[0.0, 0.0, 64.0, 96.0]]).repeat(64, 1),  # a quarter-width, half-height box
             "image_size": torch.tensor([[256.0, 192.0]]).repeat(64, 1)}
    magnification = crop_magnification(batch)
    torch.testing.assert_close(magnification[0], torch.tensor([4.0, 2.0], dtype=torch.float64))
    generator = torch.Generator().manual_seed(1)
    out = draw_zoom(batch, "crop", 1.0, 0.0, 2.0, generator)
    assert bool((out >= 1.0).all())
    assert bool((out[:, 0] <= 4.0 + 1e-9).all())
    assert bool((out[:, 1] <= 2.0 + 1e-9).all())
    # log-uniform: the same power on both axes, so the aspect of the zoom follows the box's
    torch.testing.assert_close(torch.log(out[:, 0]) / np.log(4.0), torch.log(out[:, 1]) / np.log(2.0))
    inward = draw_zoom(batch, "full", 0.0, 1.0, 2.5, generator)
    assert bool((inward <= 1.0).all())
    assert bool((inward >= 1 / 2.5 - 1e-9).all())
    assert draw_zoom(batch, "full", 1.0, 0.0, 2.0, generator) is None  # crops zoom out, full views zoom in
    half = draw_zoom(batch, "crop", 0.5, 0.0, 2.0, torch.Generator().manual_seed(2))
    untouched = (half == 1.0).all(1).float().mean()
    assert 0.25 < float(untouched) < 0.75


def test_zoom_keeps_labels_binary_and_geometry_zoom_is_exact_at_scale_one():
    labels = (torch.rand(2, 1, 20, 30) > 0.5).float()
    out = G.zoom(labels, torch.tensor([[1.7, 1.3], [0.6, 0.8]]), torch.zeros(2, 2), mode="nearest")
    assert set(out.unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(G.zoom(labels, torch.ones(2, 2), torch.zeros(2, 2), mode="nearest"), labels)


def test_a_zoomed_training_step_runs_and_lowers_its_loss():
    from mirage_gsd.gsd.mask.module import MaskModule

    torch.manual_seed(0)
    module = MaskModule(widths=(4, 8), input_size=(48, 64), zoom_out=1.0, zoom_in=1.0)
    image, label = _square_scene(48, 64)
    batch = {"full": image.repeat(4, 1, 1, 1), "crop": image.repeat(4, 1, 1, 1), "full_roi": label.repeat(4, 1, 1, 1),
             "crop_roi": label.repeat(4, 1, 1, 1), "crop_box": torch.tensor([[0.0, 0.0, 32.0, 24.0]]).repeat(4, 1),
             "image_size": torch.tensor([[64.0, 48.0]]).repeat(4, 1)}
    optimizer = torch.optim.AdamW(module.network.parameters(), lr=1e-2)
    losses = []
    for step in range(30):
        logits, target, objects = module.step_views(batch, ("full", "crop")[step % 2])
        assert logits.shape == target.shape
        from mirage_gsd.gsd.mask.module import balanced_bce

        loss = balanced_bce(logits, target, objects)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-6:]) < 0.7 * np.mean(losses[:6])
