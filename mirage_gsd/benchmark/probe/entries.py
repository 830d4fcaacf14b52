"""``models.yaml``: the list of models a probe runs, read as data and checked entry by entry.

The file is a list of entries (or ``{models: [...]}``), each ``{name, kind, ...}``::

    - {name: dav2-small, kind: plugin, backbone: dpt_dinov2, args: {pretrained: /weights/dav2-s}}
    - {name: gsd-merged, kind: export, path: runs/export}           # backbone: dpt_dinov2 by default
    - {name: gsd-lora, kind: checkpoint, path: runs/checkpoints/final.ckpt, who: student}
    - {name: gsd-gated, kind: checkpoint, path: runs/checkpoints/final.ckpt, mask: runs/mask/mirage_mask}
    - {name: repaired, kind: checkpoint, path: runs/checkpoints/final.ckpt, mask: M, repair: plane}
    - {name: depthpro, kind: predictions, path: preds/depthpro}      # full/<scene>.npy, crop/<id>.npy
    - {name: truth-plane, kind: ground_truth, args: {plane: true}}    # Mirage World reference rows

Any entry may carry the paper's reported scores, ``paper_dcs`` and ``paper_ccs`` (CCS in the unit
the paper and ``table.md`` print it, x1e-4; ``table.csv`` and ``scores.json`` hold it raw, like the
measured CCS), or ``paper_row`` naming a row of the shipped paper tables
(:mod:`mirage_gsd.paper`), which gives both and must agree with any given beside it.
A name is one folder name under ``OUT/cache``; relative paths are read from the YAML's folder.
An entry's ``args`` are a file's arguments for its backbone: only what the plugin declares a file
may set (:func:`mirage_gsd.registry.check_file_options`), checked here for ``plugin`` and
``export`` entries and against the checkpoint's own backbone for ``checkpoint`` entries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mirage_gsd.benchmark.probe.errors import ProbeError

DEFAULT_EXPORT_BACKBONE = "dpt_dinov2"
#: optional reported scores an entry may carry (YAML key -> score key); CCS is given x1e-4, as printed
PAPER_KEYS = {"paper_dcs": "dcs", "paper_ccs": "ccs"}
#: a model's name names its cache folder: one path component (``\Z``, not ``$``, which lets "ok\n" through)
SAFE_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*\Z"
#: keys read here before jsonargparse checks the rest of an entry
OWN_KEYS = (*PAPER_KEYS, "paper_row")
#: what a ``kind: predictions`` entry whose folder is absent says it needs, unless it says ``how_to_make``
DEFAULT_HOW_TO_MAKE = ("save one float32 prediction per view in the score layout (full/<scene>.npy, crop/<id>.npy; "
                       "docs/usage.md: 'Scoring a model that is not a plugin')")


def _check_name(name: Any) -> str:
    """A model name usable as one folder name under ``OUT/cache``, or ``ValueError`` quoting it (repr: a
    newline or a slash in it shows)."""
    import re

    if not isinstance(name, str) or not re.match(SAFE_NAME, name):
        raise ValueError(f"name {name!r} cannot name a cache folder: use letters, digits, '.', '_' and '-', "
                         "starting with a letter or a digit (no path, no space, no newline)")
    return name


def _entry_schemas() -> dict[str, type]:
    """One dataclass per ``kind``: jsonargparse checks keys, types and required fields against it.

    Made here, with type objects rather than annotations, so that jsonargparse is imported only
    when a models.yaml is read."""
    from dataclasses import make_dataclass
    from typing import Literal

    from jsonargparse.typing import restricted_string_type

    name = ("name", restricted_string_type("FileNameSafe", SAFE_NAME))
    args = ("args", dict, field(default_factory=dict))
    who = ("who", Literal["student", "teacher"], field(default="student"))
    mask = ("mask", str | None, field(default=None))
    repair = ("repair", Literal["plane"] | None, field(default=None))
    fields = {
        "plugin": [name, ("backbone", str), args],
        "export": [name, ("path", str | None, field(default=None)),
                   ("backbone", str, field(default=DEFAULT_EXPORT_BACKBONE)), who, mask, repair, args],
        "checkpoint": [name, ("path", str), who, mask, repair, args],
        "predictions": [name, ("path", str), ("how_to_make", str | None, field(default=None))],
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
        import dataclasses
        import difflib
        import re

        text = " ".join(str(err).replace("entry.", "").split())
        unknown = re.search(r"does not accept option '([\w.-]+)'", text)
        known = [f.name for f in dataclasses.fields(schema)] + list(OWN_KEYS)
        close = difflib.get_close_matches(unknown.group(1), known, n=1, cutoff=0.6) if unknown else []
        raise ValueError(text + (f" (did you mean '{close[0]}'?)" if close else "")) from None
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
    #: ``kind: predictions``: what makes the folder, said when it is absent (the entry is then not run)
    how_to_make: str | None = None
    #: ``kind: checkpoint`` / ``export``: a mirage mask (checkpoint or ``mirage_mask/`` folder) taming the
    #: student (an export's own ``mirage_mask/`` by default), and ``repair: plane`` for detect-and-repair
    mask: Path | None = None
    repair: str | None = None
    #: the models file the entry was read from: a refusal of its ``args`` names it
    models_file: Path | None = None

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
        if self.kind in ("checkpoint", "export"):
            out["who"] = self.who
        if self.mask is not None:
            out["mask"] = str(self.mask)
        if self.repair is not None:
            out["repair"] = self.repair
        return out


def _resolve(folder: Path, value: Any) -> Any:
    """A relative path that exists beside the YAML, made absolute; anything else (a hub id) as is."""
    if isinstance(value, str) and value and not Path(value).is_absolute() and (folder / value).exists():
        return str((folder / value).resolve())
    return value


def _paper_numbers(raw: dict) -> dict:
    """``paper_dcs`` / ``paper_ccs`` of an entry as ``{"dcs": ..., "ccs": ...}`` in raw units;
    ``ValueError`` naming the key unless each is a finite number >= 0 (a YAML number, not a string).

    ``paper_row`` names a row of the shipped paper tables (:mod:`mirage_gsd.paper`) and
    gives both; a ``paper_dcs`` / ``paper_ccs`` beside it must agree with that row (to the printed
    digits), so a list cannot drift from the paper's data."""
    from mirage_gsd.console import SCALE, SCALED_KEYS
    from mirage_gsd.paper import paper_row

    reported = {}
    if "paper_row" in raw:
        row = paper_row(raw["paper_row"], "paper_row")
        reported = {score: row[score] for score in PAPER_KEYS.values() if score in row}
    paper = dict(reported)
    for key, score in PAPER_KEYS.items():
        if key not in raw:
            continue
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            unit = " x1e-4, as the paper prints it" if score in SCALED_KEYS else ""
            raise ValueError(f"{key} must be a finite number >= 0 (the paper's {score.upper()}{unit}), got {value!r}")
        paper[score] = float(value) / SCALE if score in SCALED_KEYS else float(value)
        if score in reported and not math.isclose(paper[score], reported[score], rel_tol=5e-4):
            shown = reported[score] * SCALE if score in SCALED_KEYS else reported[score]
            raise ValueError(f"{key} {value!r} disagrees with paper_row {raw['paper_row']!r} ({shown:.4g}); "
                             f"drop {key} or the row")
    return paper


def read_models(path: Path | str) -> list[ModelEntry]:
    """Parse ``models.yaml``: a list of entries (or ``{models: [...]}``); errors name the file and entry.

    The file is data (``yaml.safe_load``): a ``kind`` is one of the schemas below and a
    ``backbone`` a name that later resolves only through :mod:`mirage_gsd.registry` (installed
    plugins); no string in it is imported. A checkpoint entry's file is read by the
    :data:`CheckpointLoader` the command passes in (the project's one checkpoint loader, which
    treats the file as data too)."""
    path = Path(path)
    document = _models_document(path)
    folder = path.resolve().parent
    entries: list[ModelEntry] = []
    schemas = _entry_schemas()
    for index, raw in enumerate(document):
        entry = _read_entry(path, folder, index, raw, schemas)
        if any(e.name == entry.name for e in entries):
            raise ProbeError(path, f"entry {index} ({raw['name']}): the name {entry.name!r} is used twice "
                                   f"(it names the cache folder)")
        entries.append(entry)
    return entries


def _models_document(path: Path) -> list:
    """The raw entries of a models file: ``ProbeError`` unless it is a non-empty YAML list (or ``{models: [...]}``)."""
    import yaml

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
    return document


def _read_entry(path: Path, folder: Path, index: int, raw: Any, schemas: dict[str, type]) -> ModelEntry:
    """Entry ``index`` of the models file ``path`` checked against its kind's schema, its paths resolved
    against ``folder`` (the file's); ``ProbeError`` naming the entry."""
    where = f"entry {index}"
    if not isinstance(raw, dict):
        raise ProbeError(path, f"{where}: expected a mapping, got {type(raw).__name__}")
    try:
        _check_name(raw.get("name"))
    except ValueError as err:
        raise ProbeError(path, f"{where}: {err}") from None
    where = f"entry {index} ({raw['name']})"
    kind = raw.get("kind")
    if kind not in schemas:
        raise ProbeError(path, f"{where}: unknown kind {kind!r}; expected one of {', '.join(schemas)}")
    try:
        paper = _paper_numbers(raw)
        checked = _validated(schemas[kind], {key: value for key, value in raw.items() if key not in OWN_KEYS})
    except ValueError as err:
        raise ProbeError(path, f"{where}: {err}") from None
    args = checked.get("args") or {}
    args = {key: _resolve(folder, value) if key == "pretrained" else value for key, value in args.items()}
    model_path = checked.get("path")
    if model_path is not None:
        model_path = Path(model_path) if Path(model_path).is_absolute() else (folder / model_path).resolve()
    args = _check_paths(path, where, kind, args, model_path)
    _check_backbone_args(path, where, kind, checked.get("backbone"), args)
    mask = _mask_path(path, where, folder, checked)
    if checked.get("repair") is not None and checked.get("who", "student") != "student":
        raise ProbeError(path, f"{where}: a repair tames the student's slot (who: student); the teacher is the base "
                               "model as it is")
    if kind == "checkpoint" and checked.get("repair") is not None and mask is None:
        raise ProbeError(path, f"{where}: repair: plane repairs the teacher inside a mirage mask's gate: give 'mask'")
    return ModelEntry(checked["name"], kind, checked.get("backbone"), args, model_path, checked.get("who", "student"),
                      paper, how_to_make=checked.get("how_to_make"), mask=mask, repair=checked.get("repair"),
                      models_file=path)


def _check_backbone_args(path: Path, where: str, kind: str, backbone: str | None, args: dict) -> None:
    """A plugin or export entry's ``args`` against what its backbone declares a file may set, before
    any loader sees them (an unregistered backbone fails when its model is built)."""
    from mirage_gsd.registry import FileOptionError, check_file_options, list_backbones

    if kind not in ("plugin", "export") or backbone not in list_backbones():
        return
    try:
        check_file_options(backbone, args, "args")
    except FileOptionError as err:
        raise ProbeError(path, f"{where}: {err}") from None


def _mask_path(path: Path, where: str, folder: Path, checked: dict) -> Path | None:
    """A checkpoint or export entry's ``mask``, resolved against ``folder``; it tames the student, so
    ``who: teacher`` with a mask is refused, and so is a mask that is not there."""
    mask = checked.get("mask")
    if mask is None:
        return None
    if checked.get("who", "student") != "student":
        raise ProbeError(path, f"{where}: a mask gates the student (who: student); the teacher is the base model as it is")
    mask = Path(mask) if Path(mask).is_absolute() else (folder / mask).resolve()
    if not mask.exists():
        raise ProbeError(path, f"{where}: mask {mask} does not exist")
    return mask


def _check_paths(path: Path, where: str, kind: str, args: dict, model_path: Path | None) -> dict:
    """The entry's ``args``, an export's folder added as its ``pretrained``; ``ProbeError`` when a kind lacks
    the path it needs or a checkpoint file is absent."""
    if kind == "export":
        if model_path is not None:
            args = {**args, "pretrained": str(model_path)}
        if not args.get("pretrained"):
            raise ProbeError(path, f"{where}: an export needs 'path' (the merged export folder)")
    if kind in ("checkpoint", "predictions"):
        if model_path is None:
            raise ProbeError(path, f"{where}: kind {kind!r} needs 'path'")
        # an absent predictions folder is not an error of the list: run_probe lists that model as not run
        if kind == "checkpoint" and not model_path.exists():
            raise ProbeError(path, f"{where}: {model_path} does not exist")
    return args
