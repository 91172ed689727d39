"""The machine a benchmark ran on, as its tables name it (timings mean little without it)."""

from __future__ import annotations

import contextlib
import os
import platform
from pathlib import Path

__all__ = ["cpu_model", "machine"]


def cpu_model() -> str:
    """The CPU's model name (Linux), else the platform's processor string."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown CPU"


def machine(*, load: bool = False) -> str:
    """`CPU model, N cores[, load average L], Python X.Y.Z`; with `load`, the 1-minute load
    average now (what else the machine was doing)."""
    parts = [cpu_model(), f"{os.cpu_count()} cores"]
    if load:
        average = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        parts.append(f"load average {average:.2f}")
    return ", ".join([*parts, f"Python {platform.python_version()}"])
