"""``python -m mirage_gsd world-study``: GSD variants on one Mirage World and one teacher, side by side.

A study file (``configs/world_study.yaml``) names a base config and the variants: the paper's
recipe, its no-NKP / no-HKR ablations and each option beyond the paper, every one a list of YAML
overlays. Each variant is fitted for the same ``max_steps``, tested on the held-out world, and its
figures cached in ``OUT/variants/<name>/result.json``: a rerun skips finished variants, so an
interrupted study resumes. The study then writes ``OUT/study.md`` and ``OUT/study.csv`` (one row
per variant under reference rows) and ``OUT/paint_vs_twin.png`` (painting energy drop against
twin energy drop per variant, with the diagonal where a method flattens both alike).

Per variant, :class:`mirage_gsd.callbacks.study_report.StudyReport` (a test-loop callback) adds to the
module's DCS/CCS/BG R^2 table the world's ground truth, selectivity with a 95% bootstrap interval
and the share of DCS on the ROI's border band. Heavy imports wait for the handler (fast ``--help``).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from mirage_gsd.console import format_change, format_score, say
from mirage_gsd.threads import aten_convolutions


def _log(message: str) -> None:
    say("world-study", message)


# --- running the variants --------------------------------------------------------------------


def load_study(path: Path) -> dict:
    """A study file: trusted like a YAML config, not data. Its variants are LightningCLI options
    (``class_path`` entries included) that jsonargparse imports and builds: run only a study you
    have read, as a script."""
    import yaml

    study = yaml.safe_load(Path(path).read_text())
    names = [v["name"] for v in study["variants"]]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: variant names repeat: {names}")
    check_val_every(study, study["max_steps"], path)
    return study


def check_val_every(study: dict, max_steps: int, where: object = "study") -> None:
    """A study's ``val_every`` (validation every N optimizer steps, across epochs) must divide its step
    budget: steps after the last validation are trained but never scored (no checkpoint can hold them)."""
    every = study.get("val_every")
    if every is not None and (int(every) <= 0 or max_steps % int(every)):
        raise ValueError(f"{where}: val_every {every} must be a positive divisor of max_steps {max_steps}, "
                         "or the steps after the last validation are trained and never scored")


def budget_args(study: dict, max_steps: int) -> list[str]:
    """The trainer's step budget for a variant, with validation every ``val_every`` steps when the study sets it.

    Without ``val_every`` the variant validates once an epoch (the base config's), so with an epoch of
    77 steps a 200-step budget trains steps 155-200 that no validation sees (the first study's 'best val'
    column: 77, 154, 155)."""
    args = [f"--trainer.max_steps={max_steps}", "--trainer.max_epochs=-1"]
    every = study.get("val_every")
    if every is not None:
        check_val_every(study, max_steps)
        args += [f"--trainer.val_check_interval={int(every)}", "--trainer.check_val_every_n_epoch=null"]
    return args


def _steps_of(folder: Path) -> int:
    """The optimizer steps the variant's fit took, as the trainer counted them (``global_step`` of
    its ``checkpoints/final.ckpt``; logged rows missed the steps between two log points)."""
    from mirage_gsd.io import read_checkpoint

    final = folder / "checkpoints" / "final.ckpt"
    return int(read_checkpoint(final).get("global_step", 0)) if final.is_file() else 0


def _step_of_checkpoint(path: Path, last: int) -> int:
    """The training step a checkpoint was saved at (``gsd-epoch=0-step=77.ckpt`` -> 77; final/last -> ``last``)."""
    import re

    match = re.search(r"step=(\d+)", path.name)
    return int(match.group(1)) if match else last


def variant_fingerprint(variant: dict, study: dict, max_steps: int, inputs: tuple[Path, ...] = ()) -> str:
    """What a cached variant was made from: its config files' bytes, extra arguments, step budget and
    ``inputs`` (files such as the teacher's weights and the world's summary; missing ones are skipped)."""
    digest = hashlib.sha1()
    for path in [study["base"], *variant.get("configs", []), *(p for p in inputs if Path(p).is_file())]:
        digest.update(Path(path).read_bytes())
    budget = {"args": variant.get("args", []), "max_steps": max_steps}
    if study.get("val_every") is not None:  # the first study's fingerprints stay as they were
        budget["val_every"] = study["val_every"]
    digest.update(json.dumps(budget).encode())
    return digest.hexdigest()[:16]


@dataclass
class StudyOptions:
    """What ``python -m mirage_gsd world-study`` takes (its ``--help`` says each)."""

    study: Path = Path("configs/world_study.yaml")
    out: Path = Path("runs/world_study")
    world: Path = Path("data/world")
    teacher: Path = Path("data/world_teacher")
    max_steps: int | None = None
    only: list[str] | None = None
    jobs: int = 1


def _inputs(options) -> tuple[Path, ...]:
    # a teacher replaced on disk (or another world) makes every cached variant stale
    teacher = getattr(options, "teacher", None)
    return (Path(options.world) / "world.json", *((teacher / "model.safetensors", teacher / "config.json") if teacher else ()))


def _cached(path: Path, fingerprint: str) -> dict | None:
    """The JSON at ``path`` if it was made from ``fingerprint`` (a config edited since is run again)."""
    from mirage_gsd.io import read_json

    if not path.exists():
        return None
    cached = read_json(path)
    return cached if cached.get("fingerprint") == fingerprint else None


def run_variant(variant: dict, study: dict, options, paths: list[str]) -> dict:
    """Fit and test one variant in ``OUT/variants/<name>`` unless its ``result.json`` is there."""
    from mirage_gsd.experiments.lightning.cli import run_lightning_cli
    from mirage_gsd.experiments.lightning.run_folder import best_checkpoint
    from mirage_gsd.io import read_json

    folder = options.out / "variants" / variant["name"]
    result_path, fit_path = folder / "result.json", folder / "fit.json"
    max_steps = options.max_steps or study["max_steps"]
    fingerprint = variant_fingerprint(variant, study, max_steps, _inputs(options))
    result = _cached(result_path, fingerprint)
    if result is not None:
        return result
    configs = [arg for path in [study["base"], *variant.get("configs", [])] for arg in ("--config", str(path))]
    start = time.perf_counter()
    fit = _cached(fit_path, fingerprint)
    if fit is None:  # a fit that did not finish (or an edited config) starts over; a finished one is only tested
        shutil.rmtree(folder, ignore_errors=True)
        budget = [*budget_args(study, max_steps), f"--trainer.default_root_dir={folder}", *variant.get("args", [])]
        run_lightning_cli(["fit", *configs, *paths, *budget, "--overwrite_run=true"])  # a stale variant is refitted
        fit = {"fit_s": round(time.perf_counter() - start, 1), "fingerprint": fingerprint}
        fit_path.write_text(json.dumps(fit))
    fit_s = fit["fit_s"]
    test_start = time.perf_counter()
    report = ("--trainer.callbacks+={'class_path': 'mirage_gsd.callbacks.study_report.StudyReport', "
              f"'init_args': {{'world': '{options.world}', 'out': '{folder}'}}}}")
    # the variant's own arguments again: the checkpoint refuses a test config that differs from its fit
    tested = best_checkpoint(folder)  # the best validation checkpoint, as the demo tests
    run_lightning_cli(["test", *configs, *paths, f"--trainer.default_root_dir={folder}", *variant.get("args", []), report,
                       f"--ckpt_path={tested}"])
    result = read_json(folder / "study_test.json")
    test_s = round(time.perf_counter() - test_start, 1)
    steps = _steps_of(folder)
    result.update(name=variant["name"], note=variant.get("note", ""), steps=steps, fit_s=fit_s,
                  tested_checkpoint=tested.name, tested_step=_step_of_checkpoint(tested, steps),
                  test_s=test_s, wall_s=round(fit_s + test_s, 1), fingerprint=fingerprint)
    result_path.write_text(json.dumps(result, indent=1))
    return result


def _run_job(variant: dict, study: dict, options, paths: list[str]) -> str:
    """One variant in a worker process, its console output in ``OUT/variants/<name>.log``."""
    log = options.out / "variants" / f"{variant['name']}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w", buffering=1) as handle:  # line-buffered: the log shows progress as it comes
        sys.stdout = sys.stderr = handle
        os.environ["COLUMNS"] = "100"
        run_variant(variant, study, options, paths)
    return variant["name"]


def run_variants_in_parallel(todo: list[dict], study: dict, options, paths: list[str], jobs: int, start: float,
                             job=_run_job) -> list[str]:
    """Fit and test ``todo`` in ``jobs`` worker processes (:mod:`mirage_gsd.experiments.studies.jobs`; each
    variant still cached on its own); a variant that fails is named and left out, the others go on.
    Returns the names that failed."""
    from mirage_gsd.experiments.studies.jobs import run_in_workers

    _log(f"logs in {options.out / 'variants'}")
    return run_in_workers([{v["name"]: (job, (v, study, options, paths)) for v in todo}], jobs, _log,
                          where=lambda name: f"; see {options.out / 'variants' / (name + '.log')}")


# --- the table and the figure ------------------------------------------------------------------


COLUMNS = ("variant", "steps", "wall min", "DCS", "DCS chg", "CCS x1e-4", "CCS chg", "BG R²", "ROI GT AbsRel chg",
           "real AbsRel chg", "object AbsRel chg", "relief kept", "paint drop", "twin drop", "selectivity pp [95%]",
           "DCS band share", "feature gap S / T (kept)")


def _feature_gap_cell(result: dict) -> str:
    """The student's and the teacher's relative painting-vs-twin feature gap and the share of the
    teacher's gap the student keeps (:func:`mirage_gsd.gsd.selective.feature_gap_rows`)."""
    gap = result.get("feature_gap")
    if not gap:
        return "-"
    return f"{100 * gap['student']['relative']:.1f}% / {100 * gap['teacher']['relative']:.1f}% ({100 * gap['kept']:.0f}%)"


def _row(result: dict) -> list[str]:
    table, world, sel = result["mirage"], result["world"], result["selectivity"]
    s, change = table["student"], table["delta_pct"]

    def world_change(key):  # painted-object AbsRel and relief come with the world report (experiments/world_report.py)
        if key not in world["teacher"]:
            return float("nan")
        return 100.0 * (world["student"][key] - world["teacher"][key]) / world["teacher"][key]

    relief = 100.0 + world_change("relief_gain")  # the student's relief gain on twins as a share of the teacher's

    low, high = sel["selectivity_ci95"]
    band = result["border_band"].get("student", {}).get("band_share", float("nan"))
    steps = str(result["steps"])
    if result.get("tested_step", result["steps"]) != result["steps"]:
        steps += f" (best val: {result['tested_step']})"
    return [result["name"], steps, f"{result['wall_s'] / 60:.1f}", format_score("dcs", s["dcs"]),
            format_change(change["dcs"]), format_score("ccs", s["ccs"]), format_change(change["ccs"]),
            format_score("bg_r2", s["bg_r2"]), format_change(world_change("roi_gt_absrel")),
            format_change(world_change("real_absrel")), format_change(world_change("object_absrel")),
            f"{relief:.0f}%" if math.isfinite(relief) else "-", f"{sel['paint_drop_pct']:+.1f}%", f"{sel['twin_drop_pct']:+.1f}%",
            f"{sel['selectivity_pp']:+.1f} [{low:+.1f}, {high:+.1f}]", f"{100 * band:.0f}%", _feature_gap_cell(result)]


REFERENCE_ROWS = (("tilted_plane", "ref: a tilted plane (the metric's floor)"), ("ground_truth", "ref: ground truth"),
                  ("ground_truth_plane", "ref: ground truth, ROI = plane (flat answer)"))


def _reference_rows(result: dict) -> list[list[str]]:
    """The world report's DCS/CCS reference rows (as the demo prints them), then the teacher."""
    rows = []
    refs, band = result.get("reference_rows", {}), result["border_band"]
    for who, label in REFERENCE_ROWS:
        if who in refs:
            low, high = refs[who]["ci95"]["dcs"]
            rows.append([label, "", "", f"{format_score('dcs', refs[who]['dcs'])} [{low:.2f}, {high:.2f}]", "",
                         format_score("ccs", refs[who]["ccs"]), *[""] * (len(COLUMNS) - 6)])
    if "teacher" in band:
        teacher = result["mirage"]["teacher"]
        rows.append(["ref: teacher", "", "", format_score("dcs", teacher["dcs"]), "", format_score("ccs", teacher["ccs"]),
                     *[""] * (len(COLUMNS) - 8), f"{100 * band['teacher']['band_share']:.0f}%",
                     f"{100 * gap['teacher']['relative']:.1f}%" if (gap := result.get("feature_gap")) else ""])
    return rows


def write_table(results: list[dict], out: Path) -> tuple[Path, Path]:
    rows = _reference_rows(results[0]) + [_row(r) for r in results]
    csv_path, md_path = out / "study.csv", out / "study.md"
    with csv_path.open("w", newline="") as handle:
        csv.writer(handle).writerows([COLUMNS, *rows])
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    n = results[0]["selectivity"]["scenes"]
    size = results[0]["mirage"].get("prediction_size")
    lines += ["", f"Held-out world: {n} scenes (selectivity, AbsRel), {results[0]['mirage']['student']['n']} instances "
              f"(DCS/CCS) at {size}; 'steps': trained, and the step of the checkpoint scored (the best validation DCS, "
              f"as the demo tests) where it is another; changes are against the teacher; 'DCS band share' is the part of the student's t "
              f"(top-10% sum) on the ROI's {results[0]['border_band_px']}-px border band; 'relief kept': the student's relief "
              "gain on the twins over the teacher's; 'object AbsRel': on the twins' painted-object pixels; 'feature gap': "
              "mean ROI distance between a painting's and its twin's features at the backbone's probe features (the DPT "
              "head's first convolution) over the twin's feature norm, student / teacher, and the share of the teacher's "
              "gap the student keeps; selectivity interval: "
              f"{results[0]['selectivity']['draws']} bootstrap draws "
              "over scenes."]
    md_path.write_text("\n".join(lines) + "\n")
    return md_path, csv_path


#: the console table's columns (the CSV and the Markdown table keep all of COLUMNS)
CONSOLE_COLUMNS = ("variant", "ckpt", "DCS (chg)", "CCS chg", "BG R²", "selectivity [95%]")


def console_table(results: list[dict], width: int = 80) -> list[str]:
    """The key columns of the study as lines of at most ``width`` characters: the variant, the step
    of the checkpoint tested, DCS with its change, CCS change, BG R^2 and selectivity with its
    interval (each against the teacher, named in the first line). A name too long for the width is
    cut with an ellipsis; the CSV and the Markdown table keep every column and the full names."""
    teacher = results[0]["mirage"]["teacher"]
    header = [f"{len(results)} variants, changes against the teacher (DCS {format_score('dcs', teacher['dcs'])}, "
              f"CCS x1e-4 {format_score('ccs', teacher['ccs'])})",
              "ckpt: the step tested; selectivity in pp; study.md and study.csv hold every column"]
    rows = []
    for result in results:
        table, sel = result["mirage"], result["selectivity"]
        low, high = sel["selectivity_ci95"]
        rows.append([result["name"], str(result.get("tested_step", result["steps"])),
                     f"{format_score('dcs', table['student']['dcs'])} ({format_change(table['delta_pct']['dcs'])})",
                     format_change(table["delta_pct"]["ccs"]), format_score("bg_r2", table["student"]["bg_r2"]),
                     f"{sel['selectivity_pp']:+.1f} [{low:+.1f},{high:+.1f}]"])
    widths = [max(len(row[k]) for row in [list(CONSOLE_COLUMNS), *rows]) for k in range(len(CONSOLE_COLUMNS))]
    rest = sum(widths[1:]) + 2 * (len(widths) - 1)
    widths[0] = max(len(CONSOLE_COLUMNS[0]), min(widths[0], width - rest))

    def line(cells: list[str]) -> str:
        name = cells[0] if len(cells[0]) <= widths[0] else cells[0][: widths[0] - 1] + "\u2026"
        right = (f"{c:>{w}}" for c, w in zip(cells[1:], widths[1:], strict=True))
        return "  ".join([f"{name:<{widths[0]}}", *right]).rstrip()

    return [*(text[:width] for text in header), line(list(CONSOLE_COLUMNS)), *map(line, rows)]


def plot_paint_vs_twin(results: list[dict], out_png: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 5.0))
    drops = [(r["selectivity"]["twin_drop_pct"], r["selectivity"]["paint_drop_pct"]) for r in results]
    low = min(0.0, *(min(d) for d in drops)) - 5
    high = max(100.0, *(max(d) for d in drops)) + 5
    ax.plot([low, high], [low, high], color="grey", linestyle="--", linewidth=1, label="paint drop = twin drop")
    markers = "osD^vP*Xh<>p"
    for k, (result, (twin, paint)) in enumerate(zip(results, drops, strict=True)):  # a legend: close variants overlap
        ax.scatter(twin, paint, s=36, marker=markers[k % len(markers)], label=result["name"])
    ax.set_xlim(low, high)
    ax.set_ylim(low, high)
    ax.set_xlabel("ROI energy drop on real twins (%)")
    ax.set_ylabel("ROI energy drop on paintings (%)")
    ax.set_title("Selective = above the diagonal")
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png


# --- command line ----------------------------------------------------------------------------


@aten_convolutions  # as the demo
def run_world_study(options: StudyOptions) -> int:
    from mirage_gsd.experiments.pipelines.demo import (
        ensure_manifest,
        ensure_teacher,
        ensure_train_twins,
        ensure_world,
        world_run_args,
    )

    study = load_study(options.study)
    manifest, twins, teacher = options.world / "instances.jsonl", options.world / "train_twins", options.teacher
    if not (manifest.exists() and twins.exists() and (teacher / "config.json").exists()):  # the demo's steps, as needed
        summary = ensure_world(options.world, 600, 0, 2)
        manifest, twins = ensure_manifest(options.world), ensure_train_twins(options.world)
        teacher = ensure_teacher(options.world, summary, options.teacher, 1200, False)
    options.teacher = teacher  # the teacher really used: its weights are part of every variant's fingerprint
    variants = [v for v in study["variants"] if options.only is None or v["name"] in options.only]
    paths = [p for p in world_run_args(options.world, manifest, twins, teacher, options.out)
             if not p.startswith("--trainer.default_root_dir")]  # each variant sets its own
    start = time.perf_counter()
    max_steps, inputs = options.max_steps or study["max_steps"], _inputs(options)
    fingerprints = {v["name"]: variant_fingerprint(v, study, max_steps, inputs) for v in study["variants"]}

    def cached(variant: dict) -> dict | None:
        return _cached(options.out / "variants" / variant["name"] / "result.json", fingerprints[variant["name"]])

    todo = [v for v in variants if cached(v) is None]
    _log(f"{len(variants) - len(todo)} of {len(variants)} variants cached")
    jobs = max(1, min(options.jobs, len(todo)))
    failed = run_variants_in_parallel(todo, study, options, paths, jobs, start) if jobs > 1 else []
    for k, variant in enumerate(todo if jobs == 1 else [], 1):
        _log(f"[{k}/{len(todo)}] {variant['name']}: fit + test ({time.perf_counter() - start:.0f} s so far)")
        run_variant(variant, study, options, paths)
    # every cached variant of the study made from its current configs, in the study's order
    results = [r for r in map(cached, study["variants"]) if r is not None]
    if not results:
        _log("no variant finished; nothing to tabulate")
        return 1
    md_path, csv_path = write_table(results, options.out)
    plot_paint_vs_twin(results, options.out / "paint_vs_twin.png")
    print("\n".join(console_table(results)))
    _log(f"{len(results)} variants in {time.perf_counter() - start:.0f} s -> {md_path}, {csv_path}"
         + (f"; failed: {', '.join(failed)} (rerun to resume them)" if failed else ""))
    return 1 if failed else 0
