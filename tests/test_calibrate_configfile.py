"""Writing calibration results into a cell config: line by line where the layout allows,
a PyYAML rewrite where it does not, always with a .bak copy and a valid result."""

from __future__ import annotations

import pytest
import yaml
from mlmd_plugins.calibration.configfile import REWRITE_HEADER, write_camera_updates

from mlmd.config import ConfigError, load_cell_config, shipped_config

POSE = {
    "pose": {"xyz": [0.41, -0.01, 0.46], "rpy_deg": [179.0, 1.0, -89.0]},
    "pose_reprojection_error_px": 0.07,
}

BLOCK_CAMERA = """\
camera:
  # the lens
  intrinsics:
    width: 640
    height: 640
    fx: 466.0   # nominal
    fy: 466.0
    cx: 320.0
    cy: 320.0
  pose:
    xyz: [0.40, 0.0, 0.45]
    rpy_deg: [180.0, 0.0, -90.0]
  # depth in millimetres
  depth_unit_m: 0.001
"""


def cell_with_camera(tmp_path, camera_text: str):
    text = shipped_config().read_text()
    start, end = text.index("camera:"), text.index("table:")
    path = tmp_path / "cell.yaml"
    path.write_text(text[:start] + camera_text + "\n" + text[end:])
    return path


def test_block_style_entries_are_replaced_and_the_comments_around_them_kept(tmp_path):
    path = cell_with_camera(tmp_path, BLOCK_CAMERA)
    before = path.read_text()
    backup, kept = write_camera_updates(path, POSE)
    assert kept and backup.read_text() == before
    text = path.read_text()
    assert (
        "  # the lens\n" in text and "  # depth in millimetres\n" in text and "fx: 466.0   # nominal" in text
    )
    camera = load_cell_config(path).camera
    assert camera.pose.xyz == (0.41, -0.01, 0.46) and camera.pose_reprojection_error_px == 0.07
    assert camera.depth_unit_m == 0.001 and camera.intrinsics.fx == 466.0


def test_flow_style_camera_is_rewritten_whole_with_a_header(tmp_path):
    path = cell_with_camera(
        tmp_path,
        "camera: {intrinsics: {width: 640, height: 640, fx: 466.0, fy: 466.0, cx: 320.0, cy: 320.0}, "
        "pose: {xyz: [0.4, 0.0, 0.45]}}\n",
    )
    before = yaml.safe_load(path.read_text())
    _, kept = write_camera_updates(path, POSE)
    assert not kept and path.read_text().startswith(REWRITE_HEADER)
    after = yaml.safe_load(path.read_text())
    assert list(after) == list(before)  # same key order
    assert after["camera"]["pose"] == POSE["pose"] and after["table"] == before["table"]


def test_an_update_that_would_make_the_config_invalid_is_refused(tmp_path):
    path = cell_with_camera(tmp_path, BLOCK_CAMERA)
    before = path.read_text()
    with pytest.raises(ConfigError) as err:
        write_camera_updates(path, {"pose": {"xyz": [0.4, 0.0]}})
    assert err.value.key == "camera.pose.xyz" and str(path) in str(err.value)
    assert path.read_text() == before and not path.with_name("cell.yaml.bak").exists()
