"""The test and validation tables of a GSD run: teacher, student and change (the paper's Table 1
layout, 80 columns), and the paper's reported rows beside the measured ones."""

from __future__ import annotations

from pathlib import Path

#: the scores a result table carries, in the order it prints them
TABLE_KEYS = ("d_cluster", "d_avg", "dcs", "D_cluster", "D_avg", "ccs", "bg_r2")
#: what a result file says of a student scored without a checkpoint (LoRA starts as the identity: student = teacher)
UNTRAINED_STUDENT = "untrained (no --ckpt_path given)"


def paper_reference(rows: dict[str, str] | None) -> dict[str, dict]:
    """``{"teacher": {"row": name, "dcs": ..., ...}, ...}`` for ``model.paper_rows``, each row read from
    the shipped paper tables; a bad key or an unknown row refused in one line naming the option."""
    from mirage_gsd.paper import paper_row

    if not rows:
        return {}
    unknown = sorted(set(rows) - {"teacher", "student"})
    if unknown:
        raise ValueError(f"model.paper_rows: unknown key(s) {', '.join(map(repr, unknown))} (it takes teacher, student)")
    return {who: {"row": name, **paper_row(name, f"model.paper_rows.{who}")} for who, name in rows.items()}


def teacher_student_table(title: str, source: dict, columns, changes: list[str], change_label: str = "change",
                          caption: str | None = None):
    """A rich table: teacher and student rows of ``source[who][key]``, then a row of changes.

    Headers and cells come from :mod:`mirage_gsd.console` (CCS and D terms x1e-4, two-line
    headers), so seven score columns fit 80 terminal columns."""
    from rich.table import Table

    from mirage_gsd.console import format_score, score_label

    view = Table(title=title, caption=caption)
    view.add_column("", no_wrap=True)
    for key in columns:
        view.add_column(score_label(key, multiline=True), justify="right", no_wrap=True)
    for who in ("teacher", "student"):
        view.add_row(who, *(format_score(k, source[who][k]) for k in columns))
    view.add_row(change_label, *changes)
    return view


def print_table(table: dict, title: str = "3D-Mirage", json_path: str | Path | None = None) -> None:
    """Teacher, student and relative change as a rich table (the paper's Table 1 layout), with the
    prediction size, where the full-precision JSON went and, scored without a checkpoint, that the
    student is untrained; then the paper's rows (``model.paper_rows``) with measured / paper."""
    from rich.console import Console

    from mirage_gsd.console import format_change

    changes = [format_change(table["delta_pct"][k]) for k in TABLE_KEYS]
    size = table.get("prediction_size")
    untrained = (table.get("scored") or {}).get("student") == UNTRAINED_STUDENT
    paper = table.get("paper") or {}
    notes = [f"student {UNTRAINED_STUDENT}: student = teacher" if untrained else None,
             f"{size[0]}x{size[1]} predictions" if size else None, f"full precision: {json_path}" if json_path else None]
    caption = "; ".join(n for n in notes if n) or None
    screen = Console()
    screen.print(teacher_student_table(title, table, TABLE_KEYS, changes, caption=caption))
    if paper:
        screen.print(paper_table(table))


def paper_table(table: dict):
    """The paper's reported teacher / student scores beside the measured ones (``model.paper_rows``):
    per score the paper's value and measured / paper, for the scores the paper reports."""
    from rich.table import Table

    from mirage_gsd.console import LABELS, format_ratio, format_score, score_label

    paper, ratios = table["paper"], table.get("paper_ratio") or {}
    keys = [k for k in TABLE_KEYS if any(k in row for row in paper.values())]
    view = Table(title="the paper's rows (" + ", ".join(f"{who}: {row['row']}" for who, row in paper.items()) + ")")
    view.add_column("", no_wrap=True)
    for key in keys:
        view.add_column(f"paper\n{score_label(key)}", justify="right", no_wrap=True)
        view.add_column(f"{LABELS[key]}\n/ paper", justify="right", no_wrap=True)
    for who, row in paper.items():
        cells = []
        for key in keys:
            cells += [format_score(key, row[key]) if key in row else "-", format_ratio(ratios.get(who, {}).get(key))]
        view.add_row(who, *cells)
    return view


def what_was_scored(trainer, stage: str) -> dict:
    """Which weights a result file's scores belong to: the ``--ckpt_path`` checkpoint (path and
    content hash), or none (the weights of a running fit at ``step``, or an untrained student),
    and which split with which batch limit. ``export`` quotes a result only for its own checkpoint."""
    from mirage_gsd.io import file_digest

    fitting = trainer.state.fn == "fit"
    path = None if fitting else trainer.ckpt_path
    checkpoint = {"path": str(path), "sha256": file_digest(path)} if path and Path(path).is_file() else None
    limit = trainer.limit_val_batches if stage == "val" else trainer.limit_test_batches
    scored = {"checkpoint": checkpoint, "split": stage, "during_fit_step": trainer.global_step if fitting else None,
              "limit_batches": limit}
    if not fitting and path is None:  # validate / test without --ckpt_path: the student is its initial self
        scored["student"] = UNTRAINED_STUDENT
    return scored
