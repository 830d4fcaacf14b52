"""Pictures of the scores and of the masks behind them (matplotlib, Agg, PNG).

- :func:`plot_second_order_space`: every instance as a point ``(full, crop)`` of its top-10% sum
  ``t`` (what DCS aggregates) and of its upper mean ``mu`` (what CCS aggregates), one colour per
  model. A model without hallucination sits near the origin; a consistent one near the diagonal.
- :func:`plot_instance_panels`: one instance, full view and crop view, teacher vs student: image
  with the ROI outline, depth, second-order response and the student-minus-teacher difference.
- :func:`plot_boundary_masks`: ROI, ring, guard, edge and seam of the distillation loss (the
  paper's appendix figure), for checking annotations.

Figures are built on :class:`matplotlib.figure.Figure` with an Agg canvas, never through pyplot:
no global backend switch, nothing left open, safe in workers and on headless machines. Each
function returns the arrays it drew so tests (and notebooks) can check them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import PowerNorm
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle

from mirage_gsd import geometry as G
from mirage_gsd.console import SCALE, SCALE_SUFFIX
from mirage_gsd.pixels import pixel_box

MODEL_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
MASK_COLOURS = {
    "roi": (1.0, 0.85, 0.1),  # yellow, drawn translucent
    "ring": (1.0, 0.45, 0.0),
    "guard": (0.45, 0.2, 1.0),
    "edge": (0.9, 0.05, 0.05),
    "seam": (0.0, 0.8, 1.0),
}
DIFFERENCE_CMAP = "RdBu_r"  # diverging: red = the student has more second-order energy


def _save(figure: Figure, out_png: Path | str, dpi: int = 110) -> Path:
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    figure.savefig(out_png, dpi=dpi)
    return out_png


# --- second-order space ----------------------------------------------------------------------


def _pairs(instances: Sequence[Any], key: str) -> np.ndarray:
    """(N, 2) [full, crop] from per-instance dicts (score JSON) or :class:`InstanceScore` objects."""
    rows = [item[key] if isinstance(item, Mapping) else getattr(item, key) for item in instances]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 2)


def plot_second_order_space(
    scores_by_model: Mapping[str, Sequence[Any]], out_png: Path | str
) -> dict[str, dict[str, np.ndarray]]:
    """Scatter every instance in (full, crop) space: top-10% sum ``t`` and upper mean ``mu``.

    Args:
        scores_by_model: model name -> per-instance entries, each with ``top10sum`` and ``mean10``
            as ``[full, crop]`` (the ``per_instance`` list of a score/probe JSON, or
            :class:`mirage_gsd.benchmark.scoring.InstanceScore` objects).
        out_png: where the PNG goes (folders are created).
    Returns:
        ``{name: {"top10sum": (N, 2), "mean10": (N, 2)}}``: the points drawn, columns [full, crop],
        in the scores' units (the mu panel shows them x1e-4, the unit of the CCS column).
    """
    if not scores_by_model:
        raise ValueError("plot_second_order_space: no model to plot")
    data = {name: {key: _pairs(items, key) for key in ("top10sum", "mean10")} for name, items in scores_by_model.items()}
    # mu is drawn in the unit the tables print CCS in (x1e-4): short tick labels that never overlap
    unit = {"top10sum": 1.0, "mean10": SCALE}
    figure = Figure(figsize=(11.5, 5.7))
    panels = figure.subplots(1, 2, gridspec_kw={"left": 0.07, "right": 0.98, "top": 0.88, "bottom": 0.17, "wspace": 0.22})
    titles = {
        "top10sum": ("top-10% sum t (DCS)", "t on the full view (resampled to the crop)", "t on the crop view"),
        "mean10": (f"upper mean \u03bc (CCS), {SCALE_SUFFIX}", f"\u03bc on the full view (resampled to the crop), {SCALE_SUFFIX}",
                   f"\u03bc on the crop view, {SCALE_SUFFIX}"),
    }
    for axis, key in zip(panels, ("top10sum", "mean10"), strict=True):
        title, xlabel, ylabel = titles[key]
        extent = max([float(np.max(d[key])) * unit[key] for d in data.values() if d[key].size] + [1e-12]) * 1.05
        axis.plot([0, extent], [0, extent], color="0.45", linestyle="--", linewidth=1, label="full = crop", zorder=1)
        for index, (name, points) in enumerate(data.items()):
            colour = MODEL_COLOURS[index % len(MODEL_COLOURS)]
            values = points[key] * unit[key]
            axis.scatter(values[:, 0], values[:, 1], s=26, color=colour, alpha=0.75, edgecolors="none",
                         label=f"{name} (n={len(values)})", zorder=2)
            if len(values):
                # the cluster centre: its distance to the origin is the "cluster" half of the score
                centre = values.mean(0)
                axis.scatter([centre[0]], [centre[1]], s=140, marker="X", color=colour, edgecolors="black",
                             linewidths=1.0, zorder=3)
        axis.set_xlim(0, extent)
        axis.set_ylim(0, extent)
        axis.set_aspect("equal")
        axis.set_title(title)
        axis.set_xlabel(xlabel)
        axis.set_ylabel(ylabel)
        axis.grid(True, alpha=0.3)
    handles, labels = panels[0].get_legend_handles_labels()
    handles.append(panels[0].scatter([], [], s=100, marker="X", color="white", edgecolors="black"))
    labels.append("cluster centre (mean of a model's points)")
    # below the panels: inside, it would hide points wherever a model clusters
    figure.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=9, frameon=False)
    figure.suptitle("3D-Mirage second-order space: lower = flatter ROI, on the diagonal = view-consistent")
    _save(figure, out_png)
    return data


# --- one instance, teacher vs student ------------------------------------------------------


def _roi_mask(roi: np.ndarray | Sequence[np.ndarray], height: int, width: int) -> np.ndarray:
    """A full-image ROI as bool (H0, W0): a mask as it is, or polygons (N, 2) in pixels filled."""
    if isinstance(roi, np.ndarray) and roi.ndim == 2:
        if roi.shape != (height, width):
            raise ValueError(f"roi mask is {roi.shape}, the image is {(height, width)}")
        return roi > 0
    mask = np.zeros((height, width), np.uint8)
    cv2.fillPoly(mask, [np.asarray(p, dtype=np.float64).astype(np.int32) for p in roi], 1)
    return mask > 0


def _resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if mask.shape == tuple(size):
        return mask
    return cv2.resize(mask.astype(np.uint8), (size[1], size[0]), interpolation=cv2.INTER_NEAREST) > 0


def _response(prediction: np.ndarray, roi: np.ndarray) -> np.ndarray:
    """The scored second-order response: quantile-normalize over the ROI, then ``L``."""
    x = torch.from_numpy(np.asarray(prediction, dtype=np.float64))[None, None]
    m = torch.from_numpy(roi)[None, None]
    return G.second_order(G.quantile_normalize(x, m))[0, 0].numpy()


def _display_range(values: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    inside = values[mask] if mask is not None and mask.any() else values.ravel()
    low, high = np.percentile(inside, [2, 98])
    return float(low), float(max(high, low + 1e-12))


def _colorbar(figure: Figure, axis, image) -> None:
    # an inset axis: no layout engine needed (constrained layout costs seconds a figure); the
    # figure keeps a right margin and the panels a gap wide enough for its tick labels
    bar = figure.colorbar(image, cax=axis.inset_axes([1.03, 0.0, 0.05, 1.0]))
    bar.ax.tick_params(labelsize=8)


def _outline(axis, mask: np.ndarray, colour: str = "yellow") -> None:
    if mask.any() and not mask.all():
        axis.contour(mask.astype(np.float32), levels=[0.5], colors=[colour], linewidths=1.2)


def plot_instance_panels(
    image: np.ndarray,
    roi: np.ndarray | Sequence[np.ndarray],
    teacher_full: np.ndarray,
    teacher_crop: np.ndarray,
    student_full: np.ndarray,
    student_crop: np.ndarray,
    out_png: Path | str,
    crop_box: Sequence[float],
    names: tuple[str, str] = ("teacher", "student"),
    title: str | None = None,
) -> dict[str, np.ndarray]:
    """Full and crop view of one instance, teacher vs student, as one PNG (2 rows x 6 panels).

    Per view: the image with the ROI outline (and the crop box on the full view), both
    depth maps, both second-order responses ``L(QN(D))`` (the scored quantity, shared colour
    scale) and ``L_student - L_teacher`` on a diverging map centred at 0.

    Args:
        image: (H0, W0, 3) float RGB in [0, 1], the original image.
        roi: the ROI as a (H0, W0) mask or a list of (N, 2) polygons in image pixels.
        teacher_full, student_full: (h, w) predictions on the full image, any resolution.
        teacher_crop, student_crop: (h', w') predictions on the crop view, any resolution.
        crop_box: ``[x1, y1, x2, y2]`` in image pixels.
        names: labels of the two models (the baseline first).
    Returns:
        ``{"<view>/<name>_second_order", "<view>/difference", "<view>/roi"}`` for view in full, crop:
        the arrays drawn, at the student's prediction resolution of that view.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"plot_instance_panels: image must be (H, W, 3), got {image.shape}")
    height, width = image.shape[:2]
    full_roi = _roi_mask(roi, height, width)
    x1, y1, x2, y2 = box = pixel_box(crop_box, width, height, "plot_instance_panels")
    views = {
        "full": (image, full_roi, teacher_full, student_full),
        "crop": (image[y1:y2, x1:x2], full_roi[y1:y2, x1:x2], teacher_crop, student_crop),
    }
    drawn: dict[str, np.ndarray] = {}
    # every panel of a row shows its view with the view's own aspect ratio, whatever the prediction's grid
    ratios = [height / width, (y2 - y1) / (x2 - x1)]
    figure, axes = _panel_grid(ratios, title)
    for row, (view, (picture, picture_roi, teacher, student)) in enumerate(views.items()):
        compared = _compare_on_student_grid(view, teacher, student, picture_roi, names)
        drawn[f"{view}/roi"] = compared.roi
        for name, response in compared.responses.items():
            drawn[f"{view}/{name}_second_order"] = response
        drawn[f"{view}/difference"] = compared.difference
        _draw_view_row(figure, axes[row], view, picture, picture_roi, box if view == "full" else None, ratios[row],
                       names, compared)
    for axis in axes.ravel():
        axis.set_xticks([])
        axis.set_yticks([])
    figure.text(0.5, 0.935 if title else 0.96,
                "outputs: each on its own 2-98% range; L = second-order magnitude of the ROI-quantile-normalized "
                "output (what DCS/CCS score), one square-root scale per view; difference: red = more L than the baseline",
                ha="center", fontsize=9, color="0.3")
    if title:
        figure.suptitle(title, y=0.99)
    _save(figure, out_png, dpi=90)
    return drawn


class _Compared(NamedTuple):
    """One view of the two models on the student's prediction grid, with what the panels draw of it."""

    teacher: np.ndarray
    student: np.ndarray
    roi: np.ndarray
    #: second-order response by model name, the baseline first
    responses: dict[str, np.ndarray]
    difference: np.ndarray


def _panel_grid(ratios: Sequence[float], title: str | None) -> tuple[Figure, np.ndarray]:
    """The figure and its (2, 6) axes: one row per view, each row as tall as its view's aspect ratio."""
    panel = 3.0
    figure = Figure(figsize=(6 * panel + 3.0, panel * sum(ratios) + 1.6))
    grid = figure.add_gridspec(2, 6, height_ratios=ratios, left=0.01, right=0.94, bottom=0.02,
                               top=0.86 if title else 0.9, wspace=0.36, hspace=0.3)
    return figure, np.array([[figure.add_subplot(grid[row, column]) for column in range(6)] for row in range(2)])


def _compare_on_student_grid(view: str, teacher: np.ndarray, student: np.ndarray, picture_roi: np.ndarray,
                             names: tuple[str, str]) -> _Compared:
    """Both (h, w) predictions of ``view`` on the student's grid, the ROI resized to it, both responses and
    student minus teacher; ``ValueError`` unless both are 2-D."""
    teacher_name, student_name = names
    teacher, student = np.asarray(teacher, np.float64), np.asarray(student, np.float64)
    if teacher.ndim != 2 or student.ndim != 2:
        raise ValueError(f"plot_instance_panels: {view} predictions must be (h, w), got {teacher.shape}, {student.shape}")
    if teacher.shape != student.shape:
        # compare on the student's grid
        teacher = cv2.resize(teacher, (student.shape[1], student.shape[0]), interpolation=cv2.INTER_LINEAR)
    roi_here = _resize_mask(picture_roi, student.shape)
    responses = {teacher_name: _response(teacher, roi_here), student_name: _response(student, roi_here)}
    return _Compared(teacher, student, roi_here, responses, responses[student_name] - responses[teacher_name])


def _draw_view_row(figure: Figure, axes: np.ndarray, view: str, picture: np.ndarray, picture_roi: np.ndarray,
                   crop_rect: Sequence[int] | None, ratio: float, names: tuple[str, str], compared: _Compared) -> None:
    """One row of six panels: the picture with its ROI (and ``crop_rect``, the crop box, on the full view),
    both outputs, both second-order responses on one scale, and their difference."""
    teacher_name, student_name = names
    roi_here, responses, difference = compared.roi, compared.responses, compared.difference
    aspect = ratio * compared.student.shape[1] / compared.student.shape[0]

    axis = axes[0]
    axis.imshow(np.clip(picture, 0, 1), aspect=ratio * picture.shape[1] / picture.shape[0])
    _outline(axis, picture_roi)
    if crop_rect is not None:
        x1, y1, x2, y2 = crop_rect
        axis.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, edgecolor="cyan", linewidth=1.5, linestyle="--"))
    axis.set_title(f"{view} view" + (": ROI, crop box" if view == "full" else ": ROI"))
    for column, (name, prediction) in enumerate(((teacher_name, compared.teacher), (student_name, compared.student)),
                                                start=1):
        low, high = _display_range(prediction)
        axes[column].imshow(prediction, cmap="magma", vmin=low, vmax=high, aspect=aspect)
        _outline(axes[column], roi_here, "white")
        axes[column].set_title(f"{name}: output")
    roi_values = np.concatenate([r[roi_here] for r in responses.values()]) if roi_here.any() else np.zeros(1)
    top = float(max(np.percentile(roi_values, 99), 1e-12))
    for column, (name, response) in enumerate(responses.items(), start=3):
        # square-root colour scale: L is heavy-tailed, a linear one leaves all but the peaks black
        shown = axes[column].imshow(response, cmap="inferno", norm=PowerNorm(0.5, vmin=0.0, vmax=top), aspect=aspect)
        _outline(axes[column], roi_here, "cyan")
        axes[column].set_title(f"{name}: second-order L")
    _colorbar(figure, axes[4], shown)
    inside = difference[roi_here] if roi_here.any() else difference.ravel()
    bound = float(max(np.percentile(np.abs(inside), 99), 1e-12))  # a few border pixels must not wash it out
    shown = axes[5].imshow(difference, cmap=DIFFERENCE_CMAP, vmin=-bound, vmax=bound, aspect=aspect)
    _outline(axes[5], roi_here, "black")
    axes[5].set_title(f"L: {student_name} \u2212 {teacher_name}")
    _colorbar(figure, axes[5], shown)


# --- boundary masks --------------------------------------------------------------------------


def _luminance(image: np.ndarray) -> np.ndarray:
    return image[..., 0] * 0.299 + image[..., 1] * 0.587 + image[..., 2] * 0.114


def _zoom_window(band: np.ndarray, height: int, width: int) -> tuple[int, int, int, int]:
    """``[x1, y1, x2, y2]`` of a square window (1/5 of the short side) where the boundary band is densest."""
    side = max(16, min(height, width) // 5)
    side = min(side, height, width)
    if not band.any():
        return 0, 0, side, side
    density = cv2.boxFilter(band.astype(np.float32), -1, (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)
    cy, cx = np.unravel_index(int(np.argmax(density)), density.shape)
    x1 = int(np.clip(cx - side // 2, 0, width - side))
    y1 = int(np.clip(cy - side // 2, 0, height - side))
    return x1, y1, x1 + side, y1 + side


def plot_boundary_masks(
    image: np.ndarray,
    roi: np.ndarray | Sequence[np.ndarray],
    out_png: Path | str,
    prediction: np.ndarray | None = None,
    title: str | None = None,
) -> dict[str, np.ndarray]:
    """ROI, ring, guard, edge and seam of the distillation loss over the image (two panels).

    Masks are computed at the image's resolution with :func:`mirage_gsd.geometry.boundary_masks`
    and :func:`mirage_gsd.geometry.edge_seam`; resize the image (and the ROI) to the processing
    size first to see what the loss sees. The edge/seam split needs a response: the second-order
    magnitude of ``prediction`` (a teacher's (h, w) output, resized to the image) or, without
    one, of the image luminance.

    Args:
        image: (H, W, 3) float RGB in [0, 1].
        roi: (H, W) mask or a list of (N, 2) polygons in image pixels.
    Returns:
        ``{"roi", "ring", "guard", "edge", "seam"}`` as bool (H, W) arrays.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"plot_boundary_masks: image must be (H, W, 3), got {image.shape}")
    height, width = image.shape[:2]
    roi_mask = _roi_mask(roi, height, width)
    if prediction is None:
        source, source_name = _luminance(image.astype(np.float64)), "image luminance"
    else:
        source = np.asarray(prediction, dtype=np.float64)
        if source.ndim != 2:
            raise ValueError(f"plot_boundary_masks: prediction must be (h, w), got {source.shape}")
        if source.shape != (height, width):
            source = cv2.resize(source, (width, height), interpolation=cv2.INTER_LINEAR)
        source_name = "teacher prediction"
    masks = G.boundary_masks(torch.from_numpy(roi_mask)[None, None])
    response = G.second_order(torch.from_numpy(source)[None, None])
    edge, seam = G.edge_seam(masks["ring"], response)
    drawn = {
        "roi": roi_mask,
        "ring": masks["ring"][0, 0].numpy() > 0.5,
        "guard": masks["guard"][0, 0].numpy() > 0.5,
        "edge": edge[0, 0].numpy() > 0.5,
        "seam": seam[0, 0].numpy() > 0.5,
    }
    zoom = _zoom_window(drawn["edge"] | drawn["seam"], height, width)
    panel_width = min(6.0, max(3.5, width / 110))
    figure = Figure(figsize=(3 * panel_width + 0.3, panel_width * height / width + 1.2))
    axes = figure.subplots(1, 3, gridspec_kw={"left": 0.01, "right": 0.99, "bottom": 0.02, "top": 0.82, "wspace": 0.04})
    base = 0.55 * np.clip(image, 0, 1) + 0.45 * np.clip(image, 0, 1).mean(-1, keepdims=True)  # desaturated
    zx1, zy1, zx2, zy2 = zoom
    for axis, layers, label, window in (
        (axes[0], ("ring", "guard"), "ring and guard", None),
        (axes[1], ("edge", "seam", "guard"), "edge + seam (= ring)", None),
        (axes[2], ("edge", "seam", "guard"), "zoom on the dashed box", zoom),
    ):
        overlay = base.copy()
        overlay[drawn["roi"]] = 0.6 * overlay[drawn["roi"]] + 0.4 * np.array(MASK_COLOURS["roi"])
        for layer in layers:
            overlay[drawn[layer]] = MASK_COLOURS[layer]
        if window is not None:
            overlay = overlay[zy1:zy2, zx1:zx2]
        axis.imshow(overlay, interpolation="nearest")
        axis.set_title(label, fontsize=10)
        axis.set_xticks([])
        axis.set_yticks([])
        if window is None:
            handles = [Patch(color=MASK_COLOURS["roi"], alpha=0.6, label=f"ROI ({int(drawn['roi'].sum())} px)")]
            handles += [Patch(color=MASK_COLOURS[layer], label=f"{layer} ({int(drawn[layer].sum())} px)") for layer in layers]
            axis.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.85)
    axes[1].add_patch(Rectangle((zx1 - 0.5, zy1 - 0.5), zx2 - zx1, zy2 - zy1, fill=False, edgecolor="white",
                                linewidth=1.5, linestyle="--"))
    figure.text(0.5, 0.91, f"ring = dilate(ROI, 7x7) \u2212 ROI;  guard = the next pixel (3x3);  edge = ring pixels "
                f"with the top 10% |L| of the {source_name};  seam = ring \u2212 edge", ha="center", fontsize=9, color="0.3")
    if title:
        figure.suptitle(title, y=0.99)
    _save(figure, out_png, dpi=100)
    return drawn


def plot_mask_examples(examples: Sequence[Mapping[str, Any]], threshold: float, out_png: Path | str,
                       title: str | None = None) -> Path:
    """A mirage mask on a few instances, one row per instance and view: the image with the painted ROI
    outlined (yellow), the probability ``m`` and the gate ``m'`` with the outline of ``m >= threshold``
    (white: where the gate starts), and a legend. ``examples``: ``{"id", "full": {...}, "crop": {...}}``
    with ``image`` (3, H, W), ``mask`` and ``gate`` (1, H, W) in [0, 1] and ``roi`` (1, H, W) tensors."""
    from matplotlib.lines import Line2D

    views = [view for view in ("full", "crop") if examples and view in examples[0]]
    rows = [(example, view) for example in examples for view in views]
    figure = Figure(figsize=(7.2, 1.9 * max(1, len(rows)) + 0.6))
    FigureCanvasAgg(figure)
    axes = np.atleast_2d(figure.subplots(max(1, len(rows)), 3, squeeze=False))
    for row, (example, view) in zip(axes, rows, strict=False):
        maps = example[view]
        roi = maps["roi"][0].numpy() > 0.5
        mask = maps["mask"][0].numpy()
        row[0].imshow(maps["image"].permute(1, 2, 0).clamp(0, 1).numpy())
        _outline(row[0], roi)
        row[0].set_ylabel(f"{example['id']}\n{view}", fontsize=7)
        row[1].imshow(mask, cmap="viridis", vmin=0, vmax=1)
        row[2].imshow(maps.get("gate", maps["mask"])[0].numpy(), cmap="viridis", vmin=0, vmax=1)
        if mask.max() >= threshold:
            row[2].contour(mask, levels=[threshold], colors="white", linewidths=0.8)
        _outline(row[2], roi)
    for axis, label in zip(axes[0], ("image, painted ROI", "m (the mask)", f"m' (the gate), m >= {threshold:g}"),
                           strict=True):
        axis.set_title(label, fontsize=8)
    for axis in axes.flat:
        axis.set_xticks([])
        axis.set_yticks([])
    figure.legend(handles=[Line2D([], [], color="yellow", lw=1, label="painted ROI (truth)"),
                           Line2D([], [], color="white", lw=1, label=f"m >= {threshold:g}: the tamed answer")],
                  loc="lower center", ncol=2, fontsize=7, facecolor="0.3", labelcolor="white")
    if title:
        figure.suptitle(title, fontsize=8)
    figure.tight_layout(rect=(0, 0.05, 1, 0.97 if title else 1))
    return _save(figure, out_png)
