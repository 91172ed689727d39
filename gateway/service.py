"""The decide orchestration: rule decision, MLLM policy, budget, arbitration, log, metrics.

    service = DecideService(settings, rule=..., local_rule=LocalRuleClient(), mllm=...)
    response = await service.decide(request)          # proto.DecideRequest -> DecideResponse
    await service.aclose()

One request, against its deadline `received_at + budget_ms - margin_ms`:

1. The rule decision from the rule service, with a timeout of at most `rule_timeout_ms` and
   never past the deadline less `local_rule_reserve_ms`; if the service fails, is late or its
   breaker is open, the rule library decides in-process (`rule_service_unavailable`). With
   prepare workers (`decide_body`), a worker parses the body and decides instead, and the
   rule service is not called.
2. The stream's state takes the frame. The MLLM is wanted when the rule decision is not
   normal or the stream's latest answer was an emergency brake, or when `mllm_interval_s`
   (stream clock) has passed since the stream's last call, and only once the stream has a
   frame. If the stream's one call is in flight, the request joins that one, unless the
   stream holds a fresh verdict (then that verdict applies at once); else a call goes out to
   the MLLM replica with the fewest calls in flight among those whose breaker is closed (or
   half-open, for its probe) and that hold fewer than `mllm_max_inflight` calls
   (`gateway.replicas`); with none, no call: `mllm_saturated` if a healthy replica was full,
   else `mllm_unavailable`. No wait, no queue.
3. The request waits for its call only if the call can plausibly answer before the deadline
   (`gateway.latency`: the recently measured latency of the call's replica, the call's age,
   the oldest call still out on that replica), and then at most until the deadline. An
   answer in time decides (source mllm); otherwise the answer leaves with `mllm_pending`
   (the call goes on to its own `mllm_deadline_ms`, and its verdict is kept for the
   stream's later requests while fresh: source mllm_cached), or with the failure that ended
   the call (`mllm_timeout`, `mllm_error`, `mllm_unavailable`).
4. `gateway.arbitration.arbitrate`, then the decision is logged and counted, then answered.

Time: `clock` (default `time.perf_counter`) stamps receipts and deadlines and drives the stream
table's idle expiry and the breakers; the waits themselves are asyncio's (`asyncio.wait`,
`asyncio.timeout`), on the event loop's time. The two must run together: the real clock with
a real loop in production, or one simulated clock under a loop that jumps to its next timer
(`sim.clock.SimLoop`), where a request's budget and an MLLM call's latency pass in simulated
seconds, identically on any CPU. Stream-clock quantities (interval, freshness, window) come
from the requests' timestamps.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

from pydantic import ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError

from proto import (
    Action,
    DecideRequest,
    DecideResponse,
    DecideTimings,
    FallbackReason,
    InferRequest,
    RuleDecision,
    Scene,
    Source,
)
from services.common.http import Overloaded, ServiceError

from .arbitration import (
    SEVERITY,
    Final,
    Verdict,
    arbitrate_with,
    is_fresh,
    mllm_due,
    verdict_may_move,
)
from .breaker import CircuitBreaker
from .clients import LocalRuleClient, MllmClient, RuleClient, UpstreamError
from .config import GatewaySettings
from .decision_log import DecisionLog
from .latency import LatencyEstimate, worth_waiting
from .loop_share import LoopShare
from .metrics import GatewayMetrics
from .prepare import Invalid, Prepared, RequestHead, budget_hint, input_digest, prepare
from .prepare_workers import Expired, PrepareWorkers, Sent, WorkerGone, WorkersBusy
from .replicas import Replica, ReplicaSet, replica_name
from .streams import CachedVerdict, StreamState, StreamTable

__all__ = ["DecideService", "Decided", "MllmOutcome", "input_digest"]

logger = logging.getLogger("dual_aeb.gateway")

_FALLBACK = {"timeout": FallbackReason.MLLM_TIMEOUT, "error": FallbackReason.MLLM_ERROR,
             "rejected": FallbackReason.MLLM_ERROR, "busy": FallbackReason.MLLM_SATURATED,
             "unavailable": FallbackReason.MLLM_UNAVAILABLE}
MLLM_CLIENT_SLACK_S = 0.25  # [s] past the MLLM's own deadline (it answers 504) we give up


INLINE_DIGEST_BYTES = 64 * 1024  # smaller inputs are hashed inline; larger ones on a thread
LATE_WAKE = 1.5  # a rule timeout read this many times its length late: this process was
# starved of CPU (its timer fired late), which says nothing of the rule service


class Decided(NamedTuple):
    """What `DecideService.decide_deferred` hands back."""

    response: DecideResponse
    count_answer: Callable[[float | None], None]  # counts the answer, given when it was ready
    decision_id: str  # the gateway's own id of this decision: the log's `request_id`


@dataclass(frozen=True, slots=True)
class MllmOutcome:
    """How one MLLM call ended (the background task's result; it never raises)."""

    kind: str  # ok, timeout, error, unavailable
    verdict: CachedVerdict | None
    episode: int
    detail: str = ""
    replica: str | None = None  # the replica that took the call


@dataclass(slots=True)
class _MllmPath:
    verdict: Verdict | None = None
    fallback: FallbackReason | None = None
    call: str = "not_due"  # what this request did: not_due, no_frame, off, sent, joined, ...
    wait: str | None = None  # for a running call: answered, failed, late, skipped, unneeded
    waited_ms: float | None = None
    replica: str | None = None  # where the call this request sent or joined went
    verdict_replica: str | None = None  # the replica whose verdict `verdict` is
    judging: Verdict | None = None  # the newest fresh verdict judging >= the rule's action
    judging_replica: str | None = None


def _cached(verdict: CachedVerdict, timestamp: float) -> Verdict:
    """A held verdict as the arbitration sees it from a request at `timestamp`."""
    return Verdict(verdict.response, timestamp - verdict.window_end, cached=True,
                   judged_action=verdict.judged_action, judged_agent_id=verdict.judged_agent_id)


class DecideService:
    """The gateway's core; owns the streams, breakers, MLLM replicas and background calls.

    `prepare_workers`: with them, bodies go to `decide_body` and the rule service is not
    called (`decide_deferred`'s rule decision is then this loop's rule library's, without a
    fallback reason).

    `mllm`: one MLLM client, a sequence of them (one per replica, named `mllm-0`, `mllm-1`,
    ... in that order), or None (or empty) for the rule path only."""

    def __init__(self, settings: GatewaySettings, *, rule: RuleClient,
                 local_rule: LocalRuleClient,
                 mllm: MllmClient | Sequence[MllmClient] | None,
                 log: DecisionLog | None = None, metrics: GatewayMetrics | None = None,
                 prepare_workers: PrepareWorkers | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.settings = settings
        self.metrics = metrics or GatewayMetrics()
        self._rule = rule
        self._local = local_rule
        self._workers = prepare_workers
        self._loop_share = LoopShare(settings.loop_prepare_share)
        self._log = log
        self._clock = clock
        self._arbitration = settings.arbitration
        self.streams = StreamTable(max_streams=settings.max_streams,
                                   idle_s=settings.stream_idle_s,
                                   window_frames=settings.window_frames,
                                   spacing_s=settings.window_spacing_s,
                                   reorder_window_s=settings.reorder_window_s, clock=clock)
        self.rule_breaker = CircuitBreaker(failures=settings.breaker_failures,
                                           reset_s=settings.breaker_reset_s, clock=clock)
        # (a lone client is an MllmClient: isinstance cannot test for a Protocol)
        clients: list[MllmClient] = list(mllm) if isinstance(mllm, (list, tuple)) \
            else [] if mllm is None else [cast(MllmClient, mllm)]
        self.replicas = ReplicaSet([
            Replica(replica_name(i), client,
                    CircuitBreaker(failures=settings.breaker_failures,
                                   reset_s=settings.breaker_reset_s, clock=clock),
                    LatencyEstimate(window=settings.mllm_latency_window,
                                    quantile=settings.mllm_latency_quantile),
                    url=client.base_url)
            for i, client in enumerate(clients)], max_inflight=settings.mllm_max_inflight)
        # the MLLM calls out, each with the replica it went to (and in its `out`)
        self._calls: dict[asyncio.Task[MllmOutcome], Replica] = {}
        self._hasher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="input-digest")
        # gauges read at scrape time: nothing to set per request
        m = self.metrics
        m.breaker.labels("rule").set_function(lambda: int(self.rule_breaker.state))
        m.streams.set_function(lambda: len(self.streams))
        m.mllm_inflight.set_function(lambda: sum(not t.done() for t in self._calls))
        for replica in self.replicas:
            m.watch_replica(replica)

    # -- the request path ------------------------------------------------------------------

    @property
    def has_prepare_workers(self) -> bool:
        """Whether bodies should go to `decide_body` (see the constructor)."""
        return self._workers is not None

    async def decide(self, request: DecideRequest, *, client_request_id: str | None = None,
                     received_at: float | None = None,
                     client: str | None = None) -> DecideResponse:
        """The decision for one request, within its budget (see the module docstring).
        `client_request_id`: the client's own id (its `X-Request-ID`), logged beside the
        gateway's."""
        decided = await self.decide_deferred(request, client_request_id=client_request_id,
                                             received_at=received_at, client=client)
        decided.count_answer(None)
        return decided.response

    def check_request(self, request: RequestHead, client: str | None) -> None:
        """Refuse what would change a stream that is not the client's own, before any work.

        - 403 when the stream belongs to another client (`client`: the authenticated token's
          name; streams created without authentication belong to no one);
        - 429 when an authenticated client would create a stream beyond its
          `max_streams_per_client` (its own streams expire after `stream_idle_s`), so that no
          client can evict another's from the table;
        - 422 (pydantic's ValidationError naming `timestamp`) when the request steps its
          stream's clock forward by more than `max_timestamp_step_s` from the furthest it
          went (`StreamState.clock`: a late request of the previous episode, decided after
          its successors, may have begun this one): one such request would otherwise make
          every later one look like a new episode. Backward is allowed: out of order within
          `reorder_window_s`, else a new episode."""
        state = self.streams.peek(request.stream_id)
        if state is None:
            if client is not None and self.streams.owned_by(client) \
                    >= self.settings.max_streams_per_client:
                raise ServiceError(f"client {client!r} holds max_streams_per_client "
                                   f"({self.settings.max_streams_per_client}) streams; reuse "
                                   "one, or wait until one is idle for stream_idle_s", 429)
            return
        if state.owner != client:
            raise ServiceError(f"stream_id {request.stream_id!r} belongs to another client",
                               403)
        clock = state.clock()
        if clock is None:
            return
        step = request.timestamp - clock
        if step > self.settings.max_timestamp_step_s:
            raise ValidationError.from_exception_data("DecideRequest", [InitErrorDetails(
                type=PydanticCustomError(
                    "timestamp_step", "steps the stream's clock {step:.3g} s forward, more "
                    "than max_timestamp_step_s ({limit} s)",
                    {"step": step, "limit": self.settings.max_timestamp_step_s}),
                loc=("timestamp",), input=request.timestamp)])

    async def decide_deferred(self, request: DecideRequest, *,
                              client_request_id: str | None = None,
                              received_at: float | None = None,
                              client: str | None = None) -> Decided:
        """`decide`, with its metrics left to the `count` returned, which takes the time
        (this service's clock) the answer was ready to leave: the HTTP path counts once the
        answer has left, timed before it was written (a write that wakes the client may let
        the client run first). The decision is logged before this returns, under a
        `decision_id` of the gateway's own (uuid4 hex: unique whatever clients send)."""
        t0 = self._clock() if received_at is None else received_at
        self.check_request(request, client)
        deadline = self._deadline(t0, self._budget_ms(request))
        scene_json = request.scene.model_dump_json().encode()
        digest: Future[str] | str | None = None
        if self._log is not None and request.frame is not None \
                and len(request.frame) > INLINE_DIGEST_BYTES:
            digest = self._hasher.submit(input_digest, scene_json, request.frame)  # GIL freed

        def hash_input() -> None:  # while the rule service computes, if its client lets us
            nonlocal digest
            if digest is None and self._log is not None:
                digest = input_digest(scene_json, request.frame)

        rule, rule_ms, rule_fallback = await self._rule_decision(request.scene, scene_json,
                                                                 deadline, hash_input)
        hash_input()  # (if the rule call did not)
        return await self._decide(request, rule, rule_ms, rule_fallback,
                                  digest if digest is None or isinstance(digest, str)
                                  else digest.result(), t0, client_request_id, client,
                                  in_process=rule_fallback is not None
                                  or self._workers is not None)

    async def decide_body(self, body: bytes, *, client_request_id: str | None = None,
                          received_at: float | None = None,
                          client: str | None = None) -> Decided | Invalid:
        """`decide_deferred` for a body not yet parsed, with prepare workers
        (`gateway.prepare_workers`; this service must have them): `Invalid` when the body
        does not validate (the caller answers its 422 detail, naming the field: this loop
        never parses it), ValidationError / ServiceError as `check_request` raises,
        `Overloaded` when it could not be prepared in its budget.

        A worker parses the body and makes the rule decision, waited for at most until the
        deadline less `local_rule_reserve_ms` and less what preparing a body costs here (the
        workers' estimate), under the budget the body names, read before it is parsed
        (`gateway.prepare.budget_hint`). When every worker is busy (`busy`) this loop does it
        itself, a share of the work, the same library on the same settings, with no fallback
        reason; when no worker is running, one fails, none answers in time or the budget
        leaves no time to wait for one (`no_time`), it does so as a fallback
        (`rule_service_unavailable`). Except when this loop has spent `loop_prepare_share` of
        its recent time preparing: then a body that was busy, timed out or had no time to
        wait waits at the quickest worker, behind what it holds, until its deadline (`queued`;
        one that timed out keeps its place at its worker unless the worker has skipped it),
        and is shed if none answers by then (`shed`: `Overloaded`, and the worker skips it):
        this loop stays free for every other answer, and no CPU goes to an answer that would
        leave after its budget."""
        workers = self._workers
        assert workers is not None, "decide_body needs prepare workers"
        t0 = self._clock() if received_at is None else received_at
        s = self.settings
        t = self._clock()
        deadline = self._deadline(t0, budget_hint(body, s.budget_ms))
        timeout = deadline - t - s.local_rule_reserve_ms / 1e3 - workers.cost_s()
        outcome, prepared, sent = "no_time", None, None
        try:
            if timeout > 0:
                outcome, prepared, sent = await self._from_workers(body, timeout)
            if outcome in ("busy", "timeout", "no_time") and workers.running \
                    and self._loop_share.over(self._clock()):
                # this loop has prepared its share: the body waits at a worker until its
                # deadline (the copy a worker holds, if it still may answer it, else a new one)
                left = deadline - self._clock()
                if left > 0:
                    outcome, prepared, sent = await self._from_workers(
                        body, left, queue=True, sent=sent if outcome == "timeout" else None)
                if outcome != "ok":
                    self.metrics.rule_call("shed").inc()
                    raise Overloaded("overloaded: no rule decision could be made within the "
                                     "budget; this request was shed")
                outcome = "queued"
        finally:
            if sent is not None:
                sent.drop()
        if outcome not in ("ok", "queued"):  # this loop prepares it
            started = self._clock()
            prepared = prepare(body, limits=s.limits, assess=self._local.assess_now,
                               digest=self._log is not None)
            done = self._clock()
            self._loop_share.spent(done - started, done)
        if isinstance(prepared, Invalid):
            return prepared
        assert prepared is not None
        self.metrics.rule_call(outcome).inc()
        self.check_request(prepared, client)
        fallback = None if outcome in ("ok", "queued", "busy") \
            else FallbackReason.RULE_SERVICE_UNAVAILABLE
        return await self._decide(prepared, prepared.rule, (self._clock() - t) * 1e3, fallback,
                                  prepared.digest, t0, client_request_id, client,
                                  in_process=outcome not in ("ok", "queued"))

    async def _from_workers(self, body: bytes, timeout_s: float, *, queue: bool = False,
                            sent: Sent | None = None
                            ) -> tuple[str, Prepared | Invalid | None, Sent | None]:
        """(outcome, prepared, the body's copy at a worker if it timed out there) of a wait of
        `timeout_s` for a worker's answer: ok, error, busy or timeout. `sent`: a copy sent
        before, waited for again; if its worker skipped it meanwhile, a new one is sent (with
        `queue`: behind whatever the workers hold)."""
        workers = self._workers
        assert workers is not None
        until = self._clock() + timeout_s
        try:
            if sent is not None and sent.pending:
                try:
                    return "ok", await sent.answer(timeout_s), None
                except Expired:
                    timeout_s = until - self._clock()
            sent = workers.send(body, timeout_s=timeout_s, queue=queue)
            return "ok", await sent.answer(timeout_s), None
        except WorkerGone:
            return "error", None, None
        except WorkersBusy:
            return "busy", None, None
        except Expired:
            return "timeout", None, None
        except TimeoutError:
            return "timeout", None, sent
        except asyncio.CancelledError:  # (the request is gone: so is its copy's answer)
            if sent is not None:
                sent.drop()
            raise

    def _deadline(self, t0: float, budget_ms: float) -> float:
        """[s] when an answer received at `t0` with `budget_ms` must leave: less the margin."""
        return t0 + (budget_ms - self.settings.margin_ms) / 1e3

    def _budget_ms(self, request: RequestHead) -> float:
        return request.budget_ms if request.budget_ms is not None else self.settings.budget_ms

    async def _decide(self, request: RequestHead, rule: RuleDecision, rule_ms: float,
                      rule_fallback: FallbackReason | None, digest: str | None, t0: float,
                      client_request_id: str | None, client: str | None, *,
                      in_process: bool = False) -> Decided:
        """Everything after the rule decision: stream state, MLLM path, arbitration, log.
        `in_process`: the rule decision was made in this loop."""
        decision_id = uuid.uuid4().hex
        budget_ms = self._budget_ms(request)
        deadline = self._deadline(t0, budget_ms)
        state = self.streams.get(request.stream_id, owner=client)
        in_order = state.observe(request.timestamp, request.frame)
        if in_order:
            state.note_rule(request.timestamp, rule)
        path = await self._mllm_path(state, request, rule, deadline, in_order=in_order)
        final, considered = arbitrate_with(rule, path.verdict, path.judging,
                                           config=self._arbitration)
        if considered is not path.verdict:
            path.verdict, path.verdict_replica = considered, path.judging_replica
        if in_order:  # (a late request's answer is not the stream's latest)
            state.last_action = final.action

        verdict = path.verdict if final.verdict_fresh else None
        fallback = rule_fallback or path.fallback
        total_ms = (self._clock() - t0) * 1e3
        response = DecideResponse(
            action=final.action, brake=final.brake, brake_signal=final.brake_signal,
            source=final.source, fallback_reason=fallback, rule=rule,
            mllm=verdict.response if verdict else None,
            mllm_age_s=round(verdict.age_s, 6) if verdict else None,
            timings_ms=DecideTimings(rule=round(rule_ms, 3),
                                     mllm=None if path.waited_ms is None
                                     else round(path.waited_ms, 3),
                                     total=round(total_ms, 3)),
            reason=final.reason)
        if self._log is not None:
            assert digest is not None
            record = self._record(request, response, decision_id, client_request_id,
                                  digest, budget_ms, in_process, path, final)
            try:
                self._log.append(record)
            except OSError as exc:  # a full disk must not withhold a braking decision
                self.metrics.log_errors.inc()
                logger.error("decision log write failed (%s): %s", exc, record)
        return Decided(response, functools.partial(self._count, response, budget_ms, t0,
                                                   path.wait), decision_id)

    async def _rule_decision(self, scene: Scene, scene_json: bytes, deadline: float,
                             on_sent: Callable[[], None]
                             ) -> tuple[RuleDecision, float, FallbackReason | None]:
        s = self.settings
        t = self._clock()
        if self._workers is not None:  # the route's body (see decide_body): this loop's
            self.metrics.rule_call("in_loop").inc()
            decision = self._local.assess_now(scene)
            return decision, (self._clock() - t) * 1e3, None
        timeout = min(s.rule_timeout_ms, (deadline - t) * 1e3 - s.local_rule_reserve_ms) / 1e3
        if timeout <= 0:
            outcome = "no_time"
        elif not self.rule_breaker.allow():
            outcome = "breaker_open"
        else:
            try:
                decision = await self._rule.assess(scene, scene_json=scene_json,
                                                   timeout_s=timeout, on_sent=on_sent)
            except (UpstreamError, TimeoutError) as exc:
                outcome = exc.kind if isinstance(exc, UpstreamError) else "timeout"
                if outcome == "timeout" and (timeout < s.rule_timeout_ms / 1e3
                                             or self._clock() - t > LATE_WAKE * timeout):
                    # the budget was short, or this process woke long after its own timer
                    # (a starved CPU): neither says the rule service is sick
                    self.rule_breaker.release()
                else:
                    self.rule_breaker.record_failure()
            else:
                self.rule_breaker.record_success()
                self.metrics.rule_call("ok").inc()
                return decision, (self._clock() - t) * 1e3, None
        self.metrics.rule_call(outcome).inc()
        decision = self._local.assess_now(scene)
        return decision, (self._clock() - t) * 1e3, FallbackReason.RULE_SERVICE_UNAVAILABLE

    def wants_frame(self, request: DecideRequest, rule: RuleDecision) -> bool:
        """Whether `request` (given without a frame) would use one: a frame the stream keeps
        for its MLLM window, or the newest frame of a call it may send (the MLLM due after
        `rule`, the request's rule decision). A client that pays to make frames (the
        simulator renders them) may send only these: the windows are those it would get
        sending a frame every time."""
        if not self.replicas:
            return False
        state = self.streams.peek(request.stream_id)
        if state is not None and state.out_of_order(request.timestamp):
            return False  # a late request: its stream's window has moved past it
        if state is None or (state.last_timestamp is not None
                             and request.timestamp < state.last_timestamp):
            return True  # a new stream or episode: its first frame
        return state.keeps(request.timestamp) or self._wanted(state, request.timestamp, rule)

    def _wanted(self, state: StreamState, timestamp: float, rule: RuleDecision) -> bool:
        """The MLLM policy (`mllm_due`), also due while the stream's latest answer was an
        emergency brake: a brake a verdict holds where the rules see none is asked about
        again at once, so it lasts only while the MLLM still sees its cause."""
        action = (Action.EMERGENCY_BRAKING if state.last_action is Action.EMERGENCY_BRAKING
                  else Action(rule.action))
        return mllm_due(action, state.last_call, timestamp, self.settings.mllm_interval_s)

    def _fresh(self, verdict: CachedVerdict | None, timestamp: float) -> bool:
        return verdict is not None and is_fresh(timestamp - verdict.window_end,
                                                self._arbitration)

    async def _mllm_path(self, state: StreamState, request: RequestHead, rule: RuleDecision,
                         deadline: float, *, in_order: bool = True) -> _MllmPath:
        """The MLLM's part in a request: the call it sends or joins, if any, and the verdict
        the arbitration gets. A request out of order (`in_order` false) calls nothing: the
        stream's window and calls have moved on past it, and only a verdict over frames no
        newer than it is fresh for it."""
        path = _MllmPath()
        task: asyncio.Task[MllmOutcome] | None = None
        if not self.replicas:
            path.call = "off"
        elif not in_order:
            path.call = "out_of_order"
            if self._wanted(state, request.timestamp, rule):
                path.fallback = FallbackReason.OUT_OF_ORDER
        elif not self._wanted(state, request.timestamp, rule):
            path.call = "not_due"
        elif state.busy():
            if self._fresh(state.verdict, request.timestamp):
                path.call = "in_flight"  # the fresh verdict stands while the next is computed
            else:
                assert state.inflight is not None  # busy()
                task, path.call = state.inflight, "joined"
                joined = self._calls.get(task)
                path.replica = joined.name if joined is not None else None
        elif (window := state.window()) is None:
            path.call = "no_frame"
        else:
            replica, refusal = self.replicas.choose()
            if replica is None:
                if refusal == "saturated":
                    path.call, path.fallback = "saturated", FallbackReason.MLLM_SATURATED
                else:
                    path.call, path.fallback = "breaker_open", FallbackReason.MLLM_UNAVAILABLE
                self.metrics.mllm_call(path.call).inc()
            else:
                try:
                    task = self._launch(replica, state, request, rule, *window)
                    path.call, path.replica = "sent", replica.name
                except ValidationError:  # e.g. a prompt over the MLLM's caps: ours, no call
                    replica.breaker.release()
                    path.call, path.fallback = "invalid_request", FallbackReason.MLLM_ERROR
                    self.metrics.mllm_call("error").inc()

        if task is not None:
            if not task.done() and not self._may_pay(state, request.timestamp, rule):
                # its verdict, whatever it says, leaves this answer's action the rule's
                path.wait, path.fallback = "unneeded", FallbackReason.MLLM_PENDING
            else:
                await self._await_call(task, deadline, path)
            if task.done():
                outcome = task.result()
                if outcome.kind == "ok" and outcome.episode == state.episode:
                    fresh = outcome.verdict
                    assert fresh is not None
                    path.verdict = Verdict(fresh.response, request.timestamp - fresh.window_end,
                                           cached=False, judged_action=fresh.judged_action,
                                           judged_agent_id=fresh.judged_agent_id)
                    path.verdict_replica = fresh.replica
                    self._judging(state, request.timestamp, rule, fresh, path)
                    return path
                if outcome.kind != "ok":
                    path.fallback = _FALLBACK[outcome.kind]
        cached = state.verdict
        if cached is not None:
            path.verdict = _cached(cached, request.timestamp)
            path.verdict_replica = cached.replica
        self._judging(state, request.timestamp, rule, cached, path)
        return path

    def _judging(self, state: StreamState, timestamp: float, rule: RuleDecision,
                 used: CachedVerdict | None, path: _MllmPath) -> None:
        """Set `path.judging`: the stream's newest fresh verdict (other than `used`) that
        answered a prompt with at least the rule's action (`arbitrate_with`)."""
        floor = SEVERITY[Action(rule.action)]
        held = [v for a, v in state.by_judged.items()
                if SEVERITY[a] >= floor and v is not used and self._fresh(v, timestamp)]
        if held:
            newest = max(held, key=lambda v: v.window_end)
            path.judging, path.judging_replica = _cached(newest, timestamp), newest.replica

    def _may_pay(self, state: StreamState, timestamp: float, rule: RuleDecision) -> bool:
        """Whether the stream's running call could change the answer of a request at
        `timestamp`: its verdict would be fresh for it (the call's frames are no older than
        `mllm_fresh_s`), and some verdict on its prompt could move the rule's action
        (`verdict_may_move`)."""
        if state.inflight_judged is None:
            return True
        action, agent, window_end = state.inflight_judged
        return is_fresh(timestamp - window_end, self._arbitration) \
            and verdict_may_move(rule, action, agent, config=self._arbitration)

    def worth_waiting(self, task: asyncio.Task[MllmOutcome], left_s: float) -> bool:
        """Whether a request with `left_s` [s] left should wait for the running call `task`
        (`gateway.latency.worth_waiting`, on the measurements of the call's replica)."""
        replica = self._calls.get(task)
        if replica is None:  # ended: its answer is in
            return left_s > 0
        now = self._clock()
        oldest = min((sent for t, sent in replica.out.items()
                      if not cast(asyncio.Task, t).done()), default=now)
        return worth_waiting(replica.latency, age_s=now - replica.out.get(task, now),
                             oldest_out_s=now - oldest, left_s=left_s)

    async def _await_call(self, task: asyncio.Task[MllmOutcome], deadline: float,
                          path: _MllmPath) -> None:
        """Wait for `task` until `deadline` if it can plausibly answer by then (else not at
        all: `mllm_pending`); `path.wait` says what came of it."""
        if not task.done():
            t = self._clock()
            if not self.worth_waiting(task, deadline - t):  # also when no time is left
                path.wait, path.fallback = "skipped", FallbackReason.MLLM_PENDING
                return
            await asyncio.wait((task,), timeout=deadline - t)
            path.waited_ms = (self._clock() - t) * 1e3
            if not task.done():
                path.wait, path.fallback = "late", FallbackReason.MLLM_PENDING
                return
        path.wait = "answered" if task.result().kind == "ok" else "failed"

    # -- the background MLLM call ----------------------------------------------------------

    def _launch(self, replica: Replica, state: StreamState, request: RequestHead,
                rule: RuleDecision, frames: list[str], window_end: float
                ) -> asyncio.Task[MllmOutcome]:
        state.last_call = request.timestamp
        asked = state.prompt_rule(request.timestamp, rule, self.settings.window_span_s)
        infer = InferRequest(stream_id=request.stream_id, frames=frames,
                             aeb_prompt=asked.aeb_prompt, mode=self.settings.mllm_mode,
                             deadline_ms=self.settings.mllm_deadline_ms)
        sent_at = self._clock()
        task = asyncio.create_task(self._call_mllm(replica, state, infer, window_end,
                                                   Action(asked.action), asked.critical_agent_id,
                                                   state.episode, sent_at))
        state.inflight = task
        state.inflight_judged = (Action(asked.action), asked.critical_agent_id, window_end)
        self._calls[task] = replica
        replica.sent(task, at=sent_at)
        task.add_done_callback(self._call_done)
        return task

    def _call_done(self, task: asyncio.Task[MllmOutcome]) -> None:
        replica = self._calls.pop(task, None)
        if replica is not None:
            replica.ended(task)

    async def _call_mllm(self, replica: Replica, state: StreamState, infer: InferRequest,
                         window_end: float, judged: Action, judged_agent: str | None,
                         episode: int, sent_at: float) -> MllmOutcome:
        limit_s = infer.deadline_ms / 1e3 + MLLM_CLIENT_SLACK_S if infer.deadline_ms else 60.0
        m, name = self.metrics, replica.name
        try:
            async with asyncio.timeout(limit_s):
                response = await replica.client.infer(infer, timeout_s=limit_s)
        except asyncio.CancelledError:
            replica.breaker.release()
            raise
        except (UpstreamError, TimeoutError) as exc:
            kind = exc.kind if isinstance(exc, UpstreamError) else "timeout"
            if kind == "rejected":  # a 4xx: the MLLM is healthy, this input was not
                replica.breaker.record_success()
            elif kind == "busy":  # its queue is full: overload, not failure
                replica.breaker.release()
            else:
                replica.breaker.record_failure()
            if kind == "timeout":  # it ran this long without an answer
                replica.latency.unanswered(self._clock() - sent_at)
            m.mllm_call(kind).inc()
            m.replica_call(name, kind).inc()
            return MllmOutcome(kind, None, episode, str(exc), name)
        except Exception as exc:  # a bug in a client must not kill the loop's task set
            replica.breaker.record_failure()
            m.mllm_call("error").inc()
            m.replica_call(name, "error").inc()
            return MllmOutcome("error", None, episode, f"{type(exc).__name__}: {exc}", name)
        latency_s = self._clock() - sent_at
        replica.latency.answered(latency_s)
        replica.breaker.record_success()
        m.mllm_call("ok").inc()
        m.replica_call(name, "ok").inc()
        m.mllm_call_seconds(name).observe(latency_s)
        verdict = CachedVerdict(response, window_end, judged, judged_agent, name)
        if state.episode == episode:
            state.keep_verdict(verdict)
        return MllmOutcome("ok", verdict, episode, replica=name)

    # -- bookkeeping -----------------------------------------------------------------------

    def _record(self, request: RequestHead, response: DecideResponse, decision_id: str,
                client_request_id: str | None, digest: str, budget_ms: float,
                rule_local: bool, path: _MllmPath, final: Final) -> dict[str, Any]:
        rule = response.rule
        return {
            "request_id": decision_id,
            "client_request_id": client_request_id,
            "time": time.time(),
            "stream_id": request.stream_id,
            "timestamp": request.timestamp,
            "budget_ms": budget_ms,
            "input_sha256": digest,
            "rule": {"action": rule.action, "ttc": rule.time_to_collision,
                     "agent": rule.critical_agent_id, "rule": rule.reason.rule,
                     "in_process": rule_local},
            "mllm": self._verdict_record(rule, path, final),
            "mllm_call": path.call,
            "mllm_replica": path.replica,
            "mllm_wait": path.wait,
            "action": response.action,
            "brake": response.brake,
            "brake_signal": response.brake_signal,
            "source": response.source,
            "fallback_reason": response.fallback_reason,
            "reason": response.reason,
            "rule_ms": response.timings_ms.rule,
            "mllm_ms": response.timings_ms.mllm,
            "total_ms": response.timings_ms.total,
        }

    def _verdict_record(self, rule: RuleDecision, path: _MllmPath,
                        final: Final) -> dict[str, Any] | None:
        """The log's account of the verdict the arbitration was given (None: none was): what
        it said, whose it is, whether this request's call (`cached` false) or an earlier
        one's gave it, its age, and whether it decided (`used`) or why not
        (`unused_because`)."""
        verdict = path.verdict
        if verdict is None:
            return None
        mllm = verdict.response
        return {
            "action": mllm.action, "brake_probability": mllm.brake_probability,
            "model": mllm.model, "age_s": round(verdict.age_s, 6), "cached": verdict.cached,
            "used": final.source is not Source.RULE,
            "unused_because": final.unused,
            "verdict_action": final.verdict_action, "basis": final.basis,
            "replica": path.verdict_replica}

    def _count(self, response: DecideResponse, budget_ms: float, t0: float, wait: str | None,
               done_at: float | None = None) -> None:
        """Count one answer; `done_at`: when it was ready to leave (default: now)."""
        m = self.metrics
        elapsed = (self._clock() if done_at is None else done_at) - t0
        m.latency.observe(elapsed)
        m.decision(response.action, response.source).inc()
        if response.fallback_reason is not None:
            m.fallback(response.fallback_reason).inc()
        if wait is not None:
            m.mllm_wait(wait).inc()
        if elapsed * 1e3 > budget_ms:
            m.over_budget.inc()

    def health(self) -> dict[str, Any]:
        """What the gateway's /readyz body says beyond "ready": each upstream's breaker
        state (closed: calls go; open: failing, not called; half_open: one trial allowed),
        and `degraded` when the rule service or any MLLM replica is not closed (decisions
        still come, from the in-process rule or without the slow path). With prepare workers,
        `prepare_workers` (running of configured) stands for the rule service, degraded when
        one is down."""
        upstreams = {} if self._workers is not None \
            else {"rule": self.rule_breaker.state.name.lower()}
        upstreams.update({r.name: r.breaker.state.name.lower() for r in self.replicas})
        degraded = any(state != "closed" for state in upstreams.values())
        health: dict[str, Any] = {"upstreams": upstreams}
        if self._workers is not None:
            running = self._workers.running
            health["prepare_workers"] = {"running": running, "configured": len(self._workers)}
            degraded = degraded or running < len(self._workers)
        return {"status": "degraded" if degraded else "ready", **health}

    # -- lifecycle ---------------------------------------------------------------------------

    async def warm_up(self, scene: Scene, *, rule_calls: int = 3) -> None:
        """Run the in-process rule once and open pooled connections to the rule service (and
        the MLLM's, if its client can), so that the first requests and the first measured
        MLLM call do not pay for cold paths (failures here count for nothing). With prepare
        workers, start them instead of calling the rule service."""
        self._local.assess_now(scene)
        await asyncio.gather(*(replica.client.warm_up() for replica in self.replicas))
        if self._workers is not None:
            await self._workers.start(DecideRequest(stream_id="warm-up", timestamp=0.0,
                                                    scene=scene).model_dump_json().encode())
            return
        scene_json = scene.model_dump_json().encode()
        for _ in range(rule_calls):
            try:
                await self._rule.assess(scene, scene_json=scene_json, timeout_s=1.0)
            except UpstreamError:
                break

    async def aclose(self) -> None:
        tasks = list(self._calls)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        await self._rule.aclose()
        if self._workers is not None:
            await self._workers.aclose()
        for replica in self.replicas:
            await replica.client.aclose()
        self._hasher.shutdown(wait=True)
        if self._log is not None:
            self._log.close()
