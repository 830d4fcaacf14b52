"""Lighting and rendering: sun and sky light, Lambertian shading, cast shadows, tone mapping.

:func:`render` ray casts one camera view of a list of primitives and returns a :class:`Render`
(linear colour, camera-z depth, surface and object ids, the real-structure mask); shadows come
from a shadow ray toward the sun (:func:`shadow_tests`). :func:`render_without` renders a view and
the same view without some objects (a twin and its flat control) for little more than one render.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mirage_gsd.world.camera import Camera
from mirage_gsd.world.primitives import Primitive, cast_rays, screen_candidates

FACES = 8  # surface id = uid * FACES + face


@dataclass
class Lighting:
    sun: np.ndarray  # unit vector toward the sun
    sun_rgb: np.ndarray
    ambient_rgb: np.ndarray
    exposure: float

    def to_dict(self) -> dict:
        return {"sun": np.round(self.sun, 6).tolist(), "sun_rgb": np.round(self.sun_rgb, 4).tolist(),
                "ambient_rgb": np.round(self.ambient_rgb, 4).tolist(), "exposure": round(self.exposure, 4)}


@dataclass
class Render:
    """One view of one layout; images (H, W, ...) in linear RGB."""

    color: np.ndarray  # (H, W, 3) float64
    albedo: np.ndarray  # (H, W, 3)
    light: np.ndarray  # (H, W, 3) illumination received (shadows included)
    lit: np.ndarray  # (H, W, 3) illumination without shadows
    sky: np.ndarray  # (H, W, 3) ambient part alone (what a shadowed point receives)
    depth: np.ndarray  # (H, W) float32 camera-z metres
    uid: np.ndarray  # (H, W) int32 object id hit
    surface: np.ndarray  # (H, W) int64 uid * 8 + face
    structure: np.ndarray  # (H, W) bool real 3D structure
    points: np.ndarray  # (H, W, 3) world hit points
    normals: np.ndarray  # (H, W, 3)
    shadow_by: dict[int, np.ndarray]  # uid -> (H, W) bool: that object blocks the sun here
    shadow_any: np.ndarray  # (H, W) bool


def _sun_basis(sun: np.ndarray) -> np.ndarray:
    """(2, 3): two unit vectors orthogonal to the sun direction."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(sun[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    first = np.cross(sun, helper)
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(sun, first)])


def shadow_tests(prims, points, normals, sun, track: set[int], apart: set[int] = frozenset()):
    """``(blocked, by_uid, others)``: which points (N, 3) some primitive hides from the sun, per-uid masks
    for ``track``, and which points the primitives of uids not in ``apart`` hide (the shadows of a view
    without ``apart``, on the points that view shares; ``blocked`` when ``apart`` is empty)."""
    n = len(points)
    blocked = np.zeros(n, dtype=bool)
    others = np.zeros(n, dtype=bool)
    by_uid: dict[int, np.ndarray] = {}
    facing = np.nonzero(normals @ sun > 0)[0]
    if facing.size:
        origins = points[facing] + 2e-4 * normals[facing] * (1 + np.linalg.norm(points[facing], axis=1, keepdims=True))
        dirs = np.broadcast_to(sun, origins.shape)
        basis = _sun_basis(sun)
        flat_origins = origins @ basis.T  # seen along the sun, a caster hides only what lies behind it
        along = origins @ sun
        for prim in prims:
            if not prim.casts_shadow:
                continue
            corners = prim.bounds()
            if corners is None:
                rows = np.arange(len(origins))
            else:
                flat_corners = corners @ basis.T
                lo, hi = flat_corners.min(0) - 1e-6, flat_corners.max(0) + 1e-6
                rows = np.nonzero((flat_origins >= lo).all(1) & (flat_origins <= hi).all(1)
                                  & (along <= (corners @ sun).max() + 1e-6))[0]
            if rows.size == 0:
                continue
            hidden = facing[rows[prim.occludes(origins[rows], dirs[rows])]]
            if prim.uid in track:
                mask = by_uid.setdefault(prim.uid, np.zeros(n, dtype=bool))
                mask[hidden] = True
            blocked[hidden] = True
            if prim.uid not in apart:
                others[hidden] = True
    for uid in track:
        by_uid.setdefault(uid, np.zeros(n, dtype=bool))
    return blocked, by_uid, others


def tonemap(color: np.ndarray, exposure: float) -> np.ndarray:
    return np.round(255 * np.clip(color * exposure, 0, 1) ** (1 / 2.2)).astype(np.uint8)


@dataclass
class _Surface:
    """Per camera ray, what a view hit, before light: the part of a render another view can share."""

    origins: np.ndarray
    dirs: np.ndarray
    t: np.ndarray  # 1e3 where nothing was hit
    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    uids: np.ndarray  # uid hit (0: none)
    missed: np.ndarray
    albedo: np.ndarray
    structure: np.ndarray


#: the per-ray fields of a :class:`_Surface` that a view shares with another
_PER_RAY = ("t", "points", "normals", "faces", "uids", "missed", "albedo", "structure")


def _surface(prims: Sequence[Primitive], camera: Camera, origins, dirs, rows: np.ndarray | None = None,
             candidates: list[np.ndarray | None] | None = None) -> _Surface:
    """Cast the rays ``rows`` (all: None) of ``camera`` at ``prims`` and read their materials there;
    ``candidates``: ``screen_candidates(prims, camera)`` when the caller has them."""
    candidates = screen_candidates(prims, camera) if candidates is None else candidates
    if rows is not None:
        origins, dirs = origins[rows], dirs[rows]
        # the candidate pixels among ``rows``, as positions in it: the same rays meet the same primitives
        candidates = [None if c is None else np.nonzero(np.isin(rows, c, assume_unique=True))[0] for c in candidates]
    t, normals, faces, which = cast_rays(prims, origins, dirs, candidates)
    missed = which < 0
    t = np.where(missed, 1e3, t)  # never happens with facades, kept so a bad layout cannot crash
    points = origins + t[:, None] * dirs
    uid_of = np.array([p.uid for p in prims] + [0], dtype=np.int64)
    footprint = t / camera.fx / np.maximum(np.abs((normals * dirs).sum(1)) / np.linalg.norm(dirs, axis=1), 0.15)
    albedo = np.full((len(t), 3), 0.5)
    structure = np.zeros(len(t), dtype=bool)
    for index, prim in enumerate(prims):
        hit = np.nonzero(which == index)[0]
        if hit.size == 0:
            continue
        albedo[hit] = prim.material.albedo(points[hit], normals[hit], footprint[hit])
        if prim.structure:
            structure[hit] = ~np.isin(faces[hit], prim.flat_faces)
    return _Surface(origins, dirs, t, points, normals, faces, uid_of[which], missed, albedo, structure)


def _lit(surface: _Surface, camera: Camera, lighting: Lighting, blocked: np.ndarray,
         by_uid: dict[int, np.ndarray]) -> Render:
    height, width = camera.height, camera.width
    normals = surface.normals
    sky = lighting.ambient_rgb[None] * (0.65 + 0.35 * normals[:, 1:2])
    direct = lighting.sun_rgb[None] * np.clip(normals @ lighting.sun, 0, None)[:, None]
    light = sky + direct * ~blocked[:, None]
    lit = sky + direct
    color = np.clip(surface.albedo, 0, 1) * light
    color[surface.missed] = [0.6, 0.7, 0.9]
    shape3 = (height, width, 3)
    return Render(
        color=color.reshape(shape3), albedo=surface.albedo.reshape(shape3), light=light.reshape(shape3),
        lit=lit.reshape(shape3), sky=sky.reshape(shape3), depth=surface.t.reshape(height, width).astype(np.float32),
        uid=surface.uids.reshape(height, width).astype(np.int32),
        surface=(surface.uids * FACES + surface.faces).reshape(height, width),
        structure=surface.structure.reshape(height, width), points=surface.points.reshape(shape3),
        normals=normals.reshape(shape3), shadow_by={uid: mask.reshape(height, width) for uid, mask in by_uid.items()},
        shadow_any=blocked.reshape(height, width),
    )


def render(prims: Sequence[Primitive], camera: Camera, lighting: Lighting, track: set[int] = frozenset()) -> Render:
    """Ray cast ``prims`` from ``camera``; ``track`` names the uids whose shadows are reported apart."""
    origins, dirs = camera.rays()
    surface = _surface(prims, camera, origins, dirs)
    blocked, by_uid, _ = shadow_tests(prims, surface.points, surface.normals, lighting.sun, set(track))
    return _lit(surface, camera, lighting, blocked, by_uid)


def render_without(prims: Sequence[Primitive], kept: Sequence[Primitive], removed: set[int], camera: Camera,
                   lighting: Lighting, track: set[int] = frozenset()) -> tuple[Render, Render]:
    """``render(prims)`` and ``render(kept)``, where ``kept`` is ``prims`` without the uids ``removed``
    (its planes may have lost their holes), equal to two renders, for little more than one.

    A ray outside the screen bounds of every removed primitive meets the same surface in both views,
    and its shadow differs only by the removed casters: the second view casts, reads materials and
    tests shadows anew only for the rays inside those bounds (all of them when a removed primitive
    has no safe bounds). Every step is per ray, so a ray's numbers do not depend on the others cast
    with it. ``track`` as in :func:`render`; the second view tracks ``track - removed``."""
    track = set(track)
    origins, dirs = camera.rays()
    candidates = screen_candidates(prims, camera)
    bounds = [c for p, c in zip(prims, candidates, strict=True) if p.uid in removed]
    if any(c is None for c in bounds):
        return render(prims, camera, lighting, track), render(kept, camera, lighting, track - removed)
    surface = _surface(prims, camera, origins, dirs, candidates=candidates)
    blocked, by_uid, others = shadow_tests(prims, surface.points, surface.normals, lighting.sun, track, apart=set(removed))
    full = _lit(surface, camera, lighting, blocked, by_uid)
    rows = np.unique(np.concatenate([np.zeros(0, dtype=np.int64), *bounds]))
    near = _surface(kept, camera, origins, dirs, rows)
    near_blocked, near_by_uid, _ = shadow_tests(kept, near.points, near.normals, lighting.sun, track - removed)
    shared = _Surface(origins, dirs, *(getattr(surface, name).copy() for name in _PER_RAY))
    for name in _PER_RAY:
        getattr(shared, name)[rows] = getattr(near, name)
    others[rows] = near_blocked
    kept_by_uid = {}
    for uid in track - removed:
        mask = by_uid[uid].copy()
        mask[rows] = near_by_uid[uid]
        kept_by_uid[uid] = mask
    return full, _lit(shared, camera, lighting, others, kept_by_uid)
