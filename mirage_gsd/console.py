"""What the console shows: score formatting (CCS and its D terms as x1e-4, as the paper prints
them) and the filters that keep known third-party noise off unless ``--verbose`` is given.

Every table, progress bar, README figure and plot goes through :func:`format_score` and
:func:`score_label`, so a score reads the same everywhere; JSON files keep full precision.
"""

from __future__ import annotations

import math

#: scores printed in units of 1e-4 (the paper's CCS column); their raw values are ~1e-4..1e-3
SCALED_KEYS = frozenset({"ccs", "D_cluster", "D_avg"})
SCALE = 1e4
SCALE_SUFFIX = "x1e-4"

#: short display names (column headers) of the score keys
LABELS = {
    "dcs": "DCS",
    "ccs": "CCS",
    "d_cluster": "d_cluster",
    "d_avg": "d_avg",
    "D_cluster": "D_cluster",
    "D_avg": "D_avg",
    "bg_r2": "BG R²",
}


def score_label(key: str, multiline: bool = False) -> str:
    """Display name of a score key, with its unit for the x1e-4 ones: ``"CCS x1e-4"``
    (``"CCS\\nx1e-4"`` with ``multiline``: a two-line table header that keeps the column narrow)."""
    name = LABELS.get(key, key)
    if key not in SCALED_KEYS:
        return name
    return f"{name}{chr(10) if multiline else ' '}{SCALE_SUFFIX}"


def scaled(key: str, value: float) -> float:
    """``value`` in the unit :func:`score_label` names (x1e-4 for CCS and the D terms)."""
    return value * SCALE if key in SCALED_KEYS else value


def format_score(key: str, value: float) -> str:
    """A score as the tables print it: CCS/D terms x1e-4 with 2 decimals (``0.00044815`` ->
    ``"4.48"``), BG R^2 with 3, DCS and its d terms with 2; ``"-"`` for NaN/inf."""
    if value is None or not math.isfinite(value):
        return "-"
    if key == "bg_r2":
        return f"{value:.3f}"
    return f"{scaled(key, value):.2f}"


def format_change(value: float) -> str:
    """A relative change in percent, signed, one decimal: ``"-47.7%"``; ``"-"`` for NaN/inf."""
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:+.1f}%"
