"""`mlmd calibrate extrinsics` from a synthetic photo of a chessboard or ArUco markers on the
table, taken from a known camera pose that differs from the config's."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from mlmd_plugins.calibration.boards import Chessboard
from mlmd_plugins.calibration.solve import board_pose_in_base, rpy_from_rotation

from mlmd.cli import main
from mlmd.config import load_cell_config, shipped_config
from mlmd.model import Pose
from tests.test_calibrate_render import chessboard_photo, markers_photo, save

BOARD = Chessboard(9, 6, 0.025)
#: Where the camera really is: a few mm and degrees off the sim cell's nominal pose.
TRUE_POSE = Pose.from_xyz_rpy((0.412, -0.011, 0.457), tuple(math.radians(a) for a in (178.6, 1.2, -88.3)))


@pytest.fixture
def config(tmp_path) -> Path:
    path = tmp_path / "cell.yaml"
    shutil.copy(shipped_config(), path)
    return path


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1)))


def assert_pose_recovered(config: Path) -> None:
    camera = load_cell_config(config).camera
    found = camera.pose.pose()
    assert np.linalg.norm(np.subtract(found.position, TRUE_POSE.position)) < 0.002
    assert angle_deg(found.rotation(), TRUE_POSE.rotation()) < 0.3
    assert camera.pose_reprojection_error_px is not None and camera.pose_reprojection_error_px < 0.5


def board_photo(folder: Path, origin, yaw_deg: float) -> Path:
    x_bt = board_pose_in_base(origin, math.radians(yaw_deg))
    x_ct = np.linalg.inv(TRUE_POSE.matrix()) @ x_bt
    intrinsics = load_cell_config(shipped_config()).camera.intrinsics.intrinsics()
    return save(folder / f"board_{yaw_deg:g}.png", chessboard_photo(BOARD, x_ct, intrinsics, seed=3))


def run_board(photo: Path, config: Path, origin, yaw_deg: float) -> int:
    return main(
        ["calibrate", "extrinsics", str(photo), "--board", "9x6", "--square-mm", "25",
         "--board-origin=" + ",".join(str(v) for v in origin), "--board-yaw-deg", str(yaw_deg),
         "--config", str(config)]
    )  # fmt: skip


def test_rpy_inverts_pose_from_xyz_rpy():
    for rpy_deg in ((180, 0, -90), (178.6, 1.2, -88.3), (10, -20, 30), (-170, 45, 120), (0, 0, 0)):
        rpy = tuple(math.radians(a) for a in rpy_deg)
        back = rpy_from_rotation(Pose.from_xyz_rpy((0, 0, 0), rpy).rotation())
        again = Pose.from_xyz_rpy((0, 0, 0), back).rotation()
        assert angle_deg(again, Pose.from_xyz_rpy((0, 0, 0), rpy).rotation()) < 1e-6


@pytest.mark.parametrize("yaw_deg", [20.0, 200.0, -75.0])
def test_chessboard_recovers_the_camera_pose_whichever_way_the_board_lies(config, tmp_path, yaw_deg):
    # A board turned by 180 degrees shows the same grid; only its black corner squares
    # tell which way round it is, so 20 and 200 degrees both test that.
    origin = (0.33, 0.06, 0.002)
    before = yaml.safe_load(config.read_text())
    assert run_board(board_photo(tmp_path, origin, yaw_deg), config, origin, yaw_deg) == 0
    assert_pose_recovered(config)
    after = yaml.safe_load(config.read_text())
    for data in (before, after):
        data["camera"].pop("pose")
        data["camera"].pop("pose_reprojection_error_px", None)
    assert after == before


def test_a_wrong_board_position_moves_the_camera_by_as_much(config, tmp_path):
    origin = (0.33, 0.06, 0.002)
    photo = board_photo(tmp_path, origin, 20.0)
    assert run_board(photo, config, (0.34, 0.06, 0.002), 20.0) == 0
    found = load_cell_config(config).camera.pose.pose()
    assert np.subtract(found.position, TRUE_POSE.position) == pytest.approx((0.01, 0.0, 0.0), abs=0.002)


def test_chessboard_errors_name_the_photo_and_options(config, tmp_path, capsys):
    blank = save(tmp_path / "blank.png", np.full((640, 640), 200, np.uint8))
    assert run_board(blank, config, (0.3, 0.0, 0.0), 0.0) == 1
    assert f"{blank}: no 9x6 chessboard found" in capsys.readouterr().err
    small = save(tmp_path / "small.png", np.full((480, 640), 200, np.uint8))
    assert run_board(small, config, (0.3, 0.0, 0.0), 0.0) == 1
    assert f"{small}: is 640x480" in capsys.readouterr().err
    assert main(["calibrate", "extrinsics", str(blank), "--config", str(config)]) == 1
    assert "--board-origin: required" in capsys.readouterr().err
    assert (
        main(["calibrate", "extrinsics", str(blank), "--board-origin", "1,2", "--config", str(config)]) == 1
    )
    assert "--board-origin: expected X,Y,Z" in capsys.readouterr().err
    assert main(["calibrate", "extrinsics", str(blank), "--board", "8x6", "--board-origin", "0.3,0,0",
                 "--config", str(config)]) == 1  # fmt: skip
    # same-parity boards are refused once found; an absent one is named first
    assert "8x6" in capsys.readouterr().err


def test_same_parity_board_is_refused_with_the_reason(config, tmp_path, capsys):
    board = Chessboard(8, 6, 0.025)
    x_ct = np.linalg.inv(TRUE_POSE.matrix()) @ board_pose_in_base((0.33, 0.06, 0.0), 0.3)
    intrinsics = load_cell_config(shipped_config()).camera.intrinsics.intrinsics()
    photo = save(tmp_path / "b86.png", chessboard_photo(board, x_ct, intrinsics))
    assert main(["calibrate", "extrinsics", str(photo), "--board", "8x6", "--board-origin", "0.33,0.06,0",
                 "--config", str(config)]) == 1  # fmt: skip
    assert "same parity" in capsys.readouterr().err


MARKERS = {3: (0.25, -0.17), 7: (0.55, 0.16), 11: (0.52, -0.15), 19: (0.27, 0.15), 23: (0.40, 0.02)}


def write_markers(path: Path, centres) -> Path:
    path.write_text(yaml.safe_dump({"markers": {k: [x, y, 0.0] for k, (x, y) in centres.items()}}))
    return path


def test_aruco_markers_recover_the_camera_pose(config, tmp_path):
    intrinsics = load_cell_config(shipped_config()).camera.intrinsics.intrinsics()
    photo = save(
        tmp_path / "markers.png",
        markers_photo("DICT_4X4_50", MARKERS, 0.04, np.linalg.inv(TRUE_POSE.matrix()), intrinsics),
    )
    markers = write_markers(tmp_path / "markers.yaml", MARKERS)
    args = ["calibrate", "extrinsics", str(photo), "--aruco", "DICT_4X4_50", "--markers", str(markers)]
    assert main([*args, "--config", str(config)]) == 0
    assert_pose_recovered(config)


def test_aruco_errors_name_the_file_and_the_markers(config, tmp_path, capsys):
    intrinsics = load_cell_config(shipped_config()).camera.intrinsics.intrinsics()
    photo = save(
        tmp_path / "markers.png",
        markers_photo("DICT_4X4_50", MARKERS, 0.04, np.linalg.inv(TRUE_POSE.matrix()), intrinsics),
    )
    base = ["calibrate", "extrinsics", str(photo), "--config", str(config), "--aruco", "DICT_4X4_50"]
    other = write_markers(
        tmp_path / "other.yaml", {30: (0.3, 0.0), 31: (0.4, 0.1), 32: (0.5, 0.0), 33: (0.4, -0.1)}
    )
    assert main([*base, "--markers", str(other)]) == 1
    assert f"{photo}: 0 of the listed markers found" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("markers: {3: [0.1, 0.2]}\n")
    assert main([*base, "--markers", str(bad)]) == 1
    assert f"{bad}: markers.3: expected [x, y, z]" in capsys.readouterr().err
    assert main([*base[:-2], "--aruco", "DICT_NOPE", "--markers", str(other)]) == 1
    assert "unknown dictionary 'DICT_NOPE'" in capsys.readouterr().err
    assert main([*base[:-2], "--markers", str(other)]) == 1
    assert "--aruco and --markers go together" in capsys.readouterr().err


def test_dry_run_writes_nothing(config, tmp_path, capsys):
    origin = (0.33, 0.06, 0.002)
    photo = board_photo(tmp_path, origin, 20.0)
    before = config.read_text()
    args = ["calibrate", "extrinsics", str(photo), "--board-origin=0.33,0.06,0.002", "--board-yaw-deg", "20"]
    assert main([*args, "--config", str(config), "--dry-run"]) == 0
    assert config.read_text() == before
    assert "camera xyz 0.412" in capsys.readouterr().out
