"""File readers shared by the data sets and benchmarks: images, scalar maps, binary masks, and
the checkpoints the commands are given (:func:`read_checkpoint`: never runs a file's code, a
garbage file is one line).

Everything is read with OpenCV (``cv2.IMREAD_UNCHANGED``) so bit depth and alpha survive the
read, then converted here, once, to what the rest of the code expects:

* :func:`load_image`: float32 ``(H, W, 3)`` RGB in [0, 1], whatever the file holds (grayscale,
  BGR, BGRA, 8- or 16-bit).
* :func:`load_map`: float32 ``(H, W)`` scalar map (depth, disparity) from ``.npy``, ``.pfm`` or a
  16-bit PNG divided by a scale (1000 for NYUv2 millimetres, 256 for KITTI).
* :func:`load_mask`: bool ``(H, W)``, True where any colour channel is non-zero.

Every failure is a ``ValueError`` whose message starts with the offending path; a file that
cannot be turned into pixels (missing, undecodable, truncated) raises its subclass
:class:`ImageDecodeError`, so a loop over many images can skip that one and go on. OpenCV
decodes a truncated JPEG into grey rows without an error, so JPEG and PNG files are checked for
their end marker (EOI, IEND) before decoding.
``IMREAD_UNCHANGED`` ignores EXIF orientation: pixels come back as stored, which is what
point annotations made on the stored pixels (DA-2K, DIW) expect.

Every reader of the project (scenes, photos, negatives, archives, the world, the probe) goes
through one guarded decoder, :func:`decode_image`: the header is read first (PIL reads width and
height without decoding) and an image over the pixel budget (:func:`pixel_budget`, 50 MP unless
``--max-image-pixels`` / ``MIRAGE_MAX_IMAGE_PIXELS`` raise it), a file larger than its pixels can
need, or one that is no image at all is an :class:`ImageDecodeError` before a byte is decoded.
"""

from __future__ import annotations

import glob
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

PathLike = str | os.PathLike

__all__ = ["ImageDecodeError", "ImageHeader", "UnsafeCheckpoint", "check_complete", "check_structure", "decode_image",
           "image_header", "load_image", "load_map", "load_mask", "pixel_budget", "read_checkpoint"]

_JPEG_START, _JPEG_SCAN, _JPEG_END = b"\xff\xd8", b"\xff\xda", b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class ImageDecodeError(ValueError):
    """An image file that cannot be read as pixels; ``path`` names it, the message starts with it."""

    def __init__(self, path: PathLike, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


def _jpeg_problem(data: bytes) -> str | None:
    """Why a JPEG byte string is incomplete, or None.

    Header segments are skipped by their lengths (an EXIF thumbnail carries its own EOI); after
    the first scan, byte stuffing keeps ``FF D9`` out of the entropy-coded data, so the first one
    found is the image's end (bytes appended after it, as in motion photos, are allowed).
    """
    position = 2
    while True:
        if position + 4 > len(data):
            return "truncated JPEG (ends inside its header)"
        if data[position] != 0xFF:
            return f"malformed JPEG (no marker at byte {position})"
        marker = data[position + 1]
        if marker == 0xFF:  # fill bytes before a marker
            position += 1
            continue
        if marker == 0xDA:
            break
        if marker == 0xD9:
            return "malformed JPEG (ends before its first scan)"
        position += 2 + int.from_bytes(data[position + 2 : position + 4], "big")
    if data.find(_JPEG_END, position + 2) < 0:
        return "truncated JPEG (no end-of-image marker after its scan data)"
    return None


def _png_problem(data: bytes) -> str | None:
    """Why a PNG byte string is incomplete (chunks walked by their lengths up to IEND), or None."""
    position = len(_PNG_SIGNATURE)
    while position + 8 <= len(data):
        length = int.from_bytes(data[position : position + 4], "big")
        kind = data[position + 4 : position + 8]
        end = position + 12 + length  # length, type, data, CRC
        if end > len(data):
            return f"truncated PNG (its {kind.decode('latin-1')!r} chunk runs past the end of the file)"
        if kind == b"IEND":
            return None
        position = end
    return "truncated PNG (no IEND chunk)"


def check_complete(path: PathLike, data: bytes) -> None:
    """Raise :class:`ImageDecodeError` if ``data`` (the bytes of ``path``) is a JPEG or PNG cut short.

    Other formats pass: OpenCV refuses those it cannot decode itself.
    """
    if data.startswith(_JPEG_START):
        problem = _jpeg_problem(data)
    elif data.startswith(_PNG_SIGNATURE):
        problem = _png_problem(data)
    else:
        problem = None
    if problem is not None:
        raise ImageDecodeError(path, problem)


# --- the guarded decoder: the header is checked before any pixel is decoded ------------------

#: top-level flag and environment variable that set the pixel budget of every image read
PIXEL_BUDGET_FLAG = "--max-image-pixels"
PIXEL_BUDGET_ENV = "MIRAGE_MAX_IMAGE_PIXELS"
#: 50 MP admits every phone camera's photo (12-50 MP) and 45-50 MP full-frame cameras; decoded as
#: float32 RGB (12 bytes a pixel) such a photo already takes 600 MB of a data-loader worker
DEFAULT_PIXEL_BUDGET = 50_000_000
#: no encoding read here needs more than 32 bytes a pixel (4 channels of float64, uncompressed);
#: the slack holds metadata, ICC profiles and the video a motion photo appends after its image
MAX_BYTES_PER_PIXEL = 32
FILE_SLACK_BYTES = 8 << 20


def pixel_budget() -> int:
    """The most pixels (width x height) an image may have: ``MIRAGE_MAX_IMAGE_PIXELS`` (set by
    ``python -m mirage_gsd --max-image-pixels N``), else :data:`DEFAULT_PIXEL_BUDGET`.

    Raises ``ValueError`` naming the variable when it is not a positive whole number.
    """
    text = os.environ.get(PIXEL_BUDGET_ENV, "").strip()
    if not text:
        return DEFAULT_PIXEL_BUDGET
    try:
        number = float(text)  # 60000000, 60_000_000 and 6e7 all say the same
    except ValueError:
        number = float("nan")
    if not (number.is_integer() and number >= 1):
        raise ValueError(f"{PIXEL_BUDGET_ENV}={text!r}: the pixel budget must be a positive whole number "
                         f"(width x height, e.g. {DEFAULT_PIXEL_BUDGET}); set it with python -m mirage_gsd "
                         f"{PIXEL_BUDGET_FLAG} N")
    return int(number)


def _megapixels(pixels: int) -> str:
    return f"{pixels / 1e6:.1f} MP"


@dataclass(frozen=True)
class ImageHeader:
    """What an image file says about itself before decoding: PIL's ``format`` name, the stored
    ``width`` x ``height`` and the EXIF ``orientation`` (1 = as stored)."""

    format: str
    width: int
    height: int
    orientation: int = 1

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def byte_limit(self) -> int:
        """The largest file (or archive member) an image of this size can honestly take."""
        return self.pixels * MAX_BYTES_PER_PIXEL + FILE_SLACK_BYTES


def image_header(path: PathLike, data: bytes | BinaryIO | None = None, budget: int | None = None) -> ImageHeader:
    """The header of the image ``path`` (or of ``data``: its first bytes, or the file already
    open), checked against the pixel budget (default :func:`pixel_budget`) without decoding a pixel.

    Raises :class:`ImageDecodeError` naming ``path`` when it is missing, not an image PIL knows
    (JPEG, PNG, WebP, BMP, TIFF, PPM/PFM, ...), or over the budget (a decompression bomb: a few
    hundred bytes of PNG can claim 30000x30000 pixels).
    """
    import io as bytes_io
    import warnings

    from PIL import Image, UnidentifiedImageError

    budget = pixel_budget() if budget is None else budget
    limit = Image.MAX_IMAGE_PIXELS
    if limit is not None and budget > limit:
        # PIL refuses above twice its own limit whatever the caller allows: a budget raised past it
        # lifts PIL's limit to the budget for the rest of the process
        Image.MAX_IMAGE_PIXELS = budget
    if data is None:
        if not Path(path).is_file():
            raise ImageDecodeError(path, "no such file" if not Path(path).exists() else "not a regular file")
        if Path(path).stat().st_size == 0:
            raise ImageDecodeError(path, "empty file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the budget below decides
            source = Path(path) if data is None else bytes_io.BytesIO(data) if isinstance(data, bytes) else data
            with Image.open(source) as image:  # a file object given stays open
                width, height = image.size
                name = image.format or "image"
                # PNG's getexif decodes the whole image to look for a late eXIf chunk: only an early one counts
                has_exif = name != "PNG" or "exif" in image.info
                try:
                    orientation = int(image.getexif().get(EXIF_ORIENTATION, 1)) if has_exif else 1
                except Exception:  # noqa: BLE001 - a broken EXIF block means "as stored"
                    orientation = 1
    except Image.DecompressionBombError as error:
        # PIL's own check, at twice its limit, came first: its message holds the pixel count
        claimed = re.search(r"\((\d+) pixels\)", str(error))
        size = f"{_megapixels(int(claimed.group(1)))}, " if claimed else ""
        raise ImageDecodeError(path, f"a decompression bomb ({size}over the pixel budget of {_megapixels(budget)} "
                                     f"and PIL's limit; refused from its header, not decoded)") from None
    except UnidentifiedImageError:
        raise ImageDecodeError(path, "not an image (no JPEG, PNG, WebP, BMP, TIFF or other header PIL knows)") from None
    except (OSError, ValueError, SyntaxError, EOFError, struct.error) as error:
        raise ImageDecodeError(path, f"unreadable image header ({error})") from None
    header = ImageHeader(name, int(width), int(height), orientation)
    if header.pixels > budget:
        raise ImageDecodeError(
            path, f"{width}x{height} = {_megapixels(header.pixels)} is over the pixel budget of "
                  f"{_megapixels(budget)} (refused from its header, not decoded; raise it with python -m "
                  f"mirage_gsd {PIXEL_BUDGET_FLAG} N or {PIXEL_BUDGET_ENV}=N)")
    return header


def decode_image(path: PathLike, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """The one guarded image decoder: the pixels of ``path`` as OpenCV decodes them (``flags``:
    as stored by default; bit depth and alpha kept).

    Before decoding: :func:`image_header` (an image, within the pixel budget), the file no larger
    than such an image can be, and :func:`check_complete` (no truncated JPEG/PNG). Every failure is
    an :class:`ImageDecodeError` naming the file, so a loop over many images skips that one.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageDecodeError(path, "no such file" if not path.exists() else "not a regular file")
    try:
        with open(path, "rb") as handle:  # one open for the header and the bytes
            size = os.fstat(handle.fileno()).st_size
            if size == 0:
                raise ImageDecodeError(path, "empty file")
            header = image_header(path, handle)
            if size > header.byte_limit:
                raise ImageDecodeError(path, f"{size} bytes, more than a {header.width}x{header.height} "
                                             f"{header.format} can take ({header.byte_limit})")
            handle.seek(0)
            data = handle.read()
    except OSError as error:
        raise ImageDecodeError(path, f"cannot be read ({error.strerror or error})") from None
    check_complete(path, data)
    # decode from the bytes already read: one read, and non-ASCII paths work on every platform
    pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if pixels is None:
        raise ImageDecodeError(path, "OpenCV cannot decode it as an image")
    if flags == cv2.IMREAD_UNCHANGED and pixels.shape[:2] != (header.height, header.width):
        raise ImageDecodeError(path, f"decoded as {pixels.shape[1]}x{pixels.shape[0]}, its header says "
                                     f"{header.width}x{header.height}")
    return pixels


def _to_unit_range(path: PathLike, pixels: np.ndarray) -> np.ndarray:
    if pixels.dtype == np.uint8:
        return pixels.astype(np.float32) / 255.0
    if pixels.dtype == np.uint16:
        return pixels.astype(np.float32) / 65535.0
    if pixels.dtype in (np.float32, np.float64):
        # float images (EXR/TIFF) are taken as already in [0, 1]; clip the overshoot of HDR files
        return np.clip(pixels.astype(np.float32), 0.0, 1.0)
    raise ImageDecodeError(path, f"unsupported pixel type {pixels.dtype} (expected uint8, uint16 or float)")


def load_image(path: PathLike) -> np.ndarray:
    """Read an image as float32 RGB in [0, 1], shape ``(H, W, 3)``.

    Grayscale is repeated to three channels, alpha is dropped (not composited), 16-bit files
    are divided by 65535, 8-bit by 255. Raises :class:`ImageDecodeError` for a missing,
    undecodable or truncated file.
    """
    pixels = decode_image(path)
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    if pixels.ndim == 2:
        rgb = np.repeat(pixels[:, :, None], 3, axis=2)
    elif pixels.ndim == 3 and pixels.shape[2] == 3:
        rgb = cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    elif pixels.ndim == 3 and pixels.shape[2] == 4:
        rgb = cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGB)
    else:
        raise ImageDecodeError(path, f"unsupported image layout {pixels.shape}")
    return np.ascontiguousarray(_to_unit_range(path, rgb))


def load_map(path: PathLike, png_scale: float = 1.0, allow_8bit: bool = False) -> np.ndarray:
    """Read a scalar map (depth, disparity) as float32 ``(H, W)``.

    * ``.npy``: taken as is (already in metres / pixels); ``(H, W)``, ``(1, H, W)`` or
      ``(H, W, 1)`` accepted.
    * ``.pfm``: taken as is (Scene Flow-style disparity).
    * image files (PNG, TIFF): integer values divided by ``png_scale`` (NYUv2 1000: mm -> m;
      KITTI 256). An 8-bit file is refused unless ``allow_8bit``: it is almost always a
      colour-mapped visualisation, not data.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        try:
            values = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise ValueError(f"{path}: cannot be read as a .npy array ({error})") from None
        if values.ndim == 3 and values.shape[0] == 1:
            values = values[0]
        elif values.ndim == 3 and values.shape[-1] == 1:
            values = values[..., 0]
        if values.ndim != 2:
            raise ValueError(f"{path}: expected a (H, W) array, got shape {values.shape}")
        return values.astype(np.float32)
    if suffix == ".pfm":
        # OpenCV reads PFM (either byte order, rows stored bottom to top); a colour PF keeps its first channel
        pixels = decode_image(path)
        return np.ascontiguousarray(pixels[:, :, -1] if pixels.ndim == 3 else pixels, dtype=np.float32)
    pixels = decode_image(path)
    if pixels.ndim == 3:
        if pixels.shape[2] != 1:
            raise ValueError(f"{path}: a scalar map must have one channel, got {pixels.shape[2]}")
        pixels = pixels[:, :, 0]
    if pixels.dtype == np.uint8 and not allow_8bit:
        raise ValueError(f"{path}: 8-bit map (a visualisation?); expected 16-bit PNG, .npy or .pfm")
    if pixels.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise ValueError(f"{path}: unsupported pixel type {pixels.dtype}")
    return pixels.astype(np.float32) / np.float32(png_scale)


def load_mask(path: PathLike) -> np.ndarray:
    """Read a binary mask as bool ``(H, W)``: True where any colour channel is non-zero (alpha ignored).

    ``.npy`` masks are accepted too (non-zero is True).
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        values = load_map(path)
        return values != 0
    pixels = decode_image(path)
    if pixels.ndim == 3:
        # alpha is opaque everywhere in most files: only the colour channels carry the mask
        pixels = pixels[:, :, :3].max(axis=2)
    return pixels != 0


#: top-level flag and environment variable that let :func:`read_checkpoint` unpickle anything
TRUST_FLAG = "--trust-checkpoint"
TRUST_ENV = "MIRAGE_TRUST_CHECKPOINT"


class UnsafeCheckpoint(ValueError):
    """A checkpoint that needs code run to open it (an unpickled class or function outside the
    allow-list); the message names the file, the refused type and the opt-in."""


#: the values of :data:`TRUST_ENV` read as yes and as no (any case); anything else is refused
TRUST_YES = ("1", "true", "yes", "on")
TRUST_NO = ("", "0", "false", "no", "off")


def trust_checkpoints() -> bool:
    """True when the user opted in (``python -m mirage_gsd --trust-checkpoint ...`` or
    ``MIRAGE_TRUST_CHECKPOINT=1``) to unpickle checkpoints they wrote themselves.

    ``1/true/yes/on`` mean yes, unset or ``0/false/no/off`` no; any other value is a ``ValueError``
    naming the variable: a misspelt "no" must not open a file with full unpickling."""
    value = os.environ.get(TRUST_ENV, "").strip().lower()
    if value in TRUST_YES:
        return True
    if value in TRUST_NO:
        return False
    raise ValueError(f"{TRUST_ENV}={os.environ[TRUST_ENV]!r}: not understood; use one of {'/'.join(TRUST_YES)} "
                     f"to trust checkpoints you wrote yourself, or {'/'.join(TRUST_NO[1:])} (or unset it) not to")


def refused_type(error: BaseException) -> str | None:
    """The class or function a ``weights_only`` load refused (``posix.system``), or None when the
    error is not such a refusal (a truncated file, a zip error, bytes that are no pickle)."""
    match = re.search(r"GLOBAL ([\w.]+)", str(error))
    return match.group(1) if match else None


def _load_failure(error: BaseException) -> str:
    """The line of a ``torch.load`` error that says what was wrong (torch's weights-only errors
    open with a paragraph of advice)."""
    text = str(error).strip()
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].strip()
    return text.splitlines()[0] if text else type(error).__name__


def unsafe_checkpoint(where: str, error: BaseException) -> UnsafeCheckpoint:
    """The one-line refusal for ``where`` (a path, prefixed by its option) from a load's error."""
    return UnsafeCheckpoint(
        f"{where}: refused to open: it needs unpickling of {refused_type(error)}, which could run code "
        f"(checkpoints of this project hold tensors and plain values only); only for a file you wrote "
        f"yourself with an older mirage-gsd: python -m mirage_gsd {TRUST_FLAG} <command> ... "
        f"(or {TRUST_ENV}=1)"
    )


#: the most a checkpoint's values may hold, counted as a walk meets them (a value referenced twice
#: counts twice), and how deep they may nest: far above what a run writes (a full-encoder
#: finetune of DAv2-L with its optimizer state holds about 10,000), far below what a walk over
#: them (a copy, a comparison, a config merge) needs minutes or gigabytes for
CHECKPOINT_MAX_ELEMENTS = 1_000_000
CHECKPOINT_MAX_DEPTH = 32
_CONTAINERS = (dict, list, tuple, set, frozenset)
_END = object()


def _children(container):
    if isinstance(container, dict):
        for key, item in container.items():
            yield key
            yield item
    else:
        yield from container


def check_structure(value, where: str, max_elements: int = CHECKPOINT_MAX_ELEMENTS,
                    max_depth: int = CHECKPOINT_MAX_DEPTH) -> None:
    """Refuse, with a ``ValueError`` naming ``where``, nested containers that hold themselves (a
    cycle), nest deeper than ``max_depth`` or would take a walk over more than ``max_elements``
    elements.

    Each distinct container is visited once and its walked size remembered by identity, so a
    list of two references to one list of two references ... (2^40 elements in a few hundred
    bytes of pickle) costs as many steps as it has distinct containers and is refused as soon as
    the count passes the budget; the walk's own stack is at most ``max_depth`` deep.
    """
    if not isinstance(value, _CONTAINERS):
        return
    finished: dict[int, int] = {}  # id -> walked size of a container whose walk is complete
    on_path = {id(value)}
    frames = [[value, _children(value), 1]]  # container, its remaining children, walked size so far
    while frames:
        frame = frames[-1]
        child = next(frame[1], _END)
        if child is _END:
            frames.pop()
            on_path.discard(id(frame[0]))
            finished[id(frame[0])] = frame[2]
            if not frames:
                return
            frames[-1][2] += frame[2]
        elif not isinstance(child, _CONTAINERS):
            frame[2] += 1
        elif id(child) in finished:
            frame[2] += finished[id(child)]
        elif id(child) in on_path:
            raise ValueError(f"{where}: refused: a {type(child).__name__} in it contains itself (a cycle)")
        elif len(frames) >= max_depth:
            raise ValueError(f"{where}: refused: its values nest deeper than {max_depth} levels")
        else:
            on_path.add(id(child))
            frames.append([child, _children(child), 1])
            continue
        if frames[-1][2] > max_elements:
            raise ValueError(f"{where}: refused: walking its values would visit more than {max_elements:,} "
                             "elements (references to the same value count each time)")


def _check_state_dict(state_dict, where: str) -> None:
    """A Lightning ``state_dict``: names (str) to tensors, or a ``ValueError`` naming the first key that is not."""
    import torch

    if not isinstance(state_dict, dict):
        raise ValueError(f"{where}: its 'state_dict' is a {type(state_dict).__name__}, not a mapping of names to tensors")
    for key, tensor in state_dict.items():
        if not isinstance(key, str):
            raise ValueError(f"{where}: state_dict key {key!r} is not a name")
        if not isinstance(tensor, torch.Tensor):
            raise ValueError(f"{where}: state_dict[{key!r}] is a {type(tensor).__name__}, not a tensor")


def read_checkpoint(path: PathLike, option: str | None = None, trust: bool | None = None) -> dict:
    """A Lightning checkpoint as a dict (on the CPU), or a ``ValueError`` naming the file.

    Loaded with ``torch.load(weights_only=True)``: tensors, plain Python values and the classes a
    module registered with ``torch.serialization.add_safe_globals`` (the project's own, see
    :mod:`mirage_gsd.gsd.lora`), never an arbitrary object: a file that needs more raises
    :class:`UnsafeCheckpoint` and nothing in it runs. ``trust`` (default: :func:`trust_checkpoints`)
    lifts that for a file the user wrote themselves.

    A missing, truncated or foreign file fails inside ``torch.load`` with whatever the unpickler
    met first (``invalid load key``, ``invalid literal for int()``, a zip error); the message here
    says which file and that it is not a checkpoint. ``option`` (e.g. ``"ckpt_path"``) prefixes it.
    Then, before anything walks the values, :func:`check_structure` refuses cycles and values past
    :data:`CHECKPOINT_MAX_DEPTH` / :data:`CHECKPOINT_MAX_ELEMENTS`, and the ``state_dict`` must map
    names to tensors. What the values mean (hyper-parameters, tensor shapes) is checked by the
    GSD checkpoint format, :mod:`mirage_gsd.gsd.hparams`.
    """
    import torch

    path = Path(path)
    where = f"{option}: {path}" if option else str(path)
    if not path.is_file():
        raise ValueError(f"{where}: no such checkpoint file")
    trusted = trust_checkpoints() if trust is None else trust
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=not trusted)
    except Exception as error:  # noqa: BLE001 - any failure to unpickle means "not a checkpoint"
        if not trusted and refused_type(error) is not None:
            raise unsafe_checkpoint(where, error) from None
        raise ValueError(f"{where}: not a readable checkpoint ({_load_failure(error)[:120]})") from None
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise ValueError(f"{where}: not a Lightning checkpoint (no 'state_dict')")
    check_structure(checkpoint, where)  # before anything walks it
    _check_state_dict(checkpoint["state_dict"], where)
    return checkpoint


def image_tensor(image: np.ndarray):
    """(H, W, C) image -> (C, H, W) float32 tensor: the one image-to-tensor conversion
    (:func:`kornia.utils.image_to_tensor` on a contiguous float32 copy)."""
    from kornia.utils import image_to_tensor

    return image_to_tensor(np.ascontiguousarray(image, dtype=np.float32), keepdim=True)


def file_digest(path: PathLike) -> str:
    """``sha256:<hex>`` of a file's bytes: what a result file records of the checkpoint it scored."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return f"sha256:{digest.hexdigest()}"


def plain_values(value):
    """``value`` as plain Python (dicts, lists, str, numbers, bool, None): dataclasses and
    namespaces (anything with ``as_dict``) become dicts, paths strings, tuples lists. What the
    project writes into a checkpoint goes through this, so ``weights_only`` reads it back."""
    import dataclasses

    if hasattr(value, "as_dict") and callable(value.as_dict):  # jsonargparse.Namespace
        return plain_values(value.as_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return plain_values(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {key: plain_values(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_values(item) for item in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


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


# --- photos: finding them, reading them as a viewer shows them ------------------------------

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


# EXIF Orientation tag and, per value, the numpy steps of PIL.ImageOps.exif_transpose's transpose
EXIF_ORIENTATION = 0x0112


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
    made on them expect; a phone JPEG with Orientation=6 needs this to come out upright."""
    return orient(load_image(path), exif_orientation(path))


def photo_size(path: str | Path) -> tuple[int, int]:
    """(H, W) of a photo after EXIF orientation, from its header; ``(0, 0)`` if it has none."""
    try:
        header = image_header(path)
    except ImageDecodeError:
        return (0, 0)  # load_photo refuses it later, naming the file and why
    return (header.width, header.height) if header.orientation in (5, 6, 7, 8) else (header.height, header.width)
