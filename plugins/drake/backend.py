"""The "drake_sim" robot backend: a plan run on the IRB120 in a Drake model of the cell.

Two modes (setting ``mode``):

``kinematic`` (the default): playback. The arm is set to the plan's joint positions at
every trajectory sample, through the same MultibodyPlant as the planner's, and parts are
rigid bodies moved by the rules of a vacuum cup:

* on ``closed`` the cup picks up the part whose top face is under the TCP (the TCP
  inside its outline, within ``SEAL_TOLERANCE_M`` of its top); none, and it holds nothing;
* while held, a part keeps its pose relative to the TCP;
* on ``open`` the part drops straight down onto what is under its centre: another
  part's top, a container's floor, or the table, keeping its yaw.

``dynamic``: a discrete-time simulation (1 ms steps, SAP contact): the arm servoed along
the plan, parts free bodies with mass and contact, held by a weld constraint while the
cup is sealed on them, falling and settling under gravity when let go
(:mod:`mlmd_plugins.drake.dynamic`). Where parts end up agrees with playback to a fraction
of a millimetre on the plans of the tests; what it adds is physics: a part let go from
high, or onto an edge, lands where contact puts it, not straight below.

Playback stays the default because of the cost: one pick-and-place (3.4 s of motion)
takes 1.1 s of one CPU core to simulate and 0.012 s to play back, and the predictor
benchmarks and the test suite run hundreds of plans. Measured with
``OMP_NUM_THREADS=1 python -m mlmd_plugins.drake.dynamic`` on the 2-core build machine.

Both modes run as fast as the CPU allows unless ``realtime_factor`` is set, and end
within a moment when ``stop()`` is called from any thread (playback before its next
sample, the simulation within 20 ms of simulated time).

Settings: ``mode`` (``kinematic`` or ``dynamic``), ``realtime_factor`` (0 = as fast as
possible; 1 = real time), ``meshcat`` (true: show the run in Meshcat on localhost, real
time unless told otherwise), ``meshcat_port``, ``record_html`` (a path, relative ones
under the component's data directory: a static HTML replay of the run, listed in the
report's artifacts).
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
from mlmd_plugins.drake.cell import CONTAINER_FLOOR_M, add_table
from mlmd_plugins.drake.robot import add_irb120
from mlmd_plugins.drake.simparts import (
    SEAL_TOLERANCE_M,
    PartState,
    Run,
    no_part_note,
    part_under_cup,
    parts_of,
    register_visuals,
    yaw_of,
)
from pydrake.math import RigidTransform
from pydrake.multibody.tree import SpatialInertia, UnitInertia
from pydrake.planning import RobotDiagramBuilder

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import ConfigError
from mlmd.goals import point_in_polygon
from mlmd.model import DetectedScene, ExecutionReport, GripperCommand, Move, Plan, Pose
from mlmd.shapes import shape_of

__all__ = ["MODES", "SEAL_TOLERANCE_M", "DrakeSimBackend"]
MODES = ("kinematic", "dynamic")


class DrakeSimBackend(Component):
    """Implements :class:`mlmd.components.RobotBackend` in a Drake model of the cell."""

    name = "drake_sim"

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell
        self.data_dir = context.data_dir
        s = dict(context.settings)
        where = "stages.backend.settings"
        known = {"mode", "realtime_factor", "meshcat", "meshcat_port", "record_html"}
        for key in s:
            if key not in known:
                raise ConfigError(
                    self.cell.source, f"{where}.{key}", f"unknown setting; expected one of {sorted(known)}"
                )
        self.mode = s.get("mode", "kinematic")
        if self.mode not in MODES:
            raise ConfigError(
                self.cell.source, f"{where}.mode", f"expected one of {', '.join(MODES)}, got {self.mode!r}"
            )
        self.meshcat_wanted = s.get("meshcat", False)
        if not isinstance(self.meshcat_wanted, bool):
            raise ConfigError(
                self.cell.source, f"{where}.meshcat", f"expected true or false, got {self.meshcat_wanted!r}"
            )
        factor = s.get("realtime_factor", 1.0 if self.meshcat_wanted else 0.0)
        if isinstance(factor, bool) or not isinstance(factor, int | float) or factor < 0:
            raise ConfigError(
                self.cell.source, f"{where}.realtime_factor", f"expected a number >= 0, got {factor!r}"
            )
        self.realtime_factor = float(factor)
        self.port = s.get("meshcat_port", 7000)
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 < self.port < 65536:
            raise ConfigError(
                self.cell.source, f"{where}.meshcat_port", f"expected a TCP port, got {self.port!r}"
            )
        record = s.get("record_html")
        if record is not None and (not isinstance(record, str) or not record):
            raise ConfigError(
                self.cell.source, f"{where}.record_html", f"expected a file path, got {record!r}"
            )
        self.record_html = None if record is None else Path(record)
        self._stop = threading.Event()
        self.meshcat = None

    def activate(self) -> None:
        if (self.meshcat_wanted or self.record_html is not None) and self.meshcat is None:
            from pydrake.geometry import Meshcat, MeshcatParams

            # a recording alone needs a Meshcat too; it takes any free port from 7000 on
            port = int(self.port) if self.meshcat_wanted else None
            self.meshcat = Meshcat(MeshcatParams(host="localhost", port=port))

    def deactivate(self) -> None:
        self.meshcat = None

    def stop(self) -> None:
        """End the run at once (from any thread); ``execute`` returns completed=False."""
        self._stop.set()

    def execute(self, plan: Plan, scene: DetectedScene) -> ExecutionReport:
        """Run ``plan`` in the cell rebuilt from ``scene``; report the parts' final poses."""
        self._stop.clear()
        recording = self.record_html is not None and self.meshcat is not None
        if recording:
            self.meshcat.StartRecording(frames_per_second=30.0)
        if self.mode == "dynamic":
            from mlmd_plugins.drake.dynamic import simulate

            run = simulate(self.cell, plan, scene, self.meshcat, self._stop, self.realtime_factor)
        else:
            run = self._play_plan(plan, scene)
        artifacts: tuple[Path, ...] = ()
        if recording:
            self.meshcat.StopRecording()
            self.meshcat.PublishRecording()
            path = self.record_html if self.record_html.is_absolute() else self.data_dir / self.record_html
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(self.meshcat.StaticHtml())
            artifacts = (path,)
        notes = "; ".join(run.notes)
        detail = notes if run.completed else "stopped" + (f"; {notes}" if notes else "")
        return ExecutionReport(
            backend="drake_sim",
            completed=run.completed,
            items_executed=run.items_executed,
            items_total=len(plan.items),
            final_poses=run.final_poses,
            detail=detail,
            artifacts=artifacts,
            releases=run.releases,
        )

    # ----------------------------------------------------------------- playback

    def _play_plan(self, plan: Plan, scene: DetectedScene) -> Run:
        parts = parts_of(scene, self.cell.table.height)
        world = _World(self.cell, parts, self.meshcat)
        held: tuple[int, RigidTransform] | None = None
        notes: list[str] = []
        releases: list[tuple[int, Pose]] = []
        executed, clock = 0, 0.0
        completed = True
        for item in plan.items:
            if self._stop.is_set():
                completed = False
                break
            if isinstance(item, GripperCommand):
                if item.closed:
                    held = world.grasp(item.step_index, notes)
                elif held is not None:
                    world.release(held[0])
                    releases.append((held[0], world.parts[held[0]].pose()))
                    held = None
            elif isinstance(item, Move):
                clock, ok = self._play(world, item, held, clock)
                if not ok:
                    completed = False
                    break
            else:
                raise StageError(f"plan item {executed}: unknown kind {type(item).__name__}")
            executed += 1
        return Run(
            completed, executed, {i: p.pose() for i, p in enumerate(parts)}, tuple(releases), tuple(notes)
        )

    def _play(self, world: _World, move: Move, held, clock: float) -> tuple[float, bool]:
        times, positions = move.trajectory.times, move.trajectory.positions
        start = time.monotonic()
        for k, q in enumerate(positions):
            if self._stop.is_set():
                return clock, False
            if self.realtime_factor > 0:
                wait = start + (times[k] - times[0]) / self.realtime_factor - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    return clock, False
            world.set_arm(q, held)
            world.show(clock + times[k] - times[0])
        return clock + move.trajectory.duration, True


class _World:
    """The plant with the arm, the table and one free body per scene object."""

    def __init__(self, cell, parts: list[PartState], meshcat) -> None:
        self.cell, self.parts, self.meshcat = cell, parts, meshcat
        builder = RobotDiagramBuilder(time_step=0.0)
        plant = builder.plant()
        self.handles = add_irb120(plant, builder.parser(), cell.robot.tool)
        add_table(plant, cell)
        parts_instance = plant.AddModelInstance("parts")
        self.bodies = []
        for i, p in enumerate(parts):
            # kinematic bodies: only their poses matter, not their inertia
            inertia = SpatialInertia(0.02, np.zeros(3), UnitInertia.SolidBox(0.03, 0.03, 0.03))
            body = plant.AddRigidBody(f"part_{i}_{p.class_name}", parts_instance, inertia)
            register_visuals(plant, body, RigidTransform(), i, p)
            self.bodies.append(body)
        plant.Finalize()
        if meshcat is not None:
            from pydrake.geometry import MeshcatVisualizer

            meshcat.Delete()
            MeshcatVisualizer.AddToBuilder(builder.builder(), builder.scene_graph(), meshcat)
        self.diagram = builder.Build()
        self.plant = plant
        self.root = self.diagram.CreateDefaultContext()
        self.context = plant.GetMyMutableContextFromRoot(self.root)
        for i in range(len(parts)):
            self._place_body(i)

    def _place_body(self, i: int) -> None:
        self.plant.SetFreeBodyPose(self.context, self.bodies[i], self.parts[i].transform())

    def tcp_pose(self) -> RigidTransform:
        return self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(), self.handles.tcp)

    def set_arm(self, q: np.ndarray, held) -> None:
        self.plant.SetPositions(self.context, self.handles.instance, q)
        if held is not None:
            i, X_TO = held
            X_WO = self.tcp_pose() @ X_TO
            self.parts[i].position = X_WO.translation().copy()
            self.parts[i].yaw = yaw_of(X_WO.rotation())
            self._place_body(i)

    def show(self, t: float) -> None:
        if self.meshcat is not None:
            self.root.SetTime(t)
            self.diagram.ForcedPublish(self.root)

    def grasp(self, step_index: int, notes: list[str]) -> tuple[int, RigidTransform] | None:
        X_WT = self.tcp_pose()
        i = part_under_cup(X_WT, self.parts)
        if i is None:
            notes.append(no_part_note(step_index, X_WT))
            return None
        return i, X_WT.inverse() @ self.parts[i].transform()

    def release(self, i: int) -> None:
        part = self.parts[i]
        x, y = part.position[:2]
        part.position = np.array([x, y, self.surface_below(i, x, y) + part.height])
        self._place_body(i)

    def surface_below(self, i: int, x: float, y: float) -> float:
        """The highest support under (x, y): another part's top, a container's floor, the table."""
        z = self.cell.table.height
        for k, p in enumerate(self.parts):
            if k == i:
                continue
            shape = shape_of(p.class_name)
            if p.container:
                bottom = p.position[2]  # a container is reported at its base (height 0)
                inner = shape.inner_outline()
                c, s = math.cos(p.yaw), math.sin(p.yaw)
                region = inner @ np.array([[c, -s], [s, c]]).T + p.position[:2]
                if point_in_polygon((x, y), region):
                    z = max(z, bottom + CONTAINER_FLOOR_M)
            elif point_in_polygon((x, y), shape.placed(p.position[0], p.position[1], p.yaw)):
                z = max(z, p.position[2])
        return z
