"""The daemon as a real process: inbox, control socket, sd_notify, signals, crash recovery."""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from mlmd.control import ControlError, call
from mlmd.journal import Journal
from mlmd.machine import HOLDING, TERMINAL, State
from tests.support import PYTHON, subprocess_env, write_job, write_test_config


class Cell:
    """A daemon process on a state directory, restartable, with its control socket."""

    def __init__(self, tmp_path: Path, site: list[Path], **jobs: object) -> None:
        self.state = tmp_path / "state"
        self.config = write_test_config(tmp_path / "cell.yaml", **jobs)
        self.log = tmp_path / "executions.log"
        self.site = site
        self.socket = self.state / "control.sock"
        self.proc: subprocess.Popen | None = None
        self.outputs: list[Path] = []

    def start(self, wait: bool = True, **env: str) -> subprocess.Popen:
        cmd = [
            PYTHON,
            "-m",
            "mlmd.cli",
            "serve",
            "--config",
            str(self.config),
            "--state-dir",
            str(self.state),
        ]
        self.output = self.state.parent / f"daemon-{id(self)}-{len(self.outputs)}.log"
        self.outputs.append(self.output)
        with self.output.open("w") as out:  # a file, not a pipe: a chatty daemon can never block on it
            env = subprocess_env(self.site, MLMD_TEST_LOG=str(self.log), **env)
            self.proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, text=True)
        if wait:
            self.wait_ready()
        return self.proc

    def wait_ready(self, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited {self.proc.returncode}: {self.output.read_text()}")
            try:
                call(self.socket, "status", timeout=2)
                return
            except ControlError:
                time.sleep(0.05)
        raise AssertionError("daemon did not come up")

    def kill(self, sig: int = signal.SIGKILL) -> int:
        self.proc.send_signal(sig)
        return self.proc.wait(timeout=30)

    def state_of(self, job: str) -> State:
        journal = Journal(self.state / "journal.db")
        try:
            return journal.get(job).state
        finally:
            journal.close()

    def wait_for(self, job: str, states: set[State], timeout: float = 30) -> State:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                state = self.state_of(job)
                if state in states:
                    return state
            except KeyError:
                pass
            time.sleep(0.05)
        raise AssertionError(f"job {job} never reached {states}; it is {self.state_of(job)}")

    def only_job(self, timeout: float = 15) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (self.state / "journal.db").exists():
                journal = Journal(self.state / "journal.db")
                jobs = journal.jobs()
                journal.close()
                if jobs:
                    assert len(jobs) == 1
                    return jobs[0].id
            time.sleep(0.05)
        raise AssertionError("no job was taken from the inbox")

    def executions(self) -> int:
        return self.log.read_text().count("execute") if self.log.exists() else 0

    def mlmd(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [PYTHON, "-m", "mlmd.cli", *args, "--socket", str(self.socket)],
            env=subprocess_env(self.site),
            capture_output=True,
            text=True,
            timeout=60,
        )

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=30)


@pytest.fixture
def cell(tmp_path: Path, testcell_site: list[Path]) -> Iterator[Cell]:
    c = Cell(tmp_path, testcell_site)
    yield c
    c.stop()


@pytest.mark.parametrize("state", ["AWAIT_DEMO", "CLASSIFY", "DETECT", "PROMPT", "PLAN", "EXECUTE"])
def test_sigkill_in_each_state_loses_nothing_and_executes_nothing_twice(cell: Cell, state: str) -> None:
    cell.start(MLMD_TEST_SLEEP=f"{state}=60")
    write_job(cell.state / "inbox" / "job-a", task=2)
    job = cell.only_job()
    cell.wait_for(job, {State(state)})
    if state == "EXECUTE":
        deadline = time.monotonic() + 10
        while cell.executions() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert cell.kill(signal.SIGKILL) == -signal.SIGKILL
    sent_before = cell.executions()

    cell.start()  # no sleeps now
    final = cell.wait_for(job, TERMINAL | HOLDING)
    if state == "EXECUTE":
        assert sent_before == 1
        assert final == State.INTERRUPTED
        time.sleep(1.0)
        assert cell.executions() == 1, "an interrupted job was sent to the robot again unconfirmed"
        done = cell.mlmd("confirm", job)
        assert done.returncode == 0, done.stderr
        assert cell.wait_for(job, TERMINAL) == State.DONE
        assert cell.executions() == 2
    else:
        assert sent_before == 0
        assert final == State.DONE
        assert cell.executions() == 1
    journal = Journal(cell.state / "journal.db")
    assert [t.to_state for t in journal.transitions(job)][-1] == State.DONE
    assert len(journal.jobs()) == 1  # nothing lost, nothing duplicated


def test_control_socket_submit_status_jobs_cancel_confirm(tmp_path: Path, testcell_site: list[Path]) -> None:
    cell = Cell(tmp_path, testcell_site, confirm_before_execute=True)
    try:
        cell.start()
        mode = stat.S_IMODE(os.stat(cell.socket).st_mode)
        assert mode == 0o660
        folder = write_job(tmp_path / "mine", task=3, ready=False)
        submitted = cell.mlmd("submit", str(folder), "--noun", "dax", "--noun", "blicket")
        assert submitted.returncode == 0, submitted.stderr
        job = submitted.stdout.strip()
        assert folder.exists()  # a submitted folder is copied, the operator's own kept
        assert cell.wait_for(job, {State.CONFIRM_PLAN}) == State.CONFIRM_PLAN
        status = call(cell.socket, "status")
        assert status["jobs"] == {"CONFIRM_PLAN": 1}
        assert status["components"]["backend"] == "test_recording"
        listed = call(cell.socket, "jobs")["jobs"]
        assert listed[0]["id"] == job and listed[0]["request"]["nouns"] == ["dax", "blicket"]
        assert cell.executions() == 0
        assert cell.mlmd("confirm", job).returncode == 0
        assert cell.wait_for(job, TERMINAL) == State.DONE
        assert cell.executions() == 1

        second = cell.mlmd("submit", str(folder)).stdout.strip()
        cell.wait_for(second, {State.CONFIRM_PLAN})
        cancelled = cell.mlmd("cancel", second)
        assert cancelled.returncode == 0 and "ABORTED" in cancelled.stdout
        refused = cell.mlmd("confirm", second)
        assert refused.returncode == 1 and "already ABORTED" in refused.stderr
        shown = cell.mlmd("job", second)
        assert "--cancel--> ABORTED" in shown.stdout
        unknown = call_error(cell.socket, "launch")
        assert "unknown op" in unknown
    finally:
        cell.stop()


def call_error(path: Path, op: str) -> str:
    with pytest.raises(ControlError) as info:
        call(path, op)
    return str(info.value)


def test_cancel_while_executing_stops_the_robot(cell: Cell) -> None:
    cell.start(MLMD_TEST_SLEEP="EXECUTE=60")
    write_job(cell.state / "inbox" / "long", task=1)
    job = cell.only_job()
    cell.wait_for(job, {State.EXECUTE})
    started = time.monotonic()
    assert cell.mlmd("cancel", job).returncode == 0
    assert cell.wait_for(job, TERMINAL, timeout=10) == State.ABORTED
    assert time.monotonic() - started < 5


def test_a_second_daemon_on_the_same_state_dir_is_refused(cell: Cell) -> None:
    first = cell.start()
    second = Cell(cell.state.parent, cell.site)
    proc = second.start(wait=False)
    proc.wait(timeout=30)
    assert proc.returncode == 1
    assert f"another mlmd daemon (pid {first.pid})" in second.output.read_text()
    assert first.poll() is None  # the first is unharmed
    call(cell.socket, "status")


def test_inbox_takes_only_complete_folders_once(cell: Cell) -> None:
    cell.start()
    inbox = cell.state / "inbox"
    hidden = write_job(inbox / ".uploading", ready=True)
    growing = write_job(inbox / "growing", ready=False)
    # The settle time is 0.5 s: keep touching the folder and it must stay.
    for _ in range(10):
        (growing / "demo.txt").write_text("task 1\n")
        time.sleep(0.1)
    assert growing.exists() and hidden.exists()
    job = cell.only_job(timeout=10)
    assert not growing.exists()  # moved into the job's record, never to be taken again
    assert cell.wait_for(job, TERMINAL) == State.DONE
    assert (cell.state / "jobs" / job / "input" / "demo.txt").exists()
    assert hidden.exists()


def test_bad_job_yaml_fails_that_job_only(cell: Cell) -> None:
    cell.start()
    write_job(cell.state / "inbox" / "bad", job_yaml="task: two\n")
    job = cell.only_job()
    assert cell.wait_for(job, TERMINAL) == State.FAILED
    journal = Journal(cell.state / "journal.db")
    reason = journal.get(job).reason
    assert "job.yaml: task: expected a task number (1-6, or a plugin's task), got 'two'" in reason
    write_job(cell.state / "inbox" / "good")
    deadline = time.monotonic() + 20
    while len(journal.jobs()) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    good = journal.jobs()[0].id
    assert cell.wait_for(good, TERMINAL) == State.DONE
    assert cell.proc.poll() is None


@contextmanager
def notify_socket(path: Path) -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.2)
    try:
        yield sock
    finally:
        sock.close()


def _drain(sock: socket.socket) -> list[str]:
    messages = []
    while True:
        try:
            messages.append(sock.recv(4096).decode())
        except TimeoutError:
            return messages


def test_sd_notify_and_sigterm_during_execution(cell: Cell, tmp_path: Path) -> None:
    with notify_socket(tmp_path / "notify.sock") as sock:
        cell.start(
            MLMD_TEST_SLEEP="EXECUTE=60", NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC="2000000"
        )
        write_job(cell.state / "inbox" / "j", task=1)
        job = cell.only_job()
        cell.wait_for(job, {State.EXECUTE})
        time.sleep(1.5)
        started = time.monotonic()
        assert cell.kill(signal.SIGTERM) == 0
        assert time.monotonic() - started < 10
        messages = _drain(sock)
    assert messages[0].startswith("READY=1")
    assert messages.count("WATCHDOG=1") >= 2  # fed while the robot moved
    assert "STOPPING=1" in messages
    assert cell.state_of(job) == State.INTERRUPTED
    assert cell.executions() == 1


def test_logs_are_json_lines_with_the_job_id_on_every_line_of_a_job(cell: Cell) -> None:
    import json

    cell.start()
    write_job(cell.state / "inbox" / "j", task=2)
    job = cell.only_job()
    assert cell.wait_for(job, TERMINAL) == State.DONE
    cell.stop()
    lines = [json.loads(line) for line in cell.output.read_text().splitlines() if line.startswith("{")]
    events = [line["event"] for line in lines]
    assert "daemon_ready" in events and "daemon_stopped" in events
    stages = [line for line in lines if line["event"] == "stage_done"]
    assert len(stages) == 6
    assert all(line["job_id"] == job and "timestamp" in line and line["level"] == "info" for line in stages)
