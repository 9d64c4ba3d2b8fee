"""Which CPU a benchmark ran on.

Timings move a lot between the hosts these benchmarks run on (the closed-loop bench took 115 s on an
Intel Xeon host and 185 s on an AMD EPYC host, both 2 cores), so every result names the CPU model.
"""

from __future__ import annotations

import platform
from pathlib import Path

_CPUINFO = Path("/proc/cpuinfo")


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what `platform` knows, else "unknown"."""
    if _CPUINFO.exists():
        for line in _CPUINFO.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown"
