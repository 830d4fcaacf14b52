"""Forward time of the base backbone, the student with unmerged LoRA, and the merged export.

Merging folds the adapters into the weights (peft ``merge_and_unload``), so the exported model
must cost what the base costs: the merged/base ratio should stay within 3% of 1. The unmerged
ratio is what the extra adapter matmuls cost during training and in un-exported use.

Per backbone, two sizes: ``tiny`` (the adapters' random test models at their own input sizes) and
``small`` (large enough that timing means something on a CPU core):

- dpt_dinov2: ViT-S/14 encoder (hidden 384, 12 layers, 6 heads; Depth-Anything-V2-S shape) at a
  518 x 518 input;
- zoedepth: BEiT hidden 384, 12 layers, neck 48..384, at ZoeDepth's 384 x 512 processing size;
- unet_diffusion: 3-level UNet (64/128/256 channels, cross-attention at the two lower levels)
  with a 32/64-channel VAE at a 256 x 192 processing size.

LoRA r=16, alpha=32 (the paper's), lora_B randomized so the adapters really compute. Variants run
interleaved, round after round, so load drift on a shared machine hits all of them alike; the
table shows the median of ``--runs`` forwards (after one warm-up each) under ``inference_mode``.
Run: .venv/bin/python bench/export_latency.py [--sizes tiny small] [--runs 7] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import torch

from backbones.dpt_dinov2 import ARCHITECTURES
from mirage_gsd.gsd.lora import LoRASettings, apply_lora, merge_lora
from mirage_gsd.registry import create_backbone
from mirage_gsd.threads import add_threads_argument, set_threads

# name -> (backbone, adapter kwargs, input (H, W))
SETUPS: dict[str, dict[str, tuple[str, dict[str, Any], tuple[int, int]]]] = {
    "tiny": {
        "dpt_dinov2": ("dpt_dinov2", {}, (56, 70)),
        "zoedepth": ("zoedepth", {}, (64, 96)),
        "unet_diffusion": ("unet_diffusion", {}, (48, 64)),
    },
    "small": {
        "dpt_dinov2": ("dpt_dinov2", {"config": ARCHITECTURES["vits"], "input_size": 518}, (518, 518)),
        "zoedepth": ("zoedepth", {
            "config": {
                "backbone_config": {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6,
                                    "intermediate_size": 1536, "image_size": 384},
                "neck_hidden_sizes": [48, 96, 192, 384], "fusion_hidden_size": 64,
                "bottleneck_features": 64, "num_relative_features": 32,
            },
            "processing_size": (384, 512),
        }, (384, 512)),
        "unet_diffusion": ("unet_diffusion", {
            "config": {
                "unet": {"block_out_channels": [64, 128, 256], "layers_per_block": 1, "norm_num_groups": 32,
                         "down_block_types": ["DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"],
                         "up_block_types": ["CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"],
                         "cross_attention_dim": 64, "attention_head_dim": 8},
                "vae": {"block_out_channels": [32, 64], "norm_num_groups": 16},
            },
            "processing_resolution": 256,
        }, (192, 256)),
    },
}
LORA = LoRASettings(r=16, alpha=32, dropout=0.05)


def build(backbone: str, kwargs: dict[str, Any], variant: str) -> torch.nn.Module:
    # the same seed for every variant: the same base weights, the same adapter weights
    torch.manual_seed(0)
    model = create_backbone(backbone, **kwargs)
    if variant != "base":
        apply_lora(model, LORA)
        generator = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for name, parameter in model.named_parameters():
                if ".lora_B." in name:
                    parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.01)
        if variant == "merged":
            merge_lora(model)
    return model.eval()


def time_variants(models: dict[str, torch.nn.Module], images: torch.Tensor, runs: int) -> dict[str, float]:
    """Median seconds per forward of each model, timed interleaved (one round = every model once)."""
    times: dict[str, list[float]] = {name: [] for name in models}
    names = list(models)
    with torch.inference_mode():
        for name in names:
            models[name](images)  # warm-up: allocator, kernels, lazy init
        for round_index in range(runs):
            shift = round_index % len(names)
            for name in names[shift:] + names[:shift]:  # rotate the order: no variant always runs first
                start = time.perf_counter()
                models[name](images)
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["tiny", "small"], choices=sorted(SETUPS))
    parser.add_argument("--runs", type=int, default=7, help="timed forwards per variant (small); tiny runs 20x as many")
    add_threads_argument(parser)
    args = parser.parse_args()
    args.threads = set_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), LoRA r={LORA.r} alpha={LORA.alpha}, batch 1")
    header = f"{'size':<6} {'backbone':<15} {'input':>9} {'params':>8} {'base ms':>9} {'unmerged ms':>12} {'merged ms':>10} {'unmerged/base':>14} {'merged/base':>12}"
    print(header)
    print("-" * len(header))
    worst: dict[str, float] = {}
    for size in args.sizes:
        runs = args.runs * (20 if size == "tiny" else 1)
        for name, (backbone, kwargs, image_size) in SETUPS[size].items():
            models = {variant: build(backbone, kwargs, variant) for variant in ("base", "unmerged", "merged")}
            params = sum(p.numel() for p in models["base"].parameters())
            images = torch.rand(1, 3, *image_size, generator=torch.Generator().manual_seed(2))
            median = time_variants(models, images, runs)
            merged_ratio = median["merged"] / median["base"]
            worst[size] = max(worst.get(size, 0.0), abs(merged_ratio - 1.0))
            print(
                f"{size:<6} {name:<15} {image_size[0]:>4}x{image_size[1]:<4} {params / 1e6:>7.2f}M "
                f"{median['base'] * 1e3:>9.1f} {median['unmerged'] * 1e3:>12.1f} {median['merged'] * 1e3:>10.1f} "
                f"{median['unmerged'] / median['base']:>14.3f} {merged_ratio:>12.3f}",
                flush=True,
            )
    for size, value in worst.items():
        runs = args.runs * (20 if size == "tiny" else 1)
        print(f"{size}: worst |merged/base - 1| = {100 * value:.1f}% (target: within 3%; medians of {runs} runs)")


if __name__ == "__main__":
    main()
