"""Oriented boxes as batched arrays, and their exact overlap test.

Poses are arrays whose last axis is indexed by `PoseIdx` (x, y, heading); a box adds a
length and a width. Two boxes overlap (touching counts) exactly when no separating axis
exists among their four edge normals (the separating axis theorem), tested in the frame of
the first box (`overlap_in_frame`). The test runs in numpy on poses directly: measured on
the reference machine, shapely needs 1.6 us to build a box polygon and 3.6 us per
`intersects`, so the 113 candidate pairs of a 100-agent scene alone took 0.76 ms, beyond
the whole 0.3 ms budget. Shapely does the arbitrary polygons (the
drivable area), and the tests check this function against `shapely.intersects`.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

__all__ = ["PoseIdx", "box_corners", "boxes_overlap", "overlap_in_frame"]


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


def overlap_in_frame(rel: np.ndarray, cos_ab: np.ndarray, sin_ab: np.ndarray,
                     half_la: float | np.ndarray, half_wa: float | np.ndarray,
                     half_lb: float | np.ndarray, half_wb: float | np.ndarray) -> np.ndarray:
    """The separating-axis test in the frame of box A (centred at 0, heading 0): box B's
    centre at `rel` (complex x + iy), its heading's cos and sin in that frame -> bool.

    Touching counts (a 1e-9 m tolerance). Callers that already hold positions in A's
    frame (the rule's narrow phase) call this directly; `boxes_overlap` gets there first.
    """
    px, py = rel.real, rel.imag
    ac, as_ = np.abs(cos_ab), np.abs(sin_ab)
    eps = 1e-9
    sep = np.abs(px) > half_lb * ac + half_wb * as_ + (half_la + eps)  # A's axes
    sep |= np.abs(py) > half_lb * as_ + half_wb * ac + (half_wa + eps)
    sep |= np.abs(px * cos_ab + py * sin_ab) > half_la * ac + half_wa * as_ + (half_lb + eps)
    sep |= np.abs(py * cos_ab - px * sin_ab) > half_la * as_ + half_wa * ac + (half_wb + eps)
    return ~sep  # B's axes: the last two


def boxes_overlap(poses_a: np.ndarray, length_a: np.ndarray | float, width_a: np.ndarray | float,
                  poses_b: np.ndarray, length_b: np.ndarray | float, width_b: np.ndarray | float
                  ) -> np.ndarray:
    """Exact overlap of box pairs (broadcast over leading axes; touching counts) -> bool."""
    ha, hb = poses_a[..., PoseIdx.HEADING], poses_b[..., PoseIdx.HEADING]
    gap = (poses_b[..., PoseIdx.X] - poses_a[..., PoseIdx.X]) \
        + 1j * (poses_b[..., PoseIdx.Y] - poses_a[..., PoseIdx.Y])
    turn = hb - ha
    return overlap_in_frame(gap * np.exp(-1j * ha), np.cos(turn), np.sin(turn),
                            0.5 * np.asarray(length_a), 0.5 * np.asarray(width_a),
                            0.5 * np.asarray(length_b), 0.5 * np.asarray(width_b))
