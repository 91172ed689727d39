"""Oriented boxes as batched arrays, and their exact overlap test.

Poses are arrays whose last axis is indexed by `PoseIdx` (x, y, heading); a box adds a
length and a width. Two boxes overlap (touching counts) exactly when no separating axis
exists among their four edge normals (the separating axis theorem), tested in the frame of
the first box (`overlap_in_frame`, on positions as complex numbers x + iy). It runs in
numpy on whole batches of pairs: shapely would build a polygon per box and test one pair
per call, and a crowded scene has a hundred candidate pairs per assessment. Shapely does
the arbitrary polygons (the drivable area), and the tests check this function against
`shapely.intersects`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence

import numpy as np

from .arrays import as_complex, as_pairs

__all__ = ["ConvexEdges", "PoseIdx", "bounds", "box_corners", "boxes_overlap", "convex_edges",
           "inside_convex", "overlap_in_frame"]


class PoseIdx:
    """Columns of a pose (plain ints and a slice, as `agents.StateIdx`)."""

    X = 0  # [m]
    Y = 1  # [m]
    HEADING = 2  # [rad]
    POSITION = slice(X, Y + 1)


def bounds(points: Iterable[Sequence[float]], box: tuple[float, float, float, float]
           ) -> tuple[float, float, float, float]:
    """`box` (x_min, y_min, x_max, y_max) grown to hold the points (x, y first, by PoseIdx).
    Python floats: the ego's few points, where numpy's per-call cost would dominate."""
    x_min, y_min, x_max, y_max = box
    ix, iy = PoseIdx.X, PoseIdx.Y
    for point in points:
        x, y = point[ix], point[iy]
        if x < x_min:
            x_min = x
        elif x > x_max:
            x_max = x
        if y < y_min:
            y_min = y
        elif y > y_max:
            y_max = y
    return x_min, y_min, x_max, y_max


_UNIT_CORNERS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # (4, 2)


def box_corners(poses: np.ndarray, length: np.ndarray | float,
                width: np.ndarray | float) -> np.ndarray:
    """Corners of boxes centred on `poses` (..., 3) -> (..., 4, 2), counter-clockwise."""
    length = np.asarray(length, dtype=float)[..., None]
    width = np.asarray(width, dtype=float)[..., None]
    local_x = _UNIT_CORNERS[:, PoseIdx.X] * length  # (..., 4)
    local_y = _UNIT_CORNERS[:, PoseIdx.Y] * width
    cos = np.cos(poses[..., PoseIdx.HEADING])[..., None]
    sin = np.sin(poses[..., PoseIdx.HEADING])[..., None]
    world_x = poses[..., PoseIdx.X, None] + cos * local_x - sin * local_y
    world_y = poses[..., PoseIdx.Y, None] + sin * local_x + cos * local_y
    return np.stack([world_x, world_y], axis=-1)


def overlap_in_frame(rel: np.ndarray, turn: np.ndarray, half_a: complex | np.ndarray,
                     half_b: np.ndarray) -> np.ndarray:
    """The separating-axis test in the frame of box A (centred at 0, heading 0) -> bool (p,).

    rel: B's centre in that frame, complex x + iy; turn: B's heading in that frame as the
    unit complex cos + i sin; half_b: B's half length + i half width; all one-dimensional
    and contiguous (p,); half_a: A's, a complex number or (p,). Each box's two axes are
    tested together, as the real and imaginary parts of one complex number: a box's extents
    along the other's axes are |cos| times its half sizes plus |sin| times them swapped
    (i conj), and the centre's coordinates along both axes are compared with them at once.
    Touching counts (a 1e-9 m tolerance). The rule's narrow phase holds positions in A's
    frame already and calls this directly; `boxes_overlap` gets there from world poses.
    """
    eps = 1e-9 + 1e-9j
    cos, sin = np.abs(turn.real), np.abs(turn.imag)
    reach_b = cos * half_b + sin * (1j * np.conj(half_b))  # B along A's axes
    reach_a = cos * half_a + sin * (1j * np.conj(half_a))  # A along B's axes
    # (p, 2) by PoseIdx.X, PoseIdx.Y: does A's x / y axis separate the pair, or B's x / y axis
    separated_mask = np.abs(as_pairs(rel)) > as_pairs(reach_b + (half_a + eps))
    separated_mask |= np.abs(as_pairs(rel * turn.conj())) > as_pairs(reach_a + (half_b + eps))
    return ~(separated_mask[:, PoseIdx.X] | separated_mask[:, PoseIdx.Y])


def boxes_overlap(poses_a: np.ndarray, length_a: np.ndarray | float, width_a: np.ndarray | float,
                  poses_b: np.ndarray, length_b: np.ndarray | float, width_b: np.ndarray | float
                  ) -> np.ndarray:
    """Exact overlap of box pairs (broadcast over leading axes; touching counts) -> bool."""
    heading_a, heading_b = poses_a[..., PoseIdx.HEADING], poses_b[..., PoseIdx.HEADING]
    gap = as_complex(poses_b[..., PoseIdx.POSITION] - poses_a[..., PoseIdx.POSITION])
    half_a = 0.5 * np.asarray(length_a, dtype=float) + 0.5j * np.asarray(width_a, dtype=float)
    half_b = 0.5 * np.asarray(length_b, dtype=float) + 0.5j * np.asarray(width_b, dtype=float)
    parts = np.broadcast_arrays(gap * np.exp(-1j * heading_a), np.exp(1j * (heading_b - heading_a)),
                                half_a, half_b)
    rel, turn, half_a, half_b = (np.ascontiguousarray(part).ravel() for part in parts)
    return overlap_in_frame(rel, turn, half_a, half_b).reshape(parts[0].shape)


ConvexEdges = tuple[tuple[float, float, float, float], ...]  # (x0, y0, dx, dy) per edge


def convex_edges(ring: Sequence[Sequence[float]]) -> ConvexEdges | None:
    """A ring's edges as (start x, start y, unit direction x, y), counter-clockwise, when the
    ring is convex; None when it is not. Cached by its vertices: a map's drivable area recurs
    request after request."""
    return _convex_edges(tuple(map(tuple, ring)))


@functools.lru_cache(maxsize=256)
def _convex_edges(vertices: tuple[tuple[float, ...], ...]) -> ConvexEdges | None:
    points = list(vertices[:-1] if vertices[0] == vertices[-1] else vertices)
    if sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1)
           in zip(points, points[1:] + points[:1], strict=True)) < 0:
        points.reverse()  # counter-clockwise: the inside lies to the left of every edge
    edges = []
    for (x0, y0), (x1, y1) in zip(points, points[1:] + points[:1], strict=True):
        length = math.hypot(x1 - x0, y1 - y0)
        if length > 0.0:
            edges.append((x0, y0, (x1 - x0) / length, (y1 - y0) / length))
    for (_, _, ax, ay), (_, _, bx, by) in zip(edges, edges[1:] + edges[:1], strict=True):
        if ax * by - ay * bx < 0.0:  # a right turn: not convex
            return None
    return tuple(edges)


def inside_convex(edges: ConvexEdges, points: Iterable[tuple[float, float]],
                  margin: float) -> bool:
    """True when every point lies at least `margin` [m] inside the convex ring of `edges`.
    Plain Python on a few points: a quick test that, with a margin well above rounding,
    never says inside where shapely would not. (Safe even for a ring misjudged convex: the
    points left of every edge of a simple ring, its kernel, all lie inside it.)"""
    for x, y in points:
        for x0, y0, dx, dy in edges:
            if dx * (y - y0) - dy * (x - x0) < margin:
                return False
    return True
