"""What machine a measurement ran on, for every benchmark table and timing.json."""

from __future__ import annotations

import platform
from pathlib import Path


def cpu_name() -> str:
    """The CPU model: platform.processor() is often empty on Linux, so /proc/cpuinfo's model name comes first."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_description() -> str:
    return f"{platform.machine()} {cpu_name()}"


def cpu_counters(stat: str | Path = "/proc/stat") -> tuple[int, int] | None:
    """(steal, total) CPU time of the whole machine since boot, in clock ticks; None where /proc/stat is missing.

    Steal is time the hypervisor ran other guests while this VM's CPUs had work: on an oversubscribed cloud host it
    slows every measurement (by 2× on this project's machine on 2026-12-14) without showing as a busy process.
    """
    try:
        fields = Path(stat).read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    # user nice system idle iowait irq softirq steal; guest time is already inside user and nice.
    ticks = [int(v) for v in fields[1:9]]
    return ticks[7], sum(ticks)


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share (0..1) of the machine's CPU time stolen between two `cpu_counters()` readings; None if unknown."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


def format_steal(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.0f} %"
