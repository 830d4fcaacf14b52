"""Depth maps from Python: one inference path shared by ``predict``, this API and the exports.

    from mirage_gsd.inference.api import load_model
    model = load_model("runs/quickstart/checkpoints/gsd-epoch=2-step=200.ckpt")  # or an export folder,
    depth = model.infer("photo.jpg")                                           # or a plugin name
    depth.shape == (H, W)  # numpy float32 at the photo's resolution, EXIF orientation applied

The path, in the spirit of Depth-Anything-V2's ``infer_image``: the photo as a camera shows it
(:func:`load_photo`: EXIF orientation applied like ``PIL.ImageOps.exif_transpose``) goes to the
backbone at its own resolution; the adapter applies its library processor's rule (DPT: keep the
aspect, sides a multiple of 14; ZoeDepth: reflect padding and its size rule; Marigold: longer side
to the processing resolution) and the network output is brought back to the photo's size the way
that library's pipeline does it (the adapter's own ``infer``: :meth:`backbones.base.DepthBackbone.infer`).
``transformers.pipeline("depth-estimation", model=EXPORT)`` on a merged dpt_dinov2 export
therefore gives the same depth (tests/inference/test_api.py).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from backbones.base import infer_resized
from mirage_gsd.io import image_tensor, load_photo

__all__ = ["DepthModel", "load_model", "load_photo", "to_tensor"]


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
    return image_tensor(array)[None]

class DepthModel:
    """A backbone (or a GSD student/teacher) ready to turn photos into depth maps.

    Args:
        network: anything mapping images (B, 3, H, W) in [0, 1] to predictions (B, 1, h, w):
            a backbone adapter, ``GSDModule.student`` or ``GSDModule.teacher``, a gated student.
        device: where it runs (``"cpu"``, ``"cuda"``, ...).
        mask: a mirage-mask network (:class:`mirage_gsd.gsd.mask.network.MaskUNet`): ``infer(...,
            return_mask=True)`` also gives its probability map (where the model is likely fooled).
    """

    def __init__(self, network: torch.nn.Module, device: str | torch.device = "cpu", mask: torch.nn.Module | None = None):
        self.device = torch.device(device)
        self.network = network.to(self.device).eval()
        self.mask = None if mask is None else mask.to(self.device).eval()
        # an adapter (or a GSD teacher) post-processes as its library does; any other network gets
        # the contract's default (a prediction of another size resized bilinearly)
        self._infer = getattr(network, "infer", None) or partial(infer_resized, self.network)
        #: ``"disparity"`` (larger = closer) or ``"depth"``, as the backbone outputs it
        self.output: str = getattr(network, "output", "unknown")

    @torch.no_grad()
    def infer(self, image: str | Path | np.ndarray, return_mask: bool = False):
        """Depth of one photo, float32 (H, W) at its resolution; ``image`` is a path (EXIF
        orientation applied) or an (H, W, 3) RGB array (uint8, uint16 or float in [0, 1]).
        ``return_mask``: ``(depth, (m, m'))``, the mirage mask's probability and its gate (H, W) in
        [0, 1] beside it (the model needs a ``mask``); a model the mask tames gives the ones its
        answer used, from the same pass of the mask."""
        pixels = load_photo(image) if isinstance(image, (str, Path)) else image
        tensor = to_tensor(pixels).to(self.device)
        if not return_mask:
            return self._infer(tensor)[0][0, 0].float().cpu().numpy()
        if self.mask is None:
            raise ValueError("mirage_gsd.inference.api: this model has no mirage mask; load it with load_model(..., mask=...)")
        if getattr(self.network, "mask", None) is self.mask:  # the tamed model: one pass gives depth and mask
            depth, _, maps = self.network.infer(tensor, return_mask=True)
        else:
            depth, maps = self._infer(tensor)[0], self.mask.gate_map(tensor)
        return depth[0, 0].float().cpu().numpy(), tuple(m[0, 0].float().cpu().numpy() for m in maps)

    def __call__(self, image: str | Path | np.ndarray) -> np.ndarray:
        return self.infer(image)


def load_model(
    source: str | Path,
    who: Literal["student", "teacher"] = "student",
    device: str | torch.device = "cpu",
    trust_checkpoint: bool = False,
    mask: str | Path | None = None,
    repair: str | None = None,
    **backbone_args: Any,
) -> DepthModel:
    """A :class:`DepthModel` from an adapter checkpoint (``.ckpt``: ``who`` picks the student or
    its frozen teacher), a merged export folder (its ``mirage_export.json`` names the backbone;
    ``who="teacher"``: the merged weights minus the saved adapter, the base model) or a registered
    backbone name (``backbone_args`` as in ``model.backbone_args``).

    An export folder is data: its record is read checked (:func:`~mirage_gsd.inference.export.read_export_record`:
    ``reload.backbone_args`` only what the plugin declares a file may set) and the folder itself is
    checked before a model library opens it (:func:`mirage_gsd.io.check_pretrained_folder`); a
    refusal is a ``ValueError`` naming the file and the key. ``backbone_args`` given here are the
    caller's own and may set anything the adapter takes.

    A checkpoint is opened with ``torch.load(weights_only=True)``: one that needs any other object
    unpickled raises :class:`mirage_gsd.io.UnsafeCheckpoint` and none of its code runs;
    ``trust_checkpoint=True`` lifts that, only for a file you wrote yourself.

    ``mask`` (a mirage-mask checkpoint or ``mirage_mask/`` folder; an export's own ``mirage_mask/`` by
    default): with ``who="student"`` the model is tamed inside the mask's gate
    (:class:`mirage_gsd.gsd.mask.gate.GatedStudent`): the gated student, or with ``repair="plane"``
    (an export's recorded repair by default) detect-and-repair, the teacher with a ring-plane fill
    there (a backbone by name with a mask and ``repair``: the base model repaired, no student at all);
    with any model ``infer(..., return_mask=True)`` returns the mask beside the depth."""
    from mirage_gsd.gsd.mask.gate import check_repair

    if who not in ("student", "teacher"):
        raise ValueError(f"mirage_gsd.inference.api.load_model: who must be 'student' or 'teacher', got {who!r}")
    if repair is not None and who == "teacher":
        raise ValueError("mirage_gsd.inference.api.load_model: repair tames the student's slot; the teacher is the "
                         "base model as it is (leave repair out, or who='student')")
    mask_network = _mask(mask)
    path = Path(source)
    if path.suffix == ".ckpt" or path.is_file():
        from mirage_gsd.inference.checkpoint import load_module

        check_repair(repair, mask_network, "repair")
        module = load_module(path, trust=trust_checkpoint or None)
        if who == "teacher" or mask_network is None:
            return DepthModel(module.teacher if who == "teacher" else module.student, device, mask_network)
        from mirage_gsd.gsd.mask.gate import GatedStudent

        return DepthModel(GatedStudent(module.student, module.teacher, mask_network, repair=repair), device, mask_network)
    from mirage_gsd.registry import create_backbone, list_backbones

    if path.is_dir():
        return _load_export(path, who, device, mask_network, repair, backbone_args)
    if str(source) in list_backbones():
        check_repair(repair, mask_network, "repair")
        backbone = create_backbone(str(source), **backbone_args)
        if repair is None or mask_network is None:
            return DepthModel(backbone, device, mask_network)
        from mirage_gsd.gsd.mask.gate import GatedStudent

        # detect-and-repair needs no student: the base model, repaired inside the mask's gate
        return DepthModel(GatedStudent(backbone, backbone, mask_network, repair=repair), device, mask_network)
    raise FileNotFoundError(
        f"{source}: not a checkpoint, an export folder or a backbone name ({', '.join(list_backbones())})"
    )


def _mask(mask: str | Path | None):
    if mask is None:
        return None
    from mirage_gsd.gsd.mask.network import load_mask_network

    return load_mask_network(mask, option="mask")


def _load_export(path: Path, who: str, device, mask_network, repair: str | None, backbone_args: dict) -> DepthModel:
    """:func:`load_model` of an export folder (its docstring): one set of weights, the merged student
    with the saved adapter off and the base (merged minus the adapter) with it on."""
    from mirage_gsd.gsd.lora import attach_saved_adapter, make_teacher
    from mirage_gsd.gsd.mask.gate import GatedStudent, check_repair
    from mirage_gsd.inference.export import read_export_record
    from mirage_gsd.registry import create_backbone

    record = read_export_record(path)
    saved = record.get("mirage_mask")
    if mask_network is None and saved and who == "student":
        mask_network = _mask(path / saved["folder"])
        repair = repair or saved.get("repair")
    check_repair(repair, mask_network, "repair")
    arguments = dict(record.get("reload", {}).get("backbone_args") or {})
    arguments.update(backbone_args, pretrained=str(path))  # the folder itself, wherever it moved
    backbone = create_backbone(record["backbone"], **arguments)
    if who == "teacher" or mask_network is not None:
        if not record.get("adapter"):
            raise ValueError(f"{path}: the export holds no adapter (trained without LoRA): its teacher is not in the "
                             "folder; load the base model by name" + (" (a mirage mask tames the student against it)"
                                                                      if mask_network is not None else ""))
        attach_saved_adapter(backbone, str(path / record["adapter"]), sign=-1.0)
        if who == "teacher":
            return DepthModel(backbone, device, mask_network)
        student = make_teacher(backbone, "lora")  # "adapters off", here the merged student
        return DepthModel(GatedStudent(student, backbone, mask_network, adapter=backbone, repair=repair), device,
                          mask_network)
    return DepthModel(backbone, device)

