"""What a world-study variant reports beyond the test table: bootstrap selectivity and the ROI border band.

:class:`StudyReport` is a test-loop callback (``world-study`` attaches it to each variant's ``test``):
it adds the world's ground-truth report (:mod:`mirage_gsd.benchmark.world_truth`), selectivity with a 95%
bootstrap interval over held-out scenes (the report's, :func:`study_selectivity`) and
:func:`border_band_share`, the part of ``t`` (hence of DCS) that lies on the ROI's border band, for
teacher, student and the ground truth (the flat ground the paint lies on); the world report's
DCS/CCS reference rows (a tilted plane, the ground truth, the ground truth with each ROI's plane);
and :func:`feature_gap_rows`, the painting-vs-twin feature gap of teacher and student at the
backbone's probe features (:mod:`mirage_gsd.gsd.selective`), the selectivity diagnosis's number.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from lightning.pytorch import Callback

from mirage_gsd import geometry as G
from mirage_gsd.gsd.selective import FeatureTap, feature_gap_stats
from mirage_gsd.metrics.functional import MIN_ROI_PIXELS, TOP_SHARE, aggregate_dcs_ccs, instance_dcs_ccs

BAND_PX = 2  # the ROI's border band: pixels within 2 px of the ROI's edge


# --- diagnostics -----------------------------------------------------------------------------


def border_band_share(full_in_crop: torch.Tensor, crop: torch.Tensor, roi: torch.Tensor, band: int = BAND_PX) -> dict:
    """Per-instance ``t`` (top-10% sum of L in the ROI, as DCS) and the part of it on the border band.

    Args: ``full_in_crop``, ``crop`` (B, 1, h, w) predictions in the crop frame, ``roi`` (B, 1, h, w).
    The band is the ROI minus its erosion by ``band`` px. Returns ``t`` and ``t_band`` (B, 2) as
    [full, crop] and ``valid`` (B,); ``t - t_band`` is what the interior alone contributes.
    """
    G.check_map(crop, "crop")
    mask = G.mask_to_bool(roi)
    interior = ~G.binary_dilate(~mask, 2 * band + 1) & mask
    views = torch.cat([full_in_crop, crop]).double()
    masks = torch.cat([mask, mask])
    response = G.second_order(G.quantile_normalize(views, masks)).flatten(1)
    inside = masks.flatten(1)
    values, order = response.masked_fill(~inside, -math.inf).sort(1, descending=True)
    count = inside.sum(1)
    top = torch.arange(values.shape[1])[None] < torch.ceil(TOP_SHARE * count)[:, None]
    on_band = (inside & ~torch.cat([interior, interior]).flatten(1)).gather(1, order)
    kept = torch.where(top, values, torch.zeros_like(values))
    t, t_band = kept.sum(1), (kept * on_band).sum(1)
    batch = crop.shape[0]
    return {"t": torch.stack([t[:batch], t[batch:]], 1), "t_band": torch.stack([t_band[:batch], t_band[batch:]], 1),
            "valid": count[:batch] >= MIN_ROI_PIXELS}


def dcs_of_top_sums(t: np.ndarray) -> float:
    """DCS from per-instance ``t`` pairs (N, 2): ``||mean t|| + mean ||t||``."""
    return float(np.linalg.norm(t.mean(0)) + np.linalg.norm(t, axis=1).mean()) if len(t) else float("nan")


def study_selectivity(world: dict, draws: int) -> dict:
    """The world report's bootstrap selectivity (:func:`mirage_gsd.benchmark.world_truth.bootstrap`, made with
    ``draws`` scene draws) in the study table's keys: the drops of the scene-mean ROI energies and the
    95% interval over scenes."""
    sel = world["selectivity"]
    return {"paint_drop_pct": sel["paint_energy_drop_pct"], "twin_drop_pct": sel["twin_energy_drop_pct"],
            "selectivity_pp": sel["selectivity_pp"], "selectivity_ci95": sel["ci95"]["selectivity_pp"],
            "scenes": world["teacher"]["n"], "draws": draws}


@torch.no_grad()
def feature_gap_rows(module, data: dict, batch_size: int = 16) -> dict | None:
    """Painting-vs-twin feature gap on :func:`~mirage_gsd.benchmark.world_truth.load_world_views` data.

    Returns ``{"teacher": {...}, "student": {...}, "kept": gap_S / gap_T}`` with each network's mean
    ``gap`` and ``relative`` gap over the pairs (:func:`mirage_gsd.gsd.selective.feature_gap_stats`),
    or ``None`` where the backbone names no probe features."""
    probe_features = getattr(module.student, "probe_features", None)  # a network that is no DepthBackbone names none
    named = probe_features() if probe_features is not None else None
    if named is None:
        return None
    tap = FeatureTap(named[0])
    values = {who: {"gap": [], "relative": []} for who in ("teacher", "student")}
    try:
        for start in range(0, len(data["paint"]), batch_size):
            roi = data["roi"][start : start + batch_size]
            for who, net in (("teacher", module.teacher), ("student", module.student)):
                features = {}
                for view in ("paint", "twin"):
                    with tap.capturing(view):
                        net(data[view][start : start + batch_size])
                    features[view] = tap.take(view)
                stats = feature_gap_stats(features["paint"], features["twin"], roi)
                for key in ("gap", "relative"):
                    values[who][key].append(stats[key][stats["valid"]])
    finally:
        tap.remove()
    rows = {who: {key: float(torch.cat(v).mean()) for key, v in keys.items()} for who, keys in values.items()}
    rows["kept"] = rows["student"]["gap"] / max(rows["teacher"]["gap"], 1e-12)
    return rows


# --- the per-variant report (a test-loop callback) ---------------------------------------------


class StudyReport(Callback):
    """At the end of ``test``: the world's ground truth, bootstrap selectivity and the border-band
    diagnostic, written to ``<out>/study_test.json`` (``out`` defaults to the trainer's log folder)."""

    def __init__(self, world: str, out: str | None = None, batch_size: int = 16):
        self.world, self.out, self.batch_size = Path(world), out, batch_size

    def on_test_start(self, trainer, pl_module) -> None:
        self._tally = _BandTally()

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        # the test step's own predictions, as scored (GSDModule.test_step returns them): no second pass
        if isinstance(outputs, dict) and {"teacher", "student"} <= set(outputs):
            self._tally.add(batch, {who: outputs[who] for who in ("teacher", "student")})

    @torch.no_grad()
    def _band_rows(self, trainer, module) -> dict:
        """The border-band rows from a pass of both networks over the test loader (where the test loop
        left no predictions, e.g. a module whose ``test_step`` returns none)."""
        tally = _BandTally()
        for batch in trainer.datamodule.test_dataloader():
            size = tuple(batch["crop"].shape[-2:])
            box, image_size = batch["crop_box"].double(), batch["image_size"].double()
            maps = {}
            for who, net in (("teacher", module.teacher), ("student", module.student)):
                full, crop = net(batch["full"]), net(batch["crop"])
                maps[who] = (G.resample_to_crop(full.double(), box, image_size, size),
                             torch.nn.functional.interpolate(crop.double(), size, mode="bilinear"))
            tally.add(batch, maps)
        return tally.rows()

    def on_test_end(self, trainer, pl_module) -> None:
        from mirage_gsd.benchmark.world_truth import (
            BOOTSTRAP_DRAWS,
            dcs_rows,
            evaluate_world,
            instance_statistics,
            load_world_views,
        )
        from mirage_gsd.callbacks.world_report import test_view_size

        # at the test loop's view size, as the demo's report: the native render is 2x the views the
        # student was trained and tested on
        data = load_world_views(self.world, test_view_size(trainer), "full")
        output = pl_module.student.output
        world = evaluate_world({"teacher": (pl_module.teacher, output), "student": (pl_module.student, output)},
                               data, self.batch_size, draws=BOOTSTRAP_DRAWS)
        report = {"mirage": getattr(pl_module, "last_results", {}).get("test"), "world": world,
                  "selectivity": study_selectivity(world, BOOTSTRAP_DRAWS), "border_band": self._border_band(trainer, pl_module),
                  "border_band_px": BAND_PX, "world_view_size": list(data["paint"].shape[-2:])}
        # the world report's reference rows (a tilted plane, the ground truth, the ground truth with each
        # ROI's plane: the flat answer), as the demo prints them, with 95% intervals over scenes
        rows, scenes = instance_statistics(trainer.datamodule.test_dataloader(), lambda batch: {})
        report["reference_rows"] = dcs_rows(rows, scenes, BOOTSTRAP_DRAWS)
        report["feature_gap"] = feature_gap_rows(pl_module, data, self.batch_size)
        folder = Path(self.out or trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "study_test.json").write_text(json.dumps(report, indent=1))

    def _border_band(self, trainer, module) -> dict:
        tally = getattr(self, "_tally", None)
        return tally.rows() if tally is not None and tally.count else self._band_rows(trainer, module)


class _BandTally:
    """Per-instance border-band ``t`` of each network (and of the ground truth, where the batch has the
    flat ground's depth), added a batch at a time from predictions already in the crop frame."""

    def __init__(self) -> None:
        self.t = {who: [] for who in ("teacher", "student", "ground_truth")}
        self.band, self.mean10 = {who: [] for who in self.t}, {who: [] for who in self.t}
        self.count = 0

    @torch.no_grad()
    def add(self, batch: dict, maps: dict) -> None:
        """``maps``: who -> ``(full_in_crop, crop)`` (B, 1, h, w) at the crop's size."""
        roi, size = batch["crop_roi"], tuple(batch["crop"].shape[-2:])
        maps = dict(maps)
        if "full_depth" in batch:  # the flat ground: both GT views bilinear from the full render
            disparity = 1.0 / batch["full_depth"].clamp_min(1e-3)
            truth = G.resample_to_crop(disparity.double(), batch["crop_box"].double(), batch["image_size"].double(), size)
            maps["ground_truth"] = (truth, truth)
        for who, (full_in_crop, crop) in maps.items():
            full_in_crop, crop = full_in_crop.double(), crop.double()
            out = border_band_share(full_in_crop, crop, roi)
            self.t[who].append(out["t"][out["valid"]])
            self.band[who].append(out["t_band"][out["valid"]])
            self.mean10[who].append(instance_dcs_ccs(full_in_crop, crop, roi)[1][out["valid"]])
        self.count += 1

    def rows(self) -> dict:
        rows = {}
        for who in self.t:
            if not self.t[who]:
                continue
            total, on_band = torch.cat(self.t[who]).numpy(), torch.cat(self.band[who]).numpy()
            means = torch.cat(self.mean10[who])
            ccs = aggregate_dcs_ccs(torch.from_numpy(total), means, torch.ones(len(means), dtype=torch.bool))["ccs"]
            rows[who] = {"dcs": dcs_of_top_sums(total), "dcs_without_band": dcs_of_top_sums(total - on_band),
                         "band_share": float(on_band.sum() / max(total.sum(), 1e-12)), "ccs": float(ccs)}
        return rows
