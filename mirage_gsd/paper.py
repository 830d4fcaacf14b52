"""The paper's reported numbers ("The 3D Mirage: Probing and Taming 3D Hallucinations"), shipped as
data in ``mirage_gsd/assets/paper/``: Table 1 (``table1.csv``, a row per probed model, named as the
paper writes it) and the taming results (``taming.csv``, a row per setting, named by its ``id``).

One namespace over both files: a probe entry's ``paper_row`` and the test table's
``model.paper_rows`` name a row, and :func:`paper_row` returns its scores in raw units (CCS and the
D terms as plain numbers, like the measured ones; BG R^2 a fraction).
"""

from __future__ import annotations

import csv
import functools
from pathlib import Path

PAPER_DIR = Path(__file__).resolve().parent / "assets" / "paper"
#: file -> the column that names a row
PAPER_FILES = {"table1.csv": "model", "taming.csv": "id"}
SCORE_COLUMNS = ("d_cluster", "d_avg", "dcs", "D_cluster", "D_avg", "ccs", "bg_r2")


@functools.cache
def paper_rows() -> dict[str, dict[str, float]]:
    """Every reported row by name: ``{"DAv2-L": {"dcs": 994.6, ...}, "dav2l_gsd": {...}}``; a score
    the paper does not report is absent. A name used twice across the files is an error."""
    rows: dict[str, dict[str, float]] = {}
    for file, key in PAPER_FILES.items():
        lines = [line for line in (PAPER_DIR / file).read_text(encoding="utf-8").splitlines()
                 if line.strip() and not line.startswith("#")]  # the header line cites the paper
        for raw in csv.DictReader(lines):
            name = raw[key]
            if name in rows:
                raise ValueError(f"{PAPER_DIR / file}: the row name {name!r} is used twice")
            rows[name] = {column: float(raw[column]) for column in SCORE_COLUMNS if raw.get(column)}
    return rows


def paper_row(name: str, option: str) -> dict[str, float]:
    """The scores of the reported row ``name``; ``ValueError`` naming ``option`` and the closest
    row name when there is no such row."""
    import difflib

    rows = paper_rows()
    if name not in rows:
        close = difflib.get_close_matches(str(name), rows, n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"{option}: no reported row {name!r}{hint}; the rows are the models of "
                         f"{PAPER_DIR / 'table1.csv'} and the ids of {PAPER_DIR / 'taming.csv'}")
    return dict(rows[name])
