"""Does the GSD loss itself hold the student up? Its terms along the path from the teacher to a flat ROI.

On held-out Mirage World instances, the "student" is ``teacher + lam * (oracle - teacher)``, where
the oracle is the teacher with its ROI replaced by the true flat ground (ground-truth disparity
fitted to the teacher by least squares outside the ROI, bilinear in both views). For
``lam = 0, 0.1, ..., 1`` it prints the mean of every loss term (both views, weights applied) and
the total: if the total is lowest before ``lam = 1``, the objective stops a perfect student short
of flat, and the terms that grow along the path are what holds it there. Each loss option
(``--options``) is checked on the same path. No training; a minute or two on a CPU core.

Run: .venv/bin/python bench/loss_path.py [--world data/world] [--teacher mirage_gsd/assets/world_teacher]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mirage_gsd import geometry as G
from mirage_gsd.gsd.data.datamodule import MirageDataModule
from mirage_gsd.gsd.losses import GSDLoss
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.threads import add_threads_argument, set_threads

LAMBDAS = [i / 10 for i in range(11)]
OPTIONS = {"paper": {}, "fit_margin=2": {"fit_margin": 2}, "seam_margin=1": {"seam_margin": 1},
           "both": {"fit_margin": 2, "seam_margin": 1}}
SHOWN = ("curvature", "plane", "anchor", "bg_depth", "bg_curvature", "seam", "edge", "guard")


def _flat_oracle(teacher: torch.Tensor, truth: torch.Tensor, roi: torch.Tensor) -> torch.Tensor:
    """The teacher with its ROI replaced by ``a * truth + b`` fitted to it outside the ROI (dilated 4 px)."""
    outside = G.background_mask(roi, 4).flatten(1).double()
    x, y = truth.flatten(1).double(), teacher.flatten(1).double()
    n = outside.sum(1)
    mx, my = (x * outside).sum(1) / n, (y * outside).sum(1) / n
    a = (((x - mx[:, None]) * (y - my[:, None])) * outside).sum(1) / (((x - mx[:, None]) ** 2) * outside).sum(1)
    fitted = (a[:, None] * (x - mx[:, None]) + my[:, None]).view_as(teacher).to(teacher.dtype)
    return torch.where(roi > 0.5, fitted, teacher)


@torch.no_grad()
def collect(world: Path, teacher_dir: Path, size: tuple[int, int], limit: int) -> list[dict]:
    module = GSDModule(backbone_args={"pretrained": str(teacher_dir), "input_size": 98})
    data = MirageDataModule(root=str(world / "scenes"), manifest=str(world / "instances.jsonl"), batch_size=8,
                            full_size=size, crop_size=size)
    data.setup("test")
    batches = []
    for batch in data.test_dataloader():
        views = {}
        for view in ("full", "crop"):
            teacher = module._to_loss_space(module.teacher(batch[view]))
            full_truth = G.to_disparity(batch["full_depth"], "depth")
            truth = full_truth if view == "full" else G.resample_to_crop(
                full_truth.double(), batch["crop_box"].double(), batch["image_size"].double(), size).float()
            roi = batch[f"{view}_roi"]
            views[view] = {"teacher": teacher, "oracle": _flat_oracle(teacher, truth, roi), "roi": roi,
                           "instances": batch[f"{view}_instances"]}
        batches.append(views)
        if sum(v["full"]["roi"].shape[0] for v in batches) >= limit:
            break
    return batches


@torch.no_grad()
def path_terms(loss: GSDLoss, batches: list[dict]) -> list[dict]:
    rows = []
    w = loss.weights
    weight = {"curvature": w.curvature, "plane": w.plane, "anchor": w.plane * w.anchor, "bg_depth": w.bg_depth,
              "bg_curvature": w.bg_curvature, "seam": w.seam, "edge": w.edge, "guard": w.guard}
    for lam in LAMBDAS:
        sums = dict.fromkeys(SHOWN, 0.0)
        for views in batches:
            negative = torch.zeros(views["full"]["roi"].shape[0], dtype=torch.bool)
            for view in views.values():
                student = view["teacher"] + lam * (view["oracle"] - view["teacher"])
                torch.manual_seed(0)
                terms = loss.branch(student, view["teacher"], view["roi"], view["instances"], negative)
                for key in SHOWN:
                    sums[key] += weight[key] * float(terms[key].sum())
        count = sum(v["full"]["roi"].shape[0] for v in batches)
        row = {k: v / count for k, v in sums.items()}
        row["total"] = sum(row.values())
        rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", type=Path, default=Path("data/world"))
    parser.add_argument("--teacher", type=Path, default=Path("mirage_gsd/assets/world_teacher"))
    parser.add_argument("--size", type=int, nargs=2, default=[144, 192])
    parser.add_argument("--limit", type=int, default=64, help="held-out instances")
    add_threads_argument(parser)
    args = parser.parse_args()
    print(f"threads: {set_threads(args.threads)}")
    batches = collect(args.world, args.teacher, tuple(args.size), args.limit)
    n = sum(v["full"]["roi"].shape[0] for v in batches)
    print(f"{n} held-out instances at {tuple(args.size)}; terms weighted, summed over both views, mean per instance")
    for name, options in OPTIONS.items():
        rows = path_terms(GSDLoss(**options), batches)
        best = min(range(len(rows)), key=lambda i: rows[i]["total"])
        print(f"\n{name}: total lowest at lam = {LAMBDAS[best]:.1f} (0 = teacher, 1 = flat ROI)")
        print("lam   " + " ".join(f"{k:>12s}" for k in (*SHOWN, "total")))
        for lam, row in zip(LAMBDAS, rows, strict=True):
            print(f"{lam:.1f}  " + " ".join(f"{row[k]:12.5f}" for k in (*SHOWN, "total")))


if __name__ == "__main__":
    main()
