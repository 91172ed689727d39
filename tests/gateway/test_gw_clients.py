"""The MLLM client's map from HTTP answers to upstream errors, on either client: a busy MLLM
(503 with Retry-After, its queue full) is told apart from an absent one (503 without)."""

from __future__ import annotations

import asyncio
import socket

import httpx
import pytest
from gw_helpers import FRAME

from gateway.clients import (
    HttpMllmClient,
    UpstreamBusy,
    UpstreamFailed,
    UpstreamTimeout,
    UpstreamUnavailable,
)
from proto import Action, Answers, InferRequest, InferResponse, InferTimings


async def _scripted(answer: bytes, requests: list[bytes] | None = None,
                    delays: list[float] | None = None) -> asyncio.Server:
    """A server answering every request on 127.0.0.1 with `answer` (after the next of
    `delays`, if any), each request recorded in `requests` with the number of its
    connection."""
    connections = 0

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        number = connections
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                length = head.lower().partition(b"content-length: ")[2].split(b"\r\n")[0]
                request = head + await reader.readexactly(int(length or 0))
                if requests is not None:
                    requests.append(b"%d " % number + request)
                if delays:
                    await asyncio.sleep(delays.pop(0))
                writer.write(answer)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        writer.close()

    return await asyncio.start_server(handle, "127.0.0.1", 0)


async def _raised(client: HttpMllmClient, timeout_s: float) -> Exception:
    """What `client.infer` raised (it must raise); the client closed."""
    request = InferRequest(stream_id="s", frames=[FRAME], aeb_prompt="")
    try:
        await client.infer(request, timeout_s=timeout_s)
    except Exception as exc:  # noqa: BLE001 - the test inspects it
        return exc
    finally:
        await client.aclose()
    raise AssertionError("no error raised")


def _infer(status: int, headers: dict[str, str], client: str) -> Exception:
    async def go() -> Exception:
        if client == "httpx":
            return await _raised(HttpMllmClient(
                "http://mllm.test", client="httpx", transport=httpx.MockTransport(
                    lambda _: httpx.Response(status, headers=headers, json={"detail": "x"}))),
                1.0)
        head = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        server = await _scripted(f"HTTP/1.1 {status} X\r\n{head}content-type: "
                                 f"application/json\r\ncontent-length: 14\r\n\r\n"
                                 f'{{"detail":"x"}}'.encode())
        try:
            return await _raised(HttpMllmClient(
                f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}"), 1.0)
        finally:
            server.close()

    return asyncio.run(go())


@pytest.mark.parametrize("client", ["fast", "httpx"])
@pytest.mark.parametrize("headers, kind", [({"Retry-After": "1"}, UpstreamBusy),
                                           ({}, UpstreamUnavailable)])
def test_503_busy_or_unavailable(headers: dict[str, str], kind: type, client: str) -> None:
    exc = _infer(503, headers, client)
    assert type(exc) is kind and "503" in str(exc)


@pytest.mark.parametrize("client", ["fast", "httpx"])
def test_an_answer_that_is_not_an_infer_response_fails(client: str) -> None:
    exc = _infer(200, {}, client)
    assert isinstance(exc, UpstreamFailed) and "not an InferResponse" in str(exc)


def test_the_fast_client_maps_a_refused_connection_and_a_timeout() -> None:
    async def go() -> tuple[Exception, Exception]:
        with socket.socket() as unused:  # a port nobody listens on
            unused.bind(("127.0.0.1", 0))
            refused = await _raised(
                HttpMllmClient(f"http://127.0.0.1:{unused.getsockname()[1]}"), 1.0)

        async def mute(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            await reader.read()  # never answers
            writer.close()

        server = await asyncio.start_server(mute, "127.0.0.1", 0)
        timed_out = await _raised(
            HttpMllmClient(f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}"), 0.05)
        server.close()
        return refused, timed_out

    refused, timed_out = asyncio.run(go())
    assert isinstance(refused, UpstreamUnavailable)
    assert isinstance(timed_out, UpstreamTimeout)


def test_the_fast_client_posts_the_window_with_its_token_and_drops_a_late_connection(
) -> None:
    """The request line, one content-type, the bearer token and the body; a call that timed
    out leaves its connection closed, so the next call's answer cannot be the late one."""
    verdict = InferResponse(action=Action.NORMAL, brake_probability=0.1,
                            answers=Answers(decision="Normal."), model="m", batch_size=1,
                            timings_ms=InferTimings(queue=0.0, compute=1.0))
    body = verdict.model_dump_json().encode()

    async def go() -> None:
        requests: list[bytes] = []
        server = await _scripted(b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\n"
                                 b"content-length: %d\r\n\r\n%s" % (len(body), body),
                                 requests, delays=[0.3, 0.0])
        mllm = HttpMllmClient(f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}",
                              token="t0ken")
        request = InferRequest(stream_id="s", frames=[FRAME], aeb_prompt="p")
        with pytest.raises(UpstreamTimeout):
            await mllm.infer(request, timeout_s=0.05)
        assert await mllm.infer(request, timeout_s=2.0) == verdict
        await mllm.aclose()
        server.close()
        assert [r.split(b" ", 1)[0] for r in requests] == [b"1", b"2"]  # a new connection
        head, _, sent = requests[-1].split(b" ", 1)[1].partition(b"\r\n\r\n")
        lines = head.lower().split(b"\r\n")
        assert lines[0] == b"post /v1/infer http/1.1"
        assert lines.count(b"content-type: application/json") == 1
        assert b"authorization: bearer t0ken" in lines
        assert InferRequest.model_validate_json(sent) == request

    asyncio.run(go())


def test_an_httpx_transport_needs_the_httpx_client() -> None:
    with pytest.raises(ValueError, match="client='httpx'"):
        HttpMllmClient("http://mllm.test", transport=httpx.MockTransport(
            lambda _: httpx.Response(200)))
    with pytest.raises(ValueError, match="one of"):
        HttpMllmClient("http://mllm.test", client="aiohttp")


def test_the_mllm_service_says_retry_after_when_its_queue_is_full() -> None:
    from fastapi import FastAPI
    from fastapi.testclient import TestClient
    from prometheus_client import CollectorRegistry

    from services.common.http import install_common
    from services.mllm_aeb.errors import NotReady, QueueFull

    app = FastAPI()
    install_common(app, registry=CollectorRegistry(), ready=lambda: True)

    @app.get("/full")
    async def full() -> None:
        raise QueueFull("64 requests are queued")

    @app.get("/loading")
    async def loading() -> None:
        raise NotReady("loading")

    with TestClient(app) as client:
        busy, absent = client.get("/full"), client.get("/loading")
    assert busy.status_code == 503 and busy.headers["retry-after"] == "1"
    assert absent.status_code == 503 and "retry-after" not in absent.headers
