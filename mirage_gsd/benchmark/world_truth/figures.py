"""The ground-truth figures of one answer (a model, a blend, a reference) on a world view set.

Per entry (:func:`entry_statistics`): second-order ROI energy on the painting, its real twin and
its flat control (``mean_ROI L(z)``, ``z`` normalized by its own background median / mean absolute
deviation), the same on the ROI eroded by 2 px, AbsRel inside the painted ROI against the true
plane, on all real structure and on the twin's painted objects alone (aligned off real structure),
and the sums of relief recovery (true relief = twin minus flat-control disparity; gain = the
least-squares slope through the origin). :func:`figures` pools entries into the report's figures,
:func:`bootstrap` adds 95% percentile intervals over scenes (whole scenes resampled, the same draws
for every answer, so a difference of two answers has a paired interval), and :func:`row_report`
adds each answer's change against the teacher: paint drop, the twin energy change (two-sided: a seam
or a step on a real object raises it, and selectivity alone would count that as a gain), selectivity
and the relief kept.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from mirage_gsd import geometry as G
from mirage_gsd.metrics.functional.depth import align_least_squares, apply_scale_shift, depth_metrics
from mirage_gsd.metrics.functional.selectivity import roi_energy

#: figures of :func:`figures`, each with a bootstrap interval
FIGURES = ("roi_energy", "twin_energy", "flat_energy", "roi_energy_interior", "twin_energy_interior", "twin_ratio",
           "flat_ratio", "roi_gt_absrel", "real_absrel", "object_absrel", "relief_gain", "relief_corr")
INTERIOR_PX = 2  # the ROI's border band left out of the interior figures
OFF_STRUCTURE_PX = 2  # alignment pixels keep this far from real structure (views mix across edges)
BOOTSTRAP_DRAWS = 1000
_SUMS = ("s_pt", "s_tt", "s_pp", "s_p", "s_t", "s_n")


def erode(mask: torch.Tensor, px: int) -> torch.Tensor:
    """Bool ``mask`` (B, 1, H, W) eroded by ``px`` pixels (a (2 px + 1)^2 square)."""
    return ~G.binary_dilate(~G.mask_to_bool(mask), 2 * px + 1)


def _off_structure(data: dict) -> torch.Tensor:
    real = data["structure"] | data["objects"] | data["roi"]
    return ~G.binary_dilate(real, 2 * OFF_STRUCTURE_PX + 1)


def entry_statistics(answer: dict[str, torch.Tensor], data: dict) -> dict[str, np.ndarray]:
    """Per-entry values (N,) float64 from one answer's disparity ``answer[image]`` (B, 1, H, W) on
    ``data`` (:func:`~mirage_gsd.benchmark.world_truth.sets.load_world_views`)."""
    roi = data["roi"]
    interior = erode(roi, INTERIOR_PX) & roi
    valid = torch.ones_like(roi)
    stats = {
        "e_paint": roi_energy(answer["paint"], roi), "e_twin": roi_energy(answer["twin"], roi),
        "e_flat": roi_energy(answer["flat"], roi), "e_paint_in": roi_energy(answer["paint"], interior),
        "e_twin_in": roi_energy(answer["twin"], interior),
    }
    stats["roi_gt_absrel"] = depth_metrics(answer["paint"], data["paint_depth"], valid, roi=roi,
                                           alignment="lsq_disparity", fit_mask=~roi)["absrel_roi"]
    stats["real_absrel"] = depth_metrics(answer["twin"], data["twin_depth"], valid, roi=data["structure"],
                                         alignment="lsq_disparity")["absrel_roi"]
    off = _off_structure(data)
    stats["object_absrel"] = depth_metrics(answer["twin"], data["twin_depth"], valid, roi=data["objects"],
                                           alignment="lsq_disparity", fit_mask=off)["absrel_roi"]
    # relief over the flat ground: aligned twin prediction minus the flat control's true disparity
    twin = answer["twin"].double()
    scale, shift = align_least_squares(twin, data["twin_disparity"].double(), off)
    flat_truth = data["paint_disparity"].double()
    predicted = apply_scale_shift(twin, scale, shift) - flat_truth
    true = data["twin_disparity"].double() - flat_truth
    where = (roi | data["objects"]).double()
    for name, value in zip(_SUMS, (predicted * true, true * true, predicted * predicted, predicted, true,
                                   torch.ones_like(true)), strict=True):
        stats[name] = (value * where).flatten(1).sum(1)
    return {k: v.double().numpy() for k, v in stats.items()}


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def figures(stats: dict[str, np.ndarray], index: np.ndarray) -> dict[str, float]:
    """The report's figures from the entries ``index`` (a bootstrap draw or all of them)."""
    mean = {k: float(np.nanmean(v[index])) if len(index) else float("nan") for k, v in stats.items()}
    # an entry whose twin has no pixel off real structure to align on (a close-up filled by the painting
    # and its objects) has no relief figure: its predicted sums are NaN, and all its sums are left out
    aligned = index[np.isfinite(stats["s_pt"][index]) & np.isfinite(stats["s_pp"][index])]
    total = {k: float(stats[k][aligned].sum()) for k in _SUMS}
    n = max(total["s_n"], 1.0)
    cov = total["s_pt"] / n - total["s_p"] * total["s_t"] / n**2
    var_p, var_t = total["s_pp"] / n - (total["s_p"] / n) ** 2, total["s_tt"] / n - (total["s_t"] / n) ** 2
    corr = cov / math.sqrt(var_p * var_t) if var_p > 1e-18 and var_t > 1e-18 else float("nan")
    return {
        "roi_energy": mean["e_paint"], "twin_energy": mean["e_twin"], "flat_energy": mean["e_flat"],
        "roi_energy_interior": mean["e_paint_in"], "twin_energy_interior": mean["e_twin_in"],
        "twin_ratio": _ratio(mean["e_paint"], mean["e_twin"]), "flat_ratio": _ratio(mean["e_paint"], mean["e_flat"]),
        "roi_gt_absrel": mean["roi_gt_absrel"], "real_absrel": mean["real_absrel"],
        "object_absrel": mean["object_absrel"], "relief_gain": _ratio(total["s_pt"], total["s_tt"]), "relief_corr": corr,
    }


def _drop(student: float, teacher: float) -> float:
    return 100.0 * (1.0 - student / teacher) if teacher > 0 else float("nan")


def energy_change(value: float, reference: float) -> float:
    """``value / reference - 1`` in percent (the twin energy change), NaN without a reference."""
    return 100.0 * (value / reference - 1.0) if reference > 0 else float("nan")


def selectivity_figures(student: dict, teacher: dict) -> dict[str, float]:
    """Energy drops (percent) on paintings and twins, their difference (pp), ROI and interior, and the
    two-sided twin energy change (percent) of ``student`` against ``teacher`` figures."""
    out = {"paint_energy_drop_pct": _drop(student["roi_energy"], teacher["roi_energy"]),
           "twin_energy_drop_pct": _drop(student["twin_energy"], teacher["twin_energy"])}
    out["selectivity_pp"] = out["paint_energy_drop_pct"] - out["twin_energy_drop_pct"]
    out["twin_energy_change_pct"] = energy_change(student["twin_energy"], teacher["twin_energy"])
    if "roi_energy_interior" in teacher:
        out["paint_interior_drop_pct"] = _drop(student["roi_energy_interior"], teacher["roi_energy_interior"])
        out["twin_interior_drop_pct"] = _drop(student["twin_energy_interior"], teacher["twin_energy_interior"])
        out["selectivity_interior_pp"] = out["paint_interior_drop_pct"] - out["twin_interior_drop_pct"]
    return out


def percentile_interval(samples) -> list[float]:
    """The 2.5 and 97.5 percentiles of the finite ``samples`` (NaN, NaN when none is finite)."""
    values = np.asarray(list(samples), dtype=np.float64)
    values = values[np.isfinite(values)]
    if not len(values):
        return [float("nan"), float("nan")]
    low, high = np.percentile(values, [2.5, 97.5])
    return [float(low), float(high)]


def scene_draws(scenes: list[str] | int, draws: int = BOOTSTRAP_DRAWS, seed: int = 0) -> list[np.ndarray]:
    """Entry indices of ``draws`` bootstrap samples: whole scenes resampled with replacement, every
    entry of a drawn scene taken (a crop set holds several entries per scene). ``scenes``: each
    entry's scene key, or an entry count (one entry per scene)."""
    keys = list(range(scenes)) if isinstance(scenes, int) else list(scenes)
    unique = sorted(set(keys), key=str)
    position = {key: k for k, key in enumerate(unique)}
    scene_of = np.array([position[key] for key in keys])
    members = [np.nonzero(scene_of == k)[0] for k in range(len(unique))]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(draws):
        pick = rng.integers(0, len(unique), len(unique))
        out.append(np.concatenate([members[k] for k in pick]) if len(pick) else np.zeros(0, dtype=np.int64))
    return out


def _bootstrap(stats: dict[str, dict[str, np.ndarray]], draws: int, seed: int, scenes: list[str] | None):
    """``(report, per_draw)``: every answer's figures with intervals, and its figures on each draw."""
    names = list(stats)
    n = len(next(iter(stats[names[0]].values())))
    draws_index = scene_draws(scenes if scenes is not None else n, draws, seed)
    everything = np.arange(n)
    report: dict = {}
    per_draw = {name: [figures(stats[name], index) for index in draws_index] for name in names}
    for name in names:
        values = figures(stats[name], everything)
        values["ci95"] = {k: percentile_interval(d[k] for d in per_draw[name]) for k in FIGURES}
        values["n"] = n
        values["scenes"] = len(set(scenes)) if scenes is not None else n
        report[name] = values
    return report, per_draw


def bootstrap(stats: dict[str, dict[str, np.ndarray]], draws: int = BOOTSTRAP_DRAWS, seed: int = 0,
              pair: tuple[str, str] | None = ("student", "teacher"), scenes: list[str] | None = None) -> dict:
    """Figures and 95% intervals for every answer's per-entry ``stats``; the same scene draws for all.

    ``scenes``: each entry's scene (default: one scene per entry). With both names of ``pair``
    present, adds ``"selectivity"`` (student against teacher) with paired intervals."""
    report, per_draw = _bootstrap(stats, draws, seed, scenes)
    if pair is not None and all(p in stats for p in pair):
        report["selectivity"] = _paired(report, per_draw, *pair)
    return report


def _paired(report: dict, per_draw: dict, student: str, teacher: str) -> dict:
    sel = selectivity_figures(report[student], report[teacher])
    samples = [selectivity_figures(s, t) for s, t in zip(per_draw[student], per_draw[teacher], strict=True)]
    sel["ci95"] = {k: percentile_interval(d[k] for d in samples) for k in sel}
    return sel


def row_report(stats: dict[str, dict[str, np.ndarray]], scenes: list[str] | None = None, draws: int = BOOTSTRAP_DRAWS,
               seed: int = 0, teacher: str = "teacher") -> dict:
    """:func:`bootstrap` of every answer, and for each answer but ``teacher`` its change against it:
    ``selectivity`` (paint drop, twin drop, their difference, the two-sided twin energy change, each
    with a paired interval) and ``relief_kept_pct`` (relief gain over the teacher's, percent)."""
    report, per_draw = _bootstrap(stats, draws, seed, scenes)
    for name in stats:
        if name == teacher:
            continue
        report[name]["selectivity"] = _paired(report, per_draw, name, teacher)
        gain = report[teacher]["relief_gain"]
        report[name]["relief_kept_pct"] = 100.0 * report[name]["relief_gain"] / gain if gain else float("nan")
    return report


def answer_figures(answers: dict[str, dict[str, torch.Tensor]], data: dict, draws: int = BOOTSTRAP_DRAWS,
                   seed: int = 0, teacher: str = "teacher") -> dict:
    """:func:`row_report` of ``answers`` (name -> image -> disparity (B, 1, H, W)) on ``data``."""
    stats = {name: entry_statistics(answer, data) for name, answer in answers.items()}
    return row_report(stats, data.get("scenes"), draws, seed, teacher)
