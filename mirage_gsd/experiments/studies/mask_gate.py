"""``mask-gate``: a mask's gate chosen for the student it gates, on Mirage World's validation scenes,
by what the gated student does on both views.

``MaskModule`` chooses the threshold, dilation and blur by the mask's own soft IoU, which sees
neither the student nor what a gate does to depth: the seam a hard edge leaves, the share of a
painting the student actually flattens, the relief a false positive takes from a real twin, a
close-up whose painting the gate half covers. This module chooses by what a gate buys: every
candidate of the one gate grid (:func:`~mirage_gsd.gsd.mask.network.gate_grid`: soft, hard and
region-relative gates) blends ``(1 - m') * teacher + m' * student`` on the validation scenes (the
manifest's ``val`` split: neither checkpoint choice trains on it and the test split never sees it)
and is scored, on the full views and on the crop views (the twins cut with their paintings' boxes), by

- the **paint drop**: 1 - the paintings' ROI energy over the teacher's, in percent;
- the **twin energy change**: the real twins' ROI energy over the teacher's, minus 1, in percent,
  two-sided: a fall is relief flattened, a rise is damage (a seam, a step);
- **DCS** on the validation instances (full view against crop view).

The rule, fixed before any test figure is looked at: among the candidates whose DCS is at most
``max_dcs`` (default: twice the validation instances' flat answer, the ground truth with each ROI's
plane, the DCS target), the one whose *worse view* has the highest ``paint drop - |twin change|``;
when none qualifies, the one with the lowest DCS.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from mirage_gsd import geometry as G
from mirage_gsd.benchmark.world_truth import VIEWS, instance_records, load_world_views, predict_disparity
from mirage_gsd.benchmark.world_truth.references import reference_answers
from mirage_gsd.experiments.studies.mask_study import load_study_inputs
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet, gate_grid
from mirage_gsd.metrics.functional import aggregate_dcs_ccs, instance_dcs_ccs
from mirage_gsd.metrics.functional.selectivity import roi_energy

WORLD_IMAGES = ("paint", "twin")
#: what ``--max-dcs`` accepts besides a number
DCS_LIMITS = ("flat2x", "teacher", "none")


def validation_scene_keys(world: Path) -> list[str]:
    """The scenes of the world manifest's ``val`` split, sorted."""
    keys = sorted({str(record["scene"]) for record in instance_records(world, "val")})
    if not keys:
        raise ValueError(f"{Path(world) / 'instances.jsonl'}: no 'val' instances: the gate is chosen on validation "
                         "scenes, never on test")
    return keys


class GateLandscape:
    """The teacher's and the student's disparity and the mask's ``m`` (on its own grid) on the
    validation views, computed once; :meth:`score` blends them for any gate.

    ``world_views``: view -> :func:`~mirage_gsd.benchmark.world_truth.load_world_views` of the
    validation scenes; ``batches``: the validation instances (the test loop's batch contract).
    """

    def __init__(self, student, teacher, mask: MaskUNet, output: str, world_views: dict[str, dict],
                 batches: Iterable[dict], progress=None):
        self.roi = {view: data["roi"] for view, data in world_views.items()}
        self.world = {}
        for view, data in world_views.items():
            self.world[view] = {image: self._views(student, teacher, mask, output, data[image]) for image in WORLD_IMAGES}
            if progress is not None:
                progress(f"validation {view} views", 1, 1)
        self.instances = []
        total = len(batches) if hasattr(batches, "__len__") else None
        for batch in batches:
            if not batch["id"]:
                continue
            per_view = {view: self._views(student, teacher, mask, output, batch[view]) for view in VIEWS}
            flat = reference_answers(batch).get("ground_truth_plane")
            self.instances.append((batch["crop_box"].double(), batch["image_size"].double(), batch["crop_roi"],
                                   tuple(batch["crop"].shape[-2:]), per_view, flat))
            if progress is not None:
                progress("validation instances", len(self.instances), total)
        if not self.instances:
            raise ValueError("no validation instance to score DCS on")
        self.teacher_energy = {view: {image: self._energy(views[0], self.roi[view]) for image, views in images.items()}
                               for view, images in self.world.items()}

    @staticmethod
    @torch.no_grad()
    def _views(student, teacher, mask: MaskUNet, output: str, images: torch.Tensor):
        t, s = predict_disparity(teacher, images, output), predict_disparity(student, images, output)
        return t, s, mask.grid_probability(images).double()

    @staticmethod
    def _energy(disparity: torch.Tensor, roi: torch.Tensor) -> float:
        return float(np.nanmean(roi_energy(disparity.float(), roi).double().numpy()))

    def dcs(self, answer) -> float:
        """DCS of ``answer(t, s, m) -> disparity`` over the validation instances."""
        tops, means, valids = [], [], []
        for box, image_size, roi, size, per_view, _ in self.instances:
            full, crop = G.crop_pair(answer(*per_view["full"]), answer(*per_view["crop"]), box, image_size, size)
            top, mean, valid = instance_dcs_ccs(full, crop, roi)
            tops.append(top), means.append(mean), valids.append(valid)
        return float(aggregate_dcs_ccs(torch.cat(tops), torch.cat(means), torch.cat(valids))["dcs"])

    def flat_dcs(self) -> float:
        """DCS of the flat answer (the ground truth with each ROI's plane) on the validation instances."""
        tops, means, valids = [], [], []
        for box, image_size, roi, size, _, flat in self.instances:
            if flat is None:
                raise ValueError("--max-dcs flat2x needs the world's ground-truth depth beside its scenes")
            full, crop = G.crop_pair(flat["full"], flat["crop"], box, image_size, size)
            top, mean, valid = instance_dcs_ccs(full, crop, roi)
            tops.append(top), means.append(mean), valids.append(valid)
        return float(aggregate_dcs_ccs(torch.cat(tops), torch.cat(means), torch.cat(valids))["dcs"])

    @torch.no_grad()
    def score(self, gate: GateSettings) -> dict:
        """Paint drop and two-sided twin energy change per view, and DCS, of the student gated by ``gate``."""
        def answer(t, s, m):
            return G.gated_blend(t, s, gate.soften(m))

        row = {"gate": gate.__dict__}
        for view, images in self.world.items():
            energy = {image: self._energy(answer(*values), self.roi[view]) for image, values in images.items()}
            paint = 100.0 * (1.0 - energy["paint"] / self.teacher_energy[view]["paint"])
            twin = 100.0 * (energy["twin"] / self.teacher_energy[view]["twin"] - 1.0)
            row[view] = {"paint_drop_pct": paint, "twin_energy_change_pct": twin, "two_sided_pp": paint - abs(twin)}
        row["two_sided_pp"] = min(row[view]["two_sided_pp"] for view in self.world)
        row["dcs"] = self.dcs(answer)
        return row


def choose_gate(rows: list[dict], max_dcs: float | None) -> dict:
    """The row with the highest ``two_sided_pp`` (its worse view's) whose DCS is at most ``max_dcs``
    (None: any); when none qualifies, the row with the lowest DCS."""
    allowed = [row for row in rows if max_dcs is None or row["dcs"] <= max_dcs]
    if not allowed:
        return min(rows, key=lambda row: row["dcs"])
    return max(allowed, key=lambda row: row["two_sided_pp"])


def gate_landscape(module, mask: MaskUNet, world: Path, size: tuple[int, int], batches, candidates: list[GateSettings],
                   max_dcs: float | str | None = "flat2x", progress=None) -> dict:
    """Every candidate's row on the validation scenes, the references and the choice (module docstring)."""
    module.eval()
    mask.eval()
    keys = validation_scene_keys(world)
    records = instance_records(world, "val")
    views = {"full": load_world_views(Path(world), size, "full", keys),
             "crop": load_world_views(Path(world), size, "crop", records=records)}
    landscape = GateLandscape(module.student, module.teacher, mask, module.student.output, views, batches, progress)
    references = {"teacher_dcs": landscape.dcs(lambda t, s, m: t), "student_dcs": landscape.dcs(lambda t, s, m: s)}
    if max_dcs == "flat2x":
        references["flat_dcs"] = landscape.flat_dcs()
        limit = 2.0 * references["flat_dcs"]
    else:
        limit = references["teacher_dcs"] if max_dcs == "teacher" else max_dcs
    rows = []
    for index, gate in enumerate(candidates):
        rows.append(landscape.score(gate))
        if progress is not None:
            progress("gates scored", index + 1, len(candidates))
    own = landscape.score(mask.gate)
    chosen = choose_gate(rows, limit)
    return {"scenes": len(keys), "instances": sum(len(entry[2]) for entry in landscape.instances),
            "crops": len(records), "max_dcs": limit, "max_dcs_rule": max_dcs, "references": references,
            "mask_gate": own, "chosen": chosen, "rows": rows}


def gate_text(gate: dict | GateSettings) -> str:
    """A gate in a few words: threshold / dilation / blur px, ``hard``, and ``+a/b`` for the shares of
    the region's size added to dilation and blur: ``"0.4/5/1"``, ``"0.5/1/1 hard +0.3/0.1"``."""
    gate = gate if isinstance(gate, GateSettings) else GateSettings(**gate)
    text = f"{gate.threshold:g}/{gate.dilation}/{gate.sigma:g}{' hard' if gate.hard else ''}"
    if gate.dilation_share or gate.sigma_share:
        text += f" +{gate.dilation_share:g}/{gate.sigma_share:g}"
    return text


def landscape_lines(report: dict, top: int = 8, markdown: bool = False) -> list[str]:
    """The chosen gate, the mask's own and the ``top`` candidates by the rule: a Markdown table, or 80
    columns for the console; a row over the DCS limit is marked ``*``."""
    limit = report["max_dcs"]

    def cells(row: dict) -> list[str]:
        over = "*" if limit is not None and row["dcs"] > limit else ""
        return [gate_text(row["gate"]), *(f"{row[v]['paint_drop_pct']:+.1f}%/{row[v]['twin_energy_change_pct']:+.1f}%"
                                          for v in VIEWS), f"{row['two_sided_pp']:+.1f}", f"{row['dcs']:.2f}{over}"]

    ranked = [("chosen", report["chosen"]), ("own", report["mask_gate"]),
              *(("", row) for row in sorted(report["rows"], key=lambda r: -r["two_sided_pp"])[:top])]
    if markdown:
        lines = ["| | gate (threshold/dilation/blur) | full: paint drop / twin change | crop: paint drop / twin change "
                 "| worse view, paint drop - abs(twin change) | DCS |", "|---|---|---|---|---|---|"]
        lines += ["| " + " | ".join([f"**{label}**" if label else "", *cells(row)]) + " |" for label, row in ranked]
    else:
        lines = [f"{'':<7}{'gate':<22}{'full drop/twin':>16}{'crop drop/twin':>16}{'worse':>7}{'DCS':>9}"]
        lines += [f"{label:<7}{c[0]:<22}{c[1]:>16}{c[2]:>16}{c[3]:>7}{c[4]:>9}"
                  for label, row in ranked for c in [cells(row)]]
    refs = report["references"]
    shown = "none" if limit is None else format(limit, ".2f")
    lines.append(f"DCS: teacher {refs['teacher_dcs']:.2f}, plain student {refs['student_dcs']:.2f}"
                 + (f", flat answer {refs['flat_dcs']:.2f}" if "flat_dcs" in refs else "") + f"; limit {shown} (*)")
    lines.append(f"{report['scenes']} validation scenes, {report['instances']} instances; worse: the lower view's")
    lines.append("paint drop - |twin change|, what the choice maximises")
    return lines


def plot_landscape(report: dict, out_png: Path) -> Path:
    """Every candidate's worse-view ``paint drop - |twin change|`` against its validation DCS, the DCS
    limit, the chosen gate and the mask's own."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.2))
    for hard, colour in ((False, "tab:blue"), (True, "tab:orange")):
        rows = [r for r in report["rows"] if r["gate"]["hard"] == hard]
        ax.scatter([r["dcs"] for r in rows], [r["two_sided_pp"] for r in rows], s=14, color=colour, alpha=0.7,
                   label="hard gates" if hard else "soft gates")
    for label, row, marker in (("chosen", report["chosen"], "*"), ("the mask's own", report["mask_gate"], "D")):
        ax.scatter([row["dcs"]], [row["two_sided_pp"]], marker=marker, s=120, color="black", label=label)
    if report["max_dcs"] is not None:
        ax.axvline(report["max_dcs"], color="tab:red", lw=0.8, ls="--", label="DCS limit")
    ax.set_xlabel("DCS on the validation instances")
    ax.set_ylabel("worse view: paint drop - |twin change| (pp)")
    ax.set_title(f"{len(report['rows'])} gates on {report['scenes']} validation scenes", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return Path(out_png)


def run_mask_gate(ckpt: Path, mask: Path, world: Path, size: tuple[int, int], out: Path,
                  candidates: list[GateSettings] | None = None, max_dcs: float | str | None = "flat2x",
                  progress=None) -> dict:
    """``mask-gate``: load the GSD checkpoint and the mask, score the candidates on the validation
    scenes, write ``out/mirage_mask/`` (the mask with the chosen gate) and ``out/mask_gate.{json,md}``."""
    from mirage_gsd.gsd.mask.network import save_mask

    world = Path(world)
    module, network, batches = load_study_inputs(ckpt, mask, world, size, "validate")
    report = gate_landscape(module, network, world, size, batches, candidates or gate_grid(), max_dcs, progress)
    network.set_gate(GateSettings(**report["chosen"]["gate"]))
    out = Path(out)
    save_mask(network, out / "mirage_mask")
    report["command"] = {"ckpt_path": str(ckpt), "mask": str(mask), "world": str(world), "size": list(size)}
    (out / "mask_gate.json").write_text(json.dumps(report, indent=1))
    (out / "mask_gate.md").write_text("\n".join(landscape_lines(report, top=15, markdown=True)) + "\n")
    plot_landscape(report, out / "mask_gate.png")
    return report


__all__ = ["DCS_LIMITS", "GateLandscape", "choose_gate", "gate_landscape", "gate_text", "landscape_lines",
           "plot_landscape", "run_mask_gate", "validation_scene_keys"]
