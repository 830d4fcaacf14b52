"""Backbone registry: names map to adapter classes, filled lazily from entry points.

Built-in adapters and third-party ones are found the same way: through the
``mirage_gsd.backbones`` entry-point group. :func:`register_backbone` adds a class at run time
(handy in tests and notebooks). A name registered twice keeps the first and warns.

:func:`create_backbone` also resolves the adapter's ``pretrained`` base model before anything is
loaded (:func:`resolve_pretrained`), so a base that is not there fails in a second with one line
instead of a minute of hub retries; :func:`portable_pretrained` is the name a checkpoint records.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Callable, Iterable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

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
    local folder, or a hub id the hub answered for.
    """
    cls = get_backbone_class(name)
    if isinstance(kwargs.get("pretrained"), (str, os.PathLike)):
        kwargs = {**kwargs, "pretrained": resolve_pretrained(kwargs["pretrained"])}
    return cls(**kwargs)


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
