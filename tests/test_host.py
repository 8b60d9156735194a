"""What the benchmarks record about their machine: the hypervisor's stolen CPU time and
how fast the machine runs."""

from __future__ import annotations

import time
from pathlib import Path

from mlmd.host import cpu_ticks, python_speed, steal_since


def _stat(path: Path, user: int, idle: int, steal: int) -> Path:
    path.write_text(f"cpu  {user} 0 10 {idle} 0 0 0 {steal} 0 0\ncpu0 1 2 3 4 5 6 7 8 9 10\n")
    return path


def test_stolen_time_is_the_share_of_ticks_since_the_start(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    start = cpu_ticks(_stat(stat, user=100, idle=100, steal=0))
    assert start == (0, 210)
    _stat(stat, user=160, idle=120, steal=20)  # 100 ticks later, 20 of them stolen
    assert steal_since(start, stat) == 0.2


def test_unknown_where_there_is_no_proc_stat(tmp_path: Path) -> None:
    assert cpu_ticks(tmp_path / "missing") is None
    assert steal_since(None) is None
    (tmp_path / "odd").write_text("intr 1 2 3\n")
    assert cpu_ticks(tmp_path / "odd") is None
    assert steal_since((0, 10**18)) is None  # no time has passed since that start


def test_the_speed_gauge_runs_for_its_time_and_counts_loops() -> None:
    began = time.perf_counter()
    speed = python_speed(0.2)
    took = time.perf_counter() - began
    assert 0.2 <= took < 0.5
    # a thousand additions in a loop: thousands to a hundred thousand a second on any CPU
    # this runs on (an AMD EPYC: 38-83 thousand)
    assert 1.0 < speed < 1000.0
