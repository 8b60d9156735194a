"""The IRB120 with the cell's tool, added to a Drake MultibodyPlant.

The arm comes from ``models/irb120.urdf``; the tool is built here from the cell config
(``robot.tool``) because its TCP offset is cell data, not robot data:

* ``suction``: a vacuum cup on a straight shaft along tool0's z axis; the TCP is the
  centre of the cup's lip, ``tcp_offset`` from tool0. The cup is what touches the part,
  so the shaft's collision cylinder stops ``TOOL_TIP_GAP_M`` short of the TCP.
* ``gripper``: a parallel-jaw body (a box) of the same length; the TCP is between the
  fingertips.

The robot base frame is Drake's world frame: the arm is welded at the origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import Box, Cylinder
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame, Frame, ModelInstanceIndex, RigidBody

from mlmd.config import RobotConfig, ToolConfig

MODEL_PATH = Path(__file__).parent / "models" / "irb120.urdf"
JOINT_NAMES = tuple(f"joint_{i}" for i in range(1, 7))
#: the shaft's collision geometry ends this far before the TCP, where the cup lip is.
TOOL_TIP_GAP_M = 0.003
SUCTION_SHAFT_RADIUS_M = 0.012
GRIPPER_BOX_M = (0.03, 0.07)  # width across the jaws' travel, depth


@dataclass(frozen=True)
class RobotHandles:
    """What the rest of the plugin needs from the plant: the arm, its tool and TCP."""

    instance: ModelInstanceIndex
    flange: RigidBody  # the tool0 body (welded to link_6): carries the tool and what it holds
    tool0: Frame
    tcp: Frame
    tcp_offset: np.ndarray  # the TCP in tool0, metres


def add_irb120(plant: MultibodyPlant, parser, tool: ToolConfig) -> RobotHandles:
    """Add the arm welded at the world origin and the cell's tool on its flange."""
    (instance,) = parser.AddModels(str(MODEL_PATH))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", instance))
    # The URDF's tool0 is a massless link welded to link_6, so in Drake it is a body of
    # its own, with tool0 as its body frame: the tool and held parts go on it.
    flange = plant.GetBodyByName("tool0", instance)
    tool0 = flange.body_frame()
    offset = np.asarray(tool.tcp_offset, dtype=float)
    tcp = plant.AddFrame(FixedOffsetFrame("tcp", tool0, RigidTransform(offset)))
    _add_tool_geometry(plant, flange, tool, offset)
    return RobotHandles(instance, flange, tool0, tcp, offset)


def _add_tool_geometry(
    plant: MultibodyPlant, flange: RigidBody, tool: ToolConfig, offset: np.ndarray
) -> None:
    length = float(np.linalg.norm(offset)) - TOOL_TIP_GAP_M
    if length <= 0:
        return  # a TCP on the flange: no tool body beyond it
    # The shaft runs along the tool0 -> TCP line; build it along z and turn it there.
    axis = offset / np.linalg.norm(offset)
    X_FG = RigidTransform(_rotation_z_to(axis), axis * length / 2)
    if tool.kind == "suction":
        shape = Cylinder(SUCTION_SHAFT_RADIUS_M, length)
    else:
        shape = Box(GRIPPER_BOX_M[0], GRIPPER_BOX_M[1], length)
    plant.RegisterCollisionGeometry(flange, X_FG, shape, f"{tool.kind}_collision", CoulombFriction(0.8, 0.6))
    plant.RegisterVisualGeometry(flange, X_FG, shape, f"{tool.kind}_visual", np.array([0.2, 0.2, 0.2, 1.0]))


def _rotation_z_to(axis: np.ndarray):
    """A rotation taking +z onto ``axis`` (unit)."""
    from pydrake.math import RotationMatrix

    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, axis)
    c = float(np.dot(z, axis))
    if np.linalg.norm(v) < 1e-12:
        return RotationMatrix() if c > 0 else RotationMatrix.MakeXRotation(np.pi)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return RotationMatrix(np.eye(3) + vx + vx @ vx / (1 + c))


def joint_limits(robot: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
    """The cell's joint limits in radians (lower, upper); they may be tighter than ABB's."""
    limits = np.radians(np.asarray(robot.joint_limits_deg, dtype=float))
    return limits[:, 0].copy(), limits[:, 1].copy()


def speed_limits(robot: RobotConfig) -> np.ndarray:
    """The axis speeds the planner may use: ABB's maxima times the cell's speed scale."""
    return np.radians(np.asarray(robot.max_speed_deg_s, dtype=float)) * robot.speed_scale


def home(robot: RobotConfig) -> np.ndarray:
    return np.radians(np.asarray(robot.home_deg, dtype=float))
