"""``predict``'s writer: for every photo the depth as a 16-bit PNG with its range, the raw float
map, a colourized preview (ROI outlines drawn when LabelMe files are given) and the second-order
map the score sees, under ``--writer.out`` (the layout is in docs/usage.md and ``predict --help``).
The photos come from :mod:`mirage_gsd.gsd.data.photos`; the depth from the network's own ``infer``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn

from mirage_gsd import geometry as G
from mirage_gsd.io import check_writable_folder, read_labelme
from mirage_gsd.scenes.annotations import ILLUSION_LABEL

UINT16_MAX = 65535
Who = Literal["student", "teacher"]
# --- data ------------------------------------------------------------------------------------


def check_output_folder(out: str | Path | None) -> Path:
    """Create ``out`` and prove it writable, before any model is loaded (``--writer.out``)."""
    if out is None:
        raise ValueError("predict: set the output folder with --writer.out DIR")
    return check_writable_folder(out, "--writer.out")


# --- rendering -------------------------------------------------------------------------------


def roi_outlines(annotation_path: str | Path, size: tuple[int, int]) -> list[np.ndarray]:
    """Every ``illu`` polygon of a LabelMe file as int32 (N, 2) x, y points at ``size`` = (H, W).

    The ROI's outline is the outline of every illusion polygon: outer surfaces and the real
    objects excluded from them alike. Points are scaled from the file's ``imageWidth`` x
    ``imageHeight`` when it names them. Raises ``ValueError`` naming the file.
    """
    path = Path(annotation_path)
    document = read_labelme(path)  # a regular file within the byte, depth and point caps
    shapes = document["shapes"]
    height, width = size
    scale = np.array([1.0, 1.0])
    if document.get("imageWidth") and document.get("imageHeight"):
        scale = np.array([width / float(document["imageWidth"]), height / float(document["imageHeight"])])
    outlines = []
    for index, shape in enumerate(shapes):
        if not isinstance(shape, dict) or shape.get("label") != ILLUSION_LABEL:
            continue
        try:
            points = np.asarray(shape.get("points"), dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: shape {index} ('illu') has non-numeric points") from None
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 3:
            raise ValueError(f"{path}: shape {index} ('illu') is not a polygon of >= 3 [x, y] points")
        outlines.append((points * scale).astype(np.int32))
    return outlines


#: rows colourized at a time: the float index of one band, not of the whole image, is held
COLORIZE_BAND_ROWS = 256


def colorize(values: np.ndarray, colormap: str) -> np.ndarray:
    """(H, W) values in [0, 1] -> (H, W, 3) uint8 RGB through a matplotlib colormap.

    The colormap's table is turned to bytes once and indexed as matplotlib indexes it (``value *
    N`` truncated, 1.0 the last entry, NaN the "bad" colour), band by band: the same bytes as
    colourizing the whole map, without its float64 RGBA copies (4 GB at 49 MP)."""
    import matplotlib

    cmap = matplotlib.colormaps[colormap]
    entries = cmap.N
    rgba = np.vstack([cmap(np.arange(entries)), cmap(np.nan)])  # the table, then the "bad" colour
    table = (rgba[:, :3] * 255.0 + 0.5).astype(np.uint8)
    out = np.empty((*values.shape, 3), np.uint8)
    for start in range(0, values.shape[0], COLORIZE_BAND_ROWS):
        band = np.clip(values[start : start + COLORIZE_BAND_ROWS], 0.0, 1.0)
        scaled = band * band.dtype.type(entries)  # in the values' own precision, as matplotlib scales them
        index = np.where(np.isnan(scaled), entries, np.minimum(scaled, entries - 1)).astype(np.intp)
        out[start : start + COLORIZE_BAND_ROWS] = table[index]
    return out


def draw_outlines(rgb: np.ndarray, outlines: list[np.ndarray]) -> np.ndarray:
    """White polygon outlines with a black rim (visible on any colormap), drawn on a copy of ``rgb``."""
    canvas = rgb.copy()
    thickness = max(1, round(min(rgb.shape[:2]) / 256))
    cv2.polylines(canvas, outlines, isClosed=True, color=(0, 0, 0), thickness=thickness + 2, lineType=cv2.LINE_8)
    cv2.polylines(canvas, outlines, isClosed=True, color=(255, 255, 255), thickness=thickness, lineType=cv2.LINE_8)
    return canvas


def shade_mask(rgb: np.ndarray, gate: np.ndarray, mask: np.ndarray | None = None, threshold: float = 0.5,
               color: tuple[int, int, int] = (255, 0, 255)) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 tinted towards ``color`` by half the gate ``m'`` (H, W) (how much of the
    answer comes from the tamed model), with the outline of ``mask >= threshold`` (the mask ``m``: where
    the gate starts) and a one-line legend saying both."""
    weight = 0.5 * np.clip(gate, 0.0, 1.0)[..., None]
    canvas = (rgb.astype(np.float32) * (1.0 - weight) + np.asarray(color, np.float32) * weight + 0.5).astype(np.uint8)
    outline = gate if mask is None else mask
    contours, _ = cv2.findContours((outline >= threshold).astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(canvas, contours, -1, color, max(1, round(min(rgb.shape[:2]) / 256)))
    return legend(canvas, f"tint: gate m'; outline: m >= {threshold:g}", color)


def legend(rgb: np.ndarray, text: str, color: tuple[int, int, int]) -> np.ndarray:
    """``rgb`` with ``text`` on a dark band along its bottom edge, scaled to the picture's width."""
    height, width = rgb.shape[:2]
    scale = max(0.3, min(1.0, width / 900))
    (text_w, text_h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    band = min(height, text_h + base + 6)
    out = rgb.copy()
    out[height - band :] = (out[height - band :].astype(np.float32) * 0.35).astype(np.uint8)
    cv2.putText(out, text, (4, height - base - 3), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)
    return out


def to_uint16(prediction: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(H, W) float -> (PNG values (H, W) uint16 spanning [0, 65535], min, max); a flat map gives zeros."""
    low, high = float(prediction.min()), float(prediction.max())
    span = high - low
    if span <= 0:
        return np.zeros(prediction.shape, np.uint16), low, high
    scaled = prediction - low  # the one float copy, scaled and rounded in place
    scaled /= span
    scaled *= UINT16_MAX
    return np.round(scaled, out=scaled).astype(np.uint16), low, high


def second_order_response(prediction: torch.Tensor, size: tuple[int, int] | None = None) -> torch.Tensor:
    """``L(QN(D))`` of predictions (B, 1, h, w), quantiles over each whole image -> (B, 1, h, w),
    then resized bilinearly to ``size`` = (H, W) if given."""
    G.check_map(prediction, "prediction")
    everywhere = torch.ones_like(prediction, dtype=torch.bool)
    response = G.second_order(G.quantile_normalize(prediction, everywhere))
    if size is not None and tuple(response.shape[-2:]) != tuple(size):
        response = torch.nn.functional.interpolate(response, size=tuple(size), mode="bilinear", align_corners=False)
    return response


def _write_png(path: Path, pixels: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if pixels.ndim == 3:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), pixels):
        raise OSError(f"{path}: OpenCV could not write it")


# --- the writer ------------------------------------------------------------------------------


class PredictionWriter(BasePredictionWriter):
    """Writes each predicted image's depth PNG + sidecar, raw ``.npy``, preview and second-order map.

    Args:
        out: output folder (required for ``predict``; unused by the other subcommands).
        who: ``"student"`` (the adapted model) or ``"teacher"`` (the frozen base).
        colormap: matplotlib colormap of the depth preview.
        response_colormap: matplotlib colormap of the second-order PNG.
    """

    def __init__(
        self,
        out: str | None = None,
        who: Who = "student",
        colormap: str = "Spectral_r",
        response_colormap: str = "inferno",
    ):
        super().__init__(write_interval="batch")
        import matplotlib

        if who not in ("student", "teacher"):
            raise ValueError(f"mirage_gsd/callbacks/predict_writer.py: who must be 'student' or 'teacher', got {who!r}")
        for name in (colormap, response_colormap):
            if name not in matplotlib.colormaps:
                raise ValueError(f"mirage_gsd/callbacks/predict_writer.py: unknown matplotlib colormap {name!r}")
        self.out = None if out is None else Path(out)
        self.who, self.colormap, self.response_colormap = who, colormap, response_colormap
        self.prediction_type = "unknown"

    def setup(self, trainer, pl_module, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if stage != "predict":
            return
        self.out = check_output_folder(self.out)
        pl_module.predict_who = self.who  # read by GSDModule.predict_step
        network = getattr(pl_module, self.who, None)
        self.prediction_type = getattr(network, "output", "unknown")
        self.written, self.skipped = 0, []

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx) -> None:
        for relative, reason in batch.get("skipped", []):
            self.skipped.append(relative)
            rank_zero_info(f"predict: skipped {relative}: {reason}")
        annotations = batch.get("annotation") or [""] * len(prediction["path"])
        natives = prediction.get("native") or prediction["prediction"]
        masks = prediction.get("mirage_mask") or [None] * len(prediction["path"])
        gates = prediction.get("mirage_gate") or [None] * len(prediction["path"])
        threshold = pl_module.mirage_mask.gate.threshold if getattr(pl_module, "mirage_mask", None) is not None else 0.5
        for values, native, relative, annotation, mask, gate in zip(prediction["prediction"], natives, prediction["path"],
                                                                    annotations, masks, gates, strict=True):
            self.write_one(values.detach().float().cpu(), relative, annotation, native.detach().float().cpu(),
                           mask=None if mask is None else mask.detach().float().cpu(),
                           gate=None if gate is None else gate.detach().float().cpu(), threshold=threshold)
            self.written += 1

    def on_predict_end(self, trainer, pl_module) -> None:
        skipped = f", {len(self.skipped)} skipped" if self.skipped else ""
        rank_zero_info(f"predict: {self.written} depth maps ({self.who}) in {self.out}{skipped}")

    def write_one(
        self, prediction: torch.Tensor, relative: str, annotation: str = "", native: torch.Tensor | None = None,
        mask: torch.Tensor | None = None, gate: torch.Tensor | None = None, threshold: float = 0.5,
    ) -> None:
        """Write every output of one prediction (1, H, W) at the original size of the image at
        ``relative``; ``native`` (1, h, w) is the network's output the second-order map is taken on;
        ``mask`` (1, H, W), the mirage mask's probability ``m`` (``--model.mask``), goes to
        ``mask/<rel>.npy|.png`` and its gate ``m'`` (what the blend uses) to ``gate/<rel>.npy|.png``;
        the preview is tinted by ``m'`` with the outline of ``m >= threshold`` (the gate's threshold)."""
        if prediction.ndim != 3 or prediction.shape[0] != 1:
            raise ValueError(f"{relative}: expected a (1, H, W) prediction, got {tuple(prediction.shape)}")
        native = prediction if native is None else native
        stem = Path(relative).with_suffix("").as_posix()
        values = np.asarray(prediction[0].numpy(), dtype=np.float32)  # no copy of a float32 map

        raw = self.out / "raw" / f"{stem}.npy"
        raw.parent.mkdir(parents=True, exist_ok=True)
        np.save(raw, values)

        png, low, high = to_uint16(values)
        _write_png(self.out / "depth" / f"{stem}.png", png)
        sidecar = {
            "image": relative,
            "size": list(values.shape),
            "prediction_type": self.prediction_type,
            "who": self.who,
            "min": low,
            "max": high,
            "decode": "value = min + png / 65535 * (max - min)",
            "second_order_size": list(native.shape[-2:]),
        }
        if mask is not None:
            sidecar["mirage_mask"] = f"mask/{stem}.png"
            if gate is not None:
                sidecar["mirage_gate"] = f"gate/{stem}.png"
                sidecar["gate_threshold"] = threshold
            if self.who == "student":
                sidecar["gated"] = "(1 - m') * teacher + m' * student, m' the mask's gate"
        (self.out / "depth" / f"{stem}.json").write_text(json.dumps(sidecar, indent=1) + "\n")

        near_high = np.divide(png, np.float32(UINT16_MAX), dtype=np.float32)
        del png  # each full-size map is let go once written: a 48-MP photo's maps are 200 MB each
        if self.prediction_type == "depth":
            np.subtract(1.0, near_high, out=near_high)  # near at the colormap's high end, as for disparity
        preview = colorize(near_high, self.colormap)
        del near_high
        if annotation:
            try:
                preview = draw_outlines(preview, roi_outlines(annotation, values.shape))
            except ValueError as err:
                rank_zero_warn(f"no ROI outline on {relative}: {err}")
        if mask is not None:
            maps = {"mask": mask[0].numpy().astype(np.float32)}
            if gate is not None:
                maps["gate"] = gate[0].numpy().astype(np.float32)
            for folder, probability in maps.items():
                if probability.shape != values.shape:
                    raise ValueError(f"{relative}: {folder} {probability.shape} and prediction {values.shape} differ in size")
                path = self.out / folder / f"{stem}.npy"
                path.parent.mkdir(parents=True, exist_ok=True)
                np.save(path, probability)
                _write_png(path.with_suffix(".png"), np.round(np.clip(probability, 0, 1) * 255).astype(np.uint8))
            preview = shade_mask(preview, maps.get("gate", maps["mask"]), maps["mask"], threshold)
        _write_png(self.out / "preview" / f"{stem}.png", preview)
        del preview

        response = second_order_response(native[None], values.shape)[0, 0].numpy()
        response_path = self.out / "second_order" / f"{stem}.npy"
        response_path.parent.mkdir(parents=True, exist_ok=True)
        np.save(response_path, response)
        top = float(np.quantile(response, 0.99))
        response /= top if top > 0 else 1.0  # saved already: scaled in place for its picture
        _write_png(response_path.with_suffix(".png"), colorize(response, self.response_colormap))
