"""Backbone registry: names map to adapter classes, filled lazily from entry points.

Built-in adapters and third-party ones are found the same way: through the
``mirage_gsd.backbones`` entry-point group. :func:`register_backbone` adds a class at run time
(handy in tests and notebooks). A name registered twice keeps the first and warns.
"""

from __future__ import annotations

import warnings
from importlib.metadata import entry_points
from typing import Any, Callable

ENTRY_POINT_GROUP = "mirage_gsd.backbones"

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
    """Instantiate the backbone registered as ``name`` with the adapter's keyword arguments."""
    return get_backbone_class(name)(**kwargs)
