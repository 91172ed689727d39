"""`dual-aeb loadtest`: bad input is one line naming the flag and exit status 2; a short
live run against a stack it starts (rule service, fake MLLM behind a latency profile,
gateway) writes a report that accounts for every request."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from cli.main import main

REPO = Path(__file__).resolve().parents[2]


def _dead_url() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{sock.getsockname()[1]}"


@pytest.mark.parametrize(("extra", "flag"), [
    (["--hz", "0"], "--hz"),
    (["--duration", "-1"], "--duration"),
    (["--hazard-share", "1.5"], "--hazard-share"),
    (["--budget-ms", "0"], "--budget-ms"),
    (["--sweep", "5,x,20"], "--sweep"),
    (["--sweep", "0,5"], "--sweep"),
    (["--streams", "0"], "--streams"),
    (["--frame-size", "4"], "--frame-size"),
    (["--url", "ftp://host:1"], "--url"),
    (["--mllm-profile", "orin-trt"], "--mllm-profile"),
    (["--start-stack", "--url", "http://127.0.0.1:8100"], "--url"),
    (["--start-stack", "--stack-mllm", "none", "--mllm-profile", "orin"], "--mllm-profile"),
])
def test_bad_flags_are_one_line_naming_the_flag(extra: list[str], flag: str, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["loadtest", "--out", str(tmp_path), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"dual-aeb loadtest: {flag}:"), err


def test_an_unreachable_gateway_is_named(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    url = _dead_url()
    assert main(["loadtest", "--url", url, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"dual-aeb loadtest: --url: {url} is not reachable (ConnectError)"


def test_an_out_dir_that_cannot_be_written_is_named(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["loadtest", "--out", str(blocker / "sub"), "--url", _dead_url()]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("dual-aeb loadtest: --out: "), err


def test_an_unknown_choice_is_refused_by_argparse(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["loadtest", "--out", "x", "--arrivals", "burst"])
    assert exit_.value.code == 2 and "--arrivals" in capsys.readouterr().err


def test_a_short_live_run_accounts_for_every_request(tmp_path: Path) -> None:
    out = tmp_path / "lt"
    done = subprocess.run(
        [sys.executable, "-m", "cli.main", "loadtest", "--start-stack", "--stack-mllm", "fake",
         "--fake-mllm-delay-s", "0.05", "--mllm-profile", "a100-trt", "--streams", "2",
         "--hz", "20", "--duration", "2", "--warmup-s", "0.5", "--frame-hz", "1",
         "--no-progress", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 streams (40 req/s)" in done.stdout
    report = json.loads((out / "report.json").read_text())
    run = report["runs"][0]
    assert run["requests"] == {"measured": 80, "warmup": 20}
    kinds = run["kinds"]
    for kind in ("hazard", "clear"):  # 2 s at 20 Hz after the warm-up, per stream
        assert kinds[kind]["latency_ms"]["count"] + sum(kinds[kind]["errors"].values()) == 40
    assert sum(kinds["all"]["sources"].values()) == kinds["all"]["latency_ms"]["count"]
    assert run["warmup"]["latency_ms"]["count"] == 20
    assert any(model.endswith("[profile a100-trt]") for model in kinds["hazard"]["mllm_models"])
    assert report["profile"]["name"] == "a100-trt"
    assert "not a measurement of that device" in report["profile"]["label"]
    services = run["services"]
    assert services["gateway"]["scraped"] and services["mllm"]["scraped"]
    for name in ("gateway", "rule", "mllm", "loadtest"):
        assert services[name]["process"]["rss_mb_max"] > 10, name
    md = (out / "report.md").read_text()
    assert "latency profile a100-trt" in md and "| 2 | 40 | all |" in md
    assert (out / "latency_vs_load.png").read_bytes().startswith(b"\x89PNG")
    logged = {json.loads(line)["stream_id"]
              for line in (out / "stack" / "decisions.jsonl").read_text().splitlines()}
    assert logged == {f"lt-{run['run_id']}-0", f"lt-{run['run_id']}-1"}
