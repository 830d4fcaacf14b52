"""LabelMe -> illusion surfaces: labels, nested exclusions, bad files, image modes, ROI masks."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from mirage_gsd.io import load_image
from mirage_gsd.scenes.annotations import AnnotationError, NotAScene, load_scene, load_scenes
from mirage_gsd.scenes.instances import read_manifest

SQUARE = [(10, 10), (90, 10), (90, 90), (10, 90)]
INNER = [(30, 30), (60, 30), (60, 60), (30, 60)]


def rasterize(polygons, holes, size, crop_box=None, out_size=None):
    """ROI mask from the rule text: scale into the crop frame, int32-truncate, fill, clear holes.

    ``size`` = (w, h) of the image; ``crop_box`` = [x1, y1, x2, y2]; ``out_size`` = (h, w).
    """
    width, height = size
    x1, y1, x2, y2 = (0, 0, width, height) if crop_box is None else crop_box
    out_h, out_w = (y2 - y1, x2 - x1) if out_size is None else out_size
    scale_x, scale_y = out_w / (x2 - x1), out_h / (y2 - y1)

    def to_frame(points):
        points = np.asarray(points, dtype=np.float64)
        frame = np.stack([(points[:, 0] - x1) * scale_x, (points[:, 1] - y1) * scale_y], axis=1)
        return np.trunc(frame).astype(np.int32)  # truncation toward zero, not floor

    mask = np.zeros((int(out_h), int(out_w)), np.uint8)
    cv2.fillPoly(mask, [to_frame(p) for p in polygons], 1)
    if holes:
        cv2.fillPoly(mask, [to_frame(p) for p in holes], 0)
    return mask


def same_polygons(actual, expected):
    """Order-free equality of two lists of (N, 2) point arrays."""
    key = lambda p: tuple(np.round(np.asarray(p, np.float64), 6).ravel())
    return sorted(map(key, actual)) == sorted(map(key, expected))


# --- labels and the fixture ------------------------------------------------------------------


def test_fixture_scene_keeps_illu_polygons_and_ignores_person(mirage_small):
    annotation = mirage_small / "images" / "0000.json"
    document = json.loads(annotation.read_text())
    illu = [s["points"] for s in document["shapes"] if s["label"] == "illu"]
    person = [s["points"] for s in document["shapes"] if s["label"] == "person"]
    assert len(illu) == 3
    assert len(person) == 1

    scene = load_scene(annotation)
    assert scene.key == "0000"
    assert (scene.width, scene.height) == (640, 480)
    assert same_polygons(scene.polygons + scene.exclusions, illu)
    assert not any(np.allclose(p, person[0]) for p in scene.polygons + scene.exclusions if len(p) == 3)

    # independent nesting: a polygon whose vertices all lie within 2 px of another's inside
    nested = []
    for i, inner in enumerate(illu):
        for j, outer in enumerate(illu):
            contour = np.asarray(outer, np.float32)
            if i != j and all(cv2.pointPolygonTest(contour, tuple(map(float, v)), True) >= -2 for v in inner):
                nested.append(i)
    assert len(nested) == 1
    assert same_polygons(scene.exclusions, [illu[nested[0]]])
    assert len(scene.surfaces) == 2

    mask = scene.roi_mask()
    assert mask.shape == (480, 640)
    person_mask = np.zeros_like(mask)
    cv2.fillPoly(person_mask, [np.asarray(person[0], np.int32)], 1)
    assert mask[person_mask > 0].sum() == 0
    np.testing.assert_array_equal(mask, rasterize(illu[:nested[0]] + illu[nested[0] + 1:], [illu[nested[0]]], (640, 480)))


def test_non_illu_label_inside_an_illusion_cuts_no_hole(tmp_path, write_scene):
    path = write_scene(tmp_path, "s", [SQUARE, INNER], (100, 100), labels=["illu", "person"])
    scene = load_scene(path)
    assert len(scene.surfaces) == 1
    assert scene.exclusions == []
    np.testing.assert_array_equal(scene.roi_mask(), rasterize([SQUARE], [], (100, 100)))


# --- nesting and surfaces --------------------------------------------------------------------


def test_nested_polygon_becomes_a_hole(tmp_path, write_scene):
    scene = load_scene(write_scene(tmp_path, "s", [SQUARE, INNER], (100, 100)))
    assert len(scene.surfaces) == 1
    assert same_polygons(scene.exclusions, [INNER])

    mask = scene.roi_mask()
    own = np.zeros((100, 100), np.uint8)
    cv2.fillPoly(own, [np.array(SQUARE, np.int32)], 1)
    cv2.fillPoly(own, [np.array(INNER, np.int32)], 0)
    np.testing.assert_array_equal(mask, own)
    assert mask.sum() == own.sum() == 81 * 81 - 31 * 31  # OpenCV fills boundary pixels too
    # and the shapely area agrees up to the boundary pixels
    area = Polygon(SQUARE).difference(Polygon(INNER)).area
    assert abs(mask.sum() - area) <= 2 * (4 * 80 + 4 * 30)
    assert scene.roi_geometry().area == pytest.approx(area)


@pytest.mark.parametrize(
    ("left", "nested"),
    [(30.0, True), (10.0, True), (8.5, True), (5.0, False)],  # 8.5: 1.5 px out, inside the 2-px buffer
    ids=["inside", "touching", "1.5px-out", "5px-out"],
)
def test_two_pixel_buffer_rule(tmp_path, write_scene, left, nested):
    inner = [(left, 30), (60, 30), (60, 60), (left, 60)]
    scene = load_scene(write_scene(tmp_path, "s", [SQUARE, inner], (100, 100)))
    if nested:
        assert len(scene.surfaces) == 1
        assert same_polygons(scene.exclusions, [inner])
        np.testing.assert_array_equal(scene.roi_mask(), rasterize([SQUARE], [inner], (100, 100)))
    else:
        assert len(scene.surfaces) == 2
        assert scene.exclusions == []
        np.testing.assert_array_equal(scene.roi_mask(), rasterize([SQUARE, inner], [], (100, 100)))


def test_second_illusion_is_a_separate_surface_with_its_own_hole(tmp_path, write_scene):
    left = [(5, 5), (45, 5), (45, 55), (5, 55)]
    right = [(60, 10), (110, 10), (110, 50), (60, 50)]
    hole = [(70, 20), (90, 20), (90, 40), (70, 40)]
    scene = load_scene(write_scene(tmp_path, "s", [left, right, hole], (120, 60)))
    assert len(scene.surfaces) == 2
    by_first_x = {float(s.polygon[0][0]): s for s in scene.surfaces}
    assert same_polygons(by_first_x[5.0].exclusions, [])
    assert same_polygons(by_first_x[60.0].exclusions, [hole])
    np.testing.assert_array_equal(scene.roi_mask(), rasterize([left, right], [hole], (120, 60)))
    assert scene.roi_geometry().area == pytest.approx(40 * 50 + 50 * 40 - 20 * 20)


@pytest.mark.parametrize("second", [SQUARE, [(10.5, 10), (90, 10.5), (90, 90), (10, 90)]], ids=["duplicate", "near_duplicate"])
def test_duplicate_polygons_do_not_cancel_each_other(tmp_path, write_scene, second):
    # the copies merge into one surface (even-odd filling would have cut the square out)
    scene = load_scene(write_scene(tmp_path, "s", [SQUARE, second], (100, 100)))
    assert len(scene.surfaces) == 1
    assert scene.roi_mask().sum() >= rasterize([SQUARE], [], (100, 100)).sum() * 0.95
    assert scene.roi_geometry().area == pytest.approx(80 * 80, rel=0.01)


# --- not a scene -----------------------------------------------------------------------------


def test_file_without_illu_is_not_a_scene_and_is_skipped_silently(tmp_path, write_scene):
    write_scene(tmp_path, "a_scene", [SQUARE], (100, 100))
    other = write_scene(tmp_path, "b_other", [SQUARE], (100, 100), labels=["person"])
    empty = tmp_path / "c_empty.json"
    empty.write_text(json.dumps({"shapes": [], "imagePath": "a_scene.png"}))

    with pytest.raises(NotAScene) as info:
        load_scene(other)
    assert isinstance(info.value, AnnotationError)
    assert str(other) in str(info.value)

    errors = []
    scenes = load_scenes(tmp_path, on_error=errors.append)
    assert [s.key for s in scenes] == ["a_scene"]
    assert errors == []
    assert [s.key for s in load_scenes(tmp_path)] == ["a_scene"]  # on_error=None must not raise either


def test_load_scenes_reports_bad_files(tmp_path, write_scene):
    write_scene(tmp_path, "a", [SQUARE], (100, 100))
    (tmp_path / "b.json").write_text("{not json")
    errors = []
    assert [s.key for s in load_scenes(tmp_path, on_error=errors.append)] == ["a"]
    assert len(errors) == 1
    assert str(tmp_path / "b.json") in str(errors[0])
    with pytest.raises(AnnotationError, match=re.escape(str(tmp_path / "b.json"))):
        load_scenes(tmp_path)


# --- bad inputs ------------------------------------------------------------------------------


def _malformed_json(folder, write_scene):
    path = write_scene(folder, "s", [SQUARE], (100, 100))
    path.write_text('{"shapes": [{"label": "illu", ')
    return path, path, r"(?i)malformed json"


def _missing_image(folder, write_scene):
    path = write_scene(folder, "s", [SQUARE], (100, 100), image=False)
    return path, path, r"(?i)no image"


def _unreadable_image(folder, write_scene):
    path = write_scene(folder, "s", [SQUARE], (100, 100), image=False)
    (folder / "s.png").write_bytes(b"this is not a png \x00\x01\x02" * 20)
    return path, folder / "s.png", r"(?i)unreadable image"


def _two_points(folder, write_scene):
    path = write_scene(folder, "s", [[(1, 1), (50, 50)]], (100, 100))
    return path, path, r"2 points.*>= ?3"


def _bow_tie(folder, write_scene):
    path = write_scene(folder, "s", [[(10, 10), (50, 50), (50, 10), (10, 50)]], (100, 100))
    return path, path, r"(?i)self-intersection|not a simple polygon"


def _outside(folder, write_scene):
    path = write_scene(folder, "s", [[(200, 200), (260, 200), (260, 260), (200, 260)]], (100, 100))
    return path, path, r"(?i)outside"


def _non_numeric(folder, write_scene):
    path = write_scene(folder, "s", [SQUARE], (100, 100))
    document = json.loads(path.read_text())
    document["shapes"][0]["points"] = [["a", "b"], ["c", "d"], ["e", "f"]]
    path.write_text(json.dumps(document))
    return path, path, r"(?i)non-numeric"


BAD_INPUTS = {
    "malformed_json": _malformed_json,
    "missing_image": _missing_image,
    "unreadable_image": _unreadable_image,
    "two_points": _two_points,
    "bow_tie": _bow_tie,
    "entirely_outside": _outside,
    "non_numeric_points": _non_numeric,
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_raises_annotation_error_naming_file_and_problem(tmp_path, write_scene, case):
    annotation, named_file, problem = BAD_INPUTS[case](tmp_path, write_scene)
    with pytest.raises(AnnotationError) as info:
        load_scene(annotation)
    message = str(info.value)
    assert not isinstance(info.value, NotAScene)
    assert str(named_file) in message, message
    assert re.search(problem, message), message
    assert "\n" not in message


def test_polygon_crossing_the_border_is_accepted(tmp_path, write_scene):
    crossing = [(-20, 10), (50, 10), (50, 40), (-20, 40)]
    corner = [(40, 30), (80, 30), (80, 70), (40, 70)]  # past the right and bottom edges
    scene = load_scene(write_scene(tmp_path, "s", [crossing, corner], (64, 48)))
    assert len(scene.surfaces) == 2
    np.testing.assert_array_equal(scene.roi_mask(), rasterize([crossing, corner], [], (64, 48)))
    # clipped to the image: [0, 50] x [10, 40] union [40, 64] x [30, 48]
    assert scene.roi_geometry().area == pytest.approx(50 * 30 + 24 * 18 - 10 * 10)


# --- image modes -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("image_mode", "stored_shape", "stored_dtype"),
    [("rgb", (30, 40, 3), np.uint8), ("gray", (30, 40), np.uint8),
     ("rgba", (30, 40, 4), np.uint8), ("16bit", (30, 40, 3), np.uint16)],
)
def test_image_modes_load(tmp_path, write_scene, scene_pixels, image_mode, stored_shape, stored_dtype):
    path = write_scene(tmp_path, "s", [[(5, 5), (30, 5), (30, 25)]], (40, 30), image_mode=image_mode)
    on_disk = cv2.imread(str(tmp_path / "s.png"), cv2.IMREAD_UNCHANGED)
    assert on_disk.shape == stored_shape
    assert on_disk.dtype == stored_dtype

    scene = load_scene(path)
    assert (scene.width, scene.height) == (40, 30)
    assert scene.roi_mask().shape == (30, 40)
    rgb = load_image(scene.image_path)
    assert rgb.shape == (30, 40, 3)
    assert rgb.dtype == np.float32
    assert rgb.min() >= 0.0
    assert rgb.max() <= 1.0
    np.testing.assert_allclose(rgb, scene_pixels((40, 30), image_mode)[1], atol=1e-6)


# --- ROI mask in a crop frame ----------------------------------------------------------------


def test_roi_mask_in_a_crop_frame_at_another_resolution(tmp_path, write_scene):
    outer = [(12.7, 5.2), (96.4, 11.9), (104.8, 70.3), (55.5, 84.6), (20.1, 62.2), (30.9, 40.0)]
    hole = [(50.3, 30.8), (70.9, 33.1), (66.2, 52.7), (48.4, 49.9)]
    second = [(2.5, 70.5), (25.7, 72.2), (22.1, 88.9), (0.5, 86.3)]  # partly left of the crop
    scene = load_scene(write_scene(tmp_path, "s", [outer, hole, second], (120, 90)))
    assert same_polygons(scene.exclusions, [hole])
    assert len(scene.surfaces) == 2

    crop_box = [17, 9, 101, 77]
    for out_size in [(41, 55), (68, 84), (100, 130)]:
        mask = scene.roi_mask(crop_box, out_size)
        assert mask.shape == out_size
        np.testing.assert_array_equal(mask, rasterize([outer, second], [hole], (120, 90), crop_box, out_size))
    np.testing.assert_array_equal(scene.roi_mask(crop_box), rasterize([outer, second], [hole], (120, 90), crop_box))

    # loosely independent of the rasterization rule: the pixel share matches the shapely share
    geometry = scene.roi_geometry().intersection(Polygon([(17, 9), (101, 9), (101, 77), (17, 77)]))
    mask = scene.roi_mask(crop_box, (68, 84))
    assert abs(mask.mean() - geometry.area / (84 * 68)) < 0.08


def test_roi_mask_of_every_fixture_instance(mirage_small):
    for record in read_manifest(mirage_small / "instances.jsonl"):
        annotation = json.loads(record["annotation_path"].read_text())
        shapes = [s["points"] for s in annotation["shapes"] if s["label"] == "illu"]
        scene = load_scene(record["annotation_path"])
        holes = [p for p in shapes if any(np.allclose(p, h) for h in scene.exclusions if len(h) == len(p))]
        fills = [p for p in shapes if p not in holes]
        shape = np.load(mirage_small / "predictions" / "crop" / f"{record['id']}.npy", mmap_mode="r").shape
        expected = rasterize(fills, holes, (scene.width, scene.height), record["crop_box"], shape)
        np.testing.assert_array_equal(scene.roi_mask(record["crop_box"], shape), expected, err_msg=record["id"])
        assert expected.sum() >= 16
