"""Real server processes on loopback for the benchmarks and the live-server tests.

    with serve("rule") as url: ...            # `dual-aeb serve rule` on a free port
    with live(["gateway.fakes", "mllm", "--port", str(port)], port) as proc: ...
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import httpx

__all__ = ["free_port", "live", "serve", "wait_ready"]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_ready(url: str, proc: subprocess.Popen | None = None, timeout_s: float = 30.0,
               path: str = "/readyz") -> None:
    """Poll `url + path` until it answers 200; fail early if `proc` exits."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            stderr = proc.stderr.read().decode(errors="replace")[-2000:] if proc.stderr else ""
            raise RuntimeError(f"{proc.args} exited with {proc.returncode}: {stderr}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url + path, timeout=1.0).status_code == 200:
                return
        time.sleep(0.05)
    raise TimeoutError(f"{url} not ready in {timeout_s} s")


@contextlib.contextmanager
def live(args: list[str], port: int, *, env: dict | None = None,
         timeout_s: float = 30.0) -> Iterator[subprocess.Popen]:
    """`python -m <args>` serving on 127.0.0.1:port, ready, stopped by SIGTERM on exit."""
    proc = subprocess.Popen([sys.executable, "-m", *args],
                            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc, timeout_s)
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()


@contextlib.contextmanager
def serve(*argv: str, timeout_s: float = 60.0) -> Iterator[str]:
    """`dual-aeb serve <argv> --host 127.0.0.1 --port <free>`; yields its base URL."""
    port = free_port()
    with live(["cli.main", "serve", *argv, "--host", "127.0.0.1", "--port", str(port)], port,
              timeout_s=timeout_s):
        yield f"http://127.0.0.1:{port}"
