"""Backbone adapters shipped with mirage-gsd.

Each adapter subclasses :class:`backbones.base.DepthBackbone` and is registered through the
``mirage_gsd.backbones`` entry-point group in ``pyproject.toml``; see
:mod:`mirage_gsd.registry` for how names are resolved.
"""

from backbones.base import DepthBackbone

__all__ = ["DepthBackbone"]
