"""Full jobs through the daemon process against the fake IRB120 controller over TCP."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from mlmd_plugins.rapid.fake_controller import FakeConfig, Faults, running_fake_controller

from mlmd.machine import HOLDING, TERMINAL, State
from tests.support import write_job
from tests.test_daemon import Cell


def _rapid_cell(tmp_path: Path, site: list[Path], port: int) -> Cell:
    cell = Cell(tmp_path, site)
    data = yaml.safe_load(cell.config.read_text())
    data["stages"]["backend"] = {
        "use": "rapid",
        "settings": {"host": "127.0.0.1", "port": port, "heartbeat_s": 0.05, "heartbeat_timeout_s": 0.3},
    }
    cell.config.write_text(yaml.safe_dump(data))
    return cell


@pytest.fixture
def controller() -> Iterator:
    with running_fake_controller(FakeConfig(time_scale=0.25)) as fake:
        yield fake


def _motions(fake) -> list[int]:
    return [seq for kind, seq, _ in fake.executed]


def test_a_job_executes_on_the_controller_once(tmp_path: Path, testcell_site: list[Path], controller) -> None:
    cell = _rapid_cell(tmp_path, testcell_site, controller.port)
    try:
        cell.start()
        write_job(cell.state / "inbox" / "a", task=1)
        job = cell.only_job()
        assert cell.wait_for(job, TERMINAL) == State.DONE, cell.state_of(job)
        seqs = _motions(controller)
        assert len(seqs) == len(set(seqs)) >= 2 * 10 + 2  # both moves' points and the two gripper changes
        assert [kind for kind, _, _ in controller.executed].count("gripper") == 2
    finally:
        cell.stop()


def test_a_dropped_link_mid_job_sends_no_motion_twice(tmp_path: Path, testcell_site: list[Path]) -> None:
    with running_fake_controller(FakeConfig(time_scale=0.25, faults=Faults(drop_after=7))) as fake:
        cell = _rapid_cell(tmp_path, testcell_site, fake.port)
        try:
            cell.start()
            write_job(cell.state / "inbox" / "a", task=1)
            job = cell.only_job()
            assert cell.wait_for(job, TERMINAL) == State.DONE
            assert len(fake.accepted) == len(set(fake.accepted))
            assert len(_motions(fake)) == len(set(_motions(fake))) >= 22
        finally:
            cell.stop()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_the_robot_stops_when_the_daemon_dies_and_nothing_is_resent(
    tmp_path: Path, testcell_site: list[Path], controller, sig: int
) -> None:
    cell = _rapid_cell(tmp_path, testcell_site, controller.port)
    try:
        cell.start(MLMD_TEST_MOVE_S="8")
        write_job(cell.state / "inbox" / "a", task=1)
        job = cell.only_job()
        cell.wait_for(job, {State.EXECUTE})
        deadline = time.monotonic() + 10
        while not controller.executed and time.monotonic() < deadline:
            time.sleep(0.02)
        assert controller.executed, "nothing reached the controller"
        cell.kill(sig)
        time.sleep(0.8)  # the controller notices the lost link (heartbeat timeout 0.3 s)
        stops = [reason for kind, reason in controller.events if kind == "stop"]
        assert stops, f"the robot kept moving: {controller.events}"
        accepted = len(controller.accepted)
        cell.start()
        assert cell.wait_for(job, TERMINAL | HOLDING) == State.INTERRUPTED
        time.sleep(1.0)
        assert len(controller.accepted) == accepted, "an interrupted job was resent without confirmation"
    finally:
        cell.stop()
