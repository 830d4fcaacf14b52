"""Files and folders around a run: the content digest a result file records of the checkpoint it
scored, and an output folder proven writable before any work."""

from __future__ import annotations

import os
from pathlib import Path

from mirage_gsd.io.images import PathLike


def file_digest(path: PathLike) -> str:
    """``sha256:<hex>`` of a file's bytes: what a result file records of the checkpoint it scored."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return f"sha256:{digest.hexdigest()}"


def check_writable_folder(folder: str | os.PathLike, option: str) -> Path:
    """Create ``folder`` and prove it writable before any work, or a ``ValueError`` in one line
    naming ``option`` (the flag that sets it) and the folder."""
    import tempfile

    path = Path(folder).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as err:
        raise ValueError(f"{option}: cannot write to {path} ({err.strerror or err})") from None
    return path
