"""Paintings: the real object's appearance from this very camera, laid on its flat support.

:class:`PaintCue` says how paint differs from the real object (texture showing through, an
outline, a missing or misplaced shadow, posterized shading, lower contrast, grain);
:func:`painted_parts` finds the body and shadow a painting copies, :func:`check_scene` rejects
views where it would be hidden or overlapped, :func:`compose` paints it, and
:func:`outline_polygons` turns its region into LabelMe ``illu`` polygons.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mirage_gsd.world.layouts import Layout, Support
from mirage_gsd.world.primitives import Primitive
from mirage_gsd.world.rendering import FACES, Render, shadow_tests

SHADOW_MODES = ("real", "none", "rotated")


@dataclass(frozen=True)
class PaintCue:
    """How a painting differs from the real object it copies (0 / 1 / "real" switch a cue off).

    texture_through: exponent on the support's albedo ratio multiplied into the paint (tile grout,
        lane markings and grain show through); border_px: width of a painted outline in full-view
        pixels (scaled with the zoom of a crop view) of albedo ``border_color`` blended at
        ``border_strength``; shadow: "real" paints the true cast shadow, "none" paints none,
        "rotated" paints the shadow of a sun turned by +-``shadow_rotation_deg`` about the vertical;
        posterize: shading levels of the painted object (0: smooth); contrast: scale of the paint's
        deviation from its mean; grain: std of per-pixel multiplicative speckle.
    """

    texture_through: float = 0.6
    border_px: float = 1.0
    border_strength: float = 0.85
    border_color: tuple[float, float, float] = (0.8, 0.8, 0.75)
    shadow: str = "none"
    shadow_rotation_deg: float = 120.0
    posterize: int = 0
    contrast: float = 1.0
    grain: float = 0.0

    def __post_init__(self):
        if self.shadow not in SHADOW_MODES:
            raise ValueError(f"PaintCue.shadow must be one of {SHADOW_MODES}, got {self.shadow!r}")
        if self.texture_through < 0 or self.border_px < 0 or self.grain < 0 or self.contrast <= 0 or self.posterize < 0:
            raise ValueError(f"PaintCue: strengths must be >= 0 (contrast > 0), got {self}")


@dataclass(eq=False)
class Illusion:
    uid: int  # the object painted (real in the twin)
    support: Support
    kind: str
    alt_sun: np.ndarray  # the sun a "rotated" painted shadow follows
    nested_uid: int | None = None
    texture_ref: float | None = None  # median support luminance under the paint (full view)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb @ np.array([0.2126, 0.7152, 0.0722])


def _shadow_from(prims: Sequence[Primitive], view: Render, mask: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of ``mask`` that ``prims`` hide from ``sun``."""
    out = np.zeros(mask.shape, dtype=bool)
    rows = np.nonzero(mask.ravel())[0]
    if rows.size == 0:
        return out
    points, normals = view.points.reshape(-1, 3)[rows], view.normals.reshape(-1, 3)[rows]
    blocked, _, _ = shadow_tests(prims, points, normals, sun, set())
    out.ravel()[rows] = blocked
    return out


def painted_parts(layout: Layout, twin: Render, flat: Render, illusion: Illusion, cue: PaintCue):
    """(object part, shadow part): (H, W) bool masks of the pixels the painting covers."""
    on_support = flat.surface == illusion.support.surface
    body = (twin.uid == illusion.uid) & on_support
    if cue.shadow == "real":
        shadow = twin.shadow_by[illusion.uid] & (twin.surface == illusion.support.surface)
    elif cue.shadow == "rotated":
        shadow = _shadow_from(layout.object(illusion.uid).prims, flat, on_support, illusion.alt_sun)
    else:
        shadow = np.zeros_like(body)
    return body, shadow & on_support & ~body


def check_scene(layout: Layout, twin: Render, flat: Render, illusions: list[Illusion], parts) -> str | None:
    """Why these painted regions are unusable (None: usable)."""
    kernel = np.ones((7, 7), np.uint8)
    regions = [body | shadow for body, shadow in parts]
    tracked = {ill.uid for ill in illusions} | {ill.nested_uid for ill in illusions if ill.nested_uid is not None}
    for j, (illusion, (body, _shadow)) in enumerate(zip(illusions, parts, strict=True)):
        region = regions[j]
        problem = _region_problem(region, body, twin, illusion)
        if problem:
            return problem
        near = cv2.dilate(region.astype(np.uint8), kernel).astype(bool)
        allowed = {illusion.uid, illusion.support.surface // FACES}
        if illusion.nested_uid is not None:
            allowed.add(illusion.nested_uid)
        for view in (twin, flat):
            problem = _surroundings_problem(view, near, allowed, tracked)
            if problem:
                return problem
        for k, other in enumerate(illusions):
            if k != j and (near & regions[k]).any():
                return "touching"
            if k != j and twin.shadow_by[other.uid][near].any():
                return "cross shadow"
    return None


def _region_problem(region: np.ndarray, body: np.ndarray, twin: Render, illusion: Illusion) -> str | None:
    """Why one painted region is unusable on its own: its size, its body cut, the image border."""
    height, width = twin.depth.shape
    area = int(region.sum())
    if area < max(64, 0.004 * height * width) or area > 0.3 * height * width:
        return "size"
    if body.sum() < 0.7 * (twin.uid == illusion.uid).sum():
        return "cut"
    if region[:2].any() or region[-2:].any() or region[:, :2].any() or region[:, -2:].any():
        return "image border"
    return None


def _surroundings_problem(view: Render, near: np.ndarray, allowed: set[int], tracked: set[int]) -> str | None:
    """Why a region's surroundings ``near`` in ``view`` make it unusable: structure other than the
    ``allowed`` objects, or shadow other than their own."""
    foreign = ~np.isin(view.uid[near], sorted(allowed))
    if (view.structure[near] & foreign).any():
        return "occluded"
    own_shadows = np.zeros(near.sum(), dtype=bool)
    for uid in tracked & allowed:
        if uid in view.shadow_by:
            own_shadows |= view.shadow_by[uid][near]
    if (view.shadow_any[near] & ~own_shadows).any():
        return "shadowed"
    return None


def _simplify(contour: np.ndarray) -> np.ndarray | None:
    approx = cv2.approxPolyDP(contour, 0.7, True).reshape(-1, 2)
    if len(approx) >= 3:
        return approx
    points = contour.reshape(-1, 2)
    return points if len(points) >= 3 else None


def outline_polygons(region: np.ndarray, paintable: np.ndarray, nested: np.ndarray | None):
    """Outline polygons of a painted region and its nested exclusions.

    -> (outer polygons, exclusion polygons, final region) with (k, 2) int arrays in (x, y) pixels,
    or a reason string. Specks under 24 px are dropped, small paintable holes filled."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(region.astype(np.uint8), connectivity=8)
    keep = [i for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= 24]
    region = np.isin(labels, keep)
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outers = [p for p in (_simplify(c) for c in contours) if p is not None]
    if not outers:
        return "no outline"
    filled = np.zeros(region.shape, np.uint8)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    holes = filled.astype(bool) & ~region
    count, labels, stats, _ = cv2.connectedComponentsWithStats(holes.astype(np.uint8), connectivity=4)
    exclusions = []
    for i in range(1, count):
        hole = labels == i
        if nested is not None and (hole & nested).sum() >= 0.5 * hole.sum() and hole.sum() >= 12:
            contour, _ = cv2.findContours(hole.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            polygon = _simplify(max(contour, key=len))
            if polygon is None or hole.sum() < 20 or cv2.contourArea(polygon.astype(np.float32)) < 12:
                return "nested object too small"
            exclusions.append(polygon)
        elif hole.sum() <= 12 and paintable[hole].all():
            region = region | hole
        else:
            return "hole"
    return outers, exclusions, region


def compose(twin: Render, flat: Render, illusions: list[Illusion], parts, regions, cue: PaintCue, zoom: float,
             rng: np.random.Generator | None) -> np.ndarray:
    """The painted scene in linear RGB: the flat view with each region repainted."""
    color = flat.color.copy()
    for illusion, (body, shadow), region in zip(illusions, parts, regions, strict=True):
        if not region.any():
            continue
        twin_direct = twin.lit - twin.sky
        # the twin's look as the painter saw it: only the painted object's own shadow darkens it
        own_light = twin.sky + twin_direct * ~twin.shadow_by[illusion.uid][..., None]
        base = twin.albedo * own_light
        if cue.shadow != "real":
            base = np.where(shadow[..., None], flat.albedo * flat.sky, base)
        paint = base[region] / np.maximum(flat.lit[region], 1e-6)
        in_body = body[region]
        if cue.posterize and in_body.any():
            shading = _luminance(own_light[region][in_body])
            step = shading.max() / cue.posterize
            levels = np.maximum(np.round(shading / step), 1) * step
            paint[in_body] *= (levels / np.maximum(shading, 1e-6))[:, None]
        if cue.contrast != 1.0:
            mean = paint.mean(0, keepdims=True)
            paint = mean + cue.contrast * (paint - mean)
        if cue.texture_through > 0:
            under = _luminance(flat.albedo[region])
            if illusion.texture_ref is None:
                illusion.texture_ref = float(np.median(under))
            ratio = np.clip(under / max(illusion.texture_ref, 1e-6), 0.2, 5.0)
            paint *= (ratio**cue.texture_through)[:, None]
        if cue.grain > 0 and rng is not None:
            paint *= 1 + cue.grain * rng.standard_normal((len(paint), 1))
        width_px = int(round(cue.border_px * zoom))
        if width_px > 0 and cue.border_strength > 0:
            contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            filled = np.zeros(region.shape, np.uint8)
            cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
            inner = cv2.erode(filled, np.ones((2 * width_px + 1, 2 * width_px + 1), np.uint8), borderValue=0)
            band = (filled.astype(bool) & ~inner.astype(bool))[region]
            outline = np.asarray(cue.border_color, dtype=np.float64)[None]
            paint[band] = (1 - cue.border_strength) * paint[band] + cue.border_strength * outline
        color[region] = np.clip(paint, 0, 1) * flat.light[region]
    return color
