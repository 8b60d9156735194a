"""Random reachable scenes and pick-and-place steps, for the benchmark and the tests.

A scene here is what a detector would report: objects from the catalogue lying flat,
inside the camera's view and the workspace, within the arm's comfortable reach, not
overlapping. Steps put dragged objects into containers, as task 1 and task 5 do.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mlmd.config import CellConfig, load_cell_config
from mlmd.model import (
    ActionSequence,
    CameraIntrinsics,
    Category,
    DetectedObject,
    DetectedScene,
    PickPlace,
    Pose,
    SceneCapture,
)
from mlmd.shapes import shape_of

SIM_CELL = Path(__file__).resolve().parents[2] / "cell_configs" / "sim_cell.yaml"
#: horizontal distance from the base axis that the tool-down arm reaches comfortably
REACH_M = (0.24, 0.50)
GAP_M = 0.02  # free space between the footprints of two objects
SLOT_MARGIN_M = 0.007  # between a part put in a container and its walls


def default_cell() -> CellConfig:
    """The embedded simulated cell (cell_configs/sim_cell.yaml)."""
    return load_cell_config(SIM_CELL)


def project(cell: CellConfig, point: np.ndarray) -> tuple[float, float]:
    """The pixel (u, v) of a base-frame point in the cell camera."""
    X_BC = cell.camera.pose.pose().matrix()
    p_C = X_BC[:3, :3].T @ (np.asarray(point, float) - X_BC[:3, 3])
    k = cell.camera.intrinsics
    return k.fx * p_C[0] / p_C[2] + k.cx, k.fy * p_C[1] / p_C[2] + k.cy


def in_view(cell: CellConfig, point: np.ndarray, margin_px: float = 20.0) -> bool:
    u, v = project(cell, point)
    k = cell.camera.intrinsics
    return margin_px <= u <= k.width - margin_px and margin_px <= v <= k.height - margin_px


def make_object(cell: CellConfig, class_name: str, x: float, y: float, yaw: float) -> DetectedObject:
    """A detection of ``class_name`` lying on the table at (x, y) with ``yaw``, as the
    detector reports it (base objects with height 0)."""
    shape = shape_of(class_name)
    category = cell.classes.get(class_name, Category.BASE if shape.container else Category.DRAGGED)
    height = 0.0 if category == Category.BASE else shape.height
    top = np.array([x, y, cell.table.height + height])
    corners = shape.placed(x, y, yaw)
    pixels = np.array([project(cell, np.array([cx, cy, top[2]])) for cx, cy in corners])
    u, v = project(cell, top)
    return DetectedObject(
        class_name=class_name,
        category=category,
        score=1.0,
        box=(
            float(pixels[:, 0].min()),
            float(pixels[:, 1].min()),
            float(pixels[:, 0].max()),
            float(pixels[:, 1].max()),
        ),
        pixel_centre=(float(u), float(v)),
        position=(float(top[0]), float(top[1]), float(top[2])),
        height=height,
        size=shape.extent(),
        yaw=float(yaw),
        crop=np.zeros((8, 8, 3), np.uint8),
    )


def _capture(cell: CellConfig) -> SceneCapture:
    k = cell.camera.intrinsics
    return SceneCapture(
        rgb=np.zeros((k.height, k.width, 3), np.uint8),
        depth_mm=np.zeros((k.height, k.width), np.uint16),
        intrinsics=CameraIntrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy),
        camera_pose=cell.camera.pose.pose(),
    )


def scene_of(cell: CellConfig, objects: list[DetectedObject]) -> DetectedScene:
    return DetectedScene(capture=_capture(cell), objects=tuple(objects))


def _spot_ok(
    cell: CellConfig, x: float, y: float, radius: float, placed: list[tuple[float, float, float]]
) -> bool:
    r = math.hypot(x, y)
    if not REACH_M[0] + radius <= r <= REACH_M[1] - radius:
        return False
    ws = cell.workspace
    if not (ws.x[0] + radius <= x <= ws.x[1] - radius and ws.y[0] + radius <= y <= ws.y[1] - radius):
        return False
    z = cell.table.height
    if not all(
        in_view(cell, np.array([x + dx, y + dy, z])) for dx in (-radius, radius) for dy in (-radius, radius)
    ):
        return False
    return all(math.hypot(x - px, y - py) >= radius + pr + GAP_M for px, py, pr in placed)


def random_scene(
    cell: CellConfig, rng: np.random.Generator, dragged: int = 2, containers: int = 1, tries: int = 2000
) -> DetectedScene:
    """A random reachable, in-view, non-overlapping scene; containers first in the list."""
    names = list(cell.class_names())
    box_names = [n for n in names if shape_of(n).container]
    part_names = [n for n in names if not shape_of(n).container]
    wanted = [str(rng.choice(box_names)) for _ in range(containers)]
    wanted += [str(rng.choice(part_names)) for _ in range(dragged)]
    placed: list[tuple[float, float, float]] = []
    objects = []
    for name in wanted:
        radius = shape_of(name).radius
        for _ in range(tries):
            x, y = rng.uniform(0.1, 0.6), rng.uniform(-0.4, 0.4)
            if _spot_ok(cell, x, y, radius, placed):
                break
        else:
            raise RuntimeError(f"no free reachable spot for a {name} after {tries} tries")
        placed.append((x, y, radius))
        objects.append(make_object(cell, name, x, y, float(rng.uniform(-math.pi, math.pi))))
    return scene_of(cell, objects)


def tool_pose(position: np.ndarray, yaw: float = 0.0) -> Pose:
    """A TCP pose pointing down at ``position`` with ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = [[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]
    m[:3, 3] = position
    return Pose.from_matrix(m)


def into_containers(
    scene: DetectedScene, floor_m: float = 0.003, release_gap_m: float = 0.002
) -> ActionSequence:
    """Steps that put every dragged object into the containers in turn, side by side."""
    boxes = [(i, o) for i, o in enumerate(scene.objects) if shape_of(o.class_name).container]
    parts = [(i, o) for i, o in enumerate(scene.objects) if not shape_of(o.class_name).container]
    steps = []
    for n, (i, part) in enumerate(parts):
        _, box = boxes[n % len(boxes)]
        slot = (n // len(boxes)) % 4  # up to four parts per container, in its quadrants
        inner = shape_of(box.class_name).inner_outline()
        # a quadrant's centre, as far out as the part fits with room for the planner's padding
        room = float(np.abs(inner).max(axis=0).min()) - shape_of(part.class_name).radius - SLOT_MARGIN_M
        off = 0.0 if len(parts) <= len(boxes) else max(0.0, room)
        dx, dy = [(-off, -off), (off, off), (-off, off), (off, -off)][slot]
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        x, y = box.position[0] + c * dx - s * dy, box.position[1] + s * dx + c * dy
        z = box.position[2] - box.height + floor_m + part.height + release_gap_m
        steps.append(
            PickPlace(
                object_index=i,
                object_class=part.class_name,
                pick=tool_pose(np.array(part.position)),
                place=tool_pose(np.array([x, y, z])),
                target=box.class_name,
            )
        )
    return ActionSequence(task=1, steps=tuple(steps), predictor="bench")
