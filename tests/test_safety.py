"""The safety gate: a safe plan passes; each kind of unsafe plan is refused with its reason."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mlmd.config import load_cell_config
from mlmd.model import ExecutionReport, GripperCommand, JointTrajectory, Move, Plan
from mlmd.safety import SafetyGate, UnsafePlan, check_plan, ensure_safe

CELL = load_cell_config(Path(__file__).resolve().parents[1] / "cell_configs" / "sim_cell.yaml")
HOME = np.radians([0.0, 0.0, 0.0, 0.0, 90.0, 0.0])


def move(start, end, duration=2.0, n=21, step=0, phase="transfer", tcp=(0.4, 0.0, 0.3)):
    times = np.linspace(0.0, duration, n)
    s = (times / duration)[:, None]
    positions = np.asarray(start) + s * (np.asarray(end) - np.asarray(start))
    tcp_positions = None if tcp is None else np.tile(np.asarray(tcp, dtype=float), (n, 1))
    return Move(step, phase, JointTrajectory(times, positions), tcp_positions)


def safe_plan(**changes) -> Plan:
    a = HOME + np.radians([20, 10, -10, 0, 0, 0])
    items = (move(HOME, a), GripperCommand(0, True), move(a, HOME, phase="lift"))
    plan = Plan(steps=(), items=items, planner="test", checks={"collision_free": True})
    return dataclasses.replace(plan, **changes)


def with_move(index: int, new: Move) -> Plan:
    plan = safe_plan()
    items = list(plan.items)
    items[index] = new
    return dataclasses.replace(plan, items=tuple(items))


def test_a_safe_plan_passes():
    assert check_plan(safe_plan(), CELL) == []
    ensure_safe(safe_plan(), CELL)


def test_a_plan_nobody_collision_checked_is_refused():
    for checks in ({}, {"collision_free": False}, {"collision_free": "yes"}):
        v = check_plan(safe_plan(checks=checks), CELL)
        assert len(v) == 1 and "collision_free" in v[0], v


def test_joint_limit_violation_names_joint_and_limits():
    far = HOME + np.radians([0, 0, 0, 0, 40, 0])  # joint 5 to 130 deg, limit 120
    v = check_plan(with_move(0, move(HOME, far, duration=4.0)), CELL)
    assert any("joint 5" in s and "[-120, 120]" in s for s in v), v


def test_too_fast_is_refused_with_the_scaled_limit():
    # joint 1 through 60 deg in 0.4 s = 150 deg/s; the sim cell allows 250 * 0.5 = 125
    a = HOME + np.radians([60, 0, 0, 0, 0, 0])
    plan = with_move(0, move(HOME, a, duration=0.4))
    plan = dataclasses.replace(plan, items=plan.items[:1])
    v = check_plan(plan, CELL)
    assert len(v) == 1 and "joint 1" in v[0] and "125.0 deg/s" in v[0], v
    # the same path slowed down to 100 deg/s passes
    slow = dataclasses.replace(plan, items=(move(HOME, a, duration=0.6),))
    assert check_plan(slow, CELL) == []


def test_velocities_are_checked_too():
    m = move(HOME, HOME + np.radians([10, 0, 0, 0, 0, 0]))
    velocities = np.zeros_like(m.trajectory.positions)
    velocities[5, 3] = math.radians(200)  # joint 4 allowed 160 deg/s
    traj = m.trajectory
    fast = type("TrajWithVelocities", (), {})()
    fast.times, fast.positions, fast.velocities = traj.times, traj.positions, velocities
    v = check_plan(with_move(0, dataclasses.replace(m, trajectory=fast)), CELL)
    assert any("joint 4 has a velocity of 200.0" in s for s in v), v


def test_tcp_outside_workspace_or_missing_is_refused():
    outside = with_move(0, dataclasses.replace(move(HOME, HOME + np.radians([20, 10, -10, 0, 0, 0]))))
    tcp = np.array(outside.items[0].tcp_positions)
    tcp[7] = (0.4, 0.0, -0.02)  # below the table
    v = check_plan(with_move(0, dataclasses.replace(outside.items[0], tcp_positions=tcp)), CELL)
    assert len(v) == 1 and "outside the workspace" in v[0] and "sample 7" in v[0], v
    v = check_plan(with_move(0, move(HOME, HOME + np.radians([20, 10, -10, 0, 0, 0]), tcp=None)), CELL)
    assert len(v) == 1 and "no tcp_positions" in v[0], v


def test_nan_non_monotonic_times_and_wrong_joint_count():
    m = move(HOME, HOME + np.radians([20, 10, -10, 0, 0, 0]))
    q = m.trajectory.positions.copy()
    q[3, 2] = np.nan
    v = check_plan(
        with_move(0, dataclasses.replace(m, trajectory=JointTrajectory(m.trajectory.times, q))), CELL
    )
    assert any("NaN" in s for s in v), v
    t = m.trajectory.times.copy()
    t[4] = t[3]
    v = check_plan(
        with_move(0, dataclasses.replace(m, trajectory=JointTrajectory(t, m.trajectory.positions))), CELL
    )
    assert any("not strictly increasing at sample 4" in s for s in v), v
    five = JointTrajectory(m.trajectory.times, m.trajectory.positions[:, :5])
    v = check_plan(with_move(0, dataclasses.replace(m, trajectory=five)), CELL)
    assert any("has 5 joints, expected 6" in s for s in v), v


def test_a_jump_between_moves_is_refused():
    a = HOME + np.radians([20, 10, -10, 0, 0, 0])
    b = a + np.radians([0, 0, 5, 0, 0, 0])
    plan = safe_plan(items=(move(HOME, a), GripperCommand(0, True), move(b, HOME)))
    v = check_plan(plan, CELL)
    assert len(v) == 1 and "jump between moves" in v[0] and "5.00 deg" in v[0], v


def test_every_violation_is_listed_at_once():
    far = HOME + np.radians([0, 0, 0, 0, 40, 0])
    plan = with_move(2, move(HOME + np.radians([20, 10, -10, 0, 0, 0]), far, tcp=None))
    plan = dataclasses.replace(plan, checks={})
    v = check_plan(plan, CELL)
    assert len(v) == 3, v  # collision check, joint limit, missing tcp


def test_gate_wrapper_refuses_before_the_backend_sees_the_plan():
    class Recorder:
        def __init__(self):
            self.plans, self.stopped = [], False

        def execute(self, plan, scene):
            self.plans.append(plan)
            return ExecutionReport("rec", True, len(plan.items), len(plan.items))

        def stop(self):
            self.stopped = True

    rec = Recorder()
    gate = SafetyGate(rec, CELL)
    with pytest.raises(UnsafePlan) as err:
        gate.execute(safe_plan(checks={}), None)
    assert rec.plans == [] and "collision_free" in str(err.value)
    assert gate.execute(safe_plan(), None).completed and len(rec.plans) == 1
    gate.stop()
    assert rec.stopped
