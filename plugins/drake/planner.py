"""The "drake" motion planner: pick-and-place steps -> checked, timed IRB120 motion.

Every step becomes seven items::

    approach (above the pick) -> grasp (descend) -> close -> lift -> transfer (above
    the place) -> place (descend) -> open -> retreat

Only the yaw of a step's pick and place poses is read: the tool always points down,
its yaw at the pick is whatever the arm reaches best (suction does not care), and the
part turns by the yaw difference between the place and the pick poses. The cup goes on
the part's centre; when every configuration there collides (a part against a container
wall the shaft would hit), on the nearest point of its top face within ``CUP_OFFSETS_M``
that works, and the part is set down with that offset, so its centre lands on the place.
While carried, the part is attached to the tool as collision geometry (its bottom raised
by ``CARRY_MARGIN_M``, so setting it down on a floor is not a collision).

Collision checking is Drake's SceneGraphCollisionChecker over the arm, tool and table,
with the scene's objects added per job; the object being picked is left out of the
world for the descent to it, and the object just placed for the retreat from it.
Paths: straight joint-space edges when collision-free and inside the workspace, else
RRT-Connect with shortcuts (:mod:`mlmd_plugins.drake.paths`). Timing: the time-optimal
trapezoid of each straight segment (:mod:`mlmd_plugins.drake.timing`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from mlmd_plugins.drake.cell import (
    PAYLOAD_BODY,
    build_robot_diagram,
    collision_solid,
    object_parts,
)
from mlmd_plugins.drake.ik import TcpIk
from mlmd_plugins.drake.paths import connect
from mlmd_plugins.drake.robot import home, joint_limits, speed_limits
from mlmd_plugins.drake.timing import time_polyline
from pydrake.common import Parallelism
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.planning import RobotCollisionType, SceneGraphCollisionChecker

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import CellConfig, ConfigError
from mlmd.goals import inside_by
from mlmd.model import ActionSequence, DetectedScene, GripperCommand, JointTrajectory, Move, PickPlace, Plan
from mlmd.shapes import shape_of
from mlmd.standing import standing_heights, support_under

#: the carried part's collision bottom sits this far above its real bottom.
CARRY_MARGIN_M = 0.008
#: a straight descent may stray this far from the vertical line before it is split.
#: A joint-space line over the 8 cm approach strays 2-3 mm at its middle and not at its
#: ends; splitting costs an IK solve and a stop mid-descent, so only worse is split.
DESCENT_TOLERANCE_M = 0.004
#: When the tool cannot come down on a part's centre (the part lies against a container
#: wall the shaft would hit), the cup goes this far off the centre, in any of
#: ``CUP_DIRECTIONS`` directions, nearest first (m)...
CUP_OFFSETS_M = (0.004, 0.008)
CUP_DIRECTIONS = 8
#: ...keeping its centre this far inside the part's outline, so the lip seals on the top.
CUP_EDGE_M = 0.008


@dataclass(frozen=True)
class PlannerOptions:
    """The planner's settings (``stages.planner.settings`` in the cell config)."""

    approach_height_m: float = 0.08
    padding_m: float = 0.004
    edge_step_rad: float = 0.04
    accel_factor: float = 2.0  # axis acceleration = factor x axis speed, per second
    sample_dt_s: float = 0.02
    ik_restarts: int = 6
    rrt_iterations: int = 1500
    clearance_influence_m: float = 0.05
    #: yaw-given IK targets this near the seed's TCP are solved by Newton steps first (0: never)
    newton_reach_m: float = 0.1
    seed: int = 0

    @staticmethod
    def from_settings(settings, cell: CellConfig) -> PlannerOptions:
        values = {}
        fields = PlannerOptions.__dataclass_fields__
        for key, value in settings.items():
            where = f"stages.planner.settings.{key}"
            if key not in fields:
                raise ConfigError(cell.source, where, f"unknown setting; expected one of {sorted(fields)}")
            kind = int if key in ("ik_restarts", "rrt_iterations", "seed") else float
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or (kind is int and value != int(value))
            ):
                raise ConfigError(
                    cell.source,
                    where,
                    f"expected {'an integer' if kind is int else 'a number'}, got {value!r}",
                )
            positive = key in ("edge_step_rad", "sample_dt_s", "accel_factor")
            if (positive and value <= 0) or (key != "seed" and value < 0):
                bound = "> 0" if positive else ">= 0"
                raise ConfigError(cell.source, where, f"expected a number {bound}, got {value!r}")
            values[key] = kind(value)
        return PlannerOptions(**values)


class DrakePlanner(Component):
    """Implements :class:`mlmd.components.MotionPlanner` with Drake."""

    name = "drake"

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell
        self.options = PlannerOptions.from_settings(context.settings, context.cell)
        self.checker: SceneGraphCollisionChecker | None = None

    def configure(self) -> None:
        """Build the arm + tool + table plant and its collision checker once."""
        o, robot = self.options, self.cell.robot
        diagram, self.handles = build_robot_diagram(self.cell)
        self.checker = SceneGraphCollisionChecker(
            model=diagram,
            robot_model_instances=[self.handles.instance],
            edge_step_size=o.edge_step_rad,
            env_collision_padding=o.padding_m,
            self_collision_padding=0.0,
            # one context: every check here is serial, and each scene object added per job
            # is copied into every context (2 contexts: 0.57 ms an added shape, 1: 0.43)
            implicit_context_parallelism=Parallelism(False),
        )
        self.plant = self.checker.plant()
        self.context = self.plant.CreateDefaultContext()
        self.payload = self.plant.GetBodyByName(PAYLOAD_BODY, self.handles.instance)
        self._filter_like_flange(self.payload)
        self.lower, self.upper = joint_limits(robot)
        self.vmax = speed_limits(robot)
        self.amax = self.vmax * o.accel_factor
        self.rng = np.random.default_rng(o.seed)
        self.q_home = home(robot)
        self.ik = TcpIk(
            self.plant,
            self.handles,
            self.lower,
            self.upper,
            o.ik_restarts,
            self.rng,
            home=self.q_home,
            newton_reach_m=o.newton_reach_m,
        )

    # ----------------------------------------------------------------- kinematics

    def _filter_like_flange(self, payload) -> None:
        """The payload collides with what the flange collides with, and with nothing of the
        arm the flange may touch (it was the flange's own shape before)."""
        checker, flange = self.checker, self.handles.flange
        for index in self.plant.GetBodyIndices(self.handles.instance):
            body = self.plant.get_body(index)
            if body.index() in (payload.index(), flange.index()):
                continue
            filtered = checker.IsCollisionFilteredBetween(flange, body)
            checker.SetCollisionFilteredBetween(payload, body, filtered)
        checker.SetCollisionFilteredBetween(payload, flange, True)

    def tcp_pose(self, q: np.ndarray) -> RigidTransform:
        self.plant.SetPositions(self.context, q)
        return self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(), self.handles.tcp)

    def flange_pose(self, q: np.ndarray) -> RigidTransform:
        self.plant.SetPositions(self.context, q)
        return self.plant.EvalBodyPoseInWorld(self.context, self.handles.flange)

    def tcp_positions(self, positions: np.ndarray) -> np.ndarray:
        return np.array([self.tcp_pose(q).translation() for q in positions])

    # ----------------------------------------------------------------- planning

    def plan(self, actions: ActionSequence, scene: DetectedScene) -> Plan:
        """Plan every step of ``actions`` in ``scene``; ``StageError`` names a step that fails."""
        if self.checker is None:
            self.configure()
        return _Job(self, scene).run(actions)


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def _yaw(R: RotationMatrix) -> float:
    m = R.matrix()
    return math.atan2(m[1, 0], m[0, 0])


class _Job:
    """The state of one plan: where each object is now, what the tool holds, the items."""

    def __init__(self, planner: DrakePlanner, scene: DetectedScene) -> None:
        self.p = planner
        self.scene = scene
        self.cell = planner.cell
        # current (top-face centre, yaw) of every object; updated as steps move them
        self.where = {i: (np.array(o.position, float), o.yaw) for i, o in enumerate(scene.objects)}
        self.heights = standing_heights(scene, self.cell.table.height)
        self.items: list = []
        self.min_clearance = math.inf
        self.timings: dict[str, float] = {"ik_s": 0.0, "paths_s": 0.0, "timing_s": 0.0, "checks_s": 0.0}
        checker = planner.checker
        checker.RemoveAllAddedCollisionShapes()
        for i in self.where:
            self._add_object(i)

    # world bookkeeping
    def _group(self, i: int) -> str:
        return f"object_{i}"

    def _add_object(self, i: int) -> None:
        obj = self.scene.objects[i]
        position, yaw = self.where[i]
        world = self.p.plant.world_body()
        for part in object_parts(obj, f"object_{i}", self.heights[i], position, yaw):
            self.p.checker.AddCollisionShapeToBody(self._group(i), world, part.shape, part.pose)

    def _remove_object(self, i: int) -> None:
        self.p.checker.RemoveAllAddedCollisionShapes(self._group(i))

    def _attach(self, i: int, q_grasp: np.ndarray) -> RigidTransform:
        """Attach object i to the payload body as it lies now; returns X_TO (TCP -> object top)."""
        obj = self.scene.objects[i]
        position, yaw = self.where[i]
        X_WO = RigidTransform(RotationMatrix.MakeZRotation(yaw), position)
        X_FO = self.p.flange_pose(q_grasp).inverse() @ X_WO
        solid = collision_solid(
            shape_of(obj.class_name), CARRY_MARGIN_M - self.heights[i], 0.0, f"carried_{i}"
        )
        self.p.checker.AddCollisionShapeToBody("carried", self.p.payload, solid, X_FO)
        return self.p.tcp_pose(q_grasp).inverse() @ X_WO

    def _detach_at(self, i: int, q_place: np.ndarray, X_TO: RigidTransform) -> None:
        self.p.checker.RemoveAllAddedCollisionShapes("carried")
        X_WO = self.p.tcp_pose(q_place) @ X_TO
        x, y, _ = X_WO.translation()
        others = [
            dataclasses.replace(o, position=tuple(self.where[k][0]), yaw=self.where[k][1])
            for k, o in enumerate(self.scene.objects)
            if k != i
        ]
        z = support_under(x, y, others, self.cell.table.height) + self.heights[i]
        self.where[i] = (np.array([x, y, z]), _yaw(X_WO.rotation()))

    # steps
    def run(self, actions: ActionSequence) -> Plan:
        q = self.p.q_home.copy()
        if not self.p.checker.CheckConfigCollisionFree(q):
            raise StageError("the start configuration (robot.home_deg) is in collision with the scene")
        for index, step in enumerate(actions.steps):
            q = self._step(index, step, q)
        checks = {
            "collision_free": True,
            "min_clearance_m": float(self.min_clearance),
            "joint_limits": True,
            "speed_limits": True,
            "acceleration_limits": True,
            "workspace": True,
            "padding_m": self.p.options.padding_m,
            "edge_step_rad": self.p.options.edge_step_rad,
            "clearance_influence_m": self.p.options.clearance_influence_m,
            "timings_s": dict(self.timings),
        }
        return Plan(steps=tuple(actions.steps), items=tuple(self.items), planner="drake", checks=checks)

    def _fail(self, index: int, phase: str, step: PickPlace, reason: str) -> StageError:
        return StageError(f"step {index} ({phase}, {step.object_class}): {reason}")

    def _step(self, index: int, step: PickPlace, q: np.ndarray) -> np.ndarray:
        objects = self.scene.objects
        if not 0 <= step.object_index < len(objects):
            raise self._fail(
                index,
                "approach",
                step,
                f"object_index {step.object_index} is not in the scene ({len(objects)} objects)",
            )
        i = step.object_index
        obj = objects[i]
        if obj.class_name != step.object_class:
            raise self._fail(
                index, "approach", step, f"object {i} is a {obj.class_name}, not a {step.object_class}"
            )
        if shape_of(obj.class_name).container:
            raise self._fail(index, "approach", step, "containers are not picked")
        up = np.array([0.0, 0.0, self.p.options.approach_height_m])
        pick = np.array(step.pick.position, float)
        place = np.array(step.place.position, float)
        turn = _wrap(step.place.yaw() - step.pick.yaw())
        free = self.p.checker.CheckConfigCollisionFree

        cup, q_above_pick, q_grasp = self._grasp(index, step, pick, up, q)
        pick = pick + cup
        place = place + RotationMatrix.MakeZRotation(turn).multiply(cup)  # the part turns about its centre
        yaw = _yaw(self.p.tcp_pose(q_above_pick).rotation())
        self._move(index, "approach", step, self._free_path(index, "approach", step, q, q_above_pick))

        self._remove_object(i)  # the cup touches it: not an obstacle for the descent
        self._move(
            index,
            "grasp",
            step,
            self._descent(index, "grasp", step, q_above_pick, q_grasp, pick + up, pick, yaw),
        )
        self.items.append(GripperCommand(index, closed=True))

        X_TO = self._attach(i, q_grasp)
        # Lifted straight up, the part sweeps only the column above where it lies: the
        # container walls it lies against (or, by a millimetre's detection error, into)
        # are not in the way. The arm and tool stay checked against everything.
        world = self.p.plant.world_body()
        self.p.checker.SetCollisionFilteredBetween(self.p.payload, world, True)
        try:
            self._move(
                index,
                "lift",
                step,
                self._descent(index, "lift", step, q_grasp, q_above_pick, pick, pick + up, yaw),
            )
        finally:
            self.p.checker.SetCollisionFilteredBetween(self.p.payload, world, False)
        place_yaw = yaw + turn
        q_above_place = self._ik(index, "transfer", step, place + up, place_yaw, q_above_pick, free)
        self._move(
            index, "transfer", step, self._free_path(index, "transfer", step, q_above_pick, q_above_place)
        )
        q_place = self._ik(index, "place", step, place, place_yaw, q_above_place, free)
        self._move(
            index,
            "place",
            step,
            self._descent(index, "place", step, q_above_place, q_place, place + up, place, place_yaw),
        )
        self.items.append(GripperCommand(index, closed=False))

        self._detach_at(i, q_place, X_TO)
        self._move(
            index,
            "retreat",
            step,
            self._descent(index, "retreat", step, q_place, q_above_place, place, place + up, place_yaw),
        )
        self._add_object(i)  # now an obstacle where it was put down
        return q_above_place

    def _grasp(
        self, index: int, step: PickPlace, pick: np.ndarray, up: np.ndarray, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cup offset from the part's centre, configuration above it, at it). The centre
        first; when no configuration at it is free, the nearest point of the part's top
        face the tool can come down on; none, and the centre's failure fails the step."""
        i = step.object_index
        free = self.p.checker.CheckConfigCollisionFree
        q_above = self._ik(index, "approach", step, pick + up, None, q, free)
        yaw = _yaw(self.p.tcp_pose(q_above).rotation())
        self._remove_object(i)  # the cup touches it: not an obstacle at the grasp
        try:
            q_at = self._solve(pick, yaw, q_above, free)
            if q_at is not None:
                return np.zeros(3), q_above, q_at
            for cup in self._cup_offsets(i, pick):
                # the approach is checked again with the part back, on its path
                q_off = self._solve(pick + cup + up, None, q, free)
                if q_off is None:
                    continue
                q_at = self._solve(pick + cup, _yaw(self.p.tcp_pose(q_off).rotation()), q_off, free)
                if q_at is not None:
                    return cup, q_off, q_at
            # nowhere: the centre's reason (out of reach, or every solution collides)
            return np.zeros(3), q_above, self._ik(index, "grasp", step, pick, yaw, q_above, free)
        finally:
            self._add_object(i)

    def _cup_offsets(self, i: int, pick: np.ndarray) -> list[np.ndarray]:
        """Off-centre cup positions on part ``i``'s top face, nearest first."""
        obj = self.scene.objects[i]
        _, yaw = self.where[i]
        outline = shape_of(obj.class_name).placed(pick[0], pick[1], yaw)
        out = []
        for r in CUP_OFFSETS_M:
            for k in range(CUP_DIRECTIONS):
                a = 2 * math.pi * k / CUP_DIRECTIONS
                cup = np.array([r * math.cos(a), r * math.sin(a), 0.0])
                if inside_by(pick[:2] + cup[:2], outline, CUP_EDGE_M):
                    out.append(cup)
        return out

    def _solve(self, position, yaw, seed, accept) -> np.ndarray | None:
        """An IK solution (see ``TcpIk.solve``), its time counted."""
        t0 = time.perf_counter()
        q = self.p.ik.solve(position, yaw, seed, accept)
        self.timings["ik_s"] += time.perf_counter() - t0
        return q

    def _ik(self, index, phase, step, position, yaw, seed, accept) -> np.ndarray:
        """IK for a phase's target, failing the job with the step's name when impossible."""
        found = []

        def ok(q):
            found.append(q)
            return accept(q)

        q = self._solve(position, yaw, seed, ok)
        if q is None:
            where = "({:.3f}, {:.3f}, {:.3f}) m".format(*position)
            if found:
                raise self._fail(index, phase, step, f"every IK solution for the TCP at {where} collides")
            raise self._fail(
                index,
                phase,
                step,
                f"the TCP at {where} pointing down is out of reach within the joint limits",
            )
        return q

    def _valid_edge(self, qa, qb) -> bool:
        if not self.p.checker.CheckEdgeCollisionFree(qa, qb):
            return False
        n = max(2, int(np.ceil(np.max(np.abs(qb - qa)) / 0.1)) + 1)
        tcp = self.p.tcp_positions([qa + s * (qb - qa) for s in np.linspace(0, 1, n)])
        return not self.cell.workspace.outside(tcp, 1e-3).size

    def _free_path(self, index, phase, step, qa, qb) -> list[np.ndarray]:
        t0 = time.perf_counter()
        o = self.p.options
        path = connect(qa, qb, self._valid_edge, self.p.lower, self.p.upper, self.p.rng, o.rrt_iterations)
        self.timings["paths_s"] += time.perf_counter() - t0
        if path is None:
            raise self._fail(
                index,
                phase,
                step,
                f"no collision-free path inside the workspace (RRT-Connect, {o.rrt_iterations} iterations)",
            )
        return path

    def _descent(self, index, phase, step, qa, qb, pa, pb, yaw, depth: int = 0) -> list[np.ndarray]:
        """A near-Cartesian straight line: joint-space edges split at IK midpoints until
        the TCP strays less than DESCENT_TOLERANCE_M from the segment pa -> pb."""
        t0 = time.perf_counter()
        mid_q = (qa + qb) / 2
        mid_p = (pa + pb) / 2
        stray = np.linalg.norm(self.p.tcp_pose(mid_q).translation() - mid_p)
        self.timings["paths_s"] += time.perf_counter() - t0
        if stray > DESCENT_TOLERANCE_M and depth < 3:
            q_mid = self._ik(index, phase, step, mid_p, yaw, mid_q, lambda q: True)
            left = self._descent(index, phase, step, qa, q_mid, pa, mid_p, yaw, depth + 1)
            right = self._descent(index, phase, step, q_mid, qb, mid_p, pb, yaw, depth + 1)
            return left[:-1] + right
        if not self.p.checker.CheckEdgeCollisionFree(qa, qb):
            raise self._fail(index, phase, step, "the straight move collides with the scene")
        return [qa, qb]

    def _clearance(self, q: np.ndarray, bound: float = math.inf) -> float:
        """The smallest true gap between the robot (with what it holds) and anything else,
        up to the influence distance, or a number >= ``bound`` when it is not below it.
        Drake reports environment gaps less the padding, so its smallest distance is a
        lower bound; sorting out which are environment gaps is most of the cost, and only
        worth it when that bound is below ``bound``. For the same reason only the pairs
        nearer than ``bound`` need measuring at all: Drake is asked for those alone, which
        on a plan's later samples (the bound is then the plan's smallest gap so far) skips
        most of its distance queries."""
        o = self.p.options
        c = self.p.checker.CalcRobotClearance(q, min(o.clearance_influence_m, bound))
        d = c.distances()
        if not len(d):
            return o.clearance_influence_m
        lowest = float(np.min(d))
        if lowest >= bound:
            return lowest
        env = np.array([t == RobotCollisionType.kEnvironmentCollision for t in c.collision_types()])
        return float(np.min(d + np.where(env, o.padding_m, 0.0)))

    def _move(self, index: int, phase: str, step: PickPlace, waypoints: list[np.ndarray]) -> None:
        p, o = self.p, self.p.options
        t0 = time.perf_counter()
        times, positions = time_polyline(waypoints, p.vmax, p.amax, o.sample_dt_s)
        t1 = time.perf_counter()
        tcp = p.tcp_positions(positions)
        outside = self.cell.workspace.outside(tcp, 1e-3)
        if outside.size:
            k = int(outside[0])
            where = "({:.3f}, {:.3f}, {:.3f}) m".format(*tcp[k])
            raise self._fail(
                index, phase, step, f"the TCP leaves the workspace at {where} (t = {times[k]:.2f} s)"
            )
        for q in positions:
            self.min_clearance = min(self.min_clearance, self._clearance(q, self.min_clearance))
        self.timings["timing_s"] += t1 - t0
        self.timings["checks_s"] += time.perf_counter() - t1
        self.items.append(Move(index, phase, JointTrajectory(times, positions), tcp_positions=tcp))
