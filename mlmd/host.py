"""What a benchmark ran on: the CPU, the cores, the software and how busy the machine was.

Shared by the plugins' benchmarks so that every report names its machine the same way.
"""

from __future__ import annotations

import os
import platform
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
