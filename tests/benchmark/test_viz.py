"""The plot functions on tiny arrays: files written, the data they return is what they were given."""

import math

import matplotlib.image as mpimg
import numpy as np
import pytest

from mirage_gsd.benchmark.scoring import InstanceScore
from mirage_gsd.benchmark.viz import plot_boundary_masks, plot_instance_panels, plot_second_order_space


def _check_png(path, min_bytes=8_000, min_height=200, min_width=300):
    assert path.is_file(), path
    assert path.stat().st_size > min_bytes, f"{path} is only {path.stat().st_size} bytes"
    pixels = mpimg.imread(path)
    assert pixels.shape[0] >= min_height, pixels.shape
    assert pixels.shape[1] >= min_width, pixels.shape
    # not one flat colour
    assert pixels[..., :3].std() > 0.01
    return pixels


def test_second_order_space_returns_the_points_per_model(tmp_path):
    first = [{"top10sum": [1.0, 2.0], "mean10": [0.1, 0.2]}, {"top10sum": [3.0, 3.0], "mean10": [0.3, 0.3]}]
    second = [InstanceScore("a", (5.0, 1.0), (0.5, 0.05), (4, 4))]  # objects work as well as dicts
    out = tmp_path / "space" / "plot.png"
    data = plot_second_order_space({"teacher": first, "student": second}, out)
    assert list(data) == ["teacher", "student"]
    np.testing.assert_array_equal(data["teacher"]["top10sum"], [[1.0, 2.0], [3.0, 3.0]])
    np.testing.assert_array_equal(data["teacher"]["mean10"], [[0.1, 0.2], [0.3, 0.3]])
    np.testing.assert_array_equal(data["student"]["top10sum"], [[5.0, 1.0]])
    assert data["student"]["mean10"].shape == (1, 2)
    _check_png(out)


def test_second_order_space_needs_a_model(tmp_path):
    with pytest.raises(ValueError, match="no model"):
        plot_second_order_space({}, tmp_path / "x.png")


def _instance(height=24, width=32):
    ys, xs = np.mgrid[0:height, 0:width]
    image = np.stack([xs / width, ys / height, 0.5 * np.ones_like(xs)], -1).astype(np.float32)
    roi = np.zeros((height, width), bool)
    roi[4:20, 8:24] = True
    return image, roi


def test_instance_panels_difference_and_roi_frames(tmp_path):
    image, roi = _instance()
    flat = np.full((12, 16), 2.0)  # a constant teacher: no second-order response anywhere
    bump = flat.copy()
    bump[5:7, 7:9] += 1.0  # a bump inside the ROI, for the student
    crop_flat = np.full((8, 8), 2.0)
    crop_box = [8, 4, 24, 20]  # exactly the ROI's box
    out = tmp_path / "panel.png"
    drawn = plot_instance_panels(image, roi, flat, crop_flat, bump, crop_flat.copy(), out, crop_box)
    _check_png(out, min_width=800)
    # the ROI on the 12x16 prediction grid is the 24x32 square [4:20, 8:24] halved
    expected_roi = np.zeros((12, 16), bool)
    expected_roi[2:10, 4:12] = True
    np.testing.assert_array_equal(drawn["full/roi"], expected_roi)
    assert drawn["crop/roi"].all()  # the crop box is the ROI's box
    # constant map: quantile-normalized to zeros, so L = sqrt(1e-12) everywhere
    np.testing.assert_allclose(drawn["full/teacher_second_order"], 1e-6, rtol=1e-6)
    difference = drawn["full/difference"]
    assert difference.shape == (12, 16)
    assert difference[drawn["full/roi"]].max() > 0.5  # the bump is the student's, so red (positive)
    np.testing.assert_allclose(drawn["crop/difference"], 0.0, atol=1e-12)  # same crop predictions


def test_instance_panels_accept_polygons(tmp_path):
    image, roi = _instance()
    square = [np.array([[8, 4], [23, 4], [23, 19], [8, 19]], float)]  # fillPoly includes the edge pixels
    pred = np.random.default_rng(0).random((24, 32))
    by_mask = plot_instance_panels(image, roi, pred, pred[:8, :8], pred, pred[:8, :8], tmp_path / "a.png", [0, 0, 16, 16])
    by_polygon = plot_instance_panels(image, square, pred, pred[:8, :8], pred, pred[:8, :8], tmp_path / "b.png", [0, 0, 16, 16])
    np.testing.assert_array_equal(by_mask["full/roi"], by_polygon["full/roi"])
    with pytest.raises(ValueError, match="crop box"):
        plot_instance_panels(image, roi, pred, pred, pred, pred, tmp_path / "c.png", [0, 0, 40, 16])


def test_boundary_masks_counts(tmp_path):
    height = width = 40
    image = np.full((height, width, 3), 0.5, np.float32)
    roi = np.zeros((height, width), bool)
    roi[15:25, 15:25] = True  # 10 x 10, far from the border
    noise = np.random.default_rng(1).random((height, width))  # distinct responses: no ties at the quantile
    out = tmp_path / "masks.png"
    drawn = plot_boundary_masks(image, roi, out, prediction=noise)
    _check_png(out, min_bytes=4_000, min_height=150)
    assert drawn["roi"].sum() == 100
    assert drawn["ring"].sum() == 16 * 16 - 10 * 10  # 7x7 dilation grows 3 px a side
    assert drawn["guard"].sum() == 18 * 18 - 16 * 16  # 3x3 beyond the ring: 1 px
    np.testing.assert_array_equal(drawn["edge"] | drawn["seam"], drawn["ring"])
    assert not (drawn["edge"] & drawn["seam"]).any()
    # values >= the linear-interpolation 90% quantile of 156 distinct values: positions 140..155
    assert drawn["edge"].sum() == 156 - math.ceil(0.9 * 155)
    # without a prediction the image luminance is the response; edge stays inside the ring
    plain = plot_boundary_masks(image, roi, tmp_path / "plain.png")
    assert not (plain["edge"] & ~plain["ring"]).any()


def _ink_columns(pixels: np.ndarray) -> np.ndarray:
    """Per image column: does anything but the white background show there?"""
    return (pixels[..., :3] < 0.9).any(axis=(0, 2))


def test_instance_panel_colorbar_labels_stay_inside_the_figure(tmp_path):
    image, roi = _instance()
    rng = np.random.default_rng(0)
    # a student within 2e-3 of its teacher: difference ticks like -0.015, cut at the right edge before
    teacher = rng.uniform(0.0, 1.0, (12, 16))
    student = teacher + rng.normal(0.0, 2e-3, teacher.shape)
    out = tmp_path / "panel.png"
    plot_instance_panels(image, roi, teacher, teacher[2:10, 4:12], student, student[2:10, 4:12], out, [8, 4, 24, 20])
    ink = _ink_columns(mpimg.imread(out))
    assert not ink[-4:].any()  # a margin of background after the last colorbar's labels


def test_second_order_space_draws_mu_x1e4(tmp_path):
    # mu ~ 1e-4..1e-3 as on real data: the axis shows x1e-4 units, so tick labels are short
    points = [{"top10sum": [5.0 + i, 4.0 + i], "mean10": [(2 + i) * 1e-4, (1 + i) * 1e-4]} for i in range(6)]
    out = tmp_path / "space.png"
    data = plot_second_order_space({"teacher": points}, out)
    _check_png(out)
    np.testing.assert_allclose(data["teacher"]["mean10"][:, 0], [(2 + i) * 1e-4 for i in range(6)])  # returned unscaled
