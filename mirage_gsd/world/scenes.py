"""Scenes and negatives: a painted scene with its real twin and flat control, and real-object scenes.

:func:`make_scene` draws a layout, paints one or two objects (sometimes with a real object
standing on a painting: a nested exclusion) and renders the painting, the twin and the flat
control; :func:`make_negative` renders real objects only; :func:`render_view` renders a crop
view natively from the camera's crop. Every scene draws from its own ``numpy.random.Generator``
seeded by ``(seed, stream, index)``, so scenes can be made in any order or in parallel chunks
and the same seed gives the same bytes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import cv2
import numpy as np

from mirage_gsd.world.layouts import (
    HOLE_KINDS,
    OBJECT_KINDS,
    Layout,
    Support,
    WorldObject,
    boxes_overlap,
    build_setting,
    draw_seed,
    fits,
    place,
    random_color,
    screen_box,
)
from mirage_gsd.world.materials import Solid
from mirage_gsd.world.paint import Illusion, PaintCue, check_scene, compose, outline_polygons, painted_parts
from mirage_gsd.world.primitives import Box, Cylinder, Frame
from mirage_gsd.world.rendering import Render, render, render_without, tonemap

GENERATOR_VERSION = "1.0"
DEFAULT_SIZE = (144, 192)
SCENE_STREAM, NEGATIVE_STREAM = 0, 1


_KIND_WEIGHTS = {"box": 0.18, "steps": 0.12, "cylinder": 0.15, "cap": 0.13, "mound": 0.11, "pit": 0.12,
                 "dent": 0.1, "kerb": 0.09}
_WALL_KINDS = ("box", "cylinder", "cap", "mound", "pit", "dent")
_NESTABLE_KINDS = ("box", "steps", "cylinder", "kerb")


def _pick_kind(rng, allowed: Sequence[str]) -> str:
    weights = np.array([_KIND_WEIGHTS[k] for k in allowed])
    return str(allowed[int(rng.choice(len(allowed), p=weights / weights.sum()))])


def _kinds_for(support: Support, pool: Sequence[str] = OBJECT_KINDS) -> list[str]:
    kinds = [k for k in pool if support.accepts_holes or k not in HOLE_KINDS]
    if support.name.startswith("wall"):
        kinds = [k for k in kinds if k in _WALL_KINDS]
    return kinds


def _turned_sun(rng, sun: np.ndarray, degrees: float) -> np.ndarray:
    angle = math.radians(degrees) * (1 if rng.random() < 0.5 else -1)
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * sun[0] + s * sun[2], sun[1], -s * sun[0] + c * sun[2]])


def _structure_ids(view: Render) -> np.ndarray:
    return np.where(view.structure, view.uid, 0).astype(np.uint8)


@dataclass(eq=False)
class WorldScene:
    """A painted scene with its real twin and flat control, all (H, W) views of one layout."""

    seed: int
    index: int
    layout: Layout
    illusions: list[Illusion]
    cue: PaintCue
    painting: np.ndarray  # (H, W, 3) uint8 RGB
    twin: np.ndarray
    flat: np.ndarray
    depth: np.ndarray  # (H, W) float32 metres: the painted scene's, equal to the flat control's
    twin_depth: np.ndarray
    structure: np.ndarray  # (H, W) uint8 real-structure ids of the painted scene (= flat control)
    twin_structure: np.ndarray
    paint_mask: np.ndarray  # (H, W) uint8, j on illusion j's painted pixels (1-based)
    outlines: list[list[np.ndarray]]  # per illusion: outer polygons (k, 2), (x, y) pixels
    exclusions: list[list[np.ndarray]]  # per illusion: nested exclusion polygons
    attempts: int = 1
    wanted: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.index:05d}"

    @property
    def nested(self) -> bool:
        return any(ill.nested_uid is not None for ill in self.illusions)

    @property
    def two_surface(self) -> bool:
        return len({ill.support.name for ill in self.illusions}) > 1

    def shapes(self) -> list[dict]:
        polygons = [p for group in self.outlines for p in group] + [p for group in self.exclusions for p in group]
        return [{"label": "illu", "points": [[float(x), float(y)] for x, y in polygon], "group_id": None,
                 "description": "", "shape_type": "polygon", "flags": {}} for polygon in polygons]

    def labelme(self, image_path: str) -> dict:
        height, width = self.depth.shape
        return {"version": "5.4.1", "flags": {}, "shapes": self.shapes(), "imagePath": image_path,
                "imageData": None, "imageHeight": int(height), "imageWidth": int(width)}

    def meta(self, paths: dict | None = None) -> dict:
        shape_index, groups = 0, []
        for outline in self.outlines:
            groups.append(list(range(shape_index, shape_index + len(outline))))
            shape_index += len(outline)
        illusions = []
        for j, ill in enumerate(self.illusions):
            exclusion_ids = list(range(shape_index, shape_index + len(self.exclusions[j])))
            shape_index += len(self.exclusions[j])
            illusions.append({"uid": ill.uid, "kind": ill.kind, "support": ill.support.name,
                              "paint_value": j + 1, "area_px": int((self.paint_mask == j + 1).sum()),
                              "outline_shapes": groups[j], "exclusion_shapes": exclusion_ids,
                              "nested_uid": ill.nested_uid, "painted_shadow_sun": np.round(ill.alt_sun, 6).tolist()
                              if self.cue.shadow == "rotated" else None,
                              "texture_ref": None if ill.texture_ref is None else round(ill.texture_ref, 6)})
        return {"key": self.key, "kind": "scene", "seed": self.seed, "index": self.index,
                "generator_version": GENERATOR_VERSION, "size": list(self.depth.shape),
                "camera": self.layout.camera.to_dict(), "lighting": self.layout.lighting.to_dict(),
                "setting": self.layout.setting, "objects": [o.describe() for o in self.layout.objects],
                "illusions": illusions, "nested": self.nested, "two_surface": self.two_surface,
                "wanted": self.wanted, "attempts": self.attempts, "cue": asdict(self.cue), "paths": paths or {}}


@dataclass(eq=False)
class WorldNegative:
    seed: int
    index: int
    layout: Layout
    image: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32
    structure: np.ndarray  # (H, W) uint8 real-structure ids
    attempts: int = 1

    @property
    def key(self) -> str:
        return f"{self.index:05d}"

    def meta(self, paths: dict | None = None) -> dict:
        return {"key": self.key, "kind": "negative", "seed": self.seed, "index": self.index,
                "generator_version": GENERATOR_VERSION, "size": list(self.depth.shape),
                "camera": self.layout.camera.to_dict(), "lighting": self.layout.lighting.to_dict(),
                "setting": self.layout.setting, "objects": [o.describe() for o in self.layout.objects],
                "attempts": self.attempts, "paths": paths or {}}


def _place_nested(rng, layout: Layout, flat: Render, illusion: Illusion, region: np.ndarray) -> WorldObject | None:
    """A small real object standing inside the painted region, clear of the painted object's footprint."""
    painted = layout.object(illusion.uid)
    distance = cv2.distanceTransform(region.astype(np.uint8), cv2.DIST_L2, 5)
    offset = flat.points - painted.frame.origin
    normal = illusion.support.normal
    clearance = np.linalg.norm(offset - (offset @ normal)[..., None] * normal, axis=-1)  # distance along the support
    clearance -= painted.footprint + 0.1
    room = np.where(clearance > 0.05, distance, 0)
    rows, cols = np.nonzero((room >= 5) & (room >= 0.7 * room.max()))  # the deepest spots: biggest object
    if rows.size == 0:
        return None
    pick = int(rng.integers(rows.size))
    row, col = rows[pick], cols[pick]
    metres_per_px = float(flat.depth[row, col]) / layout.camera.fx
    radius = float(min(0.5 * distance[row, col] * metres_per_px, clearance[row, col], 0.25))
    tall = float(distance[row, col] - 2.0) * metres_per_px / math.cos(layout.camera.pitch) * 0.8
    if radius < 0.03 or tall < 0.05:
        return None
    height = float(rng.uniform(0.6, 1.0) * min(tall, 0.6))
    frame = Frame.on(flat.points[row, col], illusion.support.normal, rng.uniform(-math.pi, math.pi))
    material = Solid(random_color(rng), noise=0.08, seed=draw_seed(rng))
    uid = layout.next_uid()
    if rng.random() < 0.5:
        prims = [Cylinder(uid, material, frame=frame, radius=radius, height=height)]
        kind, params = "cylinder", {"radius": radius, "height": height}
    else:
        half = radius / math.sqrt(2)
        prims = [Box(uid, material, frame=frame, lo=np.array([-half, 0, -half]), hi=np.array([half, height, half]))]
        kind, params = "box", {"width": 2 * half, "depth": 2 * half, "height": height}
    nested = WorldObject(uid, kind, "nested", prims, support=illusion.support.name, frame=frame, footprint=radius,
                         params=params)
    if not fits(layout, nested, margin=0.02):
        return None
    layout.objects.append(nested)
    return nested


def _place_paintings(rng, layout: Layout, want_nested: bool, want_two: bool, near_wall: bool) -> list | str:
    """The painted objects placed in ``layout`` (one, or two on different supports), or why they do not fit."""
    supports = layout.supports
    pavements = [s for name, s in supports.items() if name.startswith("pavement")]
    first = pavements[int(rng.integers(len(pavements)))] if pavements and rng.random() < 0.25 else supports["ground"]
    pool = _NESTABLE_KINDS if want_nested else OBJECT_KINDS
    scale = (1.1, 1.5) if want_nested else (0.8, 1.25)  # a painting big enough to stand an object on
    rows, cols = ((0.5, 0.88), (0.2, 0.8)) if first.name == "ground" else ((0.25, 0.92), (0.05, 0.95))
    painted = [place(rng, layout, _pick_kind(rng, _kinds_for(first, pool)), "illusion", first, rows, cols, scale,
                      inside=True)]
    if painted[0] is None:
        return "no room for the painting"
    if want_two:
        options = [s for s in supports.values() if s.name != first.name and not s.name.startswith("wall")]
        if near_wall:
            options = [supports["wall_back"]]
        if options:
            second = options[int(rng.integers(len(options)))]
            rows = (0.08, 0.4) if second.name == "wall_back" else (0.2, 0.92)
            scale = (0.45, 0.75) if second.name == "plinth" else (0.6, 1.0)
            painted.append(place(rng, layout, _pick_kind(rng, _kinds_for(second)), "illusion", second,
                                  rows, (0.05, 0.95), scale, inside=True))
        if len(painted) < 2 or painted[1] is None:
            return "no room for a second painting"
    return painted


def _add_distractors(rng, layout: Layout, painted: list) -> None:
    """Zero to three real objects off the walls, each dropped again if its screen box nears a painting's."""
    supports = layout.supports
    boxes = [screen_box(layout.camera, obj) for obj in painted]
    for _ in range(int(rng.integers(0, 4))):
        candidates = [s for name, s in supports.items() if not name.startswith("wall")]
        support = candidates[int(rng.integers(len(candidates)))]
        obj = place(rng, layout, _pick_kind(rng, _kinds_for(support)), "distractor", support,
                     (0.2, 0.98), (0.0, 1.0), (0.7, 1.2), inside=False, tries=4)
        if obj is not None and any(boxes_overlap(screen_box(layout.camera, obj), b, 10) for b in boxes):
            layout.objects.remove(obj)


def _outlines(illusions: list[Illusion], parts, flat: Render, nested_mask: np.ndarray | None) -> tuple | str:
    """(outlines, exclusions, regions) of the paintings, one entry each, or why one cannot be outlined."""
    outlines, exclusions, regions = [], [], []
    for illusion, (body, shadow) in zip(illusions, parts, strict=True):
        paintable = flat.surface == illusion.support.surface
        result = outline_polygons(body | shadow, paintable, nested_mask if illusion.nested_uid is not None else None)
        if isinstance(result, str):
            return result
        outer, excluded, region = result
        if illusion.nested_uid is not None and not _exclusion_covered(outer, excluded):
            return "nested object not inside its painting"
        outlines.append(outer)
        exclusions.append(excluded)
        regions.append(region)
    return outlines, exclusions, regions


def _attempt(rng, seed: int, index: int, size, cue: PaintCue, want_nested: bool, want_two: bool,
             distractors: bool) -> WorldScene | str:
    near_wall = want_two and rng.random() < 0.3
    layout = build_setting(rng, size, near_wall, raised=want_two and not near_wall)
    supports = layout.supports
    painted = _place_paintings(rng, layout, want_nested, want_two, near_wall)
    if isinstance(painted, str):
        return painted
    if distractors:
        _add_distractors(rng, layout, painted)
    illusions = [Illusion(obj.uid, supports[obj.support], obj.kind,
                          _turned_sun(rng, layout.lighting.sun, cue.shadow_rotation_deg)) for obj in painted]
    painted_uids = {ill.uid for ill in illusions}

    def views():
        track = painted_uids | {ill.nested_uid for ill in illusions if ill.nested_uid is not None}
        twin, flat = render_without(layout.prims(), layout.prims(exclude=painted_uids), painted_uids, layout.camera,
                                    layout.lighting, track)
        return twin, flat, [painted_parts(layout, twin, flat, ill, cue) for ill in illusions]

    twin, flat, parts = views()
    reason = check_scene(layout, twin, flat, illusions, parts)
    if reason:
        return reason
    nested_mask = None
    if want_nested:
        nested = _place_nested(rng, layout, flat, illusions[0], parts[0][0] | parts[0][1])
        if nested is None:
            return "no room for a nested object"
        illusions[0].nested_uid = nested.uid
        twin, flat, parts = views()
        reason = check_scene(layout, twin, flat, illusions, parts)
        if reason:
            return reason
        nested_mask = flat.uid == nested.uid
    outlined = _outlines(illusions, parts, flat, nested_mask)
    if isinstance(outlined, str):
        return outlined
    outlines, exclusions, regions = outlined
    painting = compose(twin, flat, illusions, parts, regions, cue, 1.0, rng)
    exposure = layout.lighting.exposure
    paint_mask = np.zeros(flat.depth.shape, np.uint8)
    for j, region in enumerate(regions):
        paint_mask[region] = j + 1
    return WorldScene(seed, index, layout, illusions, cue, tonemap(painting, exposure), tonemap(twin.color, exposure),
                      tonemap(flat.color, exposure), flat.depth, twin.depth, _structure_ids(flat),
                      _structure_ids(twin), paint_mask, outlines, exclusions)


def _exclusion_covered(outer: list[np.ndarray], excluded: list[np.ndarray]) -> bool:
    """Every exclusion lies within some outline's 2-pixel buffer (the 3D-Mirage nesting rule)."""
    from shapely.geometry import Polygon

    if not excluded:
        return False
    outlines = [Polygon(p).buffer(0) for p in outer]
    return all(any(o.buffer(2).covers(Polygon(e).buffer(0)) for o in outlines) for e in excluded)


def make_scene(seed: int, index: int, size: tuple[int, int] = DEFAULT_SIZE, cue: PaintCue | None = None, *,
               nested_share: float = 0.15, two_surface_share: float = 0.2, max_attempts: int = 60) -> WorldScene:
    """Painted scene ``index`` of world ``seed``: deterministic in (seed, index, size, cue, shares)."""
    cue = cue or PaintCue()
    rng = np.random.default_rng([seed, SCENE_STREAM, index])
    want_nested = bool(rng.random() < nested_share)
    want_two = bool(not want_nested and rng.random() < two_surface_share)
    reasons: dict[str, int] = {}
    for attempt in range(max_attempts):
        late = attempt >= max_attempts // 2  # late tries drop distractors, then the special layouts
        result = _attempt(rng, seed, index, size, cue, want_nested and attempt < 0.75 * max_attempts,
                          want_two and attempt < 0.75 * max_attempts, distractors=not late)
        if isinstance(result, WorldScene):
            result.attempts = attempt + 1
            result.wanted = {"nested": want_nested, "two_surface": want_two}
            return result
        reasons[result] = reasons.get(result, 0) + 1
    raise RuntimeError(f"mirage world: scene {index} of seed {seed} found no valid layout in {max_attempts} "
                       f"attempts (rejections: {reasons})")


def make_negative(seed: int, index: int, size: tuple[int, int] = DEFAULT_SIZE, max_attempts: int = 40) -> WorldNegative:
    """Real-object scene ``index`` (no painting) of world ``seed``."""
    rng = np.random.default_rng([seed, NEGATIVE_STREAM, index])
    height, width = size
    for attempt in range(max_attempts):
        layout = build_setting(rng, size, near_wall=False)
        candidates = [s for name, s in layout.supports.items() if not name.startswith("wall")]
        for slot in range(int(rng.integers(1, 5))):
            support = candidates[int(rng.integers(len(candidates)))]
            rows = (0.45, 0.9) if slot == 0 else (0.2, 0.98)
            place(rng, layout, _pick_kind(rng, _kinds_for(support)), "object", support, rows, (0.1, 0.9),
                   (0.8, 1.25), inside=slot == 0, tries=6)
        if not any(o.role == "object" for o in layout.objects):
            continue
        view = render(layout.prims(), layout.camera, layout.lighting)
        structure = _structure_ids(view)
        objects = [o.uid for o in layout.objects if o.role == "object"]
        if np.isin(structure, objects).sum() < max(64, 0.004 * height * width):
            continue
        return WorldNegative(seed, index, layout, tonemap(view.color, layout.lighting.exposure), view.depth, structure,
                             attempt + 1)
    raise RuntimeError(f"mirage world: negative {index} of seed {seed} found no valid layout in "
                       f"{max_attempts} attempts")


def render_view(scene: WorldScene, crop_box: Sequence[float], size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Render the painting, twin and flat control of ``scene`` for ``crop_box`` at ``size`` (h, w).

    A crop view is rendered, not upsampled: the paint is recomputed for the crop camera with the
    full view's texture reference, and the outline keeps its world width (``border_px * zoom``).
    -> uint8 images "painting", "twin", "flat"; float32 "depth", "twin_depth"; uint8 "paint_mask"."""
    layout, cue = scene.layout, scene.cue
    camera = layout.camera.crop(crop_box, size)
    view_layout = replace(layout, camera=camera)
    painted_uids = {ill.uid for ill in scene.illusions}
    track = painted_uids | {ill.nested_uid for ill in scene.illusions if ill.nested_uid is not None}
    twin, flat = render_without(layout.prims(), layout.prims(exclude=painted_uids), painted_uids, camera,
                                layout.lighting, track)
    parts = [painted_parts(view_layout, twin, flat, ill, cue) for ill in scene.illusions]
    regions = [body | shadow for body, shadow in parts]
    color = compose(twin, flat, scene.illusions, parts, regions, cue, camera.fx / layout.camera.fx, None)
    paint_mask = np.zeros(flat.depth.shape, np.uint8)
    for j, region in enumerate(regions):
        paint_mask[region] = j + 1
    exposure = layout.lighting.exposure
    return {"painting": tonemap(color, exposure), "twin": tonemap(twin.color, exposure),
            "flat": tonemap(flat.color, exposure), "depth": flat.depth, "twin_depth": twin.depth,
            "paint_mask": paint_mask}
