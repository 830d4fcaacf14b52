"""The probe itself: predict (or reuse from the cache), score and tabulate every model of a models file
on the same instances of a manifest, then write the tables, ``scores.json`` and the figures.

Every model that is not ``predictions`` fills its cache first (:mod:`.cache`), then every model is
scored with :func:`mirage_gsd.benchmark.scoring.score_predictions` against the baseline row.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from mirage_gsd.benchmark.probe.cache import check_cache_meta, expected_files, predict_missing
from mirage_gsd.benchmark.probe.entries import DEFAULT_HOW_TO_MAKE, ModelEntry, read_models
from mirage_gsd.benchmark.probe.errors import ProbeError
from mirage_gsd.benchmark.probe.models import CheckpointLoader, TruthWriter, load_model
from mirage_gsd.benchmark.probe.plots import draw_probe_plots
from mirage_gsd.benchmark.probe.tables import PROBE_KEYS, print_probe_table, write_tables
from mirage_gsd.scenes.protocol import PAPER_VIEW_SIZE

DEFAULT_SIZE = PAPER_VIEW_SIZE  # (H, W): the datamodule's processing size


def run_probe(
    manifest: Path | str,
    models: Path | str,
    out: Path | str,
    split: str = "test",
    root: Path | str | None = None,
    baseline: str | None = None,
    device: str = "cpu",
    size: tuple[int, int] = DEFAULT_SIZE,
    batch_size: int = 8,
    panels: int = 3,
    console=None,
    load_checkpoint: CheckpointLoader | None = None,
    write_truth: TruthWriter | None = None,
    only: Sequence[str] | None = None,
) -> dict:
    """Predict (or reuse), score and tabulate every model of ``models`` on ``manifest``'s ``split``.

    ``root`` is the data root the manifest's paths must lie under (default: its folder).
    ``load_checkpoint`` and ``write_truth`` serve the ``checkpoint`` and ``ground_truth`` kinds
    (:data:`CheckpointLoader`, :data:`TruthWriter`); an entry of a kind without one is refused.
    ``only`` names the entries to run (all by default). A ``predictions`` entry whose folder is
    absent does not stop the others: it is listed under ``not_run`` with what makes its folder.

    Writes ``OUT/table.md``, ``OUT/table.csv`` (:func:`write_tables`), ``OUT/scores.json``,
    ``OUT/second_order_space.png`` and ``OUT/panels/<model>/<id>.png`` (baseline vs that model on
    the first ``panels`` instances) and returns the content of ``OUT/scores.json``: ``{"split", "size",
    "baseline", "instances", "manifest", "models": [{"name", "kind", "spec", "folder", "prediction_size",
    "scores", "n", "skipped", "delta_pct", "paper", "paper_ratio", "per_instance", "skipped_instances"}, ...],
    "not_run": [{"name", "reason", "how_to_make"}, ...]}`` in the YAML's order (``paper``: the entry's
    reported scores in raw units, ``paper_ratio``: measured / paper).
    """
    from rich.console import Console
    from rich.markup import escape

    console = console or Console(stderr=True)
    out = Path(out)
    size = _checked_size(size)
    chosen = _chosen_records(manifest, split, root)
    entries, not_run = _runnable_entries(models, only)
    baseline = _checked_baseline(baseline, entries, models)

    def warn(instance_id: str, reason: str) -> None:
        console.print(f"[yellow]skipped[/yellow] {escape(instance_id)}: {escape(reason)}", highlight=False)

    folders = {e.name: e.path if e.kind == "predictions" else out / "cache" / e.name for e in entries}
    with _progress(console) as progress:
        for entry in entries:
            if entry.kind != "predictions":
                _fill_cache(entry, chosen, folders[entry.name], size, progress, warn, models=models, device=device,
                            batch_size=batch_size, load_checkpoint=load_checkpoint, write_truth=write_truth)
        reports = _score_models(entries, chosen, folders, progress, warn)

    base_scores = reports[baseline].scores
    result: dict[str, Any] = {
        "split": split, "size": list(size), "baseline": baseline, "instances": len(chosen),
        "manifest": str(Path(manifest).resolve()),
        "models": [_model_row(entry, reports[entry.name].to_json(), folders[entry.name], base_scores)
                   for entry in entries],
        "not_run": not_run,
    }
    _write_outputs(result, chosen, folders, out, panels, console)
    return result


# --- the steps of run_probe, in the order it takes them ----------------------------------------


def _checked_size(size: Sequence[int]) -> tuple[int, int]:
    """``size`` as ``(H, W)`` integers, or ``ValueError`` unless both are positive."""
    size = (int(size[0]), int(size[1]))
    if min(size) < 1:
        raise ValueError(f"--size must be two positive integers (H W), got {size}")
    return size


def _chosen_records(manifest: Path | str, split: str | None, root: Path | str | None = None) -> list[dict]:
    """The manifest's records of ``split`` (every record for ``None`` or ``"all"``), its paths under the
    data ``root``; none is an error."""
    from mirage_gsd.scenes.instances import read_manifest

    chosen = [r for r in read_manifest(manifest, root) if split in (None, "all") or r["split"] == split]
    if not chosen:
        raise ProbeError(manifest, f"no instance in split {split!r}")
    return chosen


def _runnable_entries(models: Path | str, only: Sequence[str] | None) -> tuple[list[ModelEntry], list[dict]]:
    """The entries to run, and the ``not_run`` list: ``predictions`` entries whose folder is absent.

    :class:`ProbeError` when nothing is left to run."""
    entries = _chosen_entries(read_models(models), only, models)
    not_run = [{"name": e.name, "reason": f"{e.path} does not exist", "how_to_make": e.how_to_make or DEFAULT_HOW_TO_MAKE}
               for e in entries if e.kind == "predictions" and not e.path.is_dir()]
    entries = [e for e in entries if e.name not in {m["name"] for m in not_run}]
    if not entries:
        raise ProbeError(models, "no model to run: " + "; ".join(f"{m['name']}: {m['reason']}" for m in not_run))
    return entries, not_run


def _chosen_entries(entries: list[ModelEntry], only: Sequence[str] | None, models: Path | str) -> list[ModelEntry]:
    """The entries ``--only`` names, in the list's order; a name not in the list is refused with the closest one."""
    if not only:
        return entries
    import difflib

    names = [e.name for e in entries]
    for name in only:
        if name not in names:
            close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ProbeError(models, f"--only {name!r} is not one of the models{hint}; they are {', '.join(names)}")
    return [e for e in entries if e.name in set(only)]


def _checked_baseline(baseline: str | None, entries: list[ModelEntry], models: Path | str) -> str:
    """The ``--baseline`` row (the first model by default); it must be one of the models that run."""
    baseline = baseline or entries[0].name
    if baseline not in {e.name for e in entries}:
        raise ProbeError(models, f"--baseline {baseline!r} is not one of the models that run "
                                 f"({', '.join(e.name for e in entries)})")
    return baseline


def _progress(console):
    """rich's bars on a terminal; in a log file also a plain line per task at the set interval."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    from mirage_gsd.console import progress_bars

    return progress_bars(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                         prefix="probe:", console=console, transient=False)


def _fill_cache(entry: ModelEntry, records: Sequence[dict], folder: Path, size: tuple[int, int], progress,
                warn: Callable[[str, str], None], *, models: Path | str, device: str, batch_size: int,
                load_checkpoint: CheckpointLoader | None, write_truth: TruthWriter | None) -> None:
    """Predict every file of ``records`` that the entry's cache ``folder`` lacks, on a progress task of its own;
    a complete cache leaves the model unloaded."""
    check_cache_meta(folder, {"model": entry.describe(), "size": list(size)})
    expected = expected_files(records, folder)
    missing = [p for p in expected if not p.exists()]
    task = progress.add_task(f"predict {entry.name}", total=len(expected), completed=len(expected) - len(missing))
    if not missing:
        return

    def saved(count: int) -> None:
        progress.advance(task, count)

    if entry.kind == "ground_truth":  # reference rows: what a perfect (or perfectly flat) model scores
        if write_truth is None:
            raise ProbeError(models, f"model {entry.name!r}: kind 'ground_truth' needs a truth writer "
                                     "(python -m mirage_gsd probe passes Mirage World's)")
        write_truth(records, folder, size, plane=bool(entry.args.get("plane")), on_saved=saved)
        return
    net = load_model(entry, device, load_checkpoint)
    predict_missing(net, records, folder, size, device, batch_size, on_saved=saved, on_skip=warn)


def _score_models(entries: list[ModelEntry], records: Sequence[dict], folders: dict[str, Path], progress,
                  warn: Callable[[str, str], None]) -> dict:
    """Every model's score report by name, each on a progress task of its own."""
    from mirage_gsd.benchmark.scoring import score_predictions

    reports = {}
    for entry in entries:
        task = progress.add_task(f"score {entry.name}", total=len(records))
        reports[entry.name] = score_predictions(
            records, folders[entry.name], split=None, on_skip=warn,
            progress=lambda items, task=task: _advancing(items, progress, task),
        )
    return reports


def _advancing(items: list, progress, task) -> Iterable:
    for item in items:
        yield item
        progress.advance(task)


def _model_row(entry: ModelEntry, report: dict, folder: Path, base_scores: dict) -> dict:
    """One model of ``scores.json`` from its score report (``to_json()``), with the change against the baseline."""
    from mirage_gsd.console import relative_change

    scores = {k: report[k] for k in PROBE_KEYS}
    return {
        "name": entry.name,
        "kind": entry.kind,
        "spec": entry.describe(),
        "folder": str(folder),
        "prediction_size": _size_label(s["crop_size"] for s in report["per_instance"]),
        "scores": scores,
        "n": report["n"],
        "skipped": report["skipped"],
        "delta_pct": {k: relative_change(scores[k], base_scores[k]) for k in PROBE_KEYS},
        "paper": dict(entry.paper),
        "paper_ratio": {k: _paper_ratio(scores[k], value) for k, value in entry.paper.items()},
        "per_instance": report["per_instance"],
        "skipped_instances": report["skipped_instances"],
    }


def _size_label(sizes: Iterable[Sequence[int]]) -> str:
    unique = sorted({tuple(s) for s in sizes})
    if not unique:
        return "-"
    return f"{unique[0][0]}x{unique[0][1]}" if len(unique) == 1 else "mixed"


def _paper_ratio(measured: float, reported: float | None) -> float | None:
    """measured / paper; ``None`` without a paper number, NaN where the ratio is undefined."""
    if reported is None:
        return None
    return measured / reported if reported > 0 and math.isfinite(measured) else float("nan")



def _write_outputs(result: dict, records: Sequence[dict], folders: dict[str, Path], out: Path, panels: int,
                   console) -> None:
    """``scores.json``, the tables and the figures under ``out``; the table also on the terminal (stdout when
    ``console`` is the progress's stderr)."""
    from rich.console import Console

    out.mkdir(parents=True, exist_ok=True)
    (out / "scores.json").write_text(json.dumps(result, indent=1))
    write_tables(result, out)
    print_probe_table(result, Console() if console.stderr else console)
    draw_probe_plots(result, records, folders, out, panels, console)
