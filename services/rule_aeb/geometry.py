"""Oriented boxes as batched arrays, and their exact overlap test.

Poses are arrays whose last axis is indexed by `PoseIdx` (x, y, heading); a box adds a
length and a width. Two boxes overlap (touching counts) exactly when no separating axis
exists among their four edge normals (the separating axis theorem), tested in the frame of
the first box (`overlap_in_frame`, on positions as complex numbers x + iy). It runs in
numpy on whole batches: measured on the reference machine, shapely needs 1.6 us to build a
box polygon and 3.6 us per `intersects`, so the 113 candidate pairs of a 100-agent scene
alone took 0.76 ms, beyond the whole 0.3 ms budget. Shapely does the arbitrary polygons
(the drivable area), and the tests check this function against `shapely.intersects`.
"""

from __future__ import annotations

import numpy as np

from .arrays import as_complex, as_pairs

__all__ = ["PoseIdx", "box_corners", "boxes_overlap", "overlap_in_frame"]


class PoseIdx:
    """Columns of a pose (plain ints, as `agents.StateIdx`)."""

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


def overlap_in_frame(rel: np.ndarray, turn: np.ndarray, half_a: np.ndarray,
                     half_b: np.ndarray) -> np.ndarray:
    """The separating-axis test in the frame of box A (centred at 0, heading 0) -> bool (...).

    rel: B's centre in that frame, complex x + iy (...); turn: B's heading in that frame as
    the unit complex cos + i sin (...); half_a, half_b: half length and half width, (..., 2)
    or (2,). Each box's axes are tested as one pair: the centre's coordinates along them
    against the two boxes' extents, |c| and |s| weighting the other box's half sizes.
    Touching counts (a 1e-9 m tolerance). The rule's narrow phase holds positions in A's
    frame already and calls this directly; `boxes_overlap` gets there from world poses.
    """
    eps = 1e-9
    weights = np.abs(as_pairs(turn))  # |cos|, |sin|
    swapped = weights[..., ::-1]
    reach_b = weights * half_b[..., :1] + swapped * half_b[..., 1:]  # B along A's axes
    reach_a = weights * half_a[..., :1] + swapped * half_a[..., 1:]  # A along B's axes
    sep = np.abs(as_pairs(rel)) > reach_b + (half_a + eps)
    sep |= np.abs(as_pairs(rel * turn.conj())) > reach_a + (half_b + eps)
    return ~(sep[..., 0] | sep[..., 1])


def boxes_overlap(poses_a: np.ndarray, length_a: np.ndarray | float, width_a: np.ndarray | float,
                  poses_b: np.ndarray, length_b: np.ndarray | float, width_b: np.ndarray | float
                  ) -> np.ndarray:
    """Exact overlap of box pairs (broadcast over leading axes; touching counts) -> bool."""
    ha, hb = poses_a[..., PoseIdx.HEADING], poses_b[..., PoseIdx.HEADING]
    gap = as_complex(poses_b[..., :PoseIdx.HEADING] - poses_a[..., :PoseIdx.HEADING])
    half_a = 0.5 * np.stack(np.broadcast_arrays(length_a, width_a), axis=-1)
    half_b = 0.5 * np.stack(np.broadcast_arrays(length_b, width_b), axis=-1)
    return overlap_in_frame(gap * np.exp(-1j * ha), np.exp(1j * (hb - ha)), half_a, half_b)
