"""Shared fixtures: a writable copy of the small 3D-Mirage benchmark and a LabelMe scene writer."""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
from pathlib import Path

import cv2
import numpy as np
import pytest

from _paths import FIXTURE_ROOT


def pytest_configure(config):
    """One torch thread in the test process and in every process a test starts, set before any test
    module imports torch (OpenMP reads its wait policy then): `make test` runs two workers on a
    two-core machine, and a serial run at torch's default (a thread per core) spins its OpenMP
    workers whenever the machine is busy (tests/gsd alone: 166 s at one thread, over 640 s at two,
    at load 7). The suite's tiny models gain nothing from more threads."""
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(1)
    # a suite started in the background by a script inherits Ctrl-C ignored, and the commands keep an
    # ignored SIGINT ignored (as Python does): the tests that send one, in-process or to a child, need it live
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


IMAGE_MODES = ("rgb", "gray", "rgba", "16bit")


def _make_writable(root: Path) -> None:
    # copytree keeps the fixture's read-only bits; the copies must be editable (and removable)
    for folder, _, files in os.walk(root):
        os.chmod(folder, os.stat(folder).st_mode | stat.S_IWUSR | stat.S_IXUSR | stat.S_IRUSR)
        for name in files:
            path = os.path.join(folder, name)
            os.chmod(path, os.stat(path).st_mode | stat.S_IWUSR | stat.S_IRUSR)


def pytest_collection_modifyitems(config, items):
    """Modules holding a ``slow`` test run first, in their order; the rest keep theirs. ``make test``'s
    two workers take whole modules (a module fixture is built once), and a long module handed out
    last would leave one worker idle while the other finishes it."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)


@pytest.fixture
def mirage_small(tmp_path: Path) -> Path:
    """A writable copy of ``shared/fixtures/mirage_small`` (the original is read-only)."""
    copy = tmp_path / "mirage_small"
    shutil.copytree(FIXTURE_ROOT, copy)
    _make_writable(copy)
    return copy


def scene_pixels(size: tuple[int, int], image_mode: str = "rgb") -> tuple[np.ndarray, np.ndarray]:
    """What to write for a ``(w, h)`` image in ``image_mode`` and what ``load_image`` must return.

    Returns ``(stored, expected)``: ``stored`` in OpenCV channel order (BGR / BGRA / single
    channel, uint8 or uint16) and ``expected`` float32 (h, w, 3) RGB in [0, 1].
    """
    width, height = size
    ys, xs = np.mgrid[0:height, 0:width]
    red = (7 * xs + 3 * ys) % 256
    green = (255 - 5 * xs) % 256
    blue = (11 * ys + 40) % 256
    if image_mode == "rgb":
        stored = np.stack([blue, green, red], -1).astype(np.uint8)
        expected = np.stack([red, green, blue], -1) / 255.0
    elif image_mode == "gray":
        stored = red.astype(np.uint8)
        expected = np.repeat(red[..., None], 3, -1) / 255.0
    elif image_mode == "rgba":
        alpha = np.full_like(red, 90)
        stored = np.stack([blue, green, red, alpha], -1).astype(np.uint8)
        expected = np.stack([red, green, blue], -1) / 255.0  # alpha dropped, not composited
    elif image_mode == "16bit":
        # values that are not multiples of 257, so an 8-bit read would be caught
        red16, green16, blue16 = red * 251 + 13, green * 199 + 7, blue * 255 + 100
        stored = np.stack([blue16, green16, red16], -1).astype(np.uint16)
        expected = np.stack([red16, green16, blue16], -1) / 65535.0
    else:
        raise ValueError(f"unknown image_mode {image_mode!r}; expected one of {IMAGE_MODES}")
    return stored, expected.astype(np.float32)


def write_scene(
    folder: Path,
    key: str,
    polygons,
    size: tuple[int, int],
    labels=None,
    image_mode: str = "rgb",
    image: bool = True,
) -> Path:
    """Write ``<key>.png`` (``size`` = (w, h)) and a LabelMe ``<key>.json`` with ``polygons``.

    ``labels`` gives one label per polygon (default all ``"illu"``). Returns the JSON path.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    width, height = size
    labels = ["illu"] * len(polygons) if labels is None else list(labels)
    if len(labels) != len(polygons):
        raise ValueError(f"{len(labels)} labels for {len(polygons)} polygons")
    if image:
        stored, _ = scene_pixels(size, image_mode)
        if not cv2.imwrite(str(folder / f"{key}.png"), stored):
            raise OSError(f"{folder / key}.png: OpenCV could not write it")
    shapes = [
        {"label": label, "points": [[float(x), float(y)] for x, y in polygon], "group_id": None,
         "shape_type": "polygon", "flags": {}}
        for polygon, label in zip(polygons, labels, strict=True)
    ]
    document = {"version": "5.0.1", "flags": {}, "shapes": shapes, "imagePath": f"{key}.png",
                "imageData": None, "imageWidth": width, "imageHeight": height}
    path = folder / f"{key}.json"
    path.write_text(json.dumps(document), encoding="utf-8")
    return path


@pytest.fixture(name="write_scene")
def write_scene_fixture():
    """The :func:`write_scene` helper (tests take it as a fixture: no conftest import)."""
    return write_scene


@pytest.fixture(name="scene_pixels")
def scene_pixels_fixture():
    """The :func:`scene_pixels` helper: what a written image holds and how it must load."""
    return scene_pixels
