"""Preservation benchmark readers and metrics on tiny folders written in their published layouts."""

import json

import cv2
import numpy as np
import pytest
import torch

from mirage_gsd.benchmark.preservation import DA2K, DIW, DepthFolder, IllusionDisparity

HEIGHT, WIDTH = 6, 8


def _write_rgb(path, height=HEIGHT, width=WIDTH, value=100):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((height, width, 3), value, np.uint8))


def _rows(images):
    """A prediction that grows down the image: (B, 1, H, W) with value = row index."""
    batch, _, height, width = images.shape
    return torch.arange(height, dtype=torch.float32).view(1, 1, height, 1).expand(batch, 1, height, width)


def _replay(predictions):
    """A predict_fn that returns the given predictions in data-loader order."""
    queue = iter(predictions)
    return lambda images: next(queue)


# --------------------------------------------------------------------------- DA-2K
def _da2k(root):
    # points are [row, col]; with "lower in the image = closer", row 5 is closer than row 1
    annotations = {
        "images/indoor/a.jpg": [
            {"point1": [5, 2], "point2": [1, 3], "closer_point": "point1"},
            {"point1": [0, 0], "point2": [4, 7], "closer_point": "point2"},
        ],
        "images/outdoor/b.png": [{"point1": [3, 1], "point2": [2, 6], "closer_point": "point1"}],
    }
    _write_rgb(root / "images/indoor/a.jpg")
    _write_rgb(root / "images/outdoor/b.png")
    (root / "annotations.json").write_text(json.dumps(annotations))
    return DA2K(root)


def test_da2k_reader_normalises_closer_point(tmp_path):
    bench = _da2k(tmp_path)
    assert len(bench) == 2
    item = bench[0]
    assert item["image"].shape == (3, HEIGHT, WIDTH)
    assert item["path"] == "images/indoor/a.jpg"
    assert item["closer"].tolist() == [[5, 2], [4, 7]]
    assert item["further"].tolist() == [[1, 3], [0, 0]]


def test_da2k_perfect_and_reversed_ordering(tmp_path):
    bench = _da2k(tmp_path)
    assert bench.evaluate(_rows, output="disparity") == {"accuracy": pytest.approx(100.0)}
    assert bench.evaluate(lambda im: -_rows(im), output="disparity") == {"accuracy": pytest.approx(0.0)}
    # a depth model must call the larger value further
    assert bench.evaluate(lambda im: -_rows(im), output="depth") == {"accuracy": pytest.approx(100.0)}
    # a prediction at another resolution is resized first; a row ramp keeps its order
    half = lambda im: torch.arange(3.0).view(1, 1, 3, 1).expand(1, 1, 3, 4)
    assert bench.evaluate(half)["accuracy"] == pytest.approx(100.0)


def test_da2k_one_wrong_pair_of_three(tmp_path):
    bench = _da2k(tmp_path)
    # prediction = column index: pairs (col 2 vs 3) wrong, (7 vs 0) right, (1 vs 6) wrong
    cols = lambda im: torch.arange(float(WIDTH)).view(1, 1, 1, WIDTH).expand(1, 1, HEIGHT, WIDTH)
    assert bench.evaluate(cols)["accuracy"] == pytest.approx(100.0 / 3.0)


def test_da2k_point_order_and_bounds(tmp_path):
    _da2k(tmp_path)
    swapped = DA2K(tmp_path, point_order="xy")
    assert swapped.records[0][1].tolist() == [[2, 5], [7, 4]]
    with pytest.raises(ValueError, match="annotations.json.*outside"):
        swapped[0]  # (row 7) does not fit a 6-row image


def test_da2k_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="annotations.json"):
        DA2K(tmp_path)
    (tmp_path / "annotations.json").write_text("{ not json")
    with pytest.raises(ValueError, match="annotations.json.*JSON"):
        DA2K(tmp_path)
    (tmp_path / "annotations.json").write_text(json.dumps({"x.jpg": [{"point1": [0, 0], "point2": [1, 1]}]}))
    with pytest.raises(ValueError, match="closer_point"):
        DA2K(tmp_path)
    (tmp_path / "annotations.json").write_text(
        json.dumps({"x.jpg": [{"point1": [0, 0], "point2": [1, 1], "closer_point": "point1"}]})
    )
    bench = DA2K(tmp_path)
    with pytest.raises(ValueError, match="x.jpg"):
        bench[0]



def test_an_unreadable_item_is_named_and_left_out_of_the_score(tmp_path, capsys):
    bench = _da2k(tmp_path)
    (tmp_path / "images/outdoor/c.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")  # a cut-off download
    annotations = json.loads((tmp_path / "annotations.json").read_text())
    annotations["images/outdoor/c.png"] = [{"point1": [3, 1], "point2": [2, 6], "closer_point": "point2"}]
    (tmp_path / "annotations.json").write_text(json.dumps(annotations))
    with_bad = DA2K(tmp_path)
    cols = lambda im: torch.arange(float(WIDTH)).view(1, 1, 1, WIDTH).expand(1, 1, HEIGHT, WIDTH)
    assert len(with_bad) == 3
    assert with_bad.evaluate(cols) == bench.evaluate(cols)
    err = capsys.readouterr().err.splitlines()
    assert len([line for line in err if "skipped" in line and "c.png" in line]) == 1, err
    assert err[-1] == "preservation DA2K: 1 of 3 items unreadable, scored without them"


# --------------------------------------------------------------------------- DIW
def _diw(root):
    images = root / "DIW_test"
    _write_rgb(images / "one.thumb.png")
    _write_rgb(images / "two.png")
    # 1-based y_A, x_A, y_B, x_B; '>' = A further. Record 1: A at row 5 (0-based) further than
    # B at row 1. Record 2: '<' = A (row 1) closer than B (row 4). Depth = row index agrees.
    (root / "DIW_test.csv").write_text(
        "./DIW_test/one.thumb.png\n6,3,2,4,>,8,6\n"
        "/elsewhere/DIW_test/two.png,extra\n2,8,5,1,<,8,6\n"
    )
    return DIW(root / "DIW_test.csv", image_root=root)


def test_diw_reader(tmp_path):
    bench = _diw(tmp_path)
    assert len(bench) == 2
    first = bench[0]
    assert first["closer"].tolist() == [[1, 3]]
    assert first["further"].tolist() == [[5, 2]]
    second = bench[1]  # found under image_root: the listed absolute folder does not exist
    assert second["closer"].tolist() == [[1, 7]]
    assert second["further"].tolist() == [[4, 0]]


def test_diw_whdr_perfect_reversed_and_ties(tmp_path):
    bench = _diw(tmp_path)
    assert bench.evaluate(_rows, output="depth") == {"whdr": pytest.approx(0.0)}
    assert bench.evaluate(lambda im: -_rows(im), output="depth") == {"whdr": pytest.approx(1.0)}
    assert bench.evaluate(_rows, output="disparity") == {"whdr": pytest.approx(1.0)}
    assert bench.evaluate(lambda im: torch.zeros(1, 1, HEIGHT, WIDTH), output="depth")["whdr"] == pytest.approx(1.0)


def test_diw_malformed_lines_name_file_and_line(tmp_path):
    csv = tmp_path / "DIW_test.csv"
    csv.write_text("a.png\n1,1,2,2,?,8,6\n")
    with pytest.raises(ValueError, match=r"DIW_test.csv: line 2.*ordinal"):
        DIW(csv)
    csv.write_text("a.png\n1,1,2,2,>,8,6\nb.png\n")
    with pytest.raises(ValueError, match="DIW_test.csv.*two lines"):
        DIW(csv)
    csv.write_text("a.png\n1,1,2,2,=,8,6\nb.png\n1,1,2,2,>,8,6\n")
    bench = DIW(csv)
    assert len(bench) == 1
    assert bench.skipped_equal == 1
    with pytest.raises(ValueError, match="b.png"):
        bench[0]


# --------------------------------------------------------------------------- NYUv2 / KITTI folders
def _depth_folder(root):
    # a.png: 16-bit millimetres 1000..3000 with a hole (0) and a far pixel (12 m, above max 10)
    depth_a = np.tile(np.linspace(1000, 3000, WIDTH).astype(np.uint16), (HEIGHT, 1))
    depth_a[0, 0], depth_a[0, 1] = 0, 12000
    _write_rgb(root / "rgb/a.png")
    (root / "depth").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "depth/a.png"), depth_a)
    # b.jpg: float metres in .npy
    depth_b = np.tile(np.linspace(2.0, 6.0, HEIGHT, dtype=np.float32)[:, None], (1, WIDTH))
    _write_rgb(root / "rgb/b.jpg")
    np.save(root / "depth/b.npy", depth_b)
    return DepthFolder(root, depth_scale=1000.0, min_depth=1e-3, max_depth=10.0)


def test_depth_folder_reader(tmp_path):
    bench = _depth_folder(tmp_path)
    assert [pair[0].name for pair in bench.pairs] == ["a.png", "b.jpg"]
    item = bench[0]
    assert item["depth"].shape == (1, HEIGHT, WIDTH)
    assert item["valid"].dtype == torch.bool
    assert item["depth"][0, 0, 2].item() == pytest.approx(int(np.linspace(1000, 3000, WIDTH)[2]) / 1000.0)
    assert not item["valid"][0, 0, 0]
    assert not item["valid"][0, 0, 1]
    assert item["valid"].sum().item() == HEIGHT * WIDTH - 2
    assert bench[1]["depth"][0, 5, 0].item() == pytest.approx(6.0)


def test_depth_folder_metrics(tmp_path):
    bench = _depth_folder(tmp_path)
    truths = [bench[i]["depth"][None] for i in range(len(bench))]
    safe = [torch.where(t > 0, t, torch.ones_like(t)) for t in truths]
    # any affine map of the true disparity is perfect under least squares in disparity
    perfect = bench.evaluate(_replay([2.0 / s + 0.1 for s in safe]), output="disparity")
    assert perfect["absrel"] == pytest.approx(0.0, abs=1e-5)
    assert perfect["delta1"] == pytest.approx(1.0)
    # affine-invariant depth under least squares in depth
    assert bench.evaluate(_replay([3.0 * s + 1.0 for s in safe]), output="depth")["absrel"] == pytest.approx(0.0, abs=1e-5)
    # a metric model 10% too far, scored without alignment
    scores = bench.evaluate(_replay([1.1 * s for s in safe]), output="depth", alignment="none")
    assert scores["absrel"] == pytest.approx(0.1, rel=1e-5)
    assert scores["delta1"] == pytest.approx(1.0)


def test_depth_folder_eval_crop(tmp_path):
    root = tmp_path
    _write_rgb(root / "rgb/c.png", height=48, width=64)
    (root / "depth").mkdir()
    cv2.imwrite(str(root / "depth/c.png"), np.full((48, 64), 2000, np.uint16))
    item = DepthFolder.nyuv2(root)[0]
    # Eigen crop rows 45:471, cols 41:601 of 480x640, scaled to 48x64: rows 4:47, cols 4:60
    assert item["valid"].sum().item() == (47 - 4) * (60 - 4)
    assert not item["valid"][0, 3].any()
    assert item["valid"][0, 4, 4]


def test_depth_folder_errors_name_the_file(tmp_path):
    _write_rgb(tmp_path / "rgb/a.png")
    (tmp_path / "depth").mkdir()
    with pytest.raises(ValueError, match=r"depth[/\\]a.png"):
        DepthFolder(tmp_path)
    cv2.imwrite(str(tmp_path / "depth/a.png"), np.zeros((HEIGHT, WIDTH), np.uint8))
    with pytest.raises(ValueError, match="a.png.*8-bit"):
        DepthFolder(tmp_path)[0]
    cv2.imwrite(str(tmp_path / "depth/a.png"), np.zeros((HEIGHT + 1, WIDTH), np.uint16))
    with pytest.raises(ValueError, match="a.png.*differs"):
        DepthFolder(tmp_path)[0]


# --------------------------------------------------------------------------- 3DVI
def _illusion(root):
    # the hand case of test_metrics_depth: a non-illusion row exact after alignment, an illusion
    # row whose prediction bulges by 5 px at one of five pixels after alignment
    target = np.array([[10, 20, 30, 40, 50], [30, 30, 30, 30, 30]], np.float32)
    _write_rgb(root / "images/s.png", height=2, width=5)
    (root / "disparity").mkdir()
    np.save(root / "disparity/s.npy", target)
    (root / "masks").mkdir()
    cv2.imwrite(str(root / "masks/s.png"), np.array([[0] * 5, [255] * 5], np.uint8))
    pred = 2.0 * target + 5.0
    pred[1, 2] += 10.0
    return IllusionDisparity(root), torch.from_numpy(pred)[None, None]


def test_illusion_disparity_reader_and_protocol(tmp_path):
    bench, pred = _illusion(tmp_path)
    item = bench[0]
    assert item["illusion"][0].tolist() == [[False] * 5, [True] * 5]
    assert item["valid"].all()
    scores = bench.evaluate(_replay([pred]), output="disparity")
    assert scores["epe_nonroi"] == pytest.approx(0.0, abs=1e-5)
    assert scores["epe_roi"] == pytest.approx(1.0, rel=1e-5)
    assert scores["bad3_roi"] == pytest.approx(20.0)
    assert scores["bad2"] == pytest.approx(10.0)
    # a depth model's output is inverted into disparity first
    assert bench.evaluate(_replay([1.0 / pred]), output="depth")["epe_roi"] == pytest.approx(1.0, rel=1e-4)


def test_illusion_disparity_missing_mask_names_it(tmp_path):
    _illusion(tmp_path)
    (tmp_path / "masks/s.png").unlink()
    with pytest.raises(ValueError, match=r"masks[/\\]s.png"):
        IllusionDisparity(tmp_path)
