"""The commands: `build-tiny-model` and `serve mllm` (a real process, default model)."""

import hashlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
from mllm_helpers import make_frames

from cli.main import build_parser, main
from services.mllm_aeb.cli import settings_from_args

ROOT = Path(__file__).parents[2]


def test_every_setting_is_a_flag_and_flags_beat_the_environment(monkeypatch):
    monkeypatch.setenv("DUAL_AEB_MLLM_MAX_BATCH_SIZE", "3")
    monkeypatch.setenv("DUAL_AEB_MLLM_MAX_WAIT_MS", "7")
    args = build_parser().parse_args(["serve", "mllm", "--max-batch-size", "5", "--model", "/m",
                                      "--device", "cpu", "--dtype", "float32", "--port", "9"])
    s = settings_from_args(args)
    assert (s.max_batch_size, s.max_wait_ms, str(s.model), s.port) == (5, 7.0, "/m", 9)


def test_the_cli_imports_no_torch():
    code = ("import sys, cli.main; cli.main.build_parser(); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def _digest(d: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in d.iterdir()}


def test_build_tiny_model_command(tmp_path, tiny_dir):
    assert main(["build-tiny-model", "--out", str(tmp_path / "m")]) == 0
    assert _digest(tmp_path / "m") == _digest(tiny_dir)


def test_serve_mllm_without_model_serves_the_shipped_default(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cache = tmp_path / "cache" / "tiny"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "serve", "mllm", "--port",
                             str(port), "--cache-dir", str(cache), "--max-new-tokens", "4"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        url, deadline = f"http://127.0.0.1:{port}", time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "serve mllm did not become ready"
            assert proc.poll() is None, "serve mllm exited"
            time.sleep(0.2)
        r = httpx.post(f"{url}/v1/infer", timeout=30, json={
            "stream_id": "c", "frames": make_frames(2, 1), "mode": "full"})
        assert r.status_code == 200, r.text
        from services.mllm_aeb.config import EMBEDDED_MODEL_DIR
        shipped = json.loads((EMBEDDED_MODEL_DIR / "dual_aeb.json").read_text())["name"]
        assert r.json()["model"] == shipped == "dual-aeb-default"
        assert not cache.exists()  # the trained model ships: no tiny build
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_package_surface_is_light_and_complete():
    code = ("import sys, services.mllm_aeb as m; "
            "assert 'torch' not in sys.modules, 'torch imported'; "
            "missing = [n for n in m.__all__ if not hasattr(m, n)]; "
            "assert not missing, missing")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
