"""Helpers of the MLLM tests: deterministic frames, a live uvicorn server."""

from __future__ import annotations

import io
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from PIL import Image

from services.mllm_aeb.frames import encode_frame

__all__ = ["jpeg_bytes", "live_server", "make_frames"]


def make_frames(n: int, seed: int, size: int = 48, fmt: str = "PNG") -> list[str]:
    """`n` deterministic noise frames as base64 text."""
    rng = np.random.default_rng(seed)
    return [encode_frame(Image.fromarray(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)),
                         fmt) for _ in range(n)]


def jpeg_bytes(size: int = 16) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (size, size), (200, 10, 10)).save(buf, format="JPEG")
    return buf.getvalue()


@contextmanager
def live_server(app) -> Iterator[str]:
    """Run `app` under uvicorn in a thread on a free port; yields its base URL."""
    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="none",
                                           lifespan="on", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        sock.close()
