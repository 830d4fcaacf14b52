"""What the world study reports of a variant beyond the world report: the part of ``t`` (hence of
DCS) that lies on the ROI's border band (:func:`border_band_share`, tallied over the test loop by
:class:`BorderBandTally`) and the report's bootstrap selectivity in the study table's keys
(:func:`study_selectivity`). :class:`mirage_gsd.callbacks.study_report.StudyReport` writes them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np
import torch

from mirage_gsd import geometry as G
from mirage_gsd.metrics.functional import MIN_ROI_PIXELS, TOP_SHARE, aggregate_dcs_ccs, instance_dcs_ccs

BAND_PX = 2  # the ROI's border band: pixels within 2 px of the ROI's edge
BAND_ROWS = ("teacher", "student", "ground_truth")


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


class BorderBandTally:
    """Per-instance border-band ``t`` of each network (and of the ground truth, where the batch has the
    flat ground's depth), added a batch at a time from predictions already in the crop frame."""

    def __init__(self) -> None:
        self.t: dict[str, list[torch.Tensor]] = {who: [] for who in BAND_ROWS}
        self.band: dict[str, list[torch.Tensor]] = {who: [] for who in BAND_ROWS}
        self.mean10: dict[str, list[torch.Tensor]] = {who: [] for who in BAND_ROWS}
        self.count = 0

    @torch.no_grad()
    def add(self, batch: dict, maps: dict) -> None:
        """``maps``: who -> ``(full_in_crop, crop)`` (B, 1, h, w) at the crop's size, for a test batch
        of the data module's contract."""
        roi, size = batch["crop_roi"], tuple(batch["crop"].shape[-2:])
        maps = dict(maps)
        if "full_depth" in batch:  # the flat ground: both GT views bilinear from the full render
            disparity = G.to_disparity(batch["full_depth"], "depth")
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
        """who -> ``dcs``, ``dcs_without_band`` (the interior alone), ``band_share`` (of the summed
        ``t``) and ``ccs``, for each network the tally saw."""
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


@torch.no_grad()
def border_band_rows(batches: Iterable[dict], networks: dict[str, Callable[[torch.Tensor], torch.Tensor]]) -> dict:
    """:meth:`BorderBandTally.rows` of ``networks`` (who -> images to predictions) run on both views
    of every test batch, paired as the protocol pairs them (:func:`mirage_gsd.geometry.crop_pair`)."""
    tally = BorderBandTally()
    for batch in batches:
        size = tuple(batch["crop"].shape[-2:])
        box, image_size = batch["crop_box"].double(), batch["image_size"].double()
        tally.add(batch, {who: G.crop_pair(net(batch["full"]).double(), net(batch["crop"]).double(), box, image_size, size)
                          for who, net in networks.items()})
    return tally.rows()


__all__ = ["BAND_PX", "BorderBandTally", "border_band_rows", "border_band_share", "dcs_of_top_sums",
           "study_selectivity"]
