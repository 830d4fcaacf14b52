"""``MaskModule``: the mirage mask as a Lightning task of its own (``fit`` / ``test`` of a mask config).

Training: balanced binary cross-entropy of :class:`~mirage_gsd.gsd.mask.network.MaskUNet` on both
views of every item of :class:`~mirage_gsd.gsd.mask.data.MaskDataModule` (label = the ROI; twins,
flat controls and negatives 0): positive and negative pixels of a batch weigh half the loss each,
since paint covers a few percent of the pixels.

Validation chooses the gate (threshold, dilation, blur; :class:`GateSettings`) on the validation
scenes and stores it in the network's buffers, so the checkpoint written after that validation
carries it: the candidate with the highest pooled soft IoU between ``m'`` and the ROI over the
paintings, their twins, their flat controls and the held-out negatives (every false pixel of a
twin counts against it). ``val/mask_iou`` is that IoU (the checkpoint monitor, mode max); the
mask-quality figures (:mod:`mirage_gsd.metrics.mask_quality`) are logged beside it. Test never
chooses: it scores the stored gate on the test scenes and writes ``mirage_mask_test.json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from lightning.pytorch import LightningModule
from lightning.pytorch.utilities import rank_zero_info

from mirage_gsd import geometry as G
from mirage_gsd.gsd.mask.network import (
    GRID_DILATIONS,
    GRID_SIGMAS,
    GRID_THRESHOLDS,
    MASK_FIT_RECORD,
    GateSettings,
    MaskUNet,
    complete_gate_buffer,
    gate_grid,
)
from mirage_gsd.gsd.mask.zoom import draw_zoom, zoom_views
from mirage_gsd.io import plain_values
from mirage_gsd.metrics.mask_quality import MaskQuality
from mirage_gsd.scenes.protocol import VIEWS

OptimizerFactory = Callable[[Iterable[torch.nn.Parameter]], torch.optim.Optimizer]
#: validation instances kept for the pictures of each validation
EXAMPLES = 4
QUALITY_KEYS = ("iou", "recall", "precision", "twin_mean", "twin_share", "flat_mean", "flat_share",
                "negative_mean", "negative_share", "people_mean", "people_share")


def default_mask_optimizer(params: Iterable[torch.nn.Parameter]) -> torch.optim.Optimizer:
    return torch.optim.AdamW(params, lr=3e-3, weight_decay=1e-4)


def balanced_bce(logits: torch.Tensor, label: torch.Tensor, objects: torch.Tensor | None = None,
                 object_weight: float = 1.0) -> torch.Tensor:
    """BCE with positive and negative pixels weighing half each (plain BCE when one kind is absent).

    ``objects`` (same shape, {0, 1}): real objects; a negative pixel on one weighs ``object_weight``
    times a plain negative pixel, the negatives still half the loss in all (hard negatives: a twin's
    real object is what the mask confuses with paint).
    """
    label = G.mask_to_float(label, torch.float32)
    logits = logits.float()
    per_pixel = F.binary_cross_entropy_with_logits(logits, label, reduction="none")
    is_positive = label > 0.5
    emphasis = torch.ones_like(label)
    if objects is not None and object_weight != 1.0:
        emphasis = torch.where((G.mask_to_float(objects, torch.float32) > 0.5) & ~is_positive,
                               torch.full_like(label, float(object_weight)), emphasis)
    positive = label.sum()
    negative = (emphasis * (1.0 - label)).sum()
    both = (positive > 0) & (negative > 0)
    weight_pos = torch.where(both, label.numel() / (2 * positive.clamp_min(1)), torch.ones_like(positive))
    # no paint in the batch: the negatives' weights average 1 (plain BCE when no pixel is emphasised)
    weight_neg = torch.where(both, label.numel() / (2 * negative.clamp_min(1e-6)), label.numel() / negative.clamp_min(1e-6))
    weight_neg = torch.where(negative > 0, weight_neg, torch.ones_like(negative))
    return (per_pixel * torch.where(is_positive, weight_pos, weight_neg * emphasis)).mean()


class MaskModule(LightningModule):
    """Trains the mirage mask and chooses its gate on validation scenes (module docstring).

    Args:
        widths: the U-Net's channels per level, finest first.
        input_size: ``(h, w)`` the network sees every image at (the world's views: 96x128).
        optimizer: a callable ``params -> Optimizer`` (LightningCLI: ``class_path`` + ``init_args``).
        thresholds, dilations, sigmas: the soft gate candidates validation chooses from (the one grid of
            :func:`~mirage_gsd.gsd.mask.network.gate_grid`). No sigma below 1 px:
            a hard gate edge leaves a seam between teacher and student that the second-order score
            sees (measured on the world: gated DCS 103 against the student's 8.0 with sigma 0).
        results_dir: where ``mirage_mask_test.json`` goes (default: the logger's folder).
        views: ``"alternate"`` trains on the full view and the crop view of a batch in turn, ``"both"``
            on both every step (twice the cost of a step).
        object_weight: how much more a negative pixel on a real object (a paired twin's object, a real
            object standing in a painted scene; ``data.paired_twins``) weighs than another negative
            pixel (1: all alike, the first masks' loss).
        zoom_out, zoom_in, zoom_in_max: scale augmentation (:mod:`mirage_gsd.gsd.mask.zoom`): the share
            of crop samples zoomed out towards the full view's scale, the share of full-view samples
            zoomed in, by up to ``zoom_in_max``; 0 = the views as they come.
        scales: the scales the trained network looks at each image at (:class:`MaskUNet`), kept with it.
    """

    def __init__(
        self,
        widths: Sequence[int] = (16, 32, 48),
        input_size: Sequence[int] = (96, 128),
        optimizer: OptimizerFactory = default_mask_optimizer,
        thresholds: Sequence[float] = GRID_THRESHOLDS,
        dilations: Sequence[int] = GRID_DILATIONS,
        sigmas: Sequence[float] = GRID_SIGMAS,
        results_dir: str | None = None,
        views: str = "alternate",
        object_weight: float = 1.0,
        zoom_out: float = 0.0,
        zoom_in: float = 0.0,
        zoom_in_max: float = 2.0,
        scales: Sequence[float] = (1.0,),
    ):
        super().__init__()
        if views not in ("alternate", "both"):
            raise ValueError(f"model.views must be 'alternate' (one view a step, in turn) or 'both', got {views!r}")
        if not 0 < object_weight <= 1000:
            raise ValueError(f"model.object_weight must lie in (0, 1000], got {object_weight}")
        if not (0.0 <= zoom_out <= 1.0 and 0.0 <= zoom_in <= 1.0 and zoom_in_max >= 1.0):
            raise ValueError(f"model.zoom_out and model.zoom_in must lie in [0, 1] and model.zoom_in_max be >= 1, "
                             f"got {zoom_out}, {zoom_in}, {zoom_in_max}")
        self.views = views
        self.object_weight = float(object_weight)
        self.zoom = (float(zoom_out), float(zoom_in), float(zoom_in_max))
        self.save_hyperparameters(ignore=["optimizer"])
        self.network = MaskUNet(tuple(widths), tuple(input_size), tuple(scales))
        self.optimizer_factory = optimizer
        self.candidates = gate_grid(thresholds, dilations, sigmas, hard=(False,))
        if not self.candidates:
            raise ValueError("model.thresholds, model.dilations and model.sigmas must each list at least one value")
        self.results_dir = results_dir
        self.quality = torch.nn.ModuleDict({f"{stage}_{view}": MaskQuality(groups=("twin", "flat", "negative", "people"))
                                            for stage in ("val", "test") for view in ("pooled", *VIEWS)})
        self._seen: list[tuple] = []  # validation (group, view, m, region), on the CPU
        self.last_results: dict[str, dict] = {}
        #: the first validation instances' images, m, m' and ROI by view (for the pictures)
        self.last_examples: list[dict] = []

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """The mask probability ``m`` (B, 1, H, W) of images (B, 3, H, W) in [0, 1], at their size."""
        return self.network.probability(images)

    def on_fit_start(self) -> None:
        count = sum(p.numel() for p in self.network.parameters())
        rank_zero_info(f"mirage mask: U-Net {list(self.network.widths)} at {list(self.network.input_size)}, "
                       f"{count:,} parameters")

    # --- training ----------------------------------------------------------------------------

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        # one view a step, full and crop in turn: half the cost of both, and twice the scenes for the same time
        view = ("full", "crop")[batch_idx % 2] if self.views == "alternate" else None
        views = (view,) if view else ("full", "crop")
        losses = [balanced_bce(*self.step_views(batch, v), self.object_weight) for v in views]
        loss = sum(losses) / len(losses)
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["full"].shape[0])
        return loss

    def step_views(self, batch: dict, view: str) -> tuple:
        """``(logits, label, objects)`` of one view of a training batch, zoomed where scale
        augmentation draws it (labels and objects at the network's size, zoomed alike)."""
        images, label, objects = batch[view], self._label(batch[f"{view}_roi"]), self._objects(batch, view)
        scale = draw_zoom(batch, view, *self.zoom)
        if scale is not None:
            size = self.network.processed_size(*images.shape[-2:])
            images = F.interpolate(images.float(), size, mode="bilinear", align_corners=False, antialias=True) \
                if tuple(images.shape[-2:]) != size else images
            images, (label, objects) = zoom_views(images, [label, objects], scale)
        return self.network(images), label, objects

    def _objects(self, batch: dict, view: str) -> torch.Tensor | None:
        """The view's real objects at the network's size, where the batch has them (paired twins)."""
        objects = batch.get(f"{view}_objects")
        return None if objects is None or self.object_weight == 1.0 else self._label(objects)

    def _label(self, roi: torch.Tensor) -> torch.Tensor:
        """The ROI at the network's resolution (nearest: labels are not blended)."""
        size = self.network.processed_size(*roi.shape[-2:])
        return roi if tuple(roi.shape[-2:]) == size else F.interpolate(roi.float(), size, mode="nearest")

    def configure_optimizers(self):
        return self.optimizer_factory(self.network.parameters())

    # --- evaluation --------------------------------------------------------------------------

    def _maps(self, batch: dict) -> list[tuple[str, str, torch.Tensor, torch.Tensor]]:
        """``(group, view, m, label-or-region)`` for every view of the batch, at the network's size."""
        out = []
        kind = batch.get("kind")
        if kind == "people":  # held-out real people: measured inside the pedestrians, full views
            region = self._label(batch["full_people"])
            return [("people", "full", self.network.probability(batch["full"], region.shape[-2:]), region)]
        for view in VIEWS:
            roi = self._label(batch[f"{view}_roi"])
            if kind == "negative":  # held-out negatives: the whole image should stay unmasked
                out.append(("negative", view, self.network.probability(batch[view], roi.shape[-2:]), torch.ones_like(roi)))
                continue
            out.append(("paint", view, self.network.probability(batch[view], roi.shape[-2:]), roi))
            for group in ("twin", "flat"):
                if f"{view}_{group}" in batch:
                    out.append((group, view, self.network.probability(batch[f"{view}_{group}"], roi.shape[-2:]), roi))
        return out

    def _update_quality(self, stage: str, maps, threshold: float) -> None:
        """Each map into its view's quality and into the pooled one (both views together)."""
        for group, view, mask, region in maps:
            for key in (view, "pooled"):
                self.quality[f"{stage}_{key}"].update(group, mask, region, threshold)

    def _quality(self, stage: str) -> dict:
        """The pooled figures at the top level and each view's under ``"views"``; reset after."""
        out: dict = {}
        for key in ("pooled", *VIEWS):
            metric = self.quality[f"{stage}_{key}"]
            scores = {k: float(v) for k, v in metric.compute().items() if v == v} if metric.update_count else {}
            metric.reset()
            if key == "pooled":
                out.update(scores)
            else:
                out.setdefault("views", {})[key] = scores
        return out

    def _eval_step(self, batch: dict, stage: str) -> None:
        if not batch["id"]:
            return
        maps = self._maps(batch)
        if stage == "val":  # scored once the gate is chosen, at the epoch's end
            self._seen += [(group, view, mask.detach().cpu(), region.detach().cpu()) for group, view, mask, region in maps]
            if len(self.last_examples) < EXAMPLES and batch.get("kind") is None:
                self._keep_examples(batch)
        else:
            self._update_quality(stage, maps, self.network.gate.threshold)

    @torch.no_grad()
    def _keep_examples(self, batch: dict) -> None:
        """The first validation instances' images, ``m`` and ROI by view, for the pictures a callback
        draws (:class:`mirage_gsd.callbacks.mask_pictures.MaskPictures`); their gates once it is chosen."""
        for k in range(min(EXAMPLES - len(self.last_examples), len(batch["id"]))):
            self.last_examples.append({"id": batch["id"][k], **{
                view: {"image": batch[view][k].detach().cpu(),
                       "mask": self.network.probability(batch[view][k : k + 1])[0].detach().cpu(),
                       "roi": batch[f"{view}_roi"][k].detach().cpu()} for view in VIEWS}})

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, "test")

    def choose_gate(self, seen: list[tuple]) -> tuple[GateSettings, float]:
        """The candidate gate with the highest pooled soft IoU on ``seen`` ``(group, view, m, region)`` maps:
        the label is the ROI on paintings and 0 on every pixel of any other group."""
        masks = torch.cat([entry[2] for entry in seen])
        labels = torch.cat([G.mask_to_float(entry[3]) if entry[0] == "paint" else torch.zeros_like(entry[2])
                            for entry in seen])
        best, best_iou = self.candidates[0], -1.0
        for candidate in self.candidates:
            overlap = total = 0.0
            for start in range(0, masks.shape[0], 64):  # bounded memory for kornia's unfolded dilation
                gate = candidate.soften(masks[start:start + 64])
                label = labels[start:start + 64]
                inter = float((gate * label).sum())
                overlap += inter
                total += float(gate.sum() + label.sum()) - inter
            iou = overlap / max(total, 1e-12)
            if iou > best_iou:
                best, best_iou = candidate, iou
        return best, best_iou

    def on_validation_epoch_start(self) -> None:
        self.last_examples = []

    def on_validation_epoch_end(self) -> None:
        seen, self._seen = self._seen, []
        if self.trainer.sanity_checking or not seen:
            for key in ("pooled", *VIEWS):
                self.quality[f"val_{key}"].reset()
            return
        gate, iou = self.choose_gate(seen)
        self.network.set_gate(gate)
        # the quality figures at the chosen threshold, by view
        self._update_quality("val", seen, gate.threshold)
        scores = self._quality("val")
        self.log("val/mask_iou", iou, prog_bar=True)
        for key, value in scores.items():
            if key != "views":
                self.log(f"val/mask/{key}", value)
        for view, figures in scores["views"].items():
            for key, value in figures.items():
                self.log(f"val/mask/{view}/{key}", value)
        for key, value in zip(("threshold", "dilation", "sigma"), (gate.threshold, gate.dilation, gate.sigma), strict=True):
            self.log(f"val/gate/{key}", float(value))
        self.last_results["val"] = {"gate": gate.__dict__, "soft_iou": iou, "step": self.global_step, **scores}
        for example in self.last_examples:  # the gate the pictures show is the one just chosen
            for view in VIEWS:
                example[view]["gate"] = gate.soften(example[view]["mask"][None])[0]
        folder = Path(self.results_dir or self.trainer.log_dir or self.trainer.default_root_dir)
        if self.global_rank == 0:
            title = f"mirage mask on the validation split, step {self.global_step} (gate chosen: {_gate_text(gate)}, " \
                    f"soft IoU {iou:.3f})"
            if self.trainer.state.fn == "validate":
                # `validate` re-chooses the gate (other candidates, the same weights): keep it with the mask
                from mirage_gsd.gsd.mask.network import save_mask

                save_mask(self.network, folder / "mirage_mask")
                (folder / "mirage_mask_val.json").write_text(json.dumps(self.last_results["val"], indent=1))
                title += f" -> {folder / 'mirage_mask'}"
            rank_zero_info(format_quality(self.last_results["val"], title))

    def on_test_epoch_end(self) -> None:
        scores = self._quality("test")
        table = {"gate": self.network.gate.__dict__, "gate_chosen_on": "validation scenes", **scores}
        self.last_results["test"] = table
        folder = Path(self.results_dir or self.trainer.log_dir or self.trainer.default_root_dir)
        if self.global_rank == 0:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / "mirage_mask_test.json"
            path.write_text(json.dumps(table, indent=1))
            print(format_quality(table, f"mirage mask on the test split (gate: {_gate_text(self.network.gate)})"))
            print(f"full precision: {path}")

    # --- checkpoints -------------------------------------------------------------------------

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """A checkpoint written before gates could be hard or region-relative keeps a shorter gate buffer."""
        if "state_dict" in checkpoint:
            checkpoint["state_dict"] = complete_gate_buffer(checkpoint["state_dict"], "network.gate_settings")

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Plain hyper-parameters (the file opens with ``weights_only``) and the record :func:`load_mask_network` reads."""
        if "hyper_parameters" in checkpoint:
            checkpoint["hyper_parameters"] = plain_values(dict(checkpoint["hyper_parameters"]))
        checkpoint["mirage_mask"] = self.network.config()
        # how long it trained: a fast_dev_run try-out is a check of the set-up, never a mask (load_mask_network refuses it)
        try_out = bool(self._trainer is not None and self.trainer.fast_dev_run)
        checkpoint[MASK_FIT_RECORD] = {"steps": int(self.global_step), "fast_dev_run": try_out}


def _gate_text(gate: GateSettings) -> str:
    return f"threshold {gate.threshold:g}, dilation {gate.dilation}, blur sigma {gate.sigma:g}"


def format_quality(table: dict, title: str) -> str:
    """Mask quality as a few aligned lines, each view's and both together ("-" where a group had no image)."""
    def cell(figures, key):
        value = figures.get(key, float("nan"))
        return "-" if value != value else f"{value:.3f}"

    lines = [title, f"  {'':<8}{'IoU':>7}{'recall':>8}{'prec.':>7}{'m paint':>9}   mean m / share > 0.5 on"]
    rows = [*((view, table.get("views", {}).get(view, {})) for view in VIEWS), ("both", table)]
    for name, figures in rows:
        groups = "  ".join(f"{label} {cell(figures, group + '_mean')}/{cell(figures, group + '_share')}"
                           for group, label in (("twin", "twins"), ("flat", "flats"), ("negative", "negatives"),
                                                ("people", "people")) if cell(figures, group + "_mean") != "-")
        lines.append(f"  {name:<8}{cell(figures, 'iou'):>7}{cell(figures, 'recall'):>8}{cell(figures, 'precision'):>7}"
                     f"{cell(figures, 'paint_mean'):>9}   {groups}")
    return "\n".join(lines)


__all__ = ["MaskModule", "balanced_bce", "format_quality"]
