"""What both modes of the "drake_sim" backend share: the scene's parts, how they look,
and the suction cup's seal rule.

A part's frame is its top-face centre with z up, as detections and reports give it; a
container's is its base centre (the detector reports containers with height 0).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np
from mlmd_plugins.drake.cell import container_pieces, extruded
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import RigidBody

from mlmd.goals import point_in_polygon
from mlmd.model import DetectedScene, Pose
from mlmd.shapes import shape_of
from mlmd.standing import standing_heights

#: how far the cup's lip may be from a part's top face and still seal
SEAL_TOLERANCE_M = 0.006
COLOURS = {"white_container": (0.95, 0.95, 0.95, 1.0), "black_container": (0.1, 0.1, 0.1, 1.0)}
PART_COLOUR = (0.2, 0.5, 0.9, 1.0)


@dataclass
class PartState:
    """A scene object as a simulation moves it: top-face centre (base for a container) and yaw."""

    class_name: str
    position: np.ndarray
    yaw: float
    height: float
    container: bool

    def pose(self) -> Pose:
        """The pose the backend reports: the object's frame, turned by its yaw."""
        return Pose.from_xyz_rpy(tuple(self.position), (0.0, 0.0, self.yaw))  # type: ignore[arg-type]

    def transform(self) -> RigidTransform:
        return RigidTransform(RotationMatrix.MakeZRotation(self.yaw), self.position)


@dataclass(frozen=True)
class Run:
    """What a run in either mode hands back to the backend for its report."""

    completed: bool
    items_executed: int
    final_poses: dict[int, Pose]
    releases: tuple[tuple[int, Pose], ...]
    notes: tuple[str, ...]


def parts_of(scene: DetectedScene, table_z: float) -> list[PartState]:
    """One state per detected object, where the detector saw it, standing on what is
    under it (:func:`standing_heights`)."""
    heights = standing_heights(scene, table_z)
    return [
        PartState(o.class_name, np.array(o.position, float), o.yaw, h, shape_of(o.class_name).container)
        for o, h in zip(scene.objects, heights, strict=True)
    ]


def yaw_of(R: RotationMatrix) -> float:
    m = R.matrix()
    return math.atan2(m[1, 0], m[0, 0])


def register_visuals(
    plant: MultibodyPlant, body: RigidBody, X_BO: RigidTransform, i: int, part: PartState
) -> None:
    """The object's look on ``body``, its frame at ``X_BO`` in the body's frame."""
    shape = shape_of(part.class_name)
    colour = np.array(COLOURS.get(part.class_name, PART_COLOUR))
    if part.container:
        for k, (piece, X) in enumerate(container_pieces(shape)):
            plant.RegisterVisualGeometry(body, X_BO @ X, piece, f"part_{i}_{k}", colour)
    else:
        solid = extruded(shape, -part.height, 0.0, f"part_{i}")
        plant.RegisterVisualGeometry(body, X_BO, solid, f"part_{i}", colour)


def part_under_cup(
    X_WT: RigidTransform, parts: Sequence[PartState], unsealable: Collection[int] = ()
) -> int | None:
    """The part whose top face seals the cup: the TCP inside its outline and within
    ``SEAL_TOLERANCE_M`` of its top; None when there is none. Containers never seal, nor
    the parts listed in ``unsealable``."""
    tcp = X_WT.translation()
    for i, p in enumerate(parts):
        if p.container or i in unsealable or abs(tcp[2] - p.position[2]) > SEAL_TOLERANCE_M:
            continue
        if point_in_polygon(tcp[:2], shape_of(p.class_name).placed(p.position[0], p.position[1], p.yaw)):
            return i
    return None


def no_part_note(step_index: int, X_WT: RigidTransform) -> str:
    x, y, z = X_WT.translation()
    return f"step {step_index}: the suction cup found no part at ({x:.3f}, {y:.3f}, {z:.3f}) m"
