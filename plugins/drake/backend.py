"""The "drake_sim" robot backend: a plan played back on the IRB120 in a Drake model of the cell.

This is *kinematic* playback, not a dynamic simulation: the arm is set to the plan's
joint positions at every trajectory sample, through the same MultibodyPlant as the
planner's, and parts are rigid bodies moved by the rules of a vacuum cup:

* on ``closed`` the cup picks up the part whose top face is under the TCP (the TCP
  inside its outline, within ``SEAL_TOLERANCE_M`` of its top); none, and it holds nothing;
* while held, a part keeps its pose relative to the TCP;
* on ``open`` the part drops straight down onto what is under its centre: another
  part's top, a container's floor, or the table, keeping its yaw.

Dynamic simulation (time_step 1e-3) would add contact forces between cup and part but
would not change where a part ends up, at ten times the cost; playback also runs as
fast as the CPU allows unless ``realtime_factor`` is set. ``stop()`` from any thread
ends the playback before the next sample.

Settings: ``realtime_factor`` (0 = as fast as possible; 1 = real time), ``meshcat``
(true: show the run in Meshcat on localhost, real time unless told otherwise),
``meshcat_port``, ``record_html`` (a path, relative ones under the component's data
directory: a static HTML replay of the run, listed in the report's artifacts).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mlmd_plugins.drake.cell import CONTAINER_FLOOR_M, add_table, container_pieces, extruded, object_height
from mlmd_plugins.drake.robot import add_irb120
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import SpatialInertia, UnitInertia
from pydrake.planning import RobotDiagramBuilder

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import ConfigError
from mlmd.goals import point_in_polygon
from mlmd.model import DetectedScene, ExecutionReport, GripperCommand, Move, Plan, Pose
from mlmd.shapes import shape_of

#: how far the cup's lip may be from a part's top face and still seal
SEAL_TOLERANCE_M = 0.006
COLOURS = {"white_container": (0.95, 0.95, 0.95, 1.0), "black_container": (0.1, 0.1, 0.1, 1.0)}


@dataclass
class _Part:
    """A scene object as the simulation moves it: top-face centre and yaw."""

    class_name: str
    position: np.ndarray
    yaw: float
    height: float
    container: bool


class DrakeSimBackend(Component):
    """Implements :class:`mlmd.components.RobotBackend` by playback in Drake."""

    name = "drake_sim"

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell
        self.data_dir = context.data_dir
        s = dict(context.settings)
        where = "stages.backend.settings"
        known = {"realtime_factor", "meshcat", "meshcat_port", "record_html"}
        for key in s:
            if key not in known:
                raise ConfigError(
                    self.cell.source, f"{where}.{key}", f"unknown setting; expected one of {sorted(known)}"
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
        """End the playback at once (from any thread); ``execute`` returns completed=False."""
        self._stop.set()

    # ----------------------------------------------------------------- playback

    def execute(self, plan: Plan, scene: DetectedScene) -> ExecutionReport:
        """Play ``plan`` back in the cell rebuilt from ``scene``; report the parts' final poses."""
        self._stop.clear()
        parts = [
            _Part(
                o.class_name,
                np.array(o.position, float),
                o.yaw,
                object_height(o),
                shape_of(o.class_name).container,
            )
            for o in scene.objects
        ]
        world = _World(self.cell, parts, self.meshcat)
        recording = self.record_html is not None and world.meshcat is not None
        if recording:
            world.meshcat.StartRecording(frames_per_second=30.0)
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
                    world.release(*held)
                    releases.append((held[0], p_pose(world.parts[held[0]])))
                    held = None
            elif isinstance(item, Move):
                clock, ok = self._play(world, item, held, clock)
                if not ok:
                    completed = False
                    break
            else:
                raise StageError(f"plan item {executed}: unknown kind {type(item).__name__}")
            executed += 1
        artifacts: tuple[Path, ...] = ()
        if recording:
            world.meshcat.StopRecording()
            world.meshcat.PublishRecording()
            path = self.record_html if self.record_html.is_absolute() else self.data_dir / self.record_html
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(world.meshcat.StaticHtml())
            artifacts = (path,)
        detail = "; ".join(notes) if completed else "stopped" + (f"; {'; '.join(notes)}" if notes else "")
        return ExecutionReport(
            backend="drake_sim",
            completed=completed,
            items_executed=executed,
            items_total=len(plan.items),
            final_poses={i: p_pose(p) for i, p in enumerate(parts)},
            detail=detail,
            artifacts=artifacts,
            releases=tuple(releases),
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


def p_pose(part: _Part) -> Pose:
    return Pose.from_xyz_rpy(tuple(part.position), (0.0, 0.0, part.yaw))  # type: ignore[arg-type]


class _World:
    """The plant with the arm, the table and one free body per scene object."""

    def __init__(self, cell, parts: list[_Part], meshcat) -> None:
        self.cell, self.parts, self.meshcat = cell, parts, meshcat
        builder = RobotDiagramBuilder(time_step=0.0)
        plant = builder.plant()
        self.handles = add_irb120(plant, builder.parser(), cell.robot.tool)
        add_table(plant, cell)
        parts_instance = plant.AddModelInstance("parts")
        self.bodies = [self._add_part(plant, parts_instance, i, p) for i, p in enumerate(parts)]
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

    def _add_part(self, plant, instance, i: int, part: _Part):
        body = plant.AddRigidBody(
            f"part_{i}_{part.class_name}",
            instance,
            SpatialInertia(0.02, np.zeros(3), UnitInertia.SolidBox(0.03, 0.03, 0.03)),
        )
        shape = shape_of(part.class_name)
        colour = np.array(COLOURS.get(part.class_name, (0.2, 0.5, 0.9, 1.0)))
        # body frame at the object's top-face centre, as detections and reports give it
        if part.container:
            for k, (piece, X) in enumerate(container_pieces(shape)):
                plant.RegisterVisualGeometry(body, X, piece, f"part_{i}_{k}", colour)
        else:
            plant.RegisterVisualGeometry(
                body, RigidTransform(), extruded(shape, -part.height, 0.0, f"part_{i}"), f"part_{i}", colour
            )
        return body

    def _place_body(self, i: int) -> None:
        p = self.parts[i]
        X = RigidTransform(RotationMatrix.MakeZRotation(p.yaw), p.position)
        self.plant.SetFreeBodyPose(self.context, self.bodies[i], X)

    def tcp_pose(self) -> RigidTransform:
        return self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(), self.handles.tcp)

    def set_arm(self, q: np.ndarray, held) -> None:
        self.plant.SetPositions(self.context, self.handles.instance, q)
        if held is not None:
            i, X_TO = held
            X_WO = self.tcp_pose() @ X_TO
            self.parts[i].position = X_WO.translation().copy()
            m = X_WO.rotation().matrix()
            self.parts[i].yaw = math.atan2(m[1, 0], m[0, 0])
            self._place_body(i)

    def show(self, t: float) -> None:
        if self.meshcat is not None:
            self.root.SetTime(t)
            self.diagram.ForcedPublish(self.root)

    def grasp(self, step_index: int, notes: list[str]) -> tuple[int, RigidTransform] | None:
        X_WT = self.tcp_pose()
        tcp = X_WT.translation()
        for i, p in enumerate(self.parts):
            if p.container or abs(tcp[2] - p.position[2]) > SEAL_TOLERANCE_M:
                continue
            outline = shape_of(p.class_name).placed(p.position[0], p.position[1], p.yaw)
            if point_in_polygon(tcp[:2], outline):
                X_WO = RigidTransform(RotationMatrix.MakeZRotation(p.yaw), p.position)
                return i, X_WT.inverse() @ X_WO
        notes.append(
            f"step {step_index}: the suction cup found no part at "
            f"({tcp[0]:.3f}, {tcp[1]:.3f}, {tcp[2]:.3f}) m"
        )
        return None

    def release(self, i: int, X_TO: RigidTransform) -> None:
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
