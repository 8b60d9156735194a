"""Scenes drawn with OpenCV for the detector tests, and checks of the drawing itself.

A scene is prisms from the object catalogue standing on the table of the simulated cell,
seen by its top-down camera: each prism's footprint is drawn at half its height (the
sides the camera sees) and its top face at its height, into RGB and a depth image in
millimetres with noise and missing pixels like a stereo camera's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from mlmd.camera import project
from mlmd.config import load_cell_config
from mlmd.model import SceneCapture
from mlmd.shapes import LETTER_STROKES, shape_of
from tests.support import REPO

CELL = REPO / "cell_configs" / "sim_cell.yaml"


@dataclass(frozen=True)
class Prism:
    class_name: str
    x: float
    y: float
    yaw: float = 0.0
    height: float | None = None  # the catalogue's by default
    colour: tuple[int, int, int] = (200, 40, 30)
    z: float = 0.0  # its bottom (a container's floor for objects inside one)

    @property
    def top(self) -> float:
        return self.z + (self.height if self.height is not None else shape_of(self.class_name).height)

    def faces(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Top-face polygons and holes in the base xy plane (m)."""
        shape = shape_of(self.class_name)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array([[c, -s], [s, c]])
        if self.class_name in LETTER_STROKES:
            size = shape.extent()[0]
            polys = [
                (np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) - 0.5) * size
                for x0, y0, x1, y1 in LETTER_STROKES[self.class_name]
            ]
            holes: list[np.ndarray] = []
        elif shape.container:
            polys, holes = [shape.outline], [shape.inner_outline()]
        else:
            polys, holes = [shape.outline], []
        move = np.array([self.x, self.y])
        return [p @ rot.T + move for p in polys], [h @ rot.T + move for h in holes]


def sim_cell():
    return load_cell_config(CELL)


def draw_scene(
    prisms: list[Prism],
    seed: int = 0,
    noise_mm: float = 0.6,
    holes: float = 0.01,
    light: float = 1.0,
    table_grey: int = 60,
) -> SceneCapture:
    """Render ``prisms`` through the simulated cell's camera (top-down, 45 cm)."""
    cell = sim_cell()
    k, pose = cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()
    cam_z = pose.position[2]
    rng = np.random.default_rng(seed)
    rgb = np.full((k.height, k.width, 3), table_grey, np.float32)
    rgb += rng.normal(0, 6, (k.height, k.width, 1)).astype(np.float32)  # table texture
    depth = np.full((k.height, k.width), cam_z * 1000.0, np.float32)
    shift = 4

    def fill(target: np.ndarray, polys: list[np.ndarray], z: float, value) -> None:
        for p in polys:
            uv = project(np.column_stack([p, np.full(len(p), z)]), k, pose)[:, :2]
            pts = np.round(uv * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
            cv2.fillPoly(target, [pts], value, lineType=cv2.LINE_8, shift=shift)

    for prism in sorted(prisms, key=lambda p: p.z):
        polys, hole_polys = prism.faces()
        for z, shade in ((prism.z + (prism.top - prism.z) / 2, 0.7), (prism.top, 1.0)):
            mask = np.zeros((k.height, k.width), np.uint8)
            fill(mask, polys, z, 255)
            fill(mask, hole_polys, z, 0)
            sel = mask > 0
            depth[sel] = (cam_z - z) * 1000.0
            rgb[sel] = np.array(prism.colour, np.float32) * shade
        if hole_polys:  # a container's floor, 2 mm thick
            mask = np.zeros((k.height, k.width), np.uint8)
            fill(mask, hole_polys, prism.z + 0.002, 255)
            sel = (mask > 0) & (depth > (cam_z - prism.z - 0.002) * 1000.0 - 0.5)
            depth[sel] = (cam_z - prism.z - 0.002) * 1000.0
            rgb[sel] = np.array(prism.colour, np.float32) * 0.9
    depth += rng.normal(0, noise_mm, depth.shape).astype(np.float32)
    out = np.round(depth).astype(np.uint16)
    out[rng.random(out.shape) < holes] = 0
    rgb = np.clip(cv2.GaussianBlur(rgb * light, (0, 0), 0.7), 0, 255).astype(np.uint8)
    return SceneCapture(rgb=rgb, depth_mm=out, intrinsics=k, camera_pose=pose)


def test_drawn_scene_has_the_prisms_heights_in_depth() -> None:
    capture = draw_scene([Prism("square", 0.40, 0.0)], noise_mm=0.0, holes=0.0)
    k = capture.intrinsics
    centre = project(np.array([[0.40, 0.0, 0.025]]), k, capture.camera_pose)[0]
    assert capture.depth_mm[round(centre[1]), round(centre[0])] == 425
    assert capture.depth_mm[5, 5] == 450


def test_drawn_scene_lighting_scales_the_image() -> None:
    prisms = [Prism("white_container", 0.40, 0.0, colour=(230, 230, 225))]
    bright, dim = draw_scene(prisms, light=1.0), draw_scene(prisms, light=0.3)
    assert dim.rgb.mean() == pytest.approx(0.3 * bright.rgb.mean(), rel=0.05)
    assert dim.rgb.max() <= 255 * 0.3 + 8
