"""`bench.idle_wakeup`: one row per arm, and no spinner left behind."""

from __future__ import annotations

import os
import subprocess

import pytest

from bench import idle_wakeup
from services.common.cpu import custom_slices, slice_ms


def measured_row(rows: list[str], arm: str) -> bool:
    return next("n/a" not in row for row in rows if row.startswith(f"| {arm} |"))


def spinners() -> list[str]:
    done = subprocess.run(["pgrep", "-f", "bench.idle_wakeup spinner"], capture_output=True,
                          text=True)
    return [pid for pid in done.stdout.split() if int(pid) != os.getpid()]


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux's SCHED_IDLE")
def test_each_arm_is_a_row_and_its_spinners_are_gone(capsys: pytest.CaptureFixture) -> None:
    before, group = spinners(), idle_wakeup._cpu_cgroup_of(os.getpid())
    own_slice = slice_ms()
    assert idle_wakeup.main(["--wakes", "10", "--repeats", "1", "--period-ms", "2"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert [row.split(" | ")[0][2:] for row in rows[1:]] == list(idle_wakeup.ARMS)
    assert spinners() == before
    # the short-slice arm runs where the kernel takes one, and gives this thread its own back
    short = next(arm for arm in idle_wakeup.ARMS if arm.endswith("ms slice"))
    assert measured_row(rows, short) == custom_slices()
    assert measured_row(rows, "normal spinners in this session")  # the kernel's slice: anywhere
    assert slice_ms() == own_slice
    # the cgroup arms run only where groups can be made, leave none behind and put this
    # process back in its own
    measured = {row.split(" | ")[0][2:]: "n/a" not in row for row in rows[1:]}
    assert idle_wakeup.cgroups_usable() or not measured["spinners in a cgroup at cpu.shares 2"]
    assert idle_wakeup._cpu_cgroup_of(os.getpid()) == group
    if idle_wakeup.CPU_CGROUP.exists():
        assert not list(idle_wakeup.CPU_CGROUP.glob("dual-aeb-idle-wakeup-*"))


def test_lateness_is_measured_from_the_schedule() -> None:
    late = idle_wakeup._lateness_ms(0.002, 0.0005, 20)
    assert late.shape == (20,) and (late > -0.1).all()
