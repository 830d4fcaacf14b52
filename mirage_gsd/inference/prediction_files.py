"""What ``predict`` writes for each photo, and the encoders and pictures it writes them with.

:func:`write_prediction` writes one prediction under the output folder: ``raw/<rel>.npy`` (the float
map at the photo's size), ``depth/<rel>.png`` (16-bit, :func:`to_uint16`) with its ``.json`` sidecar
(range, decode rule, who predicted), ``preview/<rel>.png`` (:func:`colorize`; ROI outlines from a
LabelMe file, :func:`roi_outlines` and :func:`draw_outlines`; the mirage mask's tint,
:func:`shade_mask`), ``second_order/<rel>.npy|.png`` (:func:`second_order_response`, the map the
score sees) and, with a mirage mask, ``mask/`` and ``gate/``. The writer that calls it for every
photo is a callback (:class:`mirage_gsd.callbacks.predict_writer.PredictionWriter`).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

from mirage_gsd import geometry as G
from mirage_gsd.io import read_labelme
from mirage_gsd.scenes.annotations import ILLUSION_LABEL

UINT16_MAX = 65535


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


def write_png(path: Path, pixels: np.ndarray) -> None:
    """``pixels`` (H, W) or RGB (H, W, 3) as a PNG at ``path``, its folder made; ``OSError`` where OpenCV cannot."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if pixels.ndim == 3:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), pixels):
        raise OSError(f"{path}: OpenCV could not write it")


def write_prediction(
    out: Path, prediction: torch.Tensor, relative: str, *, who: str, prediction_type: str = "unknown",
    colormap: str = "Spectral_r", response_colormap: str = "inferno", annotation: str = "",
    native: torch.Tensor | None = None, mask: torch.Tensor | None = None, gate: torch.Tensor | None = None,
    threshold: float = 0.5,
) -> None:
    """Write every output of one prediction (1, H, W) at the original size of the image at
    ``relative`` under ``out`` (module docstring); ``who`` and ``prediction_type`` (the network's
    ``output``) go to the sidecar; ``native`` (1, h, w) is the network's output the second-order map is
    taken on; ``mask`` (1, H, W), the mirage mask's probability ``m`` (``--model.mask``), goes to
    ``mask/<rel>.npy|.png`` and its gate ``m'`` (what the blend uses) to ``gate/<rel>.npy|.png``; the
    preview is tinted by ``m'`` with the outline of ``m >= threshold`` (the gate's threshold). An
    unreadable ``annotation`` only warns: the preview goes without outlines."""
    if prediction.ndim != 3 or prediction.shape[0] != 1:
        raise ValueError(f"{relative}: expected a (1, H, W) prediction, got {tuple(prediction.shape)}")
    native = prediction if native is None else native
    stem = Path(relative).with_suffix("").as_posix()
    values = np.asarray(prediction[0].numpy(), dtype=np.float32)  # no copy of a float32 map

    raw = out / "raw" / f"{stem}.npy"
    raw.parent.mkdir(parents=True, exist_ok=True)
    np.save(raw, values)

    png, low, high = to_uint16(values)
    write_png(out / "depth" / f"{stem}.png", png)
    sidecar = {
        "image": relative,
        "size": list(values.shape),
        "prediction_type": prediction_type,
        "who": who,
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
        if who == "student":
            sidecar["gated"] = "(1 - m') * teacher + m' * student, m' the mask's gate"
    (out / "depth" / f"{stem}.json").write_text(json.dumps(sidecar, indent=1) + "\n")

    near_high = np.divide(png, np.float32(UINT16_MAX), dtype=np.float32)
    del png  # each full-size map is let go once written: a 48-MP photo's maps are 200 MB each
    if prediction_type == "depth":
        np.subtract(1.0, near_high, out=near_high)  # near at the colormap's high end, as for disparity
    preview = colorize(near_high, colormap)
    del near_high
    if annotation:
        try:
            preview = draw_outlines(preview, roi_outlines(annotation, values.shape))
        except ValueError as err:
            warnings.warn(f"no ROI outline on {relative}: {err}", stacklevel=2)
    if mask is not None:
        maps = {"mask": mask[0].numpy().astype(np.float32)}
        if gate is not None:
            maps["gate"] = gate[0].numpy().astype(np.float32)
        for folder, probability in maps.items():
            if probability.shape != values.shape:
                raise ValueError(f"{relative}: {folder} {probability.shape} and prediction {values.shape} differ in size")
            path = out / folder / f"{stem}.npy"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, probability)
            write_png(path.with_suffix(".png"), np.round(np.clip(probability, 0, 1) * 255).astype(np.uint8))
        preview = shade_mask(preview, maps.get("gate", maps["mask"]), maps["mask"], threshold)
    write_png(out / "preview" / f"{stem}.png", preview)
    del preview

    response = second_order_response(native[None], values.shape)[0, 0].numpy()
    response_path = out / "second_order" / f"{stem}.npy"
    response_path.parent.mkdir(parents=True, exist_ok=True)
    np.save(response_path, response)
    top = float(np.quantile(response, 0.99))
    response /= top if top > 0 else 1.0  # saved already: scaled in place for its picture
    write_png(response_path.with_suffix(".png"), colorize(response, response_colormap))


__all__ = ["COLORIZE_BAND_ROWS", "UINT16_MAX", "colorize", "draw_outlines", "legend", "roi_outlines",
           "second_order_response", "shade_mask", "to_uint16", "write_png", "write_prediction"]
