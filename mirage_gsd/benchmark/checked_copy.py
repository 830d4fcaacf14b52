"""Checked copies: what a stranger's archive or folder may write. A member is streamed through a
hidden partial file within a size cap per member and per run (from its header, and again while
it streams), an image is checked from its first bytes before anything is written and decoded
before it is kept, a symbolic link on the way is refused; a refused member leaves nothing behind.
The fetchers in :mod:`mirage_gsd.benchmark.datasets` copy through these."""

from __future__ import annotations

import os
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2

from mirage_gsd.io import ImageDecodeError, decode_image, image_header

_PARTIAL_SUFFIX = ".partial"
_COPY_CHUNK = 1 << 20
#: the most one archive member or ``--source`` file may write: a photo at the 50-MP pixel budget,
#: as 8-bit RGB PNG, stays under 160 MB; the official archives hold photos of a few MB at most
MAX_MEMBER_BYTES = 256 << 20
#: the most one run may write: the release and both negatives archives together are a few GB
MAX_TOTAL_BYTES = 16 << 30
#: what is read of a member before the first byte is written: an image's header must lie in it
_HEAD_BYTES = 4 << 20
_TIFF_SIGNATURES = (b"II*\x00", b"MM\x00*")
_SHOWN_REFUSALS = 3


def _size(count: int) -> str:
    """A byte count as people read it (``2.0 GiB``, ``256.0 MiB``, ``144 bytes``)."""
    for unit, shift in (("GiB", 30), ("MiB", 20)):
        if count >= 1 << shift:
            return f"{count / (1 << shift):.1f} {unit}"
    return f"{count} bytes"


class _Refused(Exception):
    """A member or file that is not written; the message says why (no path: the caller names it)."""


@dataclass
class _Caps:
    """The size caps of one run and what it has written so far."""

    member: int = MAX_MEMBER_BYTES
    total: int = MAX_TOTAL_BYTES
    written: int = 0

    def admit(self, size: int) -> None:
        """Refuse, from its header, a member of ``size`` bytes that would break a cap."""
        if size > self.member:
            raise _Refused(f"{_size(size)}, over the cap of {_size(self.member)} per file")
        if self.written + size > self.total:
            raise _Refused(f"{_size(size)} would take the run past its total cap of {_size(self.total)}")


def _reader(stream) -> Callable[[int], bytes]:
    """``stream.read`` whose failures (a corrupt member, an I/O error) refuse the member."""
    def read(size: int) -> bytes:
        try:
            return stream.read(size)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as err:
            raise _Refused(f"corrupt or unreadable ({_one_line(err)})") from None
    return read


def _head_limit(name: str, head: bytes, declared: int) -> int:
    """The most bytes an image member whose first bytes are ``head`` may hold, or :class:`_Refused`:
    not an image, over the pixel budget, or larger than its pixels can need (a header that claims
    a few pixels in front of a stream of zeros)."""
    try:
        header = image_header(name, data=head)
    except ImageDecodeError as err:
        if declared > len(head) and head.startswith(_TIFF_SIGNATURES):
            return declared  # a TIFF may keep its header at its end: judged once written
        raise _Refused(err.reason) from None
    if declared > header.byte_limit:
        raise _Refused(f"{_size(declared)}, more than a {header.width}x{header.height} {header.format} can take")
    return header.byte_limit


def _write_checked(read: Callable[[int], bytes], declared: int, target: Path, caps: _Caps, image: bool) -> None:
    """Stream ``read`` into ``target`` through a hidden partial file, or :class:`_Refused` with
    nothing left behind: within the caps, at most ``declared`` bytes (a member that streams more is
    cut off there), an image checked from its header before a byte is written and decoded before
    it is kept."""
    caps.admit(declared)
    head = read(_HEAD_BYTES)
    limit = _head_limit(target.name, head, declared) if image else declared
    limit = min(limit, declared, caps.member)
    partial = target.with_name(f".{target.name}{_PARTIAL_SUFFIX}")
    count = 0
    try:
        with open(partial, "wb") as sink:
            chunk = head
            while chunk:
                count += len(chunk)
                if count > limit:
                    raise _Refused(f"streams more than the {_size(limit)} its header allows (cut off there)")
                sink.write(chunk)
                chunk = read(_COPY_CHUNK)
        if image:
            try:  # a reduced decode reads every byte of the image data at a fraction of the cost
                decode_image(partial, cv2.IMREAD_REDUCED_GRAYSCALE_4)
            except ImageDecodeError as err:
                raise _Refused(err.reason) from None
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    caps.written += count
    os.replace(partial, target)


def _folder_inside(out: Path, relative: Path) -> Path:
    """``out / relative`` made, or :class:`_Refused` when a symbolic link on the way would lead
    the write outside ``out``."""
    folder = out
    for part in relative.parts:
        folder = folder / part
        if folder.is_symlink():
            raise _Refused(f"{folder} is a symbolic link: nothing is written through one")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _refusal_line(refused: list[str]) -> str:
    """``refused N: a: why; b: why; c: why; and K more``: a few named, the rest counted."""
    shown = "; ".join(refused[:_SHOWN_REFUSALS])
    more = f"; and {len(refused) - _SHOWN_REFUSALS} more" if len(refused) > _SHOWN_REFUSALS else ""
    return f"refused {len(refused)}: {shown}{more}"


def _one_line(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__
