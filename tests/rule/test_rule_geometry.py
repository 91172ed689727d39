"""The separating-axis box test against shapely, the reference for polygon overlap; the
drivable area as the scene's validation built it, and the quick convex-area test against
shapely."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import rule_scenes
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from test_rule_properties import scenes

from proto import Scene
from proto.scene import ring_polygon
from services.rule_aeb import RuleConfig, assess
from services.rule_aeb import decide as decide_module
from services.rule_aeb.decide import drivable_area
from services.rule_aeb.ego import rollout_ego
from services.rule_aeb.geometry import box_corners, boxes_overlap, convex_edges, inside_convex
from services.rule_aeb.triggers import _off_area

coord = st.floats(-6, 6, allow_nan=False)
angle = st.floats(-4, 4, allow_nan=False)
size = st.floats(0.2, 6, allow_nan=False)


def _shapely(a: tuple, b: tuple) -> bool:
    pa = shapely.polygons(box_corners(np.array(a[:3]), a[3], a[4]))
    pb = shapely.polygons(box_corners(np.array(b[:3]), b[3], b[4]))
    return bool(shapely.intersects(pa, pb))


def _sat(a: tuple, b: tuple) -> bool:
    return bool(boxes_overlap(np.array(a[:3]), a[3], a[4], np.array(b[:3]), b[3], b[4]))


@settings(max_examples=400, deadline=None)
@given(st.tuples(coord, coord, angle, size, size), st.tuples(coord, coord, angle, size, size))
def test_sat_agrees_with_shapely(a: tuple, b: tuple) -> None:
    pa = shapely.polygons(box_corners(np.array(a[:3]), a[3], a[4]))
    pb = shapely.polygons(box_corners(np.array(b[:3]), b[3], b[4]))
    if shapely.distance(pa, pb) < 1e-6 and not shapely.intersects(pa, pb):
        return  # a hair's breadth apart: either answer is within float noise
    if shapely.intersects(pa, pb) and shapely.area(shapely.intersection(pa, pb)) < 1e-9 and \
            shapely.distance(pa, pb) == 0 and not _sat(a, b):
        return  # touching at one point, within float noise
    assert _sat(a, b) == _shapely(a, b)


def test_rotated_boxes_cases_worked_by_hand() -> None:
    unit = (0.0, 0.0, 0.0, 2.0, 2.0)  # square [-1, 1]^2
    # a square turned 45 deg reaches sqrt(2) along x: overlaps at 2.4, misses at 2.5
    assert _sat(unit, (2.4, 0.0, math.pi / 4, 2.0, 2.0))
    assert not _sat(unit, (2.5, 0.0, math.pi / 4, 2.0, 2.0))
    # a long thin box crossing diagonally overlaps although its centre is outside
    assert _sat(unit, (2.0, 2.0, math.pi / 4, 6.0, 0.2))
    # the same box parallel to the diagonal but shifted off it does not
    assert not _sat(unit, (2.0, -2.0 + 3.0, math.pi / 4, 1.0, 0.2))
    # touching edges count as contact
    assert _sat(unit, (2.0, 0.0, 0.0, 2.0, 2.0))
    # heading pi is the same box
    assert _sat(unit, (1.5, 0.0, math.pi, 1.2, 0.4)) == _sat(unit, (1.5, 0.0, 0.0, 1.2, 0.4))


def test_broadcasting_over_leading_axes() -> None:
    ego = np.array([0.0, 0.0, 0.0])
    others = np.array([[[x, 0.0, 0.0] for x in (1.0, 2.4, 5.0)]] * 2)  # (2, 3, 3)
    hit = boxes_overlap(ego, 4.0, 2.0, others, 1.0, 1.0)
    assert hit.shape == (2, 3)
    assert hit.tolist() == [[True, True, False]] * 2


_BASE = {"ego": {"speed": 5.0}, "plan": [{"t": 0.5, "x": 2.5, "y": 0.0}]}


def test_the_rule_core_uses_the_polygon_validation_built() -> None:
    ring = [[-3.0, -2.0], [40.0, -2.0], [40.0, 6.5], [-3.0, 6.5]]
    scene = Scene.model_validate_json(json.dumps(dict(_BASE, drivable_area=[ring])))
    area = drivable_area(scene)
    assert area is ring_polygon(ring)  # one polygon for both, not a second build
    assert shapely.equals(area, shapely.polygons(ring))
    two = Scene.model_validate_json(json.dumps(dict(_BASE, drivable_area=[
        ring, [[40.0, -2.0], [60.0, -2.0], [60.0, 6.5], [40.0, 6.5]]])))
    assert shapely.area(drivable_area(two)) == pytest.approx(43 * 8.5 + 20 * 8.5)


def test_convex_edges_are_the_same_either_way_round_and_none_for_a_concave_ring() -> None:
    square = [[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [0.0, 5.0]]
    edges = convex_edges(square)
    assert edges == ((0.0, 0.0, 1.0, 0.0), (10.0, 0.0, 0.0, 1.0), (10.0, 5.0, -1.0, 0.0),
                     (0.0, 5.0, 0.0, -1.0))
    assert convex_edges(square[::-1]) == edges  # clockwise, turned round
    assert convex_edges([*square, square[0]]) == edges  # closed
    assert convex_edges([[0.0, 0.0], [5.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 5.0],
                         [0.0, 5.0]]) is not None  # a repeated and a collinear vertex
    assert convex_edges([[0.0, 0.0], [10.0, 0.0], [5.0, 2.0], [10.0, 5.0], [0.0, 5.0]]) is None


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500)), min_size=3,
                max_size=12),
       st.lists(st.tuples(st.floats(-600, 600), st.floats(-600, 600)), min_size=1,
                max_size=6))
def test_inside_convex_never_says_inside_where_shapely_does_not(vertices: list, points: list
                                                                ) -> None:
    hull = shapely.convex_hull(shapely.multipoints(vertices))
    if not isinstance(hull, shapely.Polygon) or hull.area < 1.0:
        return
    ring = list(hull.exterior.coords)
    edges = convex_edges(ring)
    assert edges is not None
    margin = 1e-6
    inside = inside_convex(edges, points, margin)
    covered = [bool(shapely.covers(hull, shapely.Point(p))) for p in points]
    depth = [hull.exterior.distance(shapely.Point(p)) for p in points]
    if inside:
        assert all(covered)
    if all(c and d > 1e-3 for c, d in zip(covered, depth, strict=True)):
        assert inside


@settings(max_examples=150, deadline=None)
@given(scenes())
def test_the_convex_area_test_never_changes_a_decision(scene: Scene) -> None:
    quick = assess(scene)
    with pytest.MonkeyPatch.context() as patch:  # shapely alone decides the area
        patch.setattr(decide_module, "convex_edges", lambda ring: None)
        exact = assess(scene)
    keys = {"compute_ms"}
    assert quick.model_dump(exclude=keys) == exact.model_dump(exclude=keys)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 20.0), st.floats(-0.3, 0.3), st.floats(-3.2, 3.2),
       st.floats(-4.0, 4.0), st.floats(0.5, 8.0), st.floats(2.0, 80.0))
def test_the_quick_area_test_gives_the_steps_shapely_gives(
        speed: float, turn: float, angle: float, offset: float, half_width: float,
        length: float) -> None:
    """A road (a rotated rectangle) whose edges lie within metres of the ego's sweep: the
    steps off the area are the same with the area's convex edges as with shapely alone."""
    plan = rule_scenes.straight_plan(speed) if abs(turn) < 0.05 or speed < 0.5 else \
        rule_scenes.arc_plan(speed, speed / turn)
    corners = [(length, offset + half_width), (-5.0, offset + half_width),
               (-5.0, offset - half_width), (length, offset - half_width)]
    ring = [[math.cos(angle) * u - math.sin(angle) * v,
             math.sin(angle) * u + math.cos(angle) * v] for u, v in corners]
    sc = rule_scenes.scene(speed, [], plan, drivable_area=[ring])
    ego = rollout_ego(sc, RuleConfig())
    area = drivable_area(sc)
    quick = _off_area(ego, area, convex_edges(ring))
    assert quick.tolist() == _off_area(ego, area, None).tolist()
