"""Mirage World's held-out views with their ground truth, on either view.

A *full* entry is a held-out scene seen whole; a *crop* entry is one of its test instances: the
painting, its real twin and its flat control cut with the instance's crop box from the native
render (the same camera and layout, so the twin's crop is the twin seen by the crop's camera), as
the test loop cuts the painting. Images follow the data module's resize rule, ground truth is
resampled bilinearly as disparity, masks nearest-neighbour (labels are not blended).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from mirage_gsd.io import ImageDecodeError, decode_image, image_tensor, load_image, read_json, read_npy
from mirage_gsd.pixels import pixel_box
from mirage_gsd.scenes.annotations import load_scene
from mirage_gsd.scenes.protocol import DEFAULT_SEED, VIEWS
from mirage_gsd.scenes.split import split_scenes
from mirage_gsd.world.views import crop_view, disparity_view

#: what a set holds per entry: images, ground-truth disparity, bool masks
IMAGE_NAMES = ("paint", "twin", "flat")
SET_NAMES = (*IMAGE_NAMES, "paint_disparity", "twin_disparity", "roi", "structure", "objects")


def held_out_scene_keys(world: Path, split_seed: int = DEFAULT_SEED) -> list[str]:
    """The world's test scenes by the released split rule over every scene it rendered (the manifest
    may lack a scene whose ROI fits no crop: :func:`instance_records` then has fewer scenes)."""
    keys = sorted(p.stem for p in (Path(world) / "scenes").glob("*.json"))
    splits = split_scenes(keys, seed=split_seed)
    return [k for k in keys if splits[k] == "test"]


def instance_records(world: Path, split: str = "test", keys: list[str] | None = None) -> list[dict]:
    """The world manifest's instances of ``split`` (only those of ``keys`` when given), in file order."""
    from mirage_gsd.scenes.instances import read_manifest

    manifest = Path(world) / "instances.jsonl"
    if not manifest.is_file():
        raise FileNotFoundError(f"{manifest}: the world has no manifest (run `python -m mirage_gsd demo` once)")
    wanted = None if keys is None else set(keys)
    return [r for r in read_manifest(manifest) if r["split"] == split and (wanted is None or str(r["scene"]) in wanted)]


def _mask_view(mask: np.ndarray, box: list[int] | None, size: tuple[int, int]) -> torch.Tensor:
    if box is not None:
        x1, y1, x2, y2 = box
        mask = mask[y1:y2, x1:x2]
    if mask.shape != tuple(size):
        mask = cv2.resize(mask.astype(np.uint8), (size[1], size[0]), interpolation=cv2.INTER_NEAREST_EXACT)
    return torch.from_numpy(mask > 0)[None]


def _painted_uids(world: Path, key: str) -> list[int]:
    meta = world / "meta" / "scenes" / f"{key}.json"
    if not meta.exists():
        raise FileNotFoundError(f"{meta}: scene meta missing (which objects are painted?)")
    return [int(ill["uid"]) for ill in read_json(meta)["illusions"]]


class _Scene:
    """One held-out scene's native arrays, read once for all its entries."""

    def __init__(self, world: Path, key: str):
        self.key = key
        self.scene = load_scene(world / "scenes" / f"{key}.json")
        self.images = {"paint": load_image(world / "scenes" / f"{key}.png"),
                       "twin": load_image(world / "twins" / f"{key}.png"),
                       "flat": load_image(world / "flat" / f"{key}.png")}
        self.depth = {"paint": read_npy(world / "depth" / "scenes" / f"{key}.npy"),
                      "twin": read_npy(world / "depth" / "twins" / f"{key}.npy")}
        structure_path = world / "masks" / "twins" / f"{key}.png"
        try:
            self.structure = decode_image(structure_path)  # object ids as stored (8- or 16-bit)
        except ImageDecodeError as err:
            raise FileNotFoundError(f"{structure_path}: real-structure mask missing or unreadable ({err.reason})") from None
        self.objects = np.isin(self.structure, _painted_uids(world, key))

    def entry(self, box: list[float] | None, size: tuple[int, int] | None) -> dict[str, torch.Tensor]:
        height, width = self.scene.height, self.scene.width
        pixels = None if box is None else pixel_box(box, width, height, f"{self.key} crop box")
        view = tuple(size) if size is not None else (height, width) if box is None else (pixels[3] - pixels[1],
                                                                                          pixels[2] - pixels[0])
        out = {name: image_tensor(crop_view(self.images[name], pixels, view)) for name in IMAGE_NAMES}
        out["paint_disparity"] = torch.from_numpy(disparity_view(self.depth["paint"], pixels, view))[None]
        out["twin_disparity"] = torch.from_numpy(disparity_view(self.depth["twin"], pixels, view))[None]
        out["roi"] = torch.from_numpy(self.scene.roi_mask(pixels, view)).bool()[None]
        out["structure"] = _mask_view(self.structure, pixels, view)
        out["objects"] = _mask_view(self.objects, pixels, view)
        return out


def load_world_views(world: Path, size: tuple[int, int] | None = None, view: str = "full",
                     keys: list[str] | None = None, records: list[dict] | None = None) -> dict:
    """The held-out views of ``world`` with their ground truth (module docstring).

    ``view="full"``: one entry per scene of ``keys`` (default :func:`held_out_scene_keys`);
    ``view="crop"``: one per instance of ``records`` (default the manifest's test instances of
    ``keys``). ``size`` (h, w) is the views' (the data module's ``full_size`` / ``crop_size``);
    ``None`` keeps native pixels. Returns images (B, 3, h, w), ``paint_disparity`` (the painting's
    = the flat control's truth) and ``twin_disparity`` (B, 1, h, w), bool ``roi``, ``structure`` (the
    twin's real structure) and ``objects`` (its painted objects) (B, 1, h, w), their depths, and
    ``keys`` (entry ids), ``scenes`` (each entry's scene: the unit intervals resample) and ``view``.
    """
    if view not in VIEWS:
        raise ValueError(f"view must be one of {', '.join(VIEWS)}, got {view!r}")
    world = Path(world)
    if view == "full":
        keys = keys if keys is not None else held_out_scene_keys(world)
        wanted = [(key, key, None) for key in keys]
    else:
        records = records if records is not None else instance_records(world, "test", keys)
        wanted = [(str(r["id"]), str(r["scene"]), list(r["crop_box"])) for r in records]
    if not wanted:
        raise FileNotFoundError(f"{world}: no held-out {view} view (scenes/*.json, instances.jsonl)")
    out: dict[str, list] = {name: [] for name in SET_NAMES}
    scene = None
    for _, key, box in wanted:
        if scene is None or scene.key != key:
            scene = _Scene(world, key)
        for name, value in scene.entry(box, size).items():
            out[name].append(value)
    stacked = {name: torch.stack(values) for name, values in out.items()}
    stacked["paint_depth"] = 1.0 / stacked["paint_disparity"]
    stacked["twin_depth"] = 1.0 / stacked["twin_disparity"]
    stacked["keys"] = [entry for entry, _, _ in wanted]
    stacked["scenes"] = [key for _, key, _ in wanted]
    stacked["view"] = view
    return stacked


def reference_predictions(data: dict) -> dict[str, dict[str, torch.Tensor]]:
    """The two reference "models" as disparity per image: a perfect one and the no-object oracle
    (the flat control's ground truth on every image: the scene as if no object were there)."""
    flat = data["paint_disparity"]
    return {"ground_truth": {"paint": flat, "twin": data["twin_disparity"], "flat": flat},
            "no_object_oracle": {"paint": flat, "twin": flat, "flat": flat}}
