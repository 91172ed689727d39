"""The stateless half of a decide request: its body validated, the input's digest for the
decision log, and the rule decision. A pure function of the body (and the limits and rule
configuration), so that it can run anywhere: in the event loop, or in a prepare worker
(`gateway.prepare_workers`), which hands the loop a `Prepared` instead of a body to parse,
or for a body that does not validate, the 422's `detail` (`Invalid`): the loop answers it
without parsing the body itself.

    prepared = prepare(body, limits=Limits(), assess=assess, digest=True)   # or Invalid
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

from pydantic import ValidationError

from proto import DecideRequest, Limits, RuleDecision, Scene
from services.common.http import error_detail, validate_body

__all__ = ["MAX_BUDGET_KEYS", "Invalid", "Prepared", "RequestHead", "budget_hint",
           "input_digest", "prepare"]


def _spelled(key: str) -> bytes:
    """A pattern for `key` as a JSON string's content: each character itself or its
    `\\uXXXX` escape (hex digits in either case)."""
    def escape(char: str) -> str:
        digits = "".join(f"[{d.lower()}{d.upper()}]" if d.isalpha() else d
                         for d in f"{ord(char):04x}")
        return f"(?:{re.escape(char)}|\\\\u{digits})"
    return "".join(escape(char) for char in key).encode()


_BUDGET = re.compile(rb'"' + _spelled("budget_ms") + rb'"\s*:\s*(-?[0-9][0-9.eE+-]*)')
_NUMBER = re.compile(rb"-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?")  # JSON's
MAX_BUDGET_KEYS = 8  # `budget_ms` keys `budget_hint` reads at most


class RequestHead(Protocol):
    """What the gateway's stream and MLLM policy read of a request (a `DecideRequest` has
    it, and so has a `Prepared`): everything but the scene."""

    @property
    def stream_id(self) -> str: ...
    @property
    def timestamp(self) -> float: ...
    @property
    def frame(self) -> str | None: ...
    @property
    def budget_ms(self) -> float | None: ...


class Prepared(NamedTuple):
    """A validated request without its scene, with the scene's rule decision."""

    stream_id: str
    timestamp: float  # [s] stream clock
    frame: str | None
    budget_ms: float | None
    rule: RuleDecision
    digest: str | None  # input_digest of the scene and frame (None: not asked for)


class Invalid(NamedTuple):
    """A body that does not validate: the 422's `detail`, naming the fields
    (`services.common.http.error_detail`)."""

    detail: list[dict[str, Any]]


def input_digest(scene_json: bytes, frame: str | None) -> str:
    """SHA-256 of the scene as parsed (its JSON) and the frame, as in the decision log."""
    digest = hashlib.sha256(scene_json)
    if frame is not None:
        digest.update(b"\0")
        digest.update(frame.encode("ascii", "replace"))
    return digest.hexdigest()


def budget_hint(body: bytes, default_ms: float) -> float:
    """[ms] the smallest positive `budget_ms` among the first `MAX_BUDGET_KEYS` a raw body
    names anywhere, however it spells the key (JSON escapes included), else `default_ms`:
    what bounds the wait for its preparation before it is parsed (a key elsewhere in the
    body can only shorten that wait; the parsed `budget_ms` decides everything after). A
    valid body names it once (a repeated key is refused, and so is one in any other
    object), so the scan stops early and a body of a hundred thousand such keys costs the
    loop no more than one."""
    found = itertools.islice(_BUDGET.finditer(body), MAX_BUDGET_KEYS)
    named = [float(m.group(1)) for m in found if _NUMBER.fullmatch(m.group(1))]
    usable = [value for value in named if value > 0 and math.isfinite(value)]
    return min(usable) if usable else default_ms


def prepare(body: bytes, *, limits: Limits, assess: Callable[[Scene], RuleDecision],
            digest: bool) -> Prepared | Invalid:
    """`body` as a `Prepared`, or as `Invalid` when it does not validate as a `DecideRequest`
    under `limits` (a repeated key included), with the answer's detail naming the field."""
    try:
        request = validate_body(body, DecideRequest, limits)
    except ValidationError as exc:
        return Invalid(error_detail(exc))
    hashed = input_digest(request.scene.model_dump_json().encode(), request.frame) \
        if digest else None
    return Prepared(request.stream_id, request.timestamp, request.frame, request.budget_ms,
                    assess(request.scene), hashed)
