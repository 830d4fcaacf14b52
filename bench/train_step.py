"""GSD training-step time at 518x686 predictions: the loss alone, a full step, and host reads.

For batch 8, two ROI instances per image, crop and full views both predicted at 518x686, prints
(a) the Grounded Self-Distillation loss, forward + backward of both branches (median of
    ``--repeats`` runs, wall and CPU time);
(b) a full training step of a small DPT-DINOv2 (``GSDModule.training_step``: student forward,
    teacher forward under no_grad with the LoRA adapters disabled, the loss, backward, gradient
    clipping, AdamW), and the loss's share of it;
(c) whether the step reads anything back to the host. CUDA syncs cannot be seen on a CPU, so the
    step runs once more under a dispatch mode that logs every op that reads a value back or makes
    a tensor from Python data (``.item()``, ``nonzero``, boolean-mask indexing, ``torch.tensor``)
    with the loss on the path every non-CPU device takes (``geometry.checks.host_reads_are_free``
    patched to False), and each read is attributed to the code that issued it.

Threads default to 1: on a small shared machine OpenMP's spinning threads wait for descheduled
siblings and two threads ran the loss several times slower than one.
Run: .venv/bin/python bench/train_step.py [--repeats 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from collections import Counter
from unittest import mock

import cv2
import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from mirage_gsd import geometry as G
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.threads import add_threads_argument, set_threads

H, W = 518, 686
# A DINOv2/DPT a bit bigger than the tests' tiny one (hidden 32): ~0.6M parameters.
BACKBONE = {
    "backbone_config": {"hidden_size": 64, "num_hidden_layers": 4, "num_attention_heads": 4},
    "neck_hidden_sizes": [32, 64, 64, 64],
    "fusion_hidden_size": 32,
    "head_hidden_size": 16,
}
HOST_READS = {"aten._local_scalar_dense", "aten.item", "aten.nonzero", "aten.masked_select", "aten.lift_fresh",
              "aten.unique", "aten._unique2", "aten.unique_consecutive", "aten.bincount", "aten.repeat_interleave"}


def ellipse_masks(rng: np.random.Generator, batch: int, coverage: float) -> np.ndarray:
    """Two disjoint elliptic ROI instances per image, together about ``coverage`` of it: (B, 2, H, W)."""
    masks = np.zeros((batch, 2, H, W), np.uint8)
    for i in range(batch):
        for j, cx in enumerate((W * 0.28, W * 0.72)):
            axes = np.sqrt(coverage * H * W / 2 / np.pi) * rng.uniform(0.85, 1.0, 2) * (1.3, 0.77)
            centre = (int(cx + rng.uniform(-20, 20)), int(H * 0.5 + rng.uniform(-40, 40)))
            cv2.ellipse(masks[i, j], centre, (int(axes[0]), int(axes[1])), rng.uniform(-20, 20), 0, 360, 1, -1)
        masks[i, 1] &= 1 - masks[i, 0]
    return masks


def make_batch(batch: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {"is_negative": torch.zeros(batch, dtype=torch.bool)}
    for view, coverage in (("crop", 0.4), ("full", 0.12)):  # crops hold >= 40% ROI by construction
        out[view] = torch.from_numpy(rng.random((batch, 3, H, W), dtype=np.float32))
        instances = torch.from_numpy(ellipse_masks(rng, batch, coverage)).float()
        out[f"{view}_instances"] = instances
        out[f"{view}_roi"] = instances.amax(1, keepdim=True)
    return out


INTERNALS = ("/torch/utils/_python_dispatch", "/torch/_ops", "/torch/_dynamo/", "/torch/_compile", "/torch/utils/_contextlib")


class HostReadLog(TorchDispatchMode):
    """Counts ops that read a value back to the host, by the file and line that issued them."""

    def __init__(self):
        super().__init__()
        self.reads: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func.overloadpacket)
        bool_index = name in ("aten.index", "aten.index_put", "aten.index_put_") and any(
            isinstance(t, torch.Tensor) and t.dtype == torch.bool for t in (args[1] if len(args) > 1 else []) if t is not None
        )
        if name in HOST_READS or bool_index:
            frame, where = sys._getframe(1), "autograd engine"
            while frame is not None:  # the innermost frame outside torch's dispatch and wrappers
                path = frame.f_code.co_filename
                if not any(part in path for part in INTERNALS):
                    where = f"{path.split('site-packages/')[-1].split('/work/main/')[-1]}:{frame.f_lineno}"
                    break
                frame = frame.f_back
            self.reads[(name, where)] += 1
        return func(*args, **(kwargs or {}))


def timed(fn, repeats: int) -> tuple[list[float], list[float]]:
    fn()  # warm-up
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return walls, cpus


def describe(walls: list[float], cpus: list[float]) -> str:
    return f"median {statistics.median(walls):.3f} s (min {min(walls):.3f}), CPU median {statistics.median(cpus):.3f} s"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    add_threads_argument(parser)
    parser.add_argument("--input-size", type=int, default=182, help="encoder input size (the adapter resizes predictions back to 518x686)")
    args = parser.parse_args()
    args.threads = set_threads(args.threads)
    torch.manual_seed(0)
    warnings.filterwarnings("ignore", message=".*self.log.*")  # training_step outside a Trainer

    module = GSDModule(backbone="dpt_dinov2", backbone_args={"config": BACKBONE, "input_size": args.input_size})
    module.train()
    optimizer = module.configure_optimizers()
    params = [p for p in module.parameters() if p.requires_grad]
    batch = make_batch(args.batch)
    print(f"batch {args.batch}, predictions {H}x{W}, 2 ROI instances per image, {args.threads} thread(s); "
          f"encoder input {module.student.processed_size(H, W)}, "
          f"{sum(p.numel() for p in module.student.parameters()):,} backbone parameters")

    # (a) the loss alone, on the backbone's own predictions
    with torch.no_grad():
        views = {}
        for view in ("crop", "full"):
            student, teacher = module.predict_pair(batch[view])
            views[view] = {"student": student, "teacher": teacher, "roi": batch[f"{view}_roi"], "instances": batch[f"{view}_instances"]}

    def loss_only():
        crop = dict(views["crop"], student=views["crop"]["student"].clone().requires_grad_())
        full = dict(views["full"], student=views["full"]["student"].clone().requires_grad_())
        module.loss(crop, full, batch["is_negative"])["loss"].backward()

    loss_walls, loss_cpus = timed(loss_only, args.repeats)
    print(f"(a) loss forward+backward, both branches: {describe(loss_walls, loss_cpus)}")

    # (b) a full training step
    def step():
        optimizer.zero_grad(set_to_none=True)
        module.training_step(batch, 0).backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()

    step_walls, step_cpus = timed(step, args.repeats)
    share = statistics.median(loss_walls) / statistics.median(step_walls)
    print(f"(b) training step (student + no-grad teacher forward, loss, backward, clip, AdamW): {describe(step_walls, step_cpus)}")
    print(f"    loss share of the step: {100 * share:.0f}% (wall medians), "
          f"{100 * statistics.median(loss_cpus) / statistics.median(step_cpus):.0f}% (CPU)")

    # (c) host reads, with the loss on the device path
    log = HostReadLog()
    with mock.patch.object(G.checks, "host_reads_are_free", return_value=False), log:
        step()
    in_loss = {key: n for key, n in log.reads.items() if key[1].startswith("mirage_gsd/")}
    print(f"(c) host reads in one step with the loss on the device path: {sum(log.reads.values())} "
          f"({sum(in_loss.values())} in mirage_gsd)")
    for (name, where), count in sorted(log.reads.items(), key=lambda item: -item[1]):
        print(f"    {count:3d} x {name:28s} {where}")
    if not log.reads:
        print("    none: no .item(), nonzero, boolean-mask indexing or tensor-from-Python-data in the step")


if __name__ == "__main__":
    main()
