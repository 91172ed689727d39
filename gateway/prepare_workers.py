"""Prepare workers: processes that do `gateway.prepare.prepare` (body validation, the input's
digest, the rule decision) beside the gateway's event loop, which keeps what needs one
place: the streams, the MLLM calls, the arbitration, the decision log and the metrics.

Why: the event loop is one core. Through the rule service a decision costs the loop a full
parse of the scene, its serialisation and an HTTP call, and the rule service parses it again
(docs/loadtest.md, "Where a decision's CPU goes"); a worker parses once and decides, and the
loop only moves bytes.

    workers = PrepareWorkers(2, limits=settings.limits, digest=True)
    await workers.start(warm_up_body)            # spawned, each answered one body
    prepared = await workers.prepare(body, timeout_s=0.02)   # or Invalid (the 422's detail)
    sent = workers.send(body, timeout_s=0.02)   # or: its answer awaited, again if need be
    prepared = await sent.answer(0.02)           # TimeoutError: it may still come
    sent.drop()
    await workers.aclose()

Each worker is `python -m gateway.prepare_workers` on one end of a socketpair (inheriting the
environment, so the rule core reads the rule service's `DUAL_AEB_RULE_CORE__*` settings), in
the gateway's session (where the kernel ranks it against the gateway and an MLLM of the same
deployment by niceness and policy, `services/common/cpu.py`) and a process group of its own
(a terminal's Ctrl-C reaches the gateway, which closes the workers' sockets). Workers run
`nice` steps below the gateway: under overload the loop, which answers every request and
sheds what cannot be prepared in time, must not wait for the CPU behind the work it hands
out. They run in the kernel's own slice, not the short one the loop may ask for (they
would inherit it).

The loop sends each body with its length and the time (`time.monotonic`, the same clock in
every process) after which the worker could no longer answer it in time (the end of the
wait less the time one body takes); the worker answers each in order with a
length-prefixed pickle: ("ok", Prepared), ("invalid", Invalid), ("error", text) or, for a body
it reached too late and skipped, ("expired", None), with its time on the body. The time one
body takes is one estimate for all the workers, which are alike: the median of the last
`COST_WINDOW` bodies any of them answered (`CostEstimate`), so that a few costly bodies (a
scene at every cap) do not make every later body look too slow to send, and each answer
moves it. A body goes to the worker that would answer first by the bodies it holds, and to
none when every worker already holds `max_held` bodies, or when none is idle and none
would answer in time (`WorkersBusy`: the caller prepares it itself). So no queue
builds up behind a worker longer than a request can wait, and no worker's time goes to an
answer that would come after its wait (the loop would prepare that body too); one that
arrives after its request gave up is dropped. A worker that exits fails its outstanding
requests with `WorkerGone` (the caller decides them itself) and is started again after
`RESTART_DELAY_S`, a delay that doubles (up to `RESTART_MAX_S`) while the new one does not
get ready. A worker that has held a body for `HUNG_S` (bodies take milliseconds) is hung:
it is killed and so restarted; meanwhile its bodies time out and fall to the loop, and once
it holds `max_held` it gets no more. A worker reads end-of-file and exits when the gateway
closes its end or goes away.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import logging
import os
import pickle
import signal
import socket
import statistics
import struct
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

from proto import Limits
from services.common.cpu import custom_slices, set_slice

from .prepare import Invalid, Prepared, prepare

__all__ = ["COST_WINDOW", "HUNG_S", "RESTART_DELAY_S", "RESTART_MAX_S", "CostEstimate",
           "Expired", "PrepareWorkers", "Sent", "WorkerGone", "WorkersBusy", "main"]

logger = logging.getLogger("dual_aeb.gateway")

RESTART_DELAY_S = 1.0  # [s] before a worker that exited is started again; doubled after
RESTART_MAX_S = 30.0  # each start that did not get it ready, up to this
HUNG_S = 5.0  # [s] a worker that has held a body this long is killed (and restarted)
START_TIMEOUT_S = 60.0  # [s] for a new worker to import and answer its first body
COST_WINDOW = 32  # the bodies answered last, whose median time is the estimate of one's
MAX_HELD = 16  # bodies a worker holds at most (about 40 ms of work); past it the loop prepares
_HEAD = struct.Struct("!I")  # an answer's length
_REQUEST = struct.Struct("!Id")  # a body's length, and when it expires (time.monotonic)
_ROOT = str(Path(__file__).resolve().parents[1])  # where `gateway` is importable from


class WorkerGone(Exception):
    """No worker can take the body, or the one that had it exited or failed on it."""


class WorkersBusy(Exception):
    """Every worker holds `max_held` bodies, or none is idle and none would answer in the
    time given."""


class Expired(TimeoutError):
    """The worker reached the body after the time it was given and skipped it."""


class CostEstimate:
    """[s] what preparing one body costs here (`s`): the median time of the last `window`
    bodies the workers answered (valid or not; a body skipped or failed on says nothing), 0
    before the first."""

    def __init__(self, window: int = COST_WINDOW) -> None:
        self._times: deque[float] = deque(maxlen=window)
        self.s = 0.0

    def record(self, busy_s: float) -> None:
        self._times.append(busy_s)
        self.s = statistics.median(self._times)


class Sent:
    """A body at a worker: its answer, awaited as long as its caller chooses (`answer`, again
    after a TimeoutError), then dropped (`drop`: an answer that comes later is discarded)."""

    def __init__(self, worker: int, future: asyncio.Future[Any]) -> None:
        self.worker = worker
        self._future = future

    @property
    def pending(self) -> bool:
        """No answer yet: the worker may still prepare it."""
        return not self._future.done()

    async def answer(self, timeout_s: float) -> Prepared | Invalid:
        """The body's `Prepared` (`Invalid`: it does not validate), waited for at most
        `timeout_s`. Raises TimeoutError (no answer yet: it may still come), `Expired` and
        `WorkerGone` (the worker exited, or failed on the body)."""
        if not self._future.done():
            await asyncio.wait((self._future,), timeout=max(0.0, timeout_s))
        if not self._future.done():
            raise TimeoutError(f"prepare worker {self.worker} did not answer in time")
        kind, value = self._future.result()
        if kind == "ok":
            return value
        if kind == "invalid":
            return value
        if kind == "expired":  # it reached the body as the wait was ending
            raise Expired(f"prepare worker {self.worker} reached the body too late")
        raise WorkerGone(f"prepare worker {self.worker} failed on a body: {value}")

    def drop(self) -> None:
        self._future.cancel()


class _Worker:
    """One worker process and the loop's end of its socketpair."""

    def __init__(self, index: int, argv: list[str], cost: CostEstimate) -> None:
        self.index = index
        self._argv = argv
        self._cost = cost  # the time one body takes, shared by the workers
        self._proc: subprocess.Popen[bytes] | None = None
        self._writer: asyncio.StreamWriter | None = None
        self.reader: asyncio.Task[None] | None = None
        # each body it holds: the future of its answer, and when it was sent (time.monotonic)
        self._pending: deque[tuple[asyncio.Future[Any], float]] = deque()
        self.ready = False  # answered a body well since it was started (its warm-up body)
        self.answered = 0  # bodies it answered, over its restarts (skipped ones included)

    @property
    def outstanding(self) -> int:
        return len(self._pending)

    def held_s(self, now: float) -> float:
        """[s] the oldest body it holds has waited for its answer (0 when it holds none)."""
        return now - self._pending[0][1] if self._pending else 0.0

    def expected_s(self) -> float:
        """[s] until it would answer one more body: those it holds, then that one."""
        return (len(self._pending) + 1) * self._cost.s

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    async def start(self) -> None:
        self._reap(wait_s=0.0, kill=True)  # a process left without its socket is of no use
        parent, child = socket.socketpair()
        try:
            path = os.pathsep.join(p for p in (_ROOT, os.environ.get("PYTHONPATH")) if p)
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "gateway.prepare_workers", "--fd", str(child.fileno()),
                 *self._argv], pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONPATH": path}, process_group=0)
        except BaseException:
            parent.close()
            raise
        finally:
            child.close()
        try:
            reader, self._writer = await asyncio.open_connection(sock=parent)
        except BaseException:  # (cancelled: the gateway is stopping)
            parent.close()
            self._reap(wait_s=0.0, kill=True)
            raise
        self.reader = asyncio.create_task(self._read(reader))

    def submit(self, body: bytes, *, timeout_s: float,
               warm_up: bool = False) -> asyncio.Future[Any]:
        """Send `body`; the future gets the worker's answer, (kind, value). The worker skips
        the body ("expired") if it reaches it too late to answer within `timeout_s` (by the
        time one body takes, when it holds others). Until it has answered its
        warm-up body (`warm_up`) a worker takes nothing else."""
        if self._writer is None or self._writer.is_closing() or not (self.ready or warm_up):
            raise WorkerGone(f"prepare worker {self.index} is not running")
        # it skips the body once it could not answer in time, past the wait less the time one
        # body takes; an idle one gets the whole wait (else an estimate left high by a stall
        # would have it skip every body, and never measure one again)
        now = time.monotonic()
        expiry = now + timeout_s - (self._cost.s if self._pending else 0.0)
        future: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._pending.append((future, now))
        self._writer.write(_REQUEST.pack(len(body), expiry) + body)
        return future

    async def _read(self, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                size, = _HEAD.unpack(await reader.readexactly(_HEAD.size))
                kind, value, busy_s = pickle.loads(await reader.readexactly(size))
                future, _ = self._pending.popleft()
                self.answered += 1
                if kind in ("ok", "invalid"):  # (a body it skipped or failed on says nothing)
                    self._cost.record(busy_s)
                    self.ready = self.ready or kind == "ok"
                if not future.done():
                    future.set_result((kind, value))
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass  # it exited (or the loop closed its end)
        finally:
            self._gone()

    def _gone(self) -> None:
        self.ready = False
        if self._writer is not None:
            self._writer.close()
        while self._pending:
            future, _ = self._pending.popleft()
            if not future.done():
                future.set_exception(WorkerGone(f"prepare worker {self.index} exited"))
        self._reap(wait_s=0.0, kill=False)  # (one that closed its end exits by itself)

    def _reap(self, *, wait_s: float, kill: bool) -> None:
        """Collect the process's exit, waiting up to `wait_s`; still running then, kill it
        if `kill`."""
        proc = self._proc
        if proc is None:
            return
        try:
            proc.wait(timeout=wait_s) if wait_s else proc.poll()
        except subprocess.TimeoutExpired:
            pass
        if proc.returncode is None and kill:
            proc.kill()
            proc.wait()

    @property
    def running(self) -> bool:
        return self.reader is not None and not self.reader.done()

    def kill(self) -> None:
        """SIGKILL the process: its reader then sees end-of-file (and fails what it held)."""
        if self._proc is not None and self._proc.returncode is None:
            self._proc.kill()

    async def stop(self) -> None:
        if self._writer is not None:
            self._writer.close()  # the worker reads end-of-file and exits
        if self.reader is not None:
            await asyncio.gather(self.reader, return_exceptions=True)
        await asyncio.to_thread(self._reap, wait_s=2.0, kill=True)


class PrepareWorkers:
    """`count` prepare workers under one loop (see the module docstring)."""

    def __init__(self, count: int, *, limits: Limits, digest: bool,
                 max_held: int = MAX_HELD, nice: int = 0) -> None:
        if count < 1 or max_held < 1 or nice < 0:
            raise ValueError(f"count and max_held must be at least 1 and nice at least 0, "
                             f"got {count}, {max_held}, {nice}")
        self._max_held = max_held
        argv = ["--limits", limits.model_dump_json(), "--nice", str(nice)] \
            + (["--digest"] if digest else [])
        self.cost = CostEstimate()
        self._workers = [_Worker(i, argv, self.cost) for i in range(count)]
        self._warm_up_body = b""
        self._restarts: set[asyncio.Task[None]] = set()
        self._closing = False

    def __len__(self) -> int:
        return len(self._workers)

    def cost_s(self) -> float:
        """[s] what preparing a body costs here (`CostEstimate`), 0 with no worker running."""
        return self.cost.s if self.running else 0.0

    @property
    def running(self) -> int:
        """Workers that are up and have answered a body well since they started."""
        return sum(w.running and w.ready for w in self._workers)

    @property
    def answered(self) -> int:
        """Bodies the workers answered (warm-up bodies and skipped ones included)."""
        return sum(w.answered for w in self._workers)

    @property
    def pids(self) -> list[int | None]:
        return [w.pid for w in self._workers]

    async def start(self, warm_up_body: bytes) -> None:
        """Spawn every worker and wait until each has answered `warm_up_body` (a worker
        that does not is logged and left to its restarts)."""
        self._warm_up_body = warm_up_body
        await asyncio.gather(*(self._start(w) for w in self._workers))
        for worker in self._workers:
            task = asyncio.create_task(self._watch(worker))
            self._restarts.add(task)
            task.add_done_callback(self._restarts.discard)

    async def _start(self, worker: _Worker) -> None:
        """Start `worker` and hand it the warm-up body: it takes requests once it answers."""
        try:
            await worker.start()
            async with asyncio.timeout(START_TIMEOUT_S):
                answer = await worker.submit(self._warm_up_body, timeout_s=START_TIMEOUT_S,
                                             warm_up=True)
            if answer[0] != "ok":
                logger.warning("prepare worker %d refused the warm-up body: %s", worker.index,
                               answer)
        except (OSError, TimeoutError, WorkerGone) as exc:
            logger.warning("prepare worker %d did not start: %s", worker.index, exc)

    async def _watch(self, worker: _Worker) -> None:
        """Start `worker` again each time it exits (after `RESTART_DELAY_S`, doubled up to
        `RESTART_MAX_S` while it does not get ready), and kill it when it hangs (`HUNG_S`)."""
        delay = RESTART_DELAY_S
        while not self._closing:
            if worker.running:
                assert worker.reader is not None
                while not worker.reader.done():  # (cancelled: the reader goes on)
                    await asyncio.wait({worker.reader}, timeout=HUNG_S / 4)
                    held_s = worker.held_s(time.monotonic())
                    if held_s > HUNG_S and not worker.reader.done():
                        logger.warning("prepare worker %d (pid %s) has held a body for %.1f s;"
                                       " killing it", worker.index, worker.pid, held_s)
                        worker.kill()
                if self._closing:
                    return
                logger.warning("prepare worker %d (pid %s) exited; starting it again in %.1f s",
                               worker.index, worker.pid, delay)
            await asyncio.sleep(delay)
            if self._closing:
                return
            await self._start(worker)
            delay = RESTART_DELAY_S if worker.ready else min(2 * delay, RESTART_MAX_S)

    def send(self, body: bytes, *, timeout_s: float, queue: bool = False) -> Sent:
        """`body` sent to the worker that would answer first (by the bodies it holds), to be
        answered within `timeout_s`. Raises `WorkerGone` (no
        worker running) or `WorkersBusy` (each holds `max_held` bodies, or none is idle and
        none would answer within `timeout_s`: nothing sent; with `queue`, never: the body
        waits behind the others)."""
        live = [w for w in self._workers if w.running and w.ready]
        if not live:
            raise WorkerGone("no prepare worker is running")
        room = live if queue else [w for w in live if w.outstanding < self._max_held]
        if not room:
            raise WorkersBusy(f"every prepare worker holds {self._max_held} bodies")
        worker = min(room, key=_Worker.expected_s)
        # an idle worker always takes the body: an estimate left high by a stall would
        # otherwise keep every body from the workers, and so stay high for good
        if not queue and worker.outstanding and worker.expected_s() > timeout_s:
            raise WorkersBusy(f"the quickest prepare worker would answer in "
                              f"{worker.expected_s() * 1e3:.1f} ms")
        return Sent(worker.index, worker.submit(body, timeout_s=timeout_s))

    async def prepare(self, body: bytes, *, timeout_s: float) -> Prepared | Invalid:
        """The body's `Prepared`, or `Invalid` when it does not validate: `send`, then its
        answer within `timeout_s` (a later answer is dropped on arrival). Raises as `send`
        and `Sent.answer` do."""
        sent = self.send(body, timeout_s=timeout_s)
        try:
            return await sent.answer(timeout_s)
        finally:
            sent.drop()

    async def aclose(self) -> None:
        self._closing = True
        for task in list(self._restarts):
            task.cancel()
        await asyncio.gather(*self._restarts, return_exceptions=True)
        await asyncio.gather(*(w.stop() for w in self._workers))


# -- the worker process --------------------------------------------------------------------

def _serve(sock: socket.socket, limits: Limits, digest: bool) -> None:
    from .clients import LocalRuleClient

    decide = LocalRuleClient.from_environment().assess_now  # as the gateway's own fallback
    stream = sock.makefile("rb")
    gc.freeze()  # the imports live as long as the process
    while True:
        head = stream.read(_REQUEST.size)
        if len(head) < _REQUEST.size:
            return  # the gateway went away
        size, expiry = _REQUEST.unpack(head)
        body = stream.read(size)
        if len(body) < size:
            return
        start = time.monotonic()
        if start > expiry:  # nobody waits for it any more
            answer: tuple[str, Any, float] = ("expired", None, 0.0)
        else:
            try:
                prepared = prepare(body, limits=limits, assess=decide, digest=digest)
                answer = ("ok" if isinstance(prepared, Prepared) else "invalid", prepared,
                          time.monotonic() - start)
            except Exception as exc:  # a bug on one body must not end the worker
                answer = ("error", f"{type(exc).__name__}: {exc}", time.monotonic() - start)
        out = pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)
        sock.sendall(_HEAD.pack(len(out)) + out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gateway.prepare_workers",
                                     description="one prepare worker (started by the gateway)")
    parser.add_argument("--fd", type=int, required=True, help="its end of the socketpair")
    parser.add_argument("--limits", required=True, help="proto.Limits as JSON")
    parser.add_argument("--digest", action="store_true", help="hash the inputs for the log")
    parser.add_argument("--nice", type=int, default=0,
                        help="steps below the gateway's CPU priority")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the gateway; we follow it
    signal.signal(signal.SIGTTOU, signal.SIG_IGN)  # a background group may write the terminal
    os.nice(args.nice)
    if custom_slices():
        set_slice(0)  # the kernel's slice: the short one the gateway's loop may ask for is its own
    sock = socket.socket(fileno=args.fd)
    with contextlib.suppress(BrokenPipeError, ConnectionResetError), sock:
        _serve(sock, Limits.model_validate_json(args.limits), args.digest)
    return 0


if __name__ == "__main__":
    sys.exit(main())
