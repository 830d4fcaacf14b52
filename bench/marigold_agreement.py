"""unet_diffusion against diffusers' MarigoldDepthPipeline on the same weights: where they differ and why.

    python bench/marigold_agreement.py [--size tiny|marigold] [--resolution 320] [--threads 1]

Builds the adapter with random weights (``marigold``: Marigold's UNet, 866M parameters, and Stable
Diffusion's VAE; ``tiny``: the test model), saves it as an export, loads that folder with
``MarigoldDepthPipeline.from_pretrained`` and prints max |pipeline - adapter| for one image, one
step, ensemble 1, at ``--resolution``:

- the pipeline's default start (fresh noise, ``generator=None``) against the adapter's zeros start;
- the pipeline started from zeros (``latents=0``) against the adapter's default;
- the pipeline seeded (``generator=manual_seed(s)``) against ``depth_latent_init="noise", noise_seed=s``;
- each of them again with Marigold v1-1's scheduler (``set_alpha_to_one=false``).
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time

import torch

from mirage_gsd.threads import add_threads_argument, set_threads

STABLE_DIFFUSION_VAE = {
    "in_channels": 3,
    "out_channels": 3,
    "down_block_types": ["DownEncoderBlock2D"] * 4,
    "up_block_types": ["UpDecoderBlock2D"] * 4,
    "block_out_channels": [128, 256, 512, 512],
    "layers_per_block": 2,
    "latent_channels": 4,
    "norm_num_groups": 32,
    "sample_size": 768,
    "scaling_factor": 0.18215,
}


def build(size: str, scheduler: dict):
    from backbones.unet_diffusion import MARIGOLD_UNET, UNetDiffusion

    if size == "tiny":
        return UNetDiffusion(config={"scheduler": scheduler})
    return UNetDiffusion(config={"unet": MARIGOLD_UNET, "vae": STABLE_DIFFUSION_VAE, "scheduler": scheduler})


def compare(size: str, resolution: int, scheduler: dict, label: str) -> None:
    from diffusers import MarigoldDepthPipeline

    from backbones.unet_diffusion import UNetDiffusion

    with tempfile.TemporaryDirectory() as folder:
        build(size, scheduler).save_pretrained(folder)  # the built copy is dropped: two copies in memory, not three
        zeros = UNetDiffusion(pretrained=folder, processing_resolution=resolution)
        pipe = MarigoldDepthPipeline.from_pretrained(folder)
    noisy = copy.copy(zeros)  # the same weights, started from seeded noise
    noisy.depth_latent_init, noisy.noise_seed = "noise", 7
    pipe.set_progress_bar_config(disable=True)
    image = torch.rand(1, 3, 240, 320, generator=torch.Generator().manual_seed(0))
    latent_shape = (1, 4, *(-(-side // zeros.vae_scale_factor) for side in zeros.processing_shape(240, 320)))

    def run_pipe(**kwargs):
        return pipe(image, num_inference_steps=1, ensemble_size=1, processing_resolution=resolution,
                    output_type="pt", **kwargs).prediction

    with torch.no_grad():
        ours_zeros, ours_noise = zeros(image), noisy(image)
    rows = [
        ("pipeline default (fresh noise) vs adapter (zeros)", run_pipe(), ours_zeros),
        ("pipeline latents=0 vs adapter (zeros)", run_pipe(latents=torch.zeros(latent_shape)), ours_zeros),
        ("pipeline generator=seed 7 vs adapter noise_seed=7", run_pipe(generator=torch.Generator().manual_seed(7)),
         ours_noise),
    ]
    for name, theirs, ours in rows:
        print(f"{label:<28} {name:<52} max |diff| = {float((theirs - ours).abs().max()):.3g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=("tiny", "marigold"), default="tiny")
    parser.add_argument("--resolution", type=int, default=320)
    add_threads_argument(parser)
    args = parser.parse_args()
    args.threads = set_threads(args.threads)
    print(f"{args.size} model, resolution {args.resolution}, 1 step, ensemble 1, {args.threads} thread(s)")
    start = time.perf_counter()
    compare(args.size, args.resolution, {}, "scheduler set_alpha_to_one")
    compare(args.size, args.resolution, {"set_alpha_to_one": False, "steps_offset": 1}, "Marigold v1-1 scheduler")
    print(f"{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
