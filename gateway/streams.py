"""Per-stream state, bounded: at most `max_streams` streams (least recently used evicted), a
stream silent for `idle_s` (wall clock) forgotten, at most `window_frames` frames each.

Frames are subsampled on arrival: a frame is kept when it is at least `spacing_s` (stream
clock) after the last kept one, and the newest frame is always held aside, so that the
MLLM window (`StreamState.window()`) is the last `window_frames - 1` kept frames plus the
newest, oldest first, about `window_span_s` wide. A request whose timestamp is behind the
stream's by at most `reorder_window_s` is out of order (its stream's later request overtook
it in the gateway, or on the network): it changes nothing. One further behind starts a new
episode: the stream's frames, verdict and call times are dropped.
"""

from __future__ import annotations

import asyncio
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from proto import Action, InferResponse, RuleDecision

from .arbitration import SEVERITY

__all__ = ["CachedVerdict", "StreamState", "StreamTable"]

SPACING_TOLERANCE = 0.9  # keep a frame at >= 90 % of the spacing: absorbs timestamp jitter


@dataclass(slots=True)
class CachedVerdict:
    response: InferResponse
    window_end: float  # [s] stream time of the newest frame the MLLM saw
    judged_action: Action  # the rule action in the prompt it answered
    judged_agent_id: str | None = None  # the rule's critical agent in that prompt
    replica: str | None = None  # the MLLM replica that answered (gateway.replicas)


@dataclass(eq=False, slots=True)
class StreamState:
    window_frames: int
    spacing_s: float  # [s]
    reorder_window_s: float = 0.0  # [s] a request behind its clock by at most this is late
    kept: deque[tuple[float, str]] = field(init=False)  # (timestamp [s], base64 frame)
    newest: tuple[float, str] | None = None
    last_timestamp: float | None = None  # [s] stream clock of the latest request
    previous_end: float | None = None  # [s] last_timestamp when the latest episode began
    last_call: float | None = None  # [s] stream clock when the last MLLM call went out
    last_action: Action = Action.NORMAL  # the stream's latest answered (final) action
    worst_rule: tuple[float, RuleDecision] | None = None  # (timestamp, decision) since the
    # last call: the rule's most severe decision (the newest of equals)
    verdict: CachedVerdict | None = None  # the newest
    by_judged: dict[Action, CachedVerdict] = field(default_factory=dict)  # newest per judged
    inflight: asyncio.Task | None = None  # the one MLLM call this stream may have
    # its prompt's action and critical agent, and [s] stream clock of its newest frame
    inflight_judged: tuple[Action, str | None, float] | None = None
    episode: int = 0
    seen_at: float = 0.0  # [s] wall clock (monotonic) of the latest request
    owner: str | None = None  # the authenticated client that created it (None: no auth)

    def __post_init__(self) -> None:
        self.kept = deque(maxlen=self.window_frames)

    def observe(self, timestamp: float, frame: str | None) -> bool:
        """Take a request's timestamp and frame, restarting the episode if time went back by
        more than `reorder_window_s`. False, and nothing taken, for a request out of order."""
        if self.out_of_order(timestamp):
            return False
        if self.last_timestamp is not None and timestamp < self.last_timestamp:
            self.previous_end = self.last_timestamp
            self.kept.clear()
            self.newest = None
            self.last_call = None
            self.verdict = None
            self.by_judged.clear()
            self.last_action = Action.NORMAL
            self.worst_rule = None
            self.episode += 1
        self.last_timestamp = timestamp
        if frame is not None:
            keep = self.keeps(timestamp)
            self.newest = (timestamp, frame)
            if keep:
                self.kept.append(self.newest)
        return True

    def out_of_order(self, timestamp: float) -> bool:
        """Whether a request at `timestamp` is behind the stream's clock, by at most
        `reorder_window_s`: late, not a new episode."""
        return self.last_timestamp is not None \
            and 0 < self.last_timestamp - timestamp <= self.reorder_window_s

    def clock(self) -> float | None:
        """[s] the furthest the stream's clock has gone: its latest timestamp, or its previous
        episode's when that ended later (a late request of it may have begun this one)."""
        if self.previous_end is None or self.last_timestamp is None:
            return self.last_timestamp
        return max(self.last_timestamp, self.previous_end)

    def keeps(self, timestamp: float) -> bool:
        """Whether a frame at `timestamp` would be kept for the window (besides being the
        newest): the first one, and then one every `spacing_s`."""
        return self.window_frames > 1 and (not self.kept or timestamp - self.kept[-1][0]
                                           >= self.spacing_s * SPACING_TOLERANCE)

    def window(self) -> tuple[list[str], float] | None:
        """(frames oldest first, newest frame's timestamp), or None before any frame."""
        if self.newest is None:
            return None
        if self.window_frames == 1:
            return [self.newest[1]], self.newest[0]
        items = list(self.kept)
        if items[-1] is not self.newest:
            items = items[-(self.window_frames - 1):] + [self.newest]
        else:
            items = items[-self.window_frames:]
        return [f for _, f in items], self.newest[0]

    def note_rule(self, timestamp: float, rule: RuleDecision) -> None:
        """Take a request's rule decision into the worst one since the last call."""
        worst = self.worst_rule
        if worst is None or SEVERITY[Action(rule.action)] >= SEVERITY[Action(worst[1].action)]:
            self.worst_rule = (timestamp, rule)

    def prompt_rule(self, timestamp: float, rule: RuleDecision, span_s: float) -> RuleDecision:
        """The rule decision a call at `timestamp` asks the MLLM about: the most severe since
        the last call if it lies inside the window (`span_s`) and is worse than `rule`, else
        `rule`. A brake the rule raised while the previous call ran is then judged by the
        next one, over frames that show it."""
        worst = self.worst_rule
        self.worst_rule = None
        if worst is not None and timestamp - worst[0] <= span_s \
                and SEVERITY[Action(worst[1].action)] > SEVERITY[Action(rule.action)]:
            return worst[1]
        return rule

    def keep_verdict(self, verdict: CachedVerdict) -> None:
        """Hold an answered call's verdict: the newest, and the newest for its judged action."""
        self.verdict = verdict
        self.by_judged[verdict.judged_action] = verdict

    def busy(self) -> bool:
        return self.inflight is not None and not self.inflight.done()


class StreamTable:
    """stream_id -> StreamState, LRU-bounded with idle expiry; not thread-safe (one loop)."""

    def __init__(self, *, max_streams: int, idle_s: float, window_frames: int,
                 spacing_s: float, reorder_window_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._streams: OrderedDict[str, StreamState] = OrderedDict()
        self._max = max_streams
        self._idle_s = idle_s
        self._window_frames = window_frames
        self._spacing_s = spacing_s
        self._reorder_window_s = reorder_window_s
        self._clock = clock
        self._owned: dict[str | None, int] = {}  # owner -> streams held

    def __len__(self) -> int:
        return len(self._streams)

    def __contains__(self, stream_id: object) -> bool:
        return stream_id in self._streams

    def peek(self, stream_id: str) -> StreamState | None:
        """The stream's state if it is held (idle ones expired first, as `get` would),
        without marking it used."""
        self._expire(self._clock())
        return self._streams.get(stream_id)

    def owned_by(self, owner: str | None) -> int:
        """Streams held that `owner` created (idle ones expired first)."""
        self._expire(self._clock())
        return self._owned.get(owner, 0)

    def get(self, stream_id: str, owner: str | None = None) -> StreamState:
        """The stream's state (created for `owner` if new), marked as just used."""
        now = self._clock()
        self._expire(now)
        state = self._streams.get(stream_id)
        if state is None:
            state = StreamState(self._window_frames, self._spacing_s, self._reorder_window_s,
                                owner=owner)
            self._streams[stream_id] = state
            self._owned[owner] = self._owned.get(owner, 0) + 1
            while len(self._streams) > self._max:
                self._drop_oldest()
        else:
            self._streams.move_to_end(stream_id)
        state.seen_at = now
        return state

    def _expire(self, now: float) -> None:
        # ordered by last use, so the idle ones are at the front
        while self._streams:
            oldest = next(iter(self._streams.values()))
            if now - oldest.seen_at <= self._idle_s:
                break
            self._drop_oldest()

    def _drop_oldest(self) -> None:
        _, state = self._streams.popitem(last=False)
        self._owned[state.owner] -= 1
