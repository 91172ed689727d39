"""A minimal keep-alive HTTP/1.1 client on asyncio streams, for the gateway's upstream calls.

Why not a library here: `bench/rule_transports.py` measures the rule call through this pool,
httpx (default and tuned), httpcore and aiohttp; the libraries cost the gateway's process
several times this pool's CPU per call, against a goal of adding at most 1 ms to a direct
rule call. This client does only what the gateway's calls need: plain `http://`, GET or POST
with a body of known length, answers framed by Content-Length or chunked (or ended by the
server closing the connection), a bounded pool of idle connections, and one retry on a fresh
connection when a reused one turns out closed by the server (`retry_stale`: the rule call,
`/v1/assess`, is pure and cheap, so repeating it is safe; the MLLM client turns it off, so an
MLLM that dropped a connection mid-inference is not given the input again and its breaker
sees the failure). A connection whose exchange did not finish cleanly (error, cancellation
by a timeout) is closed, never reused. It is one `RuleTransport` of
`gateway.clients.HttpRuleClient` and the transport of `HttpMllmClient`, beside httpx's
(`rule_client` / `mllm_client = "httpx"`), behind the same timeout and error map
(`upstream_error`).
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from typing import NamedTuple
from urllib.parse import urlsplit

__all__ = ["Http11Pool", "HttpProtocolError", "Response"]

MAX_HEADER_BYTES = 64 * 1024
MAX_BODY_BYTES = 16 * 1024 * 1024


class HttpProtocolError(Exception):
    """The peer's answer is not HTTP/1.1 as expected."""


class Response(NamedTuple):
    """An answer: its status, its headers (names lower-cased, the last of a repeated one) and
    its body."""

    status: int
    headers: dict[str, str]
    body: bytes


class _Conn:
    __slots__ = ("reader", "writer")

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    def usable(self) -> bool:
        return not self.reader.at_eof() and not self.writer.is_closing()

    def close(self) -> None:
        self.writer.close()


class Http11Pool:
    """Requests to one `http://host:port`, at most `max_connections` at once. `retry_stale`:
    a request whose reused connection fails before any answer is sent once more, on a new
    connection (for pure requests only: the server may have received the first); off, that
    failure is the caller's."""

    def __init__(self, base_url: str, *, max_connections: int = 32,
                 headers: dict[str, str] | None = None, retry_stale: bool = True) -> None:
        parts = urlsplit(base_url)
        if parts.scheme != "http" or not parts.hostname:
            raise ValueError(f"{base_url!r}: only http://host[:port] URLs are supported here; "
                             "use rule_client or mllm_client = httpx for https")
        self._host = parts.hostname
        self._port = parts.port or 80
        self._prefix = parts.path.rstrip("/")
        self._host_header = parts.netloc.encode()
        self._extra = b"".join(f"\r\n{k}: {v}".encode("latin-1")
                               for k, v in (headers or {}).items())
        self._idle: deque[_Conn] = deque()
        self._slots = asyncio.Semaphore(max_connections)
        self._max = max_connections
        self._retry_stale = retry_stale

    async def post(self, path: str, body: bytes, content_type: bytes = b"application/json", *,
                   on_sent: Callable[[], object] | None = None) -> tuple[int, bytes]:
        """(status, body) of `POST path`; raises OSError / IncompleteReadError on I/O.

        `on_sent` is called once, right after the request is written and before its answer is
        awaited: the caller's own work then overlaps the server's."""
        answer = await self.request(b"POST", path, body, content_type, on_sent=on_sent)
        return answer.status, answer.body

    async def request(self, method: bytes, path: str, body: bytes | None = None,
                      content_type: bytes = b"application/json", *,
                      on_sent: Callable[[], object] | None = None) -> Response:
        """The `Response` to `method path` (with `body`, if any, as `content_type`); raises
        as `post` does."""
        framing = () if body is None else (b"\r\ncontent-type: ", content_type,
                                           b"\r\ncontent-length: ", str(len(body)).encode())
        head = b"".join((method, b" ", (self._prefix + path).encode(), b" HTTP/1.1\r\nhost: ",
                         self._host_header, self._extra, *framing, b"\r\n\r\n"))
        payload = head if body is None else head + body
        async with self._slots:
            while self._idle:
                conn = self._idle.pop()
                if not conn.usable():
                    conn.close()
                    continue
                try:
                    return await self._exchange(conn, payload, on_sent)
                except (ConnectionError, asyncio.IncompleteReadError):
                    if not self._retry_stale:
                        raise
                    on_sent = None  # the server closed it while idle: once more, on a new
                    break  # connection (the first attempt has called on_sent)
            reader, writer = await asyncio.open_connection(self._host, self._port)
            return await self._exchange(_Conn(reader, writer), payload, on_sent)

    async def _exchange(self, conn: _Conn, payload: bytes,
                        on_sent: Callable[[], object] | None) -> Response:
        done = False
        try:
            conn.writer.write(payload)
            if on_sent is not None:
                on_sent()
            await conn.writer.drain()
            answer, keep_alive = await self._read_response(conn.reader)
            done = keep_alive
            return answer
        finally:
            if done and len(self._idle) < self._max:
                self._idle.append(conn)
            else:
                conn.close()

    @staticmethod
    async def _read_response(reader: asyncio.StreamReader) -> tuple[Response, bool]:
        try:
            raw = await reader.readuntil(b"\r\n\r\n")
        except asyncio.LimitOverrunError as exc:
            raise HttpProtocolError("response head too long") from exc
        if len(raw) > MAX_HEADER_BYTES:
            raise HttpProtocolError("response head too long")
        lines = raw.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ", 2)
        if len(parts) < 2 or not parts[0].startswith("HTTP/1.") or not parts[1].isdigit():
            raise HttpProtocolError(f"bad status line {lines[0][:80]!r}")
        status = int(parts[1])
        headers = {}
        for line in lines[1:]:
            if line:
                name, _, value = line.partition(":")
                headers[name.strip().lower()] = value.strip()
        keep_alive = headers.get("connection", "").lower() != "close" \
            and parts[0] == "HTTP/1.1"
        if "chunked" in headers.get("transfer-encoding", "").lower():
            chunks, size = [], 0
            while True:
                size_line = await _line(reader)
                digits = size_line.split(b";", 1)[0].strip()
                if not digits or digits.strip(b"0123456789abcdefABCDEF") or len(digits) > 16:
                    raise HttpProtocolError(f"bad chunk size line {size_line[:40]!r}")
                n = int(digits, 16)
                if n == 0:
                    while (await _line(reader)) != b"\r\n":
                        pass  # trailers
                    break
                size += n
                if size > MAX_BODY_BYTES:
                    raise HttpProtocolError("response body too large")
                chunks.append(await reader.readexactly(n))
                if await reader.readexactly(2) != b"\r\n":
                    raise HttpProtocolError("chunk not followed by CRLF")
            return Response(status, headers, b"".join(chunks)), keep_alive
        length = headers.get("content-length")
        if length is None or not length.isdigit():
            if status in (204, 304):
                return Response(status, headers, b""), keep_alive
            if keep_alive:
                raise HttpProtocolError("response without content-length")
            return Response(status, headers, await _to_end(reader)), False
        if int(length) > MAX_BODY_BYTES:
            raise HttpProtocolError("response body too large")
        return Response(status, headers, await reader.readexactly(int(length))), keep_alive

    async def aclose(self) -> None:
        while self._idle:
            conn = self._idle.pop()
            conn.close()
            try:
                await conn.writer.wait_closed()
            except (OSError, ConnectionError):
                pass


async def _line(reader: asyncio.StreamReader) -> bytes:
    """A CRLF-ended line of a chunked body (size or trailer)."""
    try:
        return await reader.readuntil(b"\r\n")
    except asyncio.LimitOverrunError as exc:
        raise HttpProtocolError("chunk line too long") from exc


async def _to_end(reader: asyncio.StreamReader) -> bytes:
    """A body the server ends by closing the connection, up to MAX_BODY_BYTES."""
    chunks, size = [], 0
    while chunk := await reader.read(64 * 1024):
        size += len(chunk)
        if size > MAX_BODY_BYTES:
            raise HttpProtocolError("response body too large")
        chunks.append(chunk)
    return b"".join(chunks)
