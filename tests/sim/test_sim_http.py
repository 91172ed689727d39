"""Over the gateway's HTTP surface the runner gets the same decisions as in-process.

The gateway app runs in-process behind Starlette's TestClient (real HTTP requests and JSON
bodies through FastAPI, no socket), its rule decided by the rule library, no MLLM.
"""

from __future__ import annotations

import pytest

pytest.importorskip("fastapi")

from starlette.testclient import TestClient  # noqa: E402

from gateway.app import create_app  # noqa: E402
from gateway.clients import LocalRuleClient  # noqa: E402
from gateway.config import GatewaySettings  # noqa: E402
from sim.deciders import HttpDecider, RuleDecider  # noqa: E402
from sim.runner import run_scenario  # noqa: E402
from sim.scenarios import suite  # noqa: E402

NAMES = ("CCRs-30kmh-100pct", "CPNA-25-40kmh", "paper-face-truck-60kmh-truck30")


def test_http_decisions_equal_in_process() -> None:
    settings = GatewaySettings(mllm_url=None, log_path=None, budget_ms=5000.0)
    app = create_app(settings, rule=LocalRuleClient())
    scenarios = [s for s in suite("all") if s.name in NAMES]
    assert len(scenarios) == len(NAMES)
    with TestClient(app) as client:
        http = HttpDecider("http://testserver", with_frames=False, name="rule", client=client)
        for sc in scenarios:
            over_http = run_scenario(sc, http, config_name="rule")
            local = run_scenario(sc, RuleDecider(), config_name="rule")
            assert [(d.t, d.action) for d in over_http.decisions] == \
                [(d.t, d.action) for d in local.decisions], sc.name
            assert over_http.speed == local.speed
            assert {d.source for d in over_http.decisions} == {"rule"}
