"""``mask-study``: what a mirage mask buys a GSD student on Mirage World's held-out scenes, on both views.

For one GSD checkpoint and one mask, every answer of
:func:`~mirage_gsd.benchmark.world_truth.evaluate_answers` (the teacher, the plain student, the
gated student, detect-and-repair: the teacher with a ring-plane fill in the gate, and both with the
true paint as the gate, the oracles) is scored on the full views and on the crop views (the twins
and flat controls cut with their paintings' boxes): paint drop, two-sided twin energy change,
selectivity with its interval, relief kept, AbsRel on the twins' objects, with DCS / CCS / BG R^2 on
the test instances and each view's share of DCS, and the mask's quality by view.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from mirage_gsd.benchmark.world_truth import BOOTSTRAP_DRAWS, VIEWS, evaluate_answers, held_out_scene_keys
from mirage_gsd.gsd.mask.network import MaskUNet

#: the answers a study scores, in the order its tables list them
ROWS = ("teacher", "student", "gated", "repair", "gated_oracle", "repair_oracle")


def mask_study(world: Path, module, mask: MaskUNet, test_batches, size: tuple[int, int] | None = None,
               draws: int = BOOTSTRAP_DRAWS, limit: int | None = None, views: tuple[str, ...] = VIEWS,
               progress=None) -> dict:
    """The study (module docstring) for a loaded ``GSDModule`` (its student and LoRA-off teacher) and a
    mask; ``progress(what, done, total)`` hears each stage."""
    module.eval()
    mask.eval()
    keys = held_out_scene_keys(Path(world))[:limit]
    gate = mask.gate
    report = evaluate_answers(Path(world), module.teacher, module.student, module.student.output, size, test_batches,
                              gate_map=mask.gate_map, soften=gate.soften, threshold=gate.threshold, keys=keys,
                              views=views, draws=draws, progress=progress)
    report["scenes"] = len(keys)
    report["mask_gate"] = gate.__dict__
    return report


def load_study_inputs(ckpt: Path, mask: Path, world: Path, size: tuple[int, int], stage: str):
    """``(module, mask network, batches)`` for a study of a GSD checkpoint and a mask on the world's
    ``stage`` instances (``"test"`` or ``"validate"``), the views at ``size``; one-line errors name the option."""
    from mirage_gsd.gsd.data.datamodule import MirageDataModule
    from mirage_gsd.gsd.mask.network import load_mask_network
    from mirage_gsd.inference.checkpoint import load_module

    manifest = Path(world) / "instances.jsonl"
    if not manifest.is_file():
        raise ValueError(f"--world: {world} has no instances.jsonl (run `python -m mirage_gsd demo` once)")
    module = load_module(Path(ckpt))
    network = load_mask_network(mask, option="--mask")
    # the world's depth rides along: the ground-truth reference rows and the flat answer's DCS need it
    datamodule = MirageDataModule(manifest=str(manifest), full_size=size, crop_size=size, batch_size=16)
    datamodule.setup(stage)
    batches = datamodule.test_dataloader() if stage == "test" else datamodule.val_dataloader()
    return module, network, batches


def run_mask_study(ckpt: Path, mask: Path, world: Path, size: tuple[int, int], out: Path, draws: int = BOOTSTRAP_DRAWS,
                   limit: int | None = None, progress=None) -> dict:
    """``mask-study``: load the checkpoint's module and the mask, score every answer, write
    ``out/mask_study.{json,md,csv}`` and ``out/mask_study.png``."""
    world = Path(world)
    module, network, batches = load_study_inputs(ckpt, mask, world, size, "test")
    if limit is not None:
        keep = set(held_out_scene_keys(world)[:limit])
        batches = [b for b in batches if any(s in keep for s in b["scene"])]
    report = mask_study(world, module, network, batches, size, draws, limit, progress=progress)
    report["command"] = {"ckpt_path": str(ckpt), "mask": str(mask), "world": str(world), "size": list(size)}
    write_study(report, out)
    return report


# --- tables ------------------------------------------------------------------------------------------

CSV_COLUMNS = ("view", "row", "dcs", "dcs_low", "dcs_high", "ccs", "dcs_t_full", "dcs_t_crop", "bg_r2", "paint_drop_pct",
               "twin_energy_change_pct", "twin_change_low", "twin_change_high", "selectivity_pp", "selectivity_low",
               "selectivity_high", "relief_kept_pct", "object_absrel", "roi_gt_absrel", "mask_recall", "mask_precision",
               "mask_paint_mean", "mask_twin_mean", "mask_twin_share", "mask_flat_mean", "mask_flat_share")


def study_rows(report: dict) -> list[dict]:
    """One dict per (view, answer) with :data:`CSV_COLUMNS`: DCS, CCS and BG R^2 are two-view scores
    (the same on both views' lines), the rest the view's own; the mask's figures are the view's."""
    out = []
    for view, per_view in report["views"].items():
        quality = report.get("mask_quality", {}).get(view, {})
        for row in ROWS:
            if row not in per_view:
                continue
            figures, dcs = per_view[row], report.get("reference_rows", {}).get(row, {})
            sel = figures.get("selectivity", {})
            interval = sel.get("ci95", {})
            nan2 = [math.nan, math.nan]
            out.append({
                "view": view, "row": row, "dcs": dcs.get("dcs", math.nan),
                "dcs_low": dcs.get("ci95", {}).get("dcs", nan2)[0], "dcs_high": dcs.get("ci95", {}).get("dcs", nan2)[1],
                "ccs": dcs.get("ccs", math.nan), "dcs_t_full": dcs.get("t_full", math.nan),
                "dcs_t_crop": dcs.get("t_crop", math.nan), "bg_r2": dcs.get("bg_r2", math.nan),
                "paint_drop_pct": sel.get("paint_energy_drop_pct", math.nan),
                "twin_energy_change_pct": sel.get("twin_energy_change_pct", math.nan),
                "twin_change_low": interval.get("twin_energy_change_pct", nan2)[0],
                "twin_change_high": interval.get("twin_energy_change_pct", nan2)[1],
                "selectivity_pp": sel.get("selectivity_pp", math.nan),
                "selectivity_low": interval.get("selectivity_pp", nan2)[0],
                "selectivity_high": interval.get("selectivity_pp", nan2)[1],
                "relief_kept_pct": figures.get("relief_kept_pct", 100.0 if row == "teacher" else math.nan),
                "object_absrel": figures["object_absrel"], "roi_gt_absrel": figures["roi_gt_absrel"],
                "mask_recall": quality.get("recall", math.nan), "mask_precision": quality.get("precision", math.nan),
                "mask_paint_mean": quality.get("paint_mean", math.nan), "mask_twin_mean": quality.get("twin_mean", math.nan),
                "mask_twin_share": quality.get("twin_share", math.nan), "mask_flat_mean": quality.get("flat_mean", math.nan),
                "mask_flat_share": quality.get("flat_share", math.nan),
            })
    return out


def _signed(value: float, unit: str = "%") -> str:
    return "-" if not math.isfinite(value) else f"{value:+.1f}{unit}"


def study_table(report: dict) -> list[str]:
    """The study as Markdown: one line per (view, answer)."""
    lines = ["| view | answer | DCS [95%] | BG R² | paint drop | twin energy change [95%] | selectivity pp [95%] "
             "| relief kept | object AbsRel |", "|" + "---|" * 9]
    for r in study_rows(report):
        dcs = f"{r['dcs']:.2f} [{r['dcs_low']:.2f}, {r['dcs_high']:.2f}]" if math.isfinite(r["dcs"]) else "-"
        twin = "-" if r["row"] == "teacher" else (f"{_signed(r['twin_energy_change_pct'])} "
                                                 f"[{_signed(r['twin_change_low'], '')}, {_signed(r['twin_change_high'], '')}]")
        sel = "-" if r["row"] == "teacher" else (f"{_signed(r['selectivity_pp'], '')} "
                                                f"[{_signed(r['selectivity_low'], '')}, {_signed(r['selectivity_high'], '')}]")
        kept = f"{r['relief_kept_pct']:.0f}%" if math.isfinite(r["relief_kept_pct"]) else "-"
        paint = "-" if r["row"] == "teacher" else _signed(r["paint_drop_pct"])
        lines.append(f"| {r['view']} | {r['row']} | {dcs} | {r['bg_r2']:.4f} | {paint} | {twin} | {sel} | {kept} "
                     f"| {r['object_absrel']:.3f} |")
    return lines


def study_lines(report: dict) -> list[str]:
    """The study for an 80-column console: the DCS rows, each answer by view, the mask by view."""
    from mirage_gsd.benchmark.world_truth.table import dcs_lines, mask_lines, panel_lines

    lines = dcs_lines(report["reference_rows"], report.get("view_size", [])) if report.get("reference_rows") else []
    lines += ["", *panel_lines(report["views"])]
    if report.get("mask_quality"):
        lines += ["", *mask_lines(report["mask_quality"])]
    return lines


def plot_study(report: dict, out_png: Path) -> Path:
    """Paint drop against the twin energy change of every answer, full views and crops: a selective
    answer sits right (paint flattened) on the zero line (twins kept)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.2, 4.4))
    markers = {"full": "o", "crop": "s"}
    colours = dict(zip(ROWS[1:], ("tab:gray", "tab:blue", "tab:green", "tab:cyan", "tab:olive"), strict=True))
    for r in study_rows(report):
        if r["row"] == "teacher":
            continue
        ax.scatter(r["paint_drop_pct"], r["twin_energy_change_pct"], marker=markers[r["view"]], color=colours[r["row"]],
                   label=f"{r['row']}, {r['view']}", s=40, edgecolors="black", linewidths=0.5)
    ax.axhline(0.0, color="black", lw=0.6)
    ax.axhspan(-10, 10, color="tab:green", alpha=0.08, label="twins within 10%")
    ax.set_xlabel("paint energy drop against the teacher (%)")
    ax.set_ylabel("twin energy change (%)")
    ax.set_title("What the mask buys, by view (o full, s crop)", fontsize=10)
    ax.legend(fontsize=6.5, ncol=2, loc="lower left")
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return Path(out_png)


def write_study(report: dict, out: Path) -> None:
    """``mask_study.json`` (everything), ``.md`` (the table), ``.csv`` (:data:`CSV_COLUMNS`) and ``.png`` under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mask_study.json").write_text(json.dumps(report, indent=1))
    (out / "mask_study.md").write_text("\n".join(study_table(report)) + "\n")
    with (out / "mask_study.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in study_rows(report):
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    plot_study(report, out / "mask_study.png")


__all__ = ["CSV_COLUMNS", "ROWS", "load_study_inputs", "mask_study", "plot_study", "run_mask_study", "study_lines",
           "study_rows", "study_table", "write_study"]
