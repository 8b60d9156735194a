"""The synthetic camera's geometry, depth and lighting (issue 3)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from mlmd_plugins.synthetic.camera import CameraModel
from mlmd_plugins.synthetic.render import Renderer, sample_look, sensor_depth
from mlmd_plugins.synthetic.scene import CONTAINER_FLOOR, PlacedObject, new_object

from mlmd.config import load_cell_config

CELL_PATH = Path(__file__).resolve().parent.parent / "cell_configs" / "sim_cell.yaml"


@pytest.fixture(scope="module")
def cell():
    return load_cell_config(CELL_PATH)


@pytest.fixture(scope="module")
def camera(cell):
    return CameraModel.from_cell(cell)


def _object(class_name: str, x: float, y: float, yaw: float = 0.3, seed: int = 0) -> PlacedObject:
    return new_object(np.random.default_rng(seed), class_name, 0).moved(x, y, yaw)


def test_known_point_projects_to_predicted_pixel_and_back(camera):
    # camera at (0.40, 0, 0.45) looking down, image up = base +x, image right = base -y
    uv, depth = camera.project(np.array([[0.50, -0.05, 0.02]]))
    fx = 466.0
    assert uv[0, 0] == pytest.approx(320 + fx * 0.05 / 0.43)
    assert uv[0, 1] == pytest.approx(320 - fx * 0.10 / 0.43)
    assert depth[0] == pytest.approx(0.43)
    back = camera.back_project(uv[0, 0], uv[0, 1], depth[0])
    np.testing.assert_allclose(back, [0.50, -0.05, 0.02], atol=1e-9)


def test_table_depth_is_camera_height(camera):
    frame = Renderer(camera, sample_look(np.random.default_rng(0), "bright")).render([])
    assert frame.depth.min() == pytest.approx(0.45, abs=1e-6)
    assert frame.depth.max() == pytest.approx(0.45, abs=1e-6)
    mm = sensor_depth(frame.depth, np.random.default_rng(1))
    valid = mm[mm > 0]
    assert abs(float(np.median(valid)) - 450.0) <= 0.5
    assert (mm == 0).mean() < 0.01


@pytest.mark.parametrize(
    ("class_name", "x", "y"), [("square", 0.30, 0.15), ("hexagon", 0.52, -0.2), ("round", 0.4, 0.0)]
)
def test_rendered_object_back_projects_to_its_base_frame_position(camera, class_name, x, y):
    """Find the object's top face in the sensor depth alone, back-project its centroid."""
    obj = _object(class_name, x, y)
    frame = Renderer(camera, sample_look(np.random.default_rng(2), "dim")).render([obj])
    mm = sensor_depth(frame.depth, np.random.default_rng(3)).astype(float)
    top_mm = (0.45 - obj.height) * 1000
    top = np.abs(mm - top_mm) < 3.0
    assert top.sum() > 300
    vs, us = np.nonzero(top)
    depth = float(np.median(mm[top])) / 1000
    assert depth * 1000 == pytest.approx(450 - obj.height * 1000, abs=1.0)  # eq. 2: H_o = H_c - D
    point = camera.back_project(us.mean(), vs.mean(), depth)
    assert math.hypot(point[0] - x, point[1] - y) < 0.0015
    assert point[2] == pytest.approx(obj.height, abs=0.001)


def test_letter_top_is_drawn_from_its_strokes(camera):
    obj = _object("letter_e", 0.4, 0.0, yaw=0.0)
    frame = Renderer(camera, sample_look(np.random.default_rng(4), "bright")).render([obj])
    top = np.abs(frame.depth - (0.45 - obj.height)) < 1e-4
    hull_area_px = 0.034**2 * obj.scale**2 * (466 / (0.45 - obj.height)) ** 2
    # an E covers clearly less than its bounding square, but most of it
    assert 0.5 * hull_area_px < top.sum() < 0.9 * hull_area_px


def test_container_floor_and_rim_depths(camera):
    box = _object("white_container", 0.40, 0.0, yaw=0.0)
    frame = Renderer(camera, sample_look(np.random.default_rng(5), "bright")).render([box])
    centre = frame.depth[320, 320]
    assert centre == pytest.approx(0.45 - CONTAINER_FLOOR, abs=1e-5)  # the floor
    assert frame.depth.min() == pytest.approx(0.45 - box.height, abs=1e-5)  # the rim


def test_dim_is_darker_than_bright(camera):
    objects = [_object("square", 0.35, 0.1), _object("white_container", 0.45, -0.1)]
    bright = [
        Renderer(camera, sample_look(np.random.default_rng(s), "bright")).render(objects).rgb.mean()
        for s in range(4)
    ]
    dim = [
        Renderer(camera, sample_look(np.random.default_rng(s), "dim")).render(objects).rgb.mean()
        for s in range(4)
    ]
    assert max(dim) < min(bright)


def test_same_seed_same_pixels_other_seed_other_pixels(camera):
    def draw(seed):
        rng = np.random.default_rng(seed)
        return Renderer(camera, sample_look(rng, "bright")).render([_object("flower", 0.4, 0.1)]).rgb

    assert np.array_equal(draw(7), draw(7))
    assert not np.array_equal(draw(7), draw(8))


def test_distorted_camera_round_trip(cell):
    from dataclasses import replace

    intr = replace(cell.camera.intrinsics.intrinsics(), distortion=(0.05, -0.02, 0.0, 0.0, 0.0))
    camera = CameraModel(intr, cell.camera.pose.pose())
    point = np.array([[0.55, 0.2, 0.01]])
    uv, depth = camera.project(point)
    np.testing.assert_allclose(camera.back_project(uv[0, 0], uv[0, 1], depth[0]), point[0], atol=1e-6)
