"""The guarded reader: regular files only (a FIFO refused without hanging, a device never read),
byte, depth, point and element caps checked before the work they bound, and the data-root rule."""

from __future__ import annotations

import contextlib
import json
import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from mirage_gsd.io import (
    JSON_MAX_DEPTH,
    NPY_MAX_ELEMENTS,
    POLYGON_MAX_POINTS,
    FileRefused,
    confined_path,
    json_depth,
    load_map,
    read_bytes,
    read_json,
    read_labelme,
    read_npy,
)

from _costs import finishes, forked_cost


def refusal(call, path: Path, *words: str, seconds: float = 10.0) -> str:
    """The message of the :class:`FileRefused` ``call()`` raises within ``seconds``: it starts with
    ``path`` and holds every one of ``words``."""
    error = finishes(call, seconds)
    assert isinstance(error, FileRefused), repr(error)
    message = str(error)
    assert message.startswith(f"{path}: "), message
    for word in words:
        assert word in message, message
    return message


def npy_header(shape, descr: str = "<f8") -> bytes:
    """A complete ``.npy`` 1.0 header (magic, length, dict padded to 64 bytes) declaring ``shape``."""
    text = repr({"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    text += " " * (63 - (10 + len(text)) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin-1")


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "zz.json"
    os.mkfifo(path)
    yield path
    with contextlib.suppress(OSError):  # a reader stuck in open() (the bug under test) is let go by a writer
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))


# --- regular files only ---------------------------------------------------------------------------


def test_a_fifo_is_refused_without_waiting_for_a_writer(fifo):
    for read in (read_bytes, read_json, read_npy):
        refusal(lambda read=read: read(fifo), fifo, "FIFO", "not a regular file", seconds=5)


def test_a_device_and_a_link_to_it_are_refused_unread(tmp_path):
    link = tmp_path / "zz.json"
    link.symlink_to("/dev/zero")
    for path in (Path("/dev/zero"), link):
        for read in (read_bytes, read_json, read_labelme, read_npy):
            refusal(lambda read=read, path=path: read(path), path, "a device", seconds=5)


def test_a_folder_and_a_missing_file_are_refused_naming_the_path(tmp_path):
    refusal(lambda: read_json(tmp_path), tmp_path, "a folder")
    refusal(lambda: read_json(tmp_path / "nope.json"), tmp_path / "nope.json", "no such file")


def test_the_byte_cap_is_checked_before_reading_and_held_while_reading(tmp_path):
    big = tmp_path / "big.json"
    big.write_bytes(b" " * 1001)
    refusal(lambda: read_bytes(big, max_bytes=1000), big, "1,001 bytes", "over the cap")
    assert read_bytes(big, max_bytes=1001) == b" " * 1001
    # a file whose size says nothing (0 for /proc files) is read to the cap + 1 and no further
    maps = Path("/proc/self/maps")
    assert maps.stat().st_size == 0
    assert len(maps.read_bytes()) > 100
    refusal(lambda: read_bytes(maps, max_bytes=100), maps, "grew past the cap", "reading stopped at 101 bytes")


# --- JSON depth ----------------------------------------------------------------------------------


def test_a_deep_document_is_refused_before_json_recurses(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text('{"shapes": ' + "[" * 100_000 + "]" * 100_000 + "}")
    assert deep.stat().st_size < 250_000
    with pytest.raises(RecursionError):  # what json itself does with it
        json.loads(deep.read_text())
    refusal(lambda: read_json(deep), deep, "100,001 levels", f"cap of {JSON_MAX_DEPTH} levels", seconds=5)


def test_the_depth_scan_counts_brackets_outside_strings_only():
    inside = json.dumps({"a": ["[[[{{{", "\\[", 'say "[[["', "\\\\", "]]]"], "b": {"c": [[1]]}})
    assert json.loads(inside)
    assert json_depth(inside) == 4
    at_cap = "[" * JSON_MAX_DEPTH + "]" * JSON_MAX_DEPTH
    assert json_depth(at_cap) == JSON_MAX_DEPTH
    # bracket runs longer than the scan's block, and a string crossing a block boundary
    long = "[" * 3 + '"' + "[" * (5 << 20) + '"' + "]" * 3
    assert json_depth(long) == 3
    assert json_depth("[" * (5 << 20)) == 5 << 20


def test_json_at_the_cap_reads_and_one_level_more_is_refused(tmp_path):
    ok, deep = tmp_path / "ok.json", tmp_path / "deep.json"
    ok.write_text("[" * JSON_MAX_DEPTH + "]" * JSON_MAX_DEPTH)
    deep.write_text("[" * (JSON_MAX_DEPTH + 1) + "]" * (JSON_MAX_DEPTH + 1))
    assert isinstance(read_json(ok), list)
    refusal(lambda: read_json(deep), deep, f"{JSON_MAX_DEPTH + 1} levels")
    (tmp_path / "bad.json").write_text('{"a": 1,')
    refusal(lambda: read_json(tmp_path / "bad.json"), tmp_path / "bad.json", "malformed JSON")


# --- LabelMe points ------------------------------------------------------------------------------


def test_a_huge_polygon_is_refused_before_any_geometry_in_bounded_memory(tmp_path):
    huge = tmp_path / "huge.json"
    huge.write_text('{"shapes": [{"label": "illu", "points": [' + "[1.5, 2.5], " * 1_999_999 + "[1.5, 2.5]]}]}")

    def read() -> str:
        try:
            read_labelme(huge)
        except FileRefused as err:
            return str(err)
        return "read"

    cost = forked_cost(read, timeout=60)  # shapely and GEOS took 81 s and 4.6 GB on it before failing
    assert cost.value == f"{huge}: shape 0 has 2,000,000 points, over the cap of {POLYGON_MAX_POINTS:,} points per polygon"
    assert cost.peak_bytes < 768 << 20, (cost.peak_bytes / 2**20, cost.cpu_seconds)
    assert cost.cpu_seconds < 30, (cost.peak_bytes / 2**20, cost.cpu_seconds)


def test_the_points_of_all_shapes_count_towards_the_file_cap(tmp_path):
    many = tmp_path / "many.json"
    shapes = [{"label": "illu", "points": [[0, 0], [4, 0], [0, 4], [1, 1]]} for _ in range(30)]
    many.write_text(json.dumps({"shapes": shapes}))
    assert len(read_labelme(many, max_points=120)["shapes"]) == 30
    refusal(lambda: read_labelme(many, max_points=119), many, "over 119 points")
    refusal(lambda: read_labelme(many, max_polygon_points=3), many, "shape 0 has 4 points")


# --- .npy ----------------------------------------------------------------------------------------


def test_a_header_only_npy_bomb_is_refused_before_allocating(tmp_path):
    bomb = tmp_path / "bomb.npy"
    bomb.write_bytes(npy_header((100_000, 100_000)) + bytes(82))
    assert bomb.stat().st_size == 210
    with pytest.raises(MemoryError):  # numpy allocates what the header claims (80 GB)
        np.load(bomb)
    tracemalloc.start()
    try:
        refusal(lambda: read_npy(bomb), bomb, "10,000,000,000 elements", f"cap of {NPY_MAX_ELEMENTS:,}")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    refusal(lambda: load_map(bomb), bomb, "elements")


def test_npy_files_that_lie_or_hold_objects_are_refused(tmp_path):
    short = tmp_path / "short.npy"
    short.write_bytes(npy_header((10, 10), "<f4") + bytes(399))
    refusal(lambda: read_npy(short), short, "truncated", "400 bytes")
    objects = tmp_path / "objects.npy"
    np.save(objects, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    refusal(lambda: read_npy(objects), objects, "dtype object")
    text = tmp_path / "text.npy"
    np.save(text, np.array(["a", "b"]))
    refusal(lambda: read_npy(text), text, "only bool, integer and float")
    refusal(lambda: read_npy(short, max_bytes=399), short, "400 bytes", "over the cap")
    (tmp_path / "garbage.npy").write_bytes(b"not an npy file" * 8)
    refusal(lambda: read_npy(tmp_path / "garbage.npy"), tmp_path / "garbage.npy", "unreadable .npy header")


@pytest.mark.parametrize("array", [
    np.arange(12, dtype=np.float32).reshape(3, 4),
    np.asfortranarray(np.arange(24, dtype=">i2").reshape(2, 3, 4)),
    np.array([True, False, True]),
    np.float64(2.5),
    np.zeros((0, 3), np.uint8),
])
def test_ordinary_arrays_read_back_exactly(tmp_path, array):
    path = tmp_path / "a.npy"
    np.save(path, array)
    back = read_npy(path)
    assert back.dtype == array.dtype
    assert back.shape == array.shape
    np.testing.assert_array_equal(back, array)


# --- the data root -------------------------------------------------------------------------------


def test_paths_leaving_the_root_are_refused_links_resolved_first(tmp_path):
    root = tmp_path / "data"
    (root / "scenes").mkdir(parents=True)
    (root / "scenes" / "a.json").write_text("{}")
    outside = tmp_path / "secret.txt"
    outside.write_text("root:x:0:0")
    (root / "scenes" / "link.json").symlink_to(outside)
    assert confined_path(root, "scenes/a.json", root, "m.jsonl:1") == (root / "scenes" / "a.json").resolve()
    assert confined_path(root / "scenes", "../scenes/a.json", root, "m.jsonl:1").name == "a.json"
    for name in (str(outside), "../secret.txt", "scenes/../../secret.txt", "scenes/link.json", "/dev/zero"):
        with pytest.raises(ValueError) as info:
            confined_path(root, name, root, "m.jsonl:3: annotation")
        assert str(info.value).startswith(f"m.jsonl:3: annotation: {name!r} resolves to "), info.value
        assert f"outside the data root {root.resolve()}" in str(info.value)
    with pytest.raises(ValueError, match=r"^m.jsonl:4: image: 'a\\x00b' is no usable path"):
        confined_path(root, "a\x00b", root, "m.jsonl:4: image")
    # a data folder reached through a link of its own still holds its files
    (tmp_path / "alias").symlink_to(root)
    assert confined_path(tmp_path / "alias", "scenes/a.json", tmp_path / "alias", "m.jsonl:1").is_file()
