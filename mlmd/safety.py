"""The safety gate in front of every robot backend.

Nothing leaves the PC outside the joint limits, the speed limits or the configured
workspace, or without a collision check. :func:`check_plan` lists every violation with
its reason (empty: the plan may run); the runner calls it before any backend, and a
backend that drives hardware calls it again itself (defence in depth).

The gate knows only the plan and the cell config: no Drake, no model, so it stays light
and cannot share a bug with the planner it checks. What it checks:

* the planner said ``checks["collision_free"] is True`` (nobody checked: refused);
* every move has 6 joints, at least 2 samples, no NaN or infinity, strictly
  increasing times;
* every sample is within ``cell.robot.joint_limits_deg``;
* joint speeds (finite differences between samples, and a trajectory's own
  ``velocities`` where it has them) are within ``max_speed_deg_s * speed_scale``;
* every ``tcp_positions`` sample lies inside ``cell.workspace`` (a move without
  them is refused: the gate cannot see where the tool goes);
* consecutive moves join up: a move starts where the one before it ended.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from mlmd.components import StageError
from mlmd.config import CellConfig
from mlmd.model import ExecutionReport, Move, Plan

DOF = 6
#: Finite differences of a trajectory timed right at the limit may exceed it by rounding.
SPEED_TOLERANCE = 0.01  # relative
LIMIT_TOLERANCE_RAD = 1e-6
#: Largest jump allowed between the end of one move and the start of the next.
CONTINUITY_TOLERANCE_RAD = math.radians(0.5)
WORKSPACE_MARGIN_M = 1e-6


class UnsafePlan(StageError):
    """The safety gate refused a plan; ``violations`` lists every reason."""

    def __init__(self, violations: list[str]) -> None:
        self.violations = list(violations)
        super().__init__("the safety gate refused the plan: " + "; ".join(self.violations))


def check_plan(plan: Plan, cell: CellConfig) -> list[str]:
    """Every reason ``plan`` must not run in ``cell``; an empty list means it may."""
    violations: list[str] = []
    if plan.checks.get("collision_free") is not True:
        violations.append(
            f"plan.checks['collision_free'] is {plan.checks.get('collision_free')!r}, expected True "
            "(a plan nobody collision-checked is refused)"
        )
    moves = [(i, item) for i, item in enumerate(plan.items) if isinstance(item, Move)]
    if not moves:
        violations.append("the plan has no moves")
    for index, move in moves:
        violations.extend(_check_move(index, move, cell))
    violations.extend(_check_continuity(moves))
    return violations


def ensure_safe(plan: Plan, cell: CellConfig) -> None:
    """Raise :class:`UnsafePlan` with every violation, or return if the plan may run."""
    violations = check_plan(plan, cell)
    if violations:
        raise UnsafePlan(violations)


class SafetyGate:
    """A backend wrapped by the gate: ``execute`` refuses an unsafe plan before the
    wrapped backend sees it; ``stop`` goes straight through."""

    def __init__(self, backend: object, cell: CellConfig) -> None:
        self.backend, self.cell = backend, cell

    def execute(self, plan: Plan, scene: object) -> ExecutionReport:
        ensure_safe(plan, self.cell)
        return self.backend.execute(plan, scene)  # type: ignore[attr-defined]

    def stop(self) -> None:
        self.backend.stop()  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- one move


def _name(index: int, move: Move) -> str:
    return f"items[{index}] (step {move.step_index} {move.phase!r})"


def _check_move(index: int, move: Move, cell: CellConfig) -> list[str]:
    where = _name(index, move)
    times = np.asarray(move.trajectory.times, dtype=float)
    q = np.asarray(move.trajectory.positions, dtype=float)
    if times.ndim != 1 or q.ndim != 2 or q.shape[0] != times.shape[0]:
        return [f"{where}: times {times.shape} and positions {q.shape} do not match (N,) and (N, dof)"]
    if q.shape[1] != DOF or len(cell.robot.joint_limits_deg) != DOF:
        return [
            f"{where}: has {q.shape[1]} joints, expected {DOF} "
            f"(the cell config has {len(cell.robot.joint_limits_deg)})"
        ]
    if len(times) < 2:
        return [f"{where}: has {len(times)} sample(s), expected at least 2"]
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(q))):
        return [f"{where}: times or positions hold NaN or infinity"]
    out: list[str] = []
    dt = np.diff(times)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        out.append(
            f"{where}: times not strictly increasing at sample {k + 1} ({times[k]} -> {times[k + 1]} s)"
        )
    out.extend(_check_limits(where, q, cell))
    if not np.any(dt <= 0):
        out.extend(_check_speeds(where, q, dt, getattr(move.trajectory, "velocities", None), cell))
    out.extend(_check_workspace(where, move, len(times), cell))
    return out


def _check_limits(where: str, q: np.ndarray, cell: CellConfig) -> list[str]:
    out = []
    for j, (lo, hi) in enumerate(cell.robot.joint_limits_deg):
        lo_r, hi_r = math.radians(lo) - LIMIT_TOLERANCE_RAD, math.radians(hi) + LIMIT_TOLERANCE_RAD
        bad = np.flatnonzero((q[:, j] < lo_r) | (q[:, j] > hi_r))
        if bad.size:
            k = int(bad[0])
            out.append(
                f"{where}: joint {j + 1} at {math.degrees(q[k, j]):.2f} deg (sample {k}"
                f"{f', and {bad.size - 1} more' if bad.size > 1 else ''}) is outside the limits "
                f"[{lo}, {hi}] deg"
            )
    return out


def _check_speeds(
    where: str, q: np.ndarray, dt: np.ndarray, velocities: object, cell: CellConfig
) -> list[str]:
    scale = cell.robot.speed_scale
    allowed = np.radians(np.asarray(cell.robot.max_speed_deg_s, dtype=float)) * scale
    speed = np.abs(np.diff(q, axis=0)) / dt[:, None]
    out = _speed_violations(where, "moves", speed, allowed, cell)
    if velocities is not None:
        v = np.asarray(velocities, dtype=float)
        if v.shape != q.shape or not np.all(np.isfinite(v)):
            out.append(f"{where}: velocities {v.shape} hold NaN or do not match positions {q.shape}")
        else:
            out.extend(_speed_violations(where, "has a velocity of", np.abs(v), allowed, cell))
    return out


def _speed_violations(
    where: str, what: str, speed: np.ndarray, allowed: np.ndarray, cell: CellConfig
) -> list[str]:
    out = []
    for j in range(DOF):
        bad = np.flatnonzero(speed[:, j] > allowed[j] * (1 + SPEED_TOLERANCE))
        if bad.size:
            k = int(bad[0])
            out.append(
                f"{where}: joint {j + 1} {what} {math.degrees(speed[k, j]):.1f} deg/s at sample {k}"
                f"{f' (and {bad.size - 1} more)' if bad.size > 1 else ''}, above "
                f"{math.degrees(allowed[j]):.1f} deg/s (max {cell.robot.max_speed_deg_s[j]} deg/s "
                f"x speed_scale {cell.robot.speed_scale})"
            )
    return out


def _check_workspace(where: str, move: Move, n: int, cell: CellConfig) -> list[str]:
    if move.tcp_positions is None:
        return [f"{where}: has no tcp_positions, so the workspace cannot be checked"]
    tcp = np.asarray(move.tcp_positions, dtype=float)
    if tcp.shape != (n, 3):
        return [f"{where}: tcp_positions is {tcp.shape}, expected ({n}, 3)"]
    if not np.all(np.isfinite(tcp)):
        return [f"{where}: tcp_positions hold NaN or infinity"]
    ws = cell.workspace
    bad = ws.outside(tcp, WORKSPACE_MARGIN_M)
    if not bad.size:
        return []
    k = int(bad[0])
    p = tcp[k]
    return [
        f"{where}: tool centre point at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m (sample {k}"
        f"{f', and {bad.size - 1} more' if bad.size > 1 else ''}) is outside the workspace "
        f"x {list(ws.x)} y {list(ws.y)} z {list(ws.z)}"
    ]


def _check_continuity(moves: list[tuple[int, Move]]) -> list[str]:
    out = []
    for (i, a), (j, b) in itertools.pairwise(moves):
        qa, qb = (
            np.asarray(a.trajectory.positions, dtype=float),
            np.asarray(b.trajectory.positions, dtype=float),
        )
        if qa.ndim != 2 or qb.ndim != 2 or not len(qa) or not len(qb) or qa.shape[1] != qb.shape[1]:
            continue  # already reported by _check_move
        jump = float(np.max(np.abs(qb[0] - qa[-1])))
        if not math.isfinite(jump) or jump > CONTINUITY_TOLERANCE_RAD:
            out.append(
                f"{_name(j, b)}: starts {math.degrees(jump):.2f} deg away from where "
                f"{_name(i, a)} ends (a jump between moves)"
            )
    return out
