"""Ground-truth checks on Mirage World's held-out scenes: what no real benchmark can measure.

For every test scene the world has the painted image, its real twin (same camera, the object
real) and its flat control (the painting removed), all with ground-truth depth. For teacher and
student this reports:

- ``roi_energy``: second-order energy inside the painted ROI, ``mean_ROI L(z)`` with ``z`` the
  prediction normalized by its own background median / mean absolute deviation (so it compares
  across models and images without the ROI-internal rescaling of DCS);
- ``flat_energy`` / ``flat_ratio``: the same ROI on the flat control, and the painting-to-flat ratio
  (the paper's control study: how much structure the paint alone creates);
- ``twin_energy``: the same ROI on the real twin, where the structure is real;
- ``roi_gt_absrel``: AbsRel inside the painted ROI against the ground-truth plane, disparity
  aligned by least squares on the pixels outside the ROI (Marigold's protocol, fit off-ROI so a
  hallucination cannot bend the fit);
- ``real_absrel``: AbsRel on the twins inside the real-structure regions (whole-image AbsRel hides
  damage to objects behind the ground plane);
- selectivity = (1 - student/teacher ROI energy on paintings) - (the same on twins), in
  percentage points: flatten paint, keep objects.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch import Callback
from lightning.pytorch.utilities import rank_zero_only

from mirage_gsd import geometry as G
from mirage_gsd.annotations import load_scene
from mirage_gsd.data.split import split_scenes
from mirage_gsd.io import load_image
from mirage_gsd.metrics.depth import depth_metrics

WORLD_KEYS = ("roi_energy", "flat_energy", "twin_energy", "flat_ratio", "roi_gt_absrel", "real_absrel")


def held_out_scene_keys(world: Path, split_seed: int = 1337) -> list[str]:
    keys = sorted(p.stem for p in (Path(world) / "scenes").glob("*.json"))
    splits = split_scenes(keys, seed=split_seed)
    return [k for k in keys if splits[k] == "test"]


def _tensor_image(path: Path) -> torch.Tensor:
    return torch.from_numpy(load_image(path)).permute(2, 0, 1)


def load_world_test_set(world: Path, keys: list[str] | None = None) -> dict[str, torch.Tensor]:
    """Stacked painted / twin / flat images, GT depths, ROI and real-structure masks of test scenes."""
    world = Path(world)
    keys = keys if keys is not None else held_out_scene_keys(world)
    if not keys:
        raise FileNotFoundError(f"{world}: no held-out test scene (scenes/*.json)")
    out: dict[str, list] = {k: [] for k in ("paint", "twin", "flat", "paint_depth", "twin_depth", "roi", "structure")}
    for key in keys:
        scene = load_scene(world / "scenes" / f"{key}.json")
        out["paint"].append(_tensor_image(world / "scenes" / f"{key}.png"))
        out["twin"].append(_tensor_image(world / "twins" / f"{key}.png"))
        out["flat"].append(_tensor_image(world / "flat" / f"{key}.png"))
        out["paint_depth"].append(torch.from_numpy(np.load(world / "depth" / "scenes" / f"{key}.npy"))[None])
        out["twin_depth"].append(torch.from_numpy(np.load(world / "depth" / "twins" / f"{key}.npy"))[None])
        out["roi"].append(torch.from_numpy(scene.roi_mask()).bool()[None])
        structure = cv2.imread(str(world / "masks" / "twins" / f"{key}.png"), cv2.IMREAD_UNCHANGED)
        if structure is None:
            raise FileNotFoundError(f"{world / 'masks' / 'twins' / f'{key}.png'}: real-structure mask missing")
        out["structure"].append(torch.from_numpy(structure > 0)[None])
    stacked = {k: torch.stack(v) for k, v in out.items()}
    stacked["keys"] = keys
    return stacked


def roi_energy(prediction: torch.Tensor, roi: torch.Tensor) -> torch.Tensor:
    """Second-order energy inside ``roi`` of a background-normalized prediction: (B, 1, H, W) -> (B,)."""
    background = G.background_mask(roi, 4)
    flat = prediction.flatten(1)
    keep = background.flatten(1)
    # background median and mean absolute deviation, batched with masked entries pushed aside
    values = torch.where(keep, flat, torch.full_like(flat, float("nan")))
    median = values.nanmedian(dim=1).values
    mad = (values - median[:, None]).abs().nanmean(dim=1).clamp_min(1e-6)
    z = (prediction - median.view(-1, 1, 1, 1)) / mad.view(-1, 1, 1, 1)
    return G.masked_mean(G.second_order(z), roi)


@torch.no_grad()
def _predict(net, images: torch.Tensor, batch_size: int) -> torch.Tensor:
    return torch.cat([net(images[i : i + batch_size]) for i in range(0, len(images), batch_size)])


def _to_disparity(prediction: torch.Tensor, output: str) -> torch.Tensor:
    return 1.0 / prediction.clamp_min(1e-3) if output == "depth" else prediction


@torch.no_grad()
def evaluate_world(models: dict, data: dict, batch_size: int = 16, predictions: dict | None = None) -> dict[str, dict[str, float]]:
    """Ground-truth report for each ``name -> (net, output)`` model on :func:`load_world_test_set` data.

    Pass a dict as ``predictions`` to get each model's disparity maps back (``name -> view -> (B, 1, H, W)``).
    """
    report = {}
    roi, structure = data["roi"], data["structure"]
    valid = torch.ones_like(roi)
    for name, (net, output) in models.items():
        device = next(iter(net.parameters()), torch.zeros(())).device
        preds = {
            view: _to_disparity(_predict(net, data[view].to(device), batch_size).cpu().float(), output)
            for view in ("paint", "twin", "flat")
        }
        if predictions is not None:
            predictions[name] = preds
        energy = {view: roi_energy(preds[view], roi) for view in preds}
        paint_gt = depth_metrics(preds["paint"], data["paint_depth"], valid, roi=roi, alignment="lsq_disparity", fit_mask=~roi)
        twin_gt = depth_metrics(preds["twin"], data["twin_depth"], valid, roi=structure, alignment="lsq_disparity")
        report[name] = {
            "roi_energy": float(energy["paint"].mean()),
            "flat_energy": float(energy["flat"].mean()),
            "twin_energy": float(energy["twin"].mean()),
            "flat_ratio": float(energy["paint"].mean() / energy["flat"].mean().clamp_min(1e-9)),
            "roi_gt_absrel": float(paint_gt["absrel_roi"].nanmean()),
            "real_absrel": float(twin_gt["absrel_roi"].nanmean()),
            "n": len(data["keys"]),
        }
    return report


def selectivity(report: dict, student: str = "student", teacher: str = "teacher") -> dict[str, float]:
    """Energy drops on paintings and on twins (percent) and their difference (percentage points)."""
    s, t = report[student], report[teacher]
    paint_drop = 100.0 * (1.0 - s["roi_energy"] / t["roi_energy"]) if t["roi_energy"] > 0 else float("nan")
    twin_drop = 100.0 * (1.0 - s["twin_energy"] / t["twin_energy"]) if t["twin_energy"] > 0 else float("nan")
    return {"paint_energy_drop_pct": paint_drop, "twin_energy_drop_pct": twin_drop, "selectivity_pp": paint_drop - twin_drop}


class WorldGroundTruth(Callback):
    """At the end of ``test``, add Mirage World's ground-truth report to the module's table.

    Attach in a config: ``trainer.callbacks: [{class_path: mirage_gsd.world.report.WorldGroundTruth,
    init_args: {world: data/world}}]``. Writes ``mirage_world_test.json`` beside the test table.
    """

    def __init__(self, world: str, batch_size: int = 16, limit: int | None = None):
        self.world = Path(world)
        self.batch_size = batch_size
        self.limit = limit
        self.report: dict | None = None

    def on_test_end(self, trainer, pl_module) -> None:
        # after the module's own epoch end, so its DCS/CCS table is there to join
        keys = held_out_scene_keys(self.world)[: self.limit]
        data = load_world_test_set(self.world, keys)
        output = pl_module.student.output
        predictions: dict = {}
        report = evaluate_world(
            {"teacher": (pl_module.teacher, output), "student": (pl_module.student, output)}, data, self.batch_size, predictions
        )
        report["selectivity"] = selectivity(report)
        table = getattr(pl_module, "last_results", {}).get("test")
        if table is not None:
            report["mirage"] = table
        self.report = report
        self._write(trainer, report, data, predictions)
        print_world_table(report)

    @rank_zero_only
    def _write(self, trainer, report: dict, data: dict, predictions: dict) -> None:
        folder = Path(trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "mirage_world_test.json").write_text(json.dumps(report, indent=1))
        plot_world_examples(data, predictions, folder / "mirage_world_examples.png")


def plot_world_examples(data: dict, predictions: dict, out_png: Path, count: int = 4) -> Path:
    """Painting and twin rows: input, teacher and student disparity, their second-order maps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    count = min(count, len(data["keys"]))
    columns = ["input", "teacher", "student", "teacher L", "student L"]
    fig, axes = plt.subplots(2 * count, len(columns), figsize=(2.6 * len(columns), 2.0 * 2 * count), squeeze=False)
    for i in range(count):
        roi = data["roi"][i, 0].numpy()
        for r, view in enumerate(("paint", "twin")):
            row = axes[2 * i + r]
            teacher, student = predictions["teacher"][view][i : i + 1], predictions["student"][view][i : i + 1]
            low, high = float(teacher.quantile(0.01)), float(teacher.quantile(0.99))
            # second-order maps on the teacher's background scale, one colour range per row
            z = [(p - p.median()) / (p - p.median()).abs().mean().clamp_min(1e-6) for p in (teacher, student)]
            response = [G.second_order(v)[0, 0].numpy() for v in z]
            vmax = float(np.quantile(response[0], 0.995)) or 1.0
            row[0].imshow(data[view][i].permute(1, 2, 0).numpy())
            row[0].contour(roi, levels=[0.5], colors="yellow", linewidths=0.8)
            row[1].imshow(teacher[0, 0].numpy(), cmap="Spectral_r", vmin=low, vmax=high)
            row[2].imshow(student[0, 0].numpy(), cmap="Spectral_r", vmin=low, vmax=high)
            row[3].imshow(response[0], cmap="magma", vmin=0, vmax=vmax)
            row[4].imshow(response[1], cmap="magma", vmin=0, vmax=vmax)
            row[0].set_ylabel(f"{data['keys'][i]} {'painting' if view == 'paint' else 'real twin'}", fontsize=8)
    for ax, title in zip(axes[0], columns):
        ax.set_title(title, fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return Path(out_png)


def print_world_table(report: dict) -> None:
    """Two tables: the reference-free scores and the ground-truth checks, teacher vs student."""
    from rich.console import Console

    from mirage_gsd.module import relative_change, teacher_student_table

    def table(title: str, source: dict, columns: list[str]):
        changes = [relative_change(source["student"][k], source["teacher"][k]) for k in columns]
        cells = [f"{c:+.1f}%" if math.isfinite(c) else "-" for c in changes]
        return teacher_student_table(title, source, columns, cells, "change")

    console = Console()
    mirage = report.get("mirage")
    if mirage:
        console.print(table("3D-Mirage scores on held-out world instances", mirage, ["dcs", "d_cluster", "d_avg", "ccs", "D_cluster", "D_avg", "bg_r2"]))
    n = report["teacher"]["n"]
    console.print(table(f"Ground truth on {n} held-out paintings, their real twins and flat controls", report, list(WORLD_KEYS)))
    sel = report["selectivity"]
    console.print(
        f"selectivity: ROI energy {sel['paint_energy_drop_pct']:+.1f}% lower on paintings, "
        f"{sel['twin_energy_drop_pct']:+.1f}% lower on real twins -> {sel['selectivity_pp']:.1f} pp; "
        f"teacher painting/flat energy {report['teacher']['flat_ratio']:.2f}x"
    )
