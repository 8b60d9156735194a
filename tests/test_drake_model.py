"""The IRB120 model: forward kinematics against ABB's figures and an independent DH chain."""

from __future__ import annotations

import numpy as np
import pytest
from mlmd_plugins.drake.robot import JOINT_NAMES, add_irb120
from pydrake.planning import RobotDiagramBuilder

from mlmd.config import ToolConfig

# The IRB120's classical Denavit-Hartenberg table (theta offset, d, a, alpha), written
# from ABB's link lengths independently of the URDF's joint-origin chain.
DH = (
    (0.0, 0.290, 0.0, -np.pi / 2),
    (-np.pi / 2, 0.0, 0.270, 0.0),
    (0.0, 0.0, 0.070, -np.pi / 2),
    (0.0, 0.302, 0.0, np.pi / 2),
    (0.0, 0.0, 0.0, -np.pi / 2),
    (np.pi, 0.072, 0.0, 0.0),
)


def dh_tool0(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for qi, (offset, d, a, alpha) in zip(q, DH, strict=True):
        ct, st = np.cos(qi + offset), np.sin(qi + offset)
        ca, sa = np.cos(alpha), np.sin(alpha)
        T = T @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return T


@pytest.fixture(scope="module")
def arm():
    builder = RobotDiagramBuilder(time_step=0.0)
    handles = add_irb120(builder.plant(), builder.parser(), ToolConfig("suction", (0.0, 0.0, 0.10)))
    plant = builder.plant()
    plant.Finalize()
    yield plant, plant.CreateDefaultContext(), handles
    del builder  # the builder owns the plant: it must outlive the tests


def pose(arm, frame, q) -> np.ndarray:
    plant, context, _ = arm
    plant.SetPositions(context, q)
    return plant.CalcRelativeTransform(context, plant.world_frame(), frame).GetAsMatrix4()


def test_tool0_at_zero_joints_is_abbs_published_pose(arm):
    X = pose(arm, arm[2].tool0, np.zeros(6))
    np.testing.assert_allclose(X[:3, 3], [0.374, 0.0, 0.630], atol=1e-9)
    # the flange turned +90 deg about y: tool0's z along base +x, x along base -z
    np.testing.assert_allclose(X[:3, 2], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(X[:3, 0], [0.0, 0.0, -1.0], atol=1e-9)


def test_tcp_is_the_tool_offset_along_tool0_z(arm):
    X = pose(arm, arm[2].tcp, np.zeros(6))
    np.testing.assert_allclose(X[:3, 3], [0.474, 0.0, 0.630], atol=1e-9)
    home = np.radians([0, 0, 0, 0, 90, 0])
    X = pose(arm, arm[2].tcp, home)  # wrist bent down: the cup points at the table
    np.testing.assert_allclose(X[:3, 3], [0.302, 0.0, 0.630 - 0.072 - 0.10], atol=1e-9)
    np.testing.assert_allclose(X[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)


def test_fk_matches_independent_dh_at_random_configurations(arm):
    plant = arm[0]
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.uniform(lower, upper)
        np.testing.assert_allclose(pose(arm, arm[2].tool0, q), dh_tool0(q), atol=1e-9)


def test_joint_limits_and_speeds_are_abbs(arm):
    plant, _, handles = arm
    limits = np.degrees([plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()]).T
    np.testing.assert_allclose(
        limits, [(-165, 165), (-110, 110), (-110, 70), (-160, 160), (-120, 120), (-400, 400)]
    )
    np.testing.assert_allclose(np.degrees(plant.GetVelocityUpperLimits()), [250, 250, 250, 320, 320, 420])
    names = [plant.get_joint(plant.GetJointIndices(handles.instance)[i]).name() for i in range(6)]
    assert tuple(names) == JOINT_NAMES
