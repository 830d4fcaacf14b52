"""Pictures while training: teacher vs student on a few fixed validation instances, each validation.

:class:`ValidationImages` is a Lightning callback. It keeps the first ``count`` instances of the
validation set (the same ones every epoch) and, at every ``every_n_validations``-th validation
(never the sanity check), turns the predictions the validation step already made
(:meth:`mirage_gsd.gsd.module.GSDModule.validation_step` returns them) into one RGB panel per instance
(:func:`draw_panels`): no extra forward pass. The panels go to TensorBoard when a logger is a
``TensorBoardLogger`` (tag ``val_images/<id>``, at the global step), otherwise to PNG files
``<log dir>/val_images/step_<global step>/<id>.png``, beside ``metrics.csv`` for a CSVLogger and
under ``default_root_dir`` without a logger. Under DDP rank zero gathers the chosen instances
from the ranks that scored them; one background thread draws and writes.

Drawing is torch/numpy/OpenCV (no matplotlib): it runs inside the training loop.
"""

from __future__ import annotations

import contextlib
import functools
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_warn

from mirage_gsd import geometry as G
from mirage_gsd.gsd.losses import autocast_disabled

PANEL_GAP = 2  # grey pixels between tiles
GAP_GREY = 128
ROI_OUTLINE = (255, 220, 0)  # RGB yellow
CROP_BOX_OUTLINE = (0, 255, 255)  # RGB cyan
OUTSIDE_ROI_SHADE = 0.35  # L outside the ROI is not scored: drawn dimmed
L_RANGE_FLOOR = 1e-3  # the top of the L colour range at least: a flat ROI is drawn dark, not stretched
DEPTH_COLORMAP = cv2.COLORMAP_MAGMA  # as mirage_gsd.benchmark.viz draws outputs
SECOND_ORDER_COLORMAP = cv2.COLORMAP_INFERNO  # and L, on a square-root scale

__all__ = ["ValidationImages", "draw_panels", "panel_shape", "second_order_maps"]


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


@functools.cache
def _colour_table(colormap: int) -> np.ndarray:
    """OpenCV's ``colormap`` as a (1, 256, 3) uint8 RGB table for ``cv2.LUT`` (a third of the time of
    ``cv2.applyColorMap`` or a torch index on the panels' small tiles)."""
    levels = np.arange(256, dtype=np.uint8)[:, None]
    return np.ascontiguousarray(cv2.applyColorMap(levels, colormap)[None, :, 0, ::-1])


def _colour(values: torch.Tensor, low: torch.Tensor, high: torch.Tensor, colormap: int, power: float = 1.0) -> np.ndarray:
    """(K, C, h, w) values over ``[low, high]`` (K,) -> (K, C, h, w, 3) uint8 RGB."""
    low, high = low.view(-1, 1, 1, 1), high.view(-1, 1, 1, 1)
    scaled = ((values - low) / (high - low).clamp_min(1e-12)).clamp(0.0, 1.0) ** power
    levels = (scaled * 255).round().to(torch.uint8).numpy().reshape(-1, values.shape[-1], 1)
    return cv2.LUT(np.repeat(levels, 3, axis=2), _colour_table(colormap)).reshape(*values.shape, 3)


def _stacked_quantile(x: torch.Tensor, mask: torch.Tensor, q: list[float]) -> torch.Tensor:
    """Quantiles over all C maps of each sample: (K, C, h, w) with a mask of that shape -> (K, Q)."""
    k, c, h, w = x.shape
    return G.masked_quantile(x.reshape(k, 1, c * h, w), mask.reshape(k, 1, c * h, w), q)


def _pictures(images: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    """(K, 3, H, W) float in [0, 1] -> (K, h, w, 3) uint8 RGB at ``size`` (writable, for OpenCV's drawing)."""
    if tuple(images.shape[-2:]) != size:
        images = torch.nn.functional.interpolate(images, size, mode="area")
    return (images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy().copy()


def _outline(tile: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> None:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(tile, contours, -1, colour, 1)


def panel_shape(height: int, width: int) -> tuple[int, int, int]:
    """(H, W, 3) of a :func:`draw_panels` panel for (height, width) crop predictions."""
    return 2 * height + PANEL_GAP, 5 * width + 4 * PANEL_GAP, 3


def draw_panels(
    crop: torch.Tensor,
    full: torch.Tensor,
    crop_box: torch.Tensor,
    image_size: torch.Tensor,
    crop_roi: torch.Tensor,
    full_roi: torch.Tensor,
    teacher: tuple[torch.Tensor, torch.Tensor],
    student: tuple[torch.Tensor, torch.Tensor],
) -> np.ndarray:
    """K instances as uint8 RGB panels (K, *panel_shape(h, w)): two rows of five (h, w) tiles.

    Row 1, crop view: crop image with the ROI outlined | teacher | student (the raw outputs, one
    2-98% range for both) | teacher L | student L. Row 2, full view where the score reads it (the
    full prediction resampled to the crop box): full image with the ROI and the crop box | the same
    four. ``L = second_order(quantile_normalize(prediction, ROI))``; the four L tiles share one
    square-root colour range (0 to the 99th percentile in the ROI, at least ``L_RANGE_FLOOR``), so
    views and models compare; outside the ROI (not scored) they are dimmed.

    Args (a validation batch's tensors, on the CPU):
        crop: (K, 3, h, w), full: (K, 3, Hf, Wf) float in [0, 1].
        crop_box: (K, 4) ``[x1, y1, x2, y2]`` in original pixels; image_size: (K, 2) ``(W0, H0)``.
        crop_roi: (K, 1, h, w), full_roi: (K, 1, Hf, Wf) in {0, 1}.
        teacher, student: ``(full_in_crop, crop)`` predictions, each (K, 1, h, w).
    """
    G.check_map(crop_roi, "crop_roi")
    k, _, height, width = crop_roi.shape
    maps = torch.cat([teacher[1], student[1], teacher[0], student[0]], 1).double()  # crop T, S; full T, S
    if maps.shape != (k, 4, height, width):
        raise ValueError(f"draw_panels: teacher and student maps must be (K, 1, h, w) = {(k, 1, height, width)}, "
                         f"got {[tuple(m.shape) for m in (*teacher, *student)]}")
    roi = (crop_roi > 0.5).expand(k, 4, height, width)
    responses = second_order_maps(maps.reshape(4 * k, 1, height, width), roi.reshape(4 * k, 1, height, width))
    responses = responses.reshape(k, 4, height, width)
    # the L range: over the ROI (what is scored), or over every pixel where an instance has no ROI
    scored = torch.where(roi.flatten(1).any(1).view(-1, 1, 1, 1), roi, torch.ones_like(roi))
    l_top = _stacked_quantile(responses, scored, [0.99])[:, 0].clamp_min(L_RANGE_FLOOR)
    l_tiles = _colour(responses, torch.zeros_like(l_top), l_top, SECOND_ORDER_COLORMAP, power=0.5)
    l_tiles = np.where(roi[..., None].numpy(), l_tiles, (l_tiles * OUTSIDE_ROI_SHADE).astype(np.uint8))
    # the outputs: one range per view over teacher and student together (rows of (K * 2, 2, h, w))
    views = maps.reshape(2 * k, 2, height, width)
    low, high = _stacked_quantile(views, torch.ones(views.shape, dtype=torch.bool), [0.02, 0.98]).T
    depth_tiles = _colour(views, low, high, DEPTH_COLORMAP).reshape(k, 4, height, width, 3)

    crop_pictures = _pictures(crop.float(), (height, width))
    full_pictures = _pictures(full.float(), (height, width))
    full_rois = torch.nn.functional.interpolate((full_roi > 0.5).float(), (height, width), mode="nearest") > 0.5
    scale = torch.tensor([width, height, width, height], dtype=torch.float64) / image_size.double().repeat(1, 2)
    boxes = (crop_box.double() * scale).round().long().tolist()
    for index, (x1, y1, x2, y2) in enumerate(boxes):
        _outline(crop_pictures[index], crop_roi[index, 0].numpy() > 0.5, ROI_OUTLINE)
        _outline(full_pictures[index], full_rois[index, 0].numpy(), ROI_OUTLINE)
        cv2.rectangle(full_pictures[index], (x1, y1), (x2 - 1, y2 - 1), CROP_BOX_OUTLINE, 1)

    rows = [[crop_pictures, depth_tiles[:, 0], depth_tiles[:, 1], l_tiles[:, 0], l_tiles[:, 1]],
            [full_pictures, depth_tiles[:, 2], depth_tiles[:, 3], l_tiles[:, 2], l_tiles[:, 3]]]
    panels = np.full((k, *panel_shape(height, width)), GAP_GREY, np.uint8)
    for r, row in enumerate(rows):
        for c, tiles in enumerate(row):
            top, left = r * (height + PANEL_GAP), c * (width + PANEL_GAP)
            panels[:, top:top + height, left:left + width] = tiles
    return panels


Items = dict[str, Any]  # draw_panels' keyword arguments for a few instances, on the CPU


def _host_items(batch: dict, predictions: dict, indices: list[int]) -> Items:
    """:func:`draw_panels`' arguments for items ``indices`` of a validation batch and of its
    predictions ``{who: (full_in_crop, crop)}``, copied to the CPU."""
    def host(x: torch.Tensor) -> torch.Tensor:  # float32 at least: numpy has no bfloat16
        x = x[indices].detach()
        return x.to("cpu", torch.float64 if x.dtype == torch.float64 else torch.float32)

    items = {key: host(batch[key]) for key in ("crop", "full", "crop_box", "image_size", "crop_roi", "full_roi")}
    return items | {who: tuple(host(p) for p in predictions[who]) for who in ("teacher", "student")}


def _cat(values: list) -> Any:
    """Concatenate tensors, or tuples of tensors element by element, along the batch."""
    if isinstance(values[0], tuple):
        return tuple(torch.cat(parts) for parts in zip(*values))
    return torch.cat(values)


def _merged(groups: list[tuple[list[str], Items]]) -> list[tuple[list[str], Items]]:
    """All groups as one (one :func:`draw_panels` call) when their views share one size."""
    sizes = {(tuple(items["crop"].shape[-2:]), tuple(items["full"].shape[-2:])) for _, items in groups}
    if len(groups) < 2 or len(sizes) > 1:
        return groups
    ids = [instance for group_ids, _ in groups for instance in group_ids]
    return [(ids, {key: _cat([items[key] for _, items in groups]) for key in groups[0][1]})]


def _draw(groups: list[tuple[list[str], Items]]) -> dict[str, np.ndarray]:
    """``{id: panel}`` for the instances ``groups`` hold, in order."""
    return {instance: panel for ids, items in _merged(groups) for instance, panel in zip(ids, draw_panels(**items))}


def _write(panels: dict[str, np.ndarray], boards: list, folder: Path | None, step: int) -> None:
    """Hand the panels to TensorBoard writers, or write them as ``folder/<id>.png``."""
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    for instance, panel in panels.items():
        for board in boards:
            board.add_image(f"val_images/{instance}", panel, global_step=step, dataformats="HWC")
        if folder is not None:
            path = folder / f"{instance.replace('/', '_').replace(chr(92), '_')}.png"
            if not cv2.imwrite(str(path), panel[..., ::-1]):
                raise OSError(f"val_images: could not write {path}")


def _publish(groups: list[tuple[list[str], Items]], ids: list[str] | None, count: int, boards: list,
             folder: Path | None, step: int) -> None:
    """Draw ``groups`` and write the panels of ``ids`` (``None``: the first ``count`` drawn)."""
    panels = _draw(groups)
    order = ids if ids is not None else list(panels)[:count]
    _write({instance: panels[instance] for instance in order if instance in panels}, boards, folder, step)


# --- the callback ----------------------------------------------------------------------------


def _gather_on_rank_zero(groups: list, trainer) -> list:
    """Every rank's list joined on rank zero, in rank order (the other ranks get ``[]``)."""
    if trainer.world_size == 1 or not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return groups
    gathered: list[Any] | None = [None] * trainer.world_size if trainer.global_rank == 0 else None
    torch.distributed.gather_object(groups, gathered, dst=0)
    return [group for part in gathered or [] for group in part]


class ValidationImages(Callback):
    """Log teacher vs student pictures of the first ``count`` validation instances.

    As the batches go by, the validation step's predictions of the chosen instances are copied to
    the CPU; at the validation's end rank zero gathers them and one background thread draws and
    writes the pictures, off the training loop (the run waits for the last ones when it ends).
    Measured by ``bench/val_images.py`` on the tiny run, where every validation instance is drawn
    (2 shared CPU cores): the loop thread pays 0.7% of a validation pass, the drawing thread about
    8% more CPU time, which a training machine's spare cores absorb.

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
        self._groups: list[tuple[list[str], Items]] = []  # this validation's chosen instances, a batch a group
        self._seen: set[str] = set()
        self._warned = False
        self._writer: ThreadPoolExecutor | None = None
        self._job: Future | None = None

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
        self._groups, self._seen = [], set()
        if self._active and self._ids is None:
            self._ids = self._chosen_ids(trainer)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        if not self._active or dataloader_idx != 0 or not isinstance(batch, dict) or not batch.get("id"):
            return
        if not (isinstance(outputs, dict) and "student" in outputs and "teacher" in outputs):
            if not self._warned:
                rank_zero_warn("val_images: validation_step returned no {student, teacher} predictions: no images")
                self._warned = True
            return
        indices, ids = [], []
        for index, instance in enumerate(batch["id"]):
            wanted = instance in self._ids if self._ids is not None else len(self._seen) < self.count
            if wanted and instance not in self._seen:
                self._seen.add(instance)
                indices.append(index)
                ids.append(instance)
        if indices:
            self._groups.append((ids, _host_items(batch, outputs, indices)))

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if not self._active:
            return
        groups = _gather_on_rank_zero(self._groups, trainer)
        self._groups, self._seen = [], set()
        folder = trainer.log_dir  # on every rank: it broadcasts
        if not trainer.is_global_zero:
            return
        boards = [logger.experiment for logger in trainer.loggers if isinstance(logger, TensorBoardLogger)]
        out = None if boards else Path(folder or trainer.default_root_dir) / "val_images" / f"step_{trainer.global_step:06d}"
        self._wait()  # one validation's pictures in flight at most
        if self._writer is None:
            self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="val_images")
        # without a list of the dataset's instances: the first each rank saw, rank zero's first
        self._job = self._writer.submit(_publish, groups, self._ids, self.count, boards, out, trainer.global_step)

    def _wait(self) -> None:
        """Block until the pictures in flight are written. A folder or disk that refuses them is a
        warning (the pictures are a view of training, not its result); any other error is raised."""
        job, self._job = self._job, None
        if job is None:
            return
        try:
            job.result()
        except OSError as error:
            rank_zero_warn(f"val_images: pictures not written: {error}")

    def teardown(self, trainer, pl_module, stage: str) -> None:
        try:
            self._wait()
        finally:
            if self._writer is not None:
                self._writer.shutdown()
                self._writer = None

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        # the pictures already drawn still land; a failure writing them must not hide the run's own error
        with contextlib.suppress(Exception):
            self.teardown(trainer, pl_module, "")
