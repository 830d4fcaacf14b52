"""Pictures while training: teacher vs student on a few fixed validation instances, each validation.

:class:`ValidationImages` is a Lightning callback. It keeps the first ``count`` instances of the
validation set (the same ones every epoch) and, at every ``every_n_validations``-th validation
(never the sanity check), turns the predictions the validation step already made
(:meth:`mirage_gsd.module.GSDModule.validation_step` returns them) into one RGB panel per instance
(:func:`validation_panel`): no extra forward pass. The panels go to TensorBoard when a logger is a
``TensorBoardLogger`` (tag ``val_images/<id>``, at the global step), otherwise to PNG files
``<log dir>/val_images/step_<global step>/<id>.png``, beside ``metrics.csv`` for a CSVLogger and
under ``default_root_dir`` without a logger. Under DDP each rank draws the chosen instances it
scored and rank zero gathers and writes them.

Pure numpy/OpenCV drawing (no matplotlib): the callback runs inside the training loop.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_warn

from mirage_gsd import geometry as G
from mirage_gsd.losses import autocast_disabled

PANEL_GAP = 2  # grey pixels between tiles
GAP_GREY = 128
ROI_OUTLINE = (255, 220, 0)  # RGB yellow
CROP_BOX_OUTLINE = (0, 255, 255)  # RGB cyan
OUTSIDE_ROI_SHADE = 0.35  # L outside the ROI is not scored: drawn dimmed
DEPTH_COLORMAP = cv2.COLORMAP_MAGMA  # as mirage_gsd.viz draws outputs
SECOND_ORDER_COLORMAP = cv2.COLORMAP_INFERNO  # and L, on a square-root scale

__all__ = ["ValidationImages", "panel_shape", "second_order_maps", "validation_panel"]


# --- drawing ---------------------------------------------------------------------------------


def second_order_maps(predictions: torch.Tensor, roi: torch.Tensor) -> torch.Tensor:
    """``L(QN(x))`` as the score computes it: quantile-normalize over the ROI, then second order.

    ``predictions`` (B, 1, h, w), ``roi`` (B, 1, h, w) or (1, 1, h, w) -> (B, 1, h, w) float64.
    """
    G.check_map(predictions, "predictions")
    G.check_map(roi, "roi")
    roi = roi.expand_as(predictions)
    with autocast_disabled(predictions.device.type):
        return G.second_order(G.quantile_normalize(predictions.double(), roi))


def _colour(values: np.ndarray, low: float, high: float, colormap: int, power: float = 1.0) -> np.ndarray:
    """(h, w) values -> (h, w, 3) uint8 RGB over ``[low, high]``."""
    scaled = np.clip((values - low) / max(high - low, 1e-12), 0.0, 1.0) ** power
    return cv2.applyColorMap(np.round(scaled * 255).astype(np.uint8), colormap)[..., ::-1]


def _picture(image: np.ndarray) -> np.ndarray:
    """(3, h, w) float in [0, 1] -> (h, w, 3) uint8 RGB (contiguous, for OpenCV's drawing)."""
    return np.ascontiguousarray(np.round(np.clip(image.transpose(1, 2, 0), 0.0, 1.0) * 255).astype(np.uint8))


def _outline(tile: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    return cv2.drawContours(tile, contours, -1, colour, 1)


def _row(picture: np.ndarray, teacher: np.ndarray, student: np.ndarray, teacher_l: np.ndarray,
         student_l: np.ndarray, roi: np.ndarray, l_top: float) -> list[np.ndarray]:
    """One view's five tiles; teacher and student share each colour range."""
    both = np.concatenate([teacher.ravel(), student.ravel()])
    low, high = np.percentile(both, [2, 98])
    tiles = [picture, *(_colour(d, low, high, DEPTH_COLORMAP) for d in (teacher, student))]
    for response in (teacher_l, student_l):
        tile = _colour(response, 0.0, l_top, SECOND_ORDER_COLORMAP, power=0.5)
        tiles.append(np.where(roi[..., None], tile, np.round(tile * OUTSIDE_ROI_SHADE).astype(np.uint8)))
    return tiles


def panel_shape(height: int, width: int) -> tuple[int, int, int]:
    """(H, W, 3) of a :func:`validation_panel` for (height, width) crop predictions."""
    return 2 * height + PANEL_GAP, 5 * width + 4 * PANEL_GAP, 3


def validation_panel(
    crop_image: np.ndarray,
    full_image: np.ndarray,
    crop_box: np.ndarray,
    image_size: np.ndarray,
    crop_roi: np.ndarray,
    full_roi: np.ndarray,
    teacher: tuple[np.ndarray, np.ndarray],
    student: tuple[np.ndarray, np.ndarray],
) -> np.ndarray:
    """One instance as a uint8 RGB panel of :func:`panel_shape`, two rows of five (h, w) tiles.

    Row 1, crop view: crop image with the ROI outlined | teacher | student (the raw outputs, one
    2-98% range for both) | teacher L | student L. Row 2, full view where the score reads it (the
    full prediction resampled to the crop box): full image with the crop box and the ROI | the same
    four. ``L = second_order(quantile_normalize(prediction, ROI))``; the four L tiles share one
    square-root colour range (0 to the 99th percentile in the ROI), so views and models compare;
    outside the ROI (not scored) they are dimmed.

    Args:
        crop_image: (3, h, w) float in [0, 1]; full_image: (3, Hf, Wf) float in [0, 1].
        crop_box: ``[x1, y1, x2, y2]`` in original pixels; image_size: ``(W0, H0)``.
        crop_roi: (h, w) bool; full_roi: (Hf, Wf) bool.
        teacher, student: ``(full_in_crop, crop)`` predictions, each (h, w).
    """
    height, width = crop_roi.shape
    for name, maps in (("teacher", teacher), ("student", student)):
        if any(m.shape != (height, width) for m in maps):
            raise ValueError(f"validation_panel: {name} maps {[m.shape for m in maps]} must match the crop ROI {crop_roi.shape}")
    stacked = torch.from_numpy(np.stack([teacher[1], student[1], teacher[0], student[0]])[:, None].astype(np.float64))
    responses = second_order_maps(stacked, torch.from_numpy(crop_roi)[None, None])[:, 0].numpy()
    inside = responses[:, crop_roi] if crop_roi.any() else responses
    l_top = float(max(np.percentile(inside, 99), 1e-12))

    crop_picture = _outline(_picture(crop_image), crop_roi, ROI_OUTLINE)
    full_picture = _picture(full_image)
    full_picture = _outline(full_picture, full_roi, ROI_OUTLINE)
    full_picture = cv2.resize(full_picture, (width, height), interpolation=cv2.INTER_AREA)
    scale = np.array([width, height, width, height], np.float64) / np.tile(image_size.astype(np.float64), 2)
    x1, y1, x2, y2 = np.round(crop_box.astype(np.float64) * scale).astype(int)
    cv2.rectangle(full_picture, (int(x1), int(y1)), (int(x2) - 1, int(y2) - 1), CROP_BOX_OUTLINE, 1)

    rows = [_row(crop_picture, teacher[1], student[1], responses[0], responses[1], crop_roi, l_top),
            _row(full_picture, teacher[0], student[0], responses[2], responses[3], crop_roi, l_top)]
    panel = np.full(panel_shape(height, width), GAP_GREY, np.uint8)
    for r, tiles in enumerate(rows):
        for c, tile in enumerate(tiles):
            top, left = r * (height + PANEL_GAP), c * (width + PANEL_GAP)
            panel[top:top + height, left:left + width] = tile
    return panel


def _instance_panel(batch: dict, predictions: dict, index: int) -> np.ndarray:
    """The panel of item ``index`` of a validation batch and its ``{who: (full_in_crop, crop)}``."""
    def host(x: torch.Tensor) -> np.ndarray:  # float32 first: numpy has no bfloat16
        return x[index].detach().float().cpu().numpy()

    maps = {who: tuple(host(p)[0].astype(np.float64) for p in predictions[who]) for who in ("teacher", "student")}
    return validation_panel(host(batch["crop"]), host(batch["full"]), host(batch["crop_box"]), host(batch["image_size"]),
                            host(batch["crop_roi"])[0] > 0.5, host(batch["full_roi"])[0] > 0.5,
                            maps["teacher"], maps["student"])


# --- the callback ----------------------------------------------------------------------------


def _gather_on_rank_zero(panels: dict[str, np.ndarray], trainer) -> dict[str, np.ndarray]:
    """Every rank's panels merged on rank zero (others get ``{}``); as they are on one device."""
    if trainer.world_size == 1 or not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return panels
    gathered: list[Any] | None = [None] * trainer.world_size if trainer.global_rank == 0 else None
    torch.distributed.gather_object(panels, gathered, dst=0)
    merged: dict[str, np.ndarray] = {}
    for part in gathered or []:
        merged.update(part)
    return merged


class ValidationImages(Callback):
    """Log teacher vs student pictures of the first ``count`` validation instances.

    Args:
        count: how many instances (the first of the validation set, fixed across epochs); 0 turns
            the callback off (``--val_images.count=0``).
        every_n_validations: draw at the first validation and every n-th after it.
    """

    def __init__(self, count: int = 4, every_n_validations: int = 1):
        if count < 0:
            raise ValueError(f"val_images.count must be >= 0, got {count}")
        if every_n_validations < 1:
            raise ValueError(f"val_images.every_n_validations must be >= 1, got {every_n_validations}")
        self.count, self.every_n_validations = count, every_n_validations
        self._validations = 0
        self._ids: list[str] | None = None
        self._active = False
        self._panels: dict[str, np.ndarray] = {}
        self._warned = False

    def _chosen_ids(self, trainer) -> list[str] | None:
        """The first ``count`` ids of the validation dataset, when it lists its instances (the
        datamodule's do); ``None``: the first ``count`` ids each rank sees are drawn instead (an
        unshuffled validation loader hands out the same ones every time)."""
        loaders = trainer.val_dataloaders
        loader = loaders[0] if isinstance(loaders, (list, tuple)) else loaders
        records = getattr(getattr(loader, "dataset", None), "records", None)
        if not records:
            return None
        return [record["id"] for record in records[: self.count]]

    def on_validation_epoch_start(self, trainer, pl_module) -> None:
        self._active = False
        if self.count == 0 or trainer.sanity_checking:
            return
        self._active = self._validations % self.every_n_validations == 0
        self._validations += 1
        self._panels = {}
        if self._active and self._ids is None:
            self._ids = self._chosen_ids(trainer)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        if not self._active or dataloader_idx != 0 or not batch.get("id"):
            return
        if not (isinstance(outputs, dict) and "student" in outputs and "teacher" in outputs):
            if not self._warned:
                rank_zero_warn("val_images: validation_step returned no {student, teacher} predictions: no images")
                self._warned = True
            return
        for index, instance in enumerate(batch["id"]):
            wanted = instance in self._ids if self._ids is not None else len(self._panels) < self.count
            if wanted and instance not in self._panels:
                self._panels[instance] = _instance_panel(batch, outputs, index)

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if not self._active:
            return
        panels = _gather_on_rank_zero(self._panels, trainer)
        self._panels = {}
        folder = trainer.log_dir  # on every rank: it broadcasts
        if not trainer.is_global_zero:
            return
        # without a list of the dataset's instances: the first each rank saw, rank zero's first
        order = self._ids if self._ids is not None else list(panels)[: self.count]
        panels = {instance: panels[instance] for instance in order if instance in panels}
        boards = [logger for logger in trainer.loggers if isinstance(logger, TensorBoardLogger)]
        if boards:
            for logger in boards:
                for instance, panel in panels.items():
                    logger.experiment.add_image(f"val_images/{instance}", panel, global_step=trainer.global_step,
                                                dataformats="HWC")
            return
        out = Path(folder or trainer.default_root_dir) / "val_images" / f"step_{trainer.global_step:06d}"
        out.mkdir(parents=True, exist_ok=True)
        for instance, panel in panels.items():
            name = instance.replace("/", "_").replace("\\", "_")
            if not cv2.imwrite(str(out / f"{name}.png"), panel[..., ::-1]):
                raise OSError(f"val_images: could not write {out / name}.png")
