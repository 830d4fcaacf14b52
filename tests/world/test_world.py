"""Mirage World: determinism, file formats, planar paint vs real relief, twins, nesting, crop views."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from mirage_gsd import world

SIZE = (96, 128)
SEED = 11


@pytest.fixture(scope="module")
def small_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world_a")
    world.generate_world(out, scenes=3, seed=SEED, size=SIZE, negatives=2, progress=False)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _roi_mask(shapes: list[dict], shape: tuple[int, int]) -> np.ndarray:
    """3D-Mirage rule: fill every polygon, clear those covered by another's 2-px buffer."""
    polygons = [np.asarray(s["points"], dtype=np.float64) for s in shapes]
    outer, inner = [], []
    for i, p in enumerate(polygons):
        covered = any(Polygon(q).buffer(2).covers(Polygon(p)) for j, q in enumerate(polygons) if j != i)
        (inner if covered else outer).append(p)
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, [p.astype(np.int32) for p in outer], 1)
    cv2.fillPoly(mask, [p.astype(np.int32) for p in inner], 0) if inner else None
    return mask.astype(bool)


def _plane_residual(depth: np.ndarray, mask: np.ndarray) -> float:
    """Max |1/depth - (a u + b v + c)| over ``mask``, relative to the mean inverse depth there."""
    rows, cols = np.nonzero(mask)
    inverse = 1.0 / depth[rows, cols].astype(np.float64)
    design = np.stack([cols, rows, np.ones_like(cols)], 1).astype(np.float64)
    coef, *_ = np.linalg.lstsq(design, inverse, rcond=None)
    return float(np.abs(design @ coef - inverse).max() / inverse.mean())


def test_same_seed_same_bytes_in_any_process_count(small_world, tmp_path):
    again = tmp_path / "world_b"
    world.generate_world(again, scenes=3, seed=SEED, size=SIZE, negatives=2, workers=2, progress=False)
    first, second = _files(small_world), _files(again)
    assert first.keys() == second.keys()
    assert any(name.endswith(".npy") for name in first)
    assert any(name.endswith(".png") for name in first)
    for name in first:
        assert first[name] == second[name], f"{name} differs between two runs with seed {SEED}"


#: sha256 of the world below, written by mirage_gsd/data/world.py before it became the package
#: mirage_gsd/world/ (commit 5703d47): the split must not change a byte
WORLD_SHA256 = "cb898082ec25d2c8dc84b2a519a4a01e3591761dd209770ed7def9b6434d9c48"


def test_package_split_writes_the_bytes_of_the_single_module(small_world):
    digest = hashlib.sha256()
    for name, payload in _files(small_world).items():
        digest.update(name.encode() + b"\0" + payload)
    assert digest.hexdigest() == WORLD_SHA256


def test_different_seed_differs():
    a = world.make_scene(SEED, 0, SIZE)
    b = world.make_scene(SEED + 1, 0, SIZE)
    assert a.painting.tobytes() != b.painting.tobytes()
    assert a.depth.tobytes() != b.depth.tobytes()


def test_layout_and_world_json(small_world):
    summary = json.loads((small_world / "world.json").read_text())
    assert summary["seed"] == SEED
    assert summary["size"] == list(SIZE)
    assert summary["counts"]["scenes"] == 3
    assert summary["counts"]["negatives"] == 2
    for folder, suffix in [("scenes", ".png"), ("scenes", ".json"), ("twins", ".png"), ("flat", ".png"),
                           ("depth/scenes", ".npy"), ("depth/twins", ".npy"), ("masks/paint", ".png")]:
        assert sorted(p.name for p in (small_world / folder).glob(f"*{suffix}")) == \
            [f"{i:05d}{suffix}" for i in range(3)], folder
    # image folders hold images only: a recursive image search or a LabelMe loader sees nothing else
    assert sorted(p.name for p in (small_world / "negatives").iterdir()) == ["00000.png", "00001.png"]
    assert {p.suffix for p in (small_world / "scenes").iterdir()} == {".png", ".json"}


def test_labelme_is_valid(small_world):
    for annotation in sorted((small_world / "scenes").glob("*.json")):
        doc = json.loads(annotation.read_text())
        image = cv2.imread(str(annotation.parent / doc["imagePath"]))
        assert image is not None, f"{annotation}: imagePath does not open"
        assert (doc["imageHeight"], doc["imageWidth"]) == image.shape[:2] == SIZE
        assert doc["shapes"], f"{annotation}: no illusion polygon"
        for shape in doc["shapes"]:
            points = np.asarray(shape["points"], dtype=np.float64)
            assert shape["label"] == "illu"
            assert shape["shape_type"] == "polygon"
            assert points.ndim == 2
            assert points.shape[1] == 2
            assert len(points) >= 3
            assert points[:, 0].min() >= 0
            assert points[:, 0].max() <= SIZE[1] - 1
            assert points[:, 1].min() >= 0
            assert points[:, 1].max() <= SIZE[0] - 1
            assert Polygon(points).buffer(0).area >= 10


def test_painted_roi_is_planar_and_twin_is_not(small_world):
    for annotation in sorted((small_world / "scenes").glob("*.json")):
        key = annotation.stem
        doc = json.loads(annotation.read_text())
        roi = cv2.erode(_roi_mask(doc["shapes"], SIZE).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        depth = np.load(small_world / "depth/scenes" / f"{key}.npy")
        twin_depth = np.load(small_world / "depth/twins" / f"{key}.npy")
        assert depth.dtype == np.float32
        assert depth.shape == SIZE
        assert np.isfinite(depth).all()
        assert depth.min() > 0
        meta = json.loads((small_world / "meta/scenes" / f"{key}.json").read_text())
        paint = cv2.imread(str(small_world / "masks/paint" / f"{key}.png"), cv2.IMREAD_UNCHANGED)
        for j in range(1, len(meta["illusions"]) + 1):
            region = roi & (paint == j)
            assert region.sum() >= 20
            painted, real = _plane_residual(depth, region), _plane_residual(twin_depth, region)
            assert painted < 1e-4, f"{key}: painted ROI {j} is not a plane"
            # a shallow dent 7 m away bends disparity by < 1%, float32 noise is ~1e-6
            assert real > 2e-3, f"{key}: twin ROI {j} is flat"
            assert real > 100 * painted, f"{key}: twin ROI {j} is flat"


def _ground_depth(camera: dict, shape) -> np.ndarray:
    """Camera-z depth of the plane y = 0 from the camera parameters alone (pitch down, yaw right)."""
    pitch, yaw = camera["pitch"], camera["yaw"]
    forward = np.array([math.sin(yaw) * math.cos(pitch), -math.sin(pitch), math.cos(yaw) * math.cos(pitch)])
    right = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
    down = np.cross(right, forward)
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]]
    up_component = ((cols - camera["cx"]) / camera["fx"] * right[1] + (rows - camera["cy"]) / camera["fy"] * down[1]
                    + forward[1])
    with np.errstate(divide="ignore"):
        return camera["position"][1] / -up_component


def test_ground_painting_depth_is_the_ground_plane(small_world):
    checked = 0
    for meta_path in sorted((small_world / "meta/scenes").glob("*.json")):
        meta = json.loads(meta_path.read_text())
        depth = np.load(small_world / meta["paths"]["depth"])
        paint = cv2.imread(str(small_world / meta["paths"]["paint_mask"]), cv2.IMREAD_UNCHANGED)
        expected = _ground_depth(meta["camera"], SIZE)
        for j, illusion in enumerate(meta["illusions"], start=1):
            if illusion["support"] == "ground":
                region = paint == j
                np.testing.assert_allclose(depth[region], expected[region], rtol=1e-5)
                checked += 1
    assert checked >= 1


def test_twin_and_painting_share_camera_and_layout(small_world):
    for meta_path in sorted((small_world / "meta/scenes").glob("*.json")):
        meta = json.loads(meta_path.read_text())
        load = lambda name, meta=meta: cv2.imread(str(small_world / meta["paths"][name]), cv2.IMREAD_UNCHANGED)  # noqa: E731
        painting, twin, flat, paint = load("image"), load("twin"), load("flat"), load("paint_mask")
        twin_structure = load("twin_structure_mask")
        painted_object = np.isin(twin_structure, [ill["uid"] for ill in meta["illusions"]])
        depth = np.load(small_world / meta["paths"]["depth"])
        twin_depth = np.load(small_world / meta["paths"]["twin_depth"])
        # paint has no relief: depth changes exactly where the twin shows the real objects
        assert np.array_equal(depth[~painted_object], twin_depth[~painted_object])
        assert (depth[painted_object] != twin_depth[painted_object]).mean() > 0.9
        # the painting is the flat control plus paint; the twin differs from it by objects and shadows
        assert np.array_equal(painting[paint == 0], flat[paint == 0])
        outside = ~painted_object
        assert (twin[outside].astype(int) <= flat[outside].astype(int)).all(), "a real object can only darken"
        far = ~cv2.dilate((painted_object | (paint > 0)).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert (twin[far] == painting[far]).all(axis=-1).mean() > 0.85


def test_negatives_have_real_structure(small_world):
    for image_path in sorted((small_world / "negatives").glob("*.png")):
        key = image_path.stem
        mask = cv2.imread(str(small_world / "masks/negatives" / f"{key}.png"), cv2.IMREAD_UNCHANGED)
        depth = np.load(small_world / "depth/negatives" / f"{key}.npy")
        assert mask.shape == depth.shape == SIZE
        assert (mask > 0).sum() >= 64
        assert depth.dtype == np.float32
        assert np.isfinite(depth).all()
        assert depth.min() > 0
        # real structure breaks the plane: its disparity is not affine in pixel coordinates
        assert _plane_residual(depth, mask > 0) > 1e-2


def test_nested_exclusion_lies_inside_the_painting():
    scene = world.make_scene(SEED, 0, SIZE, nested_share=1.0)
    assert scene.nested
    shapes = scene.shapes()
    polygons = [Polygon(s["points"]) for s in shapes]
    inner = [i for i, p in enumerate(polygons)
             if any(q.buffer(2).covers(p) for j, q in enumerate(polygons) if j != i)]
    assert len(shapes) >= 2
    assert len(inner) >= 1
    nested_uid = scene.illusions[0].nested_uid
    nested_pixels = scene.structure == nested_uid
    roi = _roi_mask(shapes, SIZE)
    # the real object standing on the paint is visible, in the outline, and cleared from the ROI
    assert nested_pixels.sum() >= 6
    assert (roi & nested_pixels).sum() <= 0.2 * nested_pixels.sum()
    assert _plane_residual(scene.depth, roi & (scene.paint_mask == 1)) < 1e-4


def test_two_surface_paintings_are_disjoint():
    scene = world.make_scene(SEED, 1, SIZE, two_surface_share=1.0, nested_share=0.0)
    assert scene.two_surface
    assert len(scene.illusions) == 2
    assert scene.illusions[0].support.name != scene.illusions[1].support.name
    first, second = scene.paint_mask == 1, scene.paint_mask == 2
    assert first.sum() > 0
    assert second.sum() > 0
    for region in (first, second):
        assert _plane_residual(scene.depth, region) < 1e-4


def test_cue_free_paint_copies_the_twin_and_the_cue_changes_it():
    plain = world.PaintCue(texture_through=0.0, border_px=0.0, shadow="real")
    scene = world.make_scene(SEED, 2, SIZE, cue=plain, nested_share=0.0, two_surface_share=0.0)
    roi = scene.paint_mask > 0
    diff = np.abs(scene.painting[roi].astype(int) - scene.twin[roi].astype(int))
    assert diff.max() <= 1
    assert (diff == 0).mean() > 0.99
    cued = world.make_scene(SEED, 2, SIZE, cue=world.PaintCue(), nested_share=0.0, two_surface_share=0.0)
    roi = cued.paint_mask > 0
    assert np.abs(cued.painting[roi].astype(int) - cued.twin[roi].astype(int)).mean() > 3
    with pytest.raises(ValueError, match="shadow"):
        world.PaintCue(shadow="sideways")


def test_crop_view_matches_the_scoring_sampling():
    scene = world.make_scene(SEED, 0, SIZE, nested_share=0.0, two_surface_share=0.0)
    # a 1:1 crop reproduces the full view's pixels
    box, size = (20, 16, 20 + 79, 16 + 63), (64, 80)
    view = world.render_view(scene, box, size)
    np.testing.assert_allclose(view["depth"], scene.depth[16:80, 20:100], rtol=1e-6)
    assert np.array_equal(view["flat"], scene.flat[16:80, 20:100])
    # a 2x zoom samples linspace(x1, x2, w): every other crop pixel lands on a full-view pixel
    zoom = world.render_view(scene, (30, 20, 30 + 40, 20 + 30), (61, 81))
    np.testing.assert_allclose(zoom["depth"][::2, ::2], scene.depth[20:51, 30:71], rtol=1e-6)
    assert zoom["painting"].shape == (61, 81, 3)
    assert zoom["paint_mask"].shape == (61, 81)


def test_crop_views_cut_from_the_native_render_equal_a_native_render_of_the_crop():
    from mirage_gsd.scenes.views import ViewRenderer
    from mirage_gsd.world.views import crop_view, disparity_view

    scene = world.make_scene(SEED, 3, SIZE, nested_share=0.0, two_surface_share=0.0)
    x1, y1, h, w = 24, 18, 48, 64
    native = world.render_view(scene, (x1, y1, x1 + w - 1, y1 + h - 1), (h, w))  # the crop camera's pixels
    pixel_box = [x1, y1, x1 + w, y1 + h]  # the same pixels as an end-exclusive slice
    assert np.array_equal(crop_view(scene.twin, pixel_box, (h, w)), native["twin"])
    assert np.array_equal(crop_view(scene.flat, pixel_box, (h, w)), native["flat"])
    # the painting too, but for a few painted pixels whose outline and grain the crop camera redraws
    same = (crop_view(scene.painting, pixel_box, (h, w)) == native["painting"]).all(-1)
    painted = native["paint_mask"] > 0
    assert painted.any()
    assert same[~painted].all()
    assert same[painted].mean() > 0.9
    np.testing.assert_allclose(disparity_view(scene.depth, pixel_box, (h, w)), 1.0 / native["depth"], rtol=1e-6)
    # the data module cuts the same pixels from the image file the world writes
    item = ViewRenderer(full_size=(SIZE[0] // 2, SIZE[1] // 2), crop_size=(h, w)).render(
        scene.painting.astype(np.float32) / 255.0, pixel_box, None, item_id="x", scene_key="x")
    cut = crop_view(scene.painting, pixel_box, (h, w)).astype(np.float32)
    assert np.allclose(item["crop"].permute(1, 2, 0).numpy() * 255.0, cut, atol=1e-3)
    # a view at half the native size averages 2x2 native pixels: a plane stays exactly a plane
    half = disparity_view(scene.depth, None, (SIZE[0] // 2, SIZE[1] // 2))
    quads = (1.0 / scene.depth.astype(np.float64)).reshape(SIZE[0] // 2, 2, SIZE[1] // 2, 2).mean((1, 3))
    np.testing.assert_allclose(half, quads, rtol=1e-5)


def test_cli_writes_a_world(tmp_path):
    from mirage_gsd.cli import main

    with pytest.raises(SystemExit) as done:
        main(["world", "--out", str(tmp_path / "cli"), "--scenes", "1", "--negatives", "1",
              "--size", "96", "128", "--seed", "3", "--no-progress"])
    assert done.value.code == 0
    assert json.loads((tmp_path / "cli/world.json").read_text())["counts"]["scenes"] == 1
    assert (tmp_path / "cli/scenes/00000.json").is_file()
    assert (tmp_path / "cli/world.json").is_file()
