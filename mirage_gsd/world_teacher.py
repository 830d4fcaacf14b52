"""The Mirage World teacher: a small DPT-DINOv2 trained with depth supervision on real objects only.

It learns what the big foundation models learn (appearance implies geometry) from real-object
scenes: the negatives and the real twins of the train split. It never sees a painting, so on the
painted illusions it hallucinates the relief the painting imitates. Trained like Depth-Anything:
disparity output, scale-and-shift-invariant loss with median / mean-absolute-deviation
normalization (least-squares alignment let a prototype learn inverted disparity), plus a
multi-scale gradient-matching term that keeps object edges sharp.

    python -m mirage_gsd world-teacher --world data/world --out data/world_teacher
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from mirage_gsd.data.split import split_scenes
from mirage_gsd.io import load_image
from mirage_gsd.registry import create_backbone

#: a small ViT that trains in minutes on 2 CPU cores and still learns shape-from-shading
WORLD_TEACHER_CONFIG = {
    "backbone_config": {
        "hidden_size": 96,
        "num_hidden_layers": 4,
        "num_attention_heads": 4,
        "intermediate_size": 192,
        "out_indices": [1, 2, 3, 4],
    },
    "reassemble_hidden_size": 96,
    "neck_hidden_sizes": [16, 32, 64, 96],
    "fusion_hidden_size": 32,
    "head_hidden_size": 16,
}


def world_depth_pairs(world: Path, split_seed: int = 1337) -> tuple[list[tuple[Path, Path]], list[str]]:
    """Real-object training pairs (image, depth): every negative, and the twins of non-test scenes.

    Returns the pairs and the held-out test scene keys (their twins are never trained on).
    """
    world = Path(world)
    pairs = [(p, world / "depth" / "negatives" / f"{p.stem}.npy") for p in sorted((world / "negatives").glob("*.png"))]
    keys = sorted(p.stem for p in (world / "scenes").glob("*.json"))
    splits = split_scenes(keys, seed=split_seed) if keys else {}
    test = [k for k in keys if splits[k] == "test"]
    pairs += [(world / "twins" / f"{k}.png", world / "depth" / "twins" / f"{k}.npy") for k in keys if splits[k] != "test"]
    missing = [str(d) for _, d in pairs if not d.exists()]
    if missing:
        raise FileNotFoundError(f"{missing[0]}: ground-truth depth missing ({len(missing)} files); is {world} a Mirage World?")
    if not pairs:
        raise FileNotFoundError(f"{world}: no real-object scenes (negatives/, twins/) to train a teacher on")
    return pairs, test


class DisparityPairs(Dataset):
    """Images and ground-truth disparity (1 / depth), held in memory (uint8 / float16 would bias GT)."""

    def __init__(self, pairs: list[tuple[Path, Path]], hflip: bool = True):
        self.images = [torch.from_numpy((load_image(i) * 255).round().astype(np.uint8)).permute(2, 0, 1) for i, _ in pairs]
        self.disparity = [torch.from_numpy(1.0 / np.maximum(np.load(d).astype(np.float32), 1e-3))[None] for _, d in pairs]
        self.hflip = hflip

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int):
        image = self.images[index].float() / 255.0
        disparity = self.disparity[index]
        if self.hflip and torch.rand(()) < 0.5:
            image, disparity = image.flip(-1), disparity.flip(-1)
        return image, disparity


def _median_mad(x: torch.Tensor) -> torch.Tensor:
    """Per-sample (x - median) / mean|x - median| for (B, 1, H, W)."""
    flat = x.flatten(1)
    median = flat.median(dim=1, keepdim=True).values
    centered = flat - median
    scale = centered.abs().mean(dim=1, keepdim=True).clamp_min(1e-6)
    return (centered / scale).view_as(x)


def ssi_loss(prediction: torch.Tensor, target: torch.Tensor, gradient_weight: float = 0.5, scales: int = 3) -> torch.Tensor:
    """Scale-and-shift-invariant L1 after median/MAD normalization, plus multi-scale gradient matching."""
    p, t = _median_mad(prediction), _median_mad(target)
    loss = (p - t).abs().mean()
    diff = p - t
    for _ in range(scales):
        loss = loss + gradient_weight * (
            (diff[..., :, 1:] - diff[..., :, :-1]).abs().mean() + (diff[..., 1:, :] - diff[..., :-1, :]).abs().mean()
        )
        diff = F.avg_pool2d(diff, 2)
    return loss


def _world_summary(world: Path) -> dict:
    """What identifies the world a teacher was trained on (the demo reuses shipped weights only there)."""
    info = Path(world) / "world.json"
    summary = json.loads(info.read_text()) if info.exists() else {}
    return {k: summary.get(k) for k in ("seed", "size", "generator_version", "counts")}


def train_world_teacher(
    world: Path,
    out: Path,
    steps: int = 1500,
    batch_size: int = 16,
    lr: float = 5e-4,
    input_size: int = 98,
    seed: int = 0,
    backbone_config: dict | None = None,
    progress: bool = True,
    init: Path | None = None,
) -> dict:
    """Train the world teacher and save it with ``save_pretrained`` (a plain transformers folder).

    Writes ``out/`` (config.json + weights) and ``out/teacher.json`` (how it was made). Returns that
    summary. ``input_size`` is the adapter's processing size (multiple of 14). ``init``: a teacher
    folder to continue training from (its architecture wins over ``backbone_config``).
    """
    from rich.progress import Progress

    torch.manual_seed(seed)
    world, out = Path(world), Path(out)
    pairs, held_out = world_depth_pairs(world)
    data = DisparityPairs(pairs)
    loader = DataLoader(data, batch_size=batch_size, shuffle=True, drop_last=len(data) > batch_size)
    config = backbone_config or WORLD_TEACHER_CONFIG
    if init is not None:
        model = create_backbone("dpt_dinov2", pretrained=str(init), input_size=input_size, local_files_only=True)
        config = {"continued_from": str(init)}
    else:
        model = create_backbone("dpt_dinov2", config=config, input_size=input_size)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=steps, pct_start=0.1)
    start, step, losses = time.perf_counter(), 0, []
    with Progress(disable=not progress, transient=False) as bar:
        task = bar.add_task("world teacher", total=steps)
        while step < steps:
            for images, disparity in loader:
                loss = ssi_loss(model(images), disparity)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                optimizer.step()
                schedule.step()
                losses.append(loss.detach())
                step += 1
                bar.update(task, advance=1, description=f"world teacher  loss {float(loss.detach()):.3f}")
                if progress and not bar.console.is_terminal and step % 100 == 0:
                    bar.console.print(f"world teacher: step {step}/{steps}, loss {float(loss.detach()):.3f}, {time.perf_counter() - start:.0f} s")
                if step >= steps:
                    break
    model.eval()
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(out))
    summary = {
        "world": str(world),
        "pairs": len(pairs),
        "held_out_test_scenes": len(held_out),
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "input_size": input_size,
        "seed": seed,
        "final_loss": float(torch.stack(losses[-50:]).mean()),
        "seconds": round(time.perf_counter() - start, 1),
        "backbone_config": config,
        "world_summary": _world_summary(world),
    }
    (out / "teacher.json").write_text(json.dumps(summary, indent=1))
    return summary
