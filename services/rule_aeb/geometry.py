"""Oriented boxes as batched arrays, and their exact overlap test.

Poses are arrays whose last axis is indexed by `PoseIdx` (x, y, heading); a box adds a
length and a width. Two boxes overlap (touching counts) exactly when no separating axis
exists among their four edge normals (the separating axis theorem). The test runs in numpy
on poses directly: measured on the reference machine, shapely needs 1.6 us to build a box
polygon and 3.6 us per `intersects`, so the 113 candidate pairs of a 100-agent scene alone
took 0.76 ms, beyond the whole 0.3 ms budget. Shapely does the arbitrary polygons (the
drivable area), and the tests check this function against `shapely.intersects`.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

__all__ = ["PoseIdx", "box_corners", "boxes_overlap", "circles_may_touch"]


class PoseIdx(IntEnum):
    X = 0
    Y = 1
    HEADING = 2


_UNIT_CORNERS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # (4, 2)


def box_corners(poses: np.ndarray, length: np.ndarray | float,
                width: np.ndarray | float) -> np.ndarray:
    """Corners of boxes centred on `poses` (..., 3) -> (..., 4, 2), counter-clockwise."""
    length = np.asarray(length, dtype=float)[..., None]
    width = np.asarray(width, dtype=float)[..., None]
    local_x = _UNIT_CORNERS[:, 0] * length  # (..., 4)
    local_y = _UNIT_CORNERS[:, 1] * width
    cos = np.cos(poses[..., PoseIdx.HEADING])[..., None]
    sin = np.sin(poses[..., PoseIdx.HEADING])[..., None]
    world_x = poses[..., PoseIdx.X, None] + cos * local_x - sin * local_y
    world_y = poses[..., PoseIdx.Y, None] + sin * local_x + cos * local_y
    return np.stack([world_x, world_y], axis=-1)


def circles_may_touch(centres_a: np.ndarray, radius_a: np.ndarray | float,
                      centres_b: np.ndarray, radius_b: np.ndarray | float) -> np.ndarray:
    """Cheap pre-filter: True where the bounding circles of two boxes intersect (broadcast)."""
    gap = centres_a - centres_b
    reach = np.asarray(radius_a) + np.asarray(radius_b)
    return gap[..., 0] ** 2 + gap[..., 1] ** 2 <= reach**2


def boxes_overlap(poses_a: np.ndarray, length_a: np.ndarray | float, width_a: np.ndarray | float,
                  poses_b: np.ndarray, length_b: np.ndarray | float, width_b: np.ndarray | float
                  ) -> np.ndarray:
    """Exact overlap of box pairs (broadcast over leading axes; touching counts) -> bool."""
    ca, sa = np.cos(poses_a[..., PoseIdx.HEADING]), np.sin(poses_a[..., PoseIdx.HEADING])
    cb, sb = np.cos(poses_b[..., PoseIdx.HEADING]), np.sin(poses_b[..., PoseIdx.HEADING])
    dx = poses_b[..., PoseIdx.X] - poses_a[..., PoseIdx.X]
    dy = poses_b[..., PoseIdx.Y] - poses_a[..., PoseIdx.Y]
    hla, hwa = 0.5 * np.asarray(length_a), 0.5 * np.asarray(width_a)
    hlb, hwb = 0.5 * np.asarray(length_b), 0.5 * np.asarray(width_b)
    cos_ab = np.abs(ca * cb + sa * sb)  # |cos| of the heading difference
    sin_ab = np.abs(sa * cb - ca * sb)
    eps = 1e-9
    # axes of A (its heading and its normal), then of B; project the centre gap and radii
    sep = np.abs(dx * ca + dy * sa) > hla + hlb * cos_ab + hwb * sin_ab + eps
    sep |= np.abs(-dx * sa + dy * ca) > hwa + hlb * sin_ab + hwb * cos_ab + eps
    sep |= np.abs(dx * cb + dy * sb) > hlb + hla * cos_ab + hwa * sin_ab + eps
    sep |= np.abs(-dx * sb + dy * cb) > hwb + hla * sin_ab + hwa * cos_ab + eps
    return ~sep
