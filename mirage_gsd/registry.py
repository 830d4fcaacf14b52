"""Backbone registry: names map to adapter classes, filled lazily from entry points.

Built-in adapters and third-party ones are found the same way: through the
``mirage_gsd.backbones`` entry-point group. :func:`register_backbone` adds a class at run time
(handy in tests and notebooks). A name registered twice keeps the first and warns.

:func:`create_backbone` also resolves the adapter's ``pretrained`` base model before anything is
loaded (:func:`resolve_pretrained`), so a base that is not there fails in a second with one line
instead of a minute of hub retries; :func:`portable_pretrained` is the name a checkpoint records.
A local base folder is checked as data first (:func:`mirage_gsd.io.check_pretrained_folder`), and a
file's content a model library refuses (a pickle, a lying safetensors header) is one line naming it.

:func:`check_file_options` is the one check of what a *file* gives an adapter (a checkpoint's
``backbone_args``, an export record's ``reload.backbone_args``, a ``models.yaml`` entry's ``args``):
the adapter's declared :attr:`~backbones.base.DepthBackbone.file_options`, or
:data:`UNDECLARED_RULE` for a plugin that declares none.
"""

from __future__ import annotations

import difflib
import inspect
import math
import os
import re
import warnings
from collections.abc import Callable, Iterable, Mapping
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from backbones.budget import MAX_PROCESSING_SIDE
from backbones.options import LOADER_KEYS, PRETRAINED, Option

ENTRY_POINT_GROUP = "mirage_gsd.backbones"
#: the folder holding the ``mirage_gsd`` package: ``mirage_gsd/assets/...`` names resolve against it
PACKAGE_PARENT = Path(__file__).resolve().parent.parent
#: the option that names the base model of fit / test / predict (``export`` takes ``--pretrained``)
PRETRAINED_FLAG = "--model.backbone_args.pretrained"
HUB_PROBE_TIMEOUT_S = 3.0
# a hub repo id: ``name`` or ``namespace/name`` of letters, digits, ``-``, ``_``, ``.``
_HUB_ID = re.compile(r"[A-Za-z0-9][\w.-]*(/[A-Za-z0-9][\w.-]*)?")

_REGISTRY: dict[str, Any] = {}  # name -> class, or an EntryPoint not yet loaded
_ENTRY_POINTS_SCANNED = False


def _scan_entry_points() -> None:
    global _ENTRY_POINTS_SCANNED
    if _ENTRY_POINTS_SCANNED:
        return
    _ENTRY_POINTS_SCANNED = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _REGISTRY:
            if getattr(_REGISTRY[ep.name], "value", None) != ep.value:
                warnings.warn(f"backbone {ep.name!r} from {ep.value} ignored: the name is taken", stacklevel=3)
            continue
        _REGISTRY[ep.name] = ep


def register_backbone(name: str | None = None) -> Callable[[type], type]:
    """Class decorator: ``@register_backbone("my_net")`` makes ``create_backbone("my_net")`` work."""

    def wrap(cls: type) -> type:
        key = name or cls.__name__.lower()
        _scan_entry_points()
        if key in _REGISTRY and _REGISTRY[key] is not cls:
            warnings.warn(f"backbone {key!r} is already registered; keeping the first", stacklevel=2)
            return cls
        _REGISTRY[key] = cls
        return cls

    return wrap


def list_backbones() -> list[str]:
    """Names of every registered backbone (entry points included), sorted."""
    _scan_entry_points()
    return sorted(_REGISTRY)


def get_backbone_class(name: str) -> type:
    _scan_entry_points()
    if name not in _REGISTRY:
        raise KeyError(f"unknown backbone {name!r}; registered: {', '.join(list_backbones()) or 'none'}")
    entry = _REGISTRY[name]
    if not isinstance(entry, type):
        entry = entry.load()
        _REGISTRY[name] = entry
    return entry


def create_backbone(name: str, **kwargs: Any):
    """Instantiate the backbone registered as ``name`` with the adapter's keyword arguments.

    A ``pretrained`` string is resolved first (:func:`resolve_pretrained`): the adapter gets a
    local folder, checked as data before any loader opens it
    (:func:`mirage_gsd.io.check_pretrained_folder`: JSON configs and safetensors headers within
    their budget, no pickle), or a hub id the hub answered for. A weights file the model library
    refuses to read (a pickle under ``weights_only``, a bad safetensors header) is a ``ValueError``
    naming the base model, not the library's traceback.
    """
    cls = get_backbone_class(name)
    if isinstance(kwargs.get("pretrained"), (str, os.PathLike)):
        kwargs = {**kwargs, "pretrained": resolve_pretrained(kwargs["pretrained"])}
        if Path(kwargs["pretrained"]).is_dir():
            from mirage_gsd.io import check_pretrained_folder

            check_pretrained_folder(kwargs["pretrained"])
    try:
        return cls(**kwargs)
    except Exception as err:
        refused = _refused_weights(err)
        if refused is None:
            raise
        raise ValueError(f"{kwargs.get('pretrained')}: {refused}; only safetensors and weights-only tensors are read") \
            from None


def _refused_weights(error: BaseException) -> str | None:
    """What a model library's refusal to read a weights file says, or ``None`` for any other error."""
    import pickle

    from safetensors import SafetensorError

    if isinstance(error, pickle.UnpicklingError):
        text = str(error).split("WeightsUnpickler error:", 1)[-1].strip().splitlines()
        return f"a weights file needs unpickling ({text[0][:160] if text else 'refused'})"
    if isinstance(error, SafetensorError):
        return f"a safetensors file is not readable ({str(error)[:160]})"
    return None


# --- what a file may set -----------------------------------------------------------------------

#: what a file may give a plugin that declares no ``file_options``: ``pretrained`` (a folder or hub id,
#: resolved and checked like any other) and, for every other explicit ``__init__`` argument, a plain
#: bounded scalar: ``null``, a bool or a finite number in [-MAX_PROCESSING_SIDE, MAX_PROCESSING_SIDE];
#: no string, list or mapping (a string may name a file or a class, a mapping may reach a loader)
UNDECLARED_RULE = Option.any_of(Option.flag(), Option.number(-MAX_PROCESSING_SIDE, MAX_PROCESSING_SIDE), nullable=True)


class FileOptionError(ValueError):
    """A file's backbone argument outside its adapter's declared options; the message names the file and key."""


def declared_file_options(name: str) -> dict[str, Option]:
    """The :class:`~backbones.base.Option` of every argument a file may set for backbone ``name``: its
    adapter's ``file_options``, or :data:`UNDECLARED_RULE` for each explicit ``__init__`` argument."""
    cls = get_backbone_class(name)
    declared = getattr(cls, "file_options", None)
    if declared is not None:
        return dict(declared)
    parameters = inspect.signature(cls.__init__).parameters.values()
    explicit = [p.name for p in parameters if p.name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
    return {key: PRETRAINED if key == "pretrained" else UNDECLARED_RULE for key in explicit}


def check_file_options(name: str, options: Mapping[str, Any] | None, where: str) -> dict[str, Any]:
    """``options`` (backbone arguments a file gives: a checkpoint, an export record, a models file)
    checked against what backbone ``name`` declares a file may set, before anything is built: every
    key declared, every value of its kind and within its bounds, ``config`` with the keys of a tiny
    build or of a pretrained override (by whether ``pretrained`` is set). Returns them as a dict; a
    refusal is one :class:`FileOptionError` line naming ``where`` (the file), the key and the closest
    valid one."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise FileOptionError(f"{where}: expected a mapping of {name!r} arguments, got {_short(options)}")
    declared = declared_file_options(name)
    for key in sorted(options, key=str):
        if key not in declared:
            raise FileOptionError(f"{where}: {name!r} takes no option {key!r} from a file{_closest(key, declared)}; "
                                  f"a file may set {', '.join(declared) or 'nothing'}")
    pretrained = options.get("pretrained") is not None
    for key, value in options.items():
        _check_value(declared[key], value, f"{where}.{key}", pretrained)
    return dict(options)


def _closest(name: Any, valid: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:77]}..."


def _describe(option: Option) -> str:
    """What an option accepts, in words, for a refusal."""
    null = " or null" if option.nullable else ""
    if option.kind == "int":
        return f"an integer in [{option.low:g}, {option.high:g}]{null}"
    if option.kind == "float":
        return f"a number in [{option.low:g}, {option.high:g}]{null}"
    if option.kind == "bool":
        return f"true or false{null}"
    if option.kind == "str":
        return f"a string{null}"
    if option.kind == "choice":
        return f"one of {', '.join(map(repr, option.choices))}{null}"
    if option.kind == "list":
        return f"a list of {option.fewest} to {option.most} items, each {_describe(option.items[0])}{null}"
    if option.kind in ("mapping", "config"):
        return f"a mapping{null}"
    return " or ".join(_describe(item) for item in option.items) + null


def _fits(option: Option, value: Any) -> bool:
    """Whether a scalar ``value`` is of ``option``'s kind and within its bounds (containers: their type)."""
    if option.kind == "int":
        return isinstance(value, int) and not isinstance(value, bool) and option.low <= value <= option.high
    if option.kind == "float":
        return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                and option.low <= value <= option.high)
    if option.kind == "bool":
        return isinstance(value, bool)
    if option.kind == "str":
        return isinstance(value, str) and len(value) <= option.most
    if option.kind == "choice":
        return any(value == choice and type(value) is type(choice) for choice in option.choices)
    if option.kind == "list":
        return isinstance(value, (list, tuple)) and option.fewest <= len(value) <= option.most
    return isinstance(value, Mapping)


def _check_value(option: Option, value: Any, where: str, pretrained: bool) -> None:
    if value is None and option.nullable:
        return
    if option.kind == "any_of":
        for item in option.items:
            try:
                _check_value(item, value, where, pretrained)
                return
            except FileOptionError:
                continue
        raise FileOptionError(f"{where}: expected {_describe(option)}, got {_short(value)}")
    if not _fits(option, value):
        raise FileOptionError(f"{where}: expected {_describe(option)}, got {_short(value)}")
    if option.kind == "list":
        for index, item in enumerate(value):
            _check_value(option.items[0], item, f"{where}[{index}]", pretrained)
    elif option.kind in ("mapping", "config"):
        keys = option.pretrained_keys if option.kind == "config" and pretrained else option.keys
        for key in sorted(value, key=str):
            if key not in keys:
                if key in LOADER_KEYS:
                    reason = "a loader argument only the adapter sets"
                else:
                    build = "a pretrained model's config" if option.kind == "config" and pretrained else "this mapping"
                    reason = f"not a key a file may set in {build}{_closest(key, keys)}"
                raise FileOptionError(f"{where}: refused {key!r}: {reason}; a file may set "
                                      f"{', '.join(keys) or 'none here'}")
            _check_value(keys[key], value[key], f"{where}.{key}", pretrained)


# --- base models -------------------------------------------------------------------------------


class BaseModelNotFound(FileNotFoundError):
    """The ``pretrained`` base model is neither a local folder nor loadable from the hub."""


def _local_candidates(name: str, search: Iterable[str | os.PathLike]) -> list[Path]:
    path = Path(name).expanduser()
    if path.is_absolute():
        return [path]
    return [Path.cwd() / path, *(Path(root) / path for root in search), PACKAGE_PARENT / path]


def looks_like_hub_id(name: str) -> bool:
    """Whether ``name`` has the form of a hub repo id (``org/model``, at most one slash)."""
    return bool(_HUB_ID.fullmatch(name)) and ".." not in name and not name.endswith(".")


def resolve_pretrained(name: str | os.PathLike, search: Iterable[str | os.PathLike] = ()) -> str:
    """What to give ``from_pretrained`` for the base model ``name``, checked before any loading.

    A local folder wins: ``name`` itself, then relative to each folder in ``search`` and to the
    folder holding the package (so ``mirage_gsd/assets/world_teacher`` works from any directory).
    Otherwise ``name`` must look like a hub id: with ``HF_HUB_OFFLINE`` set, or when one request
    to the hub (``HUB_PROBE_TIMEOUT_S``, no retries) fails, the locally cached snapshot is used;
    when there is none, :class:`BaseModelNotFound` names the base model and the option to set.
    """
    text = os.fspath(name)
    for candidate in _local_candidates(text, search):
        if candidate.is_dir():
            return str(candidate)
    if not looks_like_hub_id(text):
        raise BaseModelNotFound(f"base model {text!r}: no such folder (from {Path.cwd()}); set {PRETRAINED_FLAG}")
    return _hub_model(text)


def _hub_model(repo_id: str) -> str:
    from huggingface_hub import constants

    cached = _cached_snapshot(repo_id)
    if constants.HF_HUB_OFFLINE:
        problem = "HF_HUB_OFFLINE is set"
    else:
        problem = _probe_hub(repo_id)
        if problem is None:
            return repo_id
    if cached is not None:
        return cached
    raise BaseModelNotFound(
        f"base model {repo_id!r}: not a local folder and not in the hub cache ({problem}); set {PRETRAINED_FLAG}"
    )


def _cached_snapshot(repo_id: str) -> str | None:
    from huggingface_hub import snapshot_download

    try:
        return snapshot_download(repo_id, local_files_only=True)
    except Exception:  # huggingface_hub raises a different class per reason; any of them means "not cached"
        return None


def _probe_hub(repo_id: str) -> str | None:
    """``None`` when the hub serves ``repo_id`` (or asks for a token), else why it cannot be used."""
    from huggingface_hub import HfApi
    from huggingface_hub.errors import GatedRepoError, RepositoryNotFoundError

    try:
        HfApi().model_info(repo_id, timeout=HUB_PROBE_TIMEOUT_S)
    except GatedRepoError:
        return None  # reachable; from_pretrained reports a missing token itself
    except RepositoryNotFoundError:
        return "no such repository on the hub"
    except Exception as err:  # connection, DNS, timeout, proxy: one try, no retry loop
        return f"the hub is unreachable: {type(err).__name__}"
    return None


def portable_pretrained(name: str | os.PathLike) -> str:
    """The base model name a checkpoint records: as given, except that a path inside this package
    (the shipped assets) is kept relative to the package's folder, so a moved clone still finds it."""
    text = os.fspath(name)
    path = Path(text).expanduser()
    if path.is_absolute() and path.resolve().is_relative_to(PACKAGE_PARENT / "mirage_gsd"):
        return path.resolve().relative_to(PACKAGE_PARENT).as_posix()
    return text
