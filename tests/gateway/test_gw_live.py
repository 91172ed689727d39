"""The gateway against live processes: the real rule service, fake MLLMs (healthy, slow,
hung: the faults injected), dead ports, and a kill -9 of the gateway."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from gw_helpers import (
    REPO,
    SLACK_MS,
    STALL_MS,
    Cluster,
    assert_in_budget,
    decide_body,
    fake_mllm_args,
    free_port,
    gateway_args,
    rule_server_args,
    scene,
    wait_ready,
)

from gateway.clients import HttpRuleClient, UpstreamTimeout, UpstreamUnavailable
from gateway.decision_log import read_log
from services.rule_aeb import assess


@pytest.fixture(scope="module")
def urls(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    logs = tmp_path_factory.mktemp("logs")
    cluster = Cluster()
    ports = {name: free_port() for name in ("rule", "healthy", "slow", "hang")}
    # dead ports: bound and never listening, so connections are refused and no other
    # process can take them while the tests run
    dead = [socket.socket() for _ in range(2)]
    for sock in dead:
        sock.bind(("127.0.0.1", 0))
    ports["dead"], dead_rule_port = (sock.getsockname()[1] for sock in dead)
    rule = cluster.start(rule_server_args(ports["rule"]), ports["rule"])
    mllm = {
        "healthy": cluster.start(fake_mllm_args(ports["healthy"], delay_s=0.005,
                                                action="early_warning", p=0.3),
                                 ports["healthy"]),
        "slow": cluster.start(fake_mllm_args(ports["slow"], "slow", delay_s=0.3,
                                             action="early_warning", p=0.35), ports["slow"]),
        "hang": cluster.start(fake_mllm_args(ports["hang"], "hang"), ports["hang"]),
        "dead": f"http://127.0.0.1:{ports['dead']}",  # nothing listens there
    }
    out = {"rule": rule, **{f"mllm_{k}": v for k, v in mllm.items()}}
    for name, rule_url, mllm_url in (("gw_normal", rule, mllm["healthy"]),
                                     ("gw_slow", rule, mllm["slow"]),
                                     ("gw_hang", rule, mllm["hang"]),
                                     ("gw_dead_mllm", rule, mllm["dead"]),
                                     ("gw_dead_rule", f"http://127.0.0.1:{dead_rule_port}",
                                      mllm["healthy"])):
        port = free_port()
        floor = ("--hard-brake-floor-s", "1.0") if name == "gw_normal" else ()
        out[name] = cluster.start(gateway_args(port, rule_url, mllm_url, logs / f"{name}.jsonl",
                                               "--breaker-reset-s", "60", *floor), port)
    try:
        cluster.wait()
        yield out
    finally:
        cluster.stop()
        for sock in dead:
            sock.close()


def post(client: httpx.Client, url: str, body: dict) -> tuple[dict, float]:
    t = time.perf_counter()
    response = client.post(url + "/v1/decide", json=body)
    elapsed_ms = (time.perf_counter() - t) * 1e3
    assert response.status_code == 200, response.text
    return response.json(), elapsed_ms


def metric(client: httpx.Client, url: str, name: str) -> float:
    text = client.get(url + "/metrics").text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith(name) and not line.startswith("#"))


def test_normal_path(urls: dict[str, str]) -> None:
    gw = urls["gw_normal"]
    with httpx.Client(timeout=5) as client:
        # cold connections; two calls, so that a slow first one does not set the latency the
        # gateway expects of the MLLM (it waits for calls expected within the budget)
        for stream in ("warm", "warm-2"):
            post(client, gw, decide_body(stream, 0.0, budget_ms=2000))
        # a budget the fake's 5 ms answer fits in on a loaded machine too: these requests
        # must wait for their calls
        clear, _ = post(client, gw, decide_body("n-1", 0.0, budget_ms=1000))
        assert clear["rule"]["action"] == "normal"
        # the MLLM (healthy, says early_warning) decides fresh: it escalates
        assert (clear["action"], clear["source"], clear["brake_signal"]) == ("early_warning",
                                                                             "mllm", 0.3)
        assert clear["fallback_reason"] is None and clear["mllm"]["model"] == "fake-mllm"
        # rule emergency brake with contact in 1.04 s > this gateway's 1.0 s floor: lowered
        truck, _ = post(client, gw, decide_body("n-2", 0.0, ahead_m=15.0, budget_ms=1000))
        assert truck["rule"]["action"] == "emergency_braking"
        assert (truck["action"], truck["brake"], truck["source"]) == ("early_warning", False,
                                                                      "mllm")
        # contact in ~0.3 s: the safety floor keeps the emergency brake, so no verdict could
        # change the answer and the request does not wait for its call
        close, _ = post(client, gw, decide_body("n-3", 0.0, ahead_m=7.0))
        assert close["rule"]["time_to_collision"] <= 1.0
        assert (close["action"], close["brake"], close["source"]) == ("emergency_braking",
                                                                      True, "rule")
        assert close["fallback_reason"] == "mllm_pending" and close["timings_ms"]["mllm"] is None
        assert metric(client, gw, 'dual_aeb_gateway_mllm_waits_total{outcome="unneeded"}') == 1
        end = time.monotonic() + 5.0  # its call answers in the background
        while metric(client, gw, 'dual_aeb_gateway_mllm_calls_total{outcome="ok"}') < 5:
            assert time.monotonic() < end, "the floor's call never answered"
            time.sleep(0.02)
        # the next request has that verdict (early warning), and the floor overrides it
        closer, _ = post(client, gw, decide_body("n-3", 0.05, ahead_m=7.0))
        assert (closer["action"], closer["source"]) == ("emergency_braking", "rule")
        assert "safety floor" in closer["reason"] and closer["brake_signal"] == 1.0
        assert metric(client, gw, 'dual_aeb_gateway_decisions_total{action="early_warning"'
                      ',source="mllm"}') == 4
        bad = client.post(gw + "/v1/decide", json={"stream_id": "x", "timestamp": 0})
        assert bad.status_code == 422 and "scene" in bad.text
        big = client.post(gw + "/v1/decide", content=b"x" * 4_100_000,
                          headers={"content-type": "application/json"})
        assert big.status_code == 413
        api = client.get(gw + "/openapi.json").json()
        body = api["paths"]["/v1/decide"]["post"]["requestBody"]["content"]
        assert body["application/json"]["schema"]["$ref"].endswith("/DecideRequest")
        assert "scene" in api["components"]["schemas"]["DecideRequest"]["properties"]


def test_interval_respected_over_a_simulated_stream(urls: dict[str, str]) -> None:
    gw, mllm = urls["gw_normal"], urls["mllm_healthy"]
    with httpx.Client(timeout=5) as client:
        sources = [post(client, gw, decide_body("interval", i * 0.1))[0]["source"]
                   for i in range(100)]  # 10 s at 10 Hz, the rules say normal throughout
        calls = client.get(mllm + "/fake/stats").json()["by_stream"]["interval"]
        # asked at t = 0, 2.5, 5.0 and 7.5 s: every mllm_interval_s, not on every frame
        assert calls == 4
        # each verdict decides its own request (a loaded machine may delay one past the
        # budget; then it lands as cached), and serves the following ones while fresh
        assert sources.count("mllm") >= 3 and sources.count("rule") <= 1
        # the windows it saw: 5 frames once the stream had 1.6 s of them
        assert client.get(mllm + "/fake/stats").json()["frames_last"] == 5


def test_slow_mllm_answers_within_budget_then_the_cached_verdict(urls: dict[str, str]) -> None:
    gw = urls["gw_slow"]
    with httpx.Client(timeout=5) as client:
        post(client, gw, decide_body("warm", 0.0, frame=None))
        first, elapsed = post(client, gw, decide_body("s-1", 0.0, budget_ms=50))
        assert_in_budget([(elapsed, 50.0)], slack_ms=STALL_MS)
        # nothing measured yet: it waited for the call, which outlived its budget
        assert (first["source"], first["fallback_reason"]) == ("rule", "mllm_pending")
        assert first["action"] == first["rule"]["action"] == "normal"
        time.sleep(0.4)  # the call (0.3 s) finishes in the background
        later, _ = post(client, gw, decide_body("s-1", 0.5, budget_ms=50))
        assert (later["source"], later["action"], later["mllm_age_s"]) == ("mllm_cached",
                                                                           "early_warning", 0.5)
        assert later["fallback_reason"] is None and later["brake_signal"] == 0.35


def check_hung_answers(results: list[tuple[dict, float, float]],
                       client_slack_ms: float | None = SLACK_MS,
                       server_slack_ms: float | None = 0.0) -> None:
    """Answers of the hung-MLLM gateway: the rule's decision, a fallback reason, in time.
    A slack of None checks only that no answer stalled (`STALL_MS`), for a test that loads
    the machine itself."""
    expected = assess(scene(15.0))
    for out, _, budget in results:
        # with a 20 ms budget on a loaded machine the rule service may get too little time
        # too; then the in-process decision, equally right, and that reason; a stream's
        # request overtaken by its next one (concurrent clients) is out of order
        assert out["fallback_reason"] in ("mllm_pending", "rule_service_unavailable",
                                          "out_of_order")
        assert (out["source"], out["action"], out["brake"]) == ("rule", expected.action, True)
        assert out["rule"]["time_to_collision"] == expected.time_to_collision
        # a request that waited for its call waited within its budget
        assert out["timings_ms"]["mllm"] is None or out["timings_ms"]["mllm"] <= budget
    assert_in_budget([(elapsed, budget) for _, elapsed, budget in results],
                     STALL_MS if client_slack_ms is None else client_slack_ms)
    assert_in_budget([(out["timings_ms"]["total"], budget) for out, _, budget in results],
                     STALL_MS if server_slack_ms is None else server_slack_ms)


def test_hung_mllm_every_answer_within_budget(urls: dict[str, str]) -> None:
    gw = urls["gw_hang"]
    results = []
    with httpx.Client(timeout=5) as client:
        post(client, gw, decide_body("warm", 0.0, frame=None))
        for i in range(30):
            budget = (20.0, 35.0, 50.0)[i % 3]
            out, elapsed = post(client, gw, decide_body(f"h-{i % 2}", i * 0.05, ahead_m=15.0,
                                                        budget_ms=budget))
            results.append((out, elapsed, budget))
        check_hung_answers(results)
        pending = metric(client, gw, 'dual_aeb_gateway_fallbacks_total{reason="mllm_pending"}')
        assert pending == sum(out["fallback_reason"] == "mllm_pending" for out, _, _ in results)
        # once a call has outlived a request's wait, no request waits for the hung MLLM
        waited = sum(out["timings_ms"]["mllm"] is not None for out, _, _ in results)
        assert waited <= 3
        assert metric(client, gw, 'dual_aeb_gateway_mllm_waits_total{outcome="skipped"}') \
            == 30 - waited
        assert metric(client, gw, "dual_aeb_gateway_over_budget_total") <= 0.1 * 30


def test_hung_mllm_concurrent_streams_within_budget(urls: dict[str, str]) -> None:
    gw = urls["gw_hang"]
    local = threading.local()

    def one(i: int) -> tuple[dict, float, float]:
        budget = (20.0, 35.0, 50.0)[i % 3]
        if not hasattr(local, "client"):
            local.client = httpx.Client(timeout=5)
            post(local.client, gw, decide_body("warm", 0.0, frame=None))
        out, elapsed = post(local.client, gw, decide_body(f"c-{i % 4}", i * 0.05,
                                                          ahead_m=15.0, budget_ms=budget))
        return out, elapsed, budget

    with ThreadPoolExecutor(4) as pool:
        # four busy client threads, the rule service and the gateway share 2 cores: neither
        # the client nor the gateway's own timer can promise a few ms then (the OS may have
        # no core for the gateway for tens of ms); what must hold is that no answer waited
        # for the hung MLLM (its deadline is seconds), and that calls were not waited for
        results = list(pool.map(one, range(40)))
    check_hung_answers(results, client_slack_ms=None, server_slack_ms=None)
    assert sum(out["timings_ms"]["mllm"] is not None for out, _, _ in results) <= 4


def test_dead_mllm_breaker_opens_and_latency_falls_to_the_rule_path(
        urls: dict[str, str]) -> None:
    gw, rule = urls["gw_dead_mllm"], urls["rule"]
    with httpx.Client(timeout=5) as client:
        outs = [post(client, gw, decide_body("d-1", i * 0.1, ahead_m=15.0)) for i in range(30)]
        # (a call the loaded OS did not run within the budget would read mllm_pending; a
        # rule call it starved reads rule_service_unavailable, which takes precedence)
        assert {o["fallback_reason"] for o, _ in outs[:3]} <= {
            "mllm_unavailable", "mllm_pending", "rule_service_unavailable"}
        reasons = [o["fallback_reason"] for o, _ in outs[3:]]
        assert set(reasons) <= {"mllm_unavailable", "rule_service_unavailable"}
        assert reasons.count("mllm_unavailable") >= 0.8 * len(reasons), reasons
        assert all(o["source"] == "rule" for o, _ in outs)
        assert metric(client, gw, 'dual_aeb_gateway_mllm_calls_total{outcome="unavailable"}') \
            == 3
        assert metric(client, gw, 'dual_aeb_gateway_mllm_calls_total{outcome="breaker_open"}') \
            == 27
        assert metric(client, gw, 'dual_aeb_gateway_breaker_state{upstream="mllm-0"}') == 2
        body = scene(15.0).model_dump(mode="json", exclude_none=True)
        direct = []
        for _ in range(30):
            t = time.perf_counter()
            assert client.post(rule + "/v1/assess", json=body).status_code == 200
            direct.append((time.perf_counter() - t) * 1e3)
        via = [post(client, gw, decide_body("d-1", 3 + i * 0.1, ahead_m=15.0))[1]
               for i in range(30)]
    assert statistics.median(via) <= statistics.median(direct) + 5.0, (via, direct)


def test_dead_rule_service_gives_the_in_process_decision(urls: dict[str, str]) -> None:
    gw = urls["gw_dead_rule"]
    with httpx.Client(timeout=5) as client:
        for ahead, stream in ((None, "r-1"), (15.0, "r-2"), (7.0, "r-3"), (30.0, "r-4")):
            out, elapsed = post(client, gw, decide_body(stream, 0.0, ahead_m=ahead,
                                                        frame=None))
            expected = assess(scene(ahead))
            assert out["fallback_reason"] == "rule_service_unavailable"
            assert (out["action"], out["source"]) == (expected.action, "rule")
            assert out["rule"]["time_to_collision"] == expected.time_to_collision
            assert out["rule"]["critical_agent_id"] == expected.critical_agent_id
            assert_in_budget([(elapsed, 50.0)], slack_ms=STALL_MS)
        assert metric(client, gw, 'dual_aeb_gateway_breaker_state{upstream="rule"}') == 2


def test_decision_log_survives_kill_9(tmp_path: Path, urls: dict[str, str]) -> None:
    port, log = free_port(), tmp_path / "d.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", *gateway_args(port, urls["rule"], urls["mllm_healthy"], log,
                                             "--log-flush-ms", "1000")],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    answered = []
    try:
        url = f"http://127.0.0.1:{port}"
        wait_ready(url, proc)
        with httpx.Client(timeout=5) as client:
            for i in range(60):
                rid = f"req-{i}"
                response = client.post(url + "/v1/decide", headers={"x-request-id": rid},
                                       json=decide_body(f"k-{i % 3}", i * 0.1,
                                                        ahead_m=(None, 15.0, 7.0)[i % 3]))
                assert response.status_code == 200
                assert response.headers["x-request-id"] == rid
                answered.append((rid, response.json()["action"]))
        proc.send_signal(signal.SIGKILL)  # at once, well inside the 1 s fsync period
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        proc.wait()
    logged = {r["client_request_id"]: r for r in read_log(log)}
    for rid, action in answered:
        assert rid in logged, f"{rid} was answered but is not in the log"
        assert logged[rid]["action"] == action


@pytest.mark.parametrize("transport", ["fast", "httpx"])
def test_the_rule_client_on_either_transport(urls: dict[str, str], transport: str) -> None:
    """The same decision, and the same error map, whichever transport carries the call."""
    async def body() -> None:
        client = HttpRuleClient(urls["rule"], transport=transport)
        sent: list[int] = []
        decision = await client.assess(scene(15.0), timeout_s=5.0,
                                       on_sent=lambda: sent.append(1))
        expected = assess(scene(15.0))
        assert (decision.action, decision.time_to_collision, decision.critical_agent_id) == (
            expected.action, expected.time_to_collision, expected.critical_agent_id)
        assert sent == [1]
        with pytest.raises(UpstreamTimeout):
            await client.assess(scene(15.0), timeout_s=1e-6)
        await client.aclose()
        dead = HttpRuleClient(urls["mllm_dead"], transport=transport)
        with pytest.raises(UpstreamUnavailable):
            await dead.assess(scene(15.0), timeout_s=5.0)
        await dead.aclose()
    asyncio.run(body())
