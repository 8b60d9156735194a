"""The "drake_sim" backend's ``mode: dynamic``: the plan run in a discrete-time simulation.

One MultibodyPlant, stepped every ``TIME_STEP_S`` (1 ms) with the SAP contact solver:

* The arm is the IRB120 of :mod:`mlmd_plugins.drake.robot` with an actuator on every
  joint, each driven by the plant's own PD controller towards the plan's joint positions
  and velocities (a TrajectorySource, linear between the plan's samples). SAP treats
  these controllers implicitly, so stiff gains are stable at this step. Gravity is off for
  the arm: the robot's controller compensates it, and the servos only have the motion's
  own dynamics and the held part's weight to correct. The report's detail gives the
  largest TCP tracking error seen (0.02 mm on the tests' plans).
* The table and the containers are rigid and fixed; every other object is a free body of
  ``PART_DENSITY_KG_M3`` with the mass and inertia of its outline's convex hull (extruded
  to its height). Its compliant hydroelastic contact geometry is that hull with at most
  ``HULL_VERTICES`` vertices (within 0.3 mm of the outline; with all 48 of its vertices a
  round part made a step cost three times as much).
* Suction: every part has a weld constraint to a "cup" body, all inactive. The cup body
  hangs on the flange by a locked 6-dof joint. When the plan closes the cup and the seal
  rule of the kinematic mode finds a part's top face under it (:func:`part_under_cup`,
  on the simulated poses, the part lying within ``SEAL_TILT_RAD`` of flat), the cup joint
  is set to where that part is in the flange frame and its weld is switched on: the part
  is held as it lay, with no jump. Opening switches it off and the part falls and settles
  on whatever is under it: the table, another part, a container's floor.
* After the last item the world settles (until every part is still, ``SETTLE_*``).

The report's poses come from the simulated bodies: each part's frame is its top-face
centre (z up, as the detector reports it), containers unchanged. A put-down's entry in
``releases`` is where the part lies at the next grasp, or at the end, once it has settled.

``stop()`` takes effect within ``CHUNK_STEPS`` steps (20 ms) of simulated time: the
simulator advances in chunks of that length and the flag is checked between them.

Cost, measured with ``OMP_NUM_THREADS=1 python -m mlmd_plugins.drake.dynamic`` (best of
3, on the 2-core build machine shared with other jobs, load average ~6): one pick-and-place
(a pentagon into a container, 8 items, 3.43 s of motion, 3.53 s simulated with the
settling) takes 1.07-1.25 s of wall time against 0.012 s for kinematic playback, about 90
times as much; most of it is the arm's own stepping (0.2 ms a step with no parts).
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass

import cv2
import numpy as np
from mlmd_plugins.drake.cell import TABLE_THICKNESS_M, container_pieces, extruded
from mlmd_plugins.drake.robot import JOINT_NAMES, add_irb120, home
from mlmd_plugins.drake.simparts import (
    PartState,
    Run,
    no_part_note,
    part_under_cup,
    parts_of,
    register_visuals,
    yaw_of,
)
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    CollisionFilterDeclaration,
    GeometrySet,
    Meshcat,
    MeshcatVisualizer,
    ProximityProperties,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.multibody.tree import (
    CalcSpatialInertia,
    PdControllerGains,
    QuaternionFloatingJoint,
    SpatialInertia,
    UnitInertia,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from mlmd.components import StageError
from mlmd.config import CellConfig
from mlmd.model import DetectedScene, GripperCommand, Move, Plan, Pose
from mlmd.shapes import shape_of

TIME_STEP_S = 1e-3
#: simulated time between two looks at the stop flag (and at the tracking error)
CHUNK_STEPS = 20
#: joint servo gains (N m/rad, N m s/rad): the TCP stays within a fraction of a mm of the plan
SERVO_P, SERVO_D = 1.0e5, 1.0e3
#: printed or wooden toy parts
PART_DENSITY_KG_M3 = 700.0
#: hydroelastic modulus of the parts (a stiff plastic); table and containers are rigid
PART_MODULUS_PA = 1.0e7
FRICTION = CoulombFriction(0.6, 0.5)
#: a part's contact hull keeps at most this many of its outline's hull vertices: with a
#: round part's 48 a step took 1.4 ms, with 16 it takes 0.5 ms, 0.3 mm off the outline
HULL_VERTICES = 16
#: the cup seals only on a part lying within this angle of flat
SEAL_TILT_RAD = 0.2
#: the world has settled when no part moves faster than this, after at least the minimum
SETTLE_SPEED_M_S, SETTLE_SPIN_RAD_S = 2e-3, 0.05
SETTLE_MIN_S, SETTLE_MAX_S = 0.1, 1.0


def coarse_hull(outline: np.ndarray, most: int = HULL_VERTICES) -> np.ndarray:
    """The outline's convex hull with at most ``most`` of its vertices, evenly spread."""
    hull = cv2.convexHull(outline.astype(np.float32)).reshape(-1, 2).astype(float)
    if len(hull) <= most:
        return hull
    return hull[np.round(np.linspace(0, len(hull), most, endpoint=False)).astype(int)]


@dataclass(frozen=True)
class Timeline:
    """The plan laid out on one clock: the arm's joint trajectory and when each item ends."""

    trajectory: PiecewisePolynomial
    ends: tuple[float, ...]


def timeline(plan: Plan, q_start: np.ndarray) -> Timeline:
    """The moves one after another (each starts where the last ended); gripper commands
    take no time."""
    times: list[float] = []
    samples: list[np.ndarray] = []
    ends: list[float] = []
    clock = 0.0
    for k, item in enumerate(plan.items):
        if isinstance(item, Move):
            t, q = item.trajectory.times, item.trajectory.positions
            for tk, qk in zip(t - t[0] + clock, q, strict=True):
                if times and tk <= times[-1] + 1e-9:
                    continue  # a move's first sample is where the last one ended
                times.append(float(tk))
                samples.append(np.asarray(qk, float))
            clock += item.trajectory.duration
        elif not isinstance(item, GripperCommand):
            raise StageError(f"plan item {k}: unknown kind {type(item).__name__}")
        ends.append(clock)
    if len(times) < 2:  # no motion: hold where the arm is
        q = samples[0] if samples else q_start
        times, samples = [0.0, 1.0], [q, q]
    return Timeline(PiecewisePolynomial.FirstOrderHold(times, np.array(samples).T), tuple(ends))


class DynamicCell:
    """The plant for one run: arm, fixed cell, free parts, suction cup; and its simulator."""

    def __init__(
        self, cell: CellConfig, parts: list[PartState], plan: Timeline, meshcat: Meshcat | None
    ) -> None:
        self.parts = parts
        builder = DiagramBuilder()
        config = MultibodyPlantConfig(
            time_step=TIME_STEP_S,
            discrete_contact_approximation="sap",
            contact_model="hydroelastic_with_fallback",
        )
        plant, scene_graph = AddMultibodyPlant(config, builder)
        self.plant = plant
        self.handles = add_irb120(plant, Parser(plant), cell.robot.tool)
        for name in JOINT_NAMES:
            actuator = plant.AddJointActuator(
                f"{name}_servo", plant.GetJointByName(name, self.handles.instance)
            )
            actuator.set_controller_gains(PdControllerGains(p=SERVO_P, d=SERVO_D))
        plant.set_gravity_enabled(self.handles.instance, False)  # the robot controller's job
        self._add_fixed(cell)
        instance = plant.AddModelInstance("parts")
        self.bodies = {i: self._add_free(instance, i, p) for i, p in enumerate(parts) if not p.container}
        cup_instance = plant.AddModelInstance("suction_cup")
        plant.set_gravity_enabled(cup_instance, False)
        self.cup = plant.AddRigidBody(
            "cup", cup_instance, SpatialInertia(1e-3, np.zeros(3), UnitInertia.SolidSphere(0.01))
        )
        self.cup_joint = plant.AddJoint(
            QuaternionFloatingJoint("cup_mount", self.handles.flange.body_frame(), self.cup.body_frame())
        )
        self.welds = {
            i: plant.AddWeldConstraint(self.cup, RigidTransform(), body, RigidTransform())
            for i, body in self.bodies.items()
        }
        plant.Finalize()
        # the arm's own links: the planner keeps them apart; their boxes overlap at the joints
        arm = GeometrySet(
            [plant.GetBodyFrameIdOrThrow(b) for b in plant.GetBodyIndices(self.handles.instance)]
        )
        scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeWithin(arm))
        # the PD acts on the state at the step's end: lead the plan by a step, or the arm lags
        lead = plan.trajectory.Clone()
        lead.shiftRight(-TIME_STEP_S)
        source = builder.AddSystem(TrajectorySource(lead, 1, True))
        builder.Connect(source.get_output_port(), plant.get_desired_state_input_port(self.handles.instance))
        if meshcat is not None:
            meshcat.Delete()
            MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = plant.GetMyMutableContextFromRoot(self.simulator.get_mutable_context())
        self.trajectory = plan.trajectory
        self._fk = plant.CreateDefaultContext()  # the plan's arm, for the tracking error
        self.steps = 0
        self._initial_state()

    # ----------------------------------------------------------------- building

    def _add_fixed(self, cell: CellConfig) -> None:
        """Table and containers on one body welded to the world. Not on the world body
        itself: locking a joint (the cup's) crashes Drake 1.51 when contact involves
        world-body geometry (drake#24773)."""
        plant = self.plant
        fixed = plant.AddRigidBody(
            "cell_fixtures", plant.AddModelInstance("fixtures"), SpatialInertia.SolidSphereWithMass(1.0, 0.1)
        )
        plant.WeldFrames(plant.world_frame(), fixed.body_frame())
        rigid = ProximityProperties()
        AddContactMaterial(friction=FRICTION, properties=rigid)
        AddRigidHydroelasticProperties(properties=rigid)
        t = cell.table
        X = RigidTransform([t.centre[0], t.centre[1], t.height - TABLE_THICKNESS_M / 2])
        box = Box(t.size[0], t.size[1], TABLE_THICKNESS_M)
        plant.RegisterCollisionGeometry(fixed, X, box, "table_collision", rigid)
        plant.RegisterVisualGeometry(fixed, X, box, "table_visual", np.array([0.75, 0.7, 0.6, 1.0]))
        for i, p in enumerate(self.parts):
            if p.container:
                X_WO = p.transform()
                for k, (piece, X_OP) in enumerate(container_pieces(shape_of(p.class_name))):
                    plant.RegisterCollisionGeometry(fixed, X_WO @ X_OP, piece, f"part_{i}_{k}", rigid)
                register_visuals(plant, fixed, X_WO, i, p)

    def _add_free(self, instance, i: int, part: PartState):
        """A part as a free body, its frame at its top-face centre."""
        shape = shape_of(part.class_name)
        hull = extruded(shape, -part.height, 0.0, f"part_{i}_hull")
        inertia = CalcSpatialInertia(hull, PART_DENSITY_KG_M3)
        body = self.plant.AddRigidBody(f"part_{i}_{part.class_name}", instance, inertia)
        props = ProximityProperties()
        AddContactMaterial(friction=FRICTION, properties=props)
        AddCompliantHydroelasticProperties(part.height, PART_MODULUS_PA, props)
        coarse = dataclasses.replace(shape, outline=coarse_hull(shape.outline))
        contact = extruded(coarse, -part.height, 0.0, f"part_{i}_contact")
        self.plant.RegisterCollisionGeometry(body, RigidTransform(), contact, f"part_{i}_collision", props)
        register_visuals(self.plant, body, RigidTransform(), i, part)
        return body

    def _initial_state(self) -> None:
        plant, ctx = self.plant, self.context
        plant.SetPositions(
            ctx, self.handles.instance, self.trajectory.value(self.trajectory.start_time())[:, 0]
        )
        for i, body in self.bodies.items():
            plant.SetFreeBodyPose(ctx, body, self.parts[i].transform())
        self.cup_joint.Lock(ctx)
        for weld in self.welds.values():
            plant.SetConstraintActiveStatus(ctx, weld, False)

    # ----------------------------------------------------------------- state

    @property
    def time(self) -> float:
        """The time of the state: that of the end of the last step taken."""
        return self.steps * TIME_STEP_S

    def advance_to_step(self, n: int) -> None:
        """Take steps until ``n`` of them are done. The simulator stops between two steps,
        never on one: which side of an update a float time falls on would be chance."""
        self.simulator.AdvanceTo((n - 0.5) * TIME_STEP_S)
        self.steps = n

    def tcp_pose(self) -> RigidTransform:
        return self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(), self.handles.tcp)

    def part_state(self, i: int) -> PartState:
        """Part ``i`` where the simulation has it now (containers do not move)."""
        p = self.parts[i]
        if i not in self.bodies:
            return p
        X = self.plant.EvalBodyPoseInWorld(self.context, self.bodies[i])
        return PartState(p.class_name, X.translation().copy(), yaw_of(X.rotation()), p.height, p.container)

    def pose(self, i: int) -> Pose:
        """The pose to report for object ``i``: its simulated frame (a container's, fixed)."""
        if i not in self.bodies:
            return self.parts[i].pose()
        return Pose.from_matrix(self.plant.EvalBodyPoseInWorld(self.context, self.bodies[i]).GetAsMatrix4())

    def flat(self, i: int) -> bool:
        """Whether part ``i`` lies within ``SEAL_TILT_RAD`` of flat."""
        z = self.plant.EvalBodyPoseInWorld(self.context, self.bodies[i]).rotation().col(2)
        return bool(z[2] >= np.cos(SEAL_TILT_RAD))

    def still(self) -> bool:
        """Whether every part has come to rest."""
        for body in self.bodies.values():
            V = self.plant.EvalBodySpatialVelocityInWorld(self.context, body)
            if (
                np.linalg.norm(V.translational()) > SETTLE_SPEED_M_S
                or np.linalg.norm(V.rotational()) > SETTLE_SPIN_RAD_S
            ):
                return False
        return True

    def tracking_error(self) -> float:
        """How far the TCP is from where the plan has it at this instant (metres)."""
        q_plan = self.trajectory.value(self.time)[:, 0]
        return float(np.linalg.norm(self.tcp_pose().translation() - self._planned_tcp(q_plan)))

    def _planned_tcp(self, q: np.ndarray) -> np.ndarray:
        self.plant.SetPositions(self._fk, self.handles.instance, q)
        return self.plant.CalcRelativeTransform(
            self._fk, self.plant.world_frame(), self.handles.tcp
        ).translation()

    # ----------------------------------------------------------------- suction

    def grasp(self) -> int | None:
        """Seal the cup on the part under it, as it lies; None when there is none."""
        X_WT = self.tcp_pose()
        now = [self.part_state(i) for i in range(len(self.parts))]
        i = part_under_cup(X_WT, now, [k for k in self.bodies if not self.flat(k)])
        if i is None:
            return None
        X_WF = self.plant.EvalBodyPoseInWorld(self.context, self.handles.flange)
        X_WP = self.plant.EvalBodyPoseInWorld(self.context, self.bodies[i])
        self.cup_joint.SetPose(self.context, X_WF.inverse() @ X_WP)
        self.plant.SetConstraintActiveStatus(self.context, self.welds[i], True)
        return i

    def release(self, i: int) -> None:
        """Let go of part ``i``: its weld off, gravity takes it."""
        self.plant.SetConstraintActiveStatus(self.context, self.welds[i], False)


def simulate(
    cell: CellConfig,
    plan: Plan,
    scene: DetectedScene,
    meshcat: Meshcat | None,
    stop: threading.Event,
    realtime_factor: float = 0.0,
) -> Run:
    """Run ``plan`` in the dynamic cell rebuilt from ``scene`` until done or ``stop`` is set."""
    layout = timeline(plan, home(cell.robot))
    world = DynamicCell(cell, parts_of(scene, cell.table.height), layout, meshcat)
    if realtime_factor > 0:
        world.simulator.set_target_realtime_rate(realtime_factor)
    world.simulator.Initialize()
    notes: list[str] = []
    releases: list[tuple[int, Pose]] = []
    settling: list[int] = []  # put down, their resting pose not yet taken
    held: int | None = None
    worst = 0.0
    executed = 0

    def run_until(t_end: float) -> bool:
        nonlocal worst
        n_end = round(t_end / TIME_STEP_S)
        while world.steps < n_end:
            if stop.is_set():
                return False
            advance(min(world.steps + CHUNK_STEPS, n_end))
            worst = max(worst, world.tracking_error())
        return True

    def advance(n: int) -> None:
        try:
            world.advance_to_step(n)
        except RuntimeError as exc:
            # SAP gives up on some stiff contacts (seen with a part among container walls):
            # the job fails with where and why, the plan having been sent nowhere else
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise StageError(
                f"dynamic simulation: the contact solver failed at t = {world.time:.3f} s, during plan "
                f"item {executed} of {len(plan.items)}: {first}"
            ) from exc

    def take_releases() -> None:
        releases.extend((i, world.pose(i)) for i in settling)
        settling.clear()

    completed = True
    for item, end in zip(plan.items, layout.ends, strict=True):
        if not run_until(end) or stop.is_set():
            completed = False
            break
        if isinstance(item, GripperCommand):
            if item.closed and held is None:
                take_releases()
                held = world.grasp()
                if held is None:
                    notes.append(no_part_note(item.step_index, world.tcp_pose()))
            elif not item.closed and held is not None:
                world.release(held)
                settling.append(held)
                held = None
        executed += 1
    if completed:
        done = world.steps
        while world.steps < done + round(SETTLE_MAX_S / TIME_STEP_S) and not stop.is_set():
            advance(world.steps + CHUNK_STEPS)
            if world.steps >= done + round(SETTLE_MIN_S / TIME_STEP_S) and world.still():
                break
    take_releases()
    notes.append(f"dynamic: {world.time:.2f} s simulated, the TCP within {worst * 1e3:.2f} mm of the plan")
    final = {i: world.pose(i) for i in range(len(world.parts))}
    return Run(completed, executed, final, tuple(releases), tuple(notes))


def _measure_cost(repeats: int = 3) -> None:
    """Print the wall time of one pick-and-place (a pentagon into a container, the plan of
    tests/test_drake_dynamic.py) in each mode: ``python -m mlmd_plugins.drake.dynamic``."""
    import time
    from pathlib import Path

    from mlmd_plugins.drake.backend import DrakeSimBackend
    from mlmd_plugins.drake.planner import DrakePlanner
    from mlmd_plugins.drake.scenes import default_cell, into_containers, make_object, scene_of

    from mlmd.components import ComponentContext

    cell = default_cell()
    scene = scene_of(
        cell,
        [
            make_object(cell, "white_container", 0.42, 0.14, 0.2),
            make_object(cell, "pentagon", 0.36, -0.12, 0.7),
        ],
    )
    planner = DrakePlanner(ComponentContext(cell, {}, Path("/tmp/unused"), "drake"))
    plan = planner.plan(into_containers(scene), scene)
    print(f"plan: {len(plan.items)} items, {plan.duration:.2f} s of motion")
    for mode in ("kinematic", "dynamic"):
        backend = DrakeSimBackend(ComponentContext(cell, {"mode": mode}, Path("/tmp/unused"), "drake_sim"))
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            report = backend.execute(plan, scene)
            walls.append(time.perf_counter() - t0)
        print(f"{mode}: best of {repeats} {min(walls):.3f} s wall; {report.detail or 'no notes'}")


if __name__ == "__main__":
    _measure_cost()
