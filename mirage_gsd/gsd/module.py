"""``GSDModule``: Grounded Self-Distillation of a depth backbone, as a LightningModule.

The student is a registered backbone with LoRA on its encoder (or a finetuned encoder/decoder for
the ablations); the teacher is the same weights with the adapters disabled (or a frozen copy).
Each training batch is dual-view (full image and crop); validation and test compute DCS, CCS and
BG R^2 for student and teacher on the benchmark's fixed instances and report the relative change
(the paper's Table 1). Checkpoints carry only what training changed: the adapters and the gate.
Each training step reseeds torch from (seed, epoch, batch, rank) (:func:`step_seed`), so a resumed
run repeats the uninterrupted one bit for bit; the seed travels in the checkpoint.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from lightning.pytorch import LightningModule
from lightning.pytorch.utilities import rank_zero_info, rank_zero_only

from mirage_gsd import geometry as G
from mirage_gsd.console import relative_change
from mirage_gsd.gsd.checkpoint_format import (
    check_backbone_args,
    check_state_dict,
    hparams_for_checkpoint,
    lora_from_plain,
    loss_from_plain,
    run_record,
)
from mirage_gsd.gsd.lora import LoRASettings, configure_finetuning, make_teacher, trainable_summary
from mirage_gsd.gsd.losses import GSDLoss, autocast_disabled
from mirage_gsd.gsd.mask.gate import GatedStudent, check_repair
from mirage_gsd.gsd.mask.network import load_mask_network
from mirage_gsd.gsd.paint_head import PaintProbe
from mirage_gsd.gsd.selective import FeatureTap, feature_gap_hinge, feature_gap_stats
from mirage_gsd.gsd.tables import TABLE_KEYS, paper_reference, print_table, what_was_scored
from mirage_gsd.gsd.teacher_memo import MemoizedNetwork, TeacherMemo, teacher_is_constant
from mirage_gsd.metrics.mask_quality import MaskQuality
from mirage_gsd.metrics.mirage import DCSCCS, BackgroundPreservation
from mirage_gsd.metrics.selectivity import SelectivityScore
from mirage_gsd.registry import create_backbone, portable_pretrained
from mirage_gsd.scenes.protocol import VIEWS

OptimizerFactory = Callable[[Iterable[torch.nn.Parameter]], torch.optim.Optimizer]


def default_optimizer(params: Iterable[torch.nn.Parameter]) -> torch.optim.Optimizer:
    """The paper's optimizer: AdamW, lr 1e-4, weight decay 0.01."""
    return torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01)


#: what the student rows of a table are, by ``model.repair`` (with ``model.mask``)
STUDENT_ROW = {None: "gated: (1 - m') * teacher + m' * student",
               "plane": "repaired: the teacher with the plane of the ring around m' inside m' (no student)"}


class GSDModule(LightningModule):
    """Teacher/student self-distillation with a pluggable backbone.

    Args:
        backbone: registered backbone name (``python -m mirage_gsd backbones`` lists them).
        backbone_args: keyword arguments of the backbone adapter (e.g. ``pretrained: <folder>``).
        finetune: ``"lora"`` (the paper), ``"encoder"`` or ``"decoder"`` (ablations).
        lora: LoRA hyper-parameters (r 16, alpha 32, dropout 0.05, bias none).
        separate_teacher: keep a frozen copy of the weights as teacher even with LoRA.
        loss: the objective with its weights (:class:`GSDLoss`); ablations change it by config.
        optimizer: a callable ``params -> Optimizer`` (LightningCLI: ``class_path`` + ``init_args``).
        loss_space: ``"disparity"`` turns depth outputs into disparity before the loss (planes are
            affine in disparity); ``"native"`` uses the backbone's output as it is.
        results_dir: where the validation/test tables are written (default: the logger's folder).
        paint_probe: (off at 0, beyond the paper) weight of a training-only paint-vs-real probe on
            the student's features (:mod:`mirage_gsd.gsd.paint_head`); needs the real-object masks of
            paired batches (``data.paired_twins``). Never part of the student or its exports.
        feature_gap: (off at 0, beyond the paper) weight of the feature-gap hinge on paired batches
            (:mod:`mirage_gsd.gsd.selective`): zero once the student's painting-vs-twin feature distance
            in the ROI, at the backbone's probe features, is at least ``feature_gap_share`` of the
            teacher's. The gap itself (``train/<view>/feature_gap``: student, relative to the twin's
            feature norm; ``..._teacher``; ``..._kept`` = student / teacher) is logged on every paired
            batch whatever the weight, and never enters the loss at 0.
        feature_gap_share: the share of the teacher's gap the hinge asks the student to keep.
        view_backward: ``"joint"`` backpropagates both views' loss at once (both graphs held);
            ``"sequential"`` backpropagates the crop view before the full view runs, so one view's
            activations are held at a time (about half the peak; same gradients, bench/memory.py).
        teacher_memo_mb: host memory for the teacher's validation/test predictions, kept per input so
            later validation rounds do not recompute them (:mod:`mirage_gsd.gsd.teacher_memo`; the same
            scores). ``None``: 1 GiB for CPU inputs, off on accelerators (where the exact key costs
            about a forward); 0 turns it off; off by itself for a LoRA teacher whose network has batch norm.
            The same budget holds the student's predictions during one ``test`` run (its weights fixed
            there), so a callback scoring the test instances again (:meth:`evaluation_networks`) reuses them.
        paper_rows: the paper's reported rows the test and validation tables print beside the measured
            ones, with measured / paper: ``{"teacher": "dav2l_teacher", "student": "dav2l_gsd"}``, names
            of the shipped paper tables (:mod:`mirage_gsd.paper`). Comparable only at the
            paper's data and prediction size.
        mask: (beyond the paper) a mirage mask (a mask checkpoint or a ``mirage_mask/`` folder,
            :mod:`mirage_gsd.gsd.mask`): validation, test and predict then score and write the gated
            student, the teacher outside the mask and the student inside (:class:`GatedStudent`),
            and predict also writes the mask. Training never sees it.
        repair: (beyond the paper, with ``mask``) ``"plane"``: detect-and-repair instead of the gated
            student: evaluation and predict answer with the teacher, its disparity inside the mask's gate
            replaced by the plane of the ring around it (no student runs).
        predict_who: the network :meth:`predict_step` answers with: ``"student"`` (the evaluated
            student) or ``"teacher"`` (the frozen base). The CLI links it from ``--writer.who``; a run's
            choice, not the model's, so checkpoints never keep it.
    """

    def __init__(
        self,
        backbone: str = "dpt_dinov2",
        backbone_args: dict[str, Any] | None = None,
        finetune: Literal["lora", "encoder", "decoder"] = "lora",
        lora: LoRASettings | dict | None = None,
        separate_teacher: bool = False,
        loss: GSDLoss | None = None,
        optimizer: OptimizerFactory = default_optimizer,
        loss_space: Literal["disparity", "native"] = "disparity",
        results_dir: str | None = None,
        view_backward: Literal["joint", "sequential"] = "joint",
        paint_probe: float = 0.0,
        feature_gap: float = 0.0,
        feature_gap_share: float = 0.5,
        teacher_memo_mb: float | None = None,
        paper_rows: dict[str, str] | None = None,
        mask: str | None = None,
        repair: str | None = None,
        predict_who: Literal["student", "teacher"] = "student",
    ):
        super().__init__()
        if predict_who not in ("student", "teacher"):
            raise ValueError(f"model.predict_who must be 'student' or 'teacher', got {predict_who!r}")
        self.predict_who = predict_who
        if view_backward not in ("joint", "sequential"):
            raise ValueError(f"model.view_backward must be 'joint' or 'sequential', got {view_backward!r}")
        self.view_backward = view_backward
        self.save_hyperparameters(ignore=["loss", "optimizer", "predict_who"])
        if isinstance((backbone_args or {}).get("pretrained"), str):
            # the checkpoint names the base as given, a shipped asset relative to the package: runs stay portable
            self.hparams["backbone_args"] = {**backbone_args, "pretrained": portable_pretrained(backbone_args["pretrained"])}
        self.backbone_name = backbone
        check_backbone_args(backbone, backbone_args)
        self.student = create_backbone(backbone, **(backbone_args or {}))
        teacher_mode = "encoder" if separate_teacher and finetune == "lora" else finetune
        if teacher_mode != "lora":
            self.teacher = make_teacher(self.student, "encoder")  # a frozen copy, taken before any change
        if isinstance(lora, dict):  # hyper-parameters of CLI-made checkpoints hold plain dicts
            lora = lora_from_plain(lora)
        configure_finetuning(self.student, finetune, lora or LoRASettings())
        if teacher_mode == "lora":
            self.teacher = make_teacher(self.student, "lora")
        self.finetune = finetune
        if isinstance(loss, dict):  # a checkpoint's loss settings ({class_path, init_args}): checked, never imported
            loss = loss_from_plain(loss)
        self.loss = loss or GSDLoss()
        self._set_selective_options(backbone, paint_probe, feature_gap, feature_gap_share)
        self._teacher_memo = TeacherMemo(teacher_memo_mb if teacher_is_constant(self.teacher, self.student) else 0.0)
        self._test_student_memo = TeacherMemo(teacher_memo_mb)  # cleared at each test start: the weights are fixed there
        self.optimizer_factory = optimizer
        self.loss_space = loss_space
        self.results_dir = results_dir
        self.paper = paper_reference(paper_rows)
        # adapters and gate are all a checkpoint needs; the frozen base comes from the backbone args
        self.strict_loading = False
        check_repair(repair, mask)
        self.repair = repair
        self._set_metrics(mask)
        self.last_results: dict[str, dict] = {}
        # per-instance (full, crop) top-10% sums and means of the last table, for the second-order-space
        # plot (mirage_gsd.callbacks.second_order_plot draws it)
        self.last_points: dict[str, dict[str, list[dict]]] = {}
        self._term_history: dict[str, list[torch.Tensor]] = {}
        self._trajectory_seed: int | None = None

    def _set_selective_options(self, backbone: str, paint_probe: float, feature_gap: float,
                               feature_gap_share: float) -> None:
        """The options beyond the paper that read the student's features: the training-only paint
        probe and the feature-gap hinge (both off at 0)."""
        self.paint_probe_weight = float(paint_probe)
        self.paint_probe = None
        if self.paint_probe_weight < 0:
            raise ValueError(f"model.paint_probe must be >= 0, got {paint_probe}")
        if self.paint_probe_weight > 0:
            named = self.student.probe_features()
            if named is None:
                raise ValueError(f"model.paint_probe: backbone {backbone!r} names no feature map to probe "
                                 "(DepthBackbone.probe_features); use 0 or a backbone that does (dpt_dinov2)")
            self.paint_probe = PaintProbe(*named)
        self.feature_gap_weight, self.feature_gap_share = float(feature_gap), float(feature_gap_share)
        if self.feature_gap_weight < 0 or not self.feature_gap_share > 0:
            raise ValueError(f"model.feature_gap must be >= 0 and model.feature_gap_share > 0, got {feature_gap}, "
                             f"{feature_gap_share}")
        self._feature_taps = self._make_feature_taps(backbone, self.feature_gap_weight > 0)

    def _set_metrics(self, mask: str | None) -> None:
        """The synced score states of validation and test, and the frozen mirage mask with its own
        quality metric when ``model.mask`` names one."""
        self._metrics: dict[str, torch.nn.Module] = torch.nn.ModuleDict()
        for stage in ("val", "test"):
            for who in ("student", "teacher"):
                self._metrics[f"{stage}_{who}_dcs"] = DCSCCS()
                self._metrics[f"{stage}_{who}_bg"] = BackgroundPreservation()
        self._metrics["val_selectivity"] = SelectivityScore()  # fed only by val batches with twins (data.val_twins)
        # the mirage mask: loaded frozen, never trained here and never part of this module's checkpoints
        self.mirage_mask = None if mask is None else load_mask_network(mask, option="model.mask").requires_grad_(False)
        self.mask_source = mask
        if self.mirage_mask is not None:  # the mask's own quality on the evaluated paintings (and twins, with data.val_twins)
            for stage, view in itertools.product(("val", "test"), VIEWS):
                self._metrics[f"{stage}_mask_{view}"] = MaskQuality(groups=("twin",))

    # --- predictions -------------------------------------------------------------------------

    def _to_loss_space(self, prediction: torch.Tensor) -> torch.Tensor:
        return G.to_disparity(prediction, self.student.output) if self.loss_space == "disparity" else prediction

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """The student's prediction for images (B, 3, H, W) in [0, 1]."""
        return self.student(images)

    def predict_pair(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(student, teacher)`` predictions, in the loss space."""
        teacher = self.teacher(images)
        return self._to_loss_space(self.student(images)), self._to_loss_space(teacher)

    # --- training ----------------------------------------------------------------------------

    def on_fit_start(self) -> None:
        label = "LoRA" if self.finetune == "lora" else f"{self.finetune} finetune"
        rank_zero_info(trainable_summary(self.student, f"{self.backbone_name} {label}"))
        gate = sum(p.numel() for p in self.loss.parameters())
        rank_zero_info(f"plane gate: {gate:,} parameters")
        if self.paint_probe is not None:
            probe = sum(p.numel() for p in self.paint_probe.parameters())
            rank_zero_info(f"paint probe (training only, weight {self.paint_probe_weight:g}): {probe:,} parameters")
        if self._trajectory_seed is None:  # a resumed run keeps the seed its checkpoint holds
            self._trajectory_seed = int(os.environ.get("PL_GLOBAL_SEED", 0))

    def on_train_batch_start(self, batch: dict, batch_idx: int) -> None:
        # each step's randomness (LoRA dropout, the loss's random ring halves) depends only on
        # (seed, epoch, batch, rank): a resumed run and any num_workers draw what an uninterrupted run drew
        seed = self._trajectory_seed if self._trajectory_seed is not None else 0
        torch.manual_seed(step_seed(seed, self.current_epoch, batch_idx, self.global_rank))

    def _make_feature_taps(self, backbone: str, required: bool) -> tuple[FeatureTap, FeatureTap] | None:
        """Forward hooks on the student's and the teacher's probe features (one module for a LoRA
        teacher, which is the student with its adapters off); None where the backbone names none."""
        named = self.student.probe_features()
        if named is None:
            if required:
                raise ValueError(f"model.feature_gap: backbone {backbone!r} names no feature map "
                                 "(DepthBackbone.probe_features); use 0 or a backbone that does (dpt_dinov2)")
            return None
        student_tap = FeatureTap(named[0])
        frozen = getattr(self.teacher, "frozen", None)
        return student_tap, (student_tap if frozen is None else FeatureTap(frozen.probe_features()[0]))

    def _branch_inputs(self, batch: dict, view: str) -> dict:
        """One view's loss inputs: student and teacher predictions with the view's masks (and, on paired
        batches, both networks' probe features, for the feature gap)."""
        taps = self._feature_taps if batch.get("pairs") is not None and self._feature_taps is not None else None
        if self.paint_probe is None and taps is None:
            student, teacher = self.predict_pair(batch[view])
        else:  # the teacher first, as predict_pair: it runs the same (adapter-free) network
            with taps[1].capturing(f"{view}/teacher") if taps else contextlib.nullcontext():
                teacher = self._to_loss_space(self.teacher(batch[view]))
            with contextlib.ExitStack() as stack:
                if self.paint_probe is not None:
                    stack.enter_context(self.paint_probe.capturing(view))
                if taps:
                    stack.enter_context(taps[0].capturing(f"{view}/student"))
                student = self._to_loss_space(self.student(batch[view]))
        inputs = {"student": student, "teacher": teacher, "roi": batch[f"{view}_roi"], "instances": batch[f"{view}_instances"]}
        if f"{view}_objects" in batch:  # paired batches: the twins' real-object masks
            inputs["objects"] = batch[f"{view}_objects"]
        return inputs

    def _with_feature_gap(self, out: dict, batch: dict, view: str) -> dict:
        """Log the view's painting-vs-twin feature gap on a paired batch; with ``feature_gap`` on, add its
        hinge (``<view>/feature_gap_hinge``) to ``loss``."""
        pairs = batch.get("pairs")
        if pairs is None or self._feature_taps is None:
            return out
        student = self._feature_taps[0].take(f"{view}/student")
        teacher = self._feature_taps[1].take(f"{view}/teacher")
        if pairs.numel() == 0:
            return out
        paint, twin = pairs[:, 0], pairs[:, 1]
        roi = batch[f"{view}_roi"][paint]
        with torch.no_grad():
            of_teacher = feature_gap_stats(teacher[paint], teacher[twin], roi)
        with torch.set_grad_enabled(self.feature_gap_weight > 0 and torch.is_grad_enabled()):
            of_student = feature_gap_stats(student[paint], student[twin], roi)
        valid = of_student["valid"]
        count = valid.sum().clamp_min(1)
        logged = {f"{view}/feature_gap": (of_student["relative"] * valid).sum() / count,
                  f"{view}/feature_gap_teacher": (of_teacher["relative"] * valid).sum() / count,
                  f"{view}/feature_gap_kept": (of_student["gap"] * valid).sum() / (of_teacher["gap"] * valid).sum().clamp_min(1e-12)}
        out = {**out, **{key: value.detach() for key, value in logged.items()}}
        if self.feature_gap_weight > 0:
            hinge = feature_gap_hinge(of_student["gap"], of_teacher["gap"], valid, self.feature_gap_share)
            out = {**out, f"{view}/feature_gap_hinge": hinge.detach(), "loss": out["loss"] + self.feature_gap_weight * hinge}
        return out

    def _with_probe(self, out: dict, batch: dict, view: str) -> dict:
        """Add the view's paint-probe term (``<view>/paint_probe``, weighted into ``loss``) when it is on."""
        if self.paint_probe is None:
            return out
        if f"{view}_objects" not in batch:
            raise ValueError("model.paint_probe needs the real-object masks of paired batches: set data.paired_twins: true")
        term = self.paint_probe.loss(self.paint_probe.take(view), batch[f"{view}_roi"], batch[f"{view}_objects"],
                                     batch["is_negative"])
        return {**out, f"{view}/paint_probe": term.detach(), "loss": out["loss"] + self.paint_probe_weight * term}

    def _crop_view_backward_first(self, batch: dict, batch_idx: int) -> tuple[dict, torch.Tensor]:
        """``view_backward="sequential"``: the crop view's forward, loss and backward run before the
        full view's forward, so its graph is freed first; returns the logged terms and the full
        view's loss, which Lightning backpropagates. The loss is a sum over views, so the gradients
        are the joint ones; the crop backward goes through the strategy like Lightning's own (precision
        plugin's loss scaling, the accumulation divisor) with the gradient sync left to the last one.
        """
        if batch_idx % self.trainer.accumulate_grad_batches == 0:  # what Lightning zeroes after training_step
            for optimizer in self.trainer.optimizers:
                optimizer.zero_grad()
        negative, pairs = batch["is_negative"], batch.get("pairs")
        crop = self._with_probe(self.loss(self._branch_inputs(batch, "crop"), None, negative, pairs), batch, "crop")
        crop = self._with_feature_gap(crop, batch, "crop")
        strategy = self.trainer.strategy
        block_sync = getattr(strategy, "block_backward_sync", contextlib.nullcontext)
        with block_sync(), autocast_disabled(batch["crop"].device.type):
            strategy.backward(crop["loss"] / self.trainer.accumulate_grad_batches, None)
        full = self._with_probe(self.loss(None, self._branch_inputs(batch, "full"), negative, pairs), batch, "full")
        full = self._with_feature_gap(full, batch, "full")
        out = {**crop, **full, "loss": crop["loss"].detach() + full["loss"].detach()}
        return out, full["loss"]

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        if self.view_backward == "sequential":
            out, to_backward = self._crop_view_backward_first(batch, batch_idx)
        else:
            out = self.loss(self._branch_inputs(batch, "crop"), self._branch_inputs(batch, "full"), batch["is_negative"],
                            batch.get("pairs"))
            for view in ("crop", "full"):
                out = self._with_probe(out, batch, view)
                out = self._with_feature_gap(out, batch, view)
            to_backward = out["loss"]
        batch_size = batch["crop"].shape[0]
        self.log("train/loss", out["loss"], prog_bar=True, batch_size=batch_size)
        # every term of every view (train/crop/seam, train/full/gate, ...): what holds the student up.
        # Each is the mean over the last log_every_n_steps steps: Lightning records every n-th step
        # only, and with 4 illusion batches to 1 negative an n of 10 would record negative batches only
        window = self._log_window()
        for name, value in out.items():
            if name != "loss":
                recent = self._term_history.setdefault(name, [])
                recent.append(torch.as_tensor(value).detach().float())
                del recent[:-window]
                self.log(f"train/{name}", torch.stack(recent).mean(), batch_size=batch_size)
        return to_backward

    def _log_window(self) -> int:
        return max(1, int(getattr(self._trainer, "log_every_n_steps", 1) or 1))  # 1 without a trainer

    def optimizer_zero_grad(self, epoch: int, batch_idx: int, optimizer) -> None:
        # Lightning zeroes between training_step and its backward, which would drop the crop view's
        # gradients: view by view, training_step zeroes at the window's first batch instead
        if self.view_backward != "sequential":
            super().optimizer_zero_grad(epoch, batch_idx, optimizer)

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        return self.optimizer_factory(params)

    # --- evaluation --------------------------------------------------------------------------

    def _eval_step(self, batch: dict, stage: str) -> dict | None:
        if not batch["id"]:  # every item of the batch was unreadable (the datamodule named them)
            return None
        crop_size = tuple(batch["crop"].shape[-2:])
        roi = batch["crop_roi"]
        preds, raw = {}, {}
        # score in float64 as `score` does: float32 resampling moved a world teacher's CCS by 4%
        exact = torch.float32 if batch["crop"].device.type == "mps" else torch.float64
        for who, net in self._eval_networks(stage):
            full = net(batch["full"]).to(exact)
            crop = net(batch["crop"]).to(exact)
            raw[who] = (full, crop)
            # the networks run under the trainer's autocast; resampling and scores never do
            with autocast_disabled(batch["crop"].device.type):
                full_in_crop, crop = G.crop_pair(full, crop, batch["crop_box"].to(exact), batch["image_size"].to(exact), crop_size)
                preds[who] = (full_in_crop, crop)
                self._metrics[f"{stage}_{who}_dcs"].update(full_in_crop, crop, roi)
        # background preservation: the crop prediction against the teacher's full view
        teacher_full = preds["teacher"][0]
        with autocast_disabled(batch["crop"].device.type):
            for who in ("student", "teacher"):
                self._metrics[f"{stage}_{who}_bg"].update(preds[who][1], teacher_full, roi)
        if stage == "val" and "crop_twin" in batch:
            self._update_selectivity(batch, raw)
        if self.mirage_mask is not None:
            self._update_mask_quality(batch, stage)
        self._last_prediction_size = crop_size
        return preds

    def _eval_networks(self, stage: str = "val") -> tuple:
        """``(who, network)`` for evaluation: the student (gated by the mirage mask when there is one),
        and the teacher through its memo (the same predictions; a repeated validation input is not
        recomputed); in ``test`` the student through its own memo too (:meth:`evaluation_networks`)."""
        teacher = MemoizedNetwork(self.teacher, self._teacher_memo)
        student = self.evaluated_student(teacher)
        if stage == "test":
            student = MemoizedNetwork(student, self._test_student_memo)
        return (("student", student), ("teacher", teacher))

    def evaluation_networks(self) -> dict[str, torch.nn.Module]:
        """``{"teacher", "student"}`` as the test loop calls them, each through a memo of its predictions
        by exact input: a callback that scores the test instances again after the loop (the world
        report) gets the loop's answers back instead of a second forward pass. The student's memo
        lives for one ``test`` run, where its weights cannot change."""
        return dict(self._eval_networks("test"))

    def on_test_start(self) -> None:
        self._test_student_memo.clear()

    def evaluated_student(self, teacher=None) -> torch.nn.Module:
        """What evaluation and predict call the student: the student itself, or with ``model.mask`` the
        gated student (with ``model.repair``, the repaired teacher; ``teacher``: the teacher's callable,
        default the teacher itself)."""
        if self.mirage_mask is None:
            return self.student
        return GatedStudent(self.student, teacher or self.teacher, self.mirage_mask, repair=self.repair)

    def load_state_dict(self, *args, **kwargs):
        self._teacher_memo.clear()  # new weights may change the teacher's answers
        self._test_student_memo.clear()
        return super().load_state_dict(*args, **kwargs)

    def _apply(self, fn, *args, **kwargs):
        if hasattr(self, "_teacher_memo"):  # a dtype change alters the teacher's answers
            self._teacher_memo.clear()
            self._test_student_memo.clear()
        return super()._apply(fn, *args, **kwargs)

    @torch.no_grad()
    def _update_mask_quality(self, batch: dict, stage: str) -> None:
        """IoU / recall / precision of the mirage mask on each view's ROIs; mean ``m`` on the twins' ROIs."""
        threshold = self.mirage_mask.gate.threshold
        for view in VIEWS:
            quality = self._metrics[f"{stage}_mask_{view}"]
            roi = batch[f"{view}_roi"]
            quality.update("paint", self.mirage_mask.probability(batch[view], roi.shape[-2:]), roi, threshold)
            if f"{view}_twin" in batch:
                quality.update("twin", self.mirage_mask.probability(batch[f"{view}_twin"], roi.shape[-2:]), roi)

    def _update_selectivity(self, batch: dict, raw: dict) -> None:
        """``val/selective`` (:mod:`mirage_gsd.metrics.selectivity`): ROI energies of both networks on the
        paintings (``raw``: who -> (full, crop) predictions) and on their twins, in both views."""
        exact = raw["student"][0].dtype
        twins = {who: (self._to_loss_space(net(batch["full_twin"]).to(exact)), self._to_loss_space(net(batch["crop_twin"]).to(exact)))
                 for who, net in self._eval_networks()}
        paint = {who: tuple(self._to_loss_space(p) for p in raw[who]) for who in raw}
        with autocast_disabled(batch["crop"].device.type):
            for k, key in enumerate(("full_roi", "crop_roi")):
                roi = batch[key]
                maps = [paint["student"][k], paint["teacher"][k], twins["student"][k], twins["teacher"][k]]
                maps = [m if m.shape[-2:] == roi.shape[-2:] else torch.nn.functional.interpolate(m, roi.shape[-2:], mode="bilinear")
                        for m in maps]
                self._metrics["val_selectivity"].update(*maps, roi)


    def validation_step(self, batch: dict, batch_idx: int) -> dict | None:
        """Update the scores; returns ``{who: (full_in_crop, crop)}`` for who in student, teacher:
        the (B, 1, h, w) predictions as scored, for callbacks (:mod:`mirage_gsd.callbacks.val_images`)."""
        return self._eval_step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> dict | None:
        """As :meth:`validation_step`: the predictions as scored, for callbacks (the world study's report)."""
        return self._eval_step(batch, "test")

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        """Per photo: ``prediction`` (1, H, W) at the photo's size, ``native`` (1, h, w) as the
        network gave it (the backbone's own output, disparity or depth), and ``path``.

        ``batch`` holds photos of one size at their own resolution
        (:func:`mirage_gsd.gsd.data.photos.photo_loader`); the network's own ``infer`` (the adapter's
        post-processing, :meth:`backbones.base.DepthBackbone.infer`) is the inference path the
        Python API and the exports share. ``predict_who`` (the module's argument, ``--writer.who``
        on the command line) picks the network.
        """
        if batch["image"].shape[0] == 0:  # every photo of the batch was undecodable
            return {"prediction": [], "native": [], "path": []}
        net = self.teacher if self.predict_who == "teacher" else self.evaluated_student()
        gates = None
        if isinstance(net, GatedStudent):  # the mask written is the one the prediction used: one pass
            depth, native, gates = net.infer(batch["image"], return_mask=True)
        else:
            depth, native = net.infer(batch["image"])
            if self.mirage_mask is not None:  # where the model is likely fooled, at the photo's size, whoever predicted
                gates = self.mirage_mask.gate_map(batch["image"])
        out = {"prediction": list(depth), "native": list(native), "path": batch["path"]}
        if gates is not None:
            out["mirage_mask"], out["mirage_gate"] = list(gates[0]), list(gates[1])
        return out

    def _finish(self, stage: str) -> dict:
        table: dict[str, dict[str, float]] = {}
        points: dict[str, list[dict]] = {}  # per-instance (full, crop) values for the second-order-space plot
        for who in ("student", "teacher"):
            scores = self._metrics[f"{stage}_{who}_dcs"].compute()
            with self._metrics[f"{stage}_{who}_dcs"].sync_context():
                top, mean, valid = self._metrics[f"{stage}_{who}_dcs"].per_instance()
            pairs = zip(top[valid].tolist(), mean[valid].tolist(), strict=True)
            points[who] = [{"top10sum": t, "mean10": m} for t, m in pairs]
            background = self._metrics[f"{stage}_{who}_bg"].compute()
            row = {k: float(scores[k]) for k in TABLE_KEYS if k in scores}
            row["bg_r2"] = float(background["bg_r2"])
            row["n"] = int(scores["n"])
            table[who] = row
            self._metrics[f"{stage}_{who}_dcs"].reset()
            self._metrics[f"{stage}_{who}_bg"].reset()
        table["delta_pct"] = {k: relative_change(table["student"][k], table["teacher"][k]) for k in TABLE_KEYS}
        size = getattr(self, "_last_prediction_size", None)
        table["prediction_size"] = list(size) if size else None
        table["scored"] = what_was_scored(self.trainer, stage)
        if self.paper:
            table["paper"] = self.paper
            table["paper_ratio"] = {who: {k: table[who][k] / v if v > 0 else float("nan") for k, v in row.items() if k != "row"}
                                    for who, row in self.paper.items()}
        if self.mirage_mask is not None:  # the student rows above are the gated (or repaired) model's
            table["mirage_mask"] = {"source": str(self.mask_source), "gate": self.mirage_mask.gate.__dict__,
                                    "student": STUDENT_ROW[self.repair]}
            for view in VIEWS:
                quality = self._metrics[f"{stage}_mask_{view}"]
                # a group never seen (no validation twins) is left out rather than written as NaN
                table["mirage_mask"][view] = {key: float(value) for key, value in quality.compute().items()
                                              if value == value} if quality.update_count else {}
                quality.reset()
        selectivity = self._metrics["val_selectivity"]
        if stage == "val" and selectivity.update_count:  # validation twins were seen (data.val_twins)
            scores = selectivity.compute()
            table["selectivity"] = {key: float(value) for key, value in scores.items()}
            selectivity.reset()
        # the scores are already global (synced metric states): averaging the ranks' equal values changes
        # nothing and stops Lightning's per-key "use sync_dist=True" warning under DDP
        distributed = self.trainer.world_size > 1
        for who in ("student", "teacher"):
            for key in TABLE_KEYS:
                value = table[who][key]
                if math.isfinite(value):
                    self.log(f"{stage}/{who}/{key}", value, sync_dist=distributed,
                             prog_bar=(who == "student" and key in ("dcs", "ccs")))
        for key, value in table.get("selectivity", {}).items():  # val/selective: a checkpoint monitor (mode min)
            self.log(f"val/{key}" if key == "selective" else f"val/student/{key}", value, sync_dist=distributed)
        self.last_results[stage] = table
        self.last_points[stage] = points
        self._write_table(stage, table)
        return table

    def on_validation_epoch_end(self) -> None:
        if self.trainer.sanity_checking:
            for key, metric in self._metrics.items():
                if key.startswith("val_"):
                    metric.reset()
            return
        table = self._finish("val")
        if self.trainer.state.fn == "validate":  # the validate command prints its table; fit's validations only log
            folder = self.results_dir or self.trainer.log_dir or self.trainer.default_root_dir  # on every rank
            if self.global_rank == 0:
                print_table(table, title=f"3D-Mirage validation ({table['student']['n']} instances)",
                            json_path=Path(folder) / "mirage_val.json")

    def on_test_epoch_end(self) -> None:
        table = self._finish("test")
        folder = self.results_dir or self.trainer.log_dir or self.trainer.default_root_dir  # on every rank: it broadcasts
        if self.global_rank == 0:
            print_table(table, title=f"3D-Mirage test ({table['student']['n']} instances)",
                        json_path=Path(folder) / "mirage_test.json")

    def add_to_table(self, stage: str, key: str, rows: dict) -> None:
        """Add a callback's ``rows`` to the last ``stage`` table under ``key`` (the preservation
        benchmarks' after the test loop) and write ``mirage_<stage>.json`` again; call it on every rank."""
        if stage not in self.last_results:
            raise KeyError(f"add_to_table: no {stage} table yet (it is made at the {stage} epoch's end)")
        self.last_results[stage][key] = rows
        self._write_table(stage, self.last_results[stage])

    def _write_table(self, stage: str, table: dict) -> None:
        """Write ``mirage_<stage>.json``; call it on every rank."""
        # the folder on every rank: trainer.log_dir broadcasts, so it must not be read in rank-zero-only code
        folder = Path(self.results_dir or self.trainer.log_dir or self.trainer.default_root_dir)
        self._write_table_files(folder, stage, table)

    @rank_zero_only
    def _write_table_files(self, folder: Path, stage: str, table: dict) -> None:
        path = folder / f"mirage_{stage}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(table, indent=1))

    # --- small checkpoints -------------------------------------------------------------------

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Keep only trained tensors (adapters, gate, finetuned group); the base is in the config.
        Hyper-parameters are stored as plain values (:mod:`mirage_gsd.gsd.checkpoint_format`), so the
        file opens with ``weights_only``."""
        if "hyper_parameters" in checkpoint:
            checkpoint["hyper_parameters"] = hparams_for_checkpoint(checkpoint["hyper_parameters"])
        trained = {name for name, p in self.named_parameters() if p.requires_grad}
        checkpoint["state_dict"] = {k: v for k, v in checkpoint["state_dict"].items() if k in trained}
        # fast_dev_run: a try-out of the set-up, which the next fit into the same folder may replace
        try_out = bool(self._trainer is not None and self.trainer.fast_dev_run)
        checkpoint["mirage_gsd"] = {"backbone": self.backbone_name, "finetune": self.finetune, "trained_keys": len(trained),
                                    "trajectory_seed": self._trajectory_seed, "fast_dev_run": try_out}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """Lightning's restore (``--ckpt_path``): every tensor must be one of this model's with its
        shape, every trained one there (one line naming the file and the key otherwise)."""
        source = f"ckpt_path: {getattr(self._trainer, 'ckpt_path', None) or 'the checkpoint'}"
        record = run_record(checkpoint, source)
        if record.get("trajectory_seed") is not None:
            self._trajectory_seed = record["trajectory_seed"]
        check_state_dict(checkpoint.get("state_dict", {}), {k: v.shape for k, v in self.state_dict().items()}, source)
        expected = {name for name, p in self.named_parameters() if p.requires_grad}
        got = set(checkpoint.get("state_dict", {}))
        missing = expected - got
        if missing:
            raise KeyError(
                f"{source}: checkpoint does not fit this model: {len(missing)} trained tensors missing "
                f"(e.g. {sorted(missing)[:2]}); was it written for backbone "
                f"{record.get('backbone')!r}?"
            )


def step_seed(seed: int, epoch: int, batch_idx: int, rank: int) -> int:
    """A 63-bit torch seed for one training step, well mixed from its four coordinates."""
    return int(np.random.SeedSequence([seed % 2**32, epoch, batch_idx, rank]).generate_state(2, np.uint64)[0] >> 1)
