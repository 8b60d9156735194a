from __future__ import annotations

import numpy as np
import pytest

from mlmd.camera import back_project, pixel_on_plane, project, table_depth_m
from mlmd.config import load_cell_config
from tests.support import REPO


@pytest.fixture
def camera():
    cell = load_cell_config(REPO / "cell_configs" / "sim_cell.yaml")
    return cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()


def test_point_under_the_camera_projects_to_the_principal_point(camera) -> None:
    k, pose = camera
    uvz = project(np.array([[0.40, 0.0, 0.0]]), k, pose)[0]
    assert uvz == pytest.approx([k.cx, k.cy, 0.45])


def test_image_axes_match_the_cell(camera) -> None:
    k, pose = camera
    far, left = project(np.array([[0.50, 0.0, 0.0], [0.40, 0.1, 0.0]]), k, pose)
    assert far[1] < k.cy  # farther from the robot (+x) is up in the image
    assert left[0] < k.cx  # +y is to the left in the image


def test_back_projection_inverts_projection(camera) -> None:
    k, pose = camera
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(0.2, 0.6, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(0, 0.05, 50)])
    uvz = project(pts, k, pose)
    assert back_project(uvz[:, :2], uvz[:, 2], k, pose) == pytest.approx(pts, abs=1e-12)
    on_plane = pixel_on_plane(uvz[:, :2], 0.0, k, pose)
    assert on_plane[:, 2] == pytest.approx(0.0, abs=1e-12)
    assert table_depth_m((k.cx, k.cy), 0.0, k, pose) == pytest.approx(0.45)
