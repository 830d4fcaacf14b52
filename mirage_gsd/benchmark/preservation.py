"""Preservation benchmarks: does a tamed model still see ordinary depth as well as before?

Each benchmark reads a local folder in its published layout (nothing is downloaded), is a
``torch.utils.data.Dataset`` of dicts of tensors, and hands out a torchmetrics ``Metric`` whose
``update(prediction, batch)`` takes a model's raw prediction and the batch it was made from,
so the same object serves :meth:`PreservationBenchmark.evaluate` and a Lightning test loop::

    bench = DA2K("/data/DA-2K")
    metric = bench.metric(output="disparity")
    for batch in bench.dataloader():
        metric.update(model(batch["image"]), batch)
    metric.compute()  # {"accuracy": tensor(...)}

Predictions may come at any resolution: ``(B, 1, h, w)`` or ``(B, h, w)``; they are resized
bilinearly to the ground truth's resolution before scoring. ``output`` says what a model
predicts: ``"disparity"`` (larger = closer: Depth Anything) or ``"depth"`` (smaller = closer).
Images are ``(3, H, W)`` float in [0, 1] RGB (:func:`mirage_gsd.io.load_image`). Images differ
in size inside these data sets, so the default batch size is 1.

Layouts (as published, as far as known; every assumption is written in the class docstring):

* :class:`DA2K`: ``annotations.json`` + images (Depth Anything V2's DA-2K).
* :class:`DIW`: Depth in the Wild's ``DIW_test.csv`` (two lines a record) + images.
* :class:`DepthFolder`: ``rgb/<name>.png|jpg`` + ``depth/<name>.png|npy`` (NYUv2 / KITTI style).
* :class:`IllusionDisparity`: ``images/``, ``disparity/``, ``masks/`` (the 3DVI protocol).

In the Lightning test loop, :class:`mirage_gsd.callbacks.preservation.PreservationCallback` runs the
student and the teacher of a :class:`mirage_gsd.gsd.module.GSDModule` on benchmarks built from specs
by :func:`build_benchmark`
(``{name: da2k, root: /data/DA-2K}``) and adds them to the test table, so one ``test`` reports
the 3D-Mirage scores and what the taming cost elsewhere.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, default_collate
from torchmetrics import Metric

from mirage_gsd.io import IMAGE_SUFFIXES, image_tensor, load_binary_mask, load_image, load_map, read_json, read_text
from mirage_gsd.metrics.functional.preservation import OUTPUTS, check_output, ordinal_correct
from mirage_gsd.metrics.preservation import GroundTruthMetric, OrdinalPairMetric

__all__ = [
    "BENCHMARKS",
    "DA2K",
    "DIW",
    "DepthFolder",
    "EVAL_CROPS",
    "OUTPUTS",
    "GroundTruthMetric",
    "IllusionDisparity",
    "OrdinalPairMetric",
    "PreservationBenchmark",
    "build_benchmark",
    "ordinal_correct",
    "readable_batches",
]

PathLike = str | os.PathLike
DISPARITY_SUFFIXES = (".npy", ".pfm", ".png", ".tif", ".tiff")

# Evaluation crops as fractions (top, bottom, left, right) of the ground truth's height / width.
EVAL_CROPS = {
    "eigen_nyu": (45 / 480, 471 / 480, 41 / 640, 601 / 640),  # rows 45:471, cols 41:601 at 480x640
    "garg_kitti": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen_kitti": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}


# --------------------------------------------------------------------------- shared helpers
def _image_tensor(path: Path) -> Tensor:
    return image_tensor(load_image(path))


def _find_with_stem(folder: Path, stem: str, suffixes: tuple[str, ...]) -> Path | None:
    for suffix in suffixes:
        for candidate in (folder / f"{stem}{suffix}", folder / f"{stem}{suffix.upper()}"):
            if candidate.is_file():
                return candidate
    return None


def _require_folder(path: Path) -> Path:
    if not path.is_dir():
        raise ValueError(f"{path}: no such folder")
    return path


def _list_images(folder: Path) -> list[Path]:
    images = sorted(p for p in _require_folder(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise ValueError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return images


def _check_same_size(image: Tensor, other: np.ndarray, image_path: Path, other_path: Path) -> None:
    if tuple(image.shape[-2:]) != tuple(other.shape):
        raise ValueError(
            f"{other_path}: size {other.shape[0]}x{other.shape[1]} differs from its image "
            f"{image_path} ({image.shape[-2]}x{image.shape[-1]})"
        )


# --------------------------------------------------------------------------- base
class PreservationBenchmark(Dataset):
    """Base: a map-style data set of dicts with a matching :meth:`metric`."""

    def metric(self, output: str = "disparity", **kwargs) -> Metric:
        raise NotImplementedError

    def dataloader(self, batch_size: int = 1, num_workers: int = 0, **kwargs) -> DataLoader:
        """A plain ``DataLoader`` in file order (batch size 1: image sizes differ)."""
        return DataLoader(self, batch_size=batch_size, shuffle=False, num_workers=num_workers, **kwargs)

    @torch.no_grad()
    def evaluate(
        self, predict_fn: Callable[[Tensor], Tensor], output: str = "disparity", limit: int | None = None, **metric_kwargs
    ) -> dict[str, float]:
        """Run ``predict_fn(images (B, 3, H, W) in [0, 1]) -> (B, 1, h, w)`` over the set (its first
        ``limit`` items) and score it; an unreadable item is named on stderr and left out."""
        metric = self.metric(output=output, **metric_kwargs)
        count = len(self) if limit is None else min(int(limit), len(self))
        skipped: list[str] = []
        for batch in readable_batches(self, range(count), skipped):
            metric.update(predict_fn(batch["image"]), batch)
        say_skipped(type(self).__name__, skipped, count)
        return {key: float(value) for key, value in metric.compute().items()}


def readable_batches(benchmark: Dataset, indices: Iterable[int], skipped: list[str]) -> Iterator[dict]:
    """Each item of ``benchmark`` at ``indices`` as a batch of one (images differ in size), in order.
    An item whose reading fails with a ``ValueError`` (a truncated image, a map of the wrong size,
    a point outside its image: the message names the file) is left out and its message appended to
    ``skipped``: one bad file costs its item, not the benchmark."""
    for index in indices:
        try:
            item = benchmark[index]
        except ValueError as error:
            skipped.append(str(error))
            continue
        yield default_collate([item])


def say_skipped(label: str, skipped: list[str], count: int) -> None:
    """One stderr line per unreadable item, then how many of ``count`` were left out."""
    import sys

    for message in skipped:
        print(f"preservation {label}: skipped {message}", file=sys.stderr)
    if skipped:
        print(f"preservation {label}: {len(skipped)} of {count} items unreadable, scored without them", file=sys.stderr)


# --------------------------------------------------------------------------- DA-2K
class DA2K(PreservationBenchmark):
    """DA-2K (Depth Anything V2): 1K images, ~2K annotated point pairs, pairwise accuracy.

    Assumed layout (the release's ``DA-2K.md``)::

        root/annotations.json
        root/<image path as keyed in annotations.json>   (e.g. images/indoor/xxx.jpg)

    ``annotations.json`` maps an image path (relative to ``root``; ``root/images/<key>`` is tried
    too) to a list of ``{"point1": [h, w], "point2": [h, w], "closer_point": "point1"}``.
    Points are ``[row, col]`` (vertical, horizontal) in the image's pixels per the release
    ("we always set point1 as the closer one"); ``point_order="xy"`` reads ``[col, row]``
    instead. Coordinates are truncated to integer pixels.

    Items: ``image (3, H, W)``, ``closer``/``further`` ``(P, 2)`` long ``(row, col)``,
    ``path`` (the key). Metric: :class:`OrdinalPairMetric` ``{"accuracy": percent}``.
    """

    def __init__(self, root: PathLike, annotations: str = "annotations.json", point_order: str = "yx") -> None:
        if point_order not in ("yx", "xy"):
            raise ValueError(f"point_order must be 'yx' or 'xy', got {point_order!r}")
        self.root = _require_folder(Path(root))
        self.annotation_path = self.root / annotations
        self.point_order = point_order
        self.records = self._read_annotations()

    def _read_annotations(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        path = self.annotation_path
        if not path.is_file():
            raise ValueError(f"{path}: no such file (DA-2K annotations)")
        raw = read_json(path)
        if not isinstance(raw, dict) or not raw:
            raise ValueError(f"{path}: expected a non-empty object mapping image paths to annotation lists")
        records = []
        for key in sorted(raw):
            pairs = raw[key]
            if not isinstance(pairs, list) or not pairs:
                raise ValueError(f"{path}: {key!r}: expected a non-empty list of annotations")
            closer, further = [], []
            for index, pair in enumerate(pairs):
                where = f"{path}: {key!r}[{index}]"
                if not isinstance(pair, dict) or not {"point1", "point2", "closer_point"} <= set(pair):
                    raise ValueError(f"{where}: needs 'point1', 'point2' and 'closer_point'")
                points = {name: self._point(pair[name], f"{where}.{name}") for name in ("point1", "point2")}
                if pair["closer_point"] not in points:
                    raise ValueError(f"{where}: closer_point must be 'point1' or 'point2', got {pair['closer_point']!r}")
                near = pair["closer_point"]
                far = "point2" if near == "point1" else "point1"
                closer.append(points[near])
                further.append(points[far])
            records.append((key, np.array(closer, dtype=np.int64), np.array(further, dtype=np.int64)))
        return records

    def _point(self, value: Any, where: str) -> tuple[int, int]:
        if not isinstance(value, (list, tuple)) or len(value) != 2 or not all(isinstance(v, (int, float)) for v in value):
            raise ValueError(f"{where}: expected two numbers, got {value!r}")
        first, second = int(value[0]), int(value[1])
        return (first, second) if self.point_order == "yx" else (second, first)

    def _image_path(self, key: str) -> Path:
        for candidate in (self.root / key, self.root / "images" / key):
            if candidate.is_file():
                return candidate
        raise ValueError(f"{self.root / key}: no such file (listed in {self.annotation_path})")

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, Any]:
        key, closer, further = self.records[index]
        image_path = self._image_path(key)
        image = _image_tensor(image_path)
        height, width = image.shape[-2:]
        for points in (closer, further):
            if (points < 0).any() or (points[:, 0] >= height).any() or (points[:, 1] >= width).any():
                raise ValueError(
                    f"{self.annotation_path}: {key!r} has a point outside its {height}x{width} image "
                    f"(point_order={self.point_order!r})"
                )
        return {"image": image, "closer": torch.from_numpy(closer), "further": torch.from_numpy(further), "path": key}

    def metric(self, output: str = "disparity", **kwargs) -> OrdinalPairMetric:
        return OrdinalPairMetric(output=output, report="accuracy", **kwargs)


# --------------------------------------------------------------------------- DIW
class DIW(PreservationBenchmark):
    """Depth in the Wild (Chen et al., NIPS 2016): one point pair per image, WHDR.

    Assumed layout (the released ``DIW_test.csv``, read as the authors' own evaluator reads it):
    two lines a record::

        ./DIW_test/0a1b2c.thumb                 <- image path (first comma field; others ignored)
        134,112,201,96,>,320,240                <- y_A, x_A, y_B, x_B, ordinal, width, height

    Coordinates are 1-based (Torch7) pixels of the stored image; they are made 0-based and
    clamped into the image. ``ordinal`` compares *depth*: ``'>'`` means A is further than B,
    ``'<'`` means A is closer (the evaluator counts a depth prediction correct when
    ``(z_A - z_B) * (+1 for '>', -1 for '<') > 0``). DIW has no ``'='`` pairs; any found are
    skipped and counted in ``skipped_equal``. Image paths are looked up as listed (absolute),
    then under ``image_root`` (default: the CSV's folder) with ever shorter tails of the listed
    path (``/a/DIW_test/x.thumb`` -> ``image_root/a/DIW_test/x.thumb``,
    ``image_root/DIW_test/x.thumb``, ``image_root/x.thumb``), since the release asks users to
    rewrite them. ``.thumb`` files are JPEGs; OpenCV reads them by content.

    Items: ``image``, ``closer``/``further`` ``(1, 2)`` long ``(row, col)``, ``path``.
    Metric: :class:`OrdinalPairMetric` ``{"whdr": fraction in [0, 1]}`` (all weights 1).
    """

    def __init__(self, csv_path: PathLike, image_root: PathLike | None = None) -> None:
        self.csv_path = Path(csv_path)
        if not self.csv_path.is_file():
            raise ValueError(f"{self.csv_path}: no such file (DIW annotations CSV)")
        self.image_root = Path(image_root) if image_root is not None else self.csv_path.parent
        self.skipped_equal = 0
        self.records = self._read_csv()

    def _read_csv(self) -> list[tuple[str, tuple[int, int], tuple[int, int]]]:
        lines = [(number, line.strip()) for number, line in enumerate(read_text(self.csv_path).splitlines(), 1)]
        lines = [(number, line) for number, line in lines if line]
        if len(lines) % 2:
            raise ValueError(f"{self.csv_path}: {len(lines)} non-empty lines; DIW records take two lines each")
        records = []
        for (_, path_line), (number, coords_line) in zip(lines[::2], lines[1::2], strict=True):
            fields = [field.strip() for field in coords_line.split(",")]
            where = f"{self.csv_path}: line {number}"
            if len(fields) < 5:
                raise ValueError(f"{where}: expected 'y_A,x_A,y_B,x_B,ordinal[,width,height]', got {coords_line!r}")
            try:
                y_a, x_a, y_b, x_b = (int(float(v)) - 1 for v in fields[:4])
            except ValueError:
                raise ValueError(f"{where}: coordinates are not numbers: {coords_line!r}") from None
            ordinal = fields[4][:1]
            if ordinal == "=":
                self.skipped_equal += 1
                continue
            if ordinal not in ("<", ">"):
                raise ValueError(f"{where}: ordinal must be '<' or '>', got {fields[4]!r}")
            point_a, point_b = (y_a, x_a), (y_b, x_b)
            # '>' : A is further in depth, so B is the closer point
            closer, further = (point_b, point_a) if ordinal == ">" else (point_a, point_b)
            records.append((path_line.split(",")[0].strip(), closer, further))
        if not records:
            raise ValueError(f"{self.csv_path}: no point pairs")
        return records

    def _image_path(self, name: str) -> Path:
        listed = Path(name)
        candidates = [listed] if listed.is_absolute() else []
        # the release's paths point at the authors' disks: retry ever shorter tails under image_root
        parts = [part for part in listed.parts if part not in (listed.anchor, ".")]
        candidates += [self.image_root.joinpath(*parts[start:]) for start in range(len(parts))]
        for candidate in candidates:
            if candidate.is_file():
                return candidate
        raise ValueError(f"{name}: no such file (listed in {self.csv_path}; tried {', '.join(map(str, candidates))})")

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, Any]:
        name, closer, further = self.records[index]
        image = _image_tensor(self._image_path(name))
        height, width = image.shape[-2:]

        def clamp(point: tuple[int, int]) -> list[int]:
            return [min(max(point[0], 0), height - 1), min(max(point[1], 0), width - 1)]

        return {
            "image": image,
            "closer": torch.tensor([clamp(closer)], dtype=torch.long),
            "further": torch.tensor([clamp(further)], dtype=torch.long),
            "path": name,
        }

    def metric(self, output: str = "disparity", **kwargs) -> OrdinalPairMetric:
        return OrdinalPairMetric(output=output, report="whdr", **kwargs)


# --------------------------------------------------------------------------- GT depth folders
class DepthFolder(PreservationBenchmark):
    """NYUv2 / KITTI-style ground-truth depth: AbsRel, RMSE, delta1 after alignment.

    Assumed layout::

        root/rgb/<name>.png|jpg
        root/depth/<name>.png     16-bit, depth = value / depth_scale (NYUv2 1000: mm; KITTI 256)
        root/depth/<name>.npy     float depth in metres (taken as is)

    Every image in ``rgb/`` needs its depth file (checked on construction). Valid pixels:
    finite, ``> 0`` and within ``[min_depth, max_depth]``, and inside ``eval_crop``
    (a key of :data:`EVAL_CROPS`, e.g. ``"eigen_nyu"``, ``"garg_kitti"``) when given.
    Presets: :meth:`nyuv2` (scale 1000, 1e-3..10 m, Eigen crop), :meth:`kitti`
    (scale 256, 1e-3..80 m, Garg crop).

    Items: ``image``, ``depth (1, H, W)`` float32 metres, ``valid (1, H, W)`` bool, ``name``.
    Metric: :class:`GroundTruthMetric`; alignment by default least squares in disparity
    (``"lsq_disparity"``) for ``output="disparity"`` models and least squares in depth
    (``"lsq"``) for ``output="depth"`` (affine-invariant) models; pass ``alignment="none"`` for
    metric models. The aligned depth is clamped to ``[min_depth, max_depth]`` (Marigold).
    """

    def __init__(
        self,
        root: PathLike,
        depth_scale: float = 1000.0,
        min_depth: float = 1e-3,
        max_depth: float = 10.0,
        eval_crop: str | None = None,
    ) -> None:
        if eval_crop is not None and eval_crop not in EVAL_CROPS:
            raise ValueError(f"eval_crop must be one of {sorted(EVAL_CROPS)} or None, got {eval_crop!r}")
        self.root = _require_folder(Path(root))
        self.depth_scale = depth_scale
        self.min_depth, self.max_depth = min_depth, max_depth
        self.eval_crop = eval_crop
        depth_folder = _require_folder(self.root / "depth")
        self.pairs: list[tuple[Path, Path]] = []
        for image_path in _list_images(self.root / "rgb"):
            depth_path = _find_with_stem(depth_folder, image_path.stem, (".png", ".npy", ".tif", ".tiff"))
            if depth_path is None:
                raise ValueError(f"{depth_folder / (image_path.stem + '.png')}: no such file (depth for {image_path})")
            self.pairs.append((image_path, depth_path))

    @classmethod
    def nyuv2(cls, root: PathLike, **kwargs) -> DepthFolder:
        return cls(root, **{"depth_scale": 1000.0, "min_depth": 1e-3, "max_depth": 10.0, "eval_crop": "eigen_nyu", **kwargs})

    @classmethod
    def kitti(cls, root: PathLike, **kwargs) -> DepthFolder:
        return cls(root, **{"depth_scale": 256.0, "min_depth": 1e-3, "max_depth": 80.0, "eval_crop": "garg_kitti", **kwargs})

    def __len__(self) -> int:
        return len(self.pairs)

    def _crop_mask(self, height: int, width: int) -> np.ndarray:
        inside = np.ones((height, width), dtype=bool)
        if self.eval_crop is not None:
            top, bottom, left, right = EVAL_CROPS[self.eval_crop]
            inside[:] = False
            inside[int(top * height) : int(bottom * height), int(left * width) : int(right * width)] = True
        return inside

    def __getitem__(self, index: int) -> dict[str, Any]:
        image_path, depth_path = self.pairs[index]
        image = _image_tensor(image_path)
        depth = load_map(depth_path, png_scale=self.depth_scale)
        _check_same_size(image, depth, image_path, depth_path)
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(depth) & (depth > 0) & (depth >= self.min_depth) & (depth <= self.max_depth)
        valid &= self._crop_mask(*depth.shape)
        return {
            "image": image,
            "depth": torch.from_numpy(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0))[None],
            "valid": torch.from_numpy(valid)[None],
            "name": image_path.stem,
        }

    def metric(self, output: str = "disparity", alignment: str | None = None, **kwargs) -> GroundTruthMetric:
        check_output(output)
        alignment = alignment or ("lsq_disparity" if output == "disparity" else "lsq")
        return GroundTruthMetric(
            target_key="depth", protocol="depth", alignment=alignment, depth_range=(self.min_depth, self.max_depth), **kwargs
        )


# --------------------------------------------------------------------------- 3DVI protocol
class IllusionDisparity(PreservationBenchmark):
    """The 3DVI protocol: disparity ground truth with illusion masks.

    Assumed layout (files paired by name stem)::

        root/images/<name>.png|jpg
        root/disparity/<name>.npy|pfm     float disparity in pixels (taken as is)
        root/disparity/<name>.png         16-bit, disparity = value / disparity_scale
        root/masks/<name>.png|npy         illusion mask, non-zero = illusion

    Valid pixels: finite and ``> 0`` disparity. Metric (:class:`GroundTruthMetric`, disparity
    protocol): median/MAD alignment fitted on valid non-illusion pixels, then EPE, bad-2/3/5 (%),
    AbsRel, RMSE, delta1 on disparity, over all / illusion (``*_roi``) / non-illusion
    (``*_nonroi``) pixels. A ``output="depth"`` model's prediction is turned into ``1 / depth``
    before the alignment.

    Items: ``image``, ``disparity (1, H, W)``, ``valid (1, H, W)``, ``illusion (1, H, W)`` bool,
    ``name``.
    """

    def __init__(self, root: PathLike, disparity_scale: float = 256.0) -> None:
        self.root = _require_folder(Path(root))
        self.disparity_scale = disparity_scale
        disparity_folder = _require_folder(self.root / "disparity")
        mask_folder = _require_folder(self.root / "masks")
        self.records: list[tuple[Path, Path, Path]] = []
        for image_path in _list_images(self.root / "images"):
            disparity_path = _find_with_stem(disparity_folder, image_path.stem, DISPARITY_SUFFIXES)
            if disparity_path is None:
                expected = disparity_folder / f"{image_path.stem}.npy"
                raise ValueError(f"{expected}: no such file (disparity for {image_path})")
            mask_path = _find_with_stem(mask_folder, image_path.stem, (".png", ".npy", ".jpg", ".bmp"))
            if mask_path is None:
                expected = mask_folder / f"{image_path.stem}.png"
                raise ValueError(f"{expected}: no such file (illusion mask for {image_path})")
            self.records.append((image_path, disparity_path, mask_path))

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, Any]:
        image_path, disparity_path, mask_path = self.records[index]
        image = _image_tensor(image_path)
        disparity = load_map(disparity_path, png_scale=self.disparity_scale)
        illusion = load_binary_mask(mask_path)
        _check_same_size(image, disparity, image_path, disparity_path)
        _check_same_size(image, illusion, image_path, mask_path)
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(disparity) & (disparity > 0)
        return {
            "image": image,
            "disparity": torch.from_numpy(np.nan_to_num(disparity, nan=0.0, posinf=0.0, neginf=0.0))[None],
            "valid": torch.from_numpy(valid)[None],
            "illusion": torch.from_numpy(illusion)[None],
            "name": image_path.stem,
        }

    def metric(self, output: str = "disparity", alignment: str = "median_mad", **kwargs) -> GroundTruthMetric:
        check_output(output)
        return GroundTruthMetric(
            target_key="disparity",
            roi_key="illusion",
            depth_to_disparity=output == "depth",
            protocol="disparity",
            alignment=alignment,
            **kwargs,
        )


# --------------------------------------------------------------------------- in the test loop
BENCHMARKS: dict[str, Callable[..., PreservationBenchmark]] = {
    "da2k": DA2K,
    "diw": DIW,
    "depth_folder": DepthFolder,
    "nyuv2": DepthFolder.nyuv2,
    "kitti": DepthFolder.kitti,
    "illusion_disparity": IllusionDisparity,
}
# keys of a spec that say how to run a benchmark, not how to read it
RUN_KEYS = ("label", "limit", "metric")


def build_benchmark(spec: dict[str, Any]) -> PreservationBenchmark:
    """A benchmark from ``{name, root, **reader options}``, e.g. ``{name: nyuv2, root: /data/nyu}``.

    ``name`` is a key of :data:`BENCHMARKS`; ``root`` is the benchmark's folder (DIW: its CSV);
    other keys go to the reader (``depth_scale``, ``eval_crop``, ``image_root``, ...), except the
    run keys ``label``, ``limit`` and ``metric`` that
    :class:`~mirage_gsd.callbacks.preservation.PreservationCallback` reads.
    """
    if not isinstance(spec, dict):
        raise ValueError(f"a preservation benchmark spec must be a mapping {{name, root, ...}}, got {spec!r}")
    name = spec.get("name")
    if name not in BENCHMARKS:
        raise ValueError(f"unknown preservation benchmark {name!r}; expected one of {', '.join(BENCHMARKS)}")
    if not spec.get("root"):
        raise ValueError(f"preservation benchmark {name!r} needs 'root' (its folder; for diw the CSV file)")
    options = {key: value for key, value in spec.items() if key not in ("name", "root", *RUN_KEYS)}
    try:
        return BENCHMARKS[name](spec["root"], **options)
    except TypeError as error:
        raise ValueError(f"{spec['root']}: preservation benchmark {name!r} does not take {sorted(options)} ({error})") from None


def print_preservation(results: dict[str, dict]) -> None:
    """Teacher, student and relative change per benchmark metric as a rich table."""
    from rich.console import Console
    from rich.table import Table

    view = Table(title="Preservation (teacher vs student)")
    for column in ("benchmark", "metric"):
        view.add_column(column)
    for column in ("teacher", "student", "delta %"):
        view.add_column(column, justify="right")
    for label, result in results.items():
        for key in result["student"]:
            delta = result["delta_pct"][key]
            items = f"{result['n']}, {result['skipped']} unreadable" if result.get("skipped") else f"{result['n']}"
            view.add_row(f"{label} ({items})", key, f"{result['teacher'][key]:.4g}", f"{result['student'][key]:.4g}",
                         f"{delta:+.1f}" if delta == delta else "nan")
    Console().print(view)

