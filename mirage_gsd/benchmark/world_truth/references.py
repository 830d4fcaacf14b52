"""DCS / CCS of answers on the test loop's instances, with the ground-truth reference rows.

An *answer* gives, for a batch of the test loop's instances (the data module's batch contract),
a disparity map per view: ``{"full": (B, 1, H, W), "crop": (B, 1, h, w)}``. :func:`instance_statistics`
pairs the views as the protocol does (:func:`mirage_gsd.geometry.crop_pair`) and keeps each
instance's statistics; :func:`dcs_rows` aggregates them with 95% intervals over scenes and each
view's share: ``t_full`` / ``t_crop``, the mean top-10% second-order sum of each view, the two
coordinates of DCS's cluster term (which view carries the score). The reference rows are the
ground truth, the ground truth with each ROI replaced by its plane (the flat answer a perfect
de-hallucination would give) and one tilted plane over the whole view (the metric's own floor).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch

from mirage_gsd import geometry as G
from mirage_gsd.benchmark.world_truth.figures import (
    BOOTSTRAP_DRAWS,
    INTERIOR_PX,
    erode,
    percentile_interval,
    scene_draws,
)
from mirage_gsd.metrics.functional import aggregate_background, aggregate_dcs_ccs, instance_background, instance_dcs_ccs

Answers = Callable[[dict], dict[str, dict[str, torch.Tensor]]]


def plane_filled(disparity: torch.Tensor, roi: torch.Tensor, surfaces: torch.Tensor, px: int = INTERIOR_PX) -> torch.Tensor:
    """``disparity`` (B, 1, H, W) with each surface's ROI pixels replaced by its least-squares plane.

    ``surfaces`` (B, J, H, W): one mask per illusion surface (the data module's ``*_instances``).
    The plane ``a x + b y + c`` is fitted on the surface's ROI eroded by ``px`` (its border pixels
    mix the neighbours in), or on all of it when the interior has fewer than 8 pixels, and fills
    the ROI and a 1-px margin: the flat answer a perfect de-hallucination would give.
    """
    out = disparity.double().clone()
    height, width = disparity.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                            indexing="ij")
    design = torch.stack([xs.flatten(), ys.flatten(), torch.ones(height * width, dtype=torch.float64)], 1)
    roi = G.mask_to_bool(roi)
    for b in range(disparity.shape[0]):
        for j in range(surfaces.shape[1]):
            region = (surfaces[b, j : j + 1, None] > 0.5) & roi[b : b + 1]
            if int(region.sum()) < 3:
                continue
            inner = erode(region, px) & region
            fit = inner if int(inner.sum()) >= 8 else region
            rows = fit.flatten()
            coef = torch.linalg.lstsq(design[rows], out[b, 0].flatten()[rows, None]).solution
            plane = (design @ coef).view(height, width)
            # one pixel beyond the ROI too: L's 3x3 stencil at the border then reads the plane only
            out[b, 0] = torch.where(G.binary_dilate(region, 3)[0, 0], plane, out[b, 0])
    return out


def reference_answers(batch: dict) -> dict[str, dict[str, torch.Tensor | None]]:
    """The reference rows of one batch: the ground truth and its ROI planes (when the batch has
    depth), and one tilted plane over the whole view (its crop is the full view's, ``None``)."""
    out: dict[str, dict[str, torch.Tensor | None]] = {}
    if "full_depth" in batch:
        full_gt, crop_gt = G.to_disparity(batch["full_depth"], "depth"), G.to_disparity(batch["crop_depth"], "depth")
        out["ground_truth"] = {"full": full_gt, "crop": crop_gt}
        out["ground_truth_plane"] = {"full": plane_filled(full_gt, batch["full_roi"], batch["full_instances"]),
                                     "crop": plane_filled(crop_gt, batch["crop_roi"], batch["crop_instances"])}
    rows_of_full = torch.arange(batch["full"].shape[-2], dtype=torch.float64)
    tilted = (1.0 + 0.01 * rows_of_full).view(1, 1, -1, 1).expand(len(batch["id"]), 1, -1, batch["full"].shape[-1])
    out["tilted_plane"] = {"full": tilted, "crop": None}
    return out


@torch.no_grad()
def instance_statistics(batches: Iterable[dict], answers: Answers, background_of: str | None = "teacher",
                        references: bool = True) -> tuple[dict[str, dict[str, list]], list[str]]:
    """Per-instance DCS statistics (and BG R^2 against ``background_of``'s full view, where that
    answer is among them) of every answer over ``batches``, and each instance's scene.

    ``answers(batch)`` -> name -> ``{"full", "crop"}`` disparity; a crop of ``None`` is the full
    view's own crop (a map defined on the full frame). ``references`` adds :func:`reference_answers`."""
    rows: dict[str, dict[str, list]] = {}
    scenes: list[str] = []
    for batch in batches:
        if not batch["id"]:
            continue
        scenes += list(batch["scene"])
        given = {**(reference_answers(batch) if references else {}), **answers(batch)}
        size = tuple(batch["crop"].shape[-2:])
        box, image_size = batch["crop_box"].double(), batch["image_size"].double()
        paired = {}
        for name, views in given.items():
            full = views["full"].double()
            if views["crop"] is None:  # a map of the full frame: its crop is the full view's
                full_in_crop = G.resample_to_crop(full, box, image_size, size)
                paired[name] = (full_in_crop, full_in_crop)
            else:
                paired[name] = G.crop_pair(full, views["crop"].double(), box, image_size, size)
        for name, (full_in_crop, crop) in paired.items():
            top, mean, valid = instance_dcs_ccs(full_in_crop, crop, batch["crop_roi"])
            entry = rows.setdefault(name, {"top": [], "mean": [], "valid": [], "bg": []})
            entry["top"].append(top), entry["mean"].append(mean), entry["valid"].append(valid)
            if background_of in paired:
                entry["bg"].append(instance_background(crop, paired[background_of][0], batch["crop_roi"]))
    return rows, scenes


def _background(entry: dict) -> float:
    if not entry.get("bg"):
        return float("nan")
    values = {k: torch.cat([b[0][k] for b in entry["bg"]]) for k in entry["bg"][0][0]}
    valid = torch.cat([b[1] for b in entry["bg"]])
    return float(aggregate_background(values, valid)["bg_r2"])


def dcs_rows(rows: dict[str, dict[str, list]], scenes: list[str], draws: int = BOOTSTRAP_DRAWS, seed: int = 0) -> dict:
    """DCS / CCS per answer with 95% intervals over scenes (instances resampled by scene), the views'
    shares ``t_full`` / ``t_crop`` (module docstring) and BG R^2 where it was measured."""
    picks = scene_draws(scenes, draws, seed)
    out = {}
    for name, entry in rows.items():
        top, mean, valid = (torch.cat(entry[k]) for k in ("top", "mean", "valid"))
        scores = {k: float(v) for k, v in aggregate_dcs_ccs(top, mean, valid).items()}
        kept = top[valid]
        scores["t_full"], scores["t_crop"] = (float(v) for v in kept.mean(0)) if len(kept) else (float("nan"),) * 2
        samples = []
        for pick in picks:
            index = torch.from_numpy(pick)
            result = aggregate_dcs_ccs(top[index], mean[index], valid[index])
            samples.append({k: float(result[k]) for k in ("dcs", "ccs")})
        scores["ci95"] = {k: percentile_interval(s[k] for s in samples) for k in ("dcs", "ccs")}
        scores["scenes"] = len(set(scenes))
        scores["bg_r2"] = _background(entry)
        out[name] = scores
    return out


def write_truth_predictions(records, folder: Path, size: tuple[int, int], plane: bool = False,
                            on_saved=None) -> int:
    """Ground-truth disparity of ``records`` in the score layout (``full/<scene>.npy``,
    ``crop/<id>.npy``, float32 at ``size``), the views made as the data module makes them; with
    ``plane`` each ROI holds its plane (:func:`plane_filled`). Files already there are kept
    (the probe's cache). Returns how many files were written; ``on_saved(count)`` hears each."""
    from mirage_gsd.io import load_image, read_npy
    from mirage_gsd.scenes.annotations import load_scene
    from mirage_gsd.scenes.views import DepthPattern, ViewRenderer

    folder = Path(folder)
    (folder / "full").mkdir(parents=True, exist_ok=True)
    (folder / "crop").mkdir(parents=True, exist_ok=True)
    views, depth_for, written = ViewRenderer(size, size), DepthPattern(), 0
    for record in records:
        targets = {"full": folder / "full" / f"{record['scene']}.npy", "crop": folder / "crop" / f"{record['id']}.npy"}
        if all(path.exists() for path in targets.values()):
            continue
        image_path = Path(record["image_path"])
        depth_path = depth_for(image_path)
        if depth_path is None:
            raise FileNotFoundError(f"{image_path}: no ground-truth depth beside it (is the manifest a Mirage World's?)")
        scene = load_scene(record["annotation_path"])
        item = views.render(load_image(image_path), record["crop_box"], scene, item_id=record["id"],
                            scene_key=record["scene"], depth=read_npy(depth_path))
        missing = [(view, path) for view, path in targets.items() if not path.exists()]
        for view, path in missing:
            truth = G.to_disparity(item[f"{view}_depth"][None].double(), "depth")
            if plane:
                truth = plane_filled(truth, item[f"{view}_roi"][None], item[f"{view}_instances"][None])
            np.save(path, truth[0, 0].float().numpy())
        written += len(missing)
        if on_saved is not None:
            on_saved(len(missing))
    return written
