"""A bound on how long an idle CPU may take to wake, held while this process runs.

    with CpuLatencyRequest(0):   # idle CPUs poll instead of entering an idle state
        serve(...)

Linux's PM QoS interface (Documentation/power/pm_qos_interface.rst): a process that writes a
latency in microseconds, as a 32-bit integer, to `/dev/cpu_dma_latency` and keeps the file
open keeps every CPU out of the idle states whose exit latency is longer; closing it (or
exiting) withdraws the request, and the machine follows the strictest request open. An
edge box whose MLLM runs on its accelerator leaves its CPUs idle between a stream's
requests, and each request then pays the wake-up of the CPU it lands on (a halted vCPU here,
a deep C-state on a Jetson): with `0` the idle loop polls, at the cost of the power the idle
states save. Needs write access to the device (root, or the device given to a container).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from types import TracebackType

__all__ = ["DEVICE", "CpuLatencyRequest", "current_us"]

DEVICE = Path("/dev/cpu_dma_latency")
_VALUE = struct.Struct("=i")  # the device's value: a native 32-bit signed integer [us]


class CpuLatencyRequest:
    """An open PM QoS request for at most `latency_us` of CPU wake-up latency, until `close`.
    Raises OSError, naming the device and what it needs, when it cannot be made."""

    def __init__(self, latency_us: int, device: Path | None = None) -> None:
        if not 0 <= latency_us <= 2**31 - 1:
            raise ValueError(f"latency_us must be in [0, {2**31 - 1}], got {latency_us}")
        self.latency_us = latency_us
        self.device = device = device or DEVICE
        try:
            self._fd: int | None = os.open(device, os.O_WRONLY)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot hold a CPU latency request of {latency_us} us: "
                          f"{device}: {exc.strerror} (it needs write access: root, or the "
                          f"device given to the container)") from exc
        try:
            os.write(self._fd, _VALUE.pack(latency_us))
        except OSError:
            self.close()
            raise

    def close(self) -> None:
        """Withdraw the request (closing the file is what withdraws it)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> CpuLatencyRequest:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def current_us(device: Path | None = None) -> int | None:
    """[us] the bound the machine follows now (the strictest request open; the kernel's
    default, 2e9, when none is), or None where it cannot be read."""
    try:
        with open(device or DEVICE, "rb") as handle:
            raw = handle.read(_VALUE.size)
    except OSError:
        return None
    return _VALUE.unpack(raw)[0] if len(raw) == _VALUE.size else None
