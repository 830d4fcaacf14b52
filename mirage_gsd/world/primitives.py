"""Analytic primitives and ray casting, vectorized over all rays (no per-pixel loop).

Each primitive (box, vertical cylinder, spherical cap, gaussian mound, pit, spherical dent,
plane) is intersected in a local :class:`Frame` whose y axis is its support's normal;
:func:`cast_rays` finds every ray's nearest hit over a list of primitives, and
:func:`screen_candidates` narrows which rays can reach each primitive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mirage_gsd.world.camera import Camera
from mirage_gsd.world.materials import Material

_T_MIN = 1e-6  # smallest ray parameter that counts as a hit (rays start on the camera or a surface)
_TINY = 1e-12
UP = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True, eq=False)
class Frame:
    """``local = axes @ (p - origin)``; rows of ``axes`` are the local x, y (support normal), z."""

    origin: np.ndarray
    axes: np.ndarray

    @staticmethod
    def on(origin, normal, spin: float = 0.0) -> Frame:
        normal = np.asarray(normal, dtype=np.float64)
        reference = UP if abs(normal @ UP) < 0.9 else np.array([0.0, 0.0, 1.0])
        z_axis = reference - (reference @ normal) * normal
        z_axis /= np.linalg.norm(z_axis)
        x_axis = np.cross(normal, z_axis)
        c, s = math.cos(spin), math.sin(spin)
        x_spun, z_spun = c * x_axis - s * z_axis, s * x_axis + c * z_axis
        return Frame(np.asarray(origin, dtype=np.float64), np.stack([x_spun, normal, z_spun]))

    def to_local(self, points, dirs):
        return (points - self.origin) @ self.axes.T, dirs @ self.axes.T

    def vector_to_world(self, local):
        return local @ self.axes

    def point_to_world(self, local):
        return local @ self.axes + self.origin


def _safe_inverse(d: np.ndarray) -> np.ndarray:
    return 1.0 / np.where(np.abs(d) < _TINY, np.where(d < 0, -_TINY, _TINY), d)


def _slab(origins, dirs, lo, hi):
    """Ray vs axis-aligned box: per-axis entry/exit (N, 3) and overall near/far (N,)."""
    inverse = _safe_inverse(dirs)
    t0, t1 = (lo - origins) * inverse, (hi - origins) * inverse
    t_enter, t_exit = np.minimum(t0, t1), np.maximum(t0, t1)
    return t_enter, t_exit, t_enter.max(1), t_exit.min(1)


def _axis_normals(dirs, axis, sign):
    normals = np.zeros_like(dirs)
    normals[np.arange(len(dirs)), axis] = sign
    return normals


@dataclass(eq=False)
class Primitive:
    uid: int
    material: Material
    casts_shadow: bool = True
    structure: bool = True  # its pixels count as real 3D structure (not a flat surface)
    flat_faces: tuple[int, ...] = ()  # faces exempt from ``structure`` (a pavement's top)

    def hit(self, origins, dirs):
        """-> t (N,) (inf where missed), world normals (N, 3), face codes (N,)."""
        raise NotImplementedError

    def occludes(self, origins, dirs) -> np.ndarray:
        t, _, _ = self.hit(origins, dirs)
        return np.isfinite(t)

    def bounds(self) -> np.ndarray | None:
        """(8, 3) world corners of a bounding box, None when unbounded."""
        return None


def _box_corners(frame: Frame, lo, hi) -> np.ndarray:
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return frame.point_to_world(corners)


@dataclass(eq=False, kw_only=True)
class Box(Primitive):
    frame: Frame
    lo: np.ndarray  # (3,) local corner
    hi: np.ndarray  # (3,)

    def hit(self, origins, dirs):
        local_o, local_d = self.frame.to_local(origins, dirs)
        t_enter, _, near, far = _slab(local_o, local_d, self.lo, self.hi)
        ok = (near <= far) & (near > _T_MIN)
        axis = t_enter.argmax(1)
        sign = -np.sign(local_d[np.arange(len(local_d)), axis])
        normals = self.frame.vector_to_world(_axis_normals(local_d, axis, sign))
        return np.where(ok, near, np.inf), normals, axis * 2 + (sign > 0)

    def occludes(self, origins, dirs):
        local_o, local_d = self.frame.to_local(origins, dirs)
        _, _, near, far = _slab(local_o, local_d, self.lo, self.hi)
        return (near <= far) & (near > 0)

    def bounds(self):
        return _box_corners(self.frame, self.lo, self.hi)


@dataclass(eq=False, kw_only=True)
class Cylinder(Primitive):
    """Upright (local y) cylinder of ``radius`` on its support, ``height`` tall, capped on top."""

    frame: Frame
    radius: float = 0.2
    height: float = 0.5

    def hit(self, origins, dirs):
        o, d = self.frame.to_local(origins, dirs)
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        b = 2 * (o[:, 0] * d[:, 0] + o[:, 2] * d[:, 2])
        c = o[:, 0] ** 2 + o[:, 2] ** 2 - self.radius**2
        disc = b * b - 4 * a * c
        t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, _TINY))
        y_side = o[:, 1] + t_side * d[:, 1]
        side_ok = (disc >= 0) & (a > _TINY) & (t_side > _T_MIN) & (y_side >= 0) & (y_side <= self.height)
        t_top = (self.height - o[:, 1]) * _safe_inverse(d[:, 1])
        top_x, top_z = o[:, 0] + t_top * d[:, 0], o[:, 2] + t_top * d[:, 2]
        top_ok = (d[:, 1] < 0) & (t_top > _T_MIN) & (top_x**2 + top_z**2 <= self.radius**2)
        t_side = np.where(side_ok, t_side, np.inf)
        t_top = np.where(top_ok, t_top, np.inf)
        on_top = t_top < t_side
        t = np.minimum(t_side, t_top)
        p = o + np.where(np.isfinite(t), t, 0)[:, None] * d
        side_n = np.stack([p[:, 0], np.zeros(len(p)), p[:, 2]], 1) / self.radius
        normals = np.where(on_top[:, None], UP[None], side_n)
        return t, self.frame.vector_to_world(normals), on_top.astype(np.int64)

    def bounds(self):
        r = self.radius
        return _box_corners(self.frame, (-r, 0, -r), (r, self.height, r))


@dataclass(eq=False, kw_only=True)
class Cap(Primitive):
    """Spherical cap bump: footprint radius ``radius``, apex ``height`` above the support."""

    frame: Frame
    radius: float = 0.4
    height: float = 0.2

    @property
    def sphere(self) -> tuple[float, float]:
        big_r = (self.radius**2 + self.height**2) / (2 * self.height)
        return big_r, self.height - big_r  # sphere radius, centre's local y

    def hit(self, origins, dirs):
        o, d = self.frame.to_local(origins, dirs)
        big_r, centre_y = self.sphere
        oc = o - np.array([0.0, centre_y, 0.0])
        a = (d * d).sum(1)
        b = 2 * (oc * d).sum(1)
        c = (oc * oc).sum(1) - big_r**2
        disc = b * b - 4 * a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        y = o[:, 1] + t * d[:, 1]
        ok = (disc >= 0) & (t > _T_MIN) & (y >= 0)
        t = np.where(ok, t, np.inf)
        p = oc + np.where(ok, t, 0)[:, None] * d
        return t, self.frame.vector_to_world(p / big_r), np.zeros(len(t), dtype=np.int64)

    def bounds(self):
        r = self.radius
        return _box_corners(self.frame, (-r, 0, -r), (r, self.height, r))


@dataclass(eq=False, kw_only=True)
class Mound(Primitive):
    """Gaussian height field ``amplitude * exp(-r^2 / 2 sigma^2)``, tapered to 0 at ``cutoff * sigma``."""

    frame: Frame
    sigma: float = 0.3
    amplitude: float = 0.25
    cutoff: float = 2.5
    steps: int = 40

    def _height(self, x, z):
        floor = math.exp(-0.5 * self.cutoff**2)
        bell = np.exp(-(x * x + z * z) / (2 * self.sigma**2))
        return self.amplitude * np.clip((bell - floor) / (1 - floor), 0, None)

    def _march(self, origins, dirs):
        """First crossing of the height field: t (N,) with inf where none, and local hit points."""
        o, d = self.frame.to_local(origins, dirs)
        reach = self.cutoff * self.sigma
        lo, hi = np.array([-reach, 0.0, -reach]), np.array([reach, self.amplitude, reach])
        _, _, near, far = _slab(o, d, lo, hi)
        t_out = np.full(len(o), np.inf)
        rows = np.nonzero((near <= far) & (far > _T_MIN))[0]
        if rows.size == 0:
            return t_out, o, d
        o_c, d_c = o[rows], d[rows]
        start = np.maximum(near[rows], _T_MIN)
        span = far[rows] - start
        samples = start[:, None] + span[:, None] * np.linspace(0.0, 1.0, self.steps)[None]
        px = o_c[:, None, 0] + samples * d_c[:, None, 0]
        py = o_c[:, None, 1] + samples * d_c[:, None, 1]
        pz = o_c[:, None, 2] + samples * d_c[:, None, 2]
        below = py < self._height(px, pz)
        first = below.argmax(1)
        found = below.any(1) & (first > 0)
        rows, first, o_c, d_c = rows[found], first[found], o_c[found], d_c[found]
        t_lo = samples[found, first - 1]
        t_hi = samples[found, first]
        for _ in range(10):
            t_mid = 0.5 * (t_lo + t_hi)
            p = o_c + t_mid[:, None] * d_c
            inside = p[:, 1] < self._height(p[:, 0], p[:, 2])
            t_hi = np.where(inside, t_mid, t_hi)
            t_lo = np.where(inside, t_lo, t_mid)
        p = o_c + t_hi[:, None] * d_c
        solid = self._height(p[:, 0], p[:, 2]) > 2e-3 * self.amplitude  # where it is ~0 the support shows
        t_out[rows[solid]] = t_hi[solid]
        return t_out, o, d

    def hit(self, origins, dirs):
        t, o, d = self._march(origins, dirs)
        p = o + np.where(np.isfinite(t), t, 0)[:, None] * d
        floor = math.exp(-0.5 * self.cutoff**2)
        bell = np.exp(-(p[:, 0] ** 2 + p[:, 2] ** 2) / (2 * self.sigma**2))
        slope = -self.amplitude / (1 - floor) * bell / self.sigma**2
        normals = np.stack([-slope * p[:, 0], np.ones(len(p)), -slope * p[:, 2]], 1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return t, self.frame.vector_to_world(normals), np.zeros(len(t), dtype=np.int64)

    def occludes(self, origins, dirs):
        return np.isfinite(self._march(origins, dirs)[0])

    def bounds(self):
        reach = self.cutoff * self.sigma
        return _box_corners(self.frame, (-reach, 0, -reach), (reach, self.amplitude, reach))


@dataclass(eq=False, kw_only=True)
class Pit(Primitive):
    """Rectangular hole in its support plane: opening ``|x| < half_x, |z| < half_z``, ``depth`` deep.

    Its support plane skips hits in the opening; the pit also stands in for the support when a
    shadow ray leaves its interior (blocked unless it leaves through the opening)."""

    frame: Frame
    half_x: float = 0.4
    half_z: float = 0.4
    depth: float = 0.3

    def in_opening(self, local_points):
        return (np.abs(local_points[:, 0]) < self.half_x) & (np.abs(local_points[:, 2]) < self.half_z)

    def hit(self, origins, dirs):
        o, d = self.frame.to_local(origins, dirs)
        t_open = -o[:, 1] * _safe_inverse(d[:, 1])
        entering = (d[:, 1] < 0) & (o[:, 1] > 0) & self.in_opening(o + t_open[:, None] * d)
        lo, hi = np.array([-self.half_x, -self.depth, -self.half_z]), np.array([self.half_x, 0.0, self.half_z])
        _, t_exit, _, far = _slab(o, d, lo, hi)
        axis = t_exit.argmin(1)
        inward = -np.sign(d[np.arange(len(d)), axis])
        normals = self.frame.vector_to_world(_axis_normals(d, axis, inward))
        return np.where(entering, far, np.inf), normals, axis * 2 + (inward > 0)

    def occludes(self, origins, dirs):
        o, d = self.frame.to_local(origins, dirs)
        inside = (o[:, 1] < 0) & (o[:, 1] > -self.depth - 1e-3) & (np.abs(o[:, 0]) < self.half_x + 1e-3) \
            & (np.abs(o[:, 2]) < self.half_z + 1e-3)
        t_cross = -o[:, 1] * _safe_inverse(d[:, 1])
        leaves = (d[:, 1] > 0) & self.in_opening(o + t_cross[:, None] * d)
        return inside & ~leaves

    def bounds(self):
        return _box_corners(self.frame, (-self.half_x, -self.depth, -self.half_z), (self.half_x, 0, self.half_z))


@dataclass(eq=False, kw_only=True)
class Dent(Primitive):
    """Spherical depression: opening radius ``radius``, ``depth`` below the support at its centre."""

    frame: Frame
    radius: float = 0.4
    depth: float = 0.15

    @property
    def sphere(self) -> tuple[float, float]:
        big_r = (self.radius**2 + self.depth**2) / (2 * self.depth)
        return big_r, big_r - self.depth

    def in_opening(self, local_points):
        return local_points[:, 0] ** 2 + local_points[:, 2] ** 2 < self.radius**2

    def hit(self, origins, dirs):
        o, d = self.frame.to_local(origins, dirs)
        t_open = -o[:, 1] * _safe_inverse(d[:, 1])
        entering = (d[:, 1] < 0) & (o[:, 1] > 0) & self.in_opening(o + t_open[:, None] * d)
        big_r, centre_y = self.sphere
        oc = o - np.array([0.0, centre_y, 0.0])
        a = (d * d).sum(1)
        b = 2 * (oc * d).sum(1)
        c = (oc * oc).sum(1) - big_r**2
        t = (-b + np.sqrt(np.maximum(b * b - 4 * a * c, 0))) / (2 * a)
        t = np.where(entering, t, np.inf)
        p = oc + np.where(entering, t, 0)[:, None] * d
        return t, self.frame.vector_to_world(-p / big_r), np.zeros(len(t), dtype=np.int64)

    def occludes(self, origins, dirs):
        o, d = self.frame.to_local(origins, dirs)
        inside = (o[:, 1] < 0) & (o[:, 0] ** 2 + o[:, 2] ** 2 < (self.radius + 1e-3) ** 2)
        t_cross = -o[:, 1] * _safe_inverse(d[:, 1])
        leaves = (d[:, 1] > 0) & self.in_opening(o + t_cross[:, None] * d)
        return inside & ~leaves

    def bounds(self):
        r = self.radius
        return _box_corners(self.frame, (-r, -self.depth, -r), (r, 0, r))


@dataclass(eq=False, kw_only=True)
class Plane(Primitive):
    """One-sided infinite plane (ground, facade) with optional holes; it casts no shadow."""

    point: np.ndarray  # (3,)
    normal: np.ndarray  # (3,) unit, toward the side it can be seen from
    holes: tuple[Primitive, ...] = ()

    def hit(self, origins, dirs):
        denom = dirs @ self.normal
        t = ((self.point - origins) @ self.normal) * _safe_inverse(denom)
        ok = (denom < 0) & (t > _T_MIN)
        for hole in self.holes:
            local = (origins + np.where(ok, t, 0)[:, None] * dirs - hole.frame.origin) @ hole.frame.axes.T
            ok &= ~hole.in_opening(local)
        normals = np.broadcast_to(self.normal, dirs.shape)
        return np.where(ok, t, np.inf), normals, np.zeros(len(t), dtype=np.int64)

    def occludes(self, origins, dirs):
        return np.zeros(len(origins), dtype=bool)


def cast_rays(prims: Sequence[Primitive], origins, dirs, candidates: Sequence[np.ndarray | None] | None = None):
    """Closest hit over ``prims``: t (N,), normals (N, 3), faces (N,), primitive index (N,) (-1: none).

    ``candidates[k]``: the ray indices that can hit primitive k (None: all of them)."""
    n = len(dirs)
    best_t = np.full(n, np.inf)
    best_n = np.zeros((n, 3))
    best_face = np.zeros(n, dtype=np.int64)
    best_prim = np.full(n, -1, dtype=np.int64)
    for index, prim in enumerate(prims):
        rows = None if candidates is None else candidates[index]
        if rows is None:
            t, normals, faces = prim.hit(origins, dirs)
            closer = t < best_t
            best_t = np.where(closer, t, best_t)
            best_n[closer] = normals[closer]
            best_face[closer] = faces[closer]
            best_prim[closer] = index
        elif rows.size:
            t, normals, faces = prim.hit(origins[rows], dirs[rows])
            closer = t < best_t[rows]
            hit_rows = rows[closer]
            best_t[hit_rows] = t[closer]
            best_n[hit_rows] = normals[closer]
            best_face[hit_rows] = faces[closer]
            best_prim[hit_rows] = index
    return best_t, best_n, best_face, best_prim


def screen_candidates(prims: Sequence[Primitive], camera: Camera) -> list[np.ndarray | None]:
    """Per primitive, the pixels inside its projected bounds (camera rays elsewhere cannot hit it)."""
    candidates: list[np.ndarray | None] = []
    for prim in prims:
        corners = prim.bounds()
        if corners is None:
            candidates.append(None)
            continue
        uv, z = camera.project(corners)
        if z.min() < 0.05:  # straddles the camera plane: no safe rectangle
            candidates.append(None)
            continue
        x1, y1 = max(int(math.floor(uv[:, 0].min())) - 1, 0), max(int(math.floor(uv[:, 1].min())) - 1, 0)
        x2 = min(int(math.ceil(uv[:, 0].max())) + 1, camera.width - 1)
        y2 = min(int(math.ceil(uv[:, 1].max())) + 1, camera.height - 1)
        if x2 < x1 or y2 < y1:
            candidates.append(np.zeros(0, dtype=np.int64))
            continue
        rows, cols = np.mgrid[y1 : y2 + 1, x1 : x2 + 1]
        candidates.append((rows * camera.width + cols).ravel())
    return candidates
