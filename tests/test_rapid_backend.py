"""The "rapid" backend against the fake IRB120 controller over a real TCP socket on
localhost: a clean run, every injected fault with its expected outcome, stop() from
another thread, and the refusals of the controller and of the safety gate."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mlmd_plugins.rapid.backend import RapidBackend, move_points, thin_samples
from mlmd_plugins.rapid.fake_controller import FakeConfig, Faults, running_fake_controller

from mlmd.components import ComponentContext, StageError
from mlmd.config import ConfigError, load_cell_config
from mlmd.model import GripperCommand, JointTrajectory, Move, Plan
from mlmd.safety import UnsafePlan

CELL = load_cell_config(Path(__file__).resolve().parents[1] / "cell_configs" / "sim_cell.yaml")
HOME = np.radians([0.0, 0.0, 0.0, 0.0, 90.0, 0.0])
A = HOME + np.radians([20.0, 10.0, -10.0, 0.0, 0.0, 0.0])
B = HOME + np.radians([-20.0, 15.0, -5.0, 0.0, -10.0, 30.0])


def move(start, end, duration=1.0, n=11, step=0, phase="transfer"):
    times = np.linspace(0.0, duration, n)
    positions = start + (times / duration)[:, None] * (end - start)
    return Move(step, phase, JointTrajectory(times, positions), np.tile([0.4, 0.0, 0.3], (n, 1)))


def plan(duration=1.0) -> Plan:
    items = (
        move(HOME, A, duration),
        GripperCommand(0, True),
        move(A, B, duration),
        GripperCommand(0, False),
        move(B, HOME, duration),
    )
    return Plan(steps=(), items=items, planner="test", checks={"collision_free": True})


def points_of(p: Plan) -> list[tuple[float, ...]]:
    """The joint targets (deg) the plan must execute, each exactly once, in order."""
    out = []
    for m in p.moves():
        out.extend(np.float32(j).tolist() for j, _, _ in move_points(m.trajectory, 0.05))
    return [tuple(v) for v in out]


def backend(port: int, **settings) -> RapidBackend:
    base = {"port": port, "heartbeat_s": 0.05, "heartbeat_timeout_s": 0.5, "reply_timeout_s": 0.8}
    base.update(settings)
    return RapidBackend(ComponentContext(CELL, base, Path("/nonexistent"), "rapid"))


def fake(time_scale=0.05, **faults) -> FakeConfig:
    capacity = faults.pop("capacity", 16)
    return FakeConfig(time_scale=time_scale, capacity=capacity, faults=Faults(**faults))


def executed_points(controller) -> list[tuple[float, ...]]:
    return [
        tuple(np.float32(v).tolist() for v in value)
        for kind, _, value in controller.executed
        if kind == "point"
    ]


def assert_ran_exactly_once(controller, p: Plan) -> None:
    """Every point and gripper change executed once, in plan order; no seq twice."""
    assert executed_points(controller) == points_of(p)
    grips = [value for kind, _, value in controller.executed if kind == "gripper"]
    assert grips == [True, False]
    seqs = [seq for _, seq, _ in controller.executed]
    assert len(seqs) == len(set(seqs)) and seqs == sorted(seqs)
    assert not [s for s, n in Counter(controller.accepted).items() if n > 1]


# --------------------------------------------------------------------------- clean runs


def test_a_plan_runs_to_the_end_over_tcp():
    p = plan()
    with running_fake_controller(fake()) as controller:
        report = backend(controller.port).execute(p, None)
        assert report.completed, report.detail
        assert (report.items_executed, report.items_total) == (5, 5)
        assert report.final_poses == {} and report.backend == "rapid"
        assert_ran_exactly_once(controller, p)
        assert np.allclose(controller.joints, np.degrees(HOME), atol=1e-3)
        assert not controller.gripper_closed


@pytest.mark.parametrize(
    "faults",
    [
        {"split": True},
        {"merge": True},
        {"delay_s": 0.01},
        {"busy": 3},
        {"capacity": 2},
        {"split": True, "merge": True, "delay_s": 0.01},
    ],
    ids=["split", "merge", "delay", "busy", "full-queue", "split-merge-delay"],
)
def test_transport_faults_do_not_change_what_runs(faults):
    p = plan()
    with running_fake_controller(fake(**faults)) as controller:
        report = backend(controller.port).execute(p, None)
        assert report.completed, report.detail
        assert_ran_exactly_once(controller, p)


def test_a_full_queue_is_never_overfilled():
    depths = []
    with running_fake_controller(fake(capacity=2)) as controller:
        original = controller._on_motion

        def spy(msg, link):
            original(msg, link)
            depths.append(controller.depth)

        controller._on_motion = spy
        assert backend(controller.port).execute(plan(), None).completed
    assert depths and max(depths) <= 2
    assert not any(kind == "stop" and "refused" in why for kind, why in controller.events)


# --------------------------------------------------------------------------- link faults


@pytest.mark.parametrize("after", [3, 12, 23])
def test_a_dropped_link_resumes_without_running_anything_twice(after):
    p = plan()
    done_at_drop = []
    # a short queue, so that the drop comes with motions executed, one running and some queued
    with running_fake_controller(fake(time_scale=0.1, drop_after=after, capacity=4)) as controller:
        original = controller._on_motion

        def spy(msg, link):
            if controller._received + 1 == after:
                done_at_drop.append(len(controller.executed))
            original(msg, link)

        controller._on_motion = spy
        report = backend(controller.port).execute(p, None)
        assert report.completed, report.detail
        assert "1 reconnect(s)" in report.detail
        assert ("link lost", "connection dropped (injected)") in controller.events
        # with 4 queued, at least after - 5 had run when the link went (none for the early drop)
        assert done_at_drop[0] >= max(0, after - 5)
        assert controller.aborted  # the running motion was cut short, and ran again after
        assert_ran_exactly_once(controller, p)


def test_a_silent_controller_is_given_up_and_the_run_resumes():
    p = plan()
    with running_fake_controller(fake(time_scale=0.1, silent_after=5)) as controller:
        report = backend(controller.port).execute(p, None)
        assert report.completed, report.detail
        assert report.detail.count("1 reconnect(s)") == 1
        assert_ran_exactly_once(controller, p)


def test_a_controller_restart_fails_the_run_with_the_robot_stopped():
    with running_fake_controller(fake(time_scale=0.1, restart_after=6)) as controller:
        report = backend(controller.port).execute(plan(), None)
        assert not report.completed
        assert "restarted" in report.detail
        assert report.items_executed < 5
        assert controller.state.name in ("IDLE", "STOPPED") and controller.depth == 0
        assert ("stop", "controller restart") in controller.events


def test_a_motion_fault_fails_the_run_with_its_code():
    with running_fake_controller(fake(time_scale=0.1, error_after=14)) as controller:
        report = backend(controller.port).execute(plan(), None)
        assert not report.completed
        assert "MOTION_FAULT" in report.detail and "50056" in report.detail
        assert report.items_executed == 2  # the first move and the grip ran; the fault hit the second move
        assert controller.depth == 0 and controller.state.name in ("FAULT", "STOPPED")


def test_a_controller_that_never_comes_back_fails_the_run():
    with running_fake_controller(fake(time_scale=0.1, restart_after=4, restart_s=5.0)) as controller:
        t0 = time.monotonic()
        report = backend(controller.port, reconnect_window_s=0.5).execute(plan(), None)
        assert not report.completed
        assert "not back within 0.5 s" in report.detail
        assert time.monotonic() - t0 < 3


# --------------------------------------------------------------------------- stop


def test_stop_from_another_thread_stops_the_robot_at_once():
    p = plan(duration=3.0)
    with running_fake_controller(fake(time_scale=0.2)) as controller:
        b = backend(controller.port)
        result = {}
        worker = threading.Thread(target=lambda: result.setdefault("report", b.execute(p, None)))
        worker.start()
        time.sleep(0.25)  # 1.25 s of robot time into the first 3 s move
        t0 = time.monotonic()
        b.stop()
        while controller.call(lambda: controller.state.name) == "MOVING" and time.monotonic() - t0 < 1:
            time.sleep(0.002)
        stopped_in = time.monotonic() - t0
        worker.join(5)
        report = result["report"]
        assert not report.completed and "stopped on request" in report.detail
        assert report.items_executed == 0
        assert stopped_in < 0.2, stopped_in  # the move had 0.35 s of wall time left
        assert controller.depth == 0 and ("stop", "STOP from the PC") in controller.events
        # the arm stood still where it stopped, part way along the first move
        assert 2.0 < controller.joints[0] < 18.0


# --------------------------------------------------------------------------- refusals


def test_an_unsafe_plan_never_reaches_the_controller():
    unsafe = dataclasses.replace(plan(), checks={})
    with running_fake_controller(fake()) as controller:
        with pytest.raises(UnsafePlan, match="collision_free"):
            backend(controller.port).execute(unsafe, None)
        time.sleep(0.05)
        assert controller.accepted == [] and controller.events == []


def test_the_controller_refuses_what_the_gate_would_not_see():
    # a cell with a looser speed scale and limits than the real arm: the controller still refuses
    loose = dataclasses.replace(
        CELL,
        robot=dataclasses.replace(
            CELL.robot, speed_scale=1.0, max_speed_deg_s=(900,) * 6, joint_limits_deg=((-170, 170),) * 6
        ),
    )
    fast = Plan((), (move(HOME, A, duration=0.05, n=2),), "test", {"collision_free": True})
    far = Plan(
        (),
        (move(HOME, HOME + np.radians([168, 0, 0, 0, 0, 0]), duration=3, n=2),),
        "test",
        {"collision_free": True},
    )
    with running_fake_controller(fake()) as controller:
        for p, code in ((fast, "SPEED_LIMIT"), (far, "JOINT_LIMIT")):
            b = RapidBackend(ComponentContext(loose, {"port": controller.port}, Path("/x"), "rapid"))
            report = b.execute(p, None)
            assert not report.completed and code in report.detail, report.detail
        assert controller.executed == []


def test_no_session_is_a_stage_error_naming_the_address():
    with running_fake_controller(fake()) as controller:
        port = controller.port
    with pytest.raises(StageError, match=f"127.0.0.1:{port}"):
        backend(port, connect_timeout_s=0.5).execute(plan(), None)


def test_a_robot_away_from_the_plan_start_is_refused_before_anything_moves():
    away = FakeConfig(time_scale=0.05, home_deg=(10.0, 0.0, 0.0, 0.0, 90.0, 0.0))
    with running_fake_controller(away) as controller:
        with pytest.raises(StageError, match="plan starts at"):
            backend(controller.port).execute(plan(), None)
        assert controller.accepted == []


def test_bad_settings_name_the_key():
    with pytest.raises(ConfigError, match=r"stages\.backend\.settings\.port"):
        backend(70000)
    with pytest.raises(ConfigError, match=r"heartbeat_timeout_s"):
        backend(1, heartbeat_s=0.2, heartbeat_timeout_s=0.3)


def test_thinning_keeps_the_last_sample_and_a_minimum_spacing():
    times = np.arange(0, 1.001, 0.01)
    keep = thin_samples(times, 0.05)
    assert keep[-1] == 100 and np.all(np.diff(times[[0, *keep]]) >= 0.05 - 1e-9)
    points = move_points(JointTrajectory(times, np.zeros((101, 6))), 0.05)
    assert sum(d for _, d, _ in points) == pytest.approx(1.0)
    assert [f for _, _, f in points] == [False] * (len(points) - 1) + [True]
