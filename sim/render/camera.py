"""A pinhole front camera: world points -> pixels, and near-plane clipping. numpy only.

Frames: the ego's (x forward, y left, z up) and the camera's (x right, y down, z forward).
Mounted like Bench2Drive's CAM_FRONT: 0.80 m ahead of the ego's centre, 1.60 m up, 70 deg
horizontal field of view, square pixels, principal point at the image centre. A ground
point `d` metres ahead of the lens lands on row `cy + f * height / d`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PinholeCamera"]


@dataclass(frozen=True)
class PinholeCamera:
    width: int = 384  # [px]
    height: int = 384  # [px]
    fov_deg: float = 70.0  # horizontal
    mount_x: float = 0.80  # [m] ahead of the ego's centre
    mount_z: float = 1.60  # [m] above the ground
    near: float = 0.3  # [m] near clipping plane

    @property
    def f(self) -> float:
        """[px] focal length (fx = fy)."""
        return self.width / 2 / math.tan(math.radians(self.fov_deg) / 2)

    @property
    def cx(self) -> float:
        return self.width / 2

    @property
    def cy(self) -> float:
        return self.height / 2

    def to_camera(self, pts: np.ndarray, ego_x: float, ego_y: float,
                  ego_heading: float) -> np.ndarray:
        """(n, 3) world (x, y, z) -> (n, 3) camera (right, down, forward)."""
        c, s = math.cos(ego_heading), math.sin(ego_heading)
        dx, dy = pts[:, 0] - ego_x, pts[:, 1] - ego_y
        fwd = dx * c + dy * s - self.mount_x
        left = -dx * s + dy * c
        up = pts[:, 2] - self.mount_z
        return np.stack([-left, -up, fwd], axis=1)

    def project(self, cam: np.ndarray) -> np.ndarray:
        """(n, 3) camera points with z > 0 -> (n, 2) pixel (u, v)."""
        z = cam[:, 2]
        return np.stack([self.cx + self.f * cam[:, 0] / z, self.cy + self.f * cam[:, 1] / z],
                        axis=1)

    def clip_near(self, poly: np.ndarray) -> np.ndarray:
        """Sutherland-Hodgman against z = near: (n, 3) polygon -> (m, 3), m may be 0."""
        out: list[np.ndarray] = []
        n = len(poly)
        for i in range(n):
            a, b = poly[i], poly[(i + 1) % n]
            a_in, b_in = a[2] >= self.near, b[2] >= self.near
            if a_in:
                out.append(a)
            if a_in != b_in:
                t = (self.near - a[2]) / (b[2] - a[2])
                out.append(a + t * (b - a))
        return np.array(out) if out else np.zeros((0, 3))

    def ground_row(self, distance: float) -> float:
        """[px] row of a ground point `distance` metres ahead of the lens."""
        return self.cy + self.f * self.mount_z / distance
