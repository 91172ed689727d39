"""The machine line every benchmark prints beside its tables."""

from __future__ import annotations

import os
import platform

from bench.machine import cpu_model, machine


def test_the_machine_line_names_the_cpu_cores_and_python() -> None:
    line = machine()
    assert line.startswith(cpu_model() + ", ")
    assert f"{os.cpu_count()} cores" in line
    assert line.endswith(f"Python {platform.python_version()}")
    assert "load average" not in line


def test_with_load_it_adds_the_load_average_before_python() -> None:
    parts = machine(load=True).split(", ")
    assert parts[-2].startswith("load average ") and float(parts[-2].split()[-1]) >= 0
    assert parts[-1] == f"Python {platform.python_version()}"
