"""Gated and repaired vs plain predict per image: what the mirage mask costs at inference.

The gated student runs the backbone twice where the mask's gate opens (the teacher is the student
with its LoRA off; where the gate stays shut the student is skipped) plus the small mask network,
once per image; detect-and-repair runs the teacher and the mask only (a plane fit inside the gate).
Two models, each on one photo through the API's inference path (``DepthBackbone.infer``):

- ``world``: the world teacher (``mirage_gsd/assets/world_teacher``, 196 px processing) with LoRA
  r16 on its encoder (lora_B randomized, or the adapter of ``--ckpt``) on a 192x256 photo;
- ``dav2l``: Depth-Anything-V2-Large's architecture at random init (518 px processing) with the
  paper's LoRA on a 480x640 photo (``--skip-dav2l`` leaves it out: minutes per forward on a CPU core).

The mask is the shipped world mask (``mirage_gsd/assets/world_mask``; ``--mask`` for another, a random
U-Net where none is shipped); the world photo is a painted scene of ``--world`` when it has one (the
gate then opens, so the gated student pays for both passes), else noise. Variants run interleaved,
round after round, so load drift hits both alike; the table shows the median of ``--runs``
(after one warm-up each) under ``inference_mode``.
Run: .venv/bin/python bench/gated_predict.py [--runs 5] [--threads 1] [--skip-dav2l]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from mirage_gsd.threads import add_threads_argument, set_threads


def _student(setup: str, ckpt: str | None):
    from mirage_gsd.gsd.lora import LoRASettings, configure_finetuning, make_teacher
    from mirage_gsd.registry import create_backbone

    if ckpt is not None:
        from mirage_gsd.inference.checkpoint import load_module

        module = load_module(ckpt)
        return module.student, module.teacher
    if setup == "world":
        student = create_backbone("dpt_dinov2", pretrained="mirage_gsd/assets/world_teacher", input_size=196)
    else:
        from backbones.dpt_dinov2 import ARCHITECTURES, PRETRAINED_INPUT_SIZE

        student = create_backbone("dpt_dinov2", pretrained=None, config=ARCHITECTURES["vitl"],
                                  input_size=PRETRAINED_INPUT_SIZE)
    configure_finetuning(student, "lora", LoRASettings(r=16, alpha=32))
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, parameter in student.named_parameters():
            if ".lora_B." in name:  # zero at init: the adapters would compute nothing
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.02)
    return student.eval(), make_teacher(student, "lora")


SHIPPED_MASK = Path(__file__).resolve().parents[1] / "mirage_gsd" / "assets" / "world_mask"


def _mask(path: str | None):
    from mirage_gsd.gsd.mask.network import MaskUNet, load_mask_network

    if path is None and (SHIPPED_MASK / "config.json").is_file():
        path = str(SHIPPED_MASK)
    return load_mask_network(path) if path else MaskUNet(input_size=(96, 128)).eval()


def _photo(size: tuple[int, int], world: str | None) -> torch.Tensor:
    """A painted world scene at ``size`` when ``world`` has one (its first test scene), else noise."""
    import cv2

    scenes = sorted((Path(world) / "scenes").glob("*.png")) if world else []
    if not scenes:
        return torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(1))
    from mirage_gsd.io import image_tensor, load_image

    image = cv2.resize(load_image(scenes[0]), (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return image_tensor(image)[None]


def time_setup(setup: str, size: tuple[int, int], runs: int, ckpt: str | None, mask_path: str | None,
               world: str | None = None) -> dict:
    from mirage_gsd.gsd.mask.gate import GatedStudent

    student, teacher = _student(setup, ckpt)
    mask = _mask(mask_path)
    gated = GatedStudent(student, teacher, mask).eval()
    repaired = GatedStudent(student, teacher, mask, repair="plane").eval()
    photo = _photo(size, world)
    with torch.inference_mode():
        opened = float((mask.gate_map(photo)[1] > 0).float().mean())
    variants = {"plain": lambda: student.infer(photo), "gated": lambda: gated.infer(photo),
                "repaired": lambda: repaired.infer(photo)}
    times: dict[str, list[float]] = {name: [] for name in variants}
    with torch.inference_mode():
        for run in variants.values():
            run()  # warm-up
        for _ in range(runs):
            for name, run in variants.items():
                start = time.perf_counter()
                run()
                times[name].append(time.perf_counter() - start)
    median = {name: statistics.median(values) for name, values in times.items()}
    return {"setup": setup, "photo": f"{size[0]}x{size[1]}", "gate_open": opened, **{f"{k}_s": v for k, v in median.items()},
            "gated_ratio": median["gated"] / median["plain"], "repaired_ratio": median["repaired"] / median["plain"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--ckpt", default=None, help="a world GSD checkpoint (default: random LoRA on the world teacher)")
    parser.add_argument("--mask", default=None, help="a mirage-mask checkpoint or folder (default: a random one)")
    parser.add_argument("--skip-dav2l", action="store_true")
    parser.add_argument("--world", default="data/world", help="a Mirage World whose first painted scene is the photo")
    add_threads_argument(parser)
    args = parser.parse_args()
    threads = set_threads(args.threads)
    rows = [time_setup("world", (192, 256), args.runs, args.ckpt, args.mask, args.world)]
    if not args.skip_dav2l:
        rows.append(time_setup("dav2l", (480, 640), max(1, args.runs // 2), None, args.mask, args.world))
    print(f"gated and repaired vs plain predict, {threads} thread(s), median of {args.runs} runs "
          f"(dav2l: {max(1, args.runs // 2)})")
    print(f"{'model':<7} {'photo':>8} {'gate open':>9} {'plain s':>8} {'gated s':>8} {'repair s':>8} {'gated':>7} {'repair':>7}")
    for row in rows:
        print(f"{row['setup']:<7} {row['photo']:>8} {row['gate_open']:>9.1%} {row['plain_s']:>8.3f} {row['gated_s']:>8.3f} "
              f"{row['repaired_s']:>8.3f} {row['gated_ratio']:>6.2f}x {row['repaired_ratio']:>6.2f}x")


if __name__ == "__main__":
    main()
