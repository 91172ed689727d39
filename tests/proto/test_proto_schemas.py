"""The committed JSON Schemas match the models, and the models validate as the contract says."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from proto import Agent, DecideRequest, InferRequest, Limits, Scene
from proto.export import MESSAGES, SCHEMA_DIR, render
from proto.limits import AGENTS_CEILING, POINTS_CEILING, POLYGONS_CEILING, VERTICES_CEILING


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_committed_schema_matches_the_model(name: str) -> None:
    path = SCHEMA_DIR / f"{name}.json"
    assert path.exists(), f"missing {path}; run `python -m proto.export`"
    assert path.read_text() == render(MESSAGES[name]), (
        f"{path.name} drifted from its model; run `python -m proto.export`")


def test_schema_check_fails_on_drift(tmp_path, monkeypatch) -> None:
    import proto.export as export

    for name in MESSAGES:
        (tmp_path / f"{name}.json").write_text(render(MESSAGES[name]))
    monkeypatch.setattr(export, "SCHEMA_DIR", tmp_path)
    assert export.main(["--check"]) == 0
    (tmp_path / "scene.json").write_text("{}\n")
    assert export.main(["--check"]) == 1


BASE = {"ego": {"speed": 5.0}, "plan": [{"t": 0.5, "x": 2.5, "y": 0.0}]}


def _errors(body: dict, **context: object) -> list[tuple]:
    with pytest.raises(ValidationError) as info:
        Scene.model_validate_json(json.dumps(body), context=context or None)
    return [e["loc"] for e in info.value.errors()]


def test_caps_come_from_the_validation_context() -> None:
    agent = {"id": "a", "category": "static", "x": 1, "y": 1, "heading": 0, "length": 1,
             "width": 1}
    body = dict(BASE, agents=[dict(agent, id=f"a{i}") for i in range(3)])
    Scene.model_validate_json(json.dumps(body))  # default caps allow it
    assert ("agents",) in _errors(body, limits=Limits(max_agents=2))
    body = dict(BASE, plan=[{"t": 0.1 * (i + 1), "x": i, "y": 0} for i in range(5)])
    assert ("plan",) in _errors(body, limits=Limits(max_plan_points=4))
    body = dict(BASE, drivable_area=[[[0, 0], [1, 0], [1, 1], [0, 1]]])
    assert ("drivable_area",) in _errors(body, limits=Limits(max_polygon_vertices=3))


@pytest.mark.parametrize(("field", "ceiling"), [
    ("agents", AGENTS_CEILING), ("plan", POINTS_CEILING), ("drivable_area", POLYGONS_CEILING),
    ("prediction", POINTS_CEILING), ("vertices", VERTICES_CEILING)])
def test_a_list_past_its_ceiling_is_one_error_whatever_its_items(field: str,
                                                                 ceiling: int) -> None:
    """A list past the ceiling above its cap, of items that are each invalid, is refused at
    its first bad item (or as too long): its errors (and the work) do not grow with it."""
    many = [{}] * (ceiling + 1)
    agent = {"id": "a", "category": "vehicle", "x": 1, "y": 1, "heading": 0, "length": 4,
             "width": 2}
    body = {"agents": dict(BASE, agents=many), "plan": dict(BASE, plan=many),
            "drivable_area": dict(BASE, drivable_area=many),
            "prediction": dict(BASE, agents=[dict(agent, prediction=many)]),
            "vertices": dict(BASE, drivable_area=[many])}[field]
    with pytest.raises(ValidationError) as info:
        Scene.model_validate_json(json.dumps(body))
    assert info.value.error_count() <= 8  # one item's missing fields at most


@pytest.mark.parametrize(("field", "ceiling"), [
    ("agents", AGENTS_CEILING), ("plan", POINTS_CEILING), ("drivable_area", POLYGONS_CEILING),
    ("prediction", POINTS_CEILING), ("vertices", VERTICES_CEILING)])
def test_a_list_of_valid_items_past_its_ceiling_is_too_long(field: str, ceiling: int) -> None:
    """The ceiling is the list's own bound, checked before the configured cap: one
    `too_long`, not the cap's error after every item was validated."""
    n = ceiling + 1
    agent = {"id": "a", "category": "vehicle", "x": 1, "y": 1, "heading": 0, "length": 4,
             "width": 2}
    poses = [{"t": 0.01 * (k + 1), "x": 0, "y": 0, "heading": 0} for k in range(n)]
    ring = [[0, 0], [1, 0], [1, 1]]
    body = {"agents": dict(BASE, agents=[dict(agent, id=f"a{k}") for k in range(n)]),
            "plan": dict(BASE, plan=[{"t": 0.01 * (k + 1), "x": k, "y": 0} for k in range(n)]),
            "drivable_area": dict(BASE, drivable_area=[ring] * n),
            "prediction": dict(BASE, agents=[dict(agent, prediction=poses)]),
            "vertices": dict(BASE, drivable_area=[[[k, k % 2] for k in range(n)]])}[field]
    with pytest.raises(ValidationError) as info:
        Scene.model_validate_json(json.dumps(body))
    assert [e["type"] for e in info.value.errors()] == ["too_long"]


@pytest.mark.parametrize("field", ["agents", "plan", "prediction", "vertices"])
def test_a_list_under_its_ceiling_stops_at_its_first_bad_item(field: str) -> None:
    """Lists within their ceilings, nested (a thousand agents, each with a thousand empty
    poses), name one bad item each, not a million."""
    agent = {"id": "a", "category": "vehicle", "x": 1, "y": 1, "heading": 0, "length": 4,
             "width": 2}
    body = {"agents": dict(BASE, agents=[dict(agent, prediction=[{}] * 1000)] * 1000),
            "plan": dict(BASE, plan=[{}] * 1000),
            "prediction": dict(BASE, agents=[dict(agent, prediction=[{}] * 1000)]),
            "vertices": dict(BASE, drivable_area=[[[0, 0]] + [[]] * 1000])}[field]
    with pytest.raises(ValidationError) as info:
        Scene.model_validate_json(json.dumps(body))
    assert info.value.error_count() <= 8


def test_a_cap_may_not_exceed_its_ceiling() -> None:
    with pytest.raises(ValidationError, match="max_agents"):
        Limits(max_agents=AGENTS_CEILING + 1)


def test_plan_and_prediction_times_strictly_increase() -> None:
    assert ("plan",) in _errors(dict(BASE, plan=[{"t": 1, "x": 0, "y": 0},
                                                {"t": 1, "x": 1, "y": 0}]))
    agent = {"id": "a", "category": "vehicle", "x": 1, "y": 1, "heading": 0, "length": 4,
             "width": 2, "prediction": [{"t": 1, "x": 0, "y": 0, "heading": 0},
                                        {"t": 0.5, "x": 0, "y": 0, "heading": 0}]}
    assert ("agents", 0, "prediction") in _errors(dict(BASE, agents=[agent]))


def test_wheelbase_must_fit_the_car_and_json_nan_is_refused() -> None:
    assert ("ego",) in _errors({"ego": {"speed": 1, "length": 3, "wheelbase": 3.5},
                                "plan": BASE["plan"]})
    with pytest.raises(ValidationError):
        Scene.model_validate_json('{"ego": {"speed": NaN}, "plan": [{"t": 1, "x": 0, "y": 0}]}')


def _png() -> str:
    import base64
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (4, 4)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def test_mllm_and_gateway_requests_cap_frames() -> None:
    frames = [_png()] * 3
    InferRequest(stream_id="s", frames=frames)
    with pytest.raises(ValidationError):
        InferRequest.model_validate({"stream_id": "s", "frames": frames},
                                    context={"limits": Limits(max_frames=2)})
    with pytest.raises(ValidationError):
        InferRequest.model_validate({"stream_id": "s", "frames": frames, "mode": "fast"})
    with pytest.raises(ValidationError):
        DecideRequest.model_validate({"stream_id": "s", "timestamp": 1.0, "scene": BASE,
                                      "frame": "x" * 20},
                                     context={"limits": Limits(max_frame_bytes=10)})


def test_gateway_frames_must_be_whole_base64_pngs_or_jpegs() -> None:
    import base64

    DecideRequest.model_validate({"stream_id": "s", "timestamp": 0.0, "scene": BASE,
                                  "frame": _png()})
    signature_only = base64.b64encode(b"\x89PNG\r\n\x1a\n" + b"\0" * 8).decode()
    for frame in ("not-base64!!", base64.b64encode(b"GIF89a....").decode(), signature_only):
        with pytest.raises(ValidationError) as info:
            DecideRequest.model_validate({"stream_id": "s", "timestamp": 0.0, "scene": BASE,
                                          "frame": frame})
        assert info.value.errors()[0]["loc"] == ("frame",)


def test_a_validated_scene_is_plain_models() -> None:
    """The contract holds the request's data and nothing derived from it: a scene's agents
    are a plain list of `Agent` models (the rule core reads its numbers from them itself)."""
    raw = {"id": "a", "category": "vehicle", "x": 1.0, "y": 2.0, "heading": 0.5, "speed": 3.0,
           "length": 4.0, "width": 2.0,
           "prediction": [{"t": 1.0, "x": 4.0, "y": 2.0, "heading": 0.5}]}
    scene = Scene.model_validate({"ego": {"speed": 1.0}, "plan": [{"t": 1.0, "x": 1.0, "y": 0.0}],
                                  "agents": [raw]})
    assert type(scene.agents) is list and isinstance(scene.agents[0], Agent)
    assert scene.__pydantic_private__ is None
    assert Scene.model_validate_json(scene.model_dump_json()) == scene


def test_drivable_area_rings_are_simple_with_an_area_each_time_they_come() -> None:
    bowtie = [[0, 0], [1, 1], [1, 0], [0, 1]]
    flat = [[0, 0], [1, 0], [2, 0]]
    square = [[0, 0], [1, 0], [1, 1], [0, 1]]
    for _ in range(2):  # the second time from the ring cache: the same verdicts
        for bad in (bowtie, flat):
            with pytest.raises(ValidationError) as info:
                Scene.model_validate_json(json.dumps(dict(BASE, drivable_area=[square, bad])))
            (error,) = info.value.errors()
            assert error["loc"] == ("drivable_area",)
            assert "polygon 1 is not a simple ring with an area" in error["msg"]
        Scene.model_validate_json(json.dumps(dict(BASE, drivable_area=[square])))

