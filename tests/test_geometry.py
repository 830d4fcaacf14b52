"""Pure tensor ops against numpy / OpenCV references written from the rule text."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G

torch.set_num_threads(1)


def grid(height, width, dtype=torch.float64):
    """Pixel index maps (1, 1, H, W): x = column, y = row."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    return xs[None, None], ys[None, None]


def random_masks(rng, batch, height, width, shares=(0.3, 0.6, 0.9)):
    """(B, 1, H, W) bool masks with different pixel counts per sample."""
    masks = np.stack([rng.random((height, width)) < shares[i % len(shares)] for i in range(batch)])
    return torch.from_numpy(masks[:, None])


def masked_values(x, mask, i):
    return x[i, 0].detach().numpy()[mask[i, 0].numpy().astype(bool)]


# --- second order ----------------------------------------------------------------------------


def test_second_order_of_a_plane_is_eps_inside_and_slope_on_the_border():
    a, b, c = 0.7, -1.3, 4.0
    xs, ys = grid(9, 12)
    plane = a * xs + b * ys + c
    response = G.second_order(plane)[0, 0].numpy()
    assert response.shape == (9, 12)
    np.testing.assert_allclose(response[1:-1, 1:-1], math.sqrt(1e-12), rtol=1e-3)
    # replicate padding: at the left column dxx = x[1] - x[0] = a, at the right -a; rows likewise
    np.testing.assert_allclose(response[1:-1, 0], abs(a), rtol=1e-9)
    np.testing.assert_allclose(response[1:-1, -1], abs(a), rtol=1e-9)
    np.testing.assert_allclose(response[0, 1:-1], abs(b), rtol=1e-9)
    np.testing.assert_allclose(response[-1, 1:-1], abs(b), rtol=1e-9)
    np.testing.assert_allclose(response[[0, 0, -1, -1], [0, -1, 0, -1]], math.hypot(a, b), rtol=1e-9)


def test_second_order_replicate_border_on_a_hand_made_array():
    x = np.array([[1.0, 4.0, 2.0, 7.0], [0.0, -3.0, 5.0, 1.0], [2.0, 2.0, 9.0, -1.0]])
    padded = np.pad(x, 1, mode="edge")
    dxx = padded[1:-1, 2:] - 2 * x + padded[1:-1, :-2]
    dyy = padded[2:, 1:-1] - 2 * x + padded[:-2, 1:-1]
    # spot-check the border rule by hand: (0, 0) has dxx = 4 - 1 = 3, dyy = 0 - 1 = -1
    assert (dxx[0, 0], dyy[0, 0]) == (3.0, -1.0)
    expected = np.sqrt(dxx**2 + dyy**2 + 1e-12)
    got_dxx, got_dyy = G.second_differences(torch.from_numpy(x)[None, None])
    np.testing.assert_allclose(got_dxx[0, 0].numpy(), dxx)
    np.testing.assert_allclose(got_dyy[0, 0].numpy(), dyy)
    np.testing.assert_allclose(G.second_order(torch.from_numpy(x)[None, None])[0, 0].numpy(), expected)


def test_second_order_of_a_parabola():
    xs, _ = grid(7, 10)
    dxx, dyy = G.second_differences(xs.square())
    np.testing.assert_allclose(dxx[0, 0, :, 1:-1].numpy(), 2.0)
    np.testing.assert_allclose(dyy[0, 0].numpy(), 0.0)
    np.testing.assert_allclose(G.second_order(xs.square())[0, 0, :, 1:-1].numpy(), 2.0, rtol=1e-9)


# --- masked reductions -----------------------------------------------------------------------

# both code paths: numpy sort on CPU tensors, torch sort when autograd (or a GPU) is involved
PATHS = ["numpy_sort", "torch_sort"]


def _maybe_grad(x, path):
    return x.clone().requires_grad_(True) if path == "torch_sort" else x


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_masked_quantile_matches_numpy(dtype, path):
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(3, 1, 23, 29))).to(dtype)
    mask = random_masks(rng, 3, 23, 29)
    qs = [0.0, 0.01, 0.1, 0.25, 0.5, 0.9, 0.99, 1.0]
    got = G.masked_quantile(_maybe_grad(x, path), mask, qs).detach()
    assert got.shape == (3, len(qs))
    for i in range(3):
        values = masked_values(x, mask, i)
        np.testing.assert_allclose(got[i].numpy(), np.quantile(values, qs), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("path", PATHS)
def test_masked_quantile_q_point_one_on_5041_pixels_float32(path):
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.random((2, 1, 71, 71)).astype(np.float32))
    mask = torch.ones(2, 1, 71, 71, dtype=torch.bool)
    mask[1, 0, 0, 0] = False  # 5040 pixels next to 5041
    got = G.masked_quantile(_maybe_grad(x, path), mask, 0.1).detach()
    for i in range(2):
        values = masked_values(x, mask, i)
        assert got[i, 0].item() == pytest.approx(float(np.quantile(values, 0.1)), rel=1e-6)
    # the exact 10% element must stay in the ">= quantile" set
    upper = G.mean_above_quantile(_maybe_grad(x, path), mask, 0.1).detach()
    for i in range(2):
        values = masked_values(x, mask, i)
        expected = values[values >= np.quantile(values, 0.1)]
        assert upper[i].item() == pytest.approx(float(expected.mean()), rel=1e-6)


def test_masked_quantile_empty_mask_gives_zeros():
    x = torch.randn(2, 1, 5, 6)
    mask = torch.zeros(2, 1, 5, 6, dtype=torch.bool)
    mask[1, 0, 2, 3] = True
    got = G.masked_quantile(x, mask, [0.1, 0.9])
    np.testing.assert_array_equal(got[0].numpy(), 0.0)
    np.testing.assert_allclose(got[1].numpy(), x[1, 0, 2, 3].item())


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("ties", [False, True], ids=["distinct", "ties"])
def test_top_share_sum_and_mean_above_quantile_match_numpy(dtype, path, ties):
    rng = np.random.default_rng(2)
    data = rng.random((3, 1, 31, 37)) * 4
    data = np.round(data) if ties else data  # heavy ties: ">=" must keep every tied value
    x = torch.from_numpy(data).to(dtype)
    mask = random_masks(rng, 3, 31, 37)
    top = G.top_share_sum(_maybe_grad(x, path), mask, 0.1).detach()
    upper_01 = G.mean_above_quantile(_maybe_grad(x, path), mask, 0.1).detach()
    upper_09 = G.mean_above_quantile(_maybe_grad(x, path), mask, 0.9).detach()
    both = G.top_sum_and_upper_mean(_maybe_grad(x, path), mask, 0.1, 0.1)
    rtol = 1e-5 if dtype == torch.float32 else 1e-10
    for i in range(3):
        values = masked_values(x, mask, i).astype(np.float64)
        k = math.ceil(0.1 * values.size)
        assert top[i].item() == pytest.approx(np.sort(values)[::-1][:k].sum(), rel=rtol)
        for q, got in ((0.1, upper_01), (0.9, upper_09)):
            threshold = np.quantile(masked_values(x, mask, i), q)
            assert got[i].item() == pytest.approx(values[values >= threshold].mean(), rel=rtol)
    np.testing.assert_allclose(both[0].detach().numpy(), top.numpy(), rtol=1e-12)
    np.testing.assert_allclose(both[1].detach().numpy(), upper_01.numpy(), rtol=1e-12)


def test_masked_mean_std_count():
    rng = np.random.default_rng(3)
    x = torch.from_numpy(rng.normal(size=(3, 1, 8, 9)))
    mask = random_masks(rng, 3, 8, 9)
    mask[2] = False
    counts = G.masked_count(mask)
    means = G.masked_mean(x, mask)
    stds = G.masked_std(x, mask)
    for i in range(2):
        values = masked_values(x, mask, i)
        assert counts[i].item() == values.size
        assert means[i].item() == pytest.approx(values.mean())
        assert stds[i].item() == pytest.approx(values.std())
    assert (counts[2].item(), means[2].item()) == (0, 0.0)


def test_quantile_normalize():
    rng = np.random.default_rng(4)
    x = torch.from_numpy(rng.normal(size=(3, 1, 12, 12)) * 5 + 2)
    mask = torch.zeros(3, 1, 12, 12, dtype=torch.bool)
    mask[0, 0, :4, :8] = True  # 32 pixels: enough
    mask[1, 0].view(-1)[:31] = True  # 31 pixels: too few -> zeros
    mask[2] = torch.from_numpy(rng.random((12, 12)) < 0.5)
    out = G.quantile_normalize(x, mask)
    assert out.shape == x.shape
    assert out.min() >= 0.0
    assert out.max() <= 1.0
    np.testing.assert_array_equal(out[1].numpy(), 0.0)
    for i in (0, 2):
        q1, q99 = np.quantile(masked_values(x, mask, i), [0.01, 0.99])
        expected = np.clip((x[i, 0].numpy() - q1) / (q99 - q1 + 1e-6), 0, 1)
        np.testing.assert_allclose(out[i, 0].numpy(), expected, rtol=1e-9, atol=1e-12)
        assert 0.0 < out[i, 0].numpy()[mask[i, 0].numpy()].mean() < 1.0


# --- morphology ------------------------------------------------------------------------------


def cv2_dilate(mask: np.ndarray, size: int) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8))


def _blob_masks(batch=2, height=24, width=30):
    rng = np.random.default_rng(5)
    masks = np.zeros((batch, 1, height, width), bool)
    masks[0, 0, 5:12, 8:20] = True
    masks[0, 0, 0:3, 26:30] = True  # touching the border
    masks[1, 0] = rng.random((height, width)) < 0.03
    return masks


@pytest.mark.parametrize("size", [3, 7, 9])
def test_dilate_matches_opencv(size):
    masks = _blob_masks()
    got = G.dilate(torch.from_numpy(masks), size)
    assert got.shape == masks.shape
    for i in range(masks.shape[0]):
        np.testing.assert_array_equal(got[i, 0].numpy(), cv2_dilate(masks[i, 0], size))
    # float {0, 1} masks are accepted as well as bool
    np.testing.assert_array_equal(G.dilate(torch.from_numpy(masks).double(), size).numpy(), got.numpy())


def test_background_mask_is_outside_a_9x9_dilation():
    masks = _blob_masks()
    got = G.background_mask(torch.from_numpy(masks), 4)
    for i in range(masks.shape[0]):
        np.testing.assert_array_equal(got[i, 0].numpy(), cv2_dilate(masks[i, 0], 9) == 0)


def test_boundary_masks_match_opencv_and_partition_the_image():
    masks = _blob_masks()
    parts = G.boundary_masks(torch.from_numpy(masks))
    total = sum(parts[name] for name in ("roi", "ring", "guard", "background"))
    np.testing.assert_array_equal(total.numpy(), 1.0)
    for name, part in parts.items():
        assert part.shape == masks.shape
        assert set(np.unique(part.numpy())) <= {0.0, 1.0}, name
    for i in range(masks.shape[0]):
        roi = masks[i, 0].astype(np.uint8)
        ring = cv2_dilate(roi, 7) - roi
        guard = cv2_dilate(roi + ring, 3) - (roi + ring)
        np.testing.assert_array_equal(parts["ring"][i, 0].numpy(), ring)
        np.testing.assert_array_equal(parts["guard"][i, 0].numpy(), guard)
        np.testing.assert_array_equal(parts["background"][i, 0].numpy(), (1 - roi) * (1 - ring) * (1 - guard))
    assert parts["ring"].sum() > 0
    assert parts["guard"].sum() > 0


def test_edge_seam_partition_the_ring():
    masks = _blob_masks()
    ring = G.boundary_masks(torch.from_numpy(masks))["ring"]
    response = torch.from_numpy(np.random.default_rng(6).normal(size=masks.shape))
    edge, seam = G.edge_seam(ring, response, 0.9)
    np.testing.assert_array_equal((edge + seam).numpy(), ring.numpy())
    assert (edge * seam).sum() == 0
    for i in range(masks.shape[0]):
        on_ring = ring[i, 0].numpy() > 0
        magnitude = np.abs(response[i, 0].numpy())
        threshold = np.quantile(magnitude[on_ring], 0.9)
        np.testing.assert_array_equal(edge[i, 0].numpy() > 0, on_ring & (magnitude >= threshold))
        assert 0.05 < edge[i, 0].sum().item() / on_ring.sum() < 0.2


def test_masked_smooth_is_restricted_to_the_mask():
    rng = np.random.default_rng(7)
    masks = torch.from_numpy(_blob_masks())
    value = 3.25
    garbage = torch.from_numpy(rng.normal(size=masks.shape) * 100)
    x = torch.where(masks, torch.full_like(garbage, value), garbage)  # constant on the mask only
    smooth = G.masked_smooth(x, masks)
    assert smooth.shape == x.shape
    np.testing.assert_allclose(smooth.numpy()[masks.numpy()], value, rtol=1e-9)
    # a constant everywhere stays that constant everywhere the mask reaches
    constant = torch.full(masks.shape, -1.5, dtype=torch.float64)
    np.testing.assert_allclose(G.masked_smooth(constant, masks).numpy(), -1.5, rtol=1e-9)


def test_masked_smooth_matches_a_numpy_normalized_gaussian():
    rng = np.random.default_rng(8)
    x = rng.normal(size=(20, 22))
    mask = rng.random((20, 22)) < 0.4
    t = np.arange(13) - 6.0
    k = np.exp(-0.5 * (t / 4.0) ** 2)
    kernel = np.outer(k, k) / k.sum() ** 2
    padded_x, padded_m = np.pad(x * mask, 6), np.pad(mask.astype(float), 6)
    num = np.zeros_like(x)
    den = np.zeros_like(x)
    for dy in range(13):
        for dx in range(13):
            num += kernel[dy, dx] * padded_x[dy:dy + 20, dx:dx + 22]
            den += kernel[dy, dx] * padded_m[dy:dy + 20, dx:dx + 22]
    got = G.masked_smooth(torch.from_numpy(x)[None, None], torch.from_numpy(mask)[None, None])[0, 0].numpy()
    np.testing.assert_allclose(got, num / den, rtol=1e-7)


# --- normalization ---------------------------------------------------------------------------


def test_background_zstats():
    rng = np.random.default_rng(9)
    x = torch.from_numpy(rng.normal(size=(2, 1, 10, 11)) * 3 + 1)
    background = torch.from_numpy(rng.random((2, 1, 10, 11)) < 0.5)
    background[1] = False  # empty background: whole-image statistics
    mu, sigma = G.background_zstats(x, background)
    assert mu.shape == sigma.shape == (2, 1, 1, 1)
    values = masked_values(x, background, 0)
    assert mu[0].item() == pytest.approx(values.mean())
    assert sigma[0].item() == pytest.approx(values.std())
    whole = x[1, 0].numpy()
    assert mu[1].item() == pytest.approx(whole.mean())
    assert sigma[1].item() == pytest.approx(whole.std())
    z = G.zscore(x, mu, sigma)
    assert masked_values(z, background, 0).mean() == pytest.approx(0.0, abs=1e-12)
    assert masked_values(z, background, 0).std() == pytest.approx(1.0)
    # a constant background has std clamped, not zero
    _, flat_sigma = G.background_zstats(torch.ones(1, 1, 4, 4), torch.ones(1, 1, 4, 4, dtype=torch.bool))
    assert flat_sigma.item() == pytest.approx(1e-6)


# --- resampling ------------------------------------------------------------------------------


def bilinear_crop(full: np.ndarray, crop_box, image_size, out_size) -> np.ndarray:
    """From the rule text: positions linspace(x1*Wf/W0, x2*Wf/W0, w) etc., clamped, bilinear."""
    hf, wf = full.shape
    w0, h0 = image_size
    h, w = out_size
    x1, y1, x2, y2 = crop_box
    px = np.clip(np.linspace(x1 * wf / w0, x2 * wf / w0, w), 0, wf - 1)
    py = np.clip(np.linspace(y1 * hf / h0, y2 * hf / h0, h), 0, hf - 1)
    out = np.empty((h, w))
    for r, y in enumerate(py):
        for c, x in enumerate(px):
            xa, ya = int(np.floor(x)), int(np.floor(y))
            xb, yb = min(xa + 1, wf - 1), min(ya + 1, hf - 1)
            fx, fy = x - xa, y - ya
            top = full[ya, xa] * (1 - fx) + full[ya, xb] * fx
            bottom = full[yb, xa] * (1 - fx) + full[yb, xb] * fx
            out[r, c] = top * (1 - fy) + bottom * fy
    return out


def test_resample_to_crop_matches_numpy_bilinear():
    rng = np.random.default_rng(10)
    full = rng.normal(size=(2, 1, 9, 13))
    boxes = [[5, 3, 52, 36], [0, 0, 40, 20]]  # the first reaches the right and bottom edges: clamped
    sizes = [[52, 36], [80, 60]]
    out = G.resample_to_crop(torch.from_numpy(full), torch.tensor(boxes), torch.tensor(sizes), (7, 11))
    assert out.shape == (2, 1, 7, 11)
    for i in range(2):
        expected = bilinear_crop(full[i, 0], boxes[i], sizes[i], (7, 11))
        np.testing.assert_allclose(out[i, 0].numpy(), expected, rtol=1e-9, atol=1e-12)
    # float32 too, and the box corners land on the right samples
    out32 = G.resample_to_crop(torch.from_numpy(full).float(), torch.tensor(boxes), torch.tensor(sizes), (7, 11))
    np.testing.assert_allclose(out32.numpy(), out.numpy(), rtol=1e-4, atol=1e-5)
    assert out[0, 0, -1, -1].item() == pytest.approx(full[0, 0, -1, -1])


def test_resample_to_crop_identity_when_the_crop_is_the_whole_grid():
    full = torch.from_numpy(np.random.default_rng(11).normal(size=(1, 1, 6, 8)))
    # image 8x6 sampled at 8 positions from 0 to 7 (box [0, 0, 7, 5] in a 8x6 image)
    out = G.resample_to_crop(full, torch.tensor([[0, 0, 7, 5]]), torch.tensor([[8, 6]]), (6, 8))
    np.testing.assert_allclose(out.numpy(), full.numpy(), rtol=1e-9, atol=1e-12)


# --- plane fits ------------------------------------------------------------------------------


def unit_grid(height, width):
    xs, ys = np.meshgrid(np.linspace(-1, 1, width), np.linspace(-1, 1, height))
    return xs, ys


def test_fit_planes_recovers_a_known_plane_and_fits_each_weight_map():
    height, width = 16, 20
    xs, ys = unit_grid(height, width)
    left_plane, right_plane = (0.3, -1.2, 0.5), (-2.0, 0.4, 1.5)
    z = np.where(xs < 0, left_plane[0] * xs + left_plane[1] * ys + left_plane[2],
                 right_plane[0] * xs + right_plane[1] * ys + right_plane[2])
    rng = np.random.default_rng(12)
    weights = np.stack([xs < 0, xs >= 0, np.ones_like(xs, bool)]).astype(np.float64)
    soft = rng.random((height, width))
    weights = np.concatenate([weights, soft[None]])  # K = 4, the last one non-binary
    coeffs = G.fit_planes(torch.from_numpy(z)[None, None], torch.from_numpy(weights)[None], ridge=1e-10)
    assert coeffs.shape == (1, 4, 3)
    np.testing.assert_allclose(coeffs[0, 0].numpy(), left_plane, atol=1e-7)
    np.testing.assert_allclose(coeffs[0, 1].numpy(), right_plane, atol=1e-7)
    basis = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1)
    for k in (2, 3):
        root = np.sqrt(weights[k].ravel())[:, None]
        expected = np.linalg.lstsq(basis * root, z.ravel() * root[:, 0], rcond=None)[0]
        np.testing.assert_allclose(coeffs[0, k].numpy(), expected, atol=1e-7)
    assert not np.allclose(coeffs[0, 2].numpy(), coeffs[0, 3].numpy())


def test_fit_planes_ridge_shrinks_towards_zero():
    xs, ys = unit_grid(8, 8)
    z = torch.from_numpy(2 * xs - ys + 3)[None, None]
    weights = torch.ones(1, 1, 8, 8, dtype=torch.float64)
    exact = G.fit_planes(z, weights, ridge=1e-10)
    shrunk = G.fit_planes(z, weights, ridge=50.0)
    assert (shrunk.abs() < exact.abs()).all()


def test_eval_planes_inverts_fit_planes():
    coeffs = torch.tensor([[[0.5, -0.25, 2.0], [1.0, 1.0, -1.0]], [[0.0, 3.0, 0.1], [-2.0, 0.0, 0.0]]], dtype=torch.float64)
    planes = G.eval_planes(coeffs, 11, 13)
    assert planes.shape == (2, 2, 11, 13)
    xs, ys = unit_grid(11, 13)
    np.testing.assert_allclose(planes[0, 0].numpy(), 0.5 * xs - 0.25 * ys + 2.0, atol=1e-12)
    weights = torch.ones(2, 1, 11, 13, dtype=torch.float64)
    for k in range(2):
        refit = G.fit_planes(planes[:, k:k + 1], weights, ridge=1e-10)
        np.testing.assert_allclose(refit[:, 0].numpy(), coeffs[:, k].numpy(), atol=1e-7)


# --- shape checks and batching ---------------------------------------------------------------

MAP = torch.rand(2, 1, 12, 14)
MASK = torch.rand(2, 1, 12, 14) > 0.5
BAD = torch.rand(2, 12, 14)  # (B, H, W): the channel axis is missing

SHAPE_CALLS = {
    "second_differences": lambda: G.second_differences(BAD),
    "second_order": lambda: G.second_order(BAD),
    "masked_count": lambda: G.masked_count(BAD > 0.5),
    "masked_mean.x": lambda: G.masked_mean(BAD, MASK),
    "masked_std.x": lambda: G.masked_std(BAD, MASK),
    "masked_quantile.x": lambda: G.masked_quantile(BAD, MASK, 0.5),
    "masked_quantile.mask": lambda: G.masked_quantile(MAP, BAD > 0.5, 0.5),
    "top_share_sum": lambda: G.top_share_sum(BAD, MASK),
    "mean_above_quantile": lambda: G.mean_above_quantile(BAD, MASK),
    "top_sum_and_upper_mean.mask": lambda: G.top_sum_and_upper_mean(MAP, BAD > 0.5),
    "quantile_normalize.x": lambda: G.quantile_normalize(BAD, MASK),
    "quantile_normalize.mask": lambda: G.quantile_normalize(MAP, BAD > 0.5),
    "dilate": lambda: G.dilate(BAD > 0.5, 3),
    "background_mask": lambda: G.background_mask(BAD > 0.5),
    "boundary_masks": lambda: G.boundary_masks(BAD > 0.5),
    "edge_seam.ring": lambda: G.edge_seam(BAD > 0.5, MAP),
    "edge_seam.response": lambda: G.edge_seam(MASK, BAD),
    "masked_smooth.x": lambda: G.masked_smooth(BAD, MASK),
    "background_zstats.x": lambda: G.background_zstats(BAD, MASK),
    "background_zstats.background": lambda: G.background_zstats(MAP, BAD > 0.5),
    "resample_to_crop": lambda: G.resample_to_crop(BAD, torch.tensor([[0, 0, 4, 4]] * 2), torch.tensor([[8, 8]] * 2), (3, 3)),
    "fit_planes.z": lambda: G.fit_planes(BAD, MAP),
    "fit_planes.weights": lambda: G.fit_planes(MAP, BAD),
}

# a (B, H, W) mask next to a good map: flatten(1) gives the same length, so only a check catches it
MASK_ONLY_CALLS = {
    "masked_mean.mask": (lambda: G.masked_mean(MAP, BAD > 0.5), r"\(B, 1, H, W\)"),
    "masked_std.mask": (lambda: G.masked_std(MAP, BAD > 0.5), r"\(B, 1, H, W\)"),
    "masked_smooth.mask": (lambda: G.masked_smooth(MAP, BAD > 0.5), r"\(B, 1, H, W\)"),
}


@pytest.mark.parametrize("name", sorted(SHAPE_CALLS))
def test_functions_reject_a_map_without_channel_axis(name):
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)|\(B, K, H, W\)"):
        SHAPE_CALLS[name]()


def test_check_map_refuses_integer_maps_only_when_asked():
    G.check_map(torch.ones(1, 1, 2, 2, dtype=torch.long), "depth")  # shape only: the losses' masks may be ints
    with pytest.raises(ValueError, match=r"^depth must be a float tensor, got torch.int64$"):
        G.check_map(torch.ones(1, 1, 2, 2, dtype=torch.long), "depth", floating=True)
    with pytest.raises(ValueError, match=r"^depth must be a \(B, 1, H, W\) tensor, got \(1, 2, 2\)$"):
        G.check_map(torch.ones(1, 2, 2), "depth", floating=True)


@pytest.mark.parametrize("name", sorted(MASK_ONLY_CALLS))
def test_functions_reject_a_mask_without_channel_axis(name):
    call, message = MASK_ONLY_CALLS[name]
    with pytest.raises(ValueError, match=message):
        call()


def _per_sample_equal(batched, single_calls):
    for i, single in enumerate(single_calls):
        for got, want in zip(batched, single, strict=True):
            np.testing.assert_allclose(got[i : i + 1].numpy(), want.numpy(), rtol=1e-12, atol=1e-12)


def test_batched_calls_equal_per_sample_calls():
    rng = np.random.default_rng(13)
    x = torch.from_numpy(rng.normal(size=(3, 1, 18, 21)))
    masks = torch.from_numpy(_blob_masks(3, 18, 21))
    masks[2, 0, 2:9, 3:15] = True
    sample = lambda t, i: t[i : i + 1]

    def ops(x, m):
        parts = G.boundary_masks(m)
        edge, seam = G.edge_seam(parts["ring"], G.second_order(x))
        mu, sigma = G.background_zstats(x, parts["background"])
        top, upper = G.top_sum_and_upper_mean(G.second_order(x), m)
        return (G.second_order(x), G.masked_quantile(x, m, [0.1, 0.5, 0.9]), top, upper,
                G.quantile_normalize(x, m), parts["ring"], parts["guard"], edge, seam,
                G.masked_smooth(x, seam), mu, sigma, G.masked_mean(x, m), G.masked_std(x, m),
                G.fit_planes(x, torch.cat([parts["ring"], seam], 1).double()))

    batched = ops(x, masks)
    _per_sample_equal(batched, [ops(sample(x, i), sample(masks, i)) for i in range(3)])

    boxes = torch.tensor([[2, 1, 30, 20], [0, 0, 40, 30], [10, 5, 21, 18]])
    sizes = torch.tensor([[42, 36], [40, 30], [21, 18]])
    out = G.resample_to_crop(x, boxes, sizes, (5, 7))
    for i in range(3):
        single = G.resample_to_crop(sample(x, i), boxes[i : i + 1], sizes[i : i + 1], (5, 7))
        np.testing.assert_allclose(out[i : i + 1].numpy(), single.numpy(), rtol=1e-12, atol=1e-12)


def test_second_differences_equal_kornia_filter2d_with_replicate_border():
    # the design card's library op, kept out of the hot path only for speed (bench/kornia_ops.py)
    import kornia

    x = torch.rand(3, 1, 17, 23, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    along_x = torch.tensor([[[0.0, 0.0, 0.0], [1.0, -2.0, 1.0], [0.0, 0.0, 0.0]]], dtype=torch.float64)
    dxx, dyy = G.second_differences(x)
    torch.testing.assert_close(dxx, kornia.filters.filter2d(x, along_x, border_type="replicate"), rtol=0, atol=1e-14)
    torch.testing.assert_close(dyy, kornia.filters.filter2d(x, along_x.transpose(1, 2), border_type="replicate"),
                               rtol=0, atol=1e-14)


@pytest.mark.parametrize("size", [3, 7, 15])
def test_binary_dilate_equals_kornia_morphology_dilation(size):
    import kornia

    masks = torch.rand(2, 1, 31, 40, generator=torch.Generator().manual_seed(size)) > 0.9
    expected = kornia.morphology.dilation(masks.float(), torch.ones(size, size)) > 0.5
    assert torch.equal(G.binary_dilate(masks, size), expected)
