"""Clients of the rule and MLLM services, behind two small protocols.

The decide core (`gateway.service`) sees only `RuleClient` and `MllmClient`; the HTTP ones
below pool keep-alive connections (`gateway.http11`, or an `httpx.AsyncClient`), and
`LocalRuleClient` runs the rule library in-process (the simulator's and the fallback's
path). Exceptions:

    UpstreamError                   any failed upstream call
     +-- UpstreamTimeout            no answer within the timeout (or the service's 504)
     +-- UpstreamUnavailable        connection refused / reset, 503: the service is not there
     +-- UpstreamBusy               503 with Retry-After: there, but its queue is full
     +-- UpstreamFailed             any other status, or a body that is not the contract's
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import httpx
from pydantic import ValidationError

from proto import InferRequest, InferResponse, RuleDecision, Scene

from .http11 import Http11Pool, HttpProtocolError, Response

if TYPE_CHECKING:
    from services.rule_aeb.config import RuleConfig

__all__ = [
    "MLLM_CLIENTS",
    "RULE_TRANSPORTS",
    "TRANSPORT_ERRORS",
    "HttpMllmClient",
    "HttpRuleClient",
    "HttpxTransport",
    "LocalRuleClient",
    "MllmClient",
    "RuleClient",
    "RuleTransport",
    "UpstreamBusy",
    "UpstreamError",
    "UpstreamFailed",
    "UpstreamTimeout",
    "UpstreamUnavailable",
    "upstream_error",
]


class UpstreamError(Exception):
    """An upstream call failed; `kind` names how (timeout, unavailable, error)."""

    kind = "error"


class UpstreamTimeout(UpstreamError):
    kind = "timeout"


class UpstreamUnavailable(UpstreamError):
    kind = "unavailable"


class UpstreamBusy(UpstreamError):
    """The upstream is up and overloaded (503 with `Retry-After`): not a failure."""

    kind = "busy"


class UpstreamFailed(UpstreamError):
    kind = "error"


class UpstreamRejected(UpstreamFailed):
    """The upstream answered 4xx: it is healthy and refused this request's input."""

    kind = "rejected"


class RuleClient(Protocol):
    """The rule decision's source."""

    async def assess(self, scene: Scene, *, scene_json: bytes | None = None,
                     timeout_s: float,
                     on_sent: Callable[[], object] | None = None) -> RuleDecision:
        """The rule decision for `scene` (`scene_json`: its JSON, if already serialised),
        returned or raised (an `UpstreamError`; `UpstreamTimeout` when late) within
        `timeout_s`: the decide path sets no timer of its own. `on_sent`, if given, is called
        at most once, when the request is on its way, so that the caller's independent work
        overlaps the service's."""
        ...

    async def aclose(self) -> None: ...


class MllmClient(Protocol):
    """The MLLM's verdicts. `base_url`: where it is served (metrics and logs name the
    replica by it), None for one in process."""

    @property
    def base_url(self) -> str | None: ...

    async def infer(self, request: InferRequest, *, timeout_s: float) -> InferResponse:
        """The MLLM's verdict on a window of frames."""
        ...

    async def warm_up(self) -> None:
        """Open what the first call would otherwise pay for (connections); never raises."""
        ...

    async def aclose(self) -> None: ...


def upstream_error(exc: Exception, what: str) -> UpstreamError:
    """The one error map of every HTTP client here, whichever transport raised `exc`:
    no answer in time -> UpstreamTimeout; the connection refused, reset or closed under the
    request -> UpstreamUnavailable; an answer that is not HTTP as expected, or anything else
    -> UpstreamFailed."""
    if isinstance(exc, UpstreamError):
        return exc
    if isinstance(exc, (TimeoutError, httpx.TimeoutException)):
        return UpstreamTimeout(f"{what}: no answer in time ({type(exc).__name__})")
    if isinstance(exc, HttpProtocolError):
        return UpstreamFailed(f"{what}: {exc}")
    if isinstance(exc, (httpx.TransportError, OSError, asyncio.IncompleteReadError)):
        return UpstreamUnavailable(f"{what}: {type(exc).__name__}: {exc}")
    return UpstreamFailed(f"{what}: {type(exc).__name__}: {exc}")


# what a transport may raise for a failed exchange (mapped by `upstream_error`)
TRANSPORT_ERRORS = (TimeoutError, OSError, asyncio.IncompleteReadError, HttpProtocolError,
                    httpx.HTTPError)


def _check_status(status: int, content: bytes, what: str, *, retry_after: bool = False) -> None:
    if status == 200:
        return
    detail = content[:200].decode("utf-8", "replace")
    if status == 504:
        raise UpstreamTimeout(f"{what}: 504 {detail}")
    if status == 503 and retry_after:
        raise UpstreamBusy(f"{what}: 503 (busy) {detail}")
    if status == 503:
        raise UpstreamUnavailable(f"{what}: 503 {detail}")
    if 400 <= status < 500:
        raise UpstreamRejected(f"{what}: {status} {detail}")
    raise UpstreamFailed(f"{what}: {status} {detail}")


def _rule_decision(content: bytes) -> RuleDecision:
    try:
        return RuleDecision.model_validate_json(content)
    except ValidationError as exc:
        raise UpstreamFailed(f"rule service: answer is not a RuleDecision: {exc}") from exc


def _auth(token: str | None) -> dict[str, str]:
    """The gateway's bearer token, for services that require one (none: no header)."""
    return {"authorization": f"Bearer {token}"} if token else {}


def _headers(token: str | None) -> dict[str, str]:
    """A JSON body, and the token."""
    return {"content-type": "application/json", **_auth(token)}


class RuleTransport(Protocol):
    """What `HttpRuleClient` posts through: `(status, body)` of `POST path`, raising the
    transport's own errors (`TRANSPORT_ERRORS`, mapped by `upstream_error`). `on_sent` is
    called once the request is written (or, where the transport cannot tell, just before)."""

    async def post(self, path: str, body: bytes, *,
                   on_sent: Callable[[], object] | None = None) -> tuple[int, bytes]: ...

    async def aclose(self) -> None: ...


class HttpxTransport:
    """`RuleTransport` on an `httpx.AsyncClient` (also https); `headers` go on every request."""

    def __init__(self, base_url: str, *, max_connections: int = 32,
                 headers: dict[str, str] | None = None,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        self._base = base_url.rstrip("/")
        self._client = httpx.AsyncClient(
            limits=httpx.Limits(max_connections=max_connections,
                                max_keepalive_connections=max_connections),
            transport=transport, headers=headers)

    async def post(self, path: str, body: bytes, *,
                   on_sent: Callable[[], object] | None = None) -> tuple[int, bytes]:
        if on_sent is not None:
            on_sent()  # httpx has no hook for "written"
        response = await self._client.post(self._base + path, content=body, timeout=None)
        return response.status_code, response.content

    async def aclose(self) -> None:
        await self._client.aclose()


RULE_TRANSPORTS = ("fast", "httpx")  # the gateway's `rule_client` choices
MLLM_CLIENTS = ("fast", "httpx")  # the gateway's `mllm_client` choices


class HttpRuleClient:
    """`POST {base_url}/v1/assess` over pooled keep-alive connections, within `timeout_s`.

    `transport`: "fast", `gateway.http11` (the default: about a tenth of httpx's CPU per
    call here, `bench/rule_transports.py`), "httpx" (also https), or any `RuleTransport`. Either
    way the same timeout, status check, error map and parsing."""

    def __init__(self, base_url: str, *, transport: str | RuleTransport = "fast",
                 max_connections: int = 32, token: str | None = None) -> None:
        if transport == "fast":
            self._transport: RuleTransport = Http11Pool(base_url,
                                                        max_connections=max_connections,
                                                        headers=_auth(token))
        elif transport == "httpx":
            self._transport = HttpxTransport(base_url, max_connections=max_connections,
                                             headers=_headers(token))
        elif isinstance(transport, str):
            raise ValueError(f"transport {transport!r}: one of {RULE_TRANSPORTS}")
        else:
            self._transport = transport

    async def assess(self, scene: Scene, *, scene_json: bytes | None = None,
                     timeout_s: float,
                     on_sent: Callable[[], object] | None = None) -> RuleDecision:
        body = scene_json if scene_json is not None else scene.model_dump_json().encode()
        try:
            async with asyncio.timeout(timeout_s):
                status, content = await self._transport.post("/v1/assess", body,
                                                             on_sent=on_sent)
        except TRANSPORT_ERRORS as exc:
            raise upstream_error(exc, "rule service") from exc
        _check_status(status, content, "rule service")
        return _rule_decision(content)

    async def aclose(self) -> None:
        await self._transport.aclose()


class HttpMllmClient:
    """`POST {base_url}/v1/infer`; at most `max_connections` calls at once (one replica).

    `client`: "fast", `gateway.http11` (the default: a call costs the gateway's event loop a
    fraction of httpx's CPU, and a batch's verdicts arrive together), or "httpx" (also
    https; `transport`, an httpx transport, is then used if given). Either way the same
    timeout, status check, error map and parsing."""

    def __init__(self, base_url: str, *, max_connections: int = 8,
                 client: str = "fast", transport: httpx.AsyncBaseTransport | None = None,
                 token: str | None = None) -> None:
        if client not in MLLM_CLIENTS:
            raise ValueError(f"client {client!r}: one of {MLLM_CLIENTS}")
        if transport is not None and client != "httpx":
            raise ValueError("an httpx transport needs client='httpx'")
        self.base_url = base_url.rstrip("/")
        self._pool: Http11Pool | None = None
        self._client: httpx.AsyncClient | None = None
        if client == "fast":
            # no resend on a dropped connection: an MLLM that fails on an input is not
            # given it twice, and the failure reaches its breaker
            self._pool = Http11Pool(self.base_url, max_connections=max_connections,
                                    headers=_auth(token), retry_stale=False)
        else:
            self._client = httpx.AsyncClient(
                limits=httpx.Limits(max_connections=max_connections,
                                    max_keepalive_connections=max_connections),
                transport=transport, headers=_headers(token))

    async def _request(self, method: bytes, path: str, body: bytes | None,
                       timeout_s: float) -> Response:
        if self._pool is not None:
            async with asyncio.timeout(timeout_s):
                return await self._pool.request(method, path, body)
        assert self._client is not None
        response = await self._client.request(method.decode(), self.base_url + path,
                                              content=body, timeout=timeout_s)
        return Response(response.status_code, dict(response.headers), response.content)

    async def warm_up(self, timeout_s: float = 1.0) -> None:
        """`GET /readyz` once: a pooled connection and the client's first-use work (httpx:
        ~0.1 s here) are then not in the first call's latency, which the gateway measures."""
        with contextlib.suppress(*TRANSPORT_ERRORS):
            await self._request(b"GET", "/readyz", None, timeout_s)

    async def infer(self, request: InferRequest, *, timeout_s: float) -> InferResponse:
        try:
            answer = await self._request(b"POST", "/v1/infer",
                                         request.model_dump_json().encode(), timeout_s)
        except TRANSPORT_ERRORS as exc:
            raise upstream_error(exc, "MLLM service") from exc
        _check_status(answer.status, answer.body, "MLLM service",
                      retry_after="retry-after" in answer.headers)
        try:
            return InferResponse.model_validate_json(answer.body)
        except ValidationError as exc:
            raise UpstreamFailed(f"MLLM service: answer is not an InferResponse: {exc}") from exc

    async def aclose(self) -> None:
        if self._pool is not None:
            await self._pool.aclose()
        if self._client is not None:
            await self._client.aclose()


class LocalRuleClient:
    """The rule library in-process: `services.rule_aeb.assess` with `config`, or any
    `assess(scene)` given. The gateway's default reads the core configuration from the same
    environment as the rule service (`DUAL_AEB_RULE_CORE__<FIELD>`), so that its fallback
    decides as the service would."""

    def __init__(self, assess: Callable[[Scene], RuleDecision] | None = None, *,
                 config: RuleConfig | None = None) -> None:
        if assess is None:
            from services.rule_aeb import assess as library_assess

            def assess(scene: Scene) -> RuleDecision:
                return library_assess(scene, config)
        self._assess = assess

    @classmethod
    def from_environment(cls) -> LocalRuleClient:
        from services.rule_aeb.settings import RuleServiceSettings

        return cls(config=RuleServiceSettings().core)

    def assess_now(self, scene: Scene) -> RuleDecision:
        """The decision, computed synchronously (a few hundred microseconds)."""
        return self._assess(scene)

    async def assess(self, scene: Scene, *, scene_json: bytes | None = None,
                     timeout_s: float,
                     on_sent: Callable[[], object] | None = None) -> RuleDecision:
        if on_sent is not None:
            on_sent()
        return self._assess(scene)

    async def aclose(self) -> None:
        return None
