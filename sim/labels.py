"""Ground-truth labels, computed from the world alone (never from perception).

`ground_truth_ttc` is the hazard label the metrics use for needless braking, and the one a
training-data exporter can reuse: the first contact within the horizon if the ego held its
speed, or followed its plan, while every actor kept its velocity.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from sim.world import Snapshot

__all__ = ["ground_truth_ttc"]


def _boxes(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray,
           width: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners of oriented boxes (batched `box_corners`)."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    lx = np.array([-0.5, 0.5, 0.5, -0.5]) * length[..., None]  # (..., 4)
    ly = np.array([-0.5, -0.5, 0.5, 0.5]) * width[..., None]
    return np.stack([x[..., None] + lx * c - ly * s, y[..., None] + lx * s + ly * c], axis=-1)


def ground_truth_ttc(snap: Snapshot, horizon: float = 3.0, dt: float = 0.1,
                     plan: tuple[tuple[float, float, float, float], ...] = ()) -> float | None:
    """[s] first ground-truth contact within `horizon`, None if none: the ego holding its
    speed, or (when given) following its plan, against every actor keeping its velocity."""
    ego = snap.ego
    if not snap.actors:
        return None
    times = np.arange(0.0, horizon + 1e-9, dt)  # (n_t,)
    reach = max(ego.speed, 15.0) * horizon + 10.0
    near = [a for a in snap.actors
            if math.hypot(a.x - ego.x, a.y - ego.y) < reach + a.speed * horizon]
    if not near:
        return None
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    paths = [np.column_stack([ego.x + ego.speed * times * c, ego.y + ego.speed * times * s])]
    if plan:
        pt = np.array([0.0] + [p[0] for p in plan])
        paths.append(np.column_stack([np.interp(times, pt, [ego.x] + [p[1] for p in plan]),
                                      np.interp(times, pt, [ego.y] + [p[2] for p in plan])]))
    st = np.array([[a.x, a.y, *a.velocity, a.heading, a.length, a.width] for a in near])
    ax = st[:, None, 0] + st[:, None, 2] * times[None, :]  # (n_near, n_t)
    ay = st[:, None, 1] + st[:, None, 3] * times[None, :]
    full = np.ones_like(ax)
    actor_polys = shapely.polygons(_boxes(ax, ay, st[:, None, 4] * full, st[:, None, 5] * full,
                                          st[:, None, 6] * full))  # (n_near, n_t)
    first = None
    for xy in paths:  # (n_t, 2)
        one = np.ones(len(times))
        ego_polys = shapely.polygons(_boxes(xy[:, 0], xy[:, 1], ego.heading * one,
                                            ego.length * one, ego.width * one))  # (n_t,)
        cols = np.flatnonzero(shapely.intersects(ego_polys[None, :], actor_polys).any(axis=0))
        if len(cols) and (first is None or times[cols[0]] < first):
            first = float(times[cols[0]])
    return first
