"""The allocator keeps what a job frees (mlmd.memory), so the next job's buffers cost no
page faults; each case runs in a process of its own, as the setting is process-wide."""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys

import pytest

# two threads each hold forty 450 KB blocks (a demo's decoded pictures) and free them;
# the faults of five such rounds after a first, per round
ROUNDS = """
import resource, sys, threading
import numpy as np
from mlmd.memory import keep_freed_memory
print(keep_freed_memory())
def hold():
    kept = [np.ones(460_000, np.uint8) for _ in range(40)]
def round_():
    threads = [threading.Thread(target=hold) for _ in range(2)]
    for t in threads: t.start()
    for t in threads: t.join()
round_()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5): round_()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5)
"""


def _run(env: dict[str, str]) -> tuple[str, float]:
    done = subprocess.run(
        [sys.executable, "-c", ROUNDS], capture_output=True, text=True, check=True, env=env, timeout=60
    )
    applied, faults = done.stdout.split()
    return applied, float(faults)


def _glibc() -> bool:
    try:
        ctypes.CDLL(None).mallopt  # noqa: B018
    except (AttributeError, OSError):
        return False
    return True


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    return {**env, **extra}


@pytest.mark.skipif(not _glibc(), reason="mallopt is glibc's")
def test_freed_blocks_are_used_again_without_page_faults() -> None:
    # 80 blocks mapped afresh are 5800-9000 page faults a round; kept, 25-50. The fewest of
    # three processes: one run in a fresh clone's suite once took 924 (the machine's own
    # doing; the setting's absence shows in every run)
    runs = [_run(_env()) for _ in range(3)]
    assert all(applied == "True" for applied, _ in runs)
    assert min(faults for _, faults in runs) < 1500


def test_an_operators_own_allocator_setting_rules() -> None:
    applied, _ = _run(_env(MALLOC_TRIM_THRESHOLD_="1000000"))
    assert applied == "False"
    applied, _ = _run(_env(GLIBC_TUNABLES="glibc.malloc.trim_threshold=1000000"))
    assert applied == "False"
