"""Labelled RGB panels of what DCS/CCS score on an instance, teacher beside student.

:func:`draw_panels` turns a few instances' predictions as scored (the full view's resampled into the
crop box, the crop view's) into one panel each, laid out by :func:`panel_layout`: the images with the
ROI and the crop box outlined, both networks' depth, and ``L = second_order(quantile_normalize(x, ROI))``
(:func:`second_order_maps`) with titles, row labels, a colour bar per map kind and a legend.
:func:`panel_items` takes an instance's arguments from a validation batch and :func:`draw_groups`
draws several batches' at once. Drawing is torch/numpy/OpenCV, labels included (no matplotlib), so
it stays a small share of the validation pass it shows (``bench/val_images.py``); the callback that
draws them at each validation is :class:`mirage_gsd.callbacks.val_images.ValidationImages`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import cv2
import numpy as np
import torch

from mirage_gsd import geometry as G

PANEL_GAP = 2  # background pixels between tiles
BACKGROUND = 255  # white, as the world report's matplotlib figures
TEXT_COLOUR = (0, 0, 0)
ROI_OUTLINE = (255, 220, 0)  # RGB yellow
CROP_BOX_OUTLINE = (0, 255, 255)  # RGB cyan
OUTSIDE_ROI_SHADE = 0.35  # L outside the ROI is not scored: drawn dimmed
L_RANGE_FLOOR = 1e-3  # the top of the L colour range at least: a flat ROI is drawn dark, not stretched
DEPTH_COLORMAP = cv2.COLORMAP_MAGMA  # as mirage_gsd.benchmark.viz draws outputs
SECOND_ORDER_COLORMAP = cv2.COLORMAP_INFERNO  # and L, on a square-root scale
# tiles are drawn 112-256 px wide whatever the prediction size (the titles fit, the PNGs stay small):
# a 42x56 tile is enlarged by whole pixels (nearest, so no smoothing is added), a 480x640 one shrunk
# by area (drawn at native size, a 480x640 run's panel was 960x3200)
MIN_TILE_WIDTH, MAX_TILE_WIDTH = 112, 256
FONT, FONT_SCALE, LINE = cv2.FONT_HERSHEY_SIMPLEX, 0.4, 14  # ~8-px letters, a 14-px line
ROW_LABEL_WIDTH = 64
BAR_WIDTH, BAR_LABELS = 10, 48  # a colour bar and its tick labels to its right
COLUMN_TITLES = ("image", "teacher depth", "student depth", "depth", "teacher L", "student L", "L")
ROW_LABELS = (("crop", "view"), ("full", "view"))
LEGEND = ("L: second-order magnitude of the ROI-quantile-normalized depth, what DCS/CCS score "
          "(square-root colour scale, one range for the 4 L tiles; dimmed outside the ROI, which is "
          "not scored). Depth: one 2-98% range per row for teacher and student. Outlines: ROI (yellow), "
          "crop box (cyan). Full view row: the full-image prediction resampled into the crop box, as scored.")


def second_order_maps(predictions: torch.Tensor, roi: torch.Tensor) -> torch.Tensor:
    """``L(QN(x))`` as the score computes it: quantile-normalize over the ROI, then second order.

    ``predictions`` (B, 1, h, w), ``roi`` (B, 1, h, w) or (1, 1, h, w) -> (B, 1, h, w) float64.
    """
    G.check_map(predictions, "predictions")
    G.check_map(roi, "roi")
    roi = roi.expand_as(predictions)
    # float64 from the first op: autocast never casts a float64 tensor, so it cannot lower this precision
    return G.second_order(G.quantile_normalize(predictions.double(), roi))


@functools.cache
def colour_table(colormap: int) -> np.ndarray:
    """OpenCV's ``colormap`` as a (1, 256, 3) uint8 RGB table for ``cv2.LUT`` (a third of the time of
    ``cv2.applyColorMap`` or a torch index on the panels' small tiles)."""
    levels = np.arange(256, dtype=np.uint8)[:, None]
    return np.ascontiguousarray(cv2.applyColorMap(levels, colormap)[None, :, 0, ::-1])


def _colour(values: torch.Tensor, low: torch.Tensor, high: torch.Tensor, colormap: int, power: float = 1.0) -> np.ndarray:
    """(K, C, h, w) values over ``[low, high]`` (K,) -> (K, C, h, w, 3) uint8 RGB."""
    low, high = low.view(-1, 1, 1, 1), high.view(-1, 1, 1, 1)
    scaled = ((values - low) / (high - low).clamp_min(1e-12)).clamp(0.0, 1.0) ** power
    levels = (scaled * 255).round().to(torch.uint8).numpy().reshape(-1, values.shape[-1], 1)
    return cv2.LUT(np.repeat(levels, 3, axis=2), colour_table(colormap)).reshape(*values.shape, 3)


def _stacked_quantile(x: torch.Tensor, mask: torch.Tensor, q: list[float]) -> torch.Tensor:
    """Quantiles over all C maps of each sample: (K, C, h, w) with a mask of that shape -> (K, Q)."""
    k, c, h, w = x.shape
    return G.masked_quantile(x.reshape(k, 1, c * h, w), mask.reshape(k, 1, c * h, w), q)


def _pictures(images: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    """(K, 3, H, W) float in [0, 1] -> (K, h, w, 3) uint8 RGB at ``size`` (writable, for OpenCV's drawing)."""
    if tuple(images.shape[-2:]) != size:
        images = torch.nn.functional.interpolate(images, size, mode="area")
    return (images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy().copy()


def _outline(tile: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> None:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(tile, contours, -1, colour, 1)


def _put_text(canvas: np.ndarray, text: str, left: int, baseline: int) -> None:
    """Every label of a panel goes through here (tests record the calls)."""
    cv2.putText(canvas, text, (left, baseline), FONT, FONT_SCALE, TEXT_COLOUR, 1, cv2.LINE_AA)


def _text_width(text: str) -> int:
    return cv2.getTextSize(text, FONT, FONT_SCALE, 1)[0][0]


def _wrapped(text: str, width: int) -> list[str]:
    """``text`` in lines of at most ``width`` pixels, broken at spaces."""
    lines: list[str] = []
    for word in text.split():
        if lines and _text_width(f"{lines[-1]} {word}") <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines


def _tile_size(height: int, width: int) -> tuple[int, int]:
    """The (h, w) a (height, width) map is drawn at: whole-pixel enlargement up to 112 px wide, an
    area shrink down to 256 px wide, the aspect kept."""
    if width < MIN_TILE_WIDTH:
        factor = -(-MIN_TILE_WIDTH // width)
        return height * factor, width * factor
    if width > MAX_TILE_WIDTH:
        return max(1, round(height * MAX_TILE_WIDTH / width)), MAX_TILE_WIDTH
    return height, width


def _shown(tile: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if tile.shape[:2] == size:
        return tile
    shrink = size[1] < tile.shape[1]
    return cv2.resize(tile, (size[1], size[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_NEAREST)


@dataclasses.dataclass(frozen=True)
class PanelLayout:
    """Where a panel's parts lie, in pixels (``(top, left)`` corners): ``tiles[row][column]`` for
    the 2 rows (crop view, full view) of 5 tiles (image, teacher depth, student depth, teacher L,
    student L), each ``tile`` (h, w) large; ``bars[row]`` the (depth, L) colour bars of a row, each
    ``tile[0]`` high and ``BAR_WIDTH`` wide; ``legend`` the baselines' top."""

    shape: tuple[int, int, int]
    tile: tuple[int, int]
    tiles: tuple[tuple[tuple[int, int], ...], ...]
    bars: tuple[tuple[tuple[int, int], tuple[int, int]], ...]
    column_lefts: tuple[int, ...]
    legend_lines: tuple[str, ...]
    legend_top: int


@functools.cache
def panel_layout(height: int, width: int) -> PanelLayout:
    """The layout of a :func:`draw_panels` panel for (height, width) predictions: a title line, the
    column titles, two rows of tiles with a colour bar after the depth tiles and after the L tiles,
    row labels on the left, the legend under the tiles."""
    tile_h, tile_w = _tile_size(height, width)
    bar_column = BAR_WIDTH + BAR_LABELS
    # image | teacher depth | student depth | depth bar | teacher L | student L | L bar
    widths = (tile_w, tile_w, tile_w, bar_column, tile_w, tile_w, bar_column)
    lefts, left = [], ROW_LABEL_WIDTH
    for column_width in widths:
        lefts.append(left)
        left += column_width + PANEL_GAP
    panel_width = left + PANEL_GAP
    top = 2 * LINE + 4  # the title line, then the column titles
    tops = (top, top + tile_h + PANEL_GAP)
    legend = tuple(_wrapped(LEGEND, panel_width - 8))
    legend_top = tops[1] + tile_h + 6
    panel_height = legend_top + LINE * len(legend) + 4
    tile_columns = (0, 1, 2, 4, 5)
    return PanelLayout(
        shape=(panel_height, panel_width, 3), tile=(tile_h, tile_w),
        tiles=tuple(tuple((row_top, lefts[c]) for c in tile_columns) for row_top in tops),
        bars=tuple(((row_top, lefts[3]), (row_top, lefts[6])) for row_top in tops),
        column_lefts=tuple(lefts), legend_lines=legend, legend_top=legend_top)


def panel_shape(height: int, width: int) -> tuple[int, int, int]:
    """(H, W, 3) of a :func:`draw_panels` panel for (height, width) crop predictions."""
    return panel_layout(height, width).shape


def panel_tiles(panel: np.ndarray, height: int, width: int) -> np.ndarray:
    """(2, 5, h, w, 3): a :func:`draw_panels` panel's rows (crop view, full view) of tiles (image,
    teacher depth, student depth, teacher L, student L) at their drawn size, for (height, width) predictions."""
    layout = panel_layout(height, width)
    tile_h, tile_w = layout.tile
    return np.stack([np.stack([panel[top:top + tile_h, left:left + tile_w] for top, left in row]) for row in layout.tiles])


def _tick(value: float) -> str:
    """A colour bar's label in at most 6 characters: ``0.0105``, ``1.04``, ``1.1e-5``."""
    text = f"{value:.3g}"
    return text if len(text) <= 6 else f"{value:.1e}".replace("e-0", "e-").replace("e+0", "e")


def _colour_bar(panel: np.ndarray, top: int, left: int, height: int, colormap: int, ticks: list[tuple[float, str]]) -> None:
    """A vertical colour bar (the colormap's low end at the bottom) with labels at ``ticks``
    (position 0 = bottom .. 1 = top, text)."""
    levels = np.linspace(255, 0, height).round().astype(np.uint8)
    panel[top:top + height, left:left + BAR_WIDTH] = colour_table(colormap)[0, levels][:, None]
    for position, text in ticks:
        y = top + round((1 - position) * (height - 1))
        panel[y, left + BAR_WIDTH:left + BAR_WIDTH + 3] = TEXT_COLOUR  # the tick mark
        baseline = min(max(y + 4, top + 10), top + height - 2)  # the label centred on its tick, within the bar
        _put_text(panel, text, left + BAR_WIDTH + 5, baseline)


def _labels(panel: np.ndarray, layout: PanelLayout, title: str) -> None:
    """The title, the column titles, the row labels and the legend of one panel."""
    _put_text(panel, title, 4, LINE - 2)
    for left, name in zip(layout.column_lefts, COLUMN_TITLES, strict=True):
        _put_text(panel, name, left, 2 * LINE)
    for (row_top, _), words in zip((row[0] for row in layout.tiles), ROW_LABELS, strict=True):
        for line, word in enumerate(words):
            _put_text(panel, word, 4, row_top + layout.tile[0] // 2 + line * LINE)
    for line, text in enumerate(layout.legend_lines):
        _put_text(panel, text, 4, layout.legend_top + (line + 1) * LINE - 4)


def _outlined_pictures(crop: torch.Tensor, full: torch.Tensor, crop_roi: torch.Tensor, full_roi: torch.Tensor,
                       crop_box: torch.Tensor, image_size: torch.Tensor, tile: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The crop and full pictures at the drawn ``tile`` size with the ROI outlined, and the crop box
    on the full picture: 1-px lines drawn at the drawn size, neither blurred away nor fattened."""
    tile_h, tile_w = tile
    crop_pictures = _pictures(crop.float(), tile)
    full_pictures = _pictures(full.float(), tile)
    crop_rois = torch.nn.functional.interpolate((crop_roi > 0.5).float(), tile, mode="nearest") > 0.5
    full_rois = torch.nn.functional.interpolate((full_roi > 0.5).float(), tile, mode="nearest") > 0.5
    scale = torch.tensor([tile_w, tile_h, tile_w, tile_h], dtype=torch.float64) / image_size.double().repeat(1, 2)
    boxes = (crop_box.double() * scale).round().long().tolist()
    for index, (x1, y1, x2, y2) in enumerate(boxes):
        _outline(crop_pictures[index], crop_rois[index, 0].numpy(), ROI_OUTLINE)
        _outline(full_pictures[index], full_rois[index, 0].numpy(), ROI_OUTLINE)
        cv2.rectangle(full_pictures[index], (x1, y1), (x2 - 1, y2 - 1), CROP_BOX_OUTLINE, 1)
    return crop_pictures, full_pictures


def draw_panels(
    crop: torch.Tensor,
    full: torch.Tensor,
    crop_box: torch.Tensor,
    image_size: torch.Tensor,
    crop_roi: torch.Tensor,
    full_roi: torch.Tensor,
    teacher: tuple[torch.Tensor, torch.Tensor],
    student: tuple[torch.Tensor, torch.Tensor],
    ids: list[str] | None = None,
) -> np.ndarray:
    """K instances as uint8 RGB panels (K, *panel_shape(h, w)): two rows of five labelled tiles.

    Row 1, crop view: crop image with the ROI outlined | teacher | student depth (the raw outputs,
    one 2-98% range for both) | teacher L | student L. Row 2, full view where the score reads it
    (the full prediction resampled to the crop box): full image with the ROI and the crop box | the
    same four. ``L = second_order(quantile_normalize(prediction, ROI))``; the four L tiles share one
    square-root colour range (0 to the 99th percentile in the ROI, at least ``L_RANGE_FLOOR``), so
    views and models compare; outside the ROI (not scored) they are dimmed. A colour bar with its
    range follows the depth tiles and the L tiles of each row; a title (``ids[k]``), column titles,
    row labels and a legend say what each tile is (:func:`panel_layout`). Maps are computed at
    their own resolution and only then resized for display.

    Args (a validation batch's tensors, on the CPU):
        crop: (K, 3, h, w), full: (K, 3, Hf, Wf) float in [0, 1].
        crop_box: (K, 4) ``[x1, y1, x2, y2]`` in original pixels; image_size: (K, 2) ``(W0, H0)``.
        crop_roi: (K, 1, h, w), full_roi: (K, 1, Hf, Wf) in {0, 1}.
        teacher, student: ``(full_in_crop, crop)`` predictions, each (K, 1, h, w).
        ids: the instances' names for the titles.
    """
    G.check_map(crop_roi, "crop_roi")
    k, _, height, width = crop_roi.shape
    maps = torch.cat([teacher[1], student[1], teacher[0], student[0]], 1).double()  # crop T, S; full T, S
    if maps.shape != (k, 4, height, width):
        raise ValueError(f"draw_panels: teacher and student maps must be (K, 1, h, w) = {(k, 1, height, width)}, "
                         f"got {[tuple(m.shape) for m in (*teacher, *student)]}")
    roi = (crop_roi > 0.5).expand(k, 4, height, width)
    responses = second_order_maps(maps.reshape(4 * k, 1, height, width), roi.reshape(4 * k, 1, height, width))
    responses = responses.reshape(k, 4, height, width)
    # the L range: over the ROI (what is scored), or over every pixel where an instance has no ROI
    scored = torch.where(roi.flatten(1).any(1).view(-1, 1, 1, 1), roi, torch.ones_like(roi))
    l_top = _stacked_quantile(responses, scored, [0.99])[:, 0].clamp_min(L_RANGE_FLOOR)
    l_tiles = _colour(responses, torch.zeros_like(l_top), l_top, SECOND_ORDER_COLORMAP, power=0.5)
    l_tiles = np.where(roi[..., None].numpy(), l_tiles, (l_tiles * OUTSIDE_ROI_SHADE).astype(np.uint8))
    # the outputs: one range per view over teacher and student together (rows of (K * 2, 2, h, w))
    views = maps.reshape(2 * k, 2, height, width)
    low, high = _stacked_quantile(views, torch.ones(views.shape, dtype=torch.bool), [0.02, 0.98]).T
    depth_tiles = _colour(views, low, high, DEPTH_COLORMAP).reshape(k, 4, height, width, 3)
    depth_ranges = torch.stack([low, high], 1).reshape(k, 2, 2).tolist()  # [instance][view] = [low, high]

    layout = panel_layout(height, width)
    tile_h, tile_w = layout.tile
    crop_pictures, full_pictures = _outlined_pictures(crop, full, crop_roi, full_roi, crop_box, image_size, layout.tile)

    rows = [[crop_pictures, depth_tiles[:, 0], depth_tiles[:, 1], l_tiles[:, 0], l_tiles[:, 1]],
            [full_pictures, depth_tiles[:, 2], depth_tiles[:, 3], l_tiles[:, 2], l_tiles[:, 3]]]
    panels = np.full((k, *layout.shape), BACKGROUND, np.uint8)
    for index in range(k):
        panel = panels[index]
        for r, row in enumerate(rows):
            for (top, left), tiles in zip(layout.tiles[r], row, strict=True):
                panel[top:top + tile_h, left:left + tile_w] = _shown(tiles[index], layout.tile)
            (depth_top, depth_left), (l_top_px, l_left) = layout.bars[r]
            depth_low, depth_high = depth_ranges[index][r]
            _colour_bar(panel, depth_top, depth_left, tile_h, DEPTH_COLORMAP,
                        [(0.0, _tick(depth_low)), (1.0, _tick(depth_high))])
            top_value = float(l_top[index])
            # square-root scale: the bar's middle is a quarter of the top value
            _colour_bar(panel, l_top_px, l_left, tile_h, SECOND_ORDER_COLORMAP,
                        [(0.0, "0"), (0.5, _tick(top_value / 4)), (1.0, _tick(top_value))])
        title = f"{ids[index] if ids else 'validation instance'}: teacher vs student"
        _labels(panel, layout, title)
    return panels


Items = dict[str, Any]  # draw_panels' keyword arguments for a few instances, on the CPU


def panel_items(batch: dict, predictions: dict, indices: list[int]) -> Items:
    """:func:`draw_panels`' arguments for items ``indices`` of a validation batch (the data module's
    contract) and of its predictions ``{who: (full_in_crop, crop)}`` as scored, copied to the CPU."""
    def host(x: torch.Tensor) -> torch.Tensor:  # float32 at least: numpy has no bfloat16
        x = x[indices].detach()
        return x.to("cpu", torch.float64 if x.dtype == torch.float64 else torch.float32)

    items = {key: host(batch[key]) for key in ("crop", "full", "crop_box", "image_size", "crop_roi", "full_roi")}
    return items | {who: tuple(host(p) for p in predictions[who]) for who in ("teacher", "student")}


def _cat(values: list) -> Any:
    """Concatenate tensors, or tuples of tensors element by element, along the batch."""
    if isinstance(values[0], tuple):
        return tuple(torch.cat(parts) for parts in zip(*values, strict=True))
    return torch.cat(values)


def _merged(groups: list[tuple[list[str], Items]]) -> list[tuple[list[str], Items]]:
    """All groups as one (one :func:`draw_panels` call) when their views share one size."""
    sizes = {(tuple(items["crop"].shape[-2:]), tuple(items["full"].shape[-2:])) for _, items in groups}
    if len(groups) < 2 or len(sizes) > 1:
        return groups
    ids = [instance for group_ids, _ in groups for instance in group_ids]
    return [(ids, {key: _cat([items[key] for _, items in groups]) for key in groups[0][1]})]


def draw_groups(groups: list[tuple[list[str], Items]]) -> dict[str, np.ndarray]:
    """``{id: panel}`` for the instances ``groups`` (``(ids, panel_items(...))`` pairs) hold, in order:
    one :func:`draw_panels` call where their views share one size."""
    return {instance: panel for ids, items in _merged(groups)
            for instance, panel in zip(ids, draw_panels(**items, ids=ids), strict=True)}


__all__ = ["BACKGROUND", "Items", "PanelLayout", "colour_table", "draw_groups", "draw_panels", "panel_items", "panel_layout",
           "panel_shape", "panel_tiles", "second_order_maps"]
