"""The one place where mlmd's SI units become RAPID's units and back.

Inside mlmd: metres, radians, seconds, quaternions (w, x, y, z). On the wire and in
RAPID: millimetres, degrees, seconds, and RAPID's ``orient`` [q1, q2, q3, q4], which is
also w first. Nothing else in the RAPID plugin converts units; it calls these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mlmd.model import Pose

MM_PER_M = 1000.0


def joints_to_rapid(radians: Sequence[float] | np.ndarray) -> tuple[float, ...]:
    """Joint angles in radians -> RAPID's degrees (one value per axis)."""
    return tuple(float(math.degrees(float(a))) for a in radians)


def joints_from_rapid(degrees: Sequence[float]) -> np.ndarray:
    """RAPID's joint angles in degrees -> radians."""
    return np.radians(np.asarray(degrees, dtype=float))


def length_to_rapid(metres: float) -> float:
    """A length in metres -> millimetres."""
    return float(metres) * MM_PER_M


def length_from_rapid(millimetres: float) -> float:
    """A length in millimetres -> metres."""
    return float(millimetres) / MM_PER_M


def pose_to_rapid(pose: Pose) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """A pose -> (trans in mm, orient [q1..q4] = w, x, y, z) as a robtarget holds them.

    The quaternion is normalised and given a non-negative w, so equal rotations go out
    as equal numbers.
    """
    q = np.asarray(pose.quaternion, dtype=float)
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError(f"pose quaternion {pose.quaternion} is not a rotation")
    q = q / norm
    if q[0] < 0:
        q = -q
    trans = tuple(length_to_rapid(v) for v in pose.position)
    return trans, tuple(float(v) for v in q)  # type: ignore[return-value]


def pose_from_rapid(trans_mm: Sequence[float], orient: Sequence[float]) -> Pose:
    """A robtarget's trans (mm) and orient [q1..q4] (w first) -> a Pose in metres."""
    if len(trans_mm) != 3 or len(orient) != 4:
        raise ValueError(f"expected trans of 3 and orient of 4 values, got {len(trans_mm)} and {len(orient)}")
    position = tuple(length_from_rapid(v) for v in trans_mm)
    return Pose(position, tuple(float(v) for v in orient))  # type: ignore[arg-type]
