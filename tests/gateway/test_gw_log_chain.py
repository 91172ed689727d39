"""The decision log's tamper evidence: hash chain, HMAC, `dual-aeb log verify`, and the
records' ids and verdict accounts."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from gw_helpers import FakeMllm, FakeRule, decide_body, infer_response, rule_decision, scene

from cli.main import main
from gateway.app import create_app
from gateway.arbitration import ArbitrationConfig, Verdict, arbitrate
from gateway.clients import LocalRuleClient
from gateway.config import GatewaySettings
from gateway.decision_log import (
    GENESIS,
    DecisionLog,
    line_hash,
    open_log,
    read_log,
)
from gateway.log_cli import verify_log
from gateway.service import DecideService
from proto import Action, DecideRequest, Source

KEY = b"k" * 32


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


# a whole 1 x 1 grey PNG, as the contract checks frames
FRAME = base64.b64encode(
    b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0))
    + _chunk(b"IDAT", zlib.compress(b"\x00\x80")) + _chunk(b"IEND", b"")).decode()


def write_log(path: Path, n: int, *, key: bytes | None = None, **options: Any) -> None:
    log = DecisionLog(path, hmac_key=key, **options)
    try:
        for i in range(n):
            log.append({"request_id": f"r{i}", "i": i,
                        "action": "emergency_braking" if i % 4 == 1 else "normal"})
    finally:
        log.close()


def lines(path: Path) -> list[bytes]:
    return path.read_bytes().splitlines()


def verify(*argv: str | Path) -> int:
    return main(["log", "verify", *map(str, argv)])


def key_file(tmp_path: Path, key: bytes = KEY, name: str = "log.key") -> Path:
    path = tmp_path / name
    path.write_bytes(key + b"\n")
    return path


# -- the chain ----------------------------------------------------------------------------

def test_every_record_chains_to_the_line_before_it(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 500)
    raw = lines(path)
    prevs = [json.loads(line)["prev"] for line in raw]
    assert prevs == [GENESIS] + [line_hash(line) for line in raw[:-1]]
    assert all(line.endswith(b'"}') and b'"hmac"' not in line for line in raw)  # no key
    assert verify(path) == 0
    out = capsys.readouterr().out
    assert "500 records, chain intact from genesis" in out and line_hash(raw[-1]) in out


def test_a_restart_continues_the_chain(tmp_path: Path) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 3)
    write_log(path, 3)
    raw = lines(path)
    assert len(raw) == 6 and json.loads(raw[3])["prev"] == line_hash(raw[2])
    assert verify_log([path]).records == 6 and verify(path) == 0


def test_rotation_keeps_the_chain_across_files(tmp_path: Path,
                                               capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 200, max_bytes=4096, backups=3)
    files = [path.with_name(f"d.jsonl.{i}") for i in (3, 2, 1)] + [path]
    assert all(f.exists() for f in files)
    for older, newer in zip(files, files[1:], strict=False):
        assert json.loads(lines(newer)[0])["prev"] == line_hash(lines(older)[-1])
    assert verify(path, "--with-backups") == 0
    out = capsys.readouterr().out
    count = sum(len(lines(f)) for f in files)
    assert f"{count} records, chain intact from a record not in these files" in out  # .4 dropped
    assert verify(*files) == 0  # the same, named one by one
    assert verify(files[2], files[1], path) == 1  # out of order


def test_rotation_with_no_backups_keeps_the_chain_in_memory(tmp_path: Path) -> None:
    path = tmp_path / "d.jsonl"
    log = DecisionLog(path, max_bytes=4096, backups=0)
    try:
        for i in range(100):
            before = log.last_hash
            log.append({"i": i, "pad": "x" * 40})
    finally:
        log.close()
    assert json.loads(lines(path)[-1])["prev"] == before
    assert json.loads(lines(path)[0])["prev"] != GENESIS


def test_a_restart_after_a_crash_at_rotation_continues_from_the_backup(tmp_path: Path) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 5)
    path.replace(path.with_name("d.jsonl.1"))
    path.touch()  # rotated, then killed before the first record of the new file
    write_log(path, 2)
    assert verify(path, "--with-backups") == 0


# -- tampering ----------------------------------------------------------------------------

def edit_line(path: Path, number: int, old: bytes, new: bytes) -> None:
    raw = lines(path)
    assert old in raw[number - 1]
    raw[number - 1] = raw[number - 1].replace(old, new)
    path.write_bytes(b"\n".join(raw) + b"\n")


def test_a_brake_record_edited_to_normal_is_caught(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 10)
    edit_line(path, 6, b'"emergency_braking"', b'"normal"')  # record r5
    assert read_log(path)[5]["action"] == "normal"  # it still parses
    assert verify(path) == 1
    err = capsys.readouterr().err
    assert "d.jsonl:7 (request_id r6): hash mismatch" in err and "d.jsonl:6" in err
    assert "6 records intact" in err


def test_an_edit_is_pinned_to_its_line_with_a_key(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 10, key=KEY)
    edit_line(path, 10, b'"emergency_braking"', b'"normal"')  # the last: no successor
    assert verify(path) == 0  # the chain alone cannot see an edit of its last line
    assert verify(path, "--key-file", key_file(tmp_path)) == 1
    assert "d.jsonl:10 (request_id r9): bad HMAC" in capsys.readouterr().err


def test_a_deleted_record_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 10)
    raw = lines(path)
    path.write_bytes(b"\n".join(raw[:4] + raw[5:]) + b"\n")  # r4 gone
    assert verify(path) == 1
    err = capsys.readouterr().err
    assert "d.jsonl:5 (request_id r5): hash mismatch" in err and "deleted" in err


def test_a_corrupt_line_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 10)
    edit_line(path, 4, b'"request_id"', b'"request_id')
    assert verify(path) == 1
    assert "d.jsonl:4: not a JSON record, and not a torn line" in capsys.readouterr().err


def test_a_record_without_prev_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    path.write_text('{"request_id": "old", "action": "normal"}\n')
    assert verify(path) == 1
    assert "no `prev` field" in capsys.readouterr().err


# -- HMAC -----------------------------------------------------------------------------------

def test_hmac_with_the_right_key_passes_and_a_wrong_one_fails(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 20, key=KEY)
    assert all(b',"hmac":"' in line for line in lines(path))
    assert verify(path, "--key-file", key_file(tmp_path)) == 0
    assert "HMAC verified" in capsys.readouterr().out
    assert verify(path, "--key-file", key_file(tmp_path, b"w" * 32, "wrong.key")) == 1
    assert "d.jsonl:1 (request_id r0): bad HMAC" in capsys.readouterr().err


def test_a_rebuilt_chain_is_caught_with_a_key(tmp_path: Path) -> None:
    """Whoever edits a record and recomputes every `prev` after it, lacking the key."""
    path = tmp_path / "d.jsonl"
    write_log(path, 6, key=KEY)
    records = [json.loads(line) for line in lines(path)]
    records[1]["action"] = "normal"
    forged = tmp_path / "forged.jsonl"
    write_log_records(forged, [{k: v for k, v in r.items() if k not in ("prev", "hmac")}
                               for r in records], key=b"f" * 32)
    assert verify(forged) == 0
    assert verify(forged, "--key-file", key_file(tmp_path)) == 1


def write_log_records(path: Path, records: list[dict], *, key: bytes) -> None:
    log = DecisionLog(path, hmac_key=key)
    try:
        for record in records:
            log.append(record)
    finally:
        log.close()


def test_no_key_configured_no_hmac_field(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    log = open_log(GatewaySettings(log_path=path))
    assert log is not None
    log.append({"request_id": "r0"})
    log.close()
    assert "hmac" not in read_log(path)[0]
    assert verify(path, "--key-file", key_file(tmp_path)) == 1
    assert "no `hmac` field" in capsys.readouterr().err


def test_the_key_file_setting_signs_the_log(tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    key = key_file(tmp_path)
    monkeypatch.setenv("DUAL_AEB_GATEWAY_LOG_HMAC_KEY_FILE", str(key))
    settings = GatewaySettings(log_path=tmp_path / "d.jsonl")
    assert settings.log_hmac_key_file == key
    log = open_log(settings)
    assert log is not None
    log.append({"request_id": "r0"})
    log.close()
    assert verify(tmp_path / "d.jsonl", "--key-file", key) == 0
    monkeypatch.setenv("DUAL_AEB_GATEWAY_LOG_HMAC_KEY_FILE", "")
    assert GatewaySettings().log_hmac_key_file is None


def test_a_short_key_is_refused(tmp_path: Path) -> None:
    short = key_file(tmp_path, b"secret")
    with pytest.raises(ValueError, match="at least 16 bytes"):
        open_log(GatewaySettings(log_path=tmp_path / "d.jsonl", log_hmac_key_file=short))
    write_log(tmp_path / "d.jsonl", 1)
    assert verify(tmp_path / "d.jsonl", "--key-file", short) == 2


def test_a_record_may_not_set_the_chain_fields(tmp_path: Path) -> None:
    log = DecisionLog(tmp_path / "d.jsonl")
    try:
        with pytest.raises(ValueError, match="prev"):
            log.append({"prev": GENESIS})
    finally:
        log.close()


# -- torn lines ----------------------------------------------------------------------------

def test_a_torn_last_line_warns_unless_strict(tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 5)
    with open(path, "ab") as handle:
        handle.write(b'{"request_id": "r5", "act')  # a crash mid-write
    assert verify(path) == 0
    assert "warning: " in (err := capsys.readouterr().err) and "d.jsonl:6: torn last line" in err
    assert verify(path, "--strict") == 1
    assert "d.jsonl:6: torn last line" in capsys.readouterr().err


def test_after_a_torn_line_the_restarted_writer_chains_past_it(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 3, key=KEY)
    with open(path, "ab") as handle:
        handle.write(b'{"request_id": "r3", "act')
    write_log(path, 2, key=KEY)
    raw = lines(path)
    assert raw[3] == b'{"request_id": "r3", "act'  # kept, a line of its own
    assert json.loads(raw[4])["prev"] == line_hash(raw[2])
    assert verify(path, "--key-file", key_file(tmp_path)) == 0
    assert "d.jsonl:4: torn line: the chain resumes past it" in capsys.readouterr().err
    assert verify(path, "--strict") == 1
    assert [r["request_id"] for r in read_log(path)] == ["r0", "r1", "r2", "r0", "r1"]


def test_a_last_record_that_lost_only_its_newline_is_a_record(tmp_path: Path) -> None:
    path = tmp_path / "d.jsonl"
    write_log(path, 3)
    path.write_bytes(path.read_bytes()[:-1])
    write_log(path, 1)
    assert verify_log([path]).records == 4 and verify(path, "--strict") == 0


def test_a_write_cut_short_leaves_a_torn_line_the_chain_resumes_past(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "d.jsonl"
    log = DecisionLog(path)
    real, calls = os.write, []

    def full_disk(fd: int, data: Any) -> int:
        calls.append(len(data))
        if len(calls) > 1:
            raise OSError(28, "No space left on device")
        return real(fd, bytes(data[:10]))

    try:
        log.append({"request_id": "r0"})
        with monkeypatch.context() as patch:
            patch.setattr(os, "write", full_disk)
            with pytest.raises(OSError):
                log.append({"request_id": "r1"})
        log.append({"request_id": "r2"})
    finally:
        log.close()
    assert len(lines(path)) == 3
    assert [r["request_id"] for r in read_log(path)] == ["r0", "r2"]
    assert verify(path) == 0 and verify(path, "--strict") == 1


def test_a_missing_file_is_an_error(tmp_path: Path) -> None:
    assert verify(tmp_path / "absent.jsonl") == 2


# -- ids and verdicts in the records ---------------------------------------------------------

@pytest.mark.parametrize("fast_path", [True, False])
def test_request_ids_are_the_gateways_and_the_clients_is_kept(tmp_path: Path,
                                                              fast_path: bool) -> None:
    path = tmp_path / "d.jsonl"
    app = create_app(GatewaySettings(log_path=path), rule=FakeRule(),
                     local_rule=LocalRuleClient(), mllm=FakeMllm("normal"))
    if not fast_path:
        app.fast_path = None  # type: ignore[attr-defined]
    sent: list[tuple[str | None, dict[str, str]]] = []
    with TestClient(app, base_url="http://127.0.0.1") as client:
        for i in range(4):
            for stream in ("car-a", "car-b"):
                client_id = None if i == 3 else "same-id"
                headers = {} if client_id is None else {"x-request-id": client_id}
                response = client.post("/v1/decide", json=decide_body(stream, i * 0.1, frame=FRAME),
                                       headers=headers)
                assert response.status_code == 200
                sent.append((client_id, dict(response.headers)))
    records = read_log(path)
    ids = [r["request_id"] for r in records]
    assert len(records) == 8 and len(set(ids)) == 8
    assert all(len(rid) == 32 and int(rid, 16) >= 0 for rid in ids)  # uuid4 hex
    for (client_id, headers), record in zip(sent, records, strict=True):
        assert headers["x-decision-id"] == record["request_id"]
        assert headers["x-request-id"] == (client_id or record["request_id"])
        assert record["client_request_id"] == client_id
    assert verify(path) == 0


def test_the_client_request_id_is_capped(tmp_path: Path) -> None:
    path = tmp_path / "d.jsonl"
    app = create_app(GatewaySettings(log_path=path), rule=FakeRule(),
                     local_rule=LocalRuleClient(), mllm=None)
    with TestClient(app, base_url="http://127.0.0.1") as client:
        response = client.post("/v1/decide", json=decide_body("car", 0.0, frame=FRAME),
                               headers={"x-request-id": "x" * 300})
    assert response.headers["x-request-id"] == "x" * 128
    assert read_log(path)[0]["client_request_id"] == "x" * 128


def request(t: float) -> DecideRequest:
    return DecideRequest(stream_id="car", timestamp=t, scene=scene(), frame=FRAME,
                         budget_ms=50.0)


def test_the_record_says_which_verdict_was_used_and_why_not(tmp_path: Path) -> None:
    """A cached verdict the safety floor overrides is logged as cached and unused (before:
    `cached: false`, since the answer's source was the rule), and a stale one is logged at
    all (before: `mllm: null`)."""
    async def body() -> list[dict]:
        path = tmp_path / "d.jsonl"
        rule, mllm = FakeRule(), FakeMllm("normal", p=0.2)
        svc = DecideService(GatewaySettings(log_path=None, hard_brake_floor_s=1.0), rule=rule,
                            local_rule=LocalRuleClient(), mllm=mllm, log=DecisionLog(path))
        outs = [await svc.decide(request(0.0)),  # a call: the fresh verdict decides
                await svc.decide(request(0.2))]  # not due: the cached verdict decides
        mllm.fail = "error"
        rule.decision = rule_decision("emergency_braking", 0.5)  # contact within the floor
        outs.append(await svc.decide(request(0.3)))  # a call fails: the cached verdict
        rule.decision = rule_decision("normal")
        outs.append(await svc.decide(request(4.0)))  # due, fails: the cached one is stale
        await svc.aclose()
        assert [o.source for o in outs] == [Source.MLLM, Source.MLLM_CACHED, Source.RULE,
                                            Source.RULE]
        assert outs[2].action == "emergency_braking" and "safety floor" in outs[2].reason
        return read_log(path)

    records = asyncio.run(body())
    verdicts = [{k: r["mllm"][k] for k in ("cached", "used", "unused_because", "age_s")}
                for r in records]
    assert verdicts == [
        {"cached": False, "used": True, "unused_because": None, "age_s": 0.0},
        {"cached": True, "used": True, "unused_because": None,
         "age_s": 0.2},
        {"cached": True, "used": False, "unused_because": "safety_floor", "age_s": 0.3},
        {"cached": True, "used": False, "unused_because": "stale", "age_s": 4.0},
    ]
    assert records[2]["mllm"]["verdict_action"] == "normal"
    assert records[3]["mllm"]["verdict_action"] is None  # stale: not arbitrated


def test_no_verdict_no_mllm_record(tmp_path: Path) -> None:
    async def body() -> list[dict]:
        path = tmp_path / "d.jsonl"
        svc = DecideService(GatewaySettings(log_path=None), rule=FakeRule(),
                            local_rule=LocalRuleClient(), mllm=None, log=DecisionLog(path))
        await svc.decide(request(0.0), client_request_id="mine")
        await svc.aclose()
        return read_log(path)

    (record,) = asyncio.run(body())
    assert record["mllm"] is None and record["client_request_id"] == "mine"
    assert record["request_id"] != "mine"


EB, NORMAL = Action.EMERGENCY_BRAKING, Action.NORMAL


@pytest.mark.parametrize(("rule", "answer", "p", "verdict", "config", "why", "words"), [
    ("normal", "normal", 0.1, {}, {}, None, "confirms"),
    ("normal", "normal", 0.1, {"age_s": 5.0}, {}, "stale", "stale"),
    (("emergency_braking", 0.5), "normal", 0.1, {}, {"hard_brake_floor_s": 1.0}, "safety_floor",
     "safety floor"),
    ("normal", "emergency_braking", 0.9, {}, {"allow_escalation": False},
     "escalation_disabled", "escalation to emergency_braking disabled"),
    (("early_warning", 2.5), "normal", 0.1, {}, {"allow_deescalation": False},
     "deescalation_disabled", "de-escalation to normal disabled"),
    (("emergency_braking", 2.5), "emergency_braking", 0.2, {}, {}, "split_verdict",
     "disagree"),
    (("emergency_braking", 2.5), "normal", 0.1, {"judged_action": NORMAL}, {},
     "judged_milder_prompt", "judged a normal prompt"),
    (("emergency_braking", 2.5), "normal", 0.1,
     {"judged_action": EB, "judged_agent_id": "ped-1"}, {}, "judged_other_agent",
     "judged ped-1"),
])
def test_the_arbitration_says_why_a_verdict_was_not_used(
        rule: Any, answer: str, p: float, verdict: dict, config: dict, why: str | None,
        words: str) -> None:
    decision = rule_decision(*rule) if isinstance(rule, tuple) else rule_decision(rule)
    given = Verdict(infer_response(answer, p), **{"age_s": 0.2, "cached": True, **verdict})
    settings = ArbitrationConfig(**config)
    final = arbitrate(decision, given, config=settings)
    assert words in final.reason
    assert (final.source is Source.RULE) == (why is not None)
    assert final.unused == why
