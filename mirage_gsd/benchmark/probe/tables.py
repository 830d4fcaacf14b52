"""The probe's result as tables: ``table.md`` and ``table.csv`` on disk, an 80-column table on the terminal.

One row per model: the six scores, ``n``, the relative change (%) of each score against the
baseline row and, where an entry carries them, the paper's DCS / CCS with measured / paper.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from mirage_gsd.benchmark.probe.entries import PAPER_KEYS

PROBE_KEYS = ("d_cluster", "d_avg", "dcs", "D_cluster", "D_avg", "ccs")


def _format_delta(value: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value:+.1f}"


def _paper_columns(result: dict) -> list[str]:
    """Score keys for which some model carries a paper number, in table order."""
    return [key for key in PAPER_KEYS.values() if any(key in m.get("paper", {}) for m in result["models"])]


def write_tables(result: dict, out: Path) -> tuple[Path, Path]:
    """``table.md`` and ``table.csv`` from the probe's result (see :func:`mirage_gsd.benchmark.probe.run_probe`)."""
    models = result["models"]
    from mirage_gsd.console import LABELS, format_ratio, format_score, score_label

    paper_keys = _paper_columns(result)
    header_md = ["model", "kind", "size", *(score_label(k) for k in PROBE_KEYS), "n", "skipped",
                 *(f"\u0394{LABELS[k]} %" for k in PROBE_KEYS),
                 *(label for k in paper_keys for label in (f"paper {score_label(k)}", f"{LABELS[k]} / paper"))]
    lines = [
        f"# 3D-Mirage probe: {result['split']} split, {result['instances']} instances",
        "",
        f"Relative change (%) against **{result['baseline']}**. Views rendered at "
        f"{result['size'][0]}x{result['size'][1]} (H x W); scores depend on the prediction size. "
        f"CCS and its D terms x1e-4; table.csv and scores.json keep full precision."
        + (" Paper columns: the reported score and measured / paper." if paper_keys else ""),
        "",
        "| " + " | ".join(header_md) + " |",
        "|" + "|".join(["---"] * 3 + ["---:"] * (len(header_md) - 3)) + "|",
    ]
    for model in models:
        cells = [model["name"], model["kind"], model["prediction_size"],
                 *(format_score(k, model["scores"][k]) for k in PROBE_KEYS), str(model["n"]), str(model["skipped"]),
                 *(_format_delta(model["delta_pct"][k]) for k in PROBE_KEYS)]
        for key in paper_keys:
            reported = model.get("paper", {}).get(key)
            cells += [format_score(key, reported) if reported is not None else "-",
                      format_ratio(model.get("paper_ratio", {}).get(key))]
        lines.append("| " + " | ".join(cells) + " |")
    if result.get("not_run"):
        lines += ["", *(f"- {line}" for line in not_run_lines(result))]
    md_path = out / "table.md"
    md_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    csv_path = out / "table.csv"
    with open(csv_path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["model", "kind", "size", *PROBE_KEYS, "n", "skipped", *(f"delta_{k}_pct" for k in PROBE_KEYS),
                         *(column for k in PAPER_KEYS.values() for column in (f"paper_{k}", f"{k}_over_paper"))])
        for model in models:
            paper, ratio = model.get("paper", {}), model.get("paper_ratio", {})
            writer.writerow([model["name"], model["kind"], model["prediction_size"],
                             *(repr(model["scores"][k]) for k in PROBE_KEYS), model["n"], model["skipped"],
                             *(repr(model["delta_pct"][k]) for k in PROBE_KEYS),
                             *(repr(value) if value is not None else "" for k in PAPER_KEYS.values()
                               for value in (paper.get(k), ratio.get(k)))])
    return md_path, csv_path


def print_probe_table(result: dict, console=None) -> None:
    """The headline columns (components are in table.md) as a rich table that fits 80 columns;
    model names are never cut (a long one wraps onto a second line instead)."""
    from rich.console import Console
    from rich.table import Table

    from mirage_gsd.console import LABELS, format_change, format_ratio, format_score, score_label

    sizes = sorted({model["prediction_size"] for model in result["models"]})
    size = sizes[0] if len(sizes) == 1 else "mixed sizes"
    view = Table(title=f"3D-Mirage probe: {result['split']}, {result['instances']} instances, {size}",
                 caption=f"change against {result['baseline']}; components in table.md")
    view.add_column("model", overflow="fold", max_width=28)
    paper_keys = _paper_columns(result)
    for column in ("DCS", score_label("ccs", multiline=True), "n", "skipped", "\u0394DCS", "\u0394CCS",
                   *(f"{LABELS[k]} /\npaper" for k in paper_keys)):
        view.add_column(column, justify="right", no_wrap=True)
    for model in result["models"]:
        view.add_row(model["name"], format_score("dcs", model["scores"]["dcs"]), format_score("ccs", model["scores"]["ccs"]),
                     str(model["n"]), str(model["skipped"]),
                     format_change(model["delta_pct"]["dcs"]), format_change(model["delta_pct"]["ccs"]),
                     *(format_ratio(model.get("paper_ratio", {}).get(k)) for k in paper_keys))
    (console or Console()).print(view)



def not_run_lines(result: dict) -> list[str]:
    """One line per model the run left out: its name, why, and what makes its predictions."""
    return [f"not run: {m['name']}: {m['reason']}; to run it, {m['how_to_make']}" for m in result.get("not_run", [])]

