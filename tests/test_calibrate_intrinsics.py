"""`mlmd calibrate intrinsics` on synthetic chessboard photos taken by a known camera."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mlmd_plugins.calibration.boards import Chessboard

from mlmd.cli import main
from mlmd.config import load_cell_config, shipped_config
from mlmd.model import CameraIntrinsics
from tests.test_calibrate_render import chessboard_photo, rot, save, transform

BOARD = Chessboard(9, 6, 0.025)
#: The camera that takes the photos: not the config's, so the result must come from them.
TRUE = CameraIntrinsics(640, 640, 471.5, 468.0, 314.0, 326.5)
#: Board tilts (about x, about y, about z, degrees) and centre offsets in the camera frame.
VIEWS = [
    (0, 0, 0, (0.0, 0.0, 0.45)),
    (25, 0, 10, (0.03, 0.02, 0.47)),
    (-25, 5, -15, (-0.03, 0.03, 0.48)),
    (5, 28, 30, (0.02, -0.03, 0.46)),
    (-5, -28, -25, (-0.02, -0.02, 0.44)),
    (18, 18, 90, (0.0, 0.04, 0.50)),
    (-18, -18, 60, (0.05, 0.0, 0.52)),
    (10, -22, -60, (-0.05, 0.01, 0.50)),
    # towards the corners of the view, where distortion shows most
    (10, 10, 5, (0.12, 0.11, 0.52)),
    (-10, 10, -5, (-0.12, 0.11, 0.52)),
    (10, -10, 95, (0.12, -0.11, 0.52)),
    (-10, -10, 85, (-0.12, -0.11, 0.52)),
]


def board_view(tilt_x: float, tilt_y: float, spin: float, centre) -> np.ndarray:
    """X_CT: the board facing the camera, tilted, its centre at ``centre`` (camera frame)."""
    r = rot("x", 180 + tilt_x) @ rot("y", tilt_y) @ rot("z", spin)
    middle = np.array([(BOARD.cols - 1) / 2, (BOARD.rows - 1) / 2, 0.0]) * BOARD.square_m
    return transform(r, np.asarray(centre) - r @ middle)


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("photos")
    return [
        save(folder / f"board_{i}.png", chessboard_photo(BOARD, board_view(*view), TRUE, seed=i))
        for i, view in enumerate(VIEWS)
    ]


@pytest.fixture
def config(tmp_path) -> Path:
    path = tmp_path / "cell.yaml"
    shutil.copy(shipped_config(), path)
    return path


def run(photos, config, *extra) -> int:
    return main(
        [
            "calibrate",
            "intrinsics",
            *map(str, photos),
            "--board",
            "9x6",
            "--square-mm",
            "25",
            "--config",
            str(config),
            *extra,
        ]
    )


def test_recovers_the_camera_and_keeps_the_rest_of_the_config(photos, config):
    before_text = config.read_text()
    assert run(photos, config) == 0
    k = load_cell_config(config).camera.intrinsics
    for name in ("fx", "fy", "cx", "cy"):
        assert getattr(k, name) == pytest.approx(getattr(TRUE, name), rel=0.01), name
    assert (k.width, k.height) == (640, 640)
    # No lens distortion in the photos: the fitted model moves no pixel of the view by much.
    assert len(k.distortion) == 5
    grid = np.mgrid[20:640:40, 20:640:40].reshape(2, -1).T.astype(np.float64)
    fitted = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
    undone = cv2.undistortPoints(grid.reshape(-1, 1, 2), fitted, np.array(k.distortion), P=fitted)
    assert np.abs(undone.reshape(-1, 2) - grid).max() < 1.0
    assert k.reprojection_error_px is not None and k.reprojection_error_px < 0.3
    # Everything but camera.intrinsics is as it was, comments included; the old file is kept.
    before, after = yaml.safe_load(before_text), yaml.safe_load(config.read_text())
    before["camera"].pop("intrinsics"), after["camera"].pop("intrinsics")
    assert after == before
    comments = [line for line in before_text.splitlines() if line.lstrip().startswith("#")]
    assert comments and all(line in config.read_text().splitlines() for line in comments)
    assert config.with_name("cell.yaml.bak").read_text() == before_text


def test_a_photo_without_a_board_is_named_and_skipped(photos, config, tmp_path, capsys):
    blank = save(tmp_path / "blank.png", np.full((640, 640), 128, np.uint8))
    assert run([*photos[:6], blank], config) == 0
    captured = capsys.readouterr()
    assert f"{blank}: no 9x6 chessboard found" in captured.err
    assert "6 photos used" in captured.out


def test_too_few_photos_with_a_board_refuses_and_writes_nothing(photos, config, tmp_path, capsys):
    blank = save(tmp_path / "blank.png", np.full((640, 640), 128, np.uint8))
    before = config.read_text()
    assert run([*photos[:4], blank], config) == 1
    err = capsys.readouterr().err
    assert "only 4 of 5 photos" in err and "at least 5" in err and str(blank) in err
    assert config.read_text() == before
    assert not config.with_name("cell.yaml.bak").exists()


def test_unreadable_photo_and_other_sizes_are_named(photos, config, tmp_path, capsys):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not an image")
    assert run([*photos, broken], config) == 1
    assert f"{broken}: cannot be read as an image" in capsys.readouterr().err
    small = save(tmp_path / "small.png", np.full((480, 640), 128, np.uint8))
    assert run([*photos, small], config) == 1
    assert f"{small}: is 640x480" in capsys.readouterr().err


def test_bad_board_options_are_named(photos, config, capsys):
    assert main(["calibrate", "intrinsics", str(photos[0]), "--board", "9by6", "--config", str(config)]) == 1
    assert "--board" in capsys.readouterr().err
    assert main(["calibrate", "intrinsics", str(photos[0]), "--square-mm", "0", "--config", str(config)]) == 1
    assert "--square-mm" in capsys.readouterr().err


def test_poor_calibration_warns_loudly(photos, config, capsys):
    # A wavy warp of a few pixels, as a board that is not flat makes: no lens explains it.
    v, u = np.mgrid[0:640, 0:640].astype(np.float32)
    map_u = u + 2.5 * np.sin(v / 9.0)
    map_v = v + 2.5 * np.cos(u / 11.0)
    warped = []
    for i, path in enumerate(photos):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        gray = cv2.remap(gray, map_u, map_v, cv2.INTER_LINEAR, borderValue=110)
        warped.append(save(config.parent / f"warped_{i}.png", gray))
    assert run(warped, config) == 0
    err = capsys.readouterr().err
    assert "POOR CALIBRATION" in err
