"""Pictures while training: teacher vs student on a few fixed validation instances, each validation.

:class:`ValidationImages` is a Lightning callback. It keeps ``count`` instances of the validation
set, one per scene first (:func:`distinct_scenes_first`; the same ones every epoch) and, at every
``every_n_validations``-th validation (never the sanity check), turns the predictions the validation
step already made (:meth:`mirage_gsd.gsd.module.GSDModule.validation_step` returns them) into one
labelled RGB panel per instance (:func:`mirage_gsd.benchmark.score_panels.draw_panels`): no extra
forward pass. The panels go to TensorBoard when a logger is a ``TensorBoardLogger`` (tag
``val_images/<id>``, at the global step), otherwise to PNG files
``<log dir>/val_images/step_<global step>/<id>.png``, beside ``metrics.csv`` for a CSVLogger and under
``default_root_dir`` without a logger. Under DDP rank zero gathers the chosen instances from the ranks
that scored them; one background thread draws and writes.
"""

from __future__ import annotations

import contextlib
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_warn

from mirage_gsd.benchmark.score_panels import Items, draw_groups, panel_items

__all__ = ["ValidationImages", "distinct_scenes_first"]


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
    panels = draw_groups(groups)
    order = ids if ids is not None else list(panels)[:count]
    _write({instance: panels[instance] for instance in order if instance in panels}, boards, folder, step)


def distinct_scenes_first(records: list[dict], count: int) -> list[str]:
    """The ids of ``count`` records: one per scene in order of first appearance, then the others
    in order (records without a ``scene`` count as scenes of their own)."""
    seen: set = set()
    first, rest = [], []
    for record in records:
        scene = record.get("scene", record["id"])
        (rest if scene in seen else first).append(record["id"])
        seen.add(scene)
    return (first + rest)[:count]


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
        """``count`` ids of the validation dataset, when it lists its instances (the datamodule's
        do): the first instance of each of its first scenes (a scene's 4 crops show one picture
        four times), then further crops in order where it has fewer scenes than ``count``.
        ``None``: the first ``count`` ids each rank sees are drawn instead (an unshuffled
        validation loader hands out the same ones every time)."""
        loaders = trainer.val_dataloaders
        loader = loaders[0] if isinstance(loaders, (list, tuple)) else loaders
        records = getattr(getattr(loader, "dataset", None), "records", None)
        if not records:
            return None
        return distinct_scenes_first(records, self.count)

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
            self._groups.append((ids, panel_items(batch, outputs, indices)))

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
