"""Procedural materials in world coordinates: solid, tiles, asphalt, grass, facades, bands.

Textures are computed where the ray hits, box-filtered by the pixel's footprint, so they
foreshorten like the real thing. The value-noise lattice is fixed: it is part of the format
(the same seed writes the same bytes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def srgb_to_linear(rgb) -> np.ndarray:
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
