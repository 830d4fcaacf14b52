"""Backbone adapters shipped with mirage-gsd.

Each adapter subclasses :class:`backbones.base.DepthBackbone` and is registered through the
``mirage_gsd.backbones`` entry-point group in ``pyproject.toml``; see
:mod:`mirage_gsd.registry` for how names are resolved. :mod:`backbones.options` (what a file may set)
and :mod:`backbones.budget` (the sizes a file may ask for) import no torch, so the package itself
imports :class:`~backbones.base.DepthBackbone` only when it is asked for.
"""

__all__ = ["DepthBackbone"]


def __getattr__(name: str):
    if name == "DepthBackbone":
        from backbones.base import DepthBackbone

        return DepthBackbone
    raise AttributeError(f"module 'backbones' has no attribute {name!r}")
