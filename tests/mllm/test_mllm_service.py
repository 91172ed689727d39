"""The service core without sockets: a client that leaves is dropped before compute."""

import asyncio
import threading

import pytest
from mllm_helpers import make_frames

from proto import Action, InferRequest, Mode
from services.mllm_aeb.config import MLLMSettings
from services.mllm_aeb.engine import Engine
from services.mllm_aeb.errors import ClientDisconnected, DeadlineExceeded
from services.mllm_aeb.frames import Preprocessing
from services.mllm_aeb.jobs import Result
from services.mllm_aeb.service import MLLMService


class GatedRunner:
    name = "fake"
    preprocessing = Preprocessing(height=8, width=8)

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.batches: list[int] = []

    def run_batch(self, jobs):
        self.gate.wait(5)
        self.batches.append(len(jobs))
        return [Result(Action.EMERGENCY_BRAKING, 0.9, {"decision": "Emergency braking."})
                for _ in jobs]


def _request(mode=Mode.DECISION, **kw):
    return InferRequest(stream_id="s", frames=make_frames(2, 0, size=8), mode=mode, **kw)


def test_a_disconnected_client_is_dropped_before_compute():
    async def main():
        runner = GatedRunner()
        settings = MLLMSettings(max_batch_size=1, max_wait_ms=0, disconnect_poll_ms=5)
        async with Engine(runner.run_batch, max_batch_size=1, max_wait_ms=0) as engine:
            service = MLLMService(runner=runner, engine=engine, settings=settings)
            first = asyncio.create_task(service.infer(_request()))
            await asyncio.sleep(0.05)  # first is computing

            async def gone() -> bool:
                return True

            with pytest.raises(ClientDisconnected):
                await service.infer(_request(), is_disconnected=gone)
            runner.gate.set()
            out = await first
        return runner.batches, out
    batches, out = asyncio.run(main())
    assert batches == [1]
    assert out.action is Action.EMERGENCY_BRAKING and out.answers.decision == "Emergency braking."
    assert out.model == "fake" and out.batch_size == 1


def test_default_deadline_applies_to_requests_without_one():
    async def main():
        runner = GatedRunner()
        runner.gate.set()
        settings = MLLMSettings(default_deadline_ms=0.001)
        async with Engine(runner.run_batch) as engine:
            service = MLLMService(runner=runner, engine=engine, settings=settings)
            with pytest.raises(DeadlineExceeded):
                await service.infer(_request(Mode.SIGNAL))
        return runner.batches
    assert asyncio.run(main()) == []
