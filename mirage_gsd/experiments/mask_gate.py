"""``mask-gate``: a mask's gate chosen for the student it gates, on Mirage World's validation scenes.

``MaskModule`` chooses the threshold, dilation and blur by the mask's own soft IoU, which sees
neither the student nor what a gate does to depth: the seam a hard edge leaves, the share of a
painting the student actually flattens, the relief a false positive takes from a real twin. This
module chooses it by what it buys: for every candidate gate, the gated student
``(1 - m') * teacher + m' * student`` on the validation scenes (the manifest's ``val`` split, which
neither the student's nor the mask's checkpoint choice may use as training data and the test
split never sees) is scored by

- the **paint drop**: 1 - the paintings' ROI energy over the teacher's, in percent;
- the **twin energy change**: the real twins' ROI energy over the teacher's, minus 1, in percent,
  two-sided: a fall is relief flattened, a rise is damage (a seam, a step);
- **DCS** on the validation instances (full view against crop view).

The chosen gate maximises ``paint drop - |twin energy change|`` among the candidates whose DCS is
at most ``max_dcs`` (default: the teacher's own on the same instances: a gate must not make the
views less consistent than no taming at all); when none qualifies, the one with the lowest DCS.
The candidates are the mask's soft gates and hard ones (``GateSettings.hard``: the student wholly
where ``m`` passes the threshold, as on the true paint).
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import torch

from mirage_gsd import geometry as G
from mirage_gsd.callbacks.world_report import load_world_test_set
from mirage_gsd.experiments.mask_study import _disparity, load_study_inputs
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet
from mirage_gsd.metrics.functional import aggregate_dcs_ccs, instance_dcs_ccs
from mirage_gsd.metrics.functional.selectivity import roi_energy

THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
DILATIONS = (1, 3, 5, 7, 9)
SIGMAS = (1.0, 2.0)
WORLD_VIEWS = ("paint", "twin")


def gate_grid(thresholds: Sequence[float] = THRESHOLDS, dilations: Sequence[int] = DILATIONS,
              sigmas: Sequence[float] = SIGMAS, hard: Sequence[bool] = (False, True)) -> list[GateSettings]:
    """Every combination, soft gates first."""
    return [GateSettings(float(t), int(d), float(s), bool(h)) for h, t, d, s in itertools.product(hard, thresholds, dilations, sigmas)]


def validation_scene_keys(world: Path) -> list[str]:
    """The scenes of the world manifest's ``val`` split, sorted."""
    from mirage_gsd.scenes.instances import read_manifest

    manifest = Path(world) / "instances.jsonl"
    keys = {str(record["scene"]) for record in read_manifest(manifest) if record["split"] == "val"}
    if not keys:
        raise ValueError(f"{manifest}: no 'val' instances: the gate is chosen on validation scenes, never on test")
    return sorted(keys)


class GateLandscape:
    """The teacher's and the student's disparity and the mask's ``m`` on the validation views, computed
    once; :meth:`score` blends them for any gate.

    ``world_data``: :func:`~mirage_gsd.callbacks.world_report.load_world_test_set` of the validation
    scenes; ``batches``: the validation instances (the test loop's batch contract).
    """

    def __init__(self, student, teacher, mask: MaskUNet, output: str, world_data: dict, batches: Iterable[dict]):
        self.roi = world_data["roi"]
        self.world = {view: self._views(student, teacher, mask, output, world_data[view]) for view in WORLD_VIEWS}
        self.instances = []
        for batch in batches:
            if not batch["id"]:
                continue
            per_view = {view: self._views(student, teacher, mask, output, batch[view]) for view in ("full", "crop")}
            self.instances.append((batch["crop_box"].double(), batch["image_size"].double(), batch["crop_roi"],
                                   tuple(batch["crop"].shape[-2:]), per_view))
        if not self.instances:
            raise ValueError("no validation instance to score DCS on")
        self.teacher_energy = {view: self._energy(views[0]) for view, views in self.world.items()}

    @staticmethod
    @torch.no_grad()
    def _views(student, teacher, mask: MaskUNet, output: str, images: torch.Tensor):
        t, s = _disparity(teacher, images, output), _disparity(student, images, output)
        return t, s, mask.probability(images, tuple(t.shape[-2:])).double()

    def _energy(self, disparity: torch.Tensor) -> float:
        return float(np.nanmean(roi_energy(disparity.float(), self.roi).double().numpy()))

    def dcs(self, answer) -> float:
        """DCS of ``answer(t, s, m) -> disparity`` over the validation instances."""
        tops, means, valids = [], [], []
        for box, image_size, roi, size, per_view in self.instances:
            full = G.resample_to_crop(answer(*per_view["full"]), box, image_size, size)
            crop = answer(*per_view["crop"])
            top, mean, valid = instance_dcs_ccs(full, crop, roi)
            tops.append(top), means.append(mean), valids.append(valid)
        return float(aggregate_dcs_ccs(torch.cat(tops), torch.cat(means), torch.cat(valids))["dcs"])

    @torch.no_grad()
    def score(self, gate: GateSettings) -> dict:
        """Paint drop, two-sided twin energy change and DCS of the student gated by ``gate``."""
        def answer(t, s, m):
            return G.gated_blend(t, s, G.soften_mask(m, gate.dilation, gate.sigma, floor=gate.threshold, hard=gate.hard))

        energy = {view: self._energy(answer(*views)) for view, views in self.world.items()}
        paint = 100.0 * (1.0 - energy["paint"] / self.teacher_energy["paint"])
        twin = 100.0 * (energy["twin"] / self.teacher_energy["twin"] - 1.0)
        return {"gate": gate.__dict__, "paint_drop_pct": paint, "twin_energy_change_pct": twin,
                "two_sided_pp": paint - abs(twin), "dcs": self.dcs(answer)}


def choose_gate(rows: list[dict], max_dcs: float | None) -> dict:
    """The row with the highest ``two_sided_pp`` whose DCS is at most ``max_dcs`` (None: any); when
    none qualifies, the row with the lowest DCS."""
    allowed = [row for row in rows if max_dcs is None or row["dcs"] <= max_dcs]
    if not allowed:
        return min(rows, key=lambda row: row["dcs"])
    return max(allowed, key=lambda row: row["two_sided_pp"])


def gate_landscape(module, mask: MaskUNet, world: Path, size: tuple[int, int], batches, candidates: list[GateSettings],
                   max_dcs: float | str | None = "teacher", progress=None) -> dict:
    """Every candidate's row on the validation scenes, the references and the choice (module docstring)."""
    module.eval()
    mask.eval()
    keys = validation_scene_keys(world)
    data = load_world_test_set(Path(world), keys, size)
    landscape = GateLandscape(module.student, module.teacher, mask, module.student.output, data, batches)
    references = {"teacher_dcs": landscape.dcs(lambda t, s, m: t), "student_dcs": landscape.dcs(lambda t, s, m: s)}
    limit = references["teacher_dcs"] if max_dcs == "teacher" else max_dcs
    rows = []
    for index, gate in enumerate(candidates):
        rows.append(landscape.score(gate))
        if progress is not None:
            progress(index + 1, len(candidates))
    own = landscape.score(mask.gate)
    chosen = choose_gate(rows, limit)
    return {"scenes": len(keys), "instances": sum(len(entry[2]) for entry in landscape.instances),
            "max_dcs": limit, "references": references, "mask_gate": own, "chosen": chosen, "rows": rows}


def landscape_table(report: dict, top: int = 15) -> list[str]:
    """Markdown: the chosen gate, the mask's own, and the ``top`` candidates by the criterion."""
    head = "| gate | paint drop | twin energy change | paint drop - abs(twin change) | DCS |"
    lines = [head, "|---|---|---|---|---|"]

    def line(label: str, row: dict) -> str:
        gate = GateSettings(**row["gate"])
        text = f"t {gate.threshold:g}, dilation {gate.dilation}, sigma {gate.sigma:g}{', hard' if gate.hard else ''}"
        return (f"| {label}{text} | {row['paint_drop_pct']:+.1f}% | {row['twin_energy_change_pct']:+.1f}% "
                f"| {row['two_sided_pp']:+.1f} | {row['dcs']:.2f} |")

    lines.append(line("**chosen**: ", report["chosen"]))
    lines.append(line("the mask's own: ", report["mask_gate"]))
    for row in sorted(report["rows"], key=lambda r: -r["two_sided_pp"])[:top]:
        lines.append(line("", row))
    refs = report["references"]
    lines.append(f"\nTeacher DCS {refs['teacher_dcs']:.2f}, plain student {refs['student_dcs']:.2f}; DCS limit "
                 f"{'none' if report['max_dcs'] is None else format(report['max_dcs'], '.2f')}; "
                 f"{report['scenes']} validation scenes, {report['instances']} instances.")
    return lines


def run_mask_gate(ckpt: Path, mask: Path, world: Path, size: tuple[int, int], out: Path,
                  candidates: list[GateSettings] | None = None, max_dcs: float | str | None = "teacher",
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
    (out / "mask_gate.md").write_text("\n".join(landscape_table(report)) + "\n")
    return report


__all__ = ["GateLandscape", "choose_gate", "gate_grid", "gate_landscape", "landscape_table", "run_mask_gate",
           "validation_scene_keys"]
