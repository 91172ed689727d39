"""`dual-aeb loadtest`: bad input is one line naming the flag and exit status 2; a short
live run against a stack it starts (rule service, fake MLLM behind a latency profile,
gateway) writes a report that accounts for every request; several MLLM replicas (a stack
of two fakes, `--mllm-url` twice) are each scraped and reported, one `--mllm-url` as
before."""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.loadtest import cli as loadtest_cli
from bench.loadtest.stack import niceness, plan_stack, start_stack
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
    (["--mllm-replicas", "2"], "--mllm-replicas"),
    (["--prepare-workers", "0"], "--prepare-workers"),
    (["--mllm-nice", "19"], "--mllm-nice"),
    (["--no-mllm-cpu-idle"], "--no-mllm-cpu-idle"),
    (["--start-stack", "--mllm-replicas", "0"], "--mllm-replicas"),
    (["--start-stack", "--stack-mllm", "none", "--mllm-replicas", "2"], "--mllm-replicas"),
    (["--mllm-url", "http://127.0.0.1:1", "--mllm-url", "ftp://host:2"], "--mllm-url"),
    (["--mllm-url", "http://127.0.0.1:1", "--mllm-url", "http://127.0.0.1:1/"], "--mllm-url"),
    (["--url", "http://127.0.0.1:abc"], "--url"),
    (["--rule-url", "http://127.0.0.1:70000"], "--rule-url"),
    (["--settle-s", "inf"], "--settle-s"),
    (["--scrape-s", "nan"], "--scrape-s"),
    (["--timeout-s", "inf"], "--timeout-s"),
    (["--start-stack", "--ready-timeout-s", "inf"], "--ready-timeout-s"),
    (["--start-stack", "--fake-mllm-delay-s", "inf"], "--fake-mllm-delay-s"),
    (["--sweep", "5,10", "--streams", "20"], "--streams"),
    (["--stack-mllm", "fake"], "--stack-mllm"),
    (["--fake-mllm-delay-s", "0.5"], "--fake-mllm-delay-s"),
    (["--ready-timeout-s", "10"], "--ready-timeout-s"),
    (["--mllm-nice", "10"], "--mllm-nice"),
    (["--prepare-workers", "2"], "--prepare-workers"),
    (["--mllm-cpu-idle"], "--mllm-cpu-idle"),
    (["--mllm-replicas", "1"], "--mllm-replicas"),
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


def test_a_missing_package_is_named_before_the_run(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Every package a run needs is checked up front, not found missing after the run."""
    monkeypatch.setitem(loadtest_cli.RUN_PACKAGES, "dual_aeb_no_such_module", "no-such-package")
    assert main(["loadtest", "--out", str(tmp_path), "--url", _dead_url()]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("dual-aeb loadtest: needs no-such-package: pip install 'dual-aeb[bench]' "
                   "(or: pip install no-such-package)")


@pytest.mark.parametrize(("extra", "flag"), [
    (["--arrivals", "burst"], "--arrivals"),
    (["--start-stack", "--prepare-workers", "-1"], "--prepare-workers"),
    (["--start-stack", "--mllm-nice", "20"], "--mllm-nice"),
])
def test_an_unknown_choice_is_refused_by_argparse(extra: list[str], flag: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["loadtest", "--out", "x", *extra])
    assert exit_.value.code == 2 and f"argument {flag}" in capsys.readouterr().err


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


def _args(*mllm_urls: str) -> argparse.Namespace:
    return argparse.Namespace(url="http://gw:8100", rule_url=None,
                              mllm_url=list(mllm_urls) or None)


def test_one_mllm_url_is_the_mllm_service_as_before(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(loadtest_cli, "_reachable", lambda url, flag, *, required: True)
    urls, target = loadtest_cli._external(_args("http://m:8102/"))
    assert urls == {"gateway": "http://gw:8100", "rule": "http://gw:8101",
                    "mllm": "http://m:8102"}
    assert target["mllm"] == "http://m:8102" and target["mllm_service"] == "external"
    assert [(r["name"], r["service"]) for r in target["mllm_replicas"]] == [("mllm-0", "mllm")]
    urls, target = loadtest_cli._external(_args())  # the default: port 8102 beside the gateway
    assert urls["mllm"] == target["mllm"] == "http://gw:8102"


def test_several_mllm_urls_are_replicas_in_the_gateways_order(
        monkeypatch: pytest.MonkeyPatch) -> None:
    asked = []
    monkeypatch.setattr(loadtest_cli, "_reachable",
                        lambda url, flag, *, required: asked.append((url, flag, required)) or True)
    urls, target = loadtest_cli._external(_args("http://a:8102", "http://b:8103"))
    assert ("http://a:8102", "--mllm-url", True) in asked  # each one given must answer
    assert ("http://b:8103", "--mllm-url", True) in asked
    assert urls["mllm-0"] == "http://a:8102" and urls["mllm-1"] == "http://b:8103"
    assert "mllm" not in urls
    assert target["mllm"] == "http://a:8102,http://b:8103"
    assert [(r["name"], r["service"], r["gateway_url"]) for r in target["mllm_replicas"]] == [
        ("mllm-0", "mllm-0", "http://a:8102"), ("mllm-1", "mllm-1", "http://b:8103")]


def test_the_stack_gives_each_replica_its_own_proxy(tmp_path: Path) -> None:
    plan, services, upstreams = plan_stack([1, 2, 3, 4, 5, 6], tmp_path, mllm="fake",
                                           replicas=2, profile="orin", fake_delay_s=0.1)
    by_name = {name: (url, command) for name, url, command in plan}
    assert list(by_name) == ["rule", "mllm-0", "mllm-1", "profile-0", "profile-1", "gateway"]
    assert services == ["http://127.0.0.1:3", "http://127.0.0.1:4"]
    assert upstreams == ["http://127.0.0.1:5", "http://127.0.0.1:6"]
    for i in (0, 1):
        command = by_name[f"profile-{i}"][1]
        assert command[command.index("--upstream") + 1] == services[i]
    gateway = by_name["gateway"][1]
    assert [gateway[i + 1] for i, arg in enumerate(gateway) if arg == "--mllm-url"] == upstreams
    plan, services, upstreams = plan_stack([1, 2, 3, 4], tmp_path, mllm="fake", replicas=1,
                                           profile=None, fake_delay_s=0.1)
    assert [name for name, _, _ in plan] == ["rule", "mllm", "gateway"]
    gateway = plan[-1][2]
    assert gateway.count("--mllm-url") == 1 and upstreams == services == ["http://127.0.0.1:3"]
    assert gateway[gateway.index("--prepare-workers") + 1] == "2"  # as `dual-aeb up`
    plan, _, _ = plan_stack([1, 2], tmp_path, mllm="none", replicas=1, profile=None,
                            fake_delay_s=0.1, prepare_workers=0)
    gateway = plan[-1][2]
    assert gateway[gateway.index("--prepare-workers") + 1] == "0"


def test_the_embedded_mllm_runs_at_sched_idle_unless_told_not_to(tmp_path: Path) -> None:
    def mllm_command(**options: bool) -> list[str]:
        plan, _, _ = plan_stack([1, 2, 3, 4], tmp_path, mllm="embedded", replicas=1,
                                profile=None, fake_delay_s=0.1, **options)
        return dict((name, command) for name, _, command in plan)["mllm"]

    assert mllm_command()[-2:] == ["--cpu-idle", "true"]  # as `dual-aeb up`
    assert mllm_command(mllm_cpu_idle=False)[-2:] == ["--cpu-idle", "false"]


def test_the_slow_path_runs_niced_and_the_quick_path_not() -> None:
    assert [niceness(name, 2, 10) for name in ("mllm-0", "mllm-1", "profile-0", "profile-1",
                                                 "rule", "gateway")] == [10, 10, 10, 10, 0, 0]
    assert niceness("mllm", 1, 7) == niceness("profile", 1, 7) == 7


def test_two_mllm_replicas_are_each_scraped_and_reported(tmp_path: Path) -> None:
    stack = start_stack(tmp_path / "stack", mllm="fake", profile=None, fake_delay_s=0.01,
                        ready_timeout_s=60.0, replicas=2)
    try:
        out = tmp_path / "lt"
        assert main(["loadtest", "--url", stack.gateway, "--rule-url", stack.rule,
                     "--mllm-url", stack.mllms[0], "--mllm-url", stack.mllms[1],
                     "--streams", "2", "--hz", "20", "--duration", "2", "--warmup-s", "0.5",
                     "--frame-hz", "1", "--layouts", "1", "--scrape-s", "0.5",
                     "--no-progress", "--out", str(out)]) == 0
    finally:
        stack.stop()
    report = json.loads((out / "report.json").read_text())
    assert report["target"]["mllm"] == ",".join(stack.mllms)
    run = report["runs"][0]
    services = run["services"]
    assert "mllm" not in services
    rows = run["mllm_replicas"]["replicas"]
    assert [(r["name"], r["url"], r["gateway_upstream"]) for r in rows] == [
        ("mllm-0", stack.mllms[0], "mllm-0"), ("mllm-1", stack.mllms[1], "mllm-1")]
    for row in rows:
        assert services[row["service"]]["scraped"] and row["scraped"]
        assert row["process"]["source"] == "proc" and row["process"]["rss_mb_max"] > 10
        assert row["gateway_calls"] is not None and row["gateway_inflight"] is not None
    total = run["mllm_replicas"]["total"]
    ok = [r["gateway_calls"].get("ok", 0) for r in rows]
    assert sum(ok) >= 1
    if sum(ok) >= 2:  # the gateway's ties go round robin: both replicas answer
        assert min(ok) >= 1, ok
    assert total["replicas"] == 2
    assert total["gateway_calls"] == {
        outcome: sum(r["gateway_calls"].get(outcome, 0) for r in rows)
        for outcome in total["gateway_calls"]}
    assert total["process"]["rss_mb_max"] == pytest.approx(
        sum(r["process"]["rss_mb_max"] for r in rows), abs=0.01)
    md = (out / "report.md").read_text()
    assert f"| 2 | mllm-0 ({stack.mllms[0]}) |" in md and f"| 2 | mllm-1 ({stack.mllms[1]}) |" \
        in md and "| 2 | all (2) |" in md and "| 2 | MLLM replicas together (2) |" in md


def test_each_streams_tail_carries_its_kind_and_its_phase_in_the_period() -> None:
    from bench.loadtest.schedule import Stream

    streams = [Stream(index=k, id=f"lt-x-{k}", kind=kind, layout=0, phase_s=0.0)
               for k, kind in enumerate(("hazard", "clear"))]
    times = [np.array([0.012, 0.062, 0.112]), np.array([0.049, 0.099])]
    latencies = {"lt-x-0": [0.004, 0.006, 0.010]}  # stream 1 got no answer
    fixed = loadtest_cli._by_stream(streams, times, latencies,
                                    argparse.Namespace(hz=20.0, arrivals="fixed"))
    assert fixed[0] == {"stream": 0, "kind": "hazard", "phase_ms": 12.0, "answers": 3,
                        "p50": 6.0, "p99": 10.0, "max": 10.0}
    assert fixed[1] == {"stream": 1, "kind": "clear", "phase_ms": 49.0, "answers": 0,
                        "p50": None, "p99": None, "max": None}
    poisson = loadtest_cli._by_stream(streams, times, latencies,
                                      argparse.Namespace(hz=20.0, arrivals="poisson"))
    assert [s["phase_ms"] for s in poisson] == [None, None]  # no phase to keep
