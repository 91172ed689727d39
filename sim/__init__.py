"""Closed-loop scenario simulator and evaluation for Dual-AEB (see docs/sim.md).

    from sim import RunnerConfig, run_scenario, suite, scenario_metrics, summarize
    rows = [scenario_metrics(run_scenario(sc, decider)) for sc in suite("ncap")]

Layers: `sim.world` (road, dynamics, IDM, actors), `sim.stack` (imperfect perception and
planner), `sim.render` (front camera; Pillow), `sim.scenarios` (Euro NCAP, the paper's cases,
hazard-free drives), `sim.runner` (the loop and its `Decider` seam), `sim.metrics`,
`sim.report` (matplotlib) and `sim.cli` (`dual-aeb sim run`). Attributes load lazily, so
`import sim.cli` (the CLI's parser) stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["Decider", "DualDecider", "HttpDecider", "RuleDecider", "RunnerConfig", "Scenario",
           "ScenarioLog", "run_scenario", "scenario_metrics", "suite", "summarize"]

_WHERE = {"Decider": "deciders", "HttpDecider": "deciders", "RuleDecider": "deciders",
          "DualDecider": "dual", "RunnerConfig": "runner", "ScenarioLog": "runner",
          "run_scenario": "runner", "Scenario": "scenarios", "suite": "scenarios",
          "scenario_metrics": "metrics", "summarize": "metrics"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
