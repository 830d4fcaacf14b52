"""The one guarded reader of the project's data files, and files around a run.

Every JSON document, JSON Lines manifest, ``.npy`` array and LabelMe annotation is read here:
:func:`read_bytes` opens regular files only (``O_NONBLOCK``, so a FIFO cannot hang the open, then
``fstat`` of the open descriptor) and reads at most its byte cap; :func:`parse_json` refuses
nesting deeper than :data:`JSON_MAX_DEPTH` before ``json`` recurses; :func:`read_labelme` counts
polygon points before anything builds geometry from them; :func:`read_npy` checks an array's
header against an element and byte budget before allocating. :func:`confined_path` resolves a
path a manifest names under its data root. Every refusal is a :class:`FileRefused` (a
``ValueError``) whose message starts with the path and names the cap or the problem. Also here:
the content digest a result file records of its checkpoint, and an output folder proven writable.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np

from mirage_gsd.io.images import PathLike

#: the largest text file read (JSON, a JSON Lines manifest, a CSV): a released 3D-Mirage LabelMe
#: file is a few KB (tens of MB with its photo embedded as ``imageData``), a manifest of 400,000
#: instances or DIW's test CSV (5 MB) fit; parsing a file of this size costs seconds and at most about 1 GB
TEXT_MAX_BYTES = 64 << 20
#: the deepest nesting of arrays and objects: LabelMe is 4 deep, a manifest line 2, a result file
#: 5; a few hundred bytes of brackets 100,000 deep would overflow the parser's recursion
JSON_MAX_DEPTH = 64
#: points in one LabelMe polygon and in one file: hand-drawn polygons hold tens to hundreds of
#: points (a traced mask a few thousand); shapely and OpenCV need seconds and gigabytes per
#: million, so a 2-million-point polygon is refused before either sees it
POLYGON_MAX_POINTS = 100_000
ANNOTATION_MAX_POINTS = 1_000_000
#: elements and bytes of one ``.npy`` array: 2^28 elements holds a 48-MP prediction five times
#: over (a 268-MP map) and is 1 GiB of float32; 2 GiB admits it as float64
NPY_MAX_ELEMENTS = 1 << 28
NPY_MAX_BYTES = 1 << 31
#: numeric arrays only: bool, signed and unsigned integers, floats (no objects, strings, records)
NPY_KINDS = "biuf"

_SCAN_BLOCK = 1 << 22


class FileRefused(ValueError):
    """A file that is not read, or not read whole; ``str(err)`` is ``"<where>: <reason>"``, where
    ``where`` is the path (``path:line`` for a line of a JSON Lines file)."""

    def __init__(self, where: PathLike, reason: str):
        super().__init__(f"{where}: {reason}")
        self.where = str(where)
        self.reason = reason


def _mib(size: int) -> str:
    return f"{size / (1 << 20):g} MiB"


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "a special file"


class _RegularFile:
    """An open regular file (``with`` it): ``handle`` and ``size``, or :class:`FileRefused`.

    Opened with ``O_NONBLOCK`` (a FIFO without a writer opens at once instead of waiting for one)
    and checked with ``fstat`` on the open descriptor, so a link swapped between a check and the
    open cannot point the read elsewhere."""

    def __init__(self, path: PathLike):
        self.path = Path(path)
        flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
        try:
            descriptor = os.open(self.path, flags)
        except FileNotFoundError:
            raise FileRefused(self.path, "no such file") from None
        except OSError as err:
            raise FileRefused(self.path, f"cannot be opened ({err.strerror or err})") from None
        status = os.fstat(descriptor)
        if not stat.S_ISREG(status.st_mode):
            os.close(descriptor)
            raise FileRefused(self.path, f"{_kind(status.st_mode)}, not a regular file: refused unread")
        self.size = status.st_size
        self.handle = os.fdopen(descriptor, "rb")

    def __enter__(self) -> _RegularFile:
        return self

    def __exit__(self, *exc) -> None:
        self.handle.close()


def read_bytes(path: PathLike, max_bytes: int = TEXT_MAX_BYTES) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them, or :class:`FileRefused`.

    The size is checked before reading, and at most ``max_bytes + 1`` bytes are read, so a file
    that grows while it is read is still refused within the cap."""
    with _RegularFile(path) as opened:
        if opened.size > max_bytes:
            raise FileRefused(path, f"{opened.size:,} bytes, over the cap of {_mib(max_bytes)} for this file")
        try:
            data = opened.handle.read(max_bytes + 1)
        except OSError as err:
            raise FileRefused(path, f"cannot be read ({err.strerror or err})") from None
    if len(data) > max_bytes:
        raise FileRefused(path, f"grew past the cap of {_mib(max_bytes)} while it was read (reading stopped at "
                                f"{len(data):,} bytes)")
    return data


def read_text(path: PathLike, max_bytes: int = TEXT_MAX_BYTES) -> str:
    """:func:`read_bytes` decoded as UTF-8 (:class:`FileRefused` naming the first bad byte otherwise)."""
    data = read_bytes(path, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise FileRefused(path, f"not UTF-8 text (byte {err.start})") from None


def json_depth(text: str | bytes) -> int:
    """How deep the arrays and objects of a JSON text nest (brackets inside strings not counted).

    A vectorized scan in blocks, without recursion: escaped backslashes and quotes are removed
    first, so every quote left opens or closes a string; a bracket counts where the number of
    quotes before it is even."""
    data = text.encode("utf-8") if isinstance(text, str) else bytes(text)
    data = data.replace(b"\\\\", b"").replace(b'\\"', b"")  # UTF-8 never puts an ASCII byte inside a character
    codes = np.frombuffer(data, np.uint8)
    deepest = level = quotes = 0
    for start in range(0, len(codes), _SCAN_BLOCK):
        block = codes[start : start + _SCAN_BLOCK]
        # a running count of quotes in uint8 keeps its parity through the wrap-around
        inside = (np.cumsum(block == ord('"'), dtype=np.uint8) + quotes) & 1
        quotes = int(inside[-1])
        opens = (block == ord("[")) | (block == ord("{"))
        closes = (block == ord("]")) | (block == ord("}"))
        outside = inside == 0
        steps = opens[outside].astype(np.int32) - closes[outside]
        if len(steps):
            levels = np.cumsum(steps) + level
            deepest, level = max(deepest, int(levels.max())), int(levels[-1])
    return deepest


def parse_json(text: str, where: str, max_depth: int = JSON_MAX_DEPTH):
    """``json.loads(text)`` once :func:`json_depth` is within ``max_depth``; a :class:`FileRefused`
    starting with ``where`` (a path, or ``path:line``) otherwise, or when the text is no JSON."""
    # fewer opening brackets than the cap cannot nest past it: a manifest line needs no scan
    depth = json_depth(text) if text.count("[") + text.count("{") > max_depth else 0
    if depth > max_depth:
        raise FileRefused(where, f"JSON nested {depth:,} levels deep, over the cap of {max_depth} levels")
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise FileRefused(where, f"malformed JSON ({err.msg} at line {err.lineno} column {err.colno})") from None


def read_json(path: PathLike, max_bytes: int = TEXT_MAX_BYTES, max_depth: int = JSON_MAX_DEPTH):
    """A JSON document from the regular file ``path`` within the byte and depth caps
    (:func:`read_text`, :func:`parse_json`); every failure a ``ValueError`` starting with the path."""
    return parse_json(read_text(path, max_bytes), str(path), max_depth)


def read_labelme(path: PathLike, max_polygon_points: int = POLYGON_MAX_POINTS,
                 max_points: int = ANNOTATION_MAX_POINTS) -> dict:
    """A LabelMe document (:func:`read_json`) with a ``shapes`` list whose shapes hold at most
    ``max_polygon_points`` points each and ``max_points`` in all, counted before anything builds
    geometry from them; a :class:`FileRefused` naming the shape and the cap otherwise."""
    document = read_json(path)
    shapes = document.get("shapes") if isinstance(document, dict) else None
    if not isinstance(shapes, list):
        raise FileRefused(path, "not a LabelMe annotation (no 'shapes' list)")
    total = 0
    for index, shape in enumerate(shapes):
        points = shape.get("points") if isinstance(shape, dict) else None
        count = len(points) if isinstance(points, list) else 0
        if count > max_polygon_points:
            raise FileRefused(path, f"shape {index} has {count:,} points, over the cap of {max_polygon_points:,} "
                                    "points per polygon")
        total += count
        if total > max_points:
            raise FileRefused(path, f"its shapes hold over {max_points:,} points, the cap per annotation file")
    return document


def read_npy(path: PathLike, max_elements: int = NPY_MAX_ELEMENTS, max_bytes: int = NPY_MAX_BYTES) -> np.ndarray:
    """A numeric ``.npy`` array, its header checked before a byte of data is allocated.

    The header (format 1.0 or 2.0) must declare a bool, integer or float dtype (no objects, so
    nothing is unpickled) and at most ``max_elements`` elements and ``max_bytes`` bytes; then
    exactly the declared bytes are read (a file shorter than its header says is refused).
    Every failure is a :class:`FileRefused` naming the file."""
    with _RegularFile(path) as opened:
        handle = opened.handle
        shape, fortran, dtype = _npy_header(path, handle)
        elements, needed = _npy_size(path, shape, dtype, max_elements, max_bytes)
        available = opened.size - handle.tell()
        if available < needed:
            raise FileRefused(path, f"truncated .npy: its header declares {needed:,} bytes of data, the file holds "
                                    f"{max(available, 0):,}")
        flat = np.empty(elements, dtype)
        _read_into(path, handle, memoryview(flat.view(np.uint8)), needed)
    if fortran:
        return flat.reshape(shape[::-1]).transpose()
    return flat.reshape(shape)


def _npy_header(path: PathLike, handle) -> tuple[tuple[int, ...], bool, np.dtype]:
    """``(shape, fortran_order, dtype)`` of a format 1.0 or 2.0 header, the dtype a numeric one."""
    from numpy.lib import format as npy

    try:
        version = npy.read_magic(handle)
        if version == (1, 0):
            shape, fortran, dtype = npy.read_array_header_1_0(handle)
        elif version == (2, 0):
            shape, fortran, dtype = npy.read_array_header_2_0(handle)
        else:
            raise FileRefused(path, f".npy format {version[0]}.{version[1]} is not read (1.0 and 2.0 are)")
    except FileRefused:
        raise
    except (ValueError, OSError, EOFError, SyntaxError) as err:
        raise FileRefused(path, f"unreadable .npy header ({err})") from None
    if dtype.hasobject or dtype.fields is not None or dtype.kind not in NPY_KINDS:
        raise FileRefused(path, f"dtype {dtype} refused: only bool, integer and float arrays are read")
    return shape, fortran, dtype


def _npy_size(path: PathLike, shape: tuple[int, ...], dtype: np.dtype, max_elements: int,
              max_bytes: int) -> tuple[int, int]:
    """``(elements, bytes)`` the header declares, each within its cap."""
    elements = 1
    for side in shape:
        elements *= int(side)
    if elements > max_elements:
        raise FileRefused(path, f"its header declares shape {tuple(shape)} = {elements:,} elements, over the "
                                f"cap of {max_elements:,} elements per array (refused before reading)")
    needed = elements * dtype.itemsize
    if needed > max_bytes:
        raise FileRefused(path, f"its header declares {needed:,} bytes of {dtype}, over the cap of "
                                f"{_mib(max_bytes)} per array (refused before reading)")
    return elements, needed


def _read_into(path: PathLike, handle, view: memoryview, needed: int) -> None:
    """Exactly ``needed`` bytes from ``handle`` into ``view``; a file that ends first is refused."""
    filled = 0
    while filled < needed:
        count = handle.readinto(view[filled:])
        if not count:
            raise FileRefused(path, f"truncated .npy: ended after {filled:,} of {needed:,} bytes of data")
        filled += count


def confined_path(base: Path, name: str, root: Path, where: str, hint: str = "") -> Path:
    """``base / name`` with every link resolved, or a ``ValueError`` starting with ``where`` (a
    ``file:line``, and ``hint`` after it) when it lies outside ``root``: an absolute path or ``..``
    that leaves it, or a link that points out of it. ``root`` is resolved too, so a data folder
    reached through a link of its own still holds its files."""
    try:
        resolved = (Path(base) / name).resolve()
    except (OSError, ValueError) as err:  # a NUL byte, a loop of links
        raise ValueError(f"{where}: {name!r} is no usable path ({err})") from None
    boundary = Path(root).resolve()
    if not resolved.is_relative_to(boundary):
        raise ValueError(f"{where}: {name!r} resolves to {resolved}, outside the data root {boundary}"
                         + (f"; {hint}" if hint else ""))
    return resolved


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
