"""bench.request_cost: every stage runs on the load test's requests (the counting itself needs
valgrind and is the benchmark's, not the suite's)."""

from __future__ import annotations

import pytest

from bench import request_cost


@pytest.mark.parametrize("stage", request_cost.STAGES)
def test_every_stage_runs_on_both_layout_kinds(stage: str, tmp_path) -> None:
    for kind in request_cost.KINDS:
        bodies = request_cost._bodies(kind, 3)
        assert len(set(bodies)) == 3  # distinct scenes over the cycle
        work = request_cost._stage(stage, bodies, str(tmp_path))
        for body in bodies:
            work(body)


def test_the_gateway_app_answers_every_request_and_logs_it(tmp_path) -> None:
    bodies = request_cost._bodies("hazard", 4)
    work = request_cost._stage("gateway app", bodies, str(tmp_path))
    for body in bodies:
        work(body)  # raises unless the answer is a 200
    assert len((tmp_path / "decisions.jsonl").read_text().splitlines()) == 4


def test_an_unknown_stage_and_too_few_requests_are_refused(tmp_path) -> None:
    with pytest.raises(ValueError, match="unknown stage"):
        request_cost._stage("nothing", request_cost._bodies("clear", 1), str(tmp_path))
    with pytest.raises(SystemExit):
        request_cost.main(["--steps", "1", "--rounds", "1"])
    with pytest.raises(SystemExit):
        request_cost.main(["--valgrind", "/nonexistent/valgrind"])


def test_a_worker_runs_a_stage_on_the_bodies_written_for_it(tmp_path) -> None:
    import json

    path = tmp_path / "clear.json"
    path.write_text(json.dumps([b.decode() for b in request_cost._bodies("clear", 2)]))
    assert request_cost.main(["--worker", "rule app", str(path), "2"]) == 0
