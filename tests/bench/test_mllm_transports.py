"""bench.mllm_transports: its request is a real window, and a short run measures both clients
against the fake MLLM."""

from __future__ import annotations

import json
from pathlib import Path

from bench.mllm_transports import infer_request, main
from gateway.clients import MLLM_CLIENTS


def test_the_request_is_a_window_of_distinct_frames() -> None:
    request = infer_request(3)
    assert len(request.frames) == 3 and len(set(request.frames)) == 3
    assert all(frame.startswith("iVBOR") for frame in request.frames)  # base64 of a PNG


def test_a_short_run_measures_every_client(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    assert main(["--calls", "4", "--rounds", "1", "--batch", "2", "--frames", "2",
                 "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert set(results) == set(MLLM_CLIENTS)
    for row in results.values():
        assert row["p50_ms"] > 0 and row["cpu_ms_per_call"] > 0 and row["cpu_ms_per_batch"] > 0
