"""Rows of the mirage-mask study on Mirage World's held-out scenes: what a mask buys, and what it costs.

For one GSD checkpoint and one mask, every row is a disparity answer on the world test set's
paintings, twins and flat controls (:func:`~mirage_gsd.callbacks.world_report.load_world_test_set`)
and on the test loop's instances (DCS / CCS / BG R^2):

- ``teacher``, ``student``: the frozen base and the plain student;
- ``gated``: ``(1 - m') teacher + m' student`` with the predicted mask's gate;
- ``gated_oracle``: the same with the true paint as the gate (the ROI on paintings, dilated and
  blurred as the predicted gate is; nothing on twins and flat controls): the ceiling of gating;
- ``plane_fill``: the teacher with the gated region replaced by the plane of the ring around it
  (:func:`mirage_gsd.geometry.ring_plane_fill`; detect-and-repair, no student), and
  ``plane_fill_oracle`` on the true paint.

Every row carries the world report's figures (paint / twin energy, relief, AbsRel) with 95%
intervals over scenes, its selectivity against the teacher, and the **twin energy change**
(student / teacher ROI energy on the twins, minus 1): two-sided, since a seam or a plane step on a
real object raises it, and "selectivity" alone would count that rise as a gain. The mask's own
quality on the same scenes (:class:`mirage_gsd.metrics.mask_quality.MaskQuality`) is reported beside.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from mirage_gsd import geometry as G
from mirage_gsd.callbacks.world_report import (
    BOOTSTRAP_DRAWS,
    _interval,
    _to_disparity,
    bootstrap,
    dcs_rows,
    held_out_scene_keys,
    load_world_test_set,
    scene_statistics,
)
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet
from mirage_gsd.metrics.functional import instance_dcs_ccs
from mirage_gsd.metrics.mask_quality import MaskQuality
from mirage_gsd.metrics.mirage import BackgroundPreservation

ROWS = ("teacher", "student", "gated", "gated_oracle", "plane_fill", "plane_fill_oracle")
VIEWS = ("paint", "twin", "flat")


def blend_rows(teacher: torch.Tensor, student: torch.Tensor, gate: torch.Tensor, oracle: torch.Tensor) -> dict:
    """The six rows' disparity (B, 1, H, W) from the teacher's and the student's, the predicted gate
    and the oracle gate (all (B, 1, H, W))."""
    return {
        "teacher": teacher, "student": student,
        "gated": G.gated_blend(teacher, student, gate), "gated_oracle": G.gated_blend(teacher, student, oracle),
        "plane_fill": G.ring_plane_fill(teacher, gate), "plane_fill_oracle": G.ring_plane_fill(teacher, oracle),
    }


@torch.no_grad()
def _disparity(net, images: torch.Tensor, output: str, batch_size: int = 16) -> torch.Tensor:
    out = [net(images[i:i + batch_size]).float() for i in range(0, len(images), batch_size)]
    return _to_disparity(torch.cat(out), output).double()


@torch.no_grad()
def world_rows(student, teacher, mask: MaskUNet, output: str, data: dict, draws: int = BOOTSTRAP_DRAWS) -> dict:
    """The world report's figures for every row (module docstring) and the mask's quality on ``data``."""
    gate_settings = mask.gate
    quality = MaskQuality(groups=("twin", "flat"))
    views: dict[str, dict[str, torch.Tensor]] = {row: {} for row in ROWS}
    for view in VIEWS:
        images = data[view]
        t, s = _disparity(teacher, images, output), _disparity(student, images, output)
        probability, gate = mask.gate_map(images, size=tuple(t.shape[-2:]))
        oracle = _oracle_gate(data["roi"], gate_settings) if view == "paint" else torch.zeros_like(t)
        for row, value in blend_rows(t, s, gate.double(), oracle).items():
            views[row][view] = value.float()
        region = data["roi"]
        if view == "paint":
            quality.update("paint", probability, region, gate_settings.threshold)
        else:
            quality.update(view, probability, region)
    stats = {row: scene_statistics(views[row], data) for row in ROWS}
    report = bootstrap(stats, draws, pair=None)
    for row in ROWS[1:]:
        paired = bootstrap({"student": stats[row], "teacher": stats["teacher"]}, draws)
        report[row]["selectivity"] = paired["selectivity"]
        report[row]["twin_energy_change_pct"] = _change(report[row]["twin_energy"], report["teacher"]["twin_energy"])
        report[row]["relief_kept_pct"] = 100.0 * report[row]["relief_gain"] / report["teacher"]["relief_gain"]
    report["twin_energy_change_ci95"] = {row: _twin_change_interval(stats[row], stats["teacher"], draws)
                                         for row in ROWS[1:]}
    report["mask_quality"] = {k: float(v) for k, v in quality.compute().items()}
    report["mask_gate"] = gate_settings.__dict__
    return report


def _oracle_gate(roi: torch.Tensor, gate: GateSettings) -> torch.Tensor:
    """The true paint as a gate, dilated and blurred like the predicted one (a hard edge is a seam)."""
    return G.soften_mask(G.mask_to_float(roi, torch.float64), gate.dilation, gate.sigma)


def _change(value: float, reference: float) -> float:
    return 100.0 * (value / reference - 1.0) if reference > 0 else float("nan")


def _twin_change_interval(row: dict, teacher: dict, draws: int, seed: int = 0) -> list[float]:
    n = len(row["e_twin"])
    rng = np.random.default_rng(seed)
    samples = []
    for _ in range(draws):
        index = rng.integers(0, n, n)
        samples.append(_change(float(np.nanmean(row["e_twin"][index])), float(np.nanmean(teacher["e_twin"][index]))))
    return _interval(samples)


@torch.no_grad()
def instance_rows(batches, student, teacher, mask: MaskUNet, output: str, draws: int = BOOTSTRAP_DRAWS) -> dict:
    """DCS / CCS (95% intervals over scenes) and BG R^2 of every row on the test loop's instances;
    the oracle gate is the instance's ROI in each view."""
    rows: dict[str, dict[str, list]] = {}
    background = {row: BackgroundPreservation() for row in ROWS}
    scenes: list[str] = []
    for batch in batches:
        if not batch["id"]:
            continue
        scenes += list(batch["scene"])
        per_view = {}
        for view in ("full", "crop"):
            images = batch[view]
            t, s = _disparity(teacher, images, output), _disparity(student, images, output)
            _, gate = mask.gate_map(images, size=tuple(t.shape[-2:]))
            roi = torch.nn.functional.interpolate(batch[f"{view}_roi"].double(), t.shape[-2:], mode="nearest")
            oracle = _oracle_gate(roi, mask.gate)
            per_view[view] = blend_rows(t, s, gate.double(), oracle)
        size = tuple(batch["crop"].shape[-2:])
        box, image_size = batch["crop_box"].double(), batch["image_size"].double()
        teacher_full = G.resample_to_crop(per_view["full"]["teacher"], box, image_size, size)
        for row in ROWS:
            full_in_crop = G.resample_to_crop(per_view["full"][row], box, image_size, size)
            crop = per_view["crop"][row]
            crop = crop if crop.shape[-2:] == size else torch.nn.functional.interpolate(crop, size, mode="bilinear")
            top, mean, valid = instance_dcs_ccs(full_in_crop, crop, batch["crop_roi"])
            entry = rows.setdefault(row, {"top": [], "mean": [], "valid": []})
            entry["top"].append(top), entry["mean"].append(mean), entry["valid"].append(valid)
            background[row].update(crop, teacher_full, batch["crop_roi"])
    out = dcs_rows(rows, scenes, draws)
    for row in ROWS:
        out[row]["bg_r2"] = float(background[row].compute()["bg_r2"])
    return out


def mask_study(world: Path, module, mask: MaskUNet, test_batches, size: tuple[int, int] | None = None,
               draws: int = BOOTSTRAP_DRAWS, limit: int | None = None) -> dict:
    """Both halves of the study for a loaded ``GSDModule`` (its student and LoRA-off teacher) and a mask."""
    module.eval()
    mask.eval()
    keys = held_out_scene_keys(Path(world))[:limit]
    data = load_world_test_set(Path(world), keys, size)
    output = module.student.output
    report = {"world": world_rows(module.student, module.teacher, mask, output, data, draws),
              "instances": instance_rows(test_batches, module.student, module.teacher, mask, output, draws),
              "scenes": len(keys), "view_size": list(data["paint"].shape[-2:])}
    return report


def load_study_inputs(ckpt: Path, mask: Path, world: Path, size: tuple[int, int], stage: str):
    """``(module, mask network, batches)`` for a study of a GSD checkpoint and a mask on the world's
    ``stage`` instances (``"test"`` or ``"validate"``), the views at ``size``; one-line errors name the option."""
    from mirage_gsd.gsd.data.datamodule import MirageDataModule
    from mirage_gsd.gsd.mask.network import load_mask
    from mirage_gsd.inference.checkpoint import load_module

    manifest = Path(world) / "instances.jsonl"
    if not manifest.is_file():
        raise ValueError(f"--world: {world} has no instances.jsonl (run `python -m mirage_gsd demo` once)")
    module = load_module(Path(ckpt))
    network = load_mask(mask, option="--mask")
    datamodule = MirageDataModule(manifest=str(manifest), full_size=size, crop_size=size, batch_size=16, depth=None)
    datamodule.setup(stage)
    batches = datamodule.test_dataloader() if stage == "test" else datamodule.val_dataloader()
    return module, network, batches


def run_mask_study(ckpt: Path, mask: Path, world: Path, size: tuple[int, int], out: Path, draws: int = BOOTSTRAP_DRAWS,
                   limit: int | None = None) -> dict:
    """``mask-study``: load the checkpoint's module and the mask, score every row, write ``out/mask_study.{json,md}``."""
    world = Path(world)
    module, network, batches = load_study_inputs(ckpt, mask, world, size, "test")
    if limit is not None:
        keep = set(held_out_scene_keys(world)[:limit])
        batches = [b for b in batches if any(s in keep for s in b["scene"])]
    report = mask_study(world, module, network, batches, size, draws, limit)
    report["command"] = {"ckpt_path": str(ckpt), "mask": str(mask), "world": str(world), "size": list(size)}
    write_study(report, out)
    return report


def study_table(report: dict) -> list[str]:
    """The study's Markdown table: one line per row."""
    world, instances = report["world"], report["instances"]
    teacher = world["teacher"]
    head = ("| row | DCS [95%] | BG R² | paint drop | twin energy change [95%] | selectivity pp [95%] | relief kept "
            "| object AbsRel |")
    lines = [head, "|" + "---|" * 8]
    for row in ROWS:
        dcs = instances[row]
        cells = [row, f"{dcs['dcs']:.2f} [{dcs['ci95']['dcs'][0]:.2f}, {dcs['ci95']['dcs'][1]:.2f}]", f"{dcs['bg_r2']:.4f}"]
        if row == "teacher":
            cells += ["-", "-", "-", "100%", f"{teacher['object_absrel']:.3f}"]
        else:
            values = world[row]
            sel = values["selectivity"]
            low, high = world["twin_energy_change_ci95"][row]
            cells += [f"{sel['paint_energy_drop_pct']:+.1f}%",
                      f"{values['twin_energy_change_pct']:+.1f}% [{low:+.1f}, {high:+.1f}]",
                      f"{sel['selectivity_pp']:+.1f} [{sel['ci95']['selectivity_pp'][0]:+.1f}, "
                      f"{sel['ci95']['selectivity_pp'][1]:+.1f}]",
                      f"{values['relief_kept_pct']:.0f}%", f"{values['object_absrel']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


CSV_COLUMNS = ("row", "dcs", "dcs_low", "dcs_high", "ccs", "bg_r2", "paint_drop_pct", "twin_energy_change_pct",
               "twin_change_low", "twin_change_high", "selectivity_pp", "selectivity_low", "selectivity_high",
               "relief_kept_pct", "object_absrel", "roi_gt_absrel", "mask_iou", "mask_recall", "mask_precision",
               "mask_twin_mean", "mask_twin_share", "mask_flat_mean", "mask_flat_share")


def study_csv_rows(report: dict) -> list[dict]:
    """One dict per row with :data:`CSV_COLUMNS` (the mask's figures repeated on every row: the same mask)."""
    world, instances, quality = report["world"], report["instances"], report["world"]["mask_quality"]
    rows = []
    for row in ROWS:
        dcs, values = instances[row], world[row]
        sel = values.get("selectivity", {})
        change = world["twin_energy_change_ci95"].get(row, [float("nan")] * 2)
        rows.append({
            "row": row, "dcs": dcs["dcs"], "dcs_low": dcs["ci95"]["dcs"][0], "dcs_high": dcs["ci95"]["dcs"][1],
            "ccs": dcs["ccs"], "bg_r2": dcs["bg_r2"], "paint_drop_pct": sel.get("paint_energy_drop_pct", 0.0),
            "twin_energy_change_pct": values.get("twin_energy_change_pct", 0.0), "twin_change_low": change[0],
            "twin_change_high": change[1], "selectivity_pp": sel.get("selectivity_pp", 0.0),
            "selectivity_low": sel.get("ci95", {}).get("selectivity_pp", [0.0, 0.0])[0],
            "selectivity_high": sel.get("ci95", {}).get("selectivity_pp", [0.0, 0.0])[1],
            "relief_kept_pct": values.get("relief_kept_pct", 100.0), "object_absrel": values["object_absrel"],
            "roi_gt_absrel": values["roi_gt_absrel"], "mask_iou": quality["iou"], "mask_recall": quality["recall"],
            "mask_precision": quality["precision"], "mask_twin_mean": quality["twin_mean"],
            "mask_twin_share": quality["twin_share"], "mask_flat_mean": quality["flat_mean"],
            "mask_flat_share": quality["flat_share"],
        })
    return rows


def write_study(report: dict, out: Path) -> None:
    """``mask_study.json`` (everything), ``mask_study.md`` (the table) and ``mask_study.csv`` under ``out``."""
    import csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mask_study.json").write_text(json.dumps(report, indent=1))
    (out / "mask_study.md").write_text("\n".join(study_table(report)) + "\n")
    with (out / "mask_study.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in study_csv_rows(report):
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


__all__ = ["ROWS", "blend_rows", "instance_rows", "load_study_inputs", "mask_study", "run_mask_study", "study_table", "world_rows",
           "write_study"]
