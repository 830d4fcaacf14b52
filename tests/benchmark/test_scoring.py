"""The ``score`` command and DCS/CCS: the fixture's expected scores, bad predictions, the Metric."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from mirage_gsd.benchmark.scoring import score_predictions
from mirage_gsd.cli import main
from mirage_gsd.metrics.mirage import DCSCCS, dcs_ccs, instance_dcs_ccs
from mirage_gsd.scenes.instances import read_manifest, write_manifest

torch.set_num_threads(1)

SCORE_KEYS = ("dcs", "d_cluster", "d_avg", "ccs", "D_cluster", "D_avg")
REL = 1e-4
N_FIXTURE = 24
U = np.array([1.0, -1.0]) / math.sqrt(2.0)


def aggregate(tops, means) -> dict[str, float]:
    """DCS / CCS and components from per-instance (N, 2) pairs, as DESIGN.md writes them."""
    tops, means = np.asarray(tops, np.float64).reshape(-1, 2), np.asarray(means, np.float64).reshape(-1, 2)
    d_cluster = float(np.linalg.norm(tops.mean(0)))
    d_avg = float(np.linalg.norm(tops, axis=1).mean())
    projection = means @ U
    big_cluster, big_avg = float(abs(projection.mean())), float(np.abs(projection).mean())
    return {"dcs": d_cluster + d_avg, "d_cluster": d_cluster, "d_avg": d_avg,
            "ccs": big_cluster + big_avg, "D_cluster": big_cluster, "D_avg": big_avg}


def load_expected(folder: Path) -> dict:
    expected = json.loads((folder / "expected.json").read_text())
    expected["by_id"] = {p["id"]: p for p in expected["per_instance"]}
    return expected


def assert_scores(actual: dict, wanted: dict) -> None:
    for key in SCORE_KEYS:
        assert actual[key] == pytest.approx(wanted[key], rel=REL), key


def assert_instances(per_instance, expected_by_id, ids) -> None:
    """``per_instance``: {id: (top10sum, mean10)}; exactly ``ids``, each matching expected.json."""
    assert sorted(per_instance) == sorted(ids)
    for instance_id in ids:
        top, mean = per_instance[instance_id]
        want = expected_by_id[instance_id]
        assert list(top) == pytest.approx(want["top10sum"], rel=REL), instance_id
        assert list(mean) == pytest.approx(want["mean10"], rel=REL), instance_id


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
    assert_scores(aggregate(tops, means), expected)
    assert expected["n"] == len(tops) == N_FIXTURE and expected["skipped"] == 0


def test_cli_score_reproduces_expected_json(mirage_small, tmp_path, capsys):
    expected = load_expected(mirage_small)
    out = tmp_path / "out" / "scores.json"
    code = run_score("--manifest", str(mirage_small / "instances.jsonl"),
                     "--predictions", str(mirage_small / "predictions"), "--out", str(out))
    assert code == 0
    report = json.loads(out.read_text())
    assert set(SCORE_KEYS) | {"n", "skipped", "per_instance"} <= set(report)
    assert_scores(report, expected)
    assert (report["n"], report["skipped"]) == (N_FIXTURE, 0)
    for entry in report["per_instance"]:
        assert {"id", "top10sum", "mean10"} <= set(entry)
        assert len(entry["top10sum"]) == 2 and len(entry["mean10"]) == 2
    assert_instances({e["id"]: (e["top10sum"], e["mean10"]) for e in report["per_instance"]},
                     expected["by_id"], list(expected["by_id"]))
    assert "DCS" in capsys.readouterr().out  # the table is printed (display labels)


def test_score_predictions_reproduces_expected_json(mirage_small):
    expected = load_expected(mirage_small)
    report = score_folder(mirage_small)
    assert report.n == N_FIXTURE and report.skipped == []
    assert_scores(report.scores, expected)
    assert_instances({s.id: (s.top10sum, s.mean10) for s in report.instances}, expected["by_id"], list(expected["by_id"]))
    json_report = report.to_json()
    assert_scores(json_report, expected)
    assert (json_report["n"], json_report["skipped"]) == (N_FIXTURE, 0)


def test_singleton_axis_predictions_are_squeezed(mirage_small):
    expected = load_expected(mirage_small)
    for path in (mirage_small / "predictions" / "crop" / "0000_c0.npy", mirage_small / "predictions" / "full" / "0001.npy"):
        np.save(path, np.load(path)[None])  # (1, H, W)
    assert np.load(mirage_small / "predictions" / "crop" / "0000_c0.npy").ndim == 3
    report = score_folder(mirage_small)
    assert report.n == N_FIXTURE and report.skipped == []
    assert_scores(report.scores, expected)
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
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_bad_instance_is_skipped_and_the_rest_scored(mirage_small, tmp_path, case):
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
    assert report.n == 0 and len(report.skipped) == N_FIXTURE
    assert all(math.isnan(report.scores[k]) for k in SCORE_KEYS)


def test_empty_split_and_missing_manifest_exit_non_zero(mirage_small, tmp_path):
    args = ["--predictions", str(mirage_small / "predictions")]
    assert run_score("--manifest", str(mirage_small / "instances.jsonl"), "--split", "train", *args) != 0
    assert run_score("--manifest", str(tmp_path / "nope.jsonl"), *args) != 0


# --- the metric ------------------------------------------------------------------------------


def protocol_instance(full_in_crop: np.ndarray, crop_pred: np.ndarray, roi: np.ndarray):
    """(top10sum, mean10) as [full, crop] for one instance, from the rule text, in numpy."""
    stats = []
    for view in (full_in_crop, crop_pred):
        q1, q99 = np.quantile(view[roi], [0.01, 0.99])
        normalized = np.clip((view - q1) / (q99 - q1 + 1e-6), 0, 1) if roi.sum() >= 32 else np.zeros_like(view)
        padded = np.pad(normalized, 1, mode="edge")
        dxx = padded[1:-1, 2:] - 2 * normalized + padded[1:-1, :-2]
        dyy = padded[2:, 1:-1] - 2 * normalized + padded[:-2, 1:-1]
        response = np.sqrt(dxx**2 + dyy**2 + 1e-12)[roi]
        top = np.sort(response)[::-1][: math.ceil(0.1 * response.size)].sum()
        mean = response[response >= np.quantile(response, 0.1)].mean()
        stats.append((top, mean))
    return [stats[0][0], stats[1][0]], [stats[0][1], stats[1][1]]


def synthetic_batch(batch=6, height=20, width=24, seed=0):
    """Smooth-ish random views and rectangle ROIs; the last instance has a 3x3 ROI (< 16 px)."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width] / 10.0
    full, crop, roi = [], [], np.zeros((batch, height, width), bool)
    for i in range(batch):
        bump = rng.normal(size=3)
        full.append(bump[0] * xs + bump[1] * ys**2 + 0.1 * rng.normal(size=(height, width)))
        crop.append(bump[2] * np.sin(3 * xs) + 0.1 * rng.normal(size=(height, width)))
        x1, y1 = rng.integers(0, 8), rng.integers(0, 6)
        roi[i, y1 : y1 + 10 + i, x1 : x1 + 12] = True
    roi[-1] = False
    roi[-1, 5:8, 5:8] = True
    as_tensor = lambda a: torch.from_numpy(np.asarray(a, np.float32))[:, None]
    return as_tensor(full), as_tensor(crop), torch.from_numpy(roi)[:, None]


def test_instance_statistics_follow_the_protocol():
    full, crop, roi = synthetic_batch()
    tops, means, valid = instance_dcs_ccs(full, crop, roi)
    assert tops.shape == means.shape == (6, 2)
    assert valid.tolist() == [True] * 5 + [False]
    for i in range(5):
        top, mean = protocol_instance(full[i, 0].double().numpy(), crop[i, 0].double().numpy(), roi[i, 0].numpy())
        assert tops[i].tolist() == pytest.approx(top, rel=1e-4)
        assert means[i].tolist() == pytest.approx(mean, rel=1e-4)


def _as_floats(result: dict) -> dict:
    return {k: float(v) for k, v in result.items()}


def test_metric_in_two_halves_equals_one_call_and_the_functional():
    full, crop, roi = synthetic_batch()
    whole = DCSCCS()
    whole.update(full, crop, roi)
    halves = DCSCCS()
    halves.update(full[:3], crop[:3], roi[:3])
    halves.update(full[3:], crop[3:], roi[3:])
    one, two, functional = _as_floats(whole.compute()), _as_floats(halves.compute()), _as_floats(dcs_ccs(full, crop, roi))
    for key in (*SCORE_KEYS, "n", "skipped"):
        assert two[key] == pytest.approx(one[key], rel=1e-6), key
        assert functional[key] == pytest.approx(one[key], rel=1e-6), key
    assert (one["n"], one["skipped"]) == (5, 1)

    tops, means, valid = instance_dcs_ccs(full, crop, roi)
    assert_scores(one, aggregate(tops[valid].double().numpy(), means[valid].double().numpy()))


def test_metric_reset_and_mixed_crop_sizes():
    full, crop, roi = synthetic_batch()
    metric = DCSCCS()
    metric.update(full, crop, roi)
    metric.reset()
    metric.update(full[:2], crop[:2], roi[:2])
    after_reset, fresh = _as_floats(metric.compute()), _as_floats(dcs_ccs(full[:2], crop[:2], roi[:2]))
    for key in (*SCORE_KEYS, "n", "skipped"):
        assert after_reset[key] == pytest.approx(fresh[key], rel=1e-6), key

    # instances of another crop size accumulate alongside (state is per instance, not per pixel)
    other_full, other_crop, other_roi = synthetic_batch(batch=3, height=15, width=18, seed=1)
    metric.update(other_full[:2], other_crop[:2], other_roi[:2])
    tops = torch.cat([instance_dcs_ccs(full[:2], crop[:2], roi[:2])[0], instance_dcs_ccs(other_full[:2], other_crop[:2], other_roi[:2])[0]])
    means = torch.cat([instance_dcs_ccs(full[:2], crop[:2], roi[:2])[1], instance_dcs_ccs(other_full[:2], other_crop[:2], other_roi[:2])[1]])
    result = _as_floats(metric.compute())
    assert result["n"] == 4
    assert_scores(result, aggregate(tops.double().numpy(), means.double().numpy()))
