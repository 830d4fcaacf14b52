"""Photos: finding them under a folder or a glob (masks, labels and annotation folders left out)
and reading them as a viewer shows them (EXIF orientation applied)."""

from __future__ import annotations

import glob
import os
from pathlib import Path

import numpy as np

from mirage_gsd.io.images import ImageDecodeError, decode_image, image_header, rgb_float

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
ANNOTATION_FOLDER_WORDS = ("mask", "label")
ANNOTATION_FOLDERS = frozenset({
    "annotation", "annotations", "gt", "groundtruth", "ground_truth", "segmentationclass",
    "segmentationobject", "segmentationclassaug", "depth", "disparity",
})
ANNOTATION_STEM_SUFFIXES = ("_l", "_mask", "_masks", "_label", "_labels", "_gt", "_seg")


def _skipped_folder(name: str) -> bool:
    lower = name.lower()
    return lower.startswith(".") or lower in ANNOTATION_FOLDERS or any(w in lower for w in ANNOTATION_FOLDER_WORDS)


def _is_photo(path: Path) -> bool:
    if path.name.startswith(".") or path.suffix.lower() not in IMAGE_SUFFIXES:
        return False
    return not path.stem.lower().endswith(ANNOTATION_STEM_SUFFIXES)


def find_images(root: Path | str) -> list[Path]:
    """Photos under ``root`` (recursive, sorted by relative path), masks and labels left out.

    Raises ``FileNotFoundError`` when ``root`` is not a folder and ``ValueError`` naming the
    folder when it holds no usable image.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder of images")
    found = []
    for folder, subfolders, files in os.walk(root):
        # prune in place so os.walk never descends into annotation folders
        subfolders[:] = sorted(d for d in subfolders if not _skipped_folder(d))
        found.extend(Path(folder) / name for name in files if _is_photo(Path(name)))
    if not found:
        raise ValueError(
            f"{root}: no image found (searched recursively for {', '.join(IMAGE_SUFFIXES)}; "
            f"mask/label folders and *_L/*_mask files are skipped)"
        )
    return sorted(found, key=lambda p: p.relative_to(root).as_posix())


_GLOB_CHARACTERS = frozenset("*?[")


def resolve_images(spec: str | Path) -> tuple[Path, list[Path]]:
    """``(base folder, photos as sorted paths relative to it)`` for one photo, a folder or a glob.

    Raises ``FileNotFoundError`` / ``ValueError`` naming ``spec`` and ``data.predict_root``; two
    photos that would write the same output files (``x.png`` and ``x.jpg``) are refused.
    """
    text = str(spec)
    path = Path(text).expanduser()
    if path.is_file():
        root, found = path.parent, [Path(path.name)]
    elif path.is_dir():
        root = path
        found = [p.relative_to(root) for p in find_images(root)]
    elif _GLOB_CHARACTERS & set(text):
        matches = sorted(Path(p) for p in glob.glob(os.path.expanduser(text), recursive=True) if Path(p).is_file())
        if not matches:
            raise FileNotFoundError(f"{text}: the glob matches no file (data.predict_root)")
        root = Path(os.path.commonpath([str(p.parent.absolute()) for p in matches]))
        found = sorted(p.absolute().relative_to(root) for p in matches)
    else:
        raise FileNotFoundError(f"{text}: no such photo, folder or glob (data.predict_root)")
    stems: dict[Path, Path] = {}
    for relative in found:
        clash = stems.setdefault(relative.with_suffix(""), relative)
        if clash != relative:
            raise ValueError(f"{text}: {clash} and {relative} would write the same output files; rename one")
    return root, found


# per EXIF Orientation value, the numpy steps of PIL.ImageOps.exif_transpose's transpose
_ORIENTATION_STEPS = {
    2: lambda a: a[:, ::-1],  # FLIP_LEFT_RIGHT
    3: lambda a: a[::-1, ::-1],  # ROTATE_180
    4: lambda a: a[::-1],  # FLIP_TOP_BOTTOM
    5: lambda a: np.swapaxes(a, 0, 1),  # TRANSPOSE
    6: lambda a: np.rot90(a, -1),  # ROTATE_270 (PIL rotates counter-clockwise)
    7: lambda a: np.rot90(a, 2).swapaxes(0, 1),  # TRANSVERSE
    8: lambda a: np.rot90(a, 1),  # ROTATE_90
}


def exif_orientation(path: str | Path) -> int:
    """The EXIF Orientation of an image file (1 = as stored; also for files without EXIF)."""
    try:
        return image_header(path).orientation
    except ImageDecodeError:
        return 1  # load_image reports an unreadable file


def orient(pixels: np.ndarray, orientation: int) -> np.ndarray:
    """``pixels`` (H, W[, C]) turned as EXIF ``orientation`` asks (PIL's ``exif_transpose``)."""
    step = _ORIENTATION_STEPS.get(orientation)
    return pixels if step is None else np.ascontiguousarray(step(pixels))


def load_photo(path: str | Path) -> np.ndarray:
    """A photo as float32 RGB (H, W, 3) in [0, 1] as a viewer shows it: :func:`mirage_gsd.io.load_image`
    (8/16-bit, gray, alpha; :class:`~mirage_gsd.io.ImageDecodeError` naming the file) with EXIF
    orientation applied. ``load_image`` alone keeps the stored pixels, which point annotations
    made on them expect; a phone JPEG with Orientation=6 needs this to come out upright.

    The decoded pixels are turned before they become float (a turn copies, and a copy of 8-bit
    pixels is a quarter of a float32 one)."""
    return rgb_float(orient(decode_image(path), exif_orientation(path)), path)


def photo_size(path: str | Path) -> tuple[int, int]:
    """(H, W) of a photo after EXIF orientation, from its header; ``(0, 0)`` if it has none."""
    try:
        header = image_header(path)
    except ImageDecodeError:
        return (0, 0)  # load_photo refuses it later, naming the file and why
    return (header.width, header.height) if header.orientation in (5, 6, 7, 8) else (header.height, header.width)
