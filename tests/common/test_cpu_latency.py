"""services.common.cpu_latency: the request written as the kernel reads it, held while open,
withdrawn on close; a device it cannot open is a clear error; the gateway holds it when
asked and refuses to start when it cannot."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import pytest

from services.common import cpu_latency
from services.common.cpu_latency import DEVICE, CpuLatencyRequest, current_us


def test_the_request_is_a_native_int32_held_until_closed(tmp_path: Path) -> None:
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    with CpuLatencyRequest(25, device) as request:
        assert request.held
        assert struct.unpack("=i", device.read_bytes()) == (25,)
        assert current_us(device) == 25
    assert not request.held
    request.close()  # twice is fine


def test_out_of_range_and_unopenable(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="latency_us"):
        CpuLatencyRequest(-1, tmp_path / "x")
    with pytest.raises(OSError, match="write access"):
        CpuLatencyRequest(0, tmp_path / "missing" / "cpu_dma_latency")
    assert current_us(tmp_path / "missing") is None


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason="needs write access to the device")
def test_the_machine_follows_the_request_while_it_is_open() -> None:
    before = current_us()
    with CpuLatencyRequest(0):
        assert current_us() == 0
    assert current_us() == before


def test_the_gateway_refuses_to_start_without_the_device(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`--cpu-latency-us` asked for and not grantable: it exits naming the flag before it
    serves; without the flag no request is made."""
    import argparse

    from gateway import cli

    monkeypatch.setattr(cpu_latency, "DEVICE", tmp_path / "none")
    served: list[object] = []
    monkeypatch.setattr("services.common.server.serve", lambda *a, **k: served.append(a))
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    with pytest.raises(SystemExit, match="--cpu-latency-us: .*write access"):
        cli.run(parser.parse_args(["--cpu-latency-us", "0", "--mllm-url", "",
                                   "--log-path", ""]))
    assert not served
    cli.run(parser.parse_args(["--mllm-url", "", "--log-path", ""]))
    assert len(served) == 1


def test_the_gateway_holds_the_request_while_it_serves(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    from gateway import cli

    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    monkeypatch.setattr(cpu_latency, "DEVICE", device)
    seen: list[int | None] = []
    monkeypatch.setattr("services.common.server.serve",
                        lambda *a, **k: seen.append(current_us(device)))
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    cli.run(parser.parse_args(["--cpu-latency-us", "7", "--mllm-url", "", "--log-path", ""]))
    assert seen == [7]
