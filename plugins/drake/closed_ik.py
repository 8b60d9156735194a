"""Closed-form inverse kinematics of the IRB120's TCP: every solution at once.

The IRB120 is a six-axis arm with a spherical wrist: joints 1 to 6 turn about z, y, y, x,
y, x (``models/irb120.urdf``), and the wrist's three axes meet at joint 5. The TCP lies
on the last axis, ``reach`` beyond that point. So the wrist centre is the TCP moved back
along the tool's axis; joint 1 points the arm at it (or away from it, reaching over
backwards), joints 2 and 3 are a two-link arm in that plane (elbow up or down), and the
wrist's X-Y-X angles turn the tool to the target (flipped or not): eight solutions at
most, each exact.

The lengths are read off the plant's own forward kinematics at the zero configuration,
and :meth:`ClosedFormIk.of` checks the closed form against Drake on random
configurations of the plant: an arm of another build gets no closed form (None), and its
targets are solved numerically. Each solution a caller takes is checked against Drake's
pose of the TCP as well.

A target with its yaw free (the tool pointing down, turned any way) is a line of
solutions along joint 6; each of its branches is taken at the seed's joint 6, the turn
that moves the arm least.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame

#: the wrist's middle angle this near 0 or pi: joints 4 and 6 turn about one line
SINGULAR_SIN = 1e-9
#: how far a solution's TCP may lie from its target and still be taken (m, rad)
CHECK_TOLERANCE = 1e-6
#: random configurations the closed form is checked on against the plant
SELF_CHECKS = 32


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ArmLengths:
    """The arm's lengths (m) and the TCP's orientation in link 6."""

    shoulder_height: float  # joint 2 above the base
    upper_arm: float  # joint 2 to joint 3
    elbow_offset: float  # joint 3 to the forearm's axis
    forearm: float  # along the forearm to the wrist centre (joint 5)
    reach: float  # the wrist centre to the TCP, along the last axis
    tcp_in_link6: np.ndarray  # rotation: the TCP frame in link 6's


class ClosedFormIk:
    """All the exact solutions for a TCP pose (see the module docstring)."""

    def __init__(self, lengths: ArmLengths) -> None:
        self.lengths = lengths
        self.link = math.hypot(lengths.forearm, lengths.elbow_offset)  # joint 3 to the wrist centre
        self.link_angle = math.atan2(lengths.elbow_offset, lengths.forearm)

    @staticmethod
    def of(plant: MultibodyPlant, tcp: Frame, rng: np.random.Generator | None = None) -> ClosedFormIk | None:
        """The closed form of ``plant``'s arm, or None where it does not reproduce the
        plant's TCP poses (another arm)."""
        if plant.num_positions() != 6:
            return None
        context = plant.CreateDefaultContext()

        def pose(q: np.ndarray, frame: Frame) -> RigidTransform:
            plant.SetPositions(context, q)
            return plant.CalcRelativeTransform(context, plant.world_frame(), frame)

        joints = [j for j in (plant.get_joint(i) for i in plant.GetJointIndices()) if j.num_positions() == 1]
        if len(joints) != 6:
            return None
        zero = np.zeros(6)
        at = [pose(zero, j.frame_on_child()).translation() for j in joints]
        X_tcp = pose(zero, tcp)
        lengths = ArmLengths(
            shoulder_height=float(at[1][2]),
            upper_arm=float(at[2][2] - at[1][2]),
            elbow_offset=float(at[3][2] - at[2][2]),
            forearm=float(at[4][0] - at[3][0]),
            reach=float(X_tcp.translation()[0] - at[4][0]),
            tcp_in_link6=pose(zero, joints[5].frame_on_child()).rotation().matrix().T
            @ X_tcp.rotation().matrix(),
        )
        ik = ClosedFormIk(lengths)
        lower = np.array([j.position_lower_limits()[0] for j in joints])
        upper = np.array([j.position_upper_limits()[0] for j in joints])
        rng = rng or np.random.default_rng(0)
        for _ in range(SELF_CHECKS):
            q = rng.uniform(np.maximum(lower, -math.pi), np.minimum(upper, math.pi))
            X = pose(q, tcp)
            found = list(ik.solutions(X.translation(), X.rotation().matrix(), q))
            if not found or min(np.max(np.abs(_wrapped(s - q))) for s in found) > 1e-6:
                return None
            if any(not ik.reaches(pose(s, tcp), X.translation(), X.rotation().matrix()) for s in found):
                return None
        return ik

    def solutions(
        self, position: np.ndarray, rotation: np.ndarray | None, seed: np.ndarray
    ) -> Iterator[np.ndarray]:
        """Every configuration putting the TCP at ``position`` with ``rotation`` (3x3, the
        TCP frame in the base's); with ``rotation`` None, the TCP's z axis pointing down
        and joint 6 at the seed's. Joint angles are not yet turned to the seed or limited."""
        n = self.lengths
        axis = np.array([0.0, 0.0, -1.0]) if rotation is None else rotation[:, 2]
        wrist = np.asarray(position, float) - n.reach * axis
        radius = math.hypot(wrist[0], wrist[1])
        height = wrist[2] - n.shoulder_height
        toward = math.atan2(wrist[1], wrist[0])
        for q1, r in ((toward, radius), (toward + math.pi, -radius)):
            s = (r * r + height * height - n.upper_arm**2 - self.link**2) / (2 * n.upper_arm * self.link)
            if abs(s) > 1.0:
                continue  # out of reach this way round
            for bend in (math.asin(s), math.pi - math.asin(s)):
                a = n.upper_arm + self.link * math.sin(bend)
                b = self.link * math.cos(bend)
                q2 = math.atan2(a * r - b * height, b * r + a * height)
                q3 = self.link_angle - bend
                to_link3 = rot_z(q1) @ rot_y(q2 + q3)
                for q4, q5, q6 in self._wrist(to_link3, rotation, seed):
                    yield np.array([q1, q2, q3, q4, q5, q6])

    def _wrist(
        self, to_link3: np.ndarray, rotation: np.ndarray | None, seed: np.ndarray
    ) -> Iterator[tuple[float, float, float]]:
        """Joints 4 to 6 (``Rx(q4) Ry(q5) Rx(q6)``) turning link 3 into the target."""
        if rotation is None:  # only link 6's x axis (the tool's) is given: pointing down
            x = to_link3.T @ np.array([0.0, 0.0, -1.0])
            q5 = math.acos(max(-1.0, min(1.0, x[0])))
            if math.sin(q5) < SINGULAR_SIN:
                if x[0] > 0:  # straight on (folded back is beyond any wrist)
                    yield float(seed[3]), q5, float(seed[5])
                return
            q4 = math.atan2(x[1], -x[2])
            yield q4, q5, float(seed[5])
            yield q4 + math.pi, -q5, float(seed[5])
            return
        m = to_link3.T @ rotation @ self.lengths.tcp_in_link6.T
        q5 = math.acos(max(-1.0, min(1.0, m[0, 0])))
        if math.sin(q5) < SINGULAR_SIN:  # straight on, joints 4 and 6 add up: 4 stays at the seed's
            if m[0, 0] > 0:
                q4 = float(seed[3])
                yield q4, q5, math.atan2(m[2, 1], m[1, 1]) - q4
            return
        q4 = math.atan2(m[1, 0], -m[2, 0])
        q6 = math.atan2(m[0, 1], m[0, 2])
        yield q4, q5, q6
        yield q4 + math.pi, -q5, q6 + math.pi

    @staticmethod
    def reaches(X: RigidTransform, position: np.ndarray, rotation: np.ndarray | None) -> bool:
        """Whether the TCP pose ``X`` is the target (its z axis down where ``rotation`` is None)."""
        if np.linalg.norm(X.translation() - position) > CHECK_TOLERANCE:
            return False
        R = X.rotation().matrix()
        if rotation is None:
            return float(np.linalg.norm(R[:, 2] - np.array([0.0, 0.0, -1.0]))) < CHECK_TOLERANCE
        return float(np.max(np.abs(R - rotation))) < CHECK_TOLERANCE


def _wrapped(angles: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(angles), np.cos(angles))
