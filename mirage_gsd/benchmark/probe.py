"""Probe several models on the same 3D-Mirage instances in one run (the ``probe`` and ``plot`` commands).

``models.yaml`` is a list of entries, each ``{name, kind, ...}``::

    - {name: dav2-small, kind: plugin, backbone: dpt_dinov2, args: {pretrained: /weights/dav2-s}}
    - {name: gsd-merged, kind: export, path: runs/export}           # backbone: dpt_dinov2 by default
    - {name: gsd-lora, kind: checkpoint, path: runs/checkpoints/final.ckpt, who: student}
    - {name: depthpro, kind: predictions, path: preds/depthpro}      # full/<scene>.npy, crop/<id>.npy
    - {name: truth-plane, kind: ground_truth, args: {plane: true}}    # Mirage World reference rows

Any entry may carry the paper's reported scores, ``paper_dcs`` and ``paper_ccs`` (CCS in the unit
the paper and ``table.md`` print it, x1e-4; ``table.csv`` and ``scores.json`` hold it raw, like the
measured CCS); the tables then show them beside the measured ones with the ratio measured / paper,
which means something only at the paper's prediction size (``--size``).

Relative paths are read from the YAML's folder. Every model that is not ``predictions`` predicts
the full view and the crop view of every instance, rendered like the datamodule renders them
(:class:`mirage_gsd.scenes.views.ViewRenderer`: the whole image and the ORIGINAL image's crop
box, each resized to ``--size``), into ``OUT/cache/<name>/`` in the score layout. That folder is the
cache: a file already there is not recomputed, and a model whose cache is complete is not even
loaded, so an interrupted probe resumes. Then every model is scored with
:func:`mirage_gsd.benchmark.scoring.score_predictions` and the run writes

- ``OUT/table.md`` / ``OUT/table.csv``: one row per model, the six scores, ``n`` and the relative
  change (%) of each score against the ``--baseline`` row (default: the first model); with paper
  numbers, the paper's DCS / CCS and measured / paper;
- ``OUT/scores.json``: the same with every per-instance value and every skipped instance;
- ``OUT/second_order_space.png`` and ``OUT/panels/<model>/<id>.png`` (baseline vs that model on the
  first ``--panels`` instances of the split).

Heavy imports (torch, the backbones, matplotlib) happen inside the functions that need them so
that ``python -m mirage_gsd --help`` stays fast.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from mirage_gsd.scenes.protocol import PAPER_VIEW_SIZE

PROBE_KEYS = ("d_cluster", "d_avg", "dcs", "D_cluster", "D_avg", "ccs")
DEFAULT_SIZE = PAPER_VIEW_SIZE  # (H, W): the datamodule's processing size
DEFAULT_EXPORT_BACKBONE = "dpt_dinov2"
CACHE_META = "probe.json"
#: optional reported scores an entry may carry (YAML key -> score key); CCS is given x1e-4, as printed
PAPER_KEYS = {"paper_dcs": "dcs", "paper_ccs": "ccs"}
MODEL_SEED = 0  # random-init weights are drawn from this seed (see load_model)


class ProbeError(ValueError):
    """A probe input that cannot be used; ``str(err)`` is ``"<file>: <problem>"``."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")


# --- models.yaml -----------------------------------------------------------------------------

#: a model's name names its cache folder
SAFE_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"


def _entry_schemas() -> dict[str, type]:
    """One dataclass per ``kind``: jsonargparse checks keys, types and required fields against it.

    Made here, with type objects rather than annotations, so that jsonargparse is imported only
    when a models.yaml is read."""
    from dataclasses import make_dataclass
    from typing import Literal, Optional

    from jsonargparse.typing import restricted_string_type

    name = ("name", restricted_string_type("FileNameSafe", SAFE_NAME))
    args = ("args", dict, field(default_factory=dict))
    fields = {
        "plugin": [name, ("backbone", str), args],
        "export": [name, ("path", Optional[str], field(default=None)),
                   ("backbone", str, field(default=DEFAULT_EXPORT_BACKBONE)), args],
        "checkpoint": [name, ("path", str), ("who", Literal["student", "teacher"], field(default="student")), args],
        "predictions": [name, ("path", str)],
        "ground_truth": [name, args],  # a Mirage World's true disparity; args {plane: true} flattens each ROI
    }
    return {kind: make_dataclass(f"{kind.title()}Entry", [items[0], ("kind", Literal[kind]), *items[1:]])
            for kind, items in fields.items()}


def _validated(schema: type, raw: dict) -> dict:
    """``raw`` checked against ``schema`` by jsonargparse, defaults filled; ``ValueError`` in one line."""
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(schema, "entry")
    try:
        parsed = parser.parse_object({"entry": raw})
    except Exception as err:  # noqa: BLE001 - jsonargparse raises its ArgumentError (an argparse subclass)
        raise ValueError(" ".join(str(err).replace("entry.", "").split())) from None
    return dict(vars(parsed.entry))


@dataclass(frozen=True)
class ModelEntry:
    """One row of the probe: how to get a model's predictions."""

    name: str
    kind: str
    backbone: str | None = None
    args: dict = field(default_factory=dict)
    path: Path | None = None
    who: str = "student"
    #: the paper's reported scores by score key (``"dcs"``, ``"ccs"``), in raw units like the measured ones
    paper: dict = field(default_factory=dict)

    def describe(self) -> dict:
        """JSON-able description (kept in the cache to catch a changed entry under the same name;
        paper numbers are left out: they do not change the predictions)."""
        out: dict[str, Any] = {"name": self.name, "kind": self.kind}
        if self.backbone is not None:
            out["backbone"] = self.backbone
        if self.args:
            out["args"] = {k: str(v) if isinstance(v, Path) else v for k, v in self.args.items()}
        if self.path is not None:
            out["path"] = str(self.path)
        if self.kind == "checkpoint":
            out["who"] = self.who
        return out


def _resolve(folder: Path, value: Any) -> Any:
    """A relative path that exists beside the YAML, made absolute; anything else (a hub id) as is."""
    if isinstance(value, str) and value and not Path(value).is_absolute() and (folder / value).exists():
        return str((folder / value).resolve())
    return value


def _paper_numbers(raw: dict) -> dict:
    """``paper_dcs`` / ``paper_ccs`` of an entry as ``{"dcs": ..., "ccs": ...}`` in raw units;
    ``ValueError`` naming the key unless each is a finite number >= 0 (a YAML number, not a string)."""
    from mirage_gsd.console import SCALE, SCALED_KEYS

    paper = {}
    for key, score in PAPER_KEYS.items():
        if key not in raw:
            continue
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            unit = " x1e-4, as the paper prints it" if score in SCALED_KEYS else ""
            raise ValueError(f"{key} must be a finite number >= 0 (the paper's {score.upper()}{unit}), got {value!r}")
        paper[score] = float(value) / SCALE if score in SCALED_KEYS else float(value)
    return paper


def read_models(path: Path | str) -> list[ModelEntry]:
    """Parse ``models.yaml``: a list of entries (or ``{models: [...]}``); errors name the file and entry.

    The file is data (``yaml.safe_load``): a ``kind`` is one of the schemas below and a
    ``backbone`` a name that later resolves only through :mod:`mirage_gsd.registry` (installed
    plugins); no string in it is imported. A checkpoint entry's file is read by the
    :data:`CheckpointLoader` the command passes in (the project's one checkpoint loader, which
    treats the file as data too)."""
    import yaml

    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ProbeError(path, "models file not found") from None
    except yaml.YAMLError as err:
        raise ProbeError(path, f"not valid YAML ({err})") from None
    if isinstance(document, dict) and "models" in document:
        document = document["models"]
    if not isinstance(document, list) or not document:
        raise ProbeError(path, "expected a non-empty list of models ({name, kind, ...})")
    folder = path.resolve().parent
    entries: list[ModelEntry] = []
    schemas = _entry_schemas()
    for index, raw in enumerate(document):
        where = f"entry {index}"
        if not isinstance(raw, dict):
            raise ProbeError(path, f"{where}: expected a mapping, got {type(raw).__name__}")
        if isinstance(raw.get("name"), str):
            where = f"entry {index} ({raw['name']})"
        kind = raw.get("kind")
        if kind not in schemas:
            raise ProbeError(path, f"{where}: unknown kind {kind!r}; expected one of {', '.join(schemas)}")
        try:
            paper = _paper_numbers(raw)
            checked = _validated(schemas[kind], {key: value for key, value in raw.items() if key not in PAPER_KEYS})
        except ValueError as err:
            raise ProbeError(path, f"{where}: {err}") from None
        name, args = checked["name"], checked.get("args") or {}
        args = {key: _resolve(folder, value) if key == "pretrained" else value for key, value in args.items()}
        model_path = checked.get("path")
        if model_path is not None:
            model_path = Path(model_path) if Path(model_path).is_absolute() else (folder / model_path).resolve()
        backbone = checked.get("backbone")
        who = checked.get("who", "student")
        if kind == "export":
            if model_path is not None:
                args = {**args, "pretrained": str(model_path)}
            if not args.get("pretrained"):
                raise ProbeError(path, f"{where}: an export needs 'path' (the merged export folder)")
        if kind in ("checkpoint", "predictions"):
            if model_path is None:
                raise ProbeError(path, f"{where}: kind {kind!r} needs 'path'")
            if not model_path.exists():
                raise ProbeError(path, f"{where}: {model_path} does not exist")
        if any(e.name == name for e in entries):
            raise ProbeError(path, f"{where}: the name {name!r} is used twice (it names the cache folder)")
        entries.append(ModelEntry(name, kind, backbone, args, model_path, who, paper))
    return entries


# --- models ----------------------------------------------------------------------------------


#: builds the network of a ``kind: checkpoint`` entry: ``(entry, device) -> network``. A GSD
#: checkpoint needs the taming method's module, which lives above the benchmark: the caller passes
#: it (``python -m mirage_gsd probe`` passes :func:`mirage_gsd.inference.checkpoint.checkpoint_network`).
CheckpointLoader = Callable[["ModelEntry", str], Any]
#: writes a ``kind: ground_truth`` entry's predictions: ``(records, folder, size, plane, on_saved)``
#: (Mirage World's reference rows: :func:`mirage_gsd.callbacks.world_report.write_truth_predictions`)
TruthWriter = Callable[..., None]


def load_model(entry: ModelEntry, device: str = "cpu", load_checkpoint: CheckpointLoader | None = None):
    """The entry's network on ``device`` in eval mode: ``images (B, 3, H, W) in [0, 1] -> (B, 1, h, w)``;
    a checkpoint entry is built by ``load_checkpoint`` (see :data:`CheckpointLoader`).

    Built under ``torch.manual_seed(MODEL_SEED)`` inside a forked RNG: a randomly initialized
    model (a tiny plugin, a checkpoint's random base) is the same on every load, so a resumed
    cache stays consistent, and the caller's RNG state is left alone.
    """
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(MODEL_SEED)
        if entry.kind in ("plugin", "export"):
            from mirage_gsd.registry import create_backbone

            try:
                net = create_backbone(entry.backbone, **entry.args)
            except (OSError, KeyError, TypeError, ValueError) as err:
                source = entry.args.get("pretrained") or entry.backbone
                raise ProbeError(source, f"cannot build model {entry.name!r} ({type(err).__name__}: {err})") from None
            return net.to(device).eval()
        if entry.kind == "checkpoint":
            if load_checkpoint is None:
                raise ProbeError(entry.path, f"model {entry.name!r}: kind 'checkpoint' needs a checkpoint loader "
                                             "(python -m mirage_gsd probe passes one)")
            return load_checkpoint(entry, device)
    raise ValueError(f"model {entry.name!r} of kind {entry.kind!r} has no network to load")


# --- cache -----------------------------------------------------------------------------------


def expected_files(records: Sequence[dict], folder: Path) -> list[Path]:
    """Every prediction file the score layout needs for ``records``: full/<scene>.npy, crop/<id>.npy."""
    scenes = dict.fromkeys(r["scene"] for r in records)
    return [folder / "full" / f"{s}.npy" for s in scenes] + [folder / "crop" / f"{r['id']}.npy" for r in records]


def _check_cache_meta(folder: Path, meta: dict) -> None:
    path = folder / CACHE_META
    if path.exists():
        try:
            saved = json.loads(path.read_text())
        except json.JSONDecodeError:
            saved = None
        if saved != meta:
            raise ProbeError(path, f"this cache was made by {saved}, this run asks {meta}; "
                                   f"delete {folder} or pick another --out")
    else:
        folder.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(meta, indent=1))


def _save_atomic(path: Path, array: np.ndarray) -> None:
    # write then rename, so an interrupted run never leaves half a file that counts as done
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    with open(partial, "wb") as handle:
        np.save(handle, array)
    os.replace(partial, path)


def predict_missing(
    net,
    records: Sequence[dict],
    folder: Path,
    size: tuple[int, int],
    device: str = "cpu",
    batch_size: int = 8,
    on_saved: Callable[[int], None] | None = None,
    on_skip: Callable[[str, str], None] | None = None,
) -> int:
    """Predict and save every view of ``records`` whose file is missing under ``folder``; returns the count.

    Views are rendered from the original pixels by the benchmark's :class:`~mirage_gsd.scenes.views.ViewRenderer`
    (``full_size = crop_size = size``); predictions are saved as float32 (h, w).
    """
    import torch

    from mirage_gsd.io import load_image
    from mirage_gsd.scenes.annotations import AnnotationError, load_scene
    from mirage_gsd.scenes.views import ViewRenderer

    renderer = ViewRenderer(full_size=size, crop_size=size)
    pending: list[tuple[Path, torch.Tensor]] = []  # (file, rendered view (3, H, W))
    written = 0

    def flush() -> None:
        nonlocal written
        if not pending:
            return
        with torch.no_grad():  # not inference_mode: a model's cached tensors must stay usable by a later fit
            out = net(torch.stack([view for _, view in pending]).to(device))
        if out.ndim != 4 or out.shape[1] != 1:
            raise ValueError(f"model output must be (B, 1, h, w), got {tuple(out.shape)}")
        for (path, _), prediction in zip(pending, out[:, 0].float().cpu().numpy()):
            _save_atomic(path, prediction)
        written += len(pending)
        if on_saved is not None:
            on_saved(len(pending))
        pending.clear()

    by_scene: dict[str, list[dict]] = {}
    for record in records:
        by_scene.setdefault(record["scene"], []).append(record)
    for scene_key, group in by_scene.items():
        full_path = folder / "full" / f"{scene_key}.npy"
        crops = [r for r in group if not (folder / "crop" / f"{r['id']}.npy").exists()]
        if full_path.exists() and not crops:
            continue
        try:
            image = load_image(group[0]["image_path"])
            scene = load_scene(group[0]["annotation_path"])
        except (AnnotationError, ValueError) as err:
            for record in group:
                if on_skip is not None:
                    on_skip(record["id"], str(err))
            continue
        # the full view comes with any rendered item; render the first record if no crop is missing
        for record in crops or group[:1]:
            try:
                item = renderer.render(image, record["crop_box"], scene, item_id=record["id"], scene_key=scene_key)
            except ValueError as err:
                if on_skip is not None:
                    on_skip(record["id"], str(err))
                continue
            if not full_path.exists() and all(path != full_path for path, _ in pending):
                pending.append((full_path, item["full"]))
            if record in crops:
                pending.append((folder / "crop" / f"{record['id']}.npy", item["crop"]))
            if len(pending) >= batch_size:
                flush()
    flush()
    return written


# --- tables ----------------------------------------------------------------------------------


def _size_label(sizes: Iterable[Sequence[int]]) -> str:
    unique = sorted({tuple(s) for s in sizes})
    if not unique:
        return "-"
    return f"{unique[0][0]}x{unique[0][1]}" if len(unique) == 1 else "mixed"


def _format_delta(value: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value:+.1f}"


def _paper_ratio(measured: float, reported: float | None) -> float | None:
    """measured / paper; ``None`` without a paper number, NaN where the ratio is undefined."""
    if reported is None:
        return None
    return measured / reported if reported > 0 and math.isfinite(measured) else float("nan")


def _format_ratio(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.2f}"


def _paper_columns(result: dict) -> list[str]:
    """Score keys for which some model carries a paper number, in table order."""
    return [key for key in PAPER_KEYS.values() if any(key in m.get("paper", {}) for m in result["models"])]


def write_tables(result: dict, out: Path) -> tuple[Path, Path]:
    """``table.md`` and ``table.csv`` from the probe's result (see :func:`run_probe`)."""
    models = result["models"]
    from mirage_gsd.console import LABELS, format_score, score_label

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
                      _format_ratio(model.get("paper_ratio", {}).get(key))]
        lines.append("| " + " | ".join(cells) + " |")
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

    from mirage_gsd.console import LABELS, format_change, format_score, score_label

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
                     *(_format_ratio(model.get("paper_ratio", {}).get(k)) for k in paper_keys))
    (console or Console()).print(view)


# --- the probe -------------------------------------------------------------------------------


def _progress(console):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=console, transient=False)


def run_probe(
    manifest: Path | str,
    models: Path | str,
    out: Path | str,
    split: str = "test",
    baseline: str | None = None,
    device: str = "cpu",
    size: tuple[int, int] = DEFAULT_SIZE,
    batch_size: int = 8,
    panels: int = 3,
    console=None,
    load_checkpoint: CheckpointLoader | None = None,
    write_truth: TruthWriter | None = None,
) -> dict:
    """Predict (or reuse), score and tabulate every model of ``models`` on ``manifest``'s ``split``.

    ``load_checkpoint`` and ``write_truth`` serve the ``checkpoint`` and ``ground_truth`` kinds
    (:data:`CheckpointLoader`, :data:`TruthWriter`); an entry of a kind without one is refused.

    Returns the content of ``OUT/scores.json``: ``{"split", "size", "baseline", "instances",
    "manifest", "models": [{"name", "kind", "spec", "folder", "prediction_size", "scores", "n",
    "skipped", "delta_pct", "paper", "paper_ratio", "per_instance", "skipped_instances"}, ...]}`` in the
    YAML's order (``paper``: the entry's reported scores in raw units, ``paper_ratio``: measured / paper).
    """
    from rich.console import Console
    from rich.markup import escape

    from mirage_gsd.benchmark.scoring import score_predictions
    from mirage_gsd.console import relative_change
    from mirage_gsd.scenes.instances import read_manifest

    console = console or Console(stderr=True)
    out = Path(out)
    size = (int(size[0]), int(size[1]))
    if min(size) < 1:
        raise ValueError(f"--size must be two positive integers (H W), got {size}")
    records = read_manifest(manifest)
    chosen = [r for r in records if split in (None, "all") or r["split"] == split]
    if not chosen:
        raise ProbeError(manifest, f"no instance in split {split!r}")
    entries = read_models(models)
    baseline = baseline or entries[0].name
    if baseline not in {e.name for e in entries}:
        raise ProbeError(models, f"--baseline {baseline!r} is not one of the models ({', '.join(e.name for e in entries)})")

    def warn(instance_id: str, reason: str) -> None:
        console.print(f"[yellow]skipped[/yellow] {escape(instance_id)}: {escape(reason)}", highlight=False)

    folders: dict[str, Path] = {}
    with _progress(console) as progress:
        for entry in entries:
            if entry.kind == "predictions":
                folders[entry.name] = entry.path
                continue
            folder = out / "cache" / entry.name
            folders[entry.name] = folder
            _check_cache_meta(folder, {"model": entry.describe(), "size": list(size)})
            missing = [p for p in expected_files(chosen, folder) if not p.exists()]
            task = progress.add_task(f"predict {entry.name}", total=len(expected_files(chosen, folder)),
                                     completed=len(expected_files(chosen, folder)) - len(missing))
            if not missing:
                continue  # complete cache: the model is not even loaded
            if entry.kind == "ground_truth":  # reference rows: what a perfect (or perfectly flat) model scores
                if write_truth is None:
                    raise ProbeError(models, f"model {entry.name!r}: kind 'ground_truth' needs a truth writer "
                                             "(python -m mirage_gsd probe passes Mirage World's)")
                write_truth(chosen, folder, size, plane=bool(entry.args.get("plane")),
                                        on_saved=lambda count, task=task: progress.advance(task, count))
                continue
            net = load_model(entry, device, load_checkpoint)
            predict_missing(net, chosen, folder, size, device, batch_size,
                            on_saved=lambda count, task=task: progress.advance(task, count), on_skip=warn)
            del net

        reports = {}
        for entry in entries:
            task = progress.add_task(f"score {entry.name}", total=len(chosen))
            reports[entry.name] = score_predictions(
                chosen, folders[entry.name], split=None, on_skip=warn,
                progress=lambda items, task=task: _advancing(items, progress, task),
            )

    base_scores = reports[baseline].scores
    result: dict[str, Any] = {
        "split": split, "size": list(size), "baseline": baseline, "instances": len(chosen),
        "manifest": str(Path(manifest).resolve()), "models": [],
    }
    for entry in entries:
        report = reports[entry.name].to_json()
        scores = {k: report[k] for k in PROBE_KEYS}
        result["models"].append({
            "name": entry.name,
            "kind": entry.kind,
            "spec": entry.describe(),
            "folder": str(folders[entry.name]),
            "prediction_size": _size_label(s["crop_size"] for s in report["per_instance"]),
            "scores": scores,
            "n": report["n"],
            "skipped": report["skipped"],
            "delta_pct": {k: relative_change(scores[k], base_scores[k]) for k in PROBE_KEYS},
            "paper": dict(entry.paper),
            "paper_ratio": {k: _paper_ratio(scores[k], value) for k, value in entry.paper.items()},
            "per_instance": report["per_instance"],
            "skipped_instances": report["skipped_instances"],
        })
    out.mkdir(parents=True, exist_ok=True)
    (out / "scores.json").write_text(json.dumps(result, indent=1))
    write_tables(result, out)
    print_probe_table(result, Console() if console.stderr else console)
    draw_probe_plots(result, chosen, folders, out, panels, console)
    return result


def _advancing(items: list, progress, task) -> Iterable:
    for item in items:
        yield item
        progress.advance(task)


def draw_probe_plots(result: dict, records: Sequence[dict], folders: dict[str, Path], out: Path, panels: int = 3,
                     console=None) -> list[Path]:
    """The second-order-space plot of every model, and baseline-vs-model panels of the first instances."""
    from mirage_gsd.benchmark.scoring import PredictionError, load_prediction
    from mirage_gsd.benchmark.viz import plot_instance_panels, plot_second_order_space
    from mirage_gsd.io import load_image
    from mirage_gsd.scenes.annotations import AnnotationError, load_scene

    written = [out / "second_order_space.png"]
    plot_second_order_space({m["name"]: m["per_instance"] for m in result["models"]}, written[0])
    baseline = result["baseline"]
    others = [m["name"] for m in result["models"] if m["name"] != baseline]
    for record in list(records)[: max(panels, 0)] if others else []:
        try:
            image = load_image(record["image_path"])
            roi = load_scene(record["annotation_path"]).roi_mask()
        except (AnnotationError, ValueError) as err:
            if console is not None:
                console.print(f"[yellow]no panel[/yellow] for {record['id']}: {err}", markup=False)
            continue
        for other in others:
            try:
                views = [load_prediction(folders[name] / view / f"{key}.npy")
                         for name in (baseline, other) for view, key in (("full", record["scene"]), ("crop", record["id"]))]
            except PredictionError as err:
                if console is not None:
                    console.print(f"[yellow]no panel[/yellow] for {record['id']}: {err}", markup=False)
                continue
            path = out / "panels" / other / f"{record['id']}.png"
            plot_instance_panels(image, roi, *views, out_png=path, crop_box=record["crop_box"], names=(baseline, other),
                                 title=f"{record['id']}: {baseline} (baseline) vs {other}")
            written.append(path)
    return written


# --- plot command ----------------------------------------------------------------------------


def scores_for_plot(path: Path | str) -> dict[str, list]:
    """Per-instance values by model from a probe ``scores.json`` or a ``score --out`` JSON."""
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise ProbeError(path, "scores file not found") from None
    except json.JSONDecodeError as err:
        raise ProbeError(path, f"not valid JSON ({err})") from None
    if isinstance(document, dict) and isinstance(document.get("models"), list):
        return {m["name"]: m["per_instance"] for m in document["models"]}
    if isinstance(document, dict) and isinstance(document.get("per_instance"), list):
        return {path.stem: document["per_instance"]}
    raise ProbeError(path, "no per-instance values: expected a probe scores.json or a `score --out` JSON")


def draw_mask_figures(root: Path | str, out: Path | str, limit: int | None = None, size: tuple[int, int] | None = None,
                      predictions: Path | str | None = None, console=None) -> list[Path]:
    """Boundary-mask figures (ROI, ring, guard, edge, seam) of the scenes in ``root``, for annotation checks."""
    from mirage_gsd.benchmark.scoring import load_prediction
    from mirage_gsd.benchmark.viz import plot_boundary_masks
    from mirage_gsd.io import ImageDecodeError, load_image
    from mirage_gsd.pixels import resize_image
    from mirage_gsd.scenes.annotations import load_scenes

    def report(err) -> None:
        if console is not None:
            console.print(f"[yellow]skipped[/yellow] {err}", markup=False)

    scenes = load_scenes(root, on_error=report)
    if not scenes:
        raise ProbeError(root, "no 3D-Mirage scene (LabelMe JSON with an 'illu' polygon) found")
    written = []
    for scene in scenes[: limit if limit is not None else len(scenes)]:
        try:
            image = load_image(scene.image_path)
        except ImageDecodeError as err:  # one bad image costs its figure, not the others
            report(err)
            continue
        if size is not None:
            image = resize_image(image, size)
        roi = scene.roi_mask(None, tuple(image.shape[:2]))
        prediction = None
        if predictions is not None and (Path(predictions) / "full" / f"{scene.key}.npy").exists():
            prediction = load_prediction(Path(predictions) / "full" / f"{scene.key}.npy")
        path = Path(out) / f"{scene.key}_masks.png"
        plot_boundary_masks(image, roi, path, prediction=prediction,
                            title=f"{scene.key}: {image.shape[1]}x{image.shape[0]} px, {len(scene.surfaces)} surface(s)")
        written.append(path)
    return written


# --- CLI -------------------------------------------------------------------------------------


