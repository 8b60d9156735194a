"""The fake IRB120 controller on its own, driven frame by frame over a raw TCP socket:
it refuses what a real controller refuses and stops when it loses the PC."""

from __future__ import annotations

import re
import socket
import struct
import time

import pytest
from mlmd_plugins.rapid.fake_controller import FakeConfig, Faults, running_fake_controller
from mlmd_plugins.rapid.protocol import (
    Ack,
    Done,
    Error,
    ErrorCode,
    FrameDecoder,
    Gripper,
    Heartbeat,
    Hello,
    HelloAck,
    Point,
    State,
    Status,
    Stop,
    encode,
)

HOME = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0)


class Raw:
    """A bare protocol client: send frames, read replies."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), 2)
        self.decoder = FrameDecoder()
        self.inbox: list = []

    def send(self, msg) -> None:
        self.sock.sendall(encode(msg))

    def read(self, timeout: float = 2.0):
        deadline = time.monotonic() + timeout
        while not self.inbox:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            data = self.sock.recv(4096)
            if not data:
                raise ConnectionError("closed")
            self.inbox.extend(self.decoder.feed(data))
        return self.inbox.pop(0)

    def until(self, kind, timeout: float = 2.0):
        deadline = time.monotonic() + timeout
        while True:
            msg = self.read(max(0.01, deadline - time.monotonic()))
            if isinstance(msg, kind):
                return msg

    def closed(self, timeout: float = 2.0) -> bool:
        try:
            while True:
                self.read(timeout)
        except ConnectionError:
            return True
        except TimeoutError:
            return False


def eventually(check, timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.fixture
def controller():
    with running_fake_controller(FakeConfig(time_scale=0.05, capacity=4)) as c:
        yield c


def hello(port: int, timeout_ms: int = 1000) -> tuple[Raw, HelloAck]:
    raw = Raw(port)
    raw.send(Hello(1, 1, timeout_ms))
    return raw, raw.read()


def test_hello_reports_the_controller_and_every_reply_echoes_its_seq(controller):
    raw, ack = hello(controller.port)
    assert isinstance(ack, HelloAck) and ack.seq == 1 and ack.capacity == 4
    assert ack.state is State.IDLE and ack.joints_deg == HOME and ack.boot_id == controller.boot_id
    raw.send(Heartbeat(7))
    status = raw.read()
    assert isinstance(status, Status) and status.seq == 7
    raw.send(Point(9, (10.0, 0, 0, 0, 90, 0), 0.5, True))
    assert raw.read() == Ack(9, 1, 4, 0)
    done = raw.until(Done)
    assert done.seq == 9 and done.joints_deg[0] == pytest.approx(10.0)


def test_a_wrong_version_is_refused_and_the_link_closed(controller):
    raw = Raw(controller.port)
    raw.send(Hello(1, 2, 1000))
    err = raw.read()
    assert isinstance(err, Error) and err.code is ErrorCode.BAD_VERSION and err.seq == 1
    assert raw.closed()


def test_motion_before_hello_is_not_ready(controller):
    raw = Raw(controller.port)
    raw.send(Point(3, HOME, 1.0))
    err = raw.read()
    assert isinstance(err, Error) and err.code is ErrorCode.NOT_READY and err.seq == 3
    assert controller.accepted == []


def test_bad_frames_are_refused(controller):
    raw, _ = hello(controller.port)
    raw.sock.sendall(struct.pack("<IHHI", 8, 0x42, 0, 5))  # unknown type: answered, link kept
    err = raw.read()
    assert isinstance(err, Error) and err.code is ErrorCode.BAD_FRAME and err.seq == 5
    raw.send(Heartbeat(6))
    assert isinstance(raw.read(), Status)
    raw.sock.sendall(struct.pack("<IHHI", 5000, 2, 0, 7))  # a length beyond 1024: framing is lost
    err = raw.read()
    assert isinstance(err, Error) and err.code is ErrorCode.BAD_FRAME and "5000" in err.message
    assert raw.closed()


@pytest.mark.parametrize(
    ("point", "code", "words"),
    [
        (Point(2, (0, 0, 0, 0, 125.0, 0), 5.0), ErrorCode.JOINT_LIMIT, "axis 5"),
        (Point(2, (0, 0, 75.0, 0, 90, 0), 5.0), ErrorCode.JOINT_LIMIT, "axis 3"),
        (Point(2, (60.0, 0, 0, 0, 90, 0), 0.2), ErrorCode.SPEED_LIMIT, "axis 1 needs 300.0 deg/s"),
        (Point(2, (0, 0, 0, 0, 90, 90.0), 0.2), ErrorCode.SPEED_LIMIT, "axis 6 needs 450.0"),
        (Point(2, HOME, 0.0), ErrorCode.BAD_FRAME, "duration"),
        (Point(2, (float("nan"), 0, 0, 0, 90, 0), 1.0), ErrorCode.JOINT_LIMIT, "axis 1"),
        (Gripper(2, True, -1.0), ErrorCode.BAD_FRAME, "dwell"),
    ],
)
def test_what_a_real_controller_refuses(controller, point, code, words):
    raw, _ = hello(controller.port)
    raw.send(point)
    err = raw.read()
    assert isinstance(err, Error) and err.code is code and err.seq == 2 and words in err.message
    assert controller.accepted == [] and controller.executed == []


def test_a_repeated_seq_is_refused_so_nothing_runs_twice(controller):
    raw, _ = hello(controller.port)
    raw.send(Point(5, (5.0, 0, 0, 0, 90, 0), 0.5))
    assert isinstance(raw.read(), Ack)
    raw.send(Point(5, (5.0, 0, 0, 0, 90, 0), 0.5))
    err = raw.read()
    assert isinstance(err, Error) and err.code is ErrorCode.SEQUENCE
    assert controller.accepted == [5]


def test_a_full_queue_answers_busy_with_its_depth(controller):
    raw, _ = hello(controller.port)
    replies = []
    for i in range(6):
        raw.send(Point(10 + i, (float(i + 1), 0, 0, 0, 90, 0), 2.0))
        replies.append(raw.read())
    kinds = [type(r).__name__ for r in replies]
    assert kinds[:4] == ["Ack"] * 4, kinds  # capacity 4 (the first may already run)
    busy = [r for r in replies if type(r).__name__ == "Busy"]
    assert busy and all(b.depth == 4 and b.capacity == 4 for b in busy)


def test_stop_clears_the_queue_at_once(controller):
    raw, _ = hello(controller.port)
    for i in range(3):
        raw.send(Point(10 + i, (float(10 * (i + 1)), 0, 0, 0, 90, 0), 2.0))
        assert isinstance(raw.read(), Ack)
    time.sleep(0.03)
    raw.send(Stop(20))
    assert raw.until(Ack) == Ack(20, 0, 4, 0)
    assert controller.depth == 0 and controller.state is State.STOPPED
    assert eventually(lambda: controller.aborted == [10]) and controller.executed == []


def test_missed_heartbeats_stop_the_robot_and_clear_the_path(controller):
    raw, _ = hello(controller.port, timeout_ms=150)
    raw.send(Point(2, (40.0, 0, 0, 0, 90, 0), 4.0))
    raw.send(Point(3, (0.0, 0, 0, 0, 90, 0), 4.0))
    time.sleep(0.5)  # no heartbeat from the PC
    assert controller.depth == 0 and controller.state is State.STOPPED
    assert any(kind == "link lost" and "heartbeat" in why for kind, why in controller.events)
    assert 0 < controller.joints[0] < 40.0 and controller.executed == []


def test_a_disconnect_stops_the_robot(controller):
    raw, _ = hello(controller.port)
    raw.send(Point(2, (40.0, 0, 0, 0, 90, 0), 4.0))
    raw.read()
    raw.sock.close()
    assert eventually(lambda: controller.aborted == [2])
    assert controller.depth == 0 and controller.state is State.STOPPED


def test_faults_parse_and_name_a_bad_entry():
    f = Faults.parse("split, merge, delay_s=0.05, drop_after=4, busy=2")
    assert (f.split, f.merge, f.delay_s, f.drop_after, f.busy) == (True, True, 0.05, 4, 2)
    for bad, words in (
        ("explode", "unknown fault 'explode'"),
        ("drop_after", "needs a value"),
        ("busy=x", "number"),
    ):
        with pytest.raises(ValueError, match=words):
            Faults.parse(bad)


# the registered command run as `mlmd fake-controller` runs it, but without building the
# whole CLI, so that this test does not depend on every other plugin's commands
COMMAND = """
import argparse, sys
import mlmd_plugins.rapid as rapid
from mlmd.plugins import Plugins
(cmd,) = [c for c in Plugins([rapid], entry_points=False).commands() if c.path == ("fake-controller",)]
parser = argparse.ArgumentParser(prog="mlmd fake-controller")
cmd.setup(parser)
sys.exit(cmd.run(parser.parse_args(sys.argv[1:])))
"""


def test_mlmd_fake_controller_runs_standalone():
    import subprocess
    import sys

    args = [sys.executable, "-c", COMMAND]
    proc = subprocess.Popen(
        [*args, "--port", "0", "--time-scale", "0.1", "--queue", "3"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        port = int(re.search(r"127\.0\.0\.1:(\d+)", line).group(1))
        _raw, ack = hello(port)
        assert isinstance(ack, HelloAck) and ack.capacity == 3
    finally:
        proc.terminate()
        proc.wait(10)
    bad = subprocess.run([*args, "--faults", "explode"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown fault 'explode'" in bad.stderr
