"""DCS/CCS written out in numpy from the protocol's text, independent of the package: what the
score tests and the metric tests compare the package's numbers with."""

import math

import numpy as np
import pytest

SCORE_KEYS = ("dcs", "d_cluster", "d_avg", "ccs", "D_cluster", "D_avg")
REL = 1e-4
#: the package against the fixture's expected.json: both float64 (measured worst 1.4e-14 on the 2-core box),
#: so only a few ULPs a CPU may differ by are allowed, not a changed formula
FIXTURE_REL = 1e-10
U = np.array([1.0, -1.0]) / math.sqrt(2.0)


def aggregate(tops, means) -> dict[str, float]:
    """DCS / CCS and components from per-instance (N, 2) pairs, as docs/design.md writes them."""
    tops, means = np.asarray(tops, np.float64).reshape(-1, 2), np.asarray(means, np.float64).reshape(-1, 2)
    d_cluster = float(np.linalg.norm(tops.mean(0)))
    d_avg = float(np.linalg.norm(tops, axis=1).mean())
    projection = means @ U
    big_cluster, big_avg = float(abs(projection.mean())), float(np.abs(projection).mean())
    return {"dcs": d_cluster + d_avg, "d_cluster": d_cluster, "d_avg": d_avg,
            "ccs": big_cluster + big_avg, "D_cluster": big_cluster, "D_avg": big_avg}


def assert_scores(actual: dict, wanted: dict, rel: float = REL) -> None:
    for key in SCORE_KEYS:
        assert actual[key] == pytest.approx(wanted[key], rel=rel), key
