"""The Mirage World teacher: a small DPT-DINOv2 trained with depth supervision on real objects only.

It learns what the big foundation models learn (appearance implies geometry) from real-object
scenes: the negatives and the real twins of the train split. It never sees a painting, so on the
painted illusions it hallucinates the relief the painting imitates. Trained like Depth-Anything:
disparity output, scale-and-shift-invariant loss with median / mean-absolute-deviation
normalization (least-squares alignment let a prototype learn inverted disparity), plus a
multi-scale gradient-matching term that keeps object edges sharp.

It trains on the views the student sees: the full view and zoomed crop views cut from a native
render twice their size (:mod:`mirage_gsd.world.views`), processed at 196 px: a 96x128 view becomes
140x196 under DPT's resize rule, a 10x14 token grid (at 98 px, 98x126 and 7x9 tokens, the teacher
recovered 0.64-0.67 of the twins' relief; at 196 px 0.76). ``backbone_config`` (or
``--patch-size 7``) trades compute for a finer grid at the view's own size instead.

    python -m mirage_gsd world-teacher --world data/world --out data/world_teacher
"""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mirage_gsd import interrupts
from mirage_gsd.io import image_tensor, load_image, read_json, read_npy
from mirage_gsd.registry import create_backbone
from mirage_gsd.scenes.protocol import DEFAULT_SEED
from mirage_gsd.scenes.split import split_scenes
from mirage_gsd.threads import aten_convolutions
from mirage_gsd.world.views import crop_view, disparity

#: a small ViT that trains in minutes on 2 CPU cores and still learns shape-from-shading
WORLD_TEACHER_CONFIG = {
    "patch_size": 14,
    "backbone_config": {
        "hidden_size": 96,
        "num_hidden_layers": 4,
        "num_attention_heads": 4,
        "intermediate_size": 192,
        "patch_size": 14,
        "out_indices": [1, 2, 3, 4],
    },
    "reassemble_hidden_size": 96,
    "neck_hidden_sizes": [16, 32, 64, 96],
    "fusion_hidden_size": 32,
    "head_hidden_size": 16,
}
#: the views the teacher (and the quickstart's student) sees: half the native 192x256 world
DEFAULT_VIEW_SIZE = (96, 128)
DEFAULT_INPUT_SIZE = 196  # 96x128 views -> 140x196 (10x14 tokens): 7x9 tokens were too coarse for the objects


def world_depth_pairs(world: Path, split_seed: int = DEFAULT_SEED) -> tuple[list[tuple[Path, Path]], list[str]]:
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


class ZoomedViews:
    """Native images and disparity in memory; draws the full view or a zoomed crop view of one.

    ``full_share`` of the draws are the full view; the rest a crop box of ``zoom`` (uniform) times
    the native sides at a uniform position, cut from native pixels and resized to ``view_size``.
    """

    def __init__(self, pairs: list[tuple[Path, Path]], view_size: tuple[int, int] = DEFAULT_VIEW_SIZE,
                 full_share: float = 0.5, zoom: tuple[float, float] = (0.4, 0.9)):
        self.images = [(load_image(i) * 255).round().astype(np.uint8) for i, _ in pairs]
        self.disparity = [disparity(read_npy(d)) for _, d in pairs]  # float32: float16 left a false energy floor
        self.view_size, self.full_share, self.zoom = tuple(view_size), full_share, zoom

    def __len__(self) -> int:
        return len(self.images)

    def draw(self, index: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        image, disp = self.images[index], self.disparity[index]
        height, width = disp.shape
        box = None
        if rng.random() >= self.full_share:
            scale = rng.uniform(*self.zoom)
            w, h = scale * width, scale * height
            x1, y1 = rng.uniform(0, width - w), rng.uniform(0, height - h)
            box = [x1, y1, x1 + w, y1 + h]
        view = crop_view(image, box, self.view_size).astype(np.float32) / 255.0
        target = crop_view(disp, box, self.view_size)
        if rng.random() < 0.5:
            view, target = view[:, ::-1], target[:, ::-1]
        return (image_tensor(view),
                torch.from_numpy(np.ascontiguousarray(target))[None])

    def batch(self, indices: list[int], rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        images, targets = zip(*(self.draw(i, rng) for i in indices), strict=True)
        return torch.stack(images), torch.stack(targets)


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
    summary = read_json(info) if info.exists() else {}
    return {k: summary.get(k) for k in ("seed", "size", "generator_version", "counts")}


def _warmup_cosine(steps: int, warmup: int, floor: float = 0.05):
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, steps - warmup)
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return factor


def train_world_teacher(
    world: Path,
    out: Path,
    steps: int = 1500,
    batch_size: int = 16,
    lr: float = 5e-4,
    input_size: int = DEFAULT_INPUT_SIZE,
    view_size: tuple[int, int] = DEFAULT_VIEW_SIZE,
    seed: int = 0,
    backbone_config: dict | None = None,
    progress: bool = True,
    init: Path | None = None,
    checkpoint_every: int = 0,
    command: str | None = None,
    log_every: int = 25,
    gradient_weight: float = 0.5,
) -> dict:
    """Train the world teacher and save it with ``save_pretrained`` (a plain transformers folder).

    Writes ``out/`` (config.json + weights) and ``out/teacher.json`` (how it was made); with
    ``checkpoint_every`` > 0 also ``out/checkpoints/step_<n>/`` in the same layout, so a run cut
    short still leaves weights to evaluate. Returns the summary. ``input_size``: the adapter's
    processing size (a multiple of the patch); ``view_size``: the (h, w) of the views it trains on.
    ``init``: a teacher folder to continue from (its architecture wins over ``backbone_config``).
    ``gradient_weight``: weight of :func:`ssi_loss`'s multi-scale gradient-matching term (object edges
    and relief against the ground plane's absolute error).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    world, out = Path(world), Path(out)
    pairs, held_out = world_depth_pairs(world)
    data = ZoomedViews(pairs, view_size)
    config = copy.deepcopy(backbone_config or WORLD_TEACHER_CONFIG)
    if init is not None:
        model = create_backbone("dpt_dinov2", pretrained=str(init), input_size=input_size, local_files_only=True)
        config = {"continued_from": str(init)}
    else:
        model = create_backbone("dpt_dinov2", config=config, input_size=input_size)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, _warmup_cosine(steps, max(1, steps // 20)))
    batch_size = min(batch_size, len(data))
    summary = {
        "world": str(world), "pairs": len(pairs), "held_out_test_scenes": len(held_out), "steps": steps,
        "batch_size": batch_size, "lr": lr, "schedule": "linear warmup 5%, cosine to 5%", "input_size": input_size,
        "view_size": list(view_size), "training_views": "full view or a 0.4-0.9x zoomed crop (1:1), hflip",
        "seed": seed, "gradient_weight": gradient_weight, "backbone_config": config, "world_summary": _world_summary(world),
        "command": command,
    }
    start, losses, order = time.perf_counter(), [], []

    def save(folder: Path, step: int) -> dict:
        # Ctrl-C waits for the folder to be whole: config.json beside half the weights would pass for a teacher
        with interrupts.held():
            model.eval()
            folder.mkdir(parents=True, exist_ok=True)
            model.save_pretrained(str(folder))
            model.train()
            info = {**summary, "steps_done": step, "final_loss": float(torch.stack(losses[-50:]).mean()),
                    "seconds": round(time.perf_counter() - start, 1)}
            (folder / "teacher.json").write_text(json.dumps(info, indent=1))
        return info

    for step in range(1, steps + 1):
        if len(order) < batch_size:
            order += rng.permutation(len(data)).tolist()
        indices, order = order[:batch_size], order[batch_size:]
        images, target = data.batch(indices, rng)
        loss = ssi_loss(model(images), target, gradient_weight=gradient_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        schedule.step()
        losses.append(loss.detach())
        if progress and (step % log_every == 0 or step == steps):
            recent = float(torch.stack(losses[-log_every:]).mean())
            print(f"world teacher: step {step}/{steps}, loss {recent:.4f}, lr {schedule.get_last_lr()[0]:.2e}, "
                  f"{time.perf_counter() - start:.0f} s", flush=True)
        if checkpoint_every and step % checkpoint_every == 0 and step < steps:
            save(out / "checkpoints" / f"step_{step:05d}", step)
    return save(out, steps)


@aten_convolutions
def run_world_teacher(world: Path, out: Path, steps: int = 1500, batch_size: int = 16, lr: float = 5e-4,
                      input_size: int = DEFAULT_INPUT_SIZE, view_size: tuple[int, int] = DEFAULT_VIEW_SIZE,
                      seed: int = 0, init: Path | None = None, checkpoint_every: int = 0, gradient_weight: float = 0.5,
                      patch_size: int = WORLD_TEACHER_CONFIG["patch_size"], command: str | None = None) -> dict:
    """:func:`train_world_teacher` with the world teacher's config at ``patch_size`` (the
    ``world-teacher`` command; ``command`` is recorded in ``teacher.json``)."""
    config = copy.deepcopy(WORLD_TEACHER_CONFIG)
    config["patch_size"] = config["backbone_config"]["patch_size"] = patch_size
    return train_world_teacher(world, out, steps=steps, batch_size=batch_size, lr=lr, input_size=input_size,
                               view_size=tuple(view_size), seed=seed, backbone_config=config, init=init,
                               checkpoint_every=checkpoint_every, command=command, gradient_weight=gradient_weight)
