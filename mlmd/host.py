"""What a benchmark ran on: the CPU, the cores, the software and how busy the machine was.

Shared by the plugins' benchmarks so that every report names its machine the same way.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path


def cpu_name() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_facts(**versions: str) -> dict:
    """CPU, cores, platform, Python, the given library ``versions`` and the load average."""
    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        **versions,
        "load_average": list(os.getloadavg()),
    }


def cpu_ticks(stat: Path = Path("/proc/stat")) -> tuple[int, int] | None:
    """(stolen, total) CPU ticks of the whole machine since boot, from /proc/stat (Linux);
    None where there is no such file. Stolen time is what the hypervisor gave to other
    guests while this one wanted to run: on a shared VM it moves every timing."""
    try:
        fields = stat.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    ticks = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return ticks[7], sum(ticks)


def steal_since(start: tuple[int, int] | None, stat: Path = Path("/proc/stat")) -> float | None:
    """The fraction of CPU time stolen by the hypervisor since ``start`` (a
    :func:`cpu_ticks`), None where unknown."""
    now = cpu_ticks(stat)
    if start is None or now is None or now[1] <= start[1]:
        return None
    return (now[0] - start[0]) / (now[1] - start[1])


def python_speed(seconds: float = 1.0) -> float:
    """Thousands of a fixed pure-Python loop run a second on one thread, for ``seconds``:
    a gauge of how fast the machine runs now. On a shared VM it moved by a factor of two
    within an hour with no CPU reported stolen (session 21: 38 and 83), and every timing
    moved with it; a benchmark that reports it before and after says which it ran in."""
    began = time.perf_counter()
    loops = 0
    while time.perf_counter() - began < seconds:
        sum(range(1000))
        loops += 1
    return loops / (time.perf_counter() - began) / 1000.0
