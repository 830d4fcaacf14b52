"""Mirage World's pinhole camera: a ray per pixel, projection, and the camera of a crop.

Pixel ``(row i, col j)`` has its centre at ``(x=j, y=i)``. :meth:`Camera.crop` is the camera
whose pixels sample a crop box ``[x1, y1, x2, y2]`` at ``linspace(x1, x2, w)`` by
``linspace(y1, y2, h)``: the positions the scoring protocol samples ``D_full`` at, so a crop view
can be rendered natively instead of upsampled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np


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

    def crop(self, box: Sequence[float], size: tuple[int, int]) -> Camera:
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
