"""Depth maps from Python: one inference path shared by ``predict``, this API and the exports.

    from mirage_gsd.api import load_model
    model = load_model("runs/quickstart/checkpoints/gsd-epoch=2-step=200.ckpt")  # or an export folder,
    depth = model.infer("photo.jpg")                                           # or a plugin name
    depth.shape == (H, W)  # numpy float32 at the photo's resolution, EXIF orientation applied

The path, in the spirit of Depth-Anything-V2's ``infer_image``: the photo as a camera shows it
(:func:`load_photo`: EXIF orientation applied like ``PIL.ImageOps.exif_transpose``) goes to the
backbone at its own resolution; the adapter applies its library processor's rule (DPT: keep the
aspect, sides a multiple of 14; ZoeDepth: reflect padding and its size rule; Marigold: longer side
to the processing resolution) and the network output is brought back to the photo's size the way
that library's pipeline does it (:func:`infer_batch`). ``transformers.pipeline("depth-estimation",
model=EXPORT)`` on a merged dpt_dinov2 export therefore gives the same depth (tests/test_api.py).
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path
from typing import Any, Iterator, Literal

import numpy as np
import torch
import torch.nn.functional as F

from mirage_gsd.io import load_image

__all__ = ["DepthModel", "infer_batch", "load_model", "load_photo"]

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
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:  # reads the header only
            return int(image.getexif().get(EXIF_ORIENTATION, 1))
    except (OSError, UnidentifiedImageError, ValueError, TypeError):
        return 1  # load_image reports an unreadable file; a bad EXIF block means "as stored"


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
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            width, height = image.size
            orientation = int(image.getexif().get(EXIF_ORIENTATION, 1))
    except (OSError, UnidentifiedImageError, ValueError, TypeError):
        return (0, 0)  # decoded later by load_image, which names the file if it cannot
    return (width, height) if orientation in (5, 6, 7, 8) else (height, width)


# --- the inference path ----------------------------------------------------------------------


def _adapter_of(network: torch.nn.Module) -> torch.nn.Module:
    """The backbone adapter behind ``network`` (a GSD teacher wraps the student or a frozen copy)."""
    frozen = getattr(network, "frozen", None)
    if frozen is not None:
        return frozen
    wrapped = getattr(network, "_student", None)
    return wrapped[0] if wrapped else network


def _is_instance(adapter: Any, module: str, name: str) -> bool:
    # an adapter's class is imported once the adapter exists: no diffusers import for the others
    loaded = sys.modules.get(module)
    return loaded is not None and isinstance(adapter, getattr(loaded, name))


@contextlib.contextmanager
def _attribute(target: Any, name: str, value: Any) -> Iterator[None]:
    saved = getattr(target, name)
    setattr(target, name, value)
    try:
        yield
    finally:
        setattr(target, name, saved)


@torch.no_grad()
def infer_batch(network: torch.nn.Module, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``images`` (B, 3, H, W) in [0, 1] at the photos' own size -> ``(depth, native)``.

    ``depth`` (B, 1, H, W): the prediction at the photos' size; ``native`` (B, 1, h, w): the
    network's output at its processing size (what a second-order map is taken on). The adapter
    resizes the input by its processor's rule; the output goes back to (H, W) as the library's
    pipeline does: dpt_dinov2 bicubic (transformers' ``post_process_depth_estimation``; the
    adapter's own bilinear resize, kept for training, differs by up to 2.5e-3 relative),
    unet_diffusion bilinear (diffusers' Marigold), zoedepth and plugins through the adapter's own
    forward at the input size (its padding-aware resize), which is then also ``native``.
    """
    adapter = _adapter_of(network)
    size = tuple(images.shape[-2:])
    if _is_instance(adapter, "backbones.dpt_dinov2", "DPTDinoV2") and adapter.resize_output:
        with _attribute(adapter, "resize_output", False):
            native = network(images)
        return F.interpolate(native, size=size, mode="bicubic", align_corners=False), native
    if _is_instance(adapter, "backbones.unet_diffusion", "UNetDiffusion") and adapter.output_size == "input":
        with _attribute(adapter, "output_size", "native"):
            native = network(images)
        return F.interpolate(native, size=size, mode="bilinear", align_corners=False), native
    depth = network(images)
    if tuple(depth.shape[-2:]) != size:  # a plugin with a fixed output size
        depth = F.interpolate(depth, size=size, mode="bilinear", align_corners=False)
    return depth, depth


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) RGB (uint8, uint16 or float in [0, 1]) or (H, W) gray -> (1, 3, H, W) float32 in [0, 1]."""
    array = np.asarray(image)
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise ValueError(f"mirage_gsd.api: expected an (H, W, 3) RGB image, got shape {array.shape}")
    array = array[:, :, :3]
    if array.dtype == np.uint8:
        array = array.astype(np.float32) / 255.0
    elif array.dtype == np.uint16:
        array = array.astype(np.float32) / 65535.0
    else:
        array = np.clip(array.astype(np.float32), 0.0, 1.0)
    return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))[None]


class DepthModel:
    """A backbone (or a GSD student/teacher) ready to turn photos into depth maps.

    Args:
        network: anything mapping images (B, 3, H, W) in [0, 1] to predictions (B, 1, h, w):
            a backbone adapter, ``GSDModule.student`` or ``GSDModule.teacher``.
        device: where it runs (``"cpu"``, ``"cuda"``, ...).
    """

    def __init__(self, network: torch.nn.Module, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.network = network.to(self.device).eval()
        #: ``"disparity"`` (larger = closer) or ``"depth"``, as the backbone outputs it
        self.output: str = getattr(network, "output", "unknown")

    def infer(self, image: str | Path | np.ndarray) -> np.ndarray:
        """Depth of one photo, float32 (H, W) at its resolution; ``image`` is a path (EXIF
        orientation applied) or an (H, W, 3) RGB array (uint8, uint16 or float in [0, 1])."""
        pixels = load_photo(image) if isinstance(image, (str, Path)) else image
        depth, _ = infer_batch(self.network, to_tensor(pixels).to(self.device))
        return depth[0, 0].float().cpu().numpy()

    def __call__(self, image: str | Path | np.ndarray) -> np.ndarray:
        return self.infer(image)


def load_model(
    source: str | Path,
    who: Literal["student", "teacher"] = "student",
    device: str | torch.device = "cpu",
    trust_checkpoint: bool = False,
    **backbone_args: Any,
) -> DepthModel:
    """A :class:`DepthModel` from an adapter checkpoint (``.ckpt``: ``who`` picks the student or
    its frozen teacher), a merged export folder (its ``mirage_export.json`` names the backbone)
    or a registered backbone name (``backbone_args`` as in ``model.backbone_args``).

    A checkpoint is opened with ``torch.load(weights_only=True)``: one that needs any other object
    unpickled raises :class:`mirage_gsd.io.UnsafeCheckpoint` and none of its code runs;
    ``trust_checkpoint=True`` lifts that, only for a file you wrote yourself."""
    path = Path(source)
    if path.suffix == ".ckpt" or path.is_file():
        from mirage_gsd.export import load_module

        if who not in ("student", "teacher"):
            raise ValueError(f"mirage_gsd.api.load_model: who must be 'student' or 'teacher', got {who!r}")
        module = load_module(path, trust=trust_checkpoint or None)
        return DepthModel(module.student if who == "student" else module.teacher, device)
    from mirage_gsd.registry import create_backbone, list_backbones

    if path.is_dir():
        from mirage_gsd.export import EXPORT_RECORD

        record_path = path / EXPORT_RECORD
        if not record_path.is_file():
            raise FileNotFoundError(f"{path}: not a mirage_gsd export (no {EXPORT_RECORD}); load a plugin by name instead")
        record = json.loads(record_path.read_text(encoding="utf-8"))
        arguments = dict(record.get("reload", {}).get("backbone_args") or {})
        arguments.update(backbone_args, pretrained=str(path))  # the folder itself, wherever it moved
        return DepthModel(create_backbone(record["backbone"], **arguments), device)
    if str(source) in list_backbones():
        return DepthModel(create_backbone(str(source), **backbone_args), device)
    raise FileNotFoundError(
        f"{source}: not a checkpoint, an export folder or a backbone name ({', '.join(list_backbones())})"
    )
