"""The world report as printed lines of at most 80 characters: the DCS / CCS rows, the teacher
against the plain student on the ground truth, each answer's change against the teacher by view,
and the mirage mask's quality by view."""

from __future__ import annotations

import math

from mirage_gsd.benchmark.world_truth.figures import INTERIOR_PX
from mirage_gsd.console import SCALE, format_change, relative_change, score_label

#: (key, label, scale, decimals) of the ground-truth table's rows; energies shown x1e3
TRUTH_ROWS = (
    ("roi_energy", "ROI energy x1e-3, paintings", 1e3, 2),
    ("twin_energy", "  ... real twins", 1e3, 2),
    ("flat_energy", "  ... flat ground", 1e3, 2),
    ("twin_ratio", "painting / twin energy", 1, 2),
    ("flat_ratio", "painting / flat energy", 1, 2),
    ("roi_gt_absrel", "ROI AbsRel vs true plane", 1, 3),
    ("object_absrel", "AbsRel on twin objects", 1, 3),
    ("relief_gain", "relief gain (twins)", 1, 2),
    ("relief_corr", "relief correlation", 1, 2),
)
#: the printed names of the rows a report can hold, in the order they print
ROW_LABELS = {"tilted_plane": "a tilted plane (the floor)", "ground_truth": "ground truth",
              "ground_truth_plane": "ground truth, ROI = plane", "teacher": "teacher", "student": "student",
              "gated": "student, gated by the mask", "repair": "teacher, mask repaired",
              "gated_oracle": "gated, true paint (oracle)", "repair_oracle": "repaired, true paint (oracle)"}
_LABEL, _CELL = 27, 18


def _cell(value: float, interval, scale: float = 1.0, decimals: int = 2) -> str:
    """``"11.44 [10.1,12.9]"``: a value and its 95% interval in at most 18 characters."""
    if value is None or not math.isfinite(value):
        return "-"
    low, high = interval or (float("nan"), float("nan"))
    text = f"{value * scale:.{decimals}f}"
    if math.isfinite(low) and math.isfinite(high):
        text += f" [{low * scale:.{max(decimals - 1, 1)}f},{high * scale:.{max(decimals - 1, 1)}f}]"
    return text


def dcs_lines(rows: dict, view_size) -> list[str]:
    """DCS and CCS of every row with its interval over scenes."""
    n = next(iter(rows.values()))["scenes"]
    size = "x".join(str(v) for v in view_size)
    lines = [f"DCS / CCS on {n} held-out scenes ({size} views), 95% intervals over scenes",
             f"{'':<{_LABEL}} {'DCS':>{_CELL}} {score_label('ccs'):>{_CELL}}"]
    for name, label in ROW_LABELS.items():
        if name in rows:
            r = rows[name]
            lines.append(f"{label:<{_LABEL}} {_cell(r['dcs'], r['ci95']['dcs']):>{_CELL}} "
                         f"{_cell(r['ccs'], r['ci95']['ccs'], SCALE):>{_CELL}}")
    return lines


def truth_lines(report: dict) -> list[str]:
    """The teacher against the plain student on the full views' ground truth, with the references."""
    teacher, student = report["teacher"], report.get("student")
    lines = [f"Ground truth on {teacher['n']} held-out paintings, their real twins and flat controls",
             f"{'':<{_LABEL}} {'teacher':>{_CELL}} {'student':>{_CELL}} {'change':>8}"]
    for key, label, scale, decimals in TRUTH_ROWS:
        cells = [_cell(teacher[key], teacher["ci95"].get(key), scale, decimals)]
        cells.append(_cell(student[key], student["ci95"].get(key), scale, decimals) if student else "-")
        change = format_change(relative_change(student[key], teacher[key])) if student else "-"
        lines.append(f"{label:<{_LABEL}} {cells[0]:>{_CELL}} {cells[1]:>{_CELL}} {change:>8}")
    truth, oracle = report.get("ground_truth"), report.get("no_object_oracle")
    if truth and oracle:
        lines.append(f"  no-object oracle: AbsRel on twin objects "
                     f"{_cell(oracle['object_absrel'], oracle['ci95']['object_absrel'], 1, 3)}, "
                     f"relief gain {oracle['relief_gain']:.2f}")
        lines.append(f"  perfect model: AbsRel on twin objects {truth['object_absrel']:.3f}, "
                     f"relief gain {truth['relief_gain']:.2f}")
    sel = report.get("selectivity")
    if sel:
        ci = sel["ci95"]
        lines.append(f"selectivity (paint drop - twin drop): ROI {sel['paint_energy_drop_pct']:+.1f}% - "
                     f"{sel['twin_energy_drop_pct']:+.1f}% = {sel['selectivity_pp']:+.1f} pp "
                     f"[{ci['selectivity_pp'][0]:+.1f},{ci['selectivity_pp'][1]:+.1f}]")
        lines.append(f"  interior (ROI eroded {INTERIOR_PX} px): {sel['paint_interior_drop_pct']:+.1f}% - "
                     f"{sel['twin_interior_drop_pct']:+.1f}% = {sel['selectivity_interior_pp']:+.1f} pp "
                     f"[{ci['selectivity_interior_pp'][0]:+.1f},{ci['selectivity_interior_pp'][1]:+.1f}]")
    return lines


#: the short names of the per-view panel's rows
PANEL_LABELS = {"student": "student", "gated": "gated", "repair": "repaired", "gated_oracle": "gated*",
                "repair_oracle": "repaired*"}


def _signed(value: float, unit: str = "%") -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:+.1f}{unit}"


def panel_lines(views: dict) -> list[str]:
    """Each answer against the teacher, one block per view: ``views[view]`` is a
    :func:`~mirage_gsd.benchmark.world_truth.figures.row_report` (paint drop, two-sided twin energy
    change, selectivity with its interval, relief kept, AbsRel on the twins' objects)."""
    lines = ["Against the teacher, by view (* = the true paint as the mask; 95% intervals)",
             f"{'':<14}{'paint':>7}{'twin':>8}{'selectivity pp':>22}{'relief':>8}{'object':>8}",
             f"{'':<14}{'drop':>7}{'energy':>8}{'':>22}{'kept':>8}{'AbsRel':>8}"]
    for view, report in views.items():
        teacher = report["teacher"]
        count = f"{teacher['n']} {'paintings' if view == 'full' else 'crops'}"
        lines.append(f"{view} views ({count}): teacher object AbsRel {teacher['object_absrel']:.3f}")
        for name, label in PANEL_LABELS.items():
            if name not in report:
                continue
            row, sel = report[name], report[name]["selectivity"]
            low, high = sel["ci95"]["selectivity_pp"]
            selective = f"{sel['selectivity_pp']:+.1f} [{low:+.1f},{high:+.1f}]"
            kept = row["relief_kept_pct"]
            lines.append(f"  {label:<12}{_signed(sel['paint_energy_drop_pct']):>7}"
                         f"{_signed(sel['twin_energy_change_pct']):>8}{selective:>22}"
                         f"{('-' if not math.isfinite(kept) else f'{kept:.0f}%'):>8}{row['object_absrel']:>8.3f}")
    return lines


def mask_lines(quality: dict) -> list[str]:
    """The mirage mask's quality by view: recall and precision on the paintings at the gate's threshold,
    mean ``m`` on them, and mean ``m`` / share above 0.5 on the twins' objects and the flat controls."""
    def cell(value):
        return "-" if value is None or not math.isfinite(value) else f"{value:.3f}"

    lines = ["The mirage mask by view: paintings at its threshold; mean m / share > 0.5",
             f"{'':<8}{'recall':>8}{'precision':>11}{'m, paint':>10}{'twin objects':>18}{'flat controls':>18}"]
    for view, q in quality.items():
        twin = f"{cell(q.get('twin_mean'))} / {cell(q.get('twin_share'))}"
        flat = f"{cell(q.get('flat_mean'))} / {cell(q.get('flat_share'))}"
        lines.append(f"{view:<8}{cell(q.get('recall')):>8}{cell(q.get('precision')):>11}{cell(q.get('paint_mean')):>10}"
                     f"{twin:>18}{flat:>18}")
    return lines


def report_lines(report: dict) -> list[str]:
    """The whole world report (:class:`~mirage_gsd.callbacks.world_report.WorldGroundTruth`'s JSON)."""
    lines: list[str] = []
    if report.get("reference_rows"):
        lines += dcs_lines(report["reference_rows"], report.get("view_size", [])) + [""]
    lines += truth_lines(report)
    if report.get("views"):
        lines += [""] + panel_lines(report["views"])
    if report.get("mask_quality"):
        lines += [""] + mask_lines(report["mask_quality"])
    return lines
