"""``mask-views``: mirage-mask designs on both views, several seeds each, and the mask to ship.

A study file (``configs/mask_views.yaml``) names the GSD student the mask gates, the world, the
mask's base config, the seeds and the designs (fit options, or another design's fits looked at with
other ``scales``). For every (design, seed), in ``OUT/<design>/s<seed>/``:

1. ``fit/``: the mask fitted with the design's options (``fit --config CONFIG --seed_everything S``),
   its final checkpoint kept as ``mask/`` (with the design's ``scales``);
2. ``gate/``: ``mask-gate``, the gate chosen for the student on the **validation** scenes (both views);
3. ``study/``: ``mask-study`` with that gate on the held-out scenes (both views, every answer).

Each step is skipped when its output is there, so an interrupted study resumes. Then
``OUT/mask_views.csv`` (one row per design, seed, view and answer), ``OUT/mask_views.md`` and
``OUT/mask_views.json`` (the shipped choice). The shipped (design, seed) is chosen by a rule fixed
before any test figure is read, on the validation figures alone: the highest worse-view ``paint
drop - |twin change|`` of the gate ``mask-gate`` chose, among those whose validation DCS is within
its limit (ties: the lower DCS). ``--ship DIR`` writes that mask (safetensors + config with its
gate) to ``DIR`` with ``mask.json``: the commands that remake it, the rule, every candidate's
validation figures and the shipped mask's test figures by view.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from mirage_gsd.console import say
from mirage_gsd.io import read_json

#: the columns of ``mask_views.csv``
CSV_COLUMNS = ("design", "seed", "view", "row", "shipped", "dcs", "dcs_low", "dcs_high", "bg_r2", "paint_drop_pct",
               "twin_energy_change_pct", "selectivity_pp", "selectivity_low", "selectivity_high", "relief_kept_pct",
               "object_absrel", "mask_recall", "mask_precision", "mask_twin_share")
SHIP_RULE = ("on the validation scenes only: the highest worse-view paint drop - |twin energy change| of the gate "
             "mask-gate chose, among the (design, seed) whose validation DCS is within mask-gate's limit "
             "(twice the flat answer's); ties: the lower DCS")


@dataclass
class MaskViewsOptions:
    """What ``python -m mirage_gsd mask-views`` takes (its ``--help`` says each)."""

    study: Path
    out: Path
    jobs: int = 1
    ship: Path | None = None
    record: Path | None = None


def _log(message: str) -> None:
    say("mask-views", message)


def load_views_study(path: Path) -> dict:
    """A study file: trusted like a YAML config (its ``args`` are LightningCLI options)."""
    import yaml

    study = yaml.safe_load(Path(path).read_text())
    names = [d["name"] for d in study["designs"]]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: design names repeat: {names}")
    for design in study["designs"]:
        parent = design.get("from")
        if parent is not None and parent not in names[: names.index(design["name"])]:
            raise ValueError(f"{path}: design {design['name']!r} reuses {parent!r}, which is not a design listed before it")
        if parent is not None:
            fitted = design_seeds(study, study["designs"][names.index(parent)])
            missing = [s for s in design_seeds(study, design) if s not in fitted]
            if missing:
                raise ValueError(f"{path}: design {design['name']!r} reuses {parent!r} for seeds {missing}, "
                                 f"which {parent!r} is not fitted on")
    return study


def design_seeds(study: dict, design: dict) -> list[int]:
    """The seeds a design is fitted on: its own ``seeds`` where it names them, else the study's."""
    return [int(s) for s in design.get("seeds", study["seeds"])]


def _folder(out: Path, design: str, seed: int) -> Path:
    return Path(out) / design / f"s{seed}"


def fit_command(study: dict, design: dict, seed: int, folder: Path) -> list[str]:
    """The ``fit`` of one (design, seed), as a command line."""
    return ["python", "-m", "mirage_gsd", "fit", "--config", str(study["config"]), f"--seed_everything={seed}",
            f"--trainer.default_root_dir={folder / 'fit'}", *design.get("args", [])]


def _wait_for_running_fit(fit: Path, every: float = 30.0) -> None:
    """Wait while another process fits into ``fit`` (its ``RUNNING`` file names a live process id):
    two studies, or a fit started by hand, never train into one folder at once."""
    marker = fit / "RUNNING"
    while marker.is_file() and not (fit / "FINISHED").is_file():
        try:
            os.kill(int(marker.read_text().split()[0]), 0)
        except (ValueError, IndexError, ProcessLookupError):
            return  # a stale marker: its process is gone
        except PermissionError:
            pass  # alive, someone else's
        time.sleep(every)


def _fit(study: dict, design: dict, seed: int, folder: Path) -> Path:
    """The design's mask for ``seed`` in ``folder/mask`` (fitted first unless done)."""
    from mirage_gsd.gsd.mask.network import load_mask_network, save_mask

    mask = folder / "mask"
    if (mask / "config.json").is_file():
        return mask
    source = _folder(folder.parents[1], design["from"], seed) if design.get("from") else folder
    final = source / "fit" / "checkpoints" / "final.ckpt"
    _wait_for_running_fit(source / "fit")
    if not (source / "fit" / "FINISHED").is_file():
        if design.get("from"):
            raise ValueError(f"{design['name']}: the fit of {design['from']!r} for seed {seed} is not finished")
        (folder / "fit").mkdir(parents=True, exist_ok=True)
        command = [sys.executable, *fit_command(study, design, seed, folder)[1:]]
        (folder / "fit" / "RUNNING").write_text(f"{os.getpid()}\n")
        try:
            with (folder / "fit.log").open("w") as log:
                done = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "COLUMNS": "100"})
        finally:
            (folder / "fit" / "RUNNING").unlink(missing_ok=True)
        if done.returncode != 0:
            raise RuntimeError(f"fit exited {done.returncode}; see {folder / 'fit.log'}")
        (folder / "fit" / "FINISHED").write_text(time.strftime("%Y-%m-%d %H:%M:%S") + "\n")
    network = load_mask_network(final, option="mask-views")
    if design.get("scales"):
        network.scales = tuple(float(s) for s in design["scales"])
    save_mask(network, mask)
    return mask


def run_design_seed(study: dict, design: dict, seed: int, out: Path) -> dict:
    """Fit, gate and study one (design, seed) (module docstring), each step skipped when done."""
    from mirage_gsd.experiments.studies.mask_gate import run_mask_gate
    from mirage_gsd.experiments.studies.mask_study import run_mask_study
    from mirage_gsd.gsd.mask.network import gate_grid

    folder = _folder(out, design["name"], seed)
    folder.mkdir(parents=True, exist_ok=True)
    size, world, ckpt = tuple(study["size"]), Path(study["world"]), Path(study["ckpt_path"])
    mask = _fit(study, design, seed, folder)
    if not (folder / "gate" / "mask_gate.json").is_file():
        grid = study.get("gate_grid")  # a study may narrow the one grid (a quick look; the tests)
        candidates = None if grid is None else gate_grid(**{k: tuple(tuple(v) if isinstance(v, list) else v for v in vs)
                                                              for k, vs in grid.items()})
        run_mask_gate(ckpt, mask, world, size, folder / "gate", candidates=candidates)
    if not (folder / "study" / "mask_study.json").is_file():
        run_mask_study(ckpt, folder / "gate" / "mirage_mask", world, size, folder / "study",
                       draws=int(study.get("draws", 1000)))
    return {"design": design["name"], "seed": seed}


def _job(study: dict, design: dict, seed: int, out: Path) -> str:
    """One (design, seed) in a worker process, its console in ``OUT/<design>/s<seed>/job.log``."""
    folder = _folder(out, design["name"], seed)
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "job.log").open("a", buffering=1) as handle:  # line-buffered: the log shows progress as it comes
        sys.stdout = sys.stderr = handle
        os.environ["COLUMNS"] = "100"
        run_design_seed(study, design, seed, out)
    return f"{design['name']} s{seed}"


def _run_all(study: dict, out: Path, jobs: int) -> list[str]:
    """Every (design, seed) in worker processes (:mod:`mirage_gsd.experiments.studies.jobs`), the base designs
    before the ones that reuse their fits; returns what failed."""
    from mirage_gsd.experiments.studies.jobs import run_in_workers

    phases = ([d for d in study["designs"] if not d.get("from")], [d for d in study["designs"] if d.get("from")])
    tasks = [{f"{d['name']} s{s}": (_job, (study, d, s, out)) for d in phase for s in design_seeds(study, d)}
             for phase in phases]
    return run_in_workers(tasks, max(1, jobs), _log, where=lambda name: f"; see {out}/{name.replace(' s', '/s')}/job.log")


# --- the tables and the shipped mask -----------------------------------------------------------------


def _results(study: dict, out: Path) -> list[dict]:
    """``{design, seed, gate: mask_gate.json, study: mask_study.json}`` of every finished (design, seed)."""
    found = []
    for design in study["designs"]:
        for seed in design_seeds(study, design):
            folder = _folder(out, design["name"], seed)
            gate, report = folder / "gate" / "mask_gate.json", folder / "study" / "mask_study.json"
            if gate.is_file() and report.is_file():
                found.append({"design": design["name"], "seed": seed, "folder": folder,
                              "gate": read_json(gate), "study": read_json(report)})
    return found


def choose_shipped(results: list[dict]) -> dict | None:
    """The (design, seed) :data:`SHIP_RULE` picks from the validation figures of ``mask_gate.json``."""
    def validation(result: dict) -> tuple[bool, float, float]:
        chosen, limit = result["gate"]["chosen"], result["gate"]["max_dcs"]
        within = limit is None or chosen["dcs"] <= limit
        return within, chosen["two_sided_pp"], -chosen["dcs"]

    return max(results, key=validation) if results else None


def csv_rows(results: list[dict], shipped: dict | None) -> list[dict]:
    """:data:`CSV_COLUMNS` rows, each figure read from the study's own ``mask_study.json``."""
    from mirage_gsd.experiments.studies.mask_study import study_rows

    rows = []
    for result in results:
        is_shipped = shipped is not None and (result["design"], result["seed"]) == (shipped["design"], shipped["seed"])
        for row in study_rows(result["study"]):
            rows.append({"design": result["design"], "seed": result["seed"], "shipped": "yes" if is_shipped else "no",
                         **{k: row[k] for k in CSV_COLUMNS if k in row}})
    return rows


def _cell(value, fmt: str = "+.1f", unit: str = "") -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:{fmt}}{unit}"


def summary_lines(rows: list[dict], shipped: dict | None) -> list[str]:
    """Markdown: the gated and repaired rows of every (design, seed) by view, the shipped one marked."""
    lines = ["| design | seed | view | answer | DCS [95%] | BG R² | paint drop | twin energy change | selectivity pp [95%] "
             "| relief kept | object AbsRel | mask recall / precision | twin objects > 0.5 |", "|" + "---|" * 13]
    for r in rows:
        if r["row"] not in ("student", "gated", "repair", "gated_oracle"):
            continue
        mark = " (shipped)" if r["shipped"] == "yes" else ""
        lines.append(
            f"| {r['design']}{mark} | {r['seed']} | {r['view']} | {r['row']} | {_cell(r['dcs'], '.2f')} "
            f"[{_cell(r['dcs_low'], '.2f')}, {_cell(r['dcs_high'], '.2f')}] | {_cell(r['bg_r2'], '.4f')} "
            f"| {_cell(r['paint_drop_pct'], '+.1f', '%')} | {_cell(r['twin_energy_change_pct'], '+.1f', '%')} "
            f"| {_cell(r['selectivity_pp'])} [{_cell(r['selectivity_low'])}, {_cell(r['selectivity_high'])}] "
            f"| {_cell(r['relief_kept_pct'], '.0f', '%')} | {_cell(r['object_absrel'], '.3f')} "
            f"| {_cell(r['mask_recall'], '.3f')} / {_cell(r['mask_precision'], '.3f')} | {_cell(100 * r['mask_twin_share'], '.1f', '%')} |")
    return lines


def write_tables(study: dict, out: Path) -> tuple[list[dict], dict | None]:
    """``mask_views.csv``, ``mask_views.md`` and ``mask_views.json`` under ``out`` from what is finished."""
    results = _results(study, out)
    shipped = choose_shipped(results)
    rows = csv_rows(results, shipped)
    with (Path(out) / "mask_views.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    (Path(out) / "mask_views.md").write_text("\n".join(summary_lines(rows, shipped)) + "\n")
    record = {"rule": SHIP_RULE, "shipped": None if shipped is None else {"design": shipped["design"], "seed": shipped["seed"]},
              "validation": [{"design": r["design"], "seed": r["seed"], "gate": r["gate"]["chosen"]["gate"],
                              "two_sided_pp": r["gate"]["chosen"]["two_sided_pp"], "dcs": r["gate"]["chosen"]["dcs"],
                              "max_dcs": r["gate"]["max_dcs"],
                              **{view: r["gate"]["chosen"][view] for view in ("full", "crop")}} for r in results]}
    (Path(out) / "mask_views.json").write_text(json.dumps(record, indent=1))
    return rows, shipped


def ship_mask(study: dict, shipped: dict, out: Path, target: Path, study_path: Path) -> Path:
    """The shipped (design, seed)'s gated mask into ``target`` with ``mask.json`` (module docstring)."""
    design = next(d for d in study["designs"] if d["name"] == shipped["design"])
    fitted = design.get("from") or design["name"]
    base = next(d for d in study["designs"] if d["name"] == fitted)
    folder = _folder(out, shipped["design"], shipped["seed"])
    target = Path(target)
    target.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", "model.safetensors"):
        shutil.copy2(folder / "gate" / "mirage_mask" / name, target / name)
    report = shipped["study"]
    record = {
        "design": shipped["design"], "seed": shipped["seed"], "rule": SHIP_RULE,
        "commands": [" ".join(fit_command(study, base, shipped["seed"], _folder(out, fitted, shipped["seed"]))),
                     f"python -m mirage_gsd mask-views --study {study_path} --out {out} --ship {target}"],
        "gsd_checkpoint": study["ckpt_path"], "world": study["world"], "view_size": study["size"],
        # what the demo checks before it uses the mask: made for this world (seed, size, generator, scenes)
        "world_summary": read_json(Path(study["world"]) / "world.json"),
        "scales": design.get("scales", [1.0]), "gate": shipped["gate"]["chosen"]["gate"],
        "validation": read_json(Path(out) / "mask_views.json")["validation"],
        "test": {"reference_rows": {k: {f: v.get(f) for f in ("dcs", "ccs", "bg_r2", "t_full", "t_crop")}
                                    for k, v in report["reference_rows"].items()},
                 "views": {view: {row: {"selectivity": figures.get("selectivity"), "relief_kept_pct": figures.get("relief_kept_pct"),
                                        "object_absrel": figures["object_absrel"]}
                                  for row, figures in per_view.items()} for view, per_view in report["views"].items()},
                 "mask_quality": report["mask_quality"]},
    }
    (target / "mask.json").write_text(json.dumps(record, indent=1) + "\n")
    return target


def run_mask_views(options: MaskViewsOptions) -> int:
    study = load_views_study(options.study)
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = sum(len(design_seeds(study, d)) for d in study["designs"])
    _log(f"{len(study['designs'])} designs, {runs} (design, seed) runs in {options.jobs} process(es); "
         f"each job's log in {out}/<design>/s<seed>/job.log")
    failed = _run_all(study, out, options.jobs)
    rows, shipped = write_tables(study, out)
    _log(f"{len(rows)} rows -> {out / 'mask_views.csv'}; shipped by the validation rule: "
         f"{'none' if shipped is None else str(shipped['design']) + ' seed ' + str(shipped['seed'])}")
    if options.ship is not None and shipped is not None:
        _log(f"shipped mask -> {ship_mask(study, shipped, out, options.ship, options.study)}")
    if options.record is not None:
        _log(f"record -> {write_record(study, out, options.record)}")
    return 1 if failed else 0


#: the record's folder of study JSONs, beside its ``mask_views.{csv,md,json}``
RECORD_STUDIES = "mask_views"


def write_record(study: dict, out: Path, record: Path) -> Path:
    """The study's tables and each finished (design, seed)'s own ``mask_study.json`` (as
    ``RECORD_STUDIES/<design>_s<seed>.json``) copied to ``record``: what the CSV's figures come from,
    small enough to keep beside it."""
    record = Path(record)
    (record / RECORD_STUDIES).mkdir(parents=True, exist_ok=True)
    for name in ("mask_views.csv", "mask_views.md", "mask_views.json"):
        shutil.copy2(Path(out) / name, record / name)
    for result in _results(study, out):
        shutil.copy2(result["folder"] / "study" / "mask_study.json",
                     record / RECORD_STUDIES / f"{result['design']}_s{result['seed']}.json")
    return record


__all__ = ["CSV_COLUMNS", "SHIP_RULE", "MaskViewsOptions", "choose_shipped", "csv_rows", "fit_command",
           "load_views_study", "run_design_seed", "run_mask_views", "ship_mask", "write_record", "write_tables"]
