"""Inverse kinematics of the TCP with the tool pointing down.

An arm with a closed form (:mod:`.closed_ik`: the IRB120's) is solved exactly first: of
its solutions within the joint limits, the nearest the seed (by ``SEED_WEIGHTS``, the
numeric solver's cost) that the caller accepts, each checked against Drake's own pose of
the TCP. Its candidates take 0.13 ms a target (2000 random poses) where SNOPT took
1.4-2.2 ms a program, and every branch of the arm is tried, where SNOPT's restarts found
another only by chance.

Otherwise, and where none of the closed form's solutions is accepted (a target its yaw
free, whose line of solutions along joint 6 SNOPT may leave), after Drake's
InverseKinematics: each solve is a small nonlinear program (SNOPT): the TCP position
within a millimetre box, the tool's z axis along base -z (yaw free, or a given yaw), the
cell's joint limits, and a cost on the distance to the seed so the arm moves as little as
it can. The first try starts from the seed, the next from the home posture when one is
given; the other restarts start from random configurations.

A target with its yaw given and near the seed's TCP (``newton_reach_m``: a descent's
midpoint, the grasp below the approach) is first solved by Newton steps on Drake's TCP
Jacobian: six equations in six joints, 0.12 ms against SNOPT's 1.4 on this machine. Its
root is the exact pose (SNOPT stops inside its tolerances, up to 3.5e-3 rad away in the
joints); when it does not converge within the joint limits, or its answer is refused,
SNOPT solves the target as before.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import numpy as np
from mlmd_plugins.drake.closed_ik import ClosedFormIk
from mlmd_plugins.drake.robot import RobotHandles
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.solvers import SnoptSolver

POSITION_TOLERANCE_M = 1e-4
ANGLE_TOLERANCE_RAD = 1e-3
#: the seed's pull per joint: the wrist's last axis turns freely, so it weighs least.
SEED_WEIGHTS = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.1])
#: Newton steps stop when the TCP is this close (m, and rad) or after this many steps
NEWTON_TOLERANCE = 1e-8
NEWTON_STEPS = 12


def tool_down(yaw: float) -> RotationMatrix:
    """The TCP orientation pointing at the table: z along base -z, x at ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return RotationMatrix(np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]))


def nearest_turn(q: np.ndarray, seed: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``q`` with every joint turned by whole turns to lie nearest ``seed``, within limits.

    The same pose: a joint with more than a turn of travel (the IRB120's sixth, +-400 deg)
    reaches one angle at two positions, and the seed's weak pull on the wrist does not pick
    one. Left a turn away from the seed, a straight move between the two would spin the tool
    a full turn on its way down, and a part held near a wall would sweep into it.
    """
    out = np.array(q, dtype=float)
    turns = np.round((seed - out) / (2 * math.pi))
    turned = out + 2 * math.pi * turns
    ok = (turned >= lower) & (turned <= upper)
    out[ok] = turned[ok]
    return out


class TcpIk:
    """Seeded IK with random restarts for a tool-down TCP target."""

    def __init__(
        self,
        plant: MultibodyPlant,
        handles: RobotHandles,
        lower: np.ndarray,
        upper: np.ndarray,
        restarts: int,
        rng: np.random.Generator,
        home: np.ndarray | None = None,
        newton_reach_m: float = 0.0,
        closed_form: bool = True,
    ) -> None:
        self.plant, self.handles = plant, handles
        self.context = plant.CreateDefaultContext()
        #: the arm's closed form, None for an arm without one (or ``closed_form`` False)
        self.closed = ClosedFormIk.of(plant, handles.tcp) if closed_form else None
        self.newton_reach_m = newton_reach_m
        self.lower, self.upper = lower, upper
        self.restarts, self.rng = restarts, rng
        # the first restart: from the home posture SNOPT reached 40 of 40 table targets,
        # from random configurations 13 of 40 (a seed it failed from once, all six random
        # restarts failed too, at a plainly reachable point)
        self.home = None if home is None else np.clip(home, lower, upper)
        self.solver = SnoptSolver()
        # for the benchmark: programs solved, and per target: solved or not, time taken
        self.solves = 0
        self.solve_time_s = 0.0
        self.newton_solves = 0
        self.closed_form_solves = 0
        self.targets: list[tuple[bool, float]] = []

    def solve(
        self,
        position: np.ndarray,
        yaw: float | None,
        seed: np.ndarray,
        accept: Callable[[np.ndarray], bool] = lambda q: True,
    ) -> np.ndarray | None:
        """A configuration putting the TCP at ``position`` pointing down (at ``yaw`` if
        given), near ``seed``, within limits, for which ``accept`` holds; None if none found."""
        seed = np.clip(seed, self.lower, self.upper)
        started = time.perf_counter()
        for q in self._closed_form(np.asarray(position, float), yaw, seed):
            if accept(q):
                self.closed_form_solves += 1
                self.targets.append((True, time.perf_counter() - started))
                return q
        if yaw is not None:
            q = self._newton(np.asarray(position, float), yaw, seed)
            if q is not None and accept(q):
                self.targets.append((True, time.perf_counter() - started))
                return q
        for start in self._starts(seed):
            t0 = time.perf_counter()
            q = self._solve_once(np.asarray(position, float), yaw, start, seed)
            if q is not None:
                q = nearest_turn(q, seed, self.lower, self.upper)
            self.solves += 1
            self.solve_time_s += time.perf_counter() - t0
            if q is not None and accept(q):
                self.targets.append((True, time.perf_counter() - started))
                return q
        self.targets.append((False, time.perf_counter() - started))
        return None

    def _closed_form(self, position: np.ndarray, yaw: float | None, seed: np.ndarray) -> Iterator[np.ndarray]:
        """The closed form's solutions within the joint limits, turned to the seed, nearest
        it first, each checked against the plant's pose of the TCP (none without one)."""
        if self.closed is None:
            return
        rotation = None if yaw is None else tool_down(yaw).matrix()
        found = []
        for q in self.closed.solutions(position, rotation, seed):
            q = nearest_turn(q, seed, self.lower, self.upper)
            if np.all(q >= self.lower) and np.all(q <= self.upper):
                found.append((float(np.sum(SEED_WEIGHTS * (q - seed) ** 2)), len(found), q))
        for _, _, q in sorted(found, key=lambda f: f[:2]):
            if self.closed.reaches(self._tcp(q), position, rotation):
                yield q

    def _starts(self, seed: np.ndarray) -> Iterator[np.ndarray]:
        """Where SNOPT starts, in turn: the seed, the home posture, random configurations
        (drawn only when reached: most targets are solved from the seed)."""
        yield seed
        if self.home is not None:
            yield self.home
        for _ in range(self.restarts):
            yield self.rng.uniform(self.lower, self.upper)

    def _newton(self, position: np.ndarray, yaw: float, seed: np.ndarray) -> np.ndarray | None:
        """The configuration putting the TCP exactly at ``position`` pointing down at
        ``yaw``, by Newton steps from ``seed``; None when the target is farther than
        ``newton_reach_m`` from the seed's TCP, or the steps do not converge inside the
        joint limits."""
        if np.linalg.norm(self._tcp(seed).translation() - position) > self.newton_reach_m:
            return None
        target = tool_down(yaw)
        q = np.array(seed, dtype=float)
        for _ in range(NEWTON_STEPS):
            X = self._tcp(q)
            turn = target.multiply(X.rotation().inverse()).ToAngleAxis()
            shift = position - X.translation()
            if turn.angle() < NEWTON_TOLERANCE and np.linalg.norm(shift) < NEWTON_TOLERANCE:
                q = nearest_turn(q, seed, self.lower, self.upper)
                if np.any(q < self.lower) or np.any(q > self.upper):
                    return None
                self.newton_solves += 1
                return q
            world = self.plant.world_frame()
            J = self.plant.CalcJacobianSpatialVelocity(
                self.context, JacobianWrtVariable.kQDot, self.handles.tcp, np.zeros(3), world, world
            )
            try:
                q = q + np.linalg.solve(J, np.concatenate([turn.axis() * turn.angle(), shift]))
            except np.linalg.LinAlgError:  # a singular arm: SNOPT's problem
                return None
        return None

    def _tcp(self, q: np.ndarray) -> RigidTransform:
        """The TCP's pose in the base frame at ``q`` (in this solver's own context)."""
        self.plant.SetPositions(self.context, q)
        return self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(), self.handles.tcp)

    def _solve_once(
        self, position: np.ndarray, yaw: float | None, start: np.ndarray, seed: np.ndarray
    ) -> np.ndarray | None:
        plant, tcp, world = self.plant, self.handles.tcp, self.plant.world_frame()
        ik = InverseKinematics(plant, with_joint_limits=False)
        q = ik.q()
        prog = ik.get_mutable_prog()
        prog.AddBoundingBoxConstraint(self.lower, self.upper, q)
        ik.AddPositionConstraint(
            tcp, np.zeros(3), world, position - POSITION_TOLERANCE_M, position + POSITION_TOLERANCE_M
        )
        if yaw is None:
            ik.AddAngleBetweenVectorsConstraint(
                tcp, np.array([0.0, 0.0, 1.0]), world, np.array([0.0, 0.0, -1.0]), 0.0, ANGLE_TOLERANCE_RAD
            )
        else:
            ik.AddOrientationConstraint(world, tool_down(yaw), tcp, RotationMatrix(), ANGLE_TOLERANCE_RAD)
        prog.AddQuadraticErrorCost(np.diag(SEED_WEIGHTS), seed, q)
        prog.SetInitialGuess(q, start)
        result = self.solver.Solve(prog)
        if not result.is_success():
            return None
        return np.clip(result.GetSolution(q), self.lower, self.upper)
