"""Mirage World: procedural street scenes where monocular depth hallucinates, with ground truth.

A pinhole camera 1.2-1.8 m above a street (road, raised pavement, plaza or park, brick or
plaster facades) looks down at real 3D objects (boxes, steps, vertical cylinders, spherical caps,
gaussian mounds, pits, spherical dents, kerbs) and at *paintings* of such objects: the object's
appearance from this very camera (shape, Lambertian shading, cast shadow) painted anamorphically
on the flat surface it stands on, so its ground-truth depth is the plane. Every pixel is ray cast
against analytic primitives (vectorized numpy, no per-pixel loop); shadows come from a shadow ray
toward the sun; textures are computed in world coordinates, box-filtered by the pixel footprint,
so they foreshorten like the real thing.

Each painted scene comes with its real twin (same camera and layout, the painted objects real)
and its flat control (the paintings removed). Paint differs from the real object through
:class:`PaintCue` (the support's texture showing through, an outline, a missing or misplaced
shadow, posterized shading, lower contrast, grain), strong enough that a small CNN can learn it.
Some scenes hold a real object standing on a painting (its outline is an ``illu`` polygon inside
the painting's polygon: an exclusion) or paintings on two surfaces (road and pavement, a plinth
top or a facade).

Output layout of :func:`generate_world` (keys zero-padded: ``00000``)::

    out/world.json                        seed, size, counts, cue, generator version
    out/scenes/<key>.png, <key>.json      painted scenes; LabelMe with ``illu`` polygons (3D-Mirage format)
    out/twins/<key>.png                   same camera and layout, every painted object real
    out/flat/<key>.png                    same camera and layout, the paintings removed
    out/negatives/<key>.png               real-object scenes without paintings (an image folder only)
    out/depth/scenes/<key>.npy            float32 (H, W) camera-z depth in metres; flat/ shares it
    out/depth/twins/<key>.npy             the same for the twin
    out/depth/negatives/<key>.npy         the same for a negative
    out/masks/{scenes,twins,negatives}/<key>.png   uint8 real structure: 0 flat surface, k object id
    out/masks/paint/<key>.png             uint8 painted pixels: 0 none, j illusion j (1-based)
    out/meta/{scenes,negatives}/<key>.json        camera, sun, objects, illusions, cue, paths

Depth and masks live outside the image folders so that a recursive image search (negatives) or
a LabelMe loader (scenes) sees only images. The flat control's depth equals the scene's: paint
has no relief. Camera pixel ``(row i, col j)`` has its centre at ``(x=j, y=i)``; a crop view of
box ``[x1, y1, x2, y2]`` at ``(h, w)`` samples ``linspace(x1, x2, w)`` by ``linspace(y1, y2, h)``,
the positions the scoring protocol samples ``D_full`` at.

Every scene draws from its own ``numpy.random.Generator`` seeded by ``(seed, stream, index)``,
so scenes can be made in any order or in parallel chunks and the same seed gives the same bytes.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

GENERATOR_VERSION = "1.0"
DEFAULT_SIZE = (144, 192)
OBJECT_KINDS = ("box", "steps", "cylinder", "cap", "mound", "pit", "dent", "kerb")
HOLE_KINDS = ("pit", "dent")

_SCENE_STREAM, _NEGATIVE_STREAM = 0, 1
_T_MIN = 1e-6  # smallest ray parameter that counts as a hit (rays start on the camera or a surface)
_TINY = 1e-12
_FACES = 8  # surface id = uid * _FACES + face
_UP = np.array([0.0, 1.0, 0.0])


# ----------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Camera:
    """Pinhole camera; ``pitch`` > 0 looks down, ``yaw`` > 0 turns right (radians)."""

    height: int
    width: int
    fx: float
    fy: float
    cx: float
    cy: float
    position: tuple[float, float, float]
    pitch: float
    yaw: float

    @property
    def axes(self) -> np.ndarray:
        """(3, 3): rows are the camera's right, down and forward axes in world coordinates."""
        cp, sp, cy, sy = math.cos(self.pitch), math.sin(self.pitch), math.cos(self.yaw), math.sin(self.yaw)
        forward = np.array([sy * cp, -sp, cy * cp])
        right = np.array([cy, 0.0, -sy])
        down = np.cross(right, forward)
        return np.stack([right, down, forward])

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins and directions (H*W, 3), row-major; directions have camera-z component 1,
        so the ray parameter of a hit is its camera-z depth."""
        rows, cols = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        x_cam = ((cols - self.cx) / self.fx).reshape(-1, 1)
        y_cam = ((rows - self.cy) / self.fy).reshape(-1, 1)
        right, down, forward = self.axes
        dirs = x_cam * right + y_cam * down + forward
        origins = np.broadcast_to(np.asarray(self.position, dtype=np.float64), dirs.shape)
        return origins, dirs

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coordinates (N, 2) as (x, y) and camera-z depth (N,)."""
        local = (points - np.asarray(self.position)) @ self.axes.T
        z = local[:, 2]
        safe_z = np.where(np.abs(z) < 1e-9, 1e-9, z)
        uv = np.stack([self.fx * local[:, 0] / safe_z + self.cx, self.fy * local[:, 1] / safe_z + self.cy], 1)
        return uv, z

    def crop(self, box: Sequence[float], size: tuple[int, int]) -> "Camera":
        """The camera whose (h, w) pixel grid samples ``linspace(x1, x2, w)`` x ``linspace(y1, y2, h)``."""
        x1, y1, x2, y2 = (float(v) for v in box)
        h, w = size
        if not (x2 > x1 and y2 > y1 and h > 1 and w > 1):
            raise ValueError(f"crop box {box} or size {size} is empty")
        sx, sy = (w - 1) / (x2 - x1), (h - 1) / (y2 - y1)
        return replace(self, height=h, width=w, fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx - x1) * sx, cy=(self.cy - y1) * sy)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


# ----------------------------------------------------------------------------------------------
# Procedural textures (world coordinates, box-filtered by the pixel footprint)
# ----------------------------------------------------------------------------------------------
def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0, 1) (a murmur-style mix; uint32 arithmetic wraps on purpose)."""
    h = ix.astype(np.int64).astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= iy.astype(np.int64).astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(15)
    return h.astype(np.float64) * (1.0 / 4294967296.0)


_LATTICE_SIDE = 512
_LATTICE = np.random.default_rng(20240611).random((_LATTICE_SIDE, _LATTICE_SIDE + 1))  # fixed: part of the format
_LATTICE[:, -1] = _LATTICE[:, 0]  # the extra column holds ix + 1 without a wrap
_LATTICE_FLAT = _LATTICE.ravel()


def _value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth lattice noise in [0, 1); ``seed`` shifts into a fixed random lattice (a lookup beats hashing)."""
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    mask = _LATTICE_SIDE - 1
    ix = (x0.astype(np.int64) + (seed * 7919 + 101)) & mask
    iy = (y0.astype(np.int64) + (seed * 104729 + 37)) & mask
    iy_next = (iy + 1) & mask
    flat, stride = _LATTICE_FLAT, _LATTICE_SIDE + 1
    top = flat[iy * stride + ix] * (1 - sx) + flat[iy * stride + ix + 1] * sx
    bottom = flat[iy_next * stride + ix] * (1 - sx) + flat[iy_next * stride + ix + 1] * sx
    return top * (1 - sy) + bottom * sy


def _fbm(x, y, footprint, seed: int, base_freq: float, octaves: int, gain: float = 0.55) -> np.ndarray:
    """Zero-mean fractal value noise; octaves finer than ~1.5 pixel footprints fade to their mean."""
    total = np.zeros_like(x)
    norm = 0.0
    for octave in range(octaves):
        freq = base_freq * 2.0**octave
        fade = np.clip(1.5 - 2.0 * footprint * freq, 0.0, 1.0)
        amp = gain**octave
        total += amp * fade * (_value_noise(x * freq, y * freq, seed + 7919 * octave) - 0.5)
        norm += amp
    return total / norm


def _line_coverage(dist: np.ndarray, width: float, footprint: np.ndarray) -> np.ndarray:
    """Share of a pixel (box of side ``footprint``, centre ``dist`` from a line's axis) the line covers."""
    overlap = np.minimum(dist + footprint / 2, width / 2) - np.maximum(dist - footprint / 2, -width / 2)
    return np.clip(overlap / footprint, 0.0, 1.0)


def _grid_coverage(coord: np.ndarray, period: float, width: float, footprint: np.ndarray) -> np.ndarray:
    """Coverage of lines every ``period`` metres; fades to the mean share once a pixel spans a period."""
    dist = np.abs(coord / period - np.round(coord / period)) * period
    far = np.clip(2.0 * footprint / period - 0.5, 0.0, 1.0)
    return (1 - far) * _line_coverage(dist, width, footprint) + far * (width / period)


def _srgb_to_linear(rgb) -> np.ndarray:
    return np.asarray(rgb, dtype=np.float64) ** 2.2


class Material:
    """Albedo (linear RGB) as a function of world position, normal and pixel footprint (metres)."""

    def albedo(self, points: np.ndarray, normals: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"type": type(self).__name__.lower()}


@dataclass(eq=False)
class Solid(Material):
    """A painted or plain object surface: one colour with mild tri-planar noise."""

    color: np.ndarray
    noise: float = 0.12
    scale: float = 6.0
    seed: int = 0

    def albedo(self, points, normals, footprint):
        weights = np.abs(normals) + 1e-6
        weights /= weights.sum(1, keepdims=True)
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        grain = (weights[:, 0] * _fbm(z, y, footprint, self.seed, self.scale, 3)
                 + weights[:, 1] * _fbm(x, z, footprint, self.seed + 1, self.scale, 3)
                 + weights[:, 2] * _fbm(x, y, footprint, self.seed + 2, self.scale, 3))
        return self.color[None] * (1 + 2 * self.noise * grain)[:, None]

    def describe(self):
        return {"type": "solid", "color": np.round(self.color, 4).tolist()}


@dataclass(eq=False)
class Tiles(Material):
    """Tiles or bricks on the plane spanned by world axes ``axes``: grout lines, per-tile tint."""

    color: np.ndarray
    grout_color: np.ndarray
    size: tuple[float, float]
    grout: float
    axes: tuple[int, int] = (0, 2)
    row_offset: float = 0.0  # 0.5 for running-bond bricks
    jitter: float = 0.15
    noise: float = 0.1
    seed: int = 0

    def albedo(self, points, normals, footprint):
        a, b = points[:, self.axes[0]], points[:, self.axes[1]]
        row = np.floor(b / self.size[1])
        a_shift = a + self.row_offset * self.size[0] * np.mod(row, 2)
        col = np.floor(a_shift / self.size[0])
        tint = 1 + self.jitter * (2 * _hash01(col, row, self.seed) - 1)
        tile_far = np.clip(2.0 * footprint / min(self.size) - 0.5, 0.0, 1.0)
        tint = (1 - tile_far) * tint + tile_far
        grain = 1 + 2 * self.noise * _fbm(a, b, footprint, self.seed + 3, 9.0, 3)
        line_a = _grid_coverage(a_shift, self.size[0], self.grout, footprint)
        line_b = _grid_coverage(b, self.size[1], self.grout, footprint)
        grout = 1 - (1 - line_a) * (1 - line_b)
        face = self.color[None] * (tint * grain)[:, None]
        return face * (1 - grout[:, None]) + self.grout_color[None] * grout[:, None]

    def describe(self):
        return {"type": "tiles", "size": list(self.size), "grout": self.grout, "row_offset": self.row_offset}


@dataclass(eq=False)
class Asphalt(Material):
    """Dark grainy asphalt with white markings: dashed centre line, edge lines, optional zebra."""

    color: np.ndarray
    centre_x: float
    half_width: float
    zebra_z: float | None = None
    seed: int = 0

    def albedo(self, points, normals, footprint):
        x, z = points[:, 0], points[:, 2]
        grain = 1 + 0.9 * _fbm(x, z, footprint, self.seed, 1.5, 6)
        base = self.color[None] * grain[:, None]
        dash_along = _grid_coverage(z + 1.25, 5.0, 2.5, footprint)
        paint = _line_coverage(np.abs(x - self.centre_x), 0.12, footprint) * dash_along
        for edge in (self.centre_x - self.half_width + 0.3, self.centre_x + self.half_width - 0.3):
            paint = np.maximum(paint, _line_coverage(np.abs(x - edge), 0.1, footprint))
        if self.zebra_z is not None:
            inside = _line_coverage(np.abs(z - self.zebra_z), 3.0, footprint)
            across = _grid_coverage(x - self.centre_x + 0.25, 1.0, 0.5, footprint)
            road = _line_coverage(np.abs(x - self.centre_x), 2 * self.half_width - 1.0, footprint)
            paint = np.maximum(paint, inside * across * road)
        white = np.array([0.72, 0.72, 0.68])[None] * (1 + 0.3 * _fbm(x, z, footprint, self.seed + 9, 4.0, 3))[:, None]
        return base * (1 - paint[:, None]) + white * paint[:, None]

    def describe(self):
        return {"type": "asphalt", "centre_x": self.centre_x, "half_width": self.half_width, "zebra_z": self.zebra_z}


@dataclass(eq=False)
class Grass(Material):
    color: np.ndarray
    seed: int = 0

    def albedo(self, points, normals, footprint):
        x, z = points[:, 0], points[:, 2]
        patches = _fbm(x, z, footprint, self.seed, 0.6, 3)
        blades = _fbm(x, z, footprint, self.seed + 5, 8.0, 4)
        dry = np.clip(0.5 + 2.0 * patches, 0, 1)[:, None]
        tone = self.color[None] * (1 - 0.55 * dry) + np.array([0.2, 0.17, 0.06])[None] * 0.55 * dry
        return tone * (1 + 1.4 * blades)[:, None]


@dataclass(eq=False)
class Faced(Material):
    """One material on faces looking up (a pavement's top), another on the rest (its kerb face)."""

    top: Material
    side: Material

    def albedo(self, points, normals, footprint):
        out = self.side.albedo(points, normals, footprint)
        rows = np.nonzero(normals[:, 1] > 0.5)[0]
        if rows.size:
            out[rows] = self.top.albedo(points[rows], normals[rows], footprint[rows])
        return out

    def describe(self):
        return {"type": "faced", "top": self.top.describe(), "side": self.side.describe()}


@dataclass(eq=False)
class Banded(Material):
    """Materials in bands along world x (road between verges): ``edges`` sorted, one more material."""

    edges: tuple[float, ...]
    materials: tuple[Material, ...]

    def albedo(self, points, normals, footprint):
        band = np.searchsorted(np.asarray(self.edges), points[:, 0])
        out = np.empty((len(points), 3))
        for index, material in enumerate(self.materials):
            rows = np.nonzero(band == index)[0]
            if rows.size:
                out[rows] = material.albedo(points[rows], normals[rows], footprint[rows])
        return out

    def describe(self):
        return {"type": "banded", "edges": list(self.edges), "materials": [m.describe() for m in self.materials]}


# ----------------------------------------------------------------------------------------------
# Primitives: analytic ray intersection in a local frame whose y axis is the support normal
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Frame:
    """``local = axes @ (p - origin)``; rows of ``axes`` are the local x, y (support normal), z."""

    origin: np.ndarray
    axes: np.ndarray

    @staticmethod
    def on(origin, normal, spin: float = 0.0) -> "Frame":
        normal = np.asarray(normal, dtype=np.float64)
        reference = _UP if abs(normal @ _UP) < 0.9 else np.array([0.0, 0.0, 1.0])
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
        normals = np.where(on_top[:, None], _UP[None], side_n)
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


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------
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


def _cast(prims: Sequence[Primitive], origins, dirs, candidates: Sequence[np.ndarray | None] | None = None):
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


def _screen_candidates(prims: Sequence[Primitive], camera: Camera) -> list[np.ndarray | None]:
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


def _sun_basis(sun: np.ndarray) -> np.ndarray:
    """(2, 3): two unit vectors orthogonal to the sun direction."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(sun[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    first = np.cross(sun, helper)
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(sun, first)])


def _shadow_tests(prims, points, normals, sun, track: set[int]):
    """Which points (N, 3) some primitive hides from the sun; per-uid masks for ``track``."""
    n = len(points)
    blocked = np.zeros(n, dtype=bool)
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
    for uid in track:
        by_uid.setdefault(uid, np.zeros(n, dtype=bool))
    return blocked, by_uid


def _tonemap(color: np.ndarray, exposure: float) -> np.ndarray:
    return np.round(255 * np.clip(color * exposure, 0, 1) ** (1 / 2.2)).astype(np.uint8)


def render(prims: Sequence[Primitive], camera: Camera, lighting: Lighting, track: set[int] = frozenset()) -> Render:
    """Ray cast ``prims`` from ``camera``; ``track`` names the uids whose shadows are reported apart."""
    height, width = camera.height, camera.width
    origins, dirs = camera.rays()
    t, normals, faces, which = _cast(prims, origins, dirs, _screen_candidates(prims, camera))
    missed = which < 0
    t = np.where(missed, 1e3, t)  # never happens with facades, kept so a bad layout cannot crash
    points = origins + t[:, None] * dirs
    uid_of = np.array([p.uid for p in prims] + [0], dtype=np.int64)
    uids = uid_of[which]
    footprint = t / camera.fx / np.maximum(np.abs((normals * dirs).sum(1)) / np.linalg.norm(dirs, axis=1), 0.15)
    albedo = np.full((len(t), 3), 0.5)
    structure = np.zeros(len(t), dtype=bool)
    for index, prim in enumerate(prims):
        rows = np.nonzero(which == index)[0]
        if rows.size == 0:
            continue
        albedo[rows] = prim.material.albedo(points[rows], normals[rows], footprint[rows])
        if prim.structure:
            structure[rows] = ~np.isin(faces[rows], prim.flat_faces)
    blocked, by_uid = _shadow_tests(prims, points, normals, lighting.sun, set(track))
    sky = lighting.ambient_rgb[None] * (0.65 + 0.35 * normals[:, 1:2])
    direct = lighting.sun_rgb[None] * np.clip(normals @ lighting.sun, 0, None)[:, None]
    light = sky + direct * ~blocked[:, None]
    lit = sky + direct
    color = np.clip(albedo, 0, 1) * light
    color[missed] = [0.6, 0.7, 0.9]
    shape3 = (height, width, 3)
    return Render(
        color=color.reshape(shape3), albedo=albedo.reshape(shape3), light=light.reshape(shape3),
        lit=lit.reshape(shape3), sky=sky.reshape(shape3), depth=t.reshape(height, width).astype(np.float32),
        uid=uids.reshape(height, width).astype(np.int32),
        surface=(uids * _FACES + faces).reshape(height, width), structure=structure.reshape(height, width),
        points=points.reshape(shape3), normals=normals.reshape(shape3),
        shadow_by={uid: mask.reshape(height, width) for uid, mask in by_uid.items()},
        shadow_any=blocked.reshape(height, width),
    )


# ----------------------------------------------------------------------------------------------
# Layouts: a setting (ground, facades, pavement, plinth) and the objects standing in it
# ----------------------------------------------------------------------------------------------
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
            _, _, faces, which = _cast(env, origins, dirs)
            uids = np.array([p.uid for p in env] + [0])[which]
            self._env_surfaces = (uids * _FACES + faces).reshape(self.camera.height, self.camera.width)
        return self._env_surfaces

    def object(self, uid: int) -> WorldObject:
        return next(obj for obj in self.objects if obj.uid == uid)

    def next_uid(self) -> int:
        return max(obj.uid for obj in self.objects) + 1


def _random_color(rng, saturation=(0.15, 0.7), value=(0.3, 0.8)) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), rng.uniform(*saturation) * 255, rng.uniform(*value) * 255]]])
    return _srgb_to_linear(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0)


def _grey(level: float, tint=(1.0, 1.0, 1.0)) -> np.ndarray:
    return _srgb_to_linear(np.clip(level * np.asarray(tint), 0, 1))


def _seed(rng) -> int:
    return int(rng.integers(0, 2**31 - 1))


def _build_setting(rng: np.random.Generator, size: tuple[int, int], near_wall: bool, raised: bool = False) -> Layout:
    """Camera, sun, ground and facades; a raised pavement or a plinth now and then (``raised``: often)."""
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

    objects: list[WorldObject] = []
    supports: dict[str, Support] = {}

    def tiles(scale=1.0, axes=(0, 2)):
        side = rng.uniform(0.3, 0.6) * scale
        return Tiles(_grey(rng.uniform(0.45, 0.7), rng.uniform(0.9, 1.1, 3)), _grey(rng.uniform(0.2, 0.35)),
                     (side, side * rng.choice([1.0, 1.0, 2.0])), rng.uniform(0.012, 0.025), axes,
                     jitter=rng.uniform(0.06, 0.2), seed=_seed(rng))

    grass = Grass(_srgb_to_linear([0.32, 0.5, 0.2]) * rng.uniform(0.8, 1.2), seed=_seed(rng))
    wall_left = road_centre - road_half - rng.uniform(2.0, 4.0)
    wall_right = road_centre + road_half + rng.uniform(2.0, 4.0)
    if setting == "street":
        asphalt = Asphalt(_grey(rng.uniform(0.3, 0.4)), road_centre, road_half,
                          zebra_z=float(rng.uniform(4, 9)) if rng.random() < 0.35 else None, seed=_seed(rng))
        verge = tiles() if rng.random() < 0.6 else grass
        ground_material = Banded((road_centre - road_half, road_centre + road_half), (verge, asphalt, verge))
    elif setting == "plaza":
        ground_material = tiles()
    else:
        path = tiles(0.8) if rng.random() < 0.5 else Asphalt(_grey(0.35), road_centre, 1.2, seed=_seed(rng))
        half = rng.uniform(1.0, 1.8)
        ground_material = Banded((road_centre - half, road_centre + half), (grass, path, grass))
    objects.append(WorldObject(1, "ground", "env", [Plane(1, ground_material, casts_shadow=False, structure=False,
                                                          point=np.zeros(3), normal=_UP.copy())]))
    supports["ground"] = Support("ground", 1 * _FACES, _UP.copy(), True, plane_uid=1)

    back_z = rng.uniform(6.5, 9.0) if near_wall else rng.uniform(14.0, 30.0)
    for uid, (name, point, normal) in enumerate(
            [("wall_left", (wall_left, 0, 0), (1, 0, 0)), ("wall_right", (wall_right, 0, 0), (-1, 0, 0)),
             ("wall_back", (0, 0, back_z), (0, 0, -1))], start=2):
        axes = (2, 1) if name != "wall_back" else (0, 1)
        if rng.random() < 0.6:
            brick_w = rng.uniform(0.22, 0.3)
            facade = Tiles(_srgb_to_linear(np.array([0.62, 0.33, 0.24]) * rng.uniform(0.75, 1.15, 3)), _grey(0.55),
                           (brick_w, brick_w / 3.3), 0.012, axes, row_offset=0.5, jitter=0.18, seed=_seed(rng))
        else:
            facade = Solid(_random_color(rng, (0.05, 0.3), (0.55, 0.85)), noise=0.08, scale=2.0, seed=_seed(rng))
        wall = Plane(uid, facade, casts_shadow=False, structure=False, point=np.asarray(point, float),
                     normal=np.asarray(normal, float))
        objects.append(WorldObject(uid, name, "env", [wall]))
        supports[name] = Support(name, uid * _FACES, np.asarray(normal, float), True, plane_uid=uid)

    uid = 5
    if setting == "street":
        kerb_height = rng.uniform(0.1, 0.16)
        for side in ("left", "right"):
            if rng.random() > (0.75 if raised else 0.55):
                continue
            inner = road_centre - road_half if side == "left" else road_centre + road_half
            outer = (wall_left - 1.0) if side == "left" else (wall_right + 1.0)
            lo, hi = np.array([min(inner, outer), 0.0, -4.0]), np.array([max(inner, outer), kerb_height, back_z + 1.0])
            material = Faced(tiles(), Solid(_grey(rng.uniform(0.55, 0.7)), noise=0.08, seed=_seed(rng)))
            objects.append(WorldObject(uid, "pavement", "env", [Box(uid, material, flat_faces=(3,),
                                                                    frame=Frame(np.zeros(3), np.eye(3)), lo=lo, hi=hi)],
                                       params={"side": side, "kerb_height": kerb_height}))
            supports[f"pavement_{side}"] = Support(f"pavement_{side}", uid * _FACES + 3, _UP.copy(), False)
            uid += 1
    pavement_spans = [(o.prims[0].lo[0], o.prims[0].hi[0]) for o in objects if o.kind == "pavement"]
    forward = rng.uniform(3.2, 5.0)
    across = camera_x + forward * math.tan(camera.yaw) + rng.uniform(-1.0, 1.0)
    half_w, half_d, top = rng.uniform(0.7, 1.1), rng.uniform(0.6, 1.0), rng.uniform(0.2, 0.45)
    clear = all(across + half_w + 0.3 < lo or across - half_w - 0.3 > hi for lo, hi in pavement_spans)
    if rng.random() < (0.9 if raised else 0.35) and not near_wall and clear:
        frame = Frame(np.array([across, 0.0, forward]), np.eye(3))
        material = Faced(Solid(_random_color(rng, (0.0, 0.25), (0.5, 0.8)), noise=0.06, seed=_seed(rng)),
                         Solid(_grey(rng.uniform(0.45, 0.65)), noise=0.1, seed=_seed(rng)))
        plinth = WorldObject(uid, "plinth", "env", [Box(uid, material, frame=frame, lo=np.array([-half_w, 0, -half_d]),
                                                        hi=np.array([half_w, top, half_d]))],
                             support="ground", frame=frame, footprint=math.hypot(half_w, half_d),
                             params={"half_width": half_w, "half_depth": half_d, "height": top})
        objects.append(plinth)
        supports["plinth"] = Support("plinth", uid * _FACES + 3, _UP.copy(), False)
    info = {"setting": setting, "road_centre": road_centre, "road_half_width": road_half,
            "walls": [wall_left, wall_right, back_z], "supports": sorted(supports)}
    return Layout(camera, lighting, objects, supports, info)


def _make_object(rng, kind: str, uid: int, role: str, support: Support, anchor: np.ndarray, scale: float,
                 spin: float) -> WorldObject:
    """A real object of ``kind`` standing on (or sunk into) ``support`` at ``anchor``."""
    frame = Frame.on(anchor, support.normal, spin)
    material = Solid(_random_color(rng), noise=rng.uniform(0.04, 0.14), scale=rng.uniform(3, 8), seed=_seed(rng))
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731 (a short local sampler reads better here)
    if kind == "box":
        w, d, h = u(0.35, 0.9) * scale, u(0.35, 0.9) * scale, u(0.2, 0.75) * scale
        prims = [Box(uid, material, frame=frame, lo=np.array([-w / 2, 0, -d / 2]), hi=np.array([w / 2, h, d / 2]))]
        params, footprint = {"width": w, "depth": d, "height": h}, math.hypot(w, d) / 2
    elif kind == "kerb":
        w, d, h = u(1.2, 2.4) * scale, u(0.2, 0.35), u(0.1, 0.2)
        kerb_material = Solid(_grey(u(0.5, 0.75)), noise=0.1, scale=u(3, 8), seed=_seed(rng))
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
        pit_material = Solid(_grey(u(0.35, 0.6), rng.uniform(0.9, 1.1, 3)), noise=0.12, scale=u(3, 8), seed=_seed(rng))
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


def _fits(layout: Layout, obj: WorldObject, margin: float) -> bool:
    """The footprint (plus ``margin``) lies on its support and clear of every other object's."""
    support = layout.supports[obj.support]
    for other in layout.objects:
        if other.frame is not None and other.uid != obj.uid and other.kind != "plinth":
            if np.linalg.norm(other.frame.origin - obj.frame.origin) < other.footprint + obj.footprint + margin:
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
    t, _, faces, which = _cast(env, points + lift * support.normal, np.broadcast_to(-support.normal, points.shape))
    uids = np.array([p.uid for p in env] + [0])[which]
    return bool(np.all((uids * _FACES + faces == support.surface) & (np.abs(t - lift) < 1e-4)))


def _screen_box(camera: Camera, obj: WorldObject) -> np.ndarray | None:
    """[x1, y1, x2, y2] of the object's projected bounds; None when any corner is behind the camera."""
    corners = np.concatenate([p.bounds() for p in obj.prims])
    uv, z = camera.project(corners)
    if z.min() < 0.3:
        return None
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def _boxes_overlap(a, b, pad: float) -> bool:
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
    t, _, faces, which = _cast(env, origin, direction)
    if which[0] < 0 or env[which[0]].uid * _FACES + faces[0] != support.surface:
        return None
    return origin[0] + t[0] * direction[0]


def _place(rng, layout: Layout, kind: str, role: str, support: Support, rows, cols, scale_range, inside: bool,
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
        if not _fits(layout, obj, margin=0.12):
            continue
        box = _screen_box(camera, obj)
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


# ----------------------------------------------------------------------------------------------
# Paintings: the twin's appearance laid on the flat surface, with cues that give paint away
# ----------------------------------------------------------------------------------------------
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
    blocked, _ = _shadow_tests(prims, points, normals, sun, set())
    out.ravel()[rows] = blocked
    return out


def _painted_parts(layout: Layout, twin: Render, flat: Render, illusion: Illusion, cue: PaintCue):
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


def _check(layout: Layout, twin: Render, flat: Render, illusions: list[Illusion], parts) -> str | None:
    """Why these painted regions are unusable (None: usable)."""
    height, width = twin.depth.shape
    kernel = np.ones((7, 7), np.uint8)
    regions = [body | shadow for body, shadow in parts]
    tracked = {ill.uid for ill in illusions} | {ill.nested_uid for ill in illusions if ill.nested_uid is not None}
    for j, (illusion, (body, shadow)) in enumerate(zip(illusions, parts)):
        region = regions[j]
        area = int(region.sum())
        if area < max(64, 0.004 * height * width) or area > 0.3 * height * width:
            return "size"
        if body.sum() < 0.7 * (twin.uid == illusion.uid).sum():
            return "cut"
        if region[:2].any() or region[-2:].any() or region[:, :2].any() or region[:, -2:].any():
            return "image border"
        near = cv2.dilate(region.astype(np.uint8), kernel).astype(bool)
        allowed = {illusion.uid, illusion.support.surface // _FACES}
        if illusion.nested_uid is not None:
            allowed.add(illusion.nested_uid)
        allowed_list = sorted(allowed)
        for view in (twin, flat):
            foreign = ~np.isin(view.uid[near], allowed_list)
            if (view.structure[near] & foreign).any():
                return "occluded"
            own_shadows = np.zeros(near.sum(), dtype=bool)
            for uid in tracked & allowed:
                if uid in view.shadow_by:
                    own_shadows |= view.shadow_by[uid][near]
            if (view.shadow_any[near] & ~own_shadows).any():
                return "shadowed"
        for k, other in enumerate(illusions):
            if k != j and (near & regions[k]).any():
                return "touching"
            if k != j and twin.shadow_by[other.uid][near].any():
                return "cross shadow"
    return None


def _simplify(contour: np.ndarray) -> np.ndarray | None:
    approx = cv2.approxPolyDP(contour, 0.7, True).reshape(-1, 2)
    if len(approx) >= 3:
        return approx
    points = contour.reshape(-1, 2)
    return points if len(points) >= 3 else None


def _polygons(region: np.ndarray, paintable: np.ndarray, nested: np.ndarray | None):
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


def _compose(twin: Render, flat: Render, illusions: list[Illusion], parts, regions, cue: PaintCue, zoom: float,
             rng: np.random.Generator | None) -> np.ndarray:
    """The painted scene in linear RGB: the flat view with each region repainted."""
    color = flat.color.copy()
    for illusion, (body, shadow), region in zip(illusions, parts, regions):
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


# ----------------------------------------------------------------------------------------------
# Scenes and negatives
# ----------------------------------------------------------------------------------------------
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
    material = Solid(_random_color(rng), noise=0.08, seed=_seed(rng))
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
    if not _fits(layout, nested, margin=0.02):
        return None
    layout.objects.append(nested)
    return nested


def _attempt(rng, seed: int, index: int, size, cue: PaintCue, want_nested: bool, want_two: bool,
             distractors: bool) -> WorldScene | str:
    near_wall = want_two and rng.random() < 0.3
    layout = _build_setting(rng, size, near_wall, raised=want_two and not near_wall)
    supports = layout.supports
    pavements = [s for name, s in supports.items() if name.startswith("pavement")]
    first = pavements[int(rng.integers(len(pavements)))] if pavements and rng.random() < 0.25 else supports["ground"]
    pool = _NESTABLE_KINDS if want_nested else OBJECT_KINDS
    scale = (1.1, 1.5) if want_nested else (0.8, 1.25)  # a painting big enough to stand an object on
    rows, cols = ((0.5, 0.88), (0.2, 0.8)) if first.name == "ground" else ((0.25, 0.92), (0.05, 0.95))
    painted = [_place(rng, layout, _pick_kind(rng, _kinds_for(first, pool)), "illusion", first, rows, cols, scale,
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
            painted.append(_place(rng, layout, _pick_kind(rng, _kinds_for(second)), "illusion", second,
                                  rows, (0.05, 0.95), scale, inside=True))
        if len(painted) < 2 or painted[1] is None:
            return "no room for a second painting"
    boxes = [_screen_box(layout.camera, obj) for obj in painted]
    for _ in range(int(rng.integers(0, 4)) if distractors else 0):
        candidates = [s for name, s in supports.items() if not name.startswith("wall")]
        support = candidates[int(rng.integers(len(candidates)))]
        obj = _place(rng, layout, _pick_kind(rng, _kinds_for(support)), "distractor", support,
                     (0.2, 0.98), (0.0, 1.0), (0.7, 1.2), inside=False, tries=4)
        if obj is not None and any(_boxes_overlap(_screen_box(layout.camera, obj), b, 10) for b in boxes):
            layout.objects.remove(obj)
    illusions = [Illusion(obj.uid, supports[obj.support], obj.kind,
                          _turned_sun(rng, layout.lighting.sun, cue.shadow_rotation_deg)) for obj in painted]
    painted_uids = {ill.uid for ill in illusions}

    def views():
        track = painted_uids | {ill.nested_uid for ill in illusions if ill.nested_uid is not None}
        twin = render(layout.prims(), layout.camera, layout.lighting, track=track)
        flat = render(layout.prims(exclude=painted_uids), layout.camera, layout.lighting, track=track - painted_uids)
        return twin, flat, [_painted_parts(layout, twin, flat, ill, cue) for ill in illusions]

    twin, flat, parts = views()
    reason = _check(layout, twin, flat, illusions, parts)
    if reason:
        return reason
    nested_mask = None
    if want_nested:
        nested = _place_nested(rng, layout, flat, illusions[0], parts[0][0] | parts[0][1])
        if nested is None:
            return "no room for a nested object"
        illusions[0].nested_uid = nested.uid
        twin, flat, parts = views()
        reason = _check(layout, twin, flat, illusions, parts)
        if reason:
            return reason
        nested_mask = flat.uid == nested.uid
    outlines, exclusions, regions = [], [], []
    for illusion, (body, shadow) in zip(illusions, parts):
        paintable = flat.surface == illusion.support.surface
        result = _polygons(body | shadow, paintable, nested_mask if illusion.nested_uid is not None else None)
        if isinstance(result, str):
            return result
        outer, excluded, region = result
        if illusion.nested_uid is not None and not _exclusion_covered(outer, excluded):
            return "nested object not inside its painting"
        outlines.append(outer)
        exclusions.append(excluded)
        regions.append(region)
    painting = _compose(twin, flat, illusions, parts, regions, cue, 1.0, rng)
    exposure = layout.lighting.exposure
    paint_mask = np.zeros(flat.depth.shape, np.uint8)
    for j, region in enumerate(regions):
        paint_mask[region] = j + 1
    return WorldScene(seed, index, layout, illusions, cue, _tonemap(painting, exposure), _tonemap(twin.color, exposure),
                      _tonemap(flat.color, exposure), flat.depth, twin.depth, _structure_ids(flat),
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
    rng = np.random.default_rng([seed, _SCENE_STREAM, index])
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
    rng = np.random.default_rng([seed, _NEGATIVE_STREAM, index])
    height, width = size
    for attempt in range(max_attempts):
        layout = _build_setting(rng, size, near_wall=False)
        candidates = [s for name, s in layout.supports.items() if not name.startswith("wall")]
        for slot in range(int(rng.integers(1, 5))):
            support = candidates[int(rng.integers(len(candidates)))]
            rows = (0.45, 0.9) if slot == 0 else (0.2, 0.98)
            _place(rng, layout, _pick_kind(rng, _kinds_for(support)), "object", support, rows, (0.1, 0.9),
                   (0.8, 1.25), inside=slot == 0, tries=6)
        if not any(o.role == "object" for o in layout.objects):
            continue
        view = render(layout.prims(), layout.camera, layout.lighting)
        structure = _structure_ids(view)
        objects = [o.uid for o in layout.objects if o.role == "object"]
        if np.isin(structure, objects).sum() < max(64, 0.004 * height * width):
            continue
        return WorldNegative(seed, index, layout, _tonemap(view.color, layout.lighting.exposure), view.depth, structure,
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
    twin = render(layout.prims(), camera, layout.lighting, track=track)
    flat = render(layout.prims(exclude=painted_uids), camera, layout.lighting, track=track - painted_uids)
    parts = [_painted_parts(view_layout, twin, flat, ill, cue) for ill in scene.illusions]
    regions = [body | shadow for body, shadow in parts]
    color = _compose(twin, flat, scene.illusions, parts, regions, cue, camera.fx / layout.camera.fx, None)
    paint_mask = np.zeros(flat.depth.shape, np.uint8)
    for j, region in enumerate(regions):
        paint_mask[region] = j + 1
    exposure = layout.lighting.exposure
    return {"painting": _tonemap(color, exposure), "twin": _tonemap(twin.color, exposure),
            "flat": _tonemap(flat.color, exposure), "depth": flat.depth, "twin_depth": twin.depth,
            "paint_mask": paint_mask}


# ----------------------------------------------------------------------------------------------
# Writing a world
# ----------------------------------------------------------------------------------------------
def _write_png(path: Path, image: np.ndarray) -> None:
    array = image[..., ::-1] if image.ndim == 3 else image  # OpenCV writes BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(array)):
        raise OSError(f"mirage world: could not write {path}")


def _write_json(path: Path, payload: dict) -> None:
    path.write_text(json.dumps(payload, indent=1, sort_keys=False) + "\n")


def _folders(out: Path) -> None:
    for folder in ("scenes", "twins", "flat", "negatives", "depth/scenes", "depth/twins", "depth/negatives",
                   "masks/scenes", "masks/twins", "masks/negatives", "masks/paint", "meta/scenes", "meta/negatives"):
        (out / folder).mkdir(parents=True, exist_ok=True)


def write_scene(out: Path, scene: WorldScene) -> dict:
    """Write one painted scene (and its twin and flat control) under ``out``; -> its meta."""
    key = scene.key
    paths = {"image": f"scenes/{key}.png", "annotation": f"scenes/{key}.json", "depth": f"depth/scenes/{key}.npy",
             "structure_mask": f"masks/scenes/{key}.png", "paint_mask": f"masks/paint/{key}.png",
             "twin": f"twins/{key}.png", "twin_depth": f"depth/twins/{key}.npy",
             "twin_structure_mask": f"masks/twins/{key}.png", "flat": f"flat/{key}.png",
             "flat_depth": f"depth/scenes/{key}.npy"}
    _write_png(out / paths["image"], scene.painting)
    _write_json(out / paths["annotation"], scene.labelme(f"{key}.png"))
    np.save(out / paths["depth"], scene.depth.astype(np.float32))
    _write_png(out / paths["structure_mask"], scene.structure)
    _write_png(out / paths["paint_mask"], scene.paint_mask)
    _write_png(out / paths["twin"], scene.twin)
    np.save(out / paths["twin_depth"], scene.twin_depth.astype(np.float32))
    _write_png(out / paths["twin_structure_mask"], scene.twin_structure)
    _write_png(out / paths["flat"], scene.flat)
    meta = scene.meta(paths)
    _write_json(out / f"meta/scenes/{key}.json", meta)
    return meta


def write_negative(out: Path, negative: WorldNegative) -> dict:
    key = negative.key
    paths = {"image": f"negatives/{key}.png", "depth": f"depth/negatives/{key}.npy",
             "structure_mask": f"masks/negatives/{key}.png"}
    _write_png(out / paths["image"], negative.image)
    np.save(out / paths["depth"], negative.depth.astype(np.float32))
    _write_png(out / paths["structure_mask"], negative.structure)
    meta = negative.meta(paths)
    _write_json(out / f"meta/negatives/{key}.json", meta)
    return meta


def _make_and_write(job: tuple) -> dict:
    """Worker: one scene or negative -> the few facts the summary counts."""
    out, stream, seed, index, size, cue, nested_share, two_surface_share = job
    if stream == _SCENE_STREAM:
        scene = make_scene(seed, index, size, cue, nested_share=nested_share, two_surface_share=two_surface_share)
        write_scene(Path(out), scene)
        return {"stream": stream, "kinds": [ill.kind for ill in scene.illusions],
                "supports": [ill.support.name for ill in scene.illusions], "nested": scene.nested,
                "two_surface": scene.two_surface, "polygons": len(scene.shapes()), "attempts": scene.attempts}
    negative = make_negative(seed, index, size)
    write_negative(Path(out), negative)
    return {"stream": stream, "kinds": [o.kind for o in negative.layout.objects if o.role == "object"],
            "attempts": negative.attempts}


def _count(values) -> dict:
    counts: dict[str, int] = {}
    for value in values:
        counts[value] = counts.get(value, 0) + 1
    return dict(sorted(counts.items()))


def generate_world(out: Path, scenes: int, seed: int, size: tuple[int, int] = DEFAULT_SIZE,
                   negatives: int | None = None, *, cue: PaintCue | None = None, nested_share: float = 0.15,
                   two_surface_share: float = 0.2, workers: int = 1, progress: bool = True) -> dict:
    """Render a Mirage World under ``out`` (layout in the module docstring); -> summary.

    ``negatives`` defaults to a quarter of ``scenes`` (the 4:1 illusion:negative batches).
    ``workers`` > 1 renders in that many processes; the bytes do not depend on it."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    if scenes < 0 or (negatives is not None and negatives < 0):
        raise ValueError(f"mirage world: counts must be >= 0, got scenes={scenes}, negatives={negatives}")
    height, width = (int(v) for v in size)
    if height < 32 or width < 32:
        raise ValueError(f"mirage world: size {size} is too small (at least 32 x 32)")
    negatives = math.ceil(scenes / 4) if negatives is None else int(negatives)
    cue = cue or PaintCue()
    out = Path(out)
    _folders(out)
    jobs = [(str(out), _SCENE_STREAM, seed, i, (height, width), cue, nested_share, two_surface_share)
            for i in range(scenes)]
    jobs += [(str(out), _NEGATIVE_STREAM, seed, i, (height, width), cue, nested_share, two_surface_share)
             for i in range(negatives)]
    results: list[dict] = []
    start = time.perf_counter()
    columns = (TextColumn("mirage world"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("render", total=len(jobs))
        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for result in pool.map(_make_and_write, jobs, chunksize=8):
                    results.append(result)
                    bar.advance(task)
        else:
            for job in jobs:
                results.append(_make_and_write(job))
                bar.advance(task)
    elapsed = time.perf_counter() - start
    scene_results = [r for r in results if r["stream"] == _SCENE_STREAM]
    negative_results = [r for r in results if r["stream"] == _NEGATIVE_STREAM]
    world = {
        "generator": "mirage_world", "generator_version": GENERATOR_VERSION, "seed": seed,
        "size": [height, width], "cue": asdict(cue), "nested_share": nested_share,
        "two_surface_share": two_surface_share,
        "counts": {"scenes": scenes, "negatives": negatives,
                   "illusions": sum(len(r["kinds"]) for r in scene_results),
                   "polygons": sum(r["polygons"] for r in scene_results),
                   "nested": sum(r["nested"] for r in scene_results),
                   "two_surface": sum(r["two_surface"] for r in scene_results),
                   "illusion_kinds": _count(k for r in scene_results for k in r["kinds"]),
                   "illusion_supports": _count(s for r in scene_results for s in r["supports"]),
                   "negative_object_kinds": _count(k for r in negative_results for k in r["kinds"])},
        "layout": {"scenes": "scenes/<key>.png|json", "twins": "twins/<key>.png", "flat": "flat/<key>.png",
                   "negatives": "negatives/<key>.png", "depth": "depth/{scenes,twins,negatives}/<key>.npy",
                   "masks": "masks/{scenes,twins,negatives,paint}/<key>.png",
                   "meta": "meta/{scenes,negatives}/<key>.json"},
    }
    _write_json(out / "world.json", world)
    rendered = scenes + negatives
    return {**world, "out": str(out), "elapsed_s": round(elapsed, 3),
            "items_per_s": round(rendered / elapsed, 3) if elapsed > 0 else None,
            "mean_attempts": round(float(np.mean([r["attempts"] for r in results])), 3) if results else None}


# ----------------------------------------------------------------------------------------------
# Command line: ``python -m mirage_gsd world --out DIR --scenes N --seed S``
# ----------------------------------------------------------------------------------------------
def add_world_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    defaults = PaintCue()
    parser.add_argument("--out", type=Path, required=True, help="folder to write the world into")
    parser.add_argument("--scenes", type=int, default=2000, help="painted scenes (each with twin and flat)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--negatives", type=int, default=None, help="real-object scenes (default: scenes / 4)")
    parser.add_argument("--size", type=int, nargs=2, default=list(DEFAULT_SIZE), metavar=("H", "W"))
    parser.add_argument("--workers", type=int, default=1, help="processes (bytes do not depend on it)")
    parser.add_argument("--nested-share", type=float, default=0.15)
    parser.add_argument("--two-surface-share", type=float, default=0.2)
    parser.add_argument("--cue-texture", type=float, default=defaults.texture_through)
    parser.add_argument("--cue-border", type=float, default=defaults.border_px)
    parser.add_argument("--cue-shadow", choices=SHADOW_MODES, default=defaults.shadow)
    parser.add_argument("--cue-posterize", type=int, default=defaults.posterize)
    parser.add_argument("--cue-contrast", type=float, default=defaults.contrast)
    parser.add_argument("--cue-grain", type=float, default=defaults.grain)
    parser.add_argument("--no-progress", action="store_true")
    return parser


def run_world(args: argparse.Namespace) -> dict:
    cue = PaintCue(texture_through=args.cue_texture, border_px=args.cue_border, shadow=args.cue_shadow,
                   posterize=args.cue_posterize, contrast=args.cue_contrast, grain=args.cue_grain)
    summary = generate_world(args.out, args.scenes, args.seed, tuple(args.size), args.negatives, cue=cue,
                             nested_share=args.nested_share, two_surface_share=args.two_surface_share,
                             workers=args.workers, progress=not args.no_progress)
    print(f"mirage world: {summary['counts']['scenes']} scenes + {summary['counts']['negatives']} negatives "
          f"in {summary['elapsed_s']:.1f} s ({summary['items_per_s']} /s) -> {summary['out']}")
    return summary


def world_main(argv: Sequence[str] | None = None) -> dict:
    parser = add_world_arguments(argparse.ArgumentParser(prog="mirage-gsd world", description=__doc__.split("\n")[0]))
    return run_world(parser.parse_args(argv))
