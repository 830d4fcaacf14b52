"""The ``score`` command: the fixture's expected scores and bad predictions (the Metric is tests/metrics)."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from mirage_gsd.benchmark.scoring import score_predictions
from mirage_gsd.cli import main
from mirage_gsd.scenes.instances import read_manifest, write_manifest

from _mirage_reference import FIXTURE_REL, SCORE_KEYS, aggregate, assert_scores
from _tiny_runs import one_line_error

torch.set_num_threads(1)

N_FIXTURE = 24


def load_expected(folder: Path) -> dict:
    expected = json.loads((folder / "expected.json").read_text())
    expected["by_id"] = {p["id"]: p for p in expected["per_instance"]}
    return expected


def assert_instances(per_instance, expected_by_id, ids) -> None:
    """``per_instance``: {id: (top10sum, mean10)}; exactly ``ids``, each matching expected.json."""
    assert sorted(per_instance) == sorted(ids)
    for instance_id in ids:
        top, mean = per_instance[instance_id]
        want = expected_by_id[instance_id]
        assert list(top) == pytest.approx(want["top10sum"], rel=FIXTURE_REL), instance_id
        assert list(mean) == pytest.approx(want["mean10"], rel=FIXTURE_REL), instance_id


def run_score(*args: str) -> int:
    """``python -m mirage_gsd score ...`` in-process; returns the exit code."""
    with pytest.raises(SystemExit) as info:
        main(["score", *args])
    code = info.value.code
    return 0 if code is None else code


def score_folder(folder: Path):
    return score_predictions(read_manifest(folder / "instances.jsonl"), folder / "predictions", split="test")


# --- the fixture's expected scores -----------------------------------------------------------


def test_expected_json_follows_the_formulas(mirage_small):
    """Guards this file's own DCS/CCS implementation (used below) against the fixture."""
    expected = load_expected(mirage_small)
    tops = [p["top10sum"] for p in expected["per_instance"]]
    means = [p["mean10"] for p in expected["per_instance"]]
    assert_scores(aggregate(tops, means), expected, FIXTURE_REL)
    assert expected["n"] == len(tops) == N_FIXTURE
    assert expected["skipped"] == 0


def test_cli_score_reproduces_expected_json(mirage_small, tmp_path, capsys):
    expected = load_expected(mirage_small)
    out = tmp_path / "out" / "scores.json"
    code = run_score("--manifest", str(mirage_small / "instances.jsonl"),
                     "--predictions", str(mirage_small / "predictions"), "--out", str(out))
    assert code == 0
    report = json.loads(out.read_text())
    assert set(SCORE_KEYS) | {"n", "skipped", "per_instance"} <= set(report)
    assert_scores(report, expected, FIXTURE_REL)
    assert (report["n"], report["skipped"]) == (N_FIXTURE, 0)
    for entry in report["per_instance"]:
        assert {"id", "top10sum", "mean10"} <= set(entry)
        assert len(entry["top10sum"]) == 2
        assert len(entry["mean10"]) == 2
    assert_instances({e["id"]: (e["top10sum"], e["mean10"]) for e in report["per_instance"]},
                     expected["by_id"], list(expected["by_id"]))
    assert "DCS" in capsys.readouterr().out  # the table is printed (display labels)


def test_score_predictions_reproduces_expected_json(mirage_small):
    expected = load_expected(mirage_small)
    report = score_folder(mirage_small)
    assert report.n == N_FIXTURE
    assert report.skipped == []
    assert_scores(report.scores, expected, FIXTURE_REL)
    assert_instances({s.id: (s.top10sum, s.mean10) for s in report.instances}, expected["by_id"], list(expected["by_id"]))
    json_report = report.to_json()
    assert_scores(json_report, expected, FIXTURE_REL)
    assert (json_report["n"], json_report["skipped"]) == (N_FIXTURE, 0)


def test_singleton_axis_predictions_are_squeezed(mirage_small):
    expected = load_expected(mirage_small)
    for path in (mirage_small / "predictions" / "crop" / "0000_c0.npy", mirage_small / "predictions" / "full" / "0001.npy"):
        np.save(path, np.load(path)[None])  # (1, H, W)
    assert np.load(mirage_small / "predictions" / "crop" / "0000_c0.npy").ndim == 3
    report = score_folder(mirage_small)
    assert report.n == N_FIXTURE
    assert report.skipped == []
    assert_scores(report.scores, expected, FIXTURE_REL)
    assert_instances({s.id: (s.top10sum, s.mean10) for s in report.instances}, expected["by_id"], list(expected["by_id"]))


# --- bad predictions and annotations ---------------------------------------------------------


def _crop(folder, instance_id="0002_c1"):
    return folder / "predictions" / "crop" / f"{instance_id}.npy"


def _missing_crop(folder):
    _crop(folder).unlink()
    return ["0002_c1"], [_crop(folder)], r"(?i)not found"


def _empty_crop(folder):
    np.save(_crop(folder), np.zeros((0,), np.float32))
    return ["0002_c1"], [_crop(folder)], r"(?i)empty"


def _wrong_rank(folder):
    crop = np.load(_crop(folder))
    np.save(_crop(folder), np.repeat(crop[..., None], 3, axis=-1))  # (H, W, 3)
    return ["0002_c1"], [_crop(folder)], r"(?i)2-D|\(H, W\)"


def _nan_inside(folder):
    crop = np.load(_crop(folder))
    crop[crop.shape[0] // 2, crop.shape[1] // 2] = np.nan
    np.save(_crop(folder), crop)
    return ["0002_c1"], [_crop(folder)], r"NaN"


def _inf_inside(folder):
    crop = np.load(_crop(folder))
    crop[3, 4] = np.inf
    np.save(_crop(folder), crop)
    return ["0002_c1"], [_crop(folder)], r"(?i)inf"


def _garbage_npy(folder):
    _crop(folder).write_bytes(b"not an npy file at all" * 8)
    return ["0002_c1"], [_crop(folder)], r"(?i)unreadable|cannot"


def _full_missing(folder):
    full = folder / "predictions" / "full" / "0003.npy"
    full.unlink()
    return [f"0003_c{i}" for i in range(4)], [full], r"(?i)not found"


def _crop_box_outside(folder):
    manifest = folder / "instances.jsonl"
    records = read_manifest(manifest)
    for record in records:
        if record["id"] == "0001_c2":
            record["crop_box"] = [0, 170, 900, 467]  # scene 0001 is 800 px wide
    write_manifest(records, manifest)
    return ["0001_c2"], [manifest, folder / "images" / "0001.json"], r"(?i)outside"


def _malformed_annotation(folder):
    annotation = folder / "images" / "0004.json"
    annotation.write_text('{"shapes": [{"label": "illu", "points": [[1, 2], ')
    return [f"0004_c{i}" for i in range(4)], [annotation], r"(?i)malformed json"


def _roi_outside_crop(folder):
    manifest = folder / "instances.jsonl"
    records = read_manifest(manifest)
    for record in records:
        if record["id"] == "0001_c0":
            record["crop_box"] = [0, 0, 60, 60]  # scene 0001's illusion lies far from the top-left corner
    write_manifest(records, manifest)
    return ["0001_c0"], [manifest, folder / "images" / "0001.json"], r"fewer than 16 ROI pixels"


def _nan_full(folder):
    full = folder / "predictions" / "full" / "0005.npy"
    values = np.load(full)
    values[0, 0] = np.nan
    np.save(full, values)
    return [f"0005_c{i}" for i in range(4)], [full], r"NaN"


def _npy_bomb(path: Path) -> Path:
    """210 bytes whose header claims (100000, 100000) float64: np.load allocates 80 GB for it."""
    header = repr({"descr": "<f8", "fortran_order": False, "shape": (100_000, 100_000)})
    header += " " * (63 - (10 + len(header)) % 64) + "\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + bytes(82))
    return path


def _npy_bomb_crop(folder):
    return ["0002_c1"], [_npy_bomb(_crop(folder))], r"10,000,000,000 elements, over the cap"


def _npy_bomb_full(folder):
    full = _npy_bomb(folder / "predictions" / "full" / "0003.npy")
    return [f"0003_c{i}" for i in range(4)], [full], r"over the cap of [\d,]+ elements per array"


def _fifo_annotation(folder):
    annotation = folder / "images" / "0004.json"
    annotation.unlink()
    os.mkfifo(annotation)  # read as before, score waited for a writer for ever
    return [f"0004_c{i}" for i in range(4)], [annotation], r"FIFO \(named pipe\), not a regular file"


def _deep_annotation(folder):
    annotation = folder / "images" / "0005.json"
    annotation.write_text('{"shapes": ' + "[" * 100_000 + "]" * 100_000 + "}")
    return [f"0005_c{i}" for i in range(4)], [annotation], r"100,001 levels deep, over the cap of 64"


BROKEN = {
    "missing_crop": _missing_crop,
    "empty_crop": _empty_crop,
    "wrong_rank_hw3": _wrong_rank,
    "nan_inside": _nan_inside,
    "inf_inside": _inf_inside,
    "garbage_npy": _garbage_npy,
    "full_missing": _full_missing,
    "crop_box_outside": _crop_box_outside,
    "malformed_annotation": _malformed_annotation,
    "roi_outside_crop": _roi_outside_crop,
    "nan_full": _nan_full,
    "npy_bomb_crop": _npy_bomb_crop,
    "npy_bomb_full": _npy_bomb_full,
    "fifo_annotation": _fifo_annotation,
    "deep_annotation": _deep_annotation,
}


@pytest.fixture
def alarm():
    """A TimeoutError after a minute: a read that blocks (a FIFO opened without O_NONBLOCK) fails the test."""
    import signal

    def expire(*_):
        raise TimeoutError("still running after 60 s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("case", list(BROKEN))
def test_bad_instance_is_skipped_and_the_rest_scored(mirage_small, tmp_path, case, alarm):
    expected = load_expected(mirage_small)
    broken_ids, named_files, problem = BROKEN[case](mirage_small)
    kept = [i for i in expected["by_id"] if i not in broken_ids]
    wanted = aggregate([expected["by_id"][i]["top10sum"] for i in kept], [expected["by_id"][i]["mean10"] for i in kept])

    heard = []
    report = score_predictions(read_manifest(mirage_small / "instances.jsonl"), mirage_small / "predictions",
                               split="test", on_skip=lambda i, reason: heard.append((i, reason)))
    assert sorted(s["id"] for s in report.skipped) == sorted(broken_ids)
    assert sorted(i for i, _ in heard) == sorted(broken_ids)
    for skipped in report.skipped:
        reason = skipped["reason"]
        names = [str(p) for p in named_files] + [str(Path(p).resolve()) for p in named_files]
        assert any(name in reason for name in names), reason
        assert re.search(problem, reason), reason
    assert report.n == N_FIXTURE - len(broken_ids)
    assert_instances({s.id: (s.top10sum, s.mean10) for s in report.instances}, expected["by_id"], kept)
    assert_scores(report.scores, wanted)

    # the CLI still exits 0 and its JSON counts the skips
    out = tmp_path / "scores.json"
    code = run_score("--manifest", str(mirage_small / "instances.jsonl"),
                     "--predictions", str(mirage_small / "predictions"), "--out", str(out))
    assert code == 0
    written = json.loads(out.read_text())
    assert (written["n"], written["skipped"]) == (N_FIXTURE - len(broken_ids), len(broken_ids))
    assert_scores(written, wanted)
    assert sorted(e["id"] for e in written["per_instance"]) == sorted(kept)


def test_nothing_valid_exits_non_zero(mirage_small, tmp_path):
    for path in (mirage_small / "predictions" / "full").glob("*.npy"):
        path.unlink()
    code = run_score("--manifest", str(mirage_small / "instances.jsonl"),
                     "--predictions", str(mirage_small / "predictions"), "--out", str(tmp_path / "s.json"))
    assert code != 0
    report = score_folder(mirage_small)
    assert report.n == 0
    assert len(report.skipped) == N_FIXTURE
    assert all(math.isnan(report.scores[k]) for k in SCORE_KEYS)


def test_empty_split_and_missing_manifest_exit_non_zero(mirage_small, tmp_path):
    args = ["--predictions", str(mirage_small / "predictions")]
    assert run_score("--manifest", str(mirage_small / "instances.jsonl"), "--split", "train", *args) != 0
    assert run_score("--manifest", str(tmp_path / "nope.jsonl"), *args) != 0


# --- the data root and memory ----------------------------------------------------------------


def test_a_manifest_leaving_its_folder_ends_score_and_probe_in_one_line(mirage_small, tmp_path, capsys):
    import yaml

    records = read_manifest(mirage_small / "instances.jsonl")
    records[2]["annotation"] = "../../../../../../../../../dev/zero"  # read whole, it never ended
    escape = write_manifest(records, mirage_small / "escape.jsonl")
    predictions = str(mirage_small / "predictions")
    line = one_line_error(["score", "--manifest", str(escape), "--predictions", predictions], capsys)
    assert line.startswith(f"error: {escape}:3: annotation: '../../")
    assert "resolves to /dev/zero, outside the data root" in line
    models = tmp_path / "models.yaml"
    models.write_text(yaml.safe_dump([{"name": "given", "kind": "predictions", "path": predictions}]))
    with pytest.raises(SystemExit) as stop:
        main(["probe", "--manifest", str(escape), "--models", str(models), "--out", str(tmp_path / "probe")])
    assert stop.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "Traceback" not in err
    assert f"{escape}:3: annotation:" in err
    assert "/dev/zero" in err


def test_score_root_reads_a_manifest_written_elsewhere(mirage_small, tmp_path, capsys):
    expected = load_expected(mirage_small)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    records = read_manifest(mirage_small / "instances.jsonl")
    for record in records:
        for key in ("image", "annotation"):
            record[key] = os.path.relpath(record[f"{key}_path"], elsewhere)
    manifest = write_manifest(records, elsewhere / "instances.jsonl")
    args = ["--manifest", str(manifest), "--predictions", str(mirage_small / "predictions")]
    assert run_score(*args) == 2
    assert "outside the data root" in capsys.readouterr().err
    out = tmp_path / "scores.json"
    assert run_score(*args, "--root", str(mirage_small), "--out", str(out)) == 0
    report = json.loads(out.read_text())
    assert (report["n"], report["skipped"]) == (N_FIXTURE, 0)
    assert_scores(report, expected, FIXTURE_REL)


def cv2_png(width: int, height: int) -> bytes:
    """A blank grayscale PNG: the scene's image, whose header alone is read."""
    import cv2

    return cv2.imencode(".png", np.zeros((height, width), np.uint8))[1].tobytes()


def test_score_memory_does_not_grow_with_the_number_of_scenes(tmp_path, write_scene):
    """Scenes of 1600x1200 float32 full predictions (14.6 MB each as float64): score held every
    scene's map as float64 to the end; now one scene at a time, measured in a forked copy."""
    from _costs import forked_cost

    height, width = 1200, 1600
    rng = np.random.default_rng(0)
    annotation = write_scene(tmp_path / "scenes", "shared", [[(200, 150), (1400, 150), (1400, 1050), (200, 1050)]],
                             (width, height), image=False)
    (tmp_path / "scenes" / "shared.png").write_bytes(cv2_png(width, height))
    base = rng.normal(size=(height, width)).cumsum(0).astype(np.float32)

    def benchmark(scenes: int) -> tuple[Path, Path]:
        folder = tmp_path / f"bench_{scenes}"
        (folder / "predictions" / "full").mkdir(parents=True)
        (folder / "predictions" / "crop").mkdir()
        records = []
        for k in range(scenes):
            np.save(folder / "predictions" / "full" / f"s{k}.npy", np.roll(base, 7 * k, axis=1))
            np.save(folder / "predictions" / "crop" / f"s{k}_c0.npy", rng.normal(size=(60, 80)).cumsum(1).astype(np.float32))
            records.append({"id": f"s{k}_c0", "scene": f"s{k}", "image": "../scenes/shared.png",
                            "annotation": "../scenes/shared.json", "crop_box": [300, 200, 1300, 950], "split": "test"})
        return write_manifest(records, folder / "instances.jsonl"), folder / "predictions"

    peaks = {}
    for scenes in (2, 10):
        manifest, predictions = benchmark(scenes)
        cost = forked_cost(lambda manifest=manifest, predictions=predictions:
                           score_predictions(read_manifest(manifest, root=tmp_path), predictions).n)
        assert cost.error is None, cost
        assert cost.value == scenes, cost
        peaks[scenes] = cost.peak_bytes
    one_map = height * width * 8
    assert annotation.is_file()
    assert peaks[2] > one_map / 2
    assert peaks[10] < peaks[2] + one_map, {k: v / 2**20 for k, v in peaks.items()}  # 8 more scenes: less than 1 map more
