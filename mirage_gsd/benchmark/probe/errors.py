"""The one error type of the probe: an input (a models file, a manifest, a cache, a scores file) it cannot use."""

from __future__ import annotations

from pathlib import Path


class ProbeError(ValueError):
    """A probe input that cannot be used; ``str(err)`` is ``"<file>: <problem>"``."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
