"""Per-stream state (bounded, LRU, idle expiry, frame window) and the circuit breaker."""

from __future__ import annotations

from gw_helpers import infer_response, rule_decision

from gateway.breaker import BreakerState, CircuitBreaker
from gateway.streams import CachedVerdict, StreamState, StreamTable
from proto import Action


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def table(clock: Clock, **kw: float) -> StreamTable:
    args = {"max_streams": 3, "idle_s": 10.0, "window_frames": 5, "spacing_s": 0.4, **kw}
    return StreamTable(clock=clock, **args)  # type: ignore[arg-type]


def test_lru_bound_and_idle_expiry() -> None:
    clock = Clock()
    streams = table(clock)
    for name in "abc":
        streams.get(name)
    streams.get("a")  # a is now the most recent: b is the least
    streams.get("d")
    assert len(streams) == 3 and "b" not in streams and "a" in streams
    clock.now += 11.0
    streams.get("e")  # every other stream is idle past 10 s
    assert len(streams) == 1 and "e" in streams


def test_the_same_state_comes_back() -> None:
    streams = table(Clock())
    assert streams.get("a") is streams.get("a")


def test_window_subsamples_to_the_span() -> None:
    state = StreamState(window_frames=5, spacing_s=0.4)
    assert state.window() is None
    for i in range(40):  # 20 Hz for 2 s
        state.observe(i * 0.05, f"f{i}")
    frames, end = state.window()  # type: ignore[misc]
    assert len(frames) == 5 and end == 39 * 0.05
    assert frames[-1] == "f39"  # the newest always
    idcs = [int(f[1:]) for f in frames]
    assert idcs == sorted(idcs)
    assert all(b - a >= 7 for a, b in zip(idcs[:-2], idcs[1:-1], strict=True))  # >= 0.36 s
    assert (idcs[-1] - idcs[0]) * 0.05 <= 2.0


def test_window_without_enough_frames_and_single_frame_windows() -> None:
    state = StreamState(window_frames=5, spacing_s=0.4)
    state.observe(0.0, "a")
    state.observe(0.1, None)  # a request without a frame changes nothing
    assert state.window() == (["a"], 0.0)
    state.observe(0.2, "b")
    assert state.window() == (["a", "b"], 0.2)
    one = StreamState(window_frames=1, spacing_s=0.0)
    one.observe(1.0, "x")
    one.observe(1.1, "y")
    assert one.window() == (["y"], 1.1)


def test_time_going_back_starts_a_new_episode() -> None:
    state = StreamState(window_frames=5, spacing_s=0.4)
    state.observe(5.0, "a")
    state.last_call = 5.0
    state.verdict = CachedVerdict(infer_response("normal"), 5.0, Action.NORMAL)
    state.observe(0.0, "b")
    assert state.episode == 1 and state.verdict is None and state.last_call is None
    assert state.window() == (["b"], 0.0)


def test_a_request_behind_by_at_most_the_reorder_window_changes_nothing() -> None:
    state = StreamState(window_frames=5, spacing_s=0.4, reorder_window_s=1.0)
    for i in range(11):  # 0.0 .. 5.0 at 2 Hz
        assert state.observe(i * 0.5, f"f{i}")
    state.last_call = 4.0
    state.verdict = CachedVerdict(infer_response("normal"), 4.0, Action.NORMAL)
    window = state.window()
    assert state.out_of_order(4.0) and not state.out_of_order(5.0)
    assert not state.observe(4.0, "late")  # 1 s behind: late, not a new episode
    assert (state.episode, state.last_timestamp, state.last_call) == (0, 5.0, 4.0)
    assert state.window() == window and state.verdict is not None
    assert state.clock() == 5.0
    assert state.observe(3.9, "b")  # 1.1 s behind: a new episode
    assert state.episode == 1 and state.verdict is None and state.window() == (["b"], 3.9)
    assert state.clock() == 5.0  # the previous episode went further
    assert state.observe(5.2, "c") and state.clock() == 5.2


def test_breaker_opens_half_opens_and_closes() -> None:
    clock = Clock()
    breaker = CircuitBreaker(failures=3, reset_s=5.0, clock=clock)
    for _ in range(2):
        assert breaker.allow()
        breaker.record_failure()
    assert breaker.state is BreakerState.CLOSED
    breaker.record_failure()
    assert breaker.state is BreakerState.OPEN and not breaker.allow()
    clock.now += 5.0
    assert breaker.state is BreakerState.HALF_OPEN
    assert breaker.allow() and not breaker.allow()  # one probe only
    breaker.record_failure()  # the probe failed: open again
    assert breaker.state is BreakerState.OPEN and not breaker.allow()
    clock.now += 5.0
    assert breaker.allow()
    breaker.record_success()
    assert breaker.state is BreakerState.CLOSED and breaker.allow()


def test_breaker_success_resets_the_count_and_release_frees_the_probe() -> None:
    clock = Clock()
    breaker = CircuitBreaker(failures=2, reset_s=1.0, clock=clock)
    breaker.record_failure()
    breaker.record_success()
    breaker.record_failure()
    assert breaker.state is BreakerState.CLOSED
    breaker.record_failure()
    clock.now += 1.0
    assert breaker.allow()
    breaker.release()
    assert breaker.allow()


def test_a_repeated_timestamp_still_sends_the_newest_frame() -> None:
    state = StreamState(window_frames=5, spacing_s=0.4)
    state.observe(1.0, "a")
    state.observe(1.0, "b")
    assert state.window() == (["a", "b"], 1.0)


def test_a_call_asks_about_the_worst_rule_decision_since_the_last_one() -> None:
    state = StreamState(window_frames=5, spacing_s=0.4)
    brake = rule_decision("emergency_braking", 1.9)
    warn, calm = rule_decision("early_warning", 2.1), rule_decision("normal")
    for t, rule in ((0.0, warn), (0.1, brake), (0.2, warn), (0.3, calm)):
        state.note_rule(t, rule)
    assert state.prompt_rule(0.4, calm, span_s=1.6) is brake  # then forgotten: one call
    assert state.prompt_rule(0.5, calm, span_s=1.6) is calm
    state.note_rule(1.0, brake)
    assert state.prompt_rule(2.7, warn, span_s=1.6) is warn  # older than the window
    state.note_rule(3.0, warn)
    assert state.prompt_rule(3.1, brake, span_s=1.6) is brake  # the present is worse
    state.note_rule(4.0, brake)
    state.observe(4.0, None)
    state.observe(0.0, None)  # time went back: a new episode forgets it
    assert state.prompt_rule(0.1, calm, span_s=1.6) is calm
