"""Connection hygiene (services/common/server.py) against a live uvicorn: idle and half-sent
connections are timed out, the connection cap closes the longest-idle ones instead of
refusing a newcomer, and the request limit counts requests, not sockets."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import pytest

from services.common.asgi import RECEIVED_AT
from services.common.server import ConnectionSettings, RequestLimit, uvicorn_options

REQUEST = b"POST /echo HTTP/1.1\r\nhost: t\r\ncontent-type: application/json\r\n"


async def _app(scope, receive, send) -> None:
    if scope["type"] == "lifespan":
        while True:
            message = await receive()
            await send({"type": message["type"] + ".complete"})
            if message["type"] == "lifespan.shutdown":
                return
    more = True
    while more:
        message = await receive()
        if message["type"] != "http.request":
            return
        more = message.get("more_body", False)
    if scope["path"] == "/slow":
        await asyncio.sleep(0.5)
    if scope["path"] == "/stamp":  # how long before this the protocol began reading it [ms]
        ago = f"{(time.perf_counter() - scope['state'][RECEIVED_AT]) * 1e3:.3f}".encode()
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-length", str(len(ago)).encode())]})
        await send({"type": "http.response.body", "body": ago})
        return
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-length", b"2")]})
    await send({"type": "http.response.body", "body": b"ok"})


@contextmanager
def _server(connections: ConnectionSettings) -> Iterator[int]:
    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(RequestLimit(_app, connections.max_concurrency), log_level="error",
                            access_log=False, lifespan="on", **uvicorn_options(connections))
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.01)
    try:
        yield port
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()


def _connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port))
    s.settimeout(5)
    return s


def _closed_within(s: socket.socket, seconds: float) -> bytes:
    """What the server sent before closing `s`; fails if it is still open after `seconds`."""
    s.settimeout(seconds)
    data = b""
    try:
        while chunk := s.recv(4096):
            data += chunk
    except TimeoutError:
        pytest.fail(f"connection still open after {seconds} s (got {data!r})")
    except ConnectionResetError:
        pass
    return data


FAST = ConnectionSettings(header_timeout_s=0.3, body_timeout_s=0.3, keep_alive_s=0.3)


def test_a_silent_connection_is_closed_after_the_header_timeout() -> None:
    with _server(FAST) as port:
        s = _connect(port)
        t0 = time.monotonic()
        data = _closed_within(s, 3.0)
        assert 0.2 < time.monotonic() - t0 < 2.5
        assert data.startswith(b"HTTP/1.1 408")


def test_half_sent_headers_and_half_sent_bodies_are_closed() -> None:
    with _server(FAST) as port:
        headers = _connect(port)
        headers.sendall(REQUEST)  # no blank line: the headers never end
        body = _connect(port)
        body.sendall(REQUEST + b"content-length: 10\r\n\r\n{\"a\"")
        assert _closed_within(headers, 3.0).startswith(b"HTTP/1.1 408")
        assert _closed_within(body, 3.0).startswith(b"HTTP/1.1 408")


def test_a_slow_dribble_does_not_reset_the_header_timeout() -> None:
    with _server(FAST) as port:
        s = _connect(port)
        t0 = time.monotonic()
        s.sendall(b"POST /echo HTTP/1.1\r\n")
        for _ in range(20):  # one header byte every 50 ms: 1 s in all, past the 0.3 s timeout
            time.sleep(0.05)
            try:
                s.sendall(b"x")
            except OSError:
                break
        _closed_within(s, 3.0)
        assert time.monotonic() - t0 < 1.5


def test_keep_alive_connections_serve_many_requests_then_idle_out() -> None:
    with _server(FAST) as port, httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:
        for _ in range(5):
            assert client.post("/echo", content=b"{}").text == "ok"
            time.sleep(0.1)  # under the keep-alive timeout: the same connection serves
        s = _connect(port)
        s.sendall(REQUEST + b"content-length: 2\r\n\r\n{}")
        assert s.recv(4096).startswith(b"HTTP/1.1 200")
        assert _closed_within(s, 3.0) == b""  # idle after its answer: closed, no 408


def test_each_request_is_stamped_when_its_first_byte_is_read() -> None:
    # headers sent, then the body 0.2 s later: the stamp is the headers', on the request's
    # clock (perf_counter), and each request on a kept-alive connection gets its own
    with _server(FAST) as port:
        s = _connect(port)
        for _ in range(2):
            s.sendall(REQUEST.replace(b"/echo", b"/stamp") + b"content-length: 2\r\n\r\n")
            time.sleep(0.2)
            s.sendall(b"{}")
            answer = s.recv(4096)
            assert answer.startswith(b"HTTP/1.1 200")
            assert 190.0 <= float(answer.split(b"\r\n\r\n", 1)[1]) < 2000.0


def test_at_the_connection_cap_the_longest_idle_go_and_a_newcomer_is_served() -> None:
    limits = ConnectionSettings(max_connections=20, header_timeout_s=30, keep_alive_s=30)
    with _server(limits) as port:
        idle = [_connect(port) for _ in range(40)]
        time.sleep(0.3)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=2.0) as client:
            for _ in range(5):
                assert client.post("/echo", content=b"{}").status_code == 200
        for s in idle:
            s.setblocking(False)
        closed = []
        for i, s in enumerate(idle):
            try:
                closed.append(i) if s.recv(1) == b"" else None
            except BlockingIOError:
                pass
            except ConnectionResetError:
                closed.append(i)
        assert len(closed) >= 20
        assert closed[:20] == list(range(20))  # the oldest first


def test_the_request_limit_counts_requests_not_sockets() -> None:
    limits = ConnectionSettings(max_concurrency=1)
    with _server(limits) as port:
        idle = [_connect(port) for _ in range(5)]  # sockets do not count
        url = f"http://127.0.0.1:{port}"
        assert httpx.post(url + "/echo", content=b"{}").status_code == 200

        async def staggered() -> list[httpx.Response]:
            async with httpx.AsyncClient(base_url=url) as client:
                slow = asyncio.create_task(client.post("/slow", content=b"{}"))
                await asyncio.sleep(0.2)
                fast = await client.post("/echo", content=b"{}")
                return [await slow, fast]

        slow, fast = asyncio.run(staggered())
        assert slow.status_code == 200
        assert fast.status_code == 503 and fast.headers["retry-after"] == "1"
        for s in idle:
            s.close()


def test_a_request_still_sending_its_body_holds_no_place() -> None:
    """With room for one request: one whose body is half-sent does not refuse another; when
    its body completes while another is inside, it is the one refused (503), then."""
    limits = ConnectionSettings(max_concurrency=1, body_timeout_s=30)
    with _server(limits) as port:
        half = _connect(port)
        half.sendall(REQUEST + b"content-length: 4\r\n\r\n{}")  # two bytes of four
        time.sleep(0.1)
        url = f"http://127.0.0.1:{port}"
        assert httpx.post(url + "/echo", content=b"{}").status_code == 200

        async def completed_while_full() -> tuple[httpx.Response, bytes]:
            async with httpx.AsyncClient(base_url=url) as client:
                slow = asyncio.create_task(client.post("/slow", content=b"{}"))
                await asyncio.sleep(0.2)
                half.sendall(b"  ")  # its body complete, with the slow one inside
                answer = await asyncio.to_thread(half.recv, 4096)
                return await slow, answer

        slow, answer = asyncio.run(completed_while_full())
        assert slow.status_code == 200
        assert answer.startswith(b"HTTP/1.1 503") and b"retry-after: 1" in answer.lower()
        half.close()


def test_at_the_connection_cap_a_half_sent_body_is_idle_and_goes_first() -> None:
    """A connection still sending its body holds no request in the application: at the cap
    it is closed like an idle one, the oldest first."""
    limits = ConnectionSettings(max_connections=4, body_timeout_s=30, keep_alive_s=30)
    with _server(limits) as port:
        halves = []
        for _ in range(4):
            s = _connect(port)
            s.sendall(REQUEST + b"content-length: 4\r\n\r\n{}")
            halves.append(s)
            time.sleep(0.05)
        newcomer = _connect(port)
        newcomer.sendall(REQUEST + b"content-length: 2\r\n\r\n{}")
        assert newcomer.recv(4096).startswith(b"HTTP/1.1 200")
        assert _closed_within(halves[0], 3.0) == b""  # closed for the newcomer, no answer
        for s in [newcomer, *halves]:
            s.close()


def test_headers_past_their_cap_are_431_and_closed() -> None:
    """A header that never ends, sent over many reads, is cut off near `max_header_bytes`
    (httptools would buffer it until the header timeout); headers within it are served."""
    limits = ConnectionSettings(max_header_bytes=4096, header_timeout_s=30)
    with _server(limits) as port:
        ok = _connect(port)
        ok.sendall(REQUEST + b"x-pad: " + b"a" * 3000 + b"\r\ncontent-length: 2\r\n\r\n{}")
        assert ok.recv(4096).startswith(b"HTTP/1.1 200")
        ok.close()
        endless = _connect(port)
        endless.sendall(REQUEST + b"x-pad: ")  # the read that begins it: not counted
        for _ in range(5):  # 5 kB more in reads of their own, past the cap after the fifth
            time.sleep(0.05)
            endless.sendall(b"a" * 1024)
        assert _closed_within(endless, 3.0).startswith(b"HTTP/1.1 431")
