"""gateway.http11 against a scripted asyncio server: framing, keep-alive, stale connections."""

from __future__ import annotations

import asyncio

import pytest

from gateway.http11 import Http11Pool, HttpProtocolError


async def serve(answers: list[bytes], *, close_after: int | None = None
                ) -> tuple[asyncio.Server, list[bytes], list[int]]:
    """A server answering each request on a connection with the next scripted answer."""
    requests: list[bytes] = []
    connections: list[int] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(1)
        served = 0
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                length = head.lower().partition(b"content-length: ")[2].split(b"\r\n")[0]
                requests.append(head + await reader.readexactly(int(length or 0)))
                writer.write(answers[min(len(requests), len(answers)) - 1])
                await writer.drain()
                served += 1
                if close_after is not None and served >= close_after:
                    break
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    return server, requests, connections


async def stop(pool: Http11Pool, server: asyncio.Server) -> None:
    await pool.aclose()
    server.close()
    await asyncio.sleep(0.05)  # let the handlers see the clients' EOF and end
    await server.wait_closed()


def url(server: asyncio.Server) -> str:
    return f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}"


OK = b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 7\r\n\r\n{\"a\":1}"


def test_keep_alive_reuses_one_connection() -> None:
    async def body() -> None:
        server, requests, connections = await serve([OK])
        pool = Http11Pool(url(server))
        for _ in range(3):
            assert await pool.post("/v1/assess", b'{"x":1}') == (200, b'{"a":1}')
        assert len(connections) == 1 and len(requests) == 3
        assert requests[0].startswith(b"POST /v1/assess HTTP/1.1\r\n")
        assert requests[0].endswith(b'\r\n\r\n{"x":1}')
        await stop(pool, server)
    asyncio.run(body())


def test_a_get_has_no_body_and_the_answer_keeps_its_headers() -> None:
    async def body() -> None:
        answer = (b"HTTP/1.1 503 Service Unavailable\r\nRetry-After: 1\r\nX-Twice: a\r\n"
                  b"x-twice: b\r\ncontent-length: 2\r\n\r\n{}")
        server, requests, _ = await serve([answer])
        pool = Http11Pool(url(server), headers={"authorization": "Bearer t"})
        got = await pool.request(b"GET", "/readyz")
        assert got.status == 503 and got.body == b"{}"
        assert got.headers["retry-after"] == "1" and got.headers["x-twice"] == "b"
        assert requests[0].startswith(b"GET /readyz HTTP/1.1\r\n")
        assert b"content-length" not in requests[0].lower()
        assert b"content-type" not in requests[0].lower()
        assert b"\r\nauthorization: Bearer t\r\n" in requests[0]
        assert requests[0].endswith(b"\r\n\r\n")
        await stop(pool, server)
    asyncio.run(body())


def test_on_sent_runs_once_while_the_answer_is_awaited() -> None:
    """The caller's work between writing the request and reading the answer: a server that
    answers only once on_sent has run would hang the post if on_sent came after the read."""
    async def body() -> None:
        sent = asyncio.Event()
        calls: list[int] = []

        async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            while True:
                try:
                    head = await reader.readuntil(b"\r\n\r\n")
                except (asyncio.IncompleteReadError, ConnectionError):
                    break
                length = int(head.lower().split(b"content-length: ")[1].split(b"\r\n")[0])
                await reader.readexactly(length)
                await sent.wait()
                sent.clear()
                writer.write(OK)
                await writer.drain()
            writer.close()

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        pool = Http11Pool(url(server))
        for i in range(3):
            answer = await asyncio.wait_for(
                pool.post("/v1/assess", b"{}", on_sent=lambda i=i: (calls.append(i),
                                                                    sent.set())), 5.0)
            assert answer == (200, b'{"a":1}')
        assert calls == [0, 1, 2]
        await stop(pool, server)
    asyncio.run(body())


def test_chunked_and_connection_close() -> None:
    chunked = (b"HTTP/1.1 503 Service Unavailable\r\ntransfer-encoding: chunked\r\n"
               b"connection: close\r\n\r\n4\r\nbusy\r\n3\r\n!!!\r\n0\r\n\r\n")

    async def body() -> None:
        server, _, connections = await serve([chunked])
        pool = Http11Pool(url(server))
        assert await pool.post("/p", b"{}") == (503, b"busy!!!")
        assert await pool.post("/p", b"{}") == (503, b"busy!!!")
        assert len(connections) == 2  # "connection: close" is honoured
        await stop(pool, server)
    asyncio.run(body())


@pytest.mark.parametrize("chunk", [b"zz\r\nbusy\r\n0\r\n\r\n", b"-4\r\nbusy\r\n0\r\n\r\n",
                                   b"\r\nbusy\r\n0\r\n\r\n", b"4\r\nbusyXX0\r\n\r\n",
                                   b"ffffffffffffffffff\r\nbusy\r\n0\r\n\r\n",
                                   b"4" * 70_000 + b"\r\nbusy\r\n0\r\n\r\n"])
def test_a_malformed_chunk_is_a_protocol_error(chunk: bytes) -> None:
    """(it maps to the in-process fallback, never to an exception out of the gateway)"""
    head = b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n"

    async def body() -> None:
        server, _, _ = await serve([head + chunk])
        pool = Http11Pool(url(server))
        with pytest.raises(HttpProtocolError, match="chunk"):
            await pool.post("/p", b"{}")
        await stop(pool, server)
    asyncio.run(body())


def test_a_connection_the_server_closed_while_idle_is_replaced() -> None:
    async def body() -> None:
        server, requests, connections = await serve([OK], close_after=1)
        pool = Http11Pool(url(server))
        assert (await pool.post("/p", b"{}"))[0] == 200
        await asyncio.sleep(0.05)  # the server has closed that connection by now
        assert (await pool.post("/p", b"{}"))[0] == 200
        assert len(connections) == 2 and len(requests) == 2
        await stop(pool, server)
    asyncio.run(body())


def test_a_body_ended_by_the_close_is_read_to_the_end() -> None:
    async def body() -> None:
        server, _, connections = await serve([b"HTTP/1.1 200 OK\r\nconnection: close\r\n\r\n"
                                              b'{"a":1}'], close_after=1)
        pool = Http11Pool(url(server))
        assert await pool.post("/p", b"{}") == (200, b'{"a":1}')
        assert await pool.post("/p", b"{}") == (200, b'{"a":1}')
        assert len(connections) == 2  # not kept
        await stop(pool, server)
    asyncio.run(body())


async def dropping() -> tuple[asyncio.Server, list[bytes]]:
    """A server that answers a connection's first request and drops the connection after
    reading the next one (as a server that crashed on it would)."""
    requests: list[bytes] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await reader.readuntil(b"\r\n\r\n")
            requests.append(head)
            await reader.readexactly(2)
            writer.write(OK)
            await writer.drain()
            requests.append(await reader.readuntil(b"\r\n\r\n"))
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        writer.close()

    return await asyncio.start_server(handle, "127.0.0.1", 0), requests


@pytest.mark.parametrize("retry_stale, sent", [(True, 3), (False, 2)])
def test_a_request_the_reused_connection_lost_is_resent_once_or_never(
        retry_stale: bool, sent: int) -> None:
    """With `retry_stale` the lost request goes once more on a new connection (answered
    there); without, the failure is the caller's and the server saw the request once."""
    async def body() -> None:
        server, requests = await dropping()
        pool = Http11Pool(url(server), retry_stale=retry_stale)
        assert (await pool.post("/p", b"{}"))[0] == 200
        if retry_stale:
            assert (await pool.post("/p", b"{}"))[0] == 200
        else:
            with pytest.raises((ConnectionError, asyncio.IncompleteReadError)):
                await pool.post("/p", b"{}")
        assert len(requests) == sent
        await stop(pool, server)
    asyncio.run(body())


def test_garbage_and_refused() -> None:
    async def body() -> None:
        server, _, _ = await serve([b"SMTP ready\r\n\r\n"])
        address = url(server)
        pool = Http11Pool(address)
        with pytest.raises(HttpProtocolError, match="status line"):
            await pool.post("/p", b"{}")
        await stop(pool, server)
        with pytest.raises(OSError):
            await Http11Pool(address).post("/p", b"{}")
    asyncio.run(body())


def test_only_plain_http() -> None:
    with pytest.raises(ValueError, match="https"):
        Http11Pool("https://rule:8101")
