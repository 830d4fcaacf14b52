"""Where the grid in full-view second-order maps comes from: the model's patch grid, or the resampling?

The validation pictures' second row (and the score) reads the full-image prediction resampled
bilinearly into the crop box at the crop's resolution (:func:`mirage_gsd.geometry.resample_to_crop`).
Bilinear interpolation is linear between the source samples, so its second differences vanish
between them and peak where a source row or column is crossed: a resampled map carries lines
every ``f`` crop pixels, ``f`` the upsampling factor (crop pixels per full-view pixel). A ViT's
patch grid would instead repeat every patch of the network's input: ``patch * output / input``
output pixels (9.1 across and 9.6 down for the world teacher: 14-px patches of a 140x196 input,
a 96x128 output), and ``f`` times that in the crop frame.

For the first ``--instances`` validation instances of the demo's world and the shipped world
teacher, ``L = second_order(quantile_normalize(prediction, ROI))`` is computed for the crop view's
own prediction, the full view's prediction at its native resolution, and the full view's
prediction resampled into the crop box (what the pictures and the score read). Printed, as medians
over instances, inside the ROI, along x and along y:
- on the resampled map: mean L on the crop columns (rows) where a full-view column (row) is
  crossed, over the mean L on the others (1 = no pattern), and the crop pixels between two lines;
- on the native full map and on the crop view: mean L within 1 px of a patch boundary over the
  mean L elsewhere (1 = no patch pattern);
- on the resampled map, the same patch-boundary ratio at the patch period times ``f``.
Run: .venv/bin/python bench/second_order_grid.py [--world data/world] [--instances 48] [--threads 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO)]

from mirage_gsd.threads import add_threads_argument, set_threads  # noqa: E402  (before torch)


def _line_ratio(values, roi, on_lines) -> float:
    """Mean of ``values`` (h, w) over ROI pixels whose column is in ``on_lines`` (w,) bool, over
    the mean over the ROI's other pixels (NaN where either set is empty)."""

    inside = roi.astype(bool)
    on = inside & on_lines[None, :]
    off = inside & ~on_lines[None, :]
    if not on.any() or not off.any():
        return float("nan")
    return float(values[on].mean() / max(values[off].mean(), 1e-12))


def _crossings(positions):
    """(n,) source coordinates sampled by the n output pixels -> bool (n,): the pixels where a
    source sample line lies nearest (the bilinear map's kinks)."""
    import numpy as np

    nearest = np.round(positions)
    step = np.abs(np.diff(positions)).mean() if len(positions) > 1 else 1.0
    return np.abs(positions - nearest) <= step / 2 + 1e-9


def _near_boundaries(n: int, period: float, offset: float = 0.0, width: float = 1.0):
    """bool (n,): pixels within ``width`` px of a boundary at ``offset + k * period`` (k >= 1)."""
    import numpy as np

    centres = np.arange(n) + 0.5 - offset  # pixel centres against the boundaries
    distance = np.abs(centres - np.round(centres / period) * period)
    return (distance <= width) & (centres > width)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", type=Path, default=Path("data/world"))
    parser.add_argument("--teacher", type=Path, default=REPO / "mirage_gsd" / "assets" / "world_teacher")
    parser.add_argument("--instances", type=int, default=48)
    add_threads_argument(parser)
    args = parser.parse_args()
    set_threads(args.threads)

    import numpy as np
    import torch
    import yaml

    from mirage_gsd import geometry as G
    from mirage_gsd.benchmark.score_panels import second_order_maps
    from mirage_gsd.gsd.data.datamodule import MirageDataModule
    from mirage_gsd.registry import create_backbone

    config = yaml.safe_load((REPO / "configs" / "quickstart.yaml").read_text())
    data = {**config["data"], "root": str(args.world / "scenes"), "manifest": str(args.world / "instances.jsonl"),
            "negatives": [str(args.world / "negatives")], "batch_size": 8}
    datamodule = MirageDataModule(**data)
    datamodule.setup("validate")
    net = create_backbone("dpt_dinov2", pretrained=str(args.teacher), input_size=config["model"]["backbone_args"]["input_size"],
                          local_files_only=True).eval()
    patch = net.model.config.patch_size
    ratios: dict[str, list[float]] = {key: [] for key in (
        "resampled x", "resampled y", "native patch x", "native patch y", "crop patch x", "crop patch y",
        "resampled patch x", "resampled patch y")}
    spacings: dict[str, list[float]] = {"x": [], "y": []}
    seen = 0
    with torch.no_grad():
        for batch in datamodule.val_dataloader():
            full, crop = net(batch["full"]).double(), net(batch["crop"]).double()
            size = tuple(batch["crop"].shape[-2:])
            box, image = batch["crop_box"].double(), batch["image_size"].double()
            in_crop = G.resample_to_crop(full, box, image, size)
            crop_l = second_order_maps(crop, batch["crop_roi"]).numpy()
            native_l = second_order_maps(full, batch["full_roi"]).numpy()
            in_crop_l = second_order_maps(in_crop, batch["crop_roi"]).numpy()
            height_in, width_in = net.processed_size(*full.shape[-2:])
            patch_x, patch_y = patch * full.shape[-1] / width_in, patch * full.shape[-2] / height_in
            for k in range(full.shape[0]):
                if seen == args.instances:
                    break
                seen += 1
                roi, full_roi = batch["crop_roi"][k, 0].numpy() > 0.5, batch["full_roi"][k, 0].numpy() > 0.5
                # the full-view coordinates resample_to_crop samples, as it computes them
                px = np.linspace(float(box[k, 0] * full.shape[-1] / image[k, 0]), float(box[k, 2] * full.shape[-1] / image[k, 0]), size[1])
                py = np.linspace(float(box[k, 1] * full.shape[-2] / image[k, 1]), float(box[k, 3] * full.shape[-2] / image[k, 1]), size[0])
                scale_x, scale_y = 1 / (px[1] - px[0]), 1 / (py[1] - py[0])
                spacings["x"].append(scale_x)
                spacings["y"].append(scale_y)
                ratios["resampled x"].append(_line_ratio(in_crop_l[k, 0], roi, _crossings(px)))
                ratios["resampled y"].append(_line_ratio(in_crop_l[k, 0].T, roi.T, _crossings(py)))
                ratios["native patch x"].append(_line_ratio(native_l[k, 0], full_roi, _near_boundaries(full.shape[-1], patch_x)))
                ratios["native patch y"].append(_line_ratio(native_l[k, 0].T, full_roi.T, _near_boundaries(full.shape[-2], patch_y)))
                ratios["crop patch x"].append(_line_ratio(crop_l[k, 0], roi, _near_boundaries(size[1], patch_x)))
                ratios["crop patch y"].append(_line_ratio(crop_l[k, 0].T, roi.T, _near_boundaries(size[0], patch_y)))
                # the full view's patch boundaries where they land in the crop frame
                on_x = np.abs(px - np.round(px / patch_x) * patch_x) * scale_x <= 1.0
                on_y = np.abs(py - np.round(py / patch_y) * patch_y) * scale_y <= 1.0
                ratios["resampled patch x"].append(_line_ratio(in_crop_l[k, 0], roi, on_x))
                ratios["resampled patch y"].append(_line_ratio(in_crop_l[k, 0].T, roi.T, on_y))
            if seen == args.instances:
                break

    def median(values: list[float]) -> float:
        return float(np.nanmedian(values))

    print(f"{seen} validation instances of {args.world}; teacher {args.teacher.name} ({patch}-px patches, "
          f"{height_in}x{width_in} input, {full.shape[-2]}x{full.shape[-1]} output: a patch is {patch_x:.2f} x "
          f"{patch_y:.2f} output px); torch.get_num_threads() = {torch.get_num_threads()}")
    print(f"resampling into the crop box: crop px per full-view px, x median {median(spacings['x']):.2f} "
          f"[{min(spacings['x']):.2f}, {max(spacings['x']):.2f}], y median {median(spacings['y']):.2f} "
          f"[{min(spacings['y']):.2f}, {max(spacings['y']):.2f}]")
    print("mean L on the lines / mean L elsewhere, in the ROI, median over instances (1 = no pattern):")
    print(f"  full view resampled into the crop box, on its resampling lines: x {median(ratios['resampled x']):.2f}, "
          f"y {median(ratios['resampled y']):.2f}")
    print(f"  the same map, on the full view's patch boundaries:           x {median(ratios['resampled patch x']):.2f}, "
          f"y {median(ratios['resampled patch y']):.2f}")
    print(f"  full view at its native resolution, on patch boundaries:      x {median(ratios['native patch x']):.2f}, "
          f"y {median(ratios['native patch y']):.2f}")
    print(f"  crop view (its own prediction), on patch boundaries:          x {median(ratios['crop patch x']):.2f}, "
          f"y {median(ratios['crop patch y']):.2f}")


if __name__ == "__main__":
    main()
