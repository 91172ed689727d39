"""The rule service's app in process: its fast path and its FastAPI route agree."""

from __future__ import annotations

import asyncio
import json

import httpx
from rule_scenes import CONTRACT_EXAMPLE


def test_the_rule_fast_path_answers_as_the_route_does_and_counts_it() -> None:
    """The same decision through the fast path and through FastAPI's route; both counted;
    a bad body gets the route's 422 naming the field, from the fast path (not parsed twice)."""
    from services.rule_aeb.app import create_app

    app = create_app()
    assert app.fast_path is not None
    to_fastapi: list[str] = []
    behind = app.fast_path.app

    async def recorded(scope, receive, send) -> None:  # type: ignore[no-untyped-def]
        to_fastapi.append(scope["path"])
        await behind(scope, receive, send)

    app.fast_path.app = recorded

    async def run() -> list[httpx.Response]:
        out = []
        for target in (app, app.call_fastapi):
            transport = httpx.ASGITransport(app=target)
            async with httpx.AsyncClient(transport=transport, base_url="http://rule") as c:
                out.append(await c.post("/v1/assess", json=CONTRACT_EXAMPLE))
        bad = {**CONTRACT_EXAMPLE, "ego": {"speed": "fast"}}
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://rule") as c:
            out.append(await c.post("/v1/assess", json=bad))
            out.append(await c.get("/metrics"))
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app.call_fastapi),
                                     base_url="http://rule") as c:
            out.append(await c.post("/v1/assess", json=bad))
        return out

    fast, route, bad, metrics, bad_route = asyncio.run(run())
    assert fast.status_code == route.status_code == 200
    assert fast.headers["content-type"] == "application/json"
    strip = [{k: v for k, v in json.loads(r.content).items() if k != "compute_ms"}
             for r in (fast, route)]
    assert strip[0] == strip[1]
    assert to_fastapi == ["/metrics"]  # neither body: the bad one is answered in front
    assert bad.status_code == bad_route.status_code == 422
    assert bad.json()["detail"][0]["loc"] == ["body", "ego", "speed"]
    assert bad.json() == bad_route.json()
    action = strip[0]["action"]
    assert f'dual_aeb_rule_decisions_total{{action="{action}"}} 2.0' in metrics.text
    assert "dual_aeb_rule_request_seconds_count 2.0" in metrics.text


def test_a_422_names_the_first_errors_and_counts_the_rest() -> None:
    """A body of a thousand unknown keys has as many errors: the answer names the first
    `MAX_LISTED_ERRORS`, each with its field, and one entry counts the others."""
    from services.common.http import MAX_LISTED_ERRORS
    from services.rule_aeb.app import create_app

    extra = 1000
    bad = {**CONTRACT_EXAMPLE, "ego": {**CONTRACT_EXAMPLE["ego"],
                                       **{f"k{i}": 0 for i in range(extra)}}}

    async def run() -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=create_app()),
                                     base_url="http://rule") as c:
            return await c.post("/v1/assess", json=bad)

    answer = asyncio.run(run())
    assert answer.status_code == 422
    detail = answer.json()["detail"]
    assert len(detail) == MAX_LISTED_ERRORS + 1
    assert [e["loc"] for e in detail[:3]] == [["body", "ego", f"k{i}"] for i in range(3)]
    assert all(e["type"] == "extra_forbidden" for e in detail[:-1])
    assert detail[-1] == {"loc": ["body"], "type": "errors_truncated",
                          "msg": f"{extra - MAX_LISTED_ERRORS} more errors not listed"}
