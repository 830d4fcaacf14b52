"""Crop boxes, per-scene determinism, make_instances over messy folders, and the manifest reader."""

import json
import os
import re
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mirage_gsd.scenes.annotations import AnnotationError, load_scene, load_scenes
from mirage_gsd.scenes.instances import (
    box_coverage,
    boxes_covered,
    coverage,
    make_instances,
    read_manifest,
    sample_crop_boxes,
    scene_rng,
    write_instances,
    write_manifest,
)
from mirage_gsd.scenes.split import split_scenes

from _costs import finishes
from _paths import FIXTURE_ROOT

FIXTURE = FIXTURE_ROOT
SUPERSAMPLE = 4


def write_scene(folder: Path, key: str, size, polygons, extra_shapes=(), image: bool = True):
    """A LabelMe scene: a blank PNG of ``size`` (w, h) (unless ``image`` is false) and ``illu`` polygons."""
    folder.mkdir(parents=True, exist_ok=True)
    width, height = size
    if image:
        cv2.imwrite(str(folder / f"{key}.png"), np.zeros((height, width, 3), np.uint8))
    shapes = [{"label": "illu", "points": [list(map(float, p)) for p in poly], "shape_type": "polygon"} for poly in polygons]
    shapes += list(extra_shapes)
    doc = {"version": "5.0.1", "imagePath": f"{key}.png", "imageWidth": width, "imageHeight": height, "shapes": shapes}
    (folder / f"{key}.json").write_text(json.dumps(doc))
    return folder / f"{key}.json"


AWKWARD = {
    "thin_diagonal": ((256, 256), [[(0, 0), (14, 0), (256, 242), (256, 256), (242, 256), (0, 14)]]),
    "corner_blob": ((320, 240), [[(300, 220), (320, 214), (320, 240), (296, 240)]]),
    "concave_c": ((300, 300), [[(40, 40), (260, 40), (260, 70), (70, 70), (70, 230), (260, 230), (260, 260), (40, 260)]]),
    "crosses_border": ((200, 150), [[(-50, 100), (120, 80), (150, 200), (-30, 220)]]),
    "hole_in_middle": ((256, 192), [[(20, 20), (236, 20), (236, 172), (20, 172)], [(80, 60), (176, 60), (176, 132), (80, 132)]]),
}


def raster_coverage(polygons, holes, size, crop_box):
    """ROI share of a crop from a supersampled OpenCV mask: independent of shapely."""
    width, height = size
    mask = np.zeros((height * SUPERSAMPLE, width * SUPERSAMPLE), np.uint8)
    scaled = lambda ps: [np.round(np.asarray(p, np.float64) * SUPERSAMPLE).astype(np.int32) for p in ps]
    cv2.fillPoly(mask, scaled(polygons), 1)
    if holes:
        cv2.fillPoly(mask, scaled(holes), 0)
    x1, y1, x2, y2 = (v * SUPERSAMPLE for v in crop_box)
    return float(mask[y1:y2, x1:x2].mean())


def check_boxes(boxes, scene, n=4, min_side=32):
    assert len(boxes) == n
    for box in boxes:
        assert all(isinstance(v, int) for v in box), box
        x1, y1, x2, y2 = box
        assert 0 <= x1 < x2 <= scene.width, box
        assert 0 <= y1 < y2 <= scene.height, box
        assert x2 - x1 >= min(min_side, scene.width), box
        assert y2 - y1 >= min(min_side, scene.height), box
        assert coverage(scene, box) >= 0.4, (box, coverage(scene, box))


def test_fixture_scenes_get_covered_crops(tmp_path):
    shutil.copytree(FIXTURE / "images", tmp_path / "images")
    scenes = load_scenes(tmp_path / "images")
    assert len(scenes) == 6
    for scene in scenes:
        boxes = sample_crop_boxes(scene, n=4, rng=scene_rng(1337, scene.key))
        check_boxes(boxes, scene)
        assert len({tuple(b) for b in boxes}) == 4  # four different crops
        for box in boxes:  # the scorer's own raster mask agrees the crop is ROI-rich
            assert scene.roi_mask(box).mean() >= 0.38


@pytest.mark.parametrize("tries", [1024, 0], ids=["sampled", "grow_fallback"])
@pytest.mark.parametrize("name", sorted(AWKWARD))
def test_awkward_rois(tmp_path, name, tries):
    size, polygons = AWKWARD[name]
    scene = load_scene(write_scene(tmp_path, name, size, polygons))
    boxes = sample_crop_boxes(scene, n=4, rng=scene_rng(3, name), tries=tries)
    check_boxes(boxes, scene)
    assert len({tuple(b) for b in boxes}) == 4
    holes = polygons[1:] if name == "hole_in_middle" else []
    for box in boxes:
        independent = raster_coverage(polygons[:1], holes, size, box)
        assert independent >= 0.38, (box, independent)
        assert coverage(scene, box) == pytest.approx(independent, abs=0.02)


def test_coverage_excludes_the_hole(tmp_path):
    size, polygons = AWKWARD["hole_in_middle"]
    scene = load_scene(write_scene(tmp_path, "hole", size, polygons))
    outer = [20, 20, 236, 172]
    assert coverage(scene, outer) == pytest.approx(1 - (96 * 72) / (216 * 152))
    assert coverage(scene, [80, 60, 176, 132]) == pytest.approx(0.0)
    assert coverage(scene, [0, 0, 256, 192]) == pytest.approx((216 * 152 - 96 * 72) / (256 * 192))
    # half the crop on the hole, half on the ROI
    assert coverage(scene, [60, 70, 100, 110]) == pytest.approx(0.5)
    for box in ([60, 40, 200, 150], [0, 0, 128, 96], [100, 50, 250, 190]):
        assert coverage(scene, box) == pytest.approx(raster_coverage(polygons[:1], polygons[1:], size, box), abs=0.01)


@pytest.mark.parametrize("name", ["hole_in_middle", "concave_c"])
def test_the_bounds_prefilter_decides_as_the_exact_coverage(tmp_path, name):
    """boxes_covered refuses boxes from the parts' bounds before intersecting: its answer must be the
    exact coverage's, ties included (a box equal to a rectangle's bounds is covered exactly 1.0)."""
    size, polygons = AWKWARD[name]
    roi = load_scene(write_scene(tmp_path, name, size, polygons)).roi_geometry()
    rng = np.random.default_rng(7)
    corners = rng.uniform(0, [size[0], size[1], size[0], size[1]], (2000, 4))
    boxes = np.column_stack([np.minimum(corners[:, 0], corners[:, 2]), np.minimum(corners[:, 1], corners[:, 3]),
                             np.maximum(corners[:, 0], corners[:, 2]) + 1, np.maximum(corners[:, 1], corners[:, 3]) + 1])
    boxes = np.vstack([boxes, [roi.bounds]])
    for threshold in (0.05, 0.4, 0.9, 1.0):
        exact = box_coverage(roi, boxes) >= threshold
        assert exact.any()
        assert not exact.all()
        np.testing.assert_array_equal(boxes_covered(roi, boxes, threshold), exact)


def test_determinism_per_scene(tmp_path):
    size, polygons = AWKWARD["concave_c"]
    scene = load_scene(write_scene(tmp_path, "c", size, polygons))
    first = sample_crop_boxes(scene, rng=scene_rng(1337, "c"))
    assert sample_crop_boxes(scene, rng=scene_rng(1337, "c")) == first
    assert sample_crop_boxes(scene, rng=scene_rng(1338, "c")) != first
    assert sample_crop_boxes(scene, rng=scene_rng(1337, "c", epoch=1)) != first
    assert sample_crop_boxes(scene, rng=scene_rng(1337, "other_key")) != first


def boxes_by_scene(records):
    grouped = {}
    for record in records:
        grouped.setdefault(record["scene"], []).append(record["crop_box"])
    return grouped


def test_scene_boxes_do_not_depend_on_other_scenes(tmp_path):
    few, many = tmp_path / "few", tmp_path / "many"
    for folder in (few, many):
        write_scene(folder, "m_scene", *AWKWARD["concave_c"])
    for key in ("a_scene", "z_scene", "b_scene"):  # sort before and after it
        write_scene(many, key, *AWKWARD["crosses_border"])
    alone = boxes_by_scene(make_instances(few, test_share=0.0))
    crowded = boxes_by_scene(make_instances(many, test_share=0.0))
    assert crowded["m_scene"] == alone["m_scene"]


def test_tiny_roi_raises_a_clear_error(tmp_path):
    path = write_scene(tmp_path, "tiny", (256, 256), [[(100, 100), (110, 100), (105, 110)]])
    with pytest.raises(AnnotationError, match=r"no crop box with ROI coverage >= 40%") as caught:
        sample_crop_boxes(load_scene(path), rng=scene_rng(0, "tiny"))
    assert str(caught.value).startswith(str(path))
    # a strip 12 px tall: enough area, but no 32 px crop can be 40% ROI
    path = write_scene(tmp_path, "strip", (256, 256), [[(0, 100), (256, 100), (256, 112), (0, 112)]])
    with pytest.raises(AnnotationError, match=r"strip\.json: no crop box with ROI coverage >= 40%"):
        sample_crop_boxes(load_scene(path), rng=scene_rng(0, "strip"))


def messy_folder(root: Path):
    write_scene(root, "s1", *AWKWARD["concave_c"])
    write_scene(root, "s2", *AWKWARD["hole_in_middle"])
    write_scene(root, "s3", *AWKWARD["crosses_border"])
    (root / "broken.json").write_text('{"shapes": [ {"label": "illu", ')
    cv2.imwrite(str(root / "broken.png"), np.zeros((32, 32, 3), np.uint8))
    person = {"label": "person", "points": [[1, 1], [20, 1], [20, 20]], "shape_type": "polygon"}
    write_scene(root, "no_illusion", (64, 64), [], extra_shapes=[person])


def test_make_instances_skips_bad_files(tmp_path):
    root = tmp_path / "scenes"
    messy_folder(root)
    errors = []
    records = make_instances(root, on_error=errors.append, manifest_dir=tmp_path, test_share=0.34)
    assert len(errors) == 1
    assert "broken.json" in str(errors[0])
    assert "malformed JSON" in str(errors[0])
    assert len(records) == 12
    assert [r["id"] for r in records] == [f"s{k}_c{i}" for k in (1, 2, 3) for i in range(4)]
    expected_split = split_scenes(["s1", "s2", "s3"], test_share=0.34)
    for record in records:
        key = record["scene"]
        assert record["image"] == f"scenes/{key}.png"
        assert record["annotation"] == f"scenes/{key}.json"
        assert record["split"] == expected_split[key]
        x1, y1, x2, y2 = record["crop_box"]
        assert x2 > x1
        assert y2 > y1
    with pytest.raises(AnnotationError, match="broken.json"):
        make_instances(root)  # no on_error: the first bad file raises


def test_make_instances_reports_uncroppable_scene_and_needs_one_valid(tmp_path):
    write_scene(tmp_path, "good", *AWKWARD["concave_c"])
    write_scene(tmp_path, "tiny", (256, 256), [[(100, 100), (110, 100), (105, 110)]])
    errors = []
    records = make_instances(tmp_path, on_error=errors.append, progress=True)
    assert {r["scene"] for r in records} == {"good"}
    assert records[0]["image"] == "good.png"
    assert len(errors) == 1
    assert "tiny.json" in str(errors[0])
    empty = tmp_path / "empty"
    write_scene(empty, "tiny", (256, 256), [[(100, 100), (110, 100), (105, 110)]])
    with pytest.raises(AnnotationError, match="no valid 3D-Mirage scene"):
        make_instances(empty, on_error=lambda err: None)


def test_a_bomb_among_good_scenes_is_named_and_the_rest_written(tmp_path, capsys):
    from _bad_files import bomb_png

    root = tmp_path / "scenes"
    messy_folder(root)
    # the annotations alone: the PNGs are the headers written next (a blank 30000x30000 PNG first cost seconds)
    write_scene(root, "bomb", (30000, 30000), [[(100, 100), (20000, 100), (20000, 20000)]], image=False)
    (root / "bomb.png").write_bytes(bomb_png(30000, 30000))  # its header claims 900 MP in ~100 bytes
    write_scene(root, "big", (13000, 13000), [[(100, 100), (9000, 100), (9000, 9000)]], image=False)
    (root / "big.png").write_bytes(bomb_png(13000, 13000))  # under PIL's own limit, over the budget
    out = tmp_path / "bench" / "instances.jsonl"
    assert write_instances(root, out, seed=1337, crops=2, min_coverage=0.4, test_share=0.34, val_share=0.0) == 0
    said = capsys.readouterr().out
    assert "3 scenes" in said, said
    assert "6 instances" in said, said
    assert "3 skipped" in said, said
    assert {r["scene"] for r in read_manifest(out, root=tmp_path)} == {"s1", "s2", "s3"}
    reasons = out.with_suffix(".skipped.txt").read_text().splitlines()
    assert any(line.startswith(f"{root / 'bomb.png'}: ") and "decompression bomb" in line for line in reasons), reasons
    assert any(line.startswith(f"{root / 'big.png'}: ") and "over the pixel budget" in line for line in reasons), reasons


def test_manifest_round_trip(tmp_path):
    root = tmp_path / "scenes"
    messy_folder(root)
    records = make_instances(root, on_error=lambda err: None, manifest_dir=tmp_path)
    path = write_manifest(records, tmp_path / "instances.jsonl")
    lines = path.read_text().splitlines()
    assert len(lines) == 12
    assert list(json.loads(lines[0])) == ["id", "scene", "image", "annotation", "crop_box", "split"]
    loaded = read_manifest(path)
    assert [{k: r[k] for k in records[0]} for r in loaded] == records
    assert loaded[0]["image_path"] == (root / "s1.png").resolve()
    assert loaded[0]["image_path"].is_file()
    assert loaded[0]["annotation_path"] == (root / "s1.json").resolve()
    write_manifest(loaded, tmp_path / "again.jsonl")  # resolved Paths are not written back
    assert (tmp_path / "again.jsonl").read_text() == path.read_text()


def test_fixture_manifest_reads(tmp_path):
    shutil.copytree(FIXTURE, tmp_path / "bench", ignore=shutil.ignore_patterns("predictions"))
    loaded = read_manifest(tmp_path / "bench" / "instances.jsonl")
    assert len(loaded) == 24
    assert all(r["image_path"].is_file() and r["annotation_path"].is_file() for r in loaded)


GOOD = {"id": "a_c0", "scene": "a", "image": "a.png", "annotation": "a.json", "crop_box": [0, 0, 10, 10], "split": "test"}


@pytest.mark.parametrize(
    ("bad_line", "problem"),
    [
        ('{"id": "a_c1", ', "malformed JSON"),
        (json.dumps({k: v for k, v in GOOD.items() if k != "crop_box"} | {"id": "a_c1"}), "missing key.*crop_box"),
        (json.dumps(GOOD | {"id": "a_c1", "crop_box": [0, 0, 10]}), "crop_box must be 4"),
        (json.dumps(GOOD | {"id": "a_c1", "crop_box": [0, 0, "10", 10]}), "crop_box must be 4"),
        (json.dumps(GOOD | {"id": "a_c1", "crop_box": [10, 0, 10, 10]}), "x1 < x2"),
        (json.dumps(GOOD | {"id": "a_c1", "crop_box": [0, 5, 10, 2]}), "y1 < y2"),
        (json.dumps(GOOD), "duplicate id"),
        ("[1, 2]", "JSON object"),
    ],
)
def test_read_manifest_errors_name_the_line(tmp_path, bad_line, problem):
    path = tmp_path / "instances.jsonl"
    path.write_text(json.dumps(GOOD) + "\n\n" + bad_line + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:3: ") + ".*" + problem):
        read_manifest(path)


def test_instances_main(tmp_path, capsys):
    root = tmp_path / "scenes"
    messy_folder(root)
    out = tmp_path / "bench" / "instances.jsonl"
    assert write_instances(root, out, seed=1337, crops=2, min_coverage=0.4, test_share=0.34, val_share=0.0) == 0
    said = capsys.readouterr().out
    assert "3 scenes" in said
    assert "6 instances" in said
    assert "1 skipped" in said
    assert len(said.strip().splitlines()) == 1  # one summary line; the reasons go to a file it names
    reasons = out.with_suffix(".skipped.txt")
    assert str(reasons) in said.replace("\n", "")
    assert "broken.json" in reasons.read_text()
    loaded = read_manifest(out, root=root)
    assert len(loaded) == 6
    assert loaded[0]["image"] == "../scenes/s1.png"
    assert loaded[0]["image_path"].is_file()
    nothing = tmp_path / "nothing"
    write_scene(nothing, "no_illusion", (64, 64), [], extra_shapes=[{"label": "car", "points": [[1, 1], [9, 1], [9, 9]]}])
    assert write_instances(nothing, None, seed=1, crops=4, min_coverage=0.4, test_share=0.1, val_share=0.0) == 1
    assert not (nothing / "instances.jsonl").exists()


def test_instances_says_in_one_line_what_it_left_out(mirage_small, capsys, request):
    """A small folder (val share rounds to 0), a file labelled only 'Illu', a shape labelled 'person'
    and scenes in a subfolder are not errors; one summary line names each with why."""
    from mirage_gsd.cli import main

    labelled = request.getfixturevalue("write_scene")  # the shared writer with labels (this module's has none)

    images = mirage_small / "images"
    square = [(10, 10), (40, 10), (40, 40), (10, 40)]
    labelled(images, "9001", [square], (64, 48), labels=["Illu"])
    labelled(images, "9002", [square, [(45, 5), (60, 5), (60, 20)]], (64, 48), labels=["illu", "person"])
    labelled(images / "more", "9003", [square], (64, 48))
    with pytest.raises(SystemExit) as stop:
        main(["instances", "--root", str(images), "--out", str(mirage_small / "m.jsonl"), "--val-share", "0.05"])
    assert stop.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    left = [line.split("; left out: ")[1] for line in lines if "; left out: " in line]
    assert len(left) == 1, lines
    assert len(lines) == 1, lines  # the one summary line
    for text in ("val split is empty (--val-share 0.05 of 7 scenes rounds to 0)", "1 file(s) without an 'illu' polygon",
                 "9001.json", "8 shape(s) with a label other than 'illu'", "'Illu' x1", "'person' x7",  # 6 in the fixture
                 "1 .json file(s) in subfolders, not read (more/ (1))"):
        assert text in left[0], (text, left[0])


# --- hostile files: named skips in bounded time; a manifest's paths stay under its data root ----------


def _hostile_folder(root: Path) -> dict[str, str]:
    """Good scenes s1-s3 beside files the guarded reader refuses; returns {file name: its reason's words}."""
    messy_folder(root)
    (root / "broken.json").unlink()
    os.mkfifo(root / "zz.json")  # opened blocking, a reader waits for a writer for ever
    (root / "yy.json").symlink_to("/dev/zero")  # read whole, it never ends
    (root / "deep.json").write_text('{"shapes": ' + "[" * 100_000 + "]" * 100_000 + "}")  # RecursionError in json
    write_scene(root, "points", (64, 64), [[(1 + i % 60, 1 + (i * 7) % 60) for i in range(100_001)]])
    return {"zz.json": "FIFO", "yy.json": "a device", "deep.json": "100,001 levels deep",
            "points.json": "100,001 points, over the cap of 100,000 points per polygon"}


def test_refused_files_among_good_scenes_are_named_skips_and_the_rest_written(tmp_path, capsys):
    root = tmp_path / "scenes"
    refused = _hostile_folder(root)
    code = finishes(lambda: write_instances(root, None, seed=1337, crops=2, min_coverage=0.4, test_share=0.34), 60)
    assert code == 0, code
    said = capsys.readouterr().out
    assert "3 scenes -> 6 instances" in said, said
    assert f"{len(refused)} skipped" in said, said
    assert {r["scene"] for r in read_manifest(root / "instances.jsonl")} == {"s1", "s2", "s3"}
    reasons = (root / "instances.skipped.txt").read_text().splitlines()
    assert len(reasons) == len(refused), reasons
    for name, words in refused.items():
        assert any(line.startswith(f"{root / name}: ") and words in line for line in reasons), (name, reasons)


def test_thousands_of_tiny_triangles_take_seconds_not_minutes(tmp_path):
    """Exclusion tests and crop coverage went pair by pair over every polygon (instances: 193 s on
    4,000 triangles). Here two scenes of 4,000 disjoint 20-px triangles: on a 21-px grid (45% of
    the area) crops are found and checked against a raster; spread over the image (16%) no box
    can reach 40%, every batch of the search is measured, and the scene is a named skip."""
    root, pitch, leg = tmp_path / "scenes", 21, 20
    cells = [(c * pitch, r * pitch) for r in range(63) for c in range(64)][:4000]
    dense = [[(x, y), (x + leg, y), (x, y + leg)] for x, y in cells]
    write_scene(root, "dense", (64 * pitch, 63 * pitch), dense)
    sparse = [[(x * 50 / pitch, y * 50 / pitch), (x * 50 / pitch + leg, y * 50 / pitch), (x * 50 / pitch, y * 50 / pitch + leg)]
              for x, y in cells]
    write_scene(root, "sparse", (64 * 50, 63 * 50), sparse)
    skipped = []
    start = time.process_time()
    records = make_instances(root, crops=4, test_share=0.0, progress=False, on_error=skipped.append)
    spent = time.process_time() - start
    scene = load_scene(root / "dense.json")
    assert len(scene.surfaces) == 4000
    assert not scene.exclusions
    assert {r["scene"] for r in records} == {"dense"}, records
    assert len({tuple(r["crop_box"]) for r in records}) == 4, records
    for record in records:
        assert raster_coverage(dense, [], (scene.width, scene.height), record["crop_box"]) >= 0.4 - 0.01, record
    assert [str(err) for err in skipped] == [f"{root / 'sparse.json'}: no crop box with ROI coverage >= 40% found "
                                             "(ROI area 800000 px^2, crops at least 32x32 px): the ROI is too small "
                                             "or too thin"]
    assert spent < 40, f"{spent:.1f} s of CPU"  # about 4 s; over two minutes without the tree


def test_box_coverage_of_many_parts_matches_interval_arithmetic(tmp_path):
    """The tree path (more than 64 parts) on a grid of squares, whose area in a box is the product
    of two interval overlaps, and the bounds that settle boxes against the exact coverage."""
    from mirage_gsd.scenes.instances import TREE_MIN_PARTS, box_coverage, boxes_covered

    corners = [(x, y) for x in range(0, 200, 12) for y in range(0, 160, 12)]
    squares = [[(x, y), (x + 9, y), (x + 9, y + 9), (x, y + 9)] for x, y in corners]
    assert len(squares) > TREE_MIN_PARTS
    write_scene(tmp_path, "grid", (200, 160), squares)
    scene = load_scene(tmp_path / "grid.json")
    rng = np.random.default_rng(0)
    x1, y1 = rng.integers(0, 150, 64), rng.integers(0, 110, 64)
    boxes = np.stack([x1, y1, x1 + rng.integers(5, 50, 64), y1 + rng.integers(5, 50, 64)], 1)
    values = box_coverage(scene.roi_geometry(), boxes)

    def overlap(low, high, start):
        return np.clip(np.minimum(high, start + 9) - np.maximum(low, start), 0, None)

    exact = [sum(overlap(a, c, x) * overlap(b, d, y) for x, y in corners) / ((c - a) * (d - b)) for a, b, c, d in boxes]
    np.testing.assert_allclose(values, exact, rtol=1e-9, atol=1e-12)
    for threshold in (0.4, 0.56, 0.65):
        assert min(exact) < threshold < max(exact)  # each threshold splits the boxes
        np.testing.assert_array_equal(boxes_covered(scene.roi_geometry(), boxes, threshold), values >= threshold)


def _manifest_pointing_at(folder: Path, name: str, key: str = "annotation") -> Path:
    """The fixture-like manifest of ``folder`` (scenes under ``folder/scenes``) with line 2's ``key`` set to ``name``."""
    records = make_instances(folder / "scenes", crops=1, test_share=0.0, manifest_dir=folder, on_error=lambda err: None)
    records[1][key] = name
    return write_manifest(records, folder / "instances.jsonl")


@pytest.mark.parametrize("key", ["annotation", "image"])
def test_a_manifest_path_outside_its_root_is_refused_naming_the_line(tmp_path, key):
    folder = tmp_path / "bench"
    messy_folder(folder / "scenes")
    secret = tmp_path / "shadow"
    secret.write_text("root:$6$salt$hash:19000:0:99999:7:::\n")
    os.mkfifo(tmp_path / "fifo.json")
    (folder / "scenes" / "link.json").symlink_to(secret)
    for name in ("/dev/zero", "../../../../../../../../dev/zero", str(secret), "../shadow", "scenes/link.json",
                 str(tmp_path / "fifo.json")):
        manifest = _manifest_pointing_at(folder, name, key)
        finishes_now = time.perf_counter()
        with pytest.raises(ValueError) as info:
            read_manifest(manifest)
        assert time.perf_counter() - finishes_now < 5
        message = str(info.value)
        assert message.startswith(f"{manifest}:2: {key}: {name!r} resolves to ")
        assert "outside the data root" in message
        assert "root:$6$" not in message
        assert "--root" in message
    # the same manifest read with a data root that holds the file: the path is taken as it resolves
    manifest = _manifest_pointing_at(folder, "../shadow", key)
    assert read_manifest(manifest, root=tmp_path)[1][f"{key}_path"] == secret.resolve()
