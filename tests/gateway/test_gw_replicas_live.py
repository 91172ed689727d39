"""`dual-aeb serve gateway` with two MLLM replicas (`python -m gateway.fakes mllm` twice, the
flag repeated): both take calls; one failing opens its breaker and the other takes over."""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Iterator

import httpx
import pytest
from gw_helpers import decide_body, fake_mllm_args, free_port, gateway_args, live, rule_server_args

from gateway.decision_log import read_log


def metric(client: httpx.Client, url: str, name: str) -> float:
    text = client.get(url + "/metrics").text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith(name))


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    log = tmp_path_factory.mktemp("replicas") / "d.jsonl"
    ports = {name: free_port() for name in ("rule", "a", "b", "gateway")}
    url = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
    with contextlib.ExitStack() as stack:
        stack.enter_context(live(rule_server_args(ports["rule"]), ports["rule"]))
        for name in ("a", "b"):
            stack.enter_context(live(fake_mllm_args(ports[name], delay_s=0.005,
                                                    action="early_warning", p=0.3),
                                     ports[name]))
        stack.enter_context(live(gateway_args(ports["gateway"], url["rule"], url["a"], log,
                                              "--mllm-url", url["b"], "--breaker-failures",
                                              "2", "--breaker-reset-s", "60"),
                                 ports["gateway"], timeout_s=40))
        yield {**url, "log": log}


def test_both_replicas_take_calls_then_one_fails_and_the_other_takes_over(stack: dict) -> None:
    gw = stack["gateway"]
    with httpx.Client(timeout=10) as client:
        # the rules brake on every request (a stopped car 15 m ahead): each wants the MLLM;
        # a budget no loaded machine misses, so that each waits for its call
        answers = [client.post(gw + "/v1/decide", json=decide_body(
            f"car-{i}", 0.0, ahead_m=15.0, budget_ms=2000)).json() for i in range(8)]
        assert all(a["fallback_reason"] is None for a in answers), answers
        calls = {name: client.get(stack[name] + "/fake/stats").json()["calls"]
                 for name in ("a", "b")}
        assert calls == {"a": 4, "b": 4}  # one after the other: round robin on ties
        for replica in ("mllm-0", "mllm-1"):
            assert metric(client, gw, "dual_aeb_gateway_mllm_replica_calls_total{"
                          f'outcome="ok",upstream="{replica}"}}') == 4
        info = client.get(gw + "/metrics").text
        assert f'upstream="mllm-1",url="{stack["b"]}"' in info

        # replica b starts failing: two errors open its breaker, a answers the rest
        assert client.post(stack["b"] + "/fake/config",
                           json={"behaviour": "error"}).status_code == 200
        later = [client.post(gw + "/v1/decide", json=decide_body(
            f"car-{i}", 0.5, ahead_m=15.0, budget_ms=2000)).json() for i in range(8)]
        reasons = Counter(a["fallback_reason"] for a in later)
        assert reasons == {"mllm_error": 2, None: 6}, reasons
        assert metric(client, gw, 'dual_aeb_gateway_breaker_state{upstream="mllm-1"}') == 2
        assert metric(client, gw, 'dual_aeb_gateway_breaker_state{upstream="mllm-0"}') == 0
        assert client.get(stack["a"] + "/fake/stats").json()["calls"] == 4 + 6

    records = read_log(stack["log"])
    assert len(records) == 16  # one line per answer
    assert Counter(r["mllm_replica"] for r in records) == {"mllm-0": 10, "mllm-1": 6}
    assert {r["mllm"]["replica"] for r in records if r["mllm"]} == {"mllm-0", "mllm-1"}
