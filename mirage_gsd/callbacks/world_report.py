"""Ground-truth checks on Mirage World's held-out scenes: what no real benchmark can measure.

For every test scene the world has the painted image, its real twin (same camera, the object
real) and its flat control (the painting removed), all with ground-truth depth, rendered at a
native size at least twice the model's views (:mod:`mirage_gsd.world.views` cuts the views).
Each model (teacher, student, and two references computed from the ground truth: a perfect
model and a no-object oracle that predicts the flat control's depth everywhere) gets:

- ``roi_energy`` / ``twin_energy`` / ``flat_energy``: second-order energy inside the painted ROI,
  ``mean_ROI L(z)`` with ``z`` the prediction normalized by its own background median / mean
  absolute deviation, on the painting, its real twin and its flat control; ``twin_ratio`` and
  ``flat_ratio`` are painting / twin and painting / flat (the paper's control study); the
  ``*_interior`` energies use the ROI eroded by 2 px, away from the border band;
- ``roi_gt_absrel``: AbsRel inside the painted ROI against the true plane, disparity aligned by
  least squares off the ROI (Marigold's protocol; a hallucination cannot bend the fit);
- ``object_absrel``: AbsRel on the twin's painted-object pixels only, aligned off all real
  structure (whole-structure AbsRel was diluted: the no-object oracle scored like the teacher);
- ``relief_gain`` / ``relief_corr``: relief recovery on the twins: true relief = twin disparity
  minus flat-control disparity, predicted relief = the aligned twin prediction minus the same;
  gain = least-squares slope through the origin, pooled over the pixels of the ROI and the
  painted objects (1 for a perfect model, 0 for the no-object oracle), and the correlation;
- selectivity = (1 - student/teacher energy on paintings) - (the same on twins), in pp, on the
  ROI and on its interior.
Every figure carries a 95% percentile bootstrap interval over scenes (scenes resampled with
replacement, the same draws for every model, so selectivity's interval is paired).

:class:`WorldGroundTruth` (a test-loop callback) adds the DCS/CCS reference rows: the ground
truth, the ground truth with each ROI replaced by its plane (the flat answer), teacher and
student, on the test loop's own views, with intervals over scenes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch import Callback
from lightning.pytorch.utilities import rank_zero_only

from mirage_gsd import geometry as G
from mirage_gsd.io import ImageDecodeError, decode_image, image_tensor, load_image, read_json, read_npy
from mirage_gsd.metrics.functional import aggregate_dcs_ccs, instance_dcs_ccs
from mirage_gsd.metrics.functional.depth import align_least_squares, apply_scale_shift, depth_metrics
from mirage_gsd.metrics.functional.selectivity import roi_energy
from mirage_gsd.scenes.annotations import load_scene
from mirage_gsd.scenes.protocol import DEFAULT_SEED
from mirage_gsd.scenes.split import split_scenes
from mirage_gsd.world.views import crop_view, disparity_view

WORLD_KEYS = ("roi_energy", "flat_energy", "twin_energy", "flat_ratio", "roi_gt_absrel", "real_absrel")
#: figures of :func:`evaluate_world`, each with a bootstrap interval
FIGURES = ("roi_energy", "twin_energy", "flat_energy", "roi_energy_interior", "twin_energy_interior", "twin_ratio",
           "flat_ratio", "roi_gt_absrel", "real_absrel", "object_absrel", "relief_gain", "relief_corr")
REFERENCES = ("ground_truth", "no_object_oracle")
INTERIOR_PX = 2  # the ROI's border band left out of the interior figures
OFF_STRUCTURE_PX = 2  # alignment pixels keep this far from real structure (views mix across edges)
BOOTSTRAP_DRAWS = 1000


def held_out_scene_keys(world: Path, split_seed: int = DEFAULT_SEED) -> list[str]:
    keys = sorted(p.stem for p in (Path(world) / "scenes").glob("*.json"))
    splits = split_scenes(keys, seed=split_seed)
    return [k for k in keys if splits[k] == "test"]


def _image_view(path: Path, size: tuple[int, int] | None) -> torch.Tensor:
    image = load_image(path)
    image = image if size is None else crop_view(image, None, size)
    return image_tensor(image)


def _mask_view(mask: np.ndarray, size: tuple[int, int] | None) -> torch.Tensor:
    if size is not None and mask.shape != tuple(size):
        mask = cv2.resize(mask.astype(np.uint8), (size[1], size[0]), interpolation=cv2.INTER_NEAREST_EXACT)
    return torch.from_numpy(mask > 0)[None]


def _painted_uids(world: Path, key: str) -> list[int]:
    meta = world / "meta" / "scenes" / f"{key}.json"
    if not meta.exists():
        raise FileNotFoundError(f"{meta}: scene meta missing (which objects are painted?)")
    return [int(ill["uid"]) for ill in read_json(meta)["illusions"]]


def load_world_test_set(world: Path, keys: list[str] | None = None, size: tuple[int, int] | None = None) -> dict:
    """Views of the held-out scenes: painted / twin / flat images (B, 3, h, w), ground-truth depth and
    disparity of the painting (= flat control) and the twin (B, 1, h, w), and bool masks (B, 1, h, w):
    ``roi``, ``structure`` (all real structure of the twin), ``objects`` (the twin's painted objects).

    ``size`` (h, w): the view size (the data module's ``full_size``); ``None`` keeps the native render.
    Images are resized like the data module's, ground truth bilinearly as disparity.
    """
    world = Path(world)
    keys = keys if keys is not None else held_out_scene_keys(world)
    if not keys:
        raise FileNotFoundError(f"{world}: no held-out test scene (scenes/*.json)")
    names = ("paint", "twin", "flat", "paint_disparity", "twin_disparity", "roi", "structure", "objects")
    out: dict[str, list] = {k: [] for k in names}
    for key in keys:
        scene = load_scene(world / "scenes" / f"{key}.json")
        view = size or (scene.height, scene.width)
        out["paint"].append(_image_view(world / "scenes" / f"{key}.png", size))
        out["twin"].append(_image_view(world / "twins" / f"{key}.png", size))
        out["flat"].append(_image_view(world / "flat" / f"{key}.png", size))
        for name, folder in (("paint_disparity", "scenes"), ("twin_disparity", "twins")):
            depth = read_npy(world / "depth" / folder / f"{key}.npy")
            out[name].append(torch.from_numpy(disparity_view(depth, None, view))[None])
        out["roi"].append(torch.from_numpy(scene.roi_mask(None, view)).bool()[None])
        structure_path = world / "masks" / "twins" / f"{key}.png"
        try:
            structure = decode_image(structure_path)  # object ids as stored (8- or 16-bit)
        except ImageDecodeError as err:
            raise FileNotFoundError(f"{structure_path}: real-structure mask missing or unreadable ({err.reason})") from None
        out["structure"].append(_mask_view(structure, size))
        out["objects"].append(_mask_view(np.isin(structure, _painted_uids(world, key)), size))
    stacked = {k: torch.stack(v) for k, v in out.items()}
    stacked["paint_depth"] = 1.0 / stacked["paint_disparity"]
    stacked["twin_depth"] = 1.0 / stacked["twin_disparity"]
    stacked["keys"] = keys
    return stacked


def erode(mask: torch.Tensor, px: int) -> torch.Tensor:
    """Bool ``mask`` (B, 1, H, W) eroded by ``px`` pixels (a (2 px + 1)^2 square)."""
    return ~G.binary_dilate(~G.mask_to_bool(mask), 2 * px + 1)


def reference_predictions(data: dict) -> dict[str, dict[str, torch.Tensor]]:
    """The two reference "models" as disparity per view: a perfect one and the no-object oracle
    (the flat control's ground truth on every view: the scene as if no object were there)."""
    flat = data["paint_disparity"]
    return {"ground_truth": {"paint": flat, "twin": data["twin_disparity"], "flat": flat},
            "no_object_oracle": {"paint": flat, "twin": flat, "flat": flat}}


def _off_structure(data: dict) -> torch.Tensor:
    real = data["structure"] | data["objects"] | data["roi"]
    return ~G.binary_dilate(real, 2 * OFF_STRUCTURE_PX + 1)


def scene_statistics(preds: dict[str, torch.Tensor], data: dict) -> dict[str, np.ndarray]:
    """Per-scene values (N,) float64 from one model's disparity ``preds[view]`` (B, 1, H, W)."""
    roi = data["roi"]
    interior = erode(roi, INTERIOR_PX) & roi
    valid = torch.ones_like(roi)
    stats = {
        "e_paint": roi_energy(preds["paint"], roi), "e_twin": roi_energy(preds["twin"], roi),
        "e_flat": roi_energy(preds["flat"], roi), "e_paint_in": roi_energy(preds["paint"], interior),
        "e_twin_in": roi_energy(preds["twin"], interior),
    }
    stats["roi_gt_absrel"] = depth_metrics(preds["paint"], data["paint_depth"], valid, roi=roi,
                                           alignment="lsq_disparity", fit_mask=~roi)["absrel_roi"]
    stats["real_absrel"] = depth_metrics(preds["twin"], data["twin_depth"], valid, roi=data["structure"],
                                         alignment="lsq_disparity")["absrel_roi"]
    off = _off_structure(data)
    stats["object_absrel"] = depth_metrics(preds["twin"], data["twin_depth"], valid, roi=data["objects"],
                                           alignment="lsq_disparity", fit_mask=off)["absrel_roi"]
    # relief over the flat ground: aligned twin prediction minus the flat control's true disparity
    twin = preds["twin"].double()
    scale, shift = align_least_squares(twin, data["twin_disparity"].double(), off)
    flat_truth = data["paint_disparity"].double()
    predicted = apply_scale_shift(twin, scale, shift) - flat_truth
    true = data["twin_disparity"].double() - flat_truth
    where = (roi | data["objects"]).double()
    for name, value in (("s_pt", predicted * true), ("s_tt", true * true), ("s_pp", predicted * predicted),
                        ("s_p", predicted), ("s_t", true), ("s_n", torch.ones_like(true))):
        stats[name] = (value * where).flatten(1).sum(1)
    return {k: v.double().numpy() for k, v in stats.items()}


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def figures(stats: dict[str, np.ndarray], index: np.ndarray) -> dict[str, float]:
    """The report's figures from the scenes ``index`` (a bootstrap draw or all of them)."""
    mean = {k: float(np.nanmean(v[index])) if len(index) else float("nan") for k, v in stats.items()}
    total = {k: float(stats[k][index].sum()) for k in ("s_pt", "s_tt", "s_pp", "s_p", "s_t", "s_n")}
    n = max(total["s_n"], 1.0)
    cov = total["s_pt"] / n - total["s_p"] * total["s_t"] / n**2
    var_p, var_t = total["s_pp"] / n - (total["s_p"] / n) ** 2, total["s_tt"] / n - (total["s_t"] / n) ** 2
    corr = cov / math.sqrt(var_p * var_t) if var_p > 1e-18 and var_t > 1e-18 else float("nan")
    return {
        "roi_energy": mean["e_paint"], "twin_energy": mean["e_twin"], "flat_energy": mean["e_flat"],
        "roi_energy_interior": mean["e_paint_in"], "twin_energy_interior": mean["e_twin_in"],
        "twin_ratio": _ratio(mean["e_paint"], mean["e_twin"]), "flat_ratio": _ratio(mean["e_paint"], mean["e_flat"]),
        "roi_gt_absrel": mean["roi_gt_absrel"], "real_absrel": mean["real_absrel"],
        "object_absrel": mean["object_absrel"], "relief_gain": _ratio(total["s_pt"], total["s_tt"]), "relief_corr": corr,
    }


def _drop(student: float, teacher: float) -> float:
    return 100.0 * (1.0 - student / teacher) if teacher > 0 else float("nan")


def selectivity_figures(student: dict, teacher: dict) -> dict[str, float]:
    """Energy drops (percent) on paintings and twins and their difference (pp), ROI and interior."""
    out = {"paint_energy_drop_pct": _drop(student["roi_energy"], teacher["roi_energy"]),
           "twin_energy_drop_pct": _drop(student["twin_energy"], teacher["twin_energy"])}
    out["selectivity_pp"] = out["paint_energy_drop_pct"] - out["twin_energy_drop_pct"]
    if "roi_energy_interior" in teacher:
        out["paint_interior_drop_pct"] = _drop(student["roi_energy_interior"], teacher["roi_energy_interior"])
        out["twin_interior_drop_pct"] = _drop(student["twin_energy_interior"], teacher["twin_energy_interior"])
        out["selectivity_interior_pp"] = out["paint_interior_drop_pct"] - out["twin_interior_drop_pct"]
    return out


def _interval(samples: list[float]) -> list[float]:
    values = np.asarray(samples, dtype=np.float64)
    values = values[np.isfinite(values)]
    if not len(values):
        return [float("nan"), float("nan")]
    low, high = np.percentile(values, [2.5, 97.5])
    return [float(low), float(high)]


def bootstrap(stats: dict[str, dict[str, np.ndarray]], draws: int = BOOTSTRAP_DRAWS, seed: int = 0,
              pair: tuple[str, str] | None = ("student", "teacher")) -> dict:
    """Figures and 95% intervals for every model's per-scene ``stats``; the same scene draws for all.

    With both names of ``pair`` present, adds ``"selectivity"`` (student, teacher) with intervals."""
    names = list(stats)
    n = len(next(iter(stats[names[0]].values())))
    rng = np.random.default_rng(seed)
    draws_index = [rng.integers(0, n, n) for _ in range(draws)]
    everything = np.arange(n)
    report: dict = {}
    per_draw = {name: [figures(stats[name], index) for index in draws_index] for name in names}
    for name in names:
        values = figures(stats[name], everything)
        values["ci95"] = {k: _interval([d[k] for d in per_draw[name]]) for k in FIGURES}
        values["n"] = n
        report[name] = values
    if pair is not None and all(p in stats for p in pair):
        student, teacher = pair
        sel = selectivity_figures(report[student], report[teacher])
        samples = [selectivity_figures(s, t) for s, t in zip(per_draw[student], per_draw[teacher], strict=True)]
        sel["ci95"] = {k: _interval([d[k] for d in samples]) for k in sel}
        report["selectivity"] = sel
    return report


@torch.no_grad()
def _predict(net, images: torch.Tensor, batch_size: int) -> torch.Tensor:
    return torch.cat([net(images[i : i + batch_size]) for i in range(0, len(images), batch_size)])


def _to_disparity(prediction: torch.Tensor, output: str) -> torch.Tensor:
    return 1.0 / prediction.clamp_min(1e-3) if output == "depth" else prediction


@torch.no_grad()
def evaluate_world(models: dict, data: dict, batch_size: int = 16, predictions: dict | None = None,
                   references: bool = True, draws: int = BOOTSTRAP_DRAWS, seed: int = 0) -> dict:
    """Ground-truth report for each ``name -> (net, output)`` model on :func:`load_world_test_set` data.

    ``references`` adds the perfect model and the no-object oracle as rows. Pass a dict as
    ``predictions`` to get each model's disparity maps back (``name -> view -> (B, 1, H, W)``).
    Returns ``name -> figures`` (with ``"ci95"`` and ``"n"``), plus ``"selectivity"`` when a
    ``teacher`` and a ``student`` are among the models.
    """
    stats = {}
    for name, (net, output) in models.items():
        device = next(iter(net.parameters()), torch.zeros(())).device
        preds = {
            view: _to_disparity(_predict(net, data[view].to(device), batch_size).cpu().float(), output)
            for view in ("paint", "twin", "flat")
        }
        if predictions is not None:
            predictions[name] = preds
        stats[name] = scene_statistics(preds, data)
    if references:
        for name, preds in reference_predictions(data).items():
            stats[name] = scene_statistics(preds, data)
    return bootstrap(stats, draws, seed)


def selectivity(report: dict, student: str = "student", teacher: str = "teacher") -> dict[str, float]:
    """Energy drops on paintings and on twins (percent) and their difference (percentage points)."""
    return selectivity_figures(report[student], report[teacher])


# --- DCS / CCS reference rows ----------------------------------------------------------------


def plane_filled(disparity: torch.Tensor, roi: torch.Tensor, surfaces: torch.Tensor, px: int = INTERIOR_PX) -> torch.Tensor:
    """``disparity`` (B, 1, H, W) with each surface's ROI pixels replaced by its least-squares plane.

    ``surfaces`` (B, J, H, W): one mask per illusion surface (the data module's ``*_instances``).
    The plane ``a x + b y + c`` is fitted on the surface's ROI eroded by ``px`` (its border pixels
    mix the neighbours in), or on all of it when the interior has fewer than 8 pixels, and fills
    the ROI and a 1-px margin: the flat answer a perfect de-hallucination would give.
    """
    out = disparity.double().clone()
    height, width = disparity.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                            indexing="ij")
    design = torch.stack([xs.flatten(), ys.flatten(), torch.ones(height * width, dtype=torch.float64)], 1)
    roi = G.mask_to_bool(roi)
    for b in range(disparity.shape[0]):
        for j in range(surfaces.shape[1]):
            region = (surfaces[b, j : j + 1, None] > 0.5) & roi[b : b + 1]
            if int(region.sum()) < 3:
                continue
            inner = erode(region, px) & region
            fit = inner if int(inner.sum()) >= 8 else region
            rows = fit.flatten()
            coef = torch.linalg.lstsq(design[rows], out[b, 0].flatten()[rows, None]).solution
            plane = (design @ coef).view(height, width)
            # one pixel beyond the ROI too: L's 3x3 stencil at the border then reads the plane only
            out[b, 0] = torch.where(G.binary_dilate(region, 3)[0, 0], plane, out[b, 0])
    return out


@torch.no_grad()
def instance_rows(batches, nets: dict) -> tuple[dict[str, dict[str, list]], list[str]]:
    """Per-instance DCS statistics over test ``batches`` for the ground truth, the ground truth
    with each ROI replaced by its plane, one tilted plane (``crop=None``: the full view's crop) and
    each ``name -> (net, output)``; and the scene keys."""
    rows: dict[str, dict[str, list]] = {}
    scenes: list[str] = []

    def add(name, full, crop, batch):
        full = full.double()
        box, image_size = batch["crop_box"].double(), batch["image_size"].double()
        full_in_crop = G.resample_to_crop(full, box, image_size, tuple(batch["crop"].shape[-2:]))
        crop = full_in_crop if crop is None else crop.double()
        top, mean, valid = instance_dcs_ccs(full_in_crop, crop, batch["crop_roi"])
        entry = rows.setdefault(name, {"top": [], "mean": [], "valid": []})
        entry["top"].append(top), entry["mean"].append(mean), entry["valid"].append(valid)

    for batch in batches:
        if not batch["id"]:
            continue
        scenes += list(batch["scene"])
        if "full_depth" in batch:
            full_gt, crop_gt = 1.0 / batch["full_depth"].clamp_min(1e-3), 1.0 / batch["crop_depth"].clamp_min(1e-3)
            add("ground_truth", full_gt, crop_gt, batch)
            add("ground_truth_plane", plane_filled(full_gt, batch["full_roi"], batch["full_instances"]),
                plane_filled(crop_gt, batch["crop_roi"], batch["crop_instances"]), batch)
        # one tilted plane over the whole view, cropped like a prediction: the metric's own floor
        # (the quantile clamp bends even a plane), whatever the scene
        rows_of_full = torch.arange(batch["full"].shape[-2], dtype=torch.float64)
        tilted = (1.0 + 0.01 * rows_of_full).view(1, 1, -1, 1).expand(len(batch["id"]), 1, -1, batch["full"].shape[-1])
        add("tilted_plane", tilted, None, batch)
        for name, (net, output) in nets.items():
            device = next(iter(net.parameters()), torch.zeros(())).device
            full = _to_disparity(net(batch["full"].to(device)).cpu().float(), output)
            crop = _to_disparity(net(batch["crop"].to(device)).cpu().float(), output)
            add(name, full, crop, batch)
    return rows, scenes


def dcs_rows(rows: dict[str, dict[str, list]], scenes: list[str], draws: int = BOOTSTRAP_DRAWS, seed: int = 0) -> dict:
    """DCS/CCS per row name with 95% intervals over scenes (instances resampled by scene)."""
    keys = sorted(set(scenes))
    scene_of = np.array([keys.index(s) for s in scenes])
    rng = np.random.default_rng(seed)
    picks = [rng.integers(0, len(keys), len(keys)) for _ in range(draws)]
    members = [np.nonzero(scene_of == k)[0] for k in range(len(keys))]
    out = {}
    for name, entry in rows.items():
        top, mean, valid = (torch.cat(entry[k]) for k in ("top", "mean", "valid"))
        scores = {k: float(v) for k, v in aggregate_dcs_ccs(top, mean, valid).items()}
        samples = []
        for pick in picks:
            index = torch.from_numpy(np.concatenate([members[k] for k in pick]))
            result = aggregate_dcs_ccs(top[index], mean[index], valid[index])
            samples.append({k: float(result[k]) for k in ("dcs", "ccs")})
        scores["ci95"] = {k: _interval([s[k] for s in samples]) for k in ("dcs", "ccs")}
        scores["scenes"] = len(keys)
        out[name] = scores
    return out


def write_truth_predictions(records, folder: Path, size: tuple[int, int], plane: bool = False,
                            on_saved=None) -> int:
    """Ground-truth disparity of ``records`` in the score layout (``full/<scene>.npy``,
    ``crop/<id>.npy``, float32 at ``size``), the views made as the data module makes them; with
    ``plane`` each ROI holds its plane (:func:`plane_filled`). Files already there are kept
    (the probe's cache). Returns how many files were written; ``on_saved(count)`` hears each."""
    from mirage_gsd.scenes.views import DepthPattern, ViewRenderer

    folder = Path(folder)
    (folder / "full").mkdir(parents=True, exist_ok=True)
    (folder / "crop").mkdir(parents=True, exist_ok=True)
    views, depth_for, written = ViewRenderer(size, size), DepthPattern(), 0
    for record in records:
        targets = {"full": folder / "full" / f"{record['scene']}.npy", "crop": folder / "crop" / f"{record['id']}.npy"}
        if all(path.exists() for path in targets.values()):
            continue
        image_path = Path(record["image_path"])
        depth_path = depth_for(image_path)
        if depth_path is None:
            raise FileNotFoundError(f"{image_path}: no ground-truth depth beside it (is the manifest a Mirage World's?)")
        scene = load_scene(record["annotation_path"])
        item = views.render(load_image(image_path), record["crop_box"], scene, item_id=record["id"],
                            scene_key=record["scene"], depth=read_npy(depth_path))
        missing = [(view, path) for view, path in targets.items() if not path.exists()]
        for view, path in missing:
            truth = 1.0 / item[f"{view}_depth"][None].clamp_min(1e-3).double()
            if plane:
                truth = plane_filled(truth, item[f"{view}_roi"][None], item[f"{view}_instances"][None])
            np.save(path, truth[0, 0].float().numpy())
        written += len(missing)
        if on_saved is not None:
            on_saved(len(missing))
    return written


def test_view_size(trainer) -> tuple[int, int] | None:
    """The (h, w) of the trainer's data module's evaluation views (its ``ViewRenderer``), so world
    figures are made at the test loop's size; ``None`` (the native render) without a data module."""
    views = getattr(getattr(trainer, "datamodule", None), "eval_views", None)
    return tuple(views.full_size) if views is not None else None


class WorldGroundTruth(Callback):
    """At the end of ``test``, add Mirage World's ground-truth report and the DCS/CCS reference rows.

    Attach in a config: ``trainer.callbacks: [{class_path: mirage_gsd.callbacks.world_report.WorldGroundTruth,
    init_args: {world: data/world}}]``. Writes ``mirage_world_test.json`` beside the test table.
    The views are the data module's (``full_size``) so every figure is at the test loop's size.
    """

    def __init__(self, world: str, batch_size: int = 16, limit: int | None = None, draws: int = BOOTSTRAP_DRAWS):
        self.world = Path(world)
        self.batch_size = batch_size
        self.limit = limit
        self.draws = draws
        self.report: dict | None = None

    def on_test_end(self, trainer, pl_module) -> None:
        # after the module's own epoch end, so its DCS/CCS table is there to join
        keys = held_out_scene_keys(self.world)[: self.limit]
        datamodule = getattr(trainer, "datamodule", None)
        data = load_world_test_set(self.world, keys, test_view_size(trainer))
        output = pl_module.student.output
        # with model.mask the student is the gated one, as in the module's own test table
        student = pl_module.evaluated_student() if hasattr(pl_module, "evaluated_student") else pl_module.student
        nets = {"teacher": (pl_module.teacher, output), "student": (student, output)}
        predictions: dict = {}
        report = evaluate_world(nets, data, self.batch_size, predictions, draws=self.draws)
        if datamodule is not None:
            rows, scenes = instance_rows(datamodule.test_dataloader(), nets)
            report["reference_rows"] = dcs_rows(rows, scenes, self.draws)
        table = getattr(pl_module, "last_results", {}).get("test")
        if table is not None:
            report["mirage"] = table
        report["view_size"] = list(data["paint"].shape[-2:])
        self.report = report
        self._write(trainer, report, data, predictions)
        print_world_table(report)

    @rank_zero_only
    def _write(self, trainer, report: dict, data: dict, predictions: dict) -> None:
        folder = Path(trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "mirage_world_test.json").write_text(json.dumps(report, indent=1))
        plot_world_examples(data, predictions, folder / "mirage_world_examples.png")


def plot_world_examples(data: dict, predictions: dict, out_png: Path, count: int = 4) -> Path:
    """Painting and twin rows: input, teacher and student disparity, their second-order maps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    count = min(count, len(data["keys"]))
    columns = ["input", "teacher", "student", "teacher L", "student L"]
    fig, axes = plt.subplots(2 * count, len(columns), figsize=(2.6 * len(columns), 2.0 * 2 * count), squeeze=False)
    for i in range(count):
        roi = data["roi"][i, 0].numpy()
        for r, view in enumerate(("paint", "twin")):
            row = axes[2 * i + r]
            teacher, student = predictions["teacher"][view][i : i + 1], predictions["student"][view][i : i + 1]
            low, high = float(teacher.quantile(0.01)), float(teacher.quantile(0.99))
            # second-order maps on the teacher's background scale, one colour range per row
            z = [(p - p.median()) / (p - p.median()).abs().mean().clamp_min(1e-6) for p in (teacher, student)]
            response = [G.second_order(v)[0, 0].numpy() for v in z]
            vmax = float(np.quantile(response[0], 0.995)) or 1.0
            row[0].imshow(data[view][i].permute(1, 2, 0).numpy())
            row[0].contour(roi, levels=[0.5], colors="yellow", linewidths=0.8)
            row[1].imshow(teacher[0, 0].numpy(), cmap="Spectral_r", vmin=low, vmax=high)
            row[2].imshow(student[0, 0].numpy(), cmap="Spectral_r", vmin=low, vmax=high)
            row[3].imshow(response[0], cmap="magma", vmin=0, vmax=vmax)
            row[4].imshow(response[1], cmap="magma", vmin=0, vmax=vmax)
            row[0].set_ylabel(f"{data['keys'][i]} {'painting' if view == 'paint' else 'real twin'}", fontsize=8)
    for ax, title in zip(axes[0], columns, strict=True):
        ax.set_title(title, fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return Path(out_png)


# --- the printed tables (80 columns) ----------------------------------------------------------

#: (key, label, scale, decimals) of the ground-truth table's rows; energies shown x1e3
_WORLD_ROWS = (
    ("roi_energy", "ROI energy x1e-3, paintings", 1e3, 2),
    ("twin_energy", "  ... real twins", 1e3, 2),
    ("flat_energy", "  ... flat ground", 1e3, 2),
    ("twin_ratio", "painting / twin energy", 1, 2),
    ("flat_ratio", "painting / flat energy", 1, 2),
    ("roi_gt_absrel", "ROI AbsRel vs true plane", 1, 3),
    ("object_absrel", "AbsRel on twin objects", 1, 3),
    ("relief_gain", "relief gain (twins)", 1, 2),
    ("relief_corr", "relief correlation", 1, 2),
)
_LABEL, _CELL = 27, 18


def _cell(value: float, interval, scale: float = 1.0, decimals: int = 2) -> str:
    """``"11.44 [10.1,12.9]"``: a value and its 95% interval in at most 18 characters."""
    if value is None or not math.isfinite(value):
        return "-"
    low, high = interval or (float("nan"), float("nan"))
    text = f"{value * scale:.{decimals}f}"
    if math.isfinite(low) and math.isfinite(high):
        text += f" [{low * scale:.{max(decimals - 1, 1)}f},{high * scale:.{max(decimals - 1, 1)}f}]"
    return text


def _change(student: float, teacher: float) -> str:
    from mirage_gsd.console import format_change, relative_change

    return format_change(relative_change(student, teacher))


def world_table_lines(report: dict) -> list[str]:
    """The report as lines of at most 80 characters: DCS/CCS reference rows, then ground truth."""
    from mirage_gsd.console import SCALE, score_label

    lines = []
    rows = report.get("reference_rows")
    if rows:
        n = next(iter(rows.values()))["scenes"]
        size = "x".join(str(v) for v in report.get("view_size", []))
        lines.append(f"DCS / CCS on {n} held-out scenes ({size} views), 95% intervals over scenes")
        lines.append(f"{'':<{_LABEL}} {'DCS':>{_CELL}} {score_label('ccs'):>{_CELL}}")
        labels = {"tilted_plane": "a tilted plane (the floor)", "ground_truth": "ground truth",
                  "ground_truth_plane": "ground truth, ROI = plane", "teacher": "teacher", "student": "student"}
        for name in labels:
            if name in rows:
                r = rows[name]
                lines.append(f"{labels[name]:<{_LABEL}} {_cell(r['dcs'], r['ci95']['dcs']):>{_CELL}} "
                             f"{_cell(r['ccs'], r['ci95']['ccs'], SCALE):>{_CELL}}")
        lines.append("")
    n = report["teacher"]["n"]
    lines.append(f"Ground truth on {n} held-out paintings, their real twins and flat controls")
    lines.append(f"{'':<{_LABEL}} {'teacher':>{_CELL}} {'student':>{_CELL}} {'change':>8}")
    teacher, student = report["teacher"], report.get("student")
    for key, label, scale, decimals in _WORLD_ROWS:
        cells = [_cell(teacher[key], teacher["ci95"].get(key), scale, decimals)]
        cells.append(_cell(student[key], student["ci95"].get(key), scale, decimals) if student else "-")
        change = _change(student[key], teacher[key]) if student else "-"
        lines.append(f"{label:<{_LABEL}} {cells[0]:>{_CELL}} {cells[1]:>{_CELL}} {change:>8}")
    truth, oracle = report.get("ground_truth"), report.get("no_object_oracle")
    if truth and oracle:
        lines.append(f"  no-object oracle: AbsRel on twin objects "
                     f"{_cell(oracle['object_absrel'], oracle['ci95']['object_absrel'], 1, 3)}, "
                     f"relief gain {oracle['relief_gain']:.2f}")
        lines.append(f"  perfect model: AbsRel on twin objects {truth['object_absrel']:.3f}, "
                     f"relief gain {truth['relief_gain']:.2f}")
    sel = report.get("selectivity")
    if sel:
        ci = sel["ci95"]
        lines.append(f"selectivity (paint drop - twin drop): ROI {sel['paint_energy_drop_pct']:+.1f}% - "
                     f"{sel['twin_energy_drop_pct']:+.1f}% = {sel['selectivity_pp']:+.1f} pp "
                     f"[{ci['selectivity_pp'][0]:+.1f},{ci['selectivity_pp'][1]:+.1f}]")
        lines.append(f"  interior (ROI eroded {INTERIOR_PX} px): {sel['paint_interior_drop_pct']:+.1f}% - "
                     f"{sel['twin_interior_drop_pct']:+.1f}% = {sel['selectivity_interior_pp']:+.1f} pp "
                     f"[{ci['selectivity_interior_pp'][0]:+.1f},{ci['selectivity_interior_pp'][1]:+.1f}]")
    return lines


def print_world_table(report: dict) -> None:
    """:func:`world_table_lines` on the console (the test loop has printed its DCS/CCS table)."""
    from rich.console import Console

    console = Console()
    for line in world_table_lines(report):
        console.print(line, highlight=False, markup=False, soft_wrap=True)
