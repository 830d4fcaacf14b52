"""``predict``'s writer: for every photo the files of :func:`mirage_gsd.inference.prediction_files.write_prediction`
(the depth as a 16-bit PNG with its range, the raw float map, a colourized preview with ROI outlines
when LabelMe files are given, the second-order map the score sees) under ``--writer.out`` (the layout
is in docs/usage.md and ``predict --help``). The photos come from :mod:`mirage_gsd.gsd.data.photos`;
the depth from the network ``GSDModule.predict_step`` picks (``model.predict_who``, which the CLI
sets from ``--writer.who``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from lightning.pytorch.utilities import rank_zero_info

from mirage_gsd.inference.prediction_files import write_prediction
from mirage_gsd.io import check_writable_folder

Who = Literal["student", "teacher"]


def check_output_folder(out: str | Path | None) -> Path:
    """Create ``out`` and prove it writable, before any model is loaded (``--writer.out``)."""
    if out is None:
        raise ValueError("predict: set the output folder with --writer.out DIR")
    return check_writable_folder(out, "--writer.out")


class PredictionWriter(BasePredictionWriter):
    """Writes each predicted image's depth PNG + sidecar, raw ``.npy``, preview and second-order map.

    Args:
        out: output folder (required for ``predict``; unused by the other subcommands).
        who: ``"student"`` (the adapted model) or ``"teacher"`` (the frozen base): what the sidecars
            say, and, through the CLI, the module's ``predict_who``.
        colormap: matplotlib colormap of the depth preview.
        response_colormap: matplotlib colormap of the second-order PNG.
    """

    def __init__(
        self,
        out: str | None = None,
        who: Who = "student",
        colormap: str = "Spectral_r",
        response_colormap: str = "inferno",
    ):
        super().__init__(write_interval="batch")
        import matplotlib

        if who not in ("student", "teacher"):
            raise ValueError(f"mirage_gsd/callbacks/predict_writer.py: who must be 'student' or 'teacher', got {who!r}")
        for name in (colormap, response_colormap):
            if name not in matplotlib.colormaps:
                raise ValueError(f"mirage_gsd/callbacks/predict_writer.py: unknown matplotlib colormap {name!r}")
        self.out = None if out is None else Path(out)
        self.who, self.colormap, self.response_colormap = who, colormap, response_colormap
        self.prediction_type = "unknown"

    def setup(self, trainer, pl_module, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if stage != "predict":
            return
        self.out = check_output_folder(self.out)
        predicting = getattr(pl_module, "predict_who", self.who)
        if predicting != self.who:  # the sidecars would name the wrong network
            raise ValueError(f"predict: the writer says who={self.who!r} but the module predicts with the {predicting}; "
                             f"give the module predict_who={self.who!r} (the CLI links it from --writer.who)")
        network = getattr(pl_module, self.who, None)
        self.prediction_type = getattr(network, "output", "unknown")
        self.written, self.skipped = 0, []

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx) -> None:
        for relative, reason in batch.get("skipped", []):
            self.skipped.append(relative)
            rank_zero_info(f"predict: skipped {relative}: {reason}")
        annotations = batch.get("annotation") or [""] * len(prediction["path"])
        natives = prediction.get("native") or prediction["prediction"]
        masks = prediction.get("mirage_mask") or [None] * len(prediction["path"])
        gates = prediction.get("mirage_gate") or [None] * len(prediction["path"])
        threshold = pl_module.mirage_mask.gate.threshold if getattr(pl_module, "mirage_mask", None) is not None else 0.5
        for values, native, relative, annotation, mask, gate in zip(prediction["prediction"], natives, prediction["path"],
                                                                    annotations, masks, gates, strict=True):
            self.write_one(values.detach().float().cpu(), relative, annotation, native.detach().float().cpu(),
                           mask=None if mask is None else mask.detach().float().cpu(),
                           gate=None if gate is None else gate.detach().float().cpu(), threshold=threshold)
            self.written += 1

    def on_predict_end(self, trainer, pl_module) -> None:
        skipped = f", {len(self.skipped)} skipped" if self.skipped else ""
        rank_zero_info(f"predict: {self.written} depth maps ({self.who}) in {self.out}{skipped}")

    def write_one(
        self, prediction: torch.Tensor, relative: str, annotation: str = "", native: torch.Tensor | None = None,
        mask: torch.Tensor | None = None, gate: torch.Tensor | None = None, threshold: float = 0.5,
    ) -> None:
        """:func:`~mirage_gsd.inference.prediction_files.write_prediction` of one prediction (1, H, W)
        under ``out`` with this writer's network and colormaps."""
        write_prediction(self.out, prediction, relative, who=self.who, prediction_type=self.prediction_type,
                         colormap=self.colormap, response_colormap=self.response_colormap, annotation=annotation,
                         native=native, mask=mask, gate=gate, threshold=threshold)


__all__ = ["PredictionWriter", "check_output_folder"]
