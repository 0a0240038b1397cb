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
