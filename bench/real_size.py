"""Real-size smoke run: each built-in backbone at its published size, random weights, paper recipe.

For DAv2-L (DPT on DINOv2 ViT-L, ~335M), ZoeDepth BEiT-L and Marigold (SD2 UNet + VAE, ~950M) it
builds the model with random weights (no download), runs ONE fit step and ONE test batch at
bf16-mixed through LightningCLI with ``configs/dav2_large_gsd.yaml`` (the backbone and the data
swapped by an overlay; data: a few scenes it writes itself at ``--size``), exports the merged
student, reloads the export and prints step time, peak RSS, trainable parameters and the
export-vs-student difference (max |reloaded export - trained student| on the same images, float32).

Not part of ``make test``: minutes per backbone on 2 cores and 10-20 GB of RAM. Each backbone runs
in its own process, one after another, so peaks do not add up.
Run: .venv/bin/python bench/real_size.py [--backbones dpt_dinov2 zoedepth unet_diffusion]
     [--size 480 640] [--batch 1] [--threads 1] [--view-backward sequential] [--gradient-checkpointing]
     [--work /tmp/real_size]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIG = REPO / "configs" / "dav2_large_gsd.yaml"
BACKBONES = ("dpt_dinov2", "zoedepth", "unet_diffusion")

# ZoeDepth-NYU-KITTI's architecture (BEiT-L/16 at 384, DPT neck, metric bins head)
ZOEDEPTH_BEIT_L = {
    "backbone_config": {
        "model_type": "beit", "image_size": 384, "patch_size": 16, "num_hidden_layers": 24, "hidden_size": 1024,
        "intermediate_size": 4096, "num_attention_heads": 16, "use_relative_position_bias": True,
        "out_features": ["stage6", "stage12", "stage18", "stage24"],
    },
    "neck_hidden_sizes": [256, 512, 1024, 1024], "fusion_hidden_size": 256, "bottleneck_features": 256,
    "num_relative_features": 32, "bin_embedding_dim": 128, "num_attractors": [16, 8, 4, 1],
    "bin_configurations": [{"n_bins": 64, "min_depth": 0.001, "max_depth": 10.0}],
}
# Stable Diffusion's VAE (Marigold keeps it frozen)
SD_VAE = {
    "down_block_types": ["DownEncoderBlock2D"] * 4, "up_block_types": ["UpDecoderBlock2D"] * 4,
    "block_out_channels": [128, 256, 512, 512], "layers_per_block": 2, "latent_channels": 4,
    "norm_num_groups": 32, "sample_size": 768,
}


def backbone_args(name: str) -> dict:
    """Adapter arguments that build ``name`` at its published size with random weights."""
    if name == "dpt_dinov2":
        from backbones.dpt_dinov2 import ARCHITECTURES, PRETRAINED_INPUT_SIZE

        return {"pretrained": None, "config": ARCHITECTURES["vitl"], "input_size": PRETRAINED_INPUT_SIZE}
    if name == "zoedepth":
        return {"pretrained": None, "config": ZOEDEPTH_BEIT_L, "processing_size": [384, 512], "ensure_multiple_of": 32}
    if name == "unet_diffusion":
        from backbones.unet_diffusion import DEFAULT_PROCESSING_RESOLUTION, MARIGOLD_UNET

        return {"pretrained": None, "config": {"unet": MARIGOLD_UNET, "vae": SD_VAE},
                "processing_resolution": DEFAULT_PROCESSING_RESOLUTION}
    raise ValueError(f"bench/real_size.py: unknown backbone {name!r}; choose from {BACKBONES}")


def write_data(folder: Path, size: tuple[int, int], scenes: int = 2) -> tuple[Path, Path, Path]:
    """``scenes`` LabelMe scenes at ``size`` (H, W) with one illusion polygon each (half of them test),
    a manifest and a folder of two negatives."""
    import cv2
    import numpy as np

    from mirage_gsd.scenes.instances import make_instances, write_manifest

    h, w = size
    images, negatives = folder / "scenes", folder / "negatives"
    images.mkdir(parents=True, exist_ok=True)
    negatives.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(scenes):
        cv2.imwrite(str(images / f"scene{i}.png"), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        polygon = [[0.25 * w, 0.3 * h], [0.75 * w, 0.3 * h], [0.8 * w, 0.8 * h], [0.2 * w, 0.8 * h]]
        shapes = [{"label": "illu", "points": polygon, "group_id": None, "shape_type": "polygon", "flags": {}}]
        (images / f"scene{i}.json").write_text(json.dumps({"shapes": shapes, "imagePath": f"scene{i}.png",
                                                           "imageHeight": h, "imageWidth": w}))
        cv2.imwrite(str(negatives / f"street{i}.png"), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    manifest = folder / "instances.jsonl"
    write_manifest(make_instances(images, test_share=0.5, manifest_dir=folder), manifest)
    return images, manifest, negatives


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def run_one(name: str, size: tuple[int, int], batch: int, work: Path, view_backward: str, checkpointing: bool) -> dict:
    """Fit one step, test one batch, export and reload ``name``; the figures as a dict."""
    import torch
    import yaml
    from lightning.pytorch.callbacks import Callback

    from mirage_gsd.callbacks.run import FinalCheckpoint
    from mirage_gsd.experiments.lightning.cli import MirageCLI
    from mirage_gsd.inference.export import export_checkpoint
    from mirage_gsd.registry import create_backbone

    class StepTimer(Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.start = time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.seconds = time.perf_counter() - self.start

    folder = work / name
    images, manifest, negatives = write_data(folder / "data", size)
    overlay = {
        "model": {"backbone": name, "backbone_args": {**backbone_args(name), "gradient_checkpointing": checkpointing}},
        "data": {"root": str(images), "manifest": str(manifest), "negatives": [str(negatives)], "batch_size": batch,
                 "num_workers": 0, "full_size": list(size), "crop_size": list(size), "crops_per_scene": 1},
        "trainer": {"accelerator": "cpu", "precision": "bf16-mixed", "max_steps": 1, "limit_val_batches": 0,
                    "limit_test_batches": 1, "default_root_dir": str(folder / "run"), "logger": False,
                    "enable_progress_bar": False},
    }
    overlay["model"]["view_backward"] = view_backward
    overlay_path = folder / "overlay.yaml"
    overlay_path.write_text(yaml.safe_dump(overlay))
    timer = StepTimer()
    built = time.perf_counter()
    cli = MirageCLI(args=["--config", str(PAPER_CONFIG), "--config", str(overlay_path)],
                    run=False, trainer_defaults={"callbacks": [FinalCheckpoint(), timer]}, auto_configure_optimizers=False,
                    save_config_kwargs={"overwrite": True})
    build_seconds = time.perf_counter() - built
    model = cli.model
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.student.parameters())
    cli.trainer.fit(model, datamodule=cli.datamodule)
    fit_rss = _peak_rss_gib()
    started = time.perf_counter()
    cli.trainer.test(model, datamodule=cli.datamodule, verbose=False)
    test_seconds = time.perf_counter() - started
    table = model.last_results["test"]

    checkpoint = Path(cli.trainer.default_root_dir) / "checkpoints" / "final.ckpt"
    started = time.perf_counter()
    record = export_checkpoint(checkpoint, folder / "export", probe_batch=1)
    export_seconds = time.perf_counter() - started
    generator = torch.Generator().manual_seed(0)
    probe = torch.rand(1, 3, *size, generator=generator)
    with torch.no_grad():
        student = model.student.float().eval()(probe)
        reloaded = create_backbone(name, **record["reload"]["backbone_args"]).eval()(probe)
    return {
        "backbone": name, "size": list(size), "batch": batch, "view_backward": view_backward, "checkpointing": checkpointing,
        "threads": torch.get_num_threads(), "parameters": total, "trainable": trainable,
        "build_s": build_seconds, "step_s": timer.seconds, "test_batch_s": test_seconds, "export_s": export_seconds,
        "peak_rss_fit_gib": fit_rss, "peak_rss_gib": _peak_rss_gib(),
        "student_dcs": table["student"]["dcs"], "teacher_dcs": table["teacher"]["dcs"],
        "export_vs_student": float((reloaded.double() - student.double()).abs().max()),
        "prediction_scale": float(student.abs().max()),
        "export_merge_diff": record["max_abs_diff"], "export_reload_diff": record["reload"]["max_abs_diff"],
    }


def print_table(rows: list[dict]) -> None:
    print("| backbone | params | trainable | size, batch | memory options | step s | test batch s | export s | peak RSS GiB | export vs student |")
    print("|---|---:|---:|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        options = f"{r['view_backward']} views" + (", checkpointing" if r["checkpointing"] else "")
        print(f"| {r['backbone']} | {r['parameters'] / 1e6:.0f}M | {r['trainable'] / 1e6:.2f}M | {r['size'][0]}x{r['size'][1]}, {r['batch']} | {options} "
              f"| {r['step_s']:.1f} | {r['test_batch_s']:.1f} | {r['export_s']:.1f} | {r['peak_rss_gib']:.1f} "
              f"| {r['export_vs_student']:.2g} (scale {r['prediction_scale']:.3g}) |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbones", nargs="+", default=list(BACKBONES), choices=BACKBONES)
    parser.add_argument("--size", type=int, nargs=2, default=[480, 640], metavar=("H", "W"), help="view size (default 480 640)")
    parser.add_argument("--batch", type=int, default=1, help="batch size (default 1: batch 2 of DAv2-L peaked at 19.3 GB)")
    parser.add_argument("--view-backward", default="sequential", choices=("joint", "sequential"),
                        help="model.view_backward (default sequential, as the paper config)")
    parser.add_argument("--gradient-checkpointing", action="store_true", help="backbone_args.gradient_checkpointing")
    parser.add_argument("--work", type=Path, default=Path("/tmp/real_size"), help="scratch folder (exports are GBs)")
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # internal: run the single backbone here
    from mirage_gsd.threads import add_threads_argument, set_threads

    add_threads_argument(parser)
    args = parser.parse_args()
    if args.one:
        print(f"threads: {set_threads(args.threads)}", file=sys.stderr)
        row = run_one(args.backbones[0], tuple(args.size), args.batch, args.work, args.view_backward, args.gradient_checkpointing)
        print("RESULT " + json.dumps(row), flush=True)
        return
    rows = []
    for name in args.backbones:
        command = [sys.executable, __file__, "--one", "--backbones", name, "--size", *map(str, args.size),
                   "--batch", str(args.batch), "--threads", str(args.threads), "--work", str(args.work),
                   "--view-backward", args.view_backward] + (["--gradient-checkpointing"] if args.gradient_checkpointing else [])
        print(f"== {name}: {' '.join(command[1:])}", flush=True)
        done = subprocess.run(command, capture_output=True, text=True)
        results = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
        if done.returncode != 0 or not results:
            print(done.stdout[-3000:], done.stderr[-3000:], sep="\n")
            print(f"{name}: failed with exit code {done.returncode}")
            continue
        rows.append(json.loads(results[-1][len("RESULT "):]))
        print(json.dumps(rows[-1]), flush=True)
    print(f"threads: {args.threads}; bf16-mixed; one fit step + one test batch; random weights")
    print_table(rows)


if __name__ == "__main__":
    main()
