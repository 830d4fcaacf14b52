"""Layouts: a street setting and the real objects standing in it.

:func:`build_setting` draws the setting (road, raised pavement, plaza or park, brick or plaster
facades, a plinth) and its camera and light; :func:`place` puts an object (box, steps, cylinder,
cap, mound, pit, dent, kerb) on a support, rejecting spots where it would not fit, overlap
another object or leave the view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from mirage_gsd.world.camera import Camera
from mirage_gsd.world.materials import Asphalt, Banded, Faced, Grass, Solid, Tiles, srgb_to_linear
from mirage_gsd.world.primitives import UP, Box, Cap, Cylinder, Dent, Frame, Mound, Pit, Plane, Primitive, cast_rays
from mirage_gsd.world.rendering import FACES, Lighting

OBJECT_KINDS = ("box", "steps", "cylinder", "cap", "mound", "pit", "dent", "kerb")
HOLE_KINDS = ("pit", "dent")


@dataclass(frozen=True, eq=False)
class Support:
    """A flat surface objects stand on or are painted on."""

    name: str
    surface: int  # surface id its pixels carry
    normal: np.ndarray
    accepts_holes: bool
    plane_uid: int | None = None  # the Plane that holes cut, when it is one


@dataclass(eq=False)
class WorldObject:
    uid: int
    kind: str
    role: str  # "env", "illusion", "nested", "distractor" or "object" (a negative's)
    prims: list[Primitive]
    support: str | None = None
    frame: Frame | None = None
    footprint: float = 0.0  # radius on the support, metres
    params: dict = field(default_factory=dict)

    def describe(self) -> dict:
        info = {"uid": self.uid, "kind": self.kind, "role": self.role, "support": self.support,
                "params": {k: (round(float(v), 4) if isinstance(v, (float, np.floating)) else v)
                           for k, v in self.params.items()}}
        if self.frame is not None:
            info["anchor"] = np.round(self.frame.origin, 4).tolist()
            info["footprint_m"] = round(self.footprint, 4)
        return info


@dataclass(eq=False)
class Layout:
    camera: Camera
    lighting: Lighting
    objects: list[WorldObject]
    supports: dict[str, Support]
    setting: dict
    _env_surfaces: np.ndarray | None = field(default=None, repr=False)

    def prims(self, exclude: set[int] = frozenset()) -> list[Primitive]:
        """Every primitive of the objects not in ``exclude``; planes keep only the holes that remain."""
        kept = [obj for obj in self.objects if obj.uid not in exclude]
        holes: dict[int, list[Primitive]] = {}
        for obj in kept:
            if obj.kind in HOLE_KINDS:
                plane_uid = self.supports[obj.support].plane_uid
                holes.setdefault(plane_uid, []).extend(obj.prims)
        prims = []
        for obj in kept:
            for prim in obj.prims:
                if isinstance(prim, Plane):
                    prim = replace(prim, holes=tuple(holes.get(prim.uid, ())))
                prims.append(prim)
        return prims

    def env_surfaces(self) -> np.ndarray:
        """(H, W) surface ids of the setting alone (cached: the setting does not change)."""
        if self._env_surfaces is None:
            env = [p for o in self.objects if o.role == "env" for p in o.prims]
            origins, dirs = self.camera.rays()
            _, _, faces, which = cast_rays(env, origins, dirs)
            uids = np.array([p.uid for p in env] + [0])[which]
            self._env_surfaces = (uids * FACES + faces).reshape(self.camera.height, self.camera.width)
        return self._env_surfaces

    def object(self, uid: int) -> WorldObject:
        return next(obj for obj in self.objects if obj.uid == uid)

    def next_uid(self) -> int:
        return max(obj.uid for obj in self.objects) + 1


def random_color(rng, saturation=(0.15, 0.7), value=(0.3, 0.8)) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), rng.uniform(*saturation) * 255, rng.uniform(*value) * 255]]])
    return srgb_to_linear(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0)


def _grey(level: float, tint=(1.0, 1.0, 1.0)) -> np.ndarray:
    return srgb_to_linear(np.clip(level * np.asarray(tint), 0, 1))


def draw_seed(rng) -> int:
    return int(rng.integers(0, 2**31 - 1))


def build_setting(rng: np.random.Generator, size: tuple[int, int], near_wall: bool, raised: bool = False) -> Layout:
    """Camera, sun, ground and facades; a raised pavement or a plinth now and then (``raised``: often).

    The draws from ``rng`` come in a fixed order (camera, light, ground, facades, pavements,
    plinth), which the helpers keep: a world's seed gives the same scenes only while it holds."""
    height, width = size
    focal = width * rng.uniform(0.8, 0.95)
    pitch = math.radians(rng.uniform(10, 16) if near_wall else rng.uniform(16, 32))
    setting = str(rng.choice(["street", "plaza", "park"], p=[0.55, 0.25, 0.2]))
    road_half = rng.uniform(2.2, 3.6)
    road_centre = rng.uniform(-0.5, 0.5)
    # on a street the camera stands anywhere across the road, so a kerb and pavement come into view
    camera_x = road_centre + rng.uniform(-1, 1) * (road_half - 0.6) if setting == "street" else rng.uniform(-0.6, 0.6)
    camera = Camera(height, width, focal, focal, (width - 1) / 2, (height - 1) / 2,
                    (camera_x, rng.uniform(1.2, 1.8), 0.0), pitch, math.radians(rng.uniform(-14, 14)))
    elevation, azimuth = math.radians(rng.uniform(28, 62)), rng.uniform(0, 2 * math.pi)
    sun = np.array([math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                    math.cos(elevation) * math.cos(azimuth)])
    lighting = Lighting(sun, np.array([1.0, 0.95, 0.86]) * rng.uniform(0.85, 1.05),
                        np.array([0.55, 0.62, 0.75]) * rng.uniform(0.45, 0.6), rng.uniform(0.9, 1.15))

    grass = Grass(srgb_to_linear([0.32, 0.5, 0.2]) * rng.uniform(0.8, 1.2), seed=draw_seed(rng))
    wall_left = road_centre - road_half - rng.uniform(2.0, 4.0)
    wall_right = road_centre + road_half + rng.uniform(2.0, 4.0)
    ground_material = _ground_material(rng, setting, road_centre, road_half, grass)
    objects = [WorldObject(1, "ground", "env", [Plane(1, ground_material, casts_shadow=False, structure=False,
                                                      point=np.zeros(3), normal=UP.copy())])]
    supports = {"ground": Support("ground", 1 * FACES, UP.copy(), True, plane_uid=1)}

    back_z = rng.uniform(6.5, 9.0) if near_wall else rng.uniform(14.0, 30.0)
    _add_facades(rng, objects, supports, wall_left, wall_right, back_z)
    uid = 5
    if setting == "street":
        uid = _add_pavements(rng, objects, supports, uid, raised, road_centre, road_half, wall_left, wall_right, back_z)
    _maybe_add_plinth(rng, objects, supports, uid, camera, camera_x, raised, near_wall)
    info = {"setting": setting, "road_centre": road_centre, "road_half_width": road_half,
            "walls": [wall_left, wall_right, back_z], "supports": sorted(supports)}
    return Layout(camera, lighting, objects, supports, info)


def _tiles(rng, scale: float = 1.0, axes: tuple[int, int] = (0, 2)) -> Tiles:
    """Paving of a random grey, tile size (``scale`` times 0.3-0.6 m, square or 1:2) and jitter."""
    side = rng.uniform(0.3, 0.6) * scale
    return Tiles(_grey(rng.uniform(0.45, 0.7), rng.uniform(0.9, 1.1, 3)), _grey(rng.uniform(0.2, 0.35)),
                 (side, side * rng.choice([1.0, 1.0, 2.0])), rng.uniform(0.012, 0.025), axes,
                 jitter=rng.uniform(0.06, 0.2), seed=draw_seed(rng))


def _ground_material(rng, setting: str, road_centre: float, road_half: float, grass: Grass):
    """The ground's paint: a street's asphalt between two verges, a plaza's tiles, or a park's path through grass."""
    if setting == "street":
        asphalt = Asphalt(_grey(rng.uniform(0.3, 0.4)), road_centre, road_half,
                          zebra_z=float(rng.uniform(4, 9)) if rng.random() < 0.35 else None, seed=draw_seed(rng))
        verge = _tiles(rng) if rng.random() < 0.6 else grass
        return Banded((road_centre - road_half, road_centre + road_half), (verge, asphalt, verge))
    if setting == "plaza":
        return _tiles(rng)
    path = _tiles(rng, 0.8) if rng.random() < 0.5 else Asphalt(_grey(0.35), road_centre, 1.2, seed=draw_seed(rng))
    half = rng.uniform(1.0, 1.8)
    return Banded((road_centre - half, road_centre + half), (grass, path, grass))


def _add_facades(rng, objects: list[WorldObject], supports: dict[str, Support], wall_left: float, wall_right: float,
                 back_z: float) -> None:
    """The left, right and back walls (uids 2 to 4), each brick (most often) or plaster, and their supports."""
    for uid, (name, point, normal) in enumerate(
            [("wall_left", (wall_left, 0, 0), (1, 0, 0)), ("wall_right", (wall_right, 0, 0), (-1, 0, 0)),
             ("wall_back", (0, 0, back_z), (0, 0, -1))], start=2):
        axes = (2, 1) if name != "wall_back" else (0, 1)
        if rng.random() < 0.6:
            brick_w = rng.uniform(0.22, 0.3)
            facade = Tiles(srgb_to_linear(np.array([0.62, 0.33, 0.24]) * rng.uniform(0.75, 1.15, 3)), _grey(0.55),
                           (brick_w, brick_w / 3.3), 0.012, axes, row_offset=0.5, jitter=0.18, seed=draw_seed(rng))
        else:
            facade = Solid(random_color(rng, (0.05, 0.3), (0.55, 0.85)), noise=0.08, scale=2.0, seed=draw_seed(rng))
        wall = Plane(uid, facade, casts_shadow=False, structure=False, point=np.asarray(point, float),
                     normal=np.asarray(normal, float))
        objects.append(WorldObject(uid, name, "env", [wall]))
        supports[name] = Support(name, uid * FACES, np.asarray(normal, float), True, plane_uid=uid)


def _add_pavements(rng, objects: list[WorldObject], supports: dict[str, Support], uid: int, raised: bool,
                   road_centre: float, road_half: float, wall_left: float, wall_right: float, back_z: float) -> int:
    """A raised pavement along either side of a street, from the kerb to the wall (``raised``: more often);
    returns the next free uid."""
    kerb_height = rng.uniform(0.1, 0.16)
    for side in ("left", "right"):
        if rng.random() > (0.75 if raised else 0.55):
            continue
        inner = road_centre - road_half if side == "left" else road_centre + road_half
        outer = (wall_left - 1.0) if side == "left" else (wall_right + 1.0)
        lo, hi = np.array([min(inner, outer), 0.0, -4.0]), np.array([max(inner, outer), kerb_height, back_z + 1.0])
        material = Faced(_tiles(rng), Solid(_grey(rng.uniform(0.55, 0.7)), noise=0.08, seed=draw_seed(rng)))
        objects.append(WorldObject(uid, "pavement", "env", [Box(uid, material, flat_faces=(3,),
                                                                frame=Frame(np.zeros(3), np.eye(3)), lo=lo, hi=hi)],
                                   params={"side": side, "kerb_height": kerb_height}))
        supports[f"pavement_{side}"] = Support(f"pavement_{side}", uid * FACES + 3, UP.copy(), False)
        uid += 1
    return uid


def _maybe_add_plinth(rng, objects: list[WorldObject], supports: dict[str, Support], uid: int, camera: Camera,
                      camera_x: float, raised: bool, near_wall: bool) -> None:
    """A plinth a few metres ahead of the camera, clear of the pavements and never near a wall
    (``raised``: most often). Its size is drawn whether or not it is built."""
    pavement_spans = [(o.prims[0].lo[0], o.prims[0].hi[0]) for o in objects if o.kind == "pavement"]
    forward = rng.uniform(3.2, 5.0)
    across = camera_x + forward * math.tan(camera.yaw) + rng.uniform(-1.0, 1.0)
    half_w, half_d, top = rng.uniform(0.7, 1.1), rng.uniform(0.6, 1.0), rng.uniform(0.2, 0.45)
    clear = all(across + half_w + 0.3 < lo or across - half_w - 0.3 > hi for lo, hi in pavement_spans)
    if rng.random() < (0.9 if raised else 0.35) and not near_wall and clear:
        frame = Frame(np.array([across, 0.0, forward]), np.eye(3))
        material = Faced(Solid(random_color(rng, (0.0, 0.25), (0.5, 0.8)), noise=0.06, seed=draw_seed(rng)),
                         Solid(_grey(rng.uniform(0.45, 0.65)), noise=0.1, seed=draw_seed(rng)))
        plinth = WorldObject(uid, "plinth", "env", [Box(uid, material, frame=frame, lo=np.array([-half_w, 0, -half_d]),
                                                        hi=np.array([half_w, top, half_d]))],
                             support="ground", frame=frame, footprint=math.hypot(half_w, half_d),
                             params={"half_width": half_w, "half_depth": half_d, "height": top})
        objects.append(plinth)
        supports["plinth"] = Support("plinth", uid * FACES + 3, UP.copy(), False)


def _make_object(rng, kind: str, uid: int, role: str, support: Support, anchor: np.ndarray, scale: float,
                 spin: float) -> WorldObject:
    """A real object of ``kind`` standing on (or sunk into) ``support`` at ``anchor``."""
    frame = Frame.on(anchor, support.normal, spin)
    material = Solid(random_color(rng), noise=rng.uniform(0.04, 0.14), scale=rng.uniform(3, 8), seed=draw_seed(rng))
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731 (a short local sampler reads better here)
    if kind == "box":
        w, d, h = u(0.35, 0.9) * scale, u(0.35, 0.9) * scale, u(0.2, 0.75) * scale
        prims = [Box(uid, material, frame=frame, lo=np.array([-w / 2, 0, -d / 2]), hi=np.array([w / 2, h, d / 2]))]
        params, footprint = {"width": w, "depth": d, "height": h}, math.hypot(w, d) / 2
    elif kind == "kerb":
        w, d, h = u(1.2, 2.4) * scale, u(0.2, 0.35), u(0.1, 0.2)
        kerb_material = Solid(_grey(u(0.5, 0.75)), noise=0.1, scale=u(3, 8), seed=draw_seed(rng))
        prims = [Box(uid, kerb_material, frame=frame, lo=np.array([-w / 2, 0, -d / 2]), hi=np.array([w / 2, h, d / 2]))]
        params, footprint = {"length": w, "depth": d, "height": h}, math.hypot(w, d) / 2
    elif kind == "steps":
        count, rise, run, w = int(rng.integers(2, 5)), u(0.12, 0.2), u(0.22, 0.34), u(0.7, 1.4) * scale
        length = count * run
        prims = [Box(uid, material, frame=frame, lo=np.array([-w / 2, 0, -length / 2 + i * run]),
                     hi=np.array([w / 2, (i + 1) * rise, length / 2])) for i in range(count)]
        params, footprint = {"steps": count, "rise": rise, "run": run, "width": w}, math.hypot(w, length) / 2
    elif kind == "cylinder":
        r, h = u(0.12, 0.3) * scale, u(0.3, 0.9) * scale
        prims = [Cylinder(uid, material, frame=frame, radius=r, height=h)]
        params, footprint = {"radius": r, "height": h}, r
    elif kind == "cap":
        r = u(0.3, 0.65) * scale
        h = u(0.25, 0.7) * r
        prims = [Cap(uid, material, frame=frame, radius=r, height=h)]
        params, footprint = {"radius": r, "height": h}, r
    elif kind == "mound":
        sigma, amp = u(0.15, 0.3) * scale, u(0.15, 0.35) * scale
        prims = [Mound(uid, material, frame=frame, sigma=sigma, amplitude=amp)]
        params, footprint = {"sigma": sigma, "amplitude": amp}, 2.5 * sigma
    elif kind == "pit":
        hx, hz, depth = u(0.25, 0.55) * scale, u(0.25, 0.55) * scale, u(0.2, 0.5) * scale
        pit_material = Solid(_grey(u(0.35, 0.6), rng.uniform(0.9, 1.1, 3)), noise=0.12, scale=u(3, 8), seed=draw_seed(rng))
        prims = [Pit(uid, pit_material, frame=frame, half_x=hx, half_z=hz, depth=depth)]
        params, footprint = {"half_x": hx, "half_z": hz, "depth": depth}, math.hypot(hx, hz)
    elif kind == "dent":
        r = u(0.3, 0.65) * scale
        depth = u(0.2, 0.6) * r
        prims = [Dent(uid, material, frame=frame, radius=r, depth=depth)]
        params, footprint = {"radius": r, "depth": depth}, r
    else:
        raise ValueError(f"mirage world: unknown object kind {kind!r}; known: {', '.join(OBJECT_KINDS)}")
    params["spin_deg"] = math.degrees(spin)
    return WorldObject(uid, kind, role, prims, support=support.name, frame=frame, footprint=footprint, params=params)


def fits(layout: Layout, obj: WorldObject, margin: float) -> bool:
    """The footprint (plus ``margin``) lies on its support and clear of every other object's."""
    support = layout.supports[obj.support]
    for other in layout.objects:
        if (other.frame is not None and other.uid != obj.uid and other.kind != "plinth"
                and np.linalg.norm(other.frame.origin - obj.frame.origin) < other.footprint + obj.footprint + margin):
            return False
    angles = np.linspace(0, 2 * math.pi, 12, endpoint=False)
    radius = obj.footprint + margin
    ring = np.stack([radius * np.cos(angles), np.zeros(12), radius * np.sin(angles)], 1)
    ring = np.concatenate([ring, np.zeros((1, 3))])
    points = obj.frame.point_to_world(ring)
    if support.name.startswith("wall") and points[:, 1].min() < 0.05:
        return False
    lift = 2.0
    env = [p for o in layout.objects if o.role == "env" for p in o.prims]
    t, _, faces, which = cast_rays(env, points + lift * support.normal, np.broadcast_to(-support.normal, points.shape))
    uids = np.array([p.uid for p in env] + [0])[which]
    return bool(np.all((uids * FACES + faces == support.surface) & (np.abs(t - lift) < 1e-4)))


def screen_box(camera: Camera, obj: WorldObject) -> np.ndarray | None:
    """[x1, y1, x2, y2] of the object's projected bounds; None when any corner is behind the camera."""
    corners = np.concatenate([p.bounds() for p in obj.prims])
    uv, z = camera.project(corners)
    if z.min() < 0.3:
        return None
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def boxes_overlap(a, b, pad: float) -> bool:
    return not (a[2] + pad < b[0] or b[2] + pad < a[0] or a[3] + pad < b[1] or b[3] + pad < a[1])


def _support_anchor(rng, layout: Layout, support: Support, rows: tuple[float, float], cols: tuple[float, float]):
    """A world point on ``support`` seen at a random pixel of it in the given row/col shares, or None."""
    camera = layout.camera
    window = np.zeros((camera.height, camera.width), dtype=bool)
    window[int(rows[0] * (camera.height - 1)) : int(math.ceil(rows[1] * (camera.height - 1))) + 1,
           int(cols[0] * (camera.width - 1)) : int(math.ceil(cols[1] * (camera.width - 1))) + 1] = True
    visible = (layout.env_surfaces() == support.surface).astype(np.uint8)
    interior = cv2.erode(visible, np.ones((5, 5), np.uint8))  # anchors off the edges fit more often
    pixel_rows, pixel_cols = np.nonzero(window & (interior if interior.any() else visible).astype(bool))
    if pixel_rows.size == 0:
        return None
    pick = int(rng.integers(pixel_rows.size))
    pixel = np.array([pixel_cols[pick] + rng.uniform(-0.5, 0.5), pixel_rows[pick] + rng.uniform(-0.5, 0.5)])
    right, down, forward = camera.axes
    direction = ((pixel[0] - camera.cx) / camera.fx * right + (pixel[1] - camera.cy) / camera.fy * down + forward)[None]
    origin = np.asarray(camera.position, float)[None]
    env = [p for o in layout.objects if o.role == "env" for p in o.prims]
    t, _, faces, which = cast_rays(env, origin, direction)
    if which[0] < 0 or env[which[0]].uid * FACES + faces[0] != support.surface:
        return None
    return origin[0] + t[0] * direction[0]


def place(rng, layout: Layout, kind: str, role: str, support: Support, rows, cols, scale_range, inside: bool,
           tries: int = 10) -> WorldObject | None:
    camera = layout.camera
    for _ in range(tries if support.name == "ground" else 3 * tries):
        anchor = _support_anchor(rng, layout, support, rows, cols)
        if anchor is None:
            continue
        depth = float((anchor - np.asarray(camera.position)) @ camera.axes[2])
        scale = rng.uniform(*scale_range) * float(np.clip(depth / 4.5, 0.8, 1.5))
        spin = camera.yaw + rng.uniform(-1.3, 1.3)
        obj = _make_object(rng, kind, layout.next_uid(), role, support, anchor, scale, spin)
        if not fits(layout, obj, margin=0.12):
            continue
        box = screen_box(camera, obj)
        if box is None:
            continue
        if inside:
            margin = 4
            side = min(box[2] - box[0], box[3] - box[1])
            area = (box[2] - box[0]) * (box[3] - box[1])
            if box[0] < margin or box[1] < margin or box[2] > camera.width - 1 - margin \
                    or box[3] > camera.height - 1 - margin or side < 12 or area > 0.3 * camera.width * camera.height:
                continue
        layout.objects.append(obj)
        return obj
    return None
