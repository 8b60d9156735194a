"""Synthetic calibration photos: a chessboard or ArUco markers seen by a known camera.

A flat texture (the board, or the table with markers) is warped into the image by the
homography of its plane through the known K and pose, rendered at twice the resolution
and averaged down, so edges are anti-aliased like a real photo's. The tests here check
the renderer itself against cv2.projectPoints, so the calibration tests build on it.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from mlmd_plugins.calibration.boards import Chessboard, find_chessboard

from mlmd.model import CameraIntrinsics, Pose

SUPERSAMPLE = 2


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def transform(r: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def render_plane(
    texture: np.ndarray,
    tex_to_plane: np.ndarray,
    x_cp: np.ndarray,
    k: np.ndarray,
    size: tuple[int, int],
    seed: int = 0,
) -> np.ndarray:
    """Grey photo (h, w) of a textured plane with pose ``x_cp`` (plane frame in the camera).

    ``tex_to_plane`` maps texel indices (homogeneous) to plane coordinates in metres.
    """
    s = SUPERSAMPLE
    # Pixel centres at integers in both images: the big image's block of s x s pixels
    # that averages into pixel i has its centre at s * i + (s - 1) / 2.
    scale = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]])
    plane_to_image = k @ np.column_stack([x_cp[:3, 0], x_cp[:3, 1], x_cp[:3, 3]])
    h = scale @ plane_to_image @ tex_to_plane
    w, hgt = size
    big = cv2.warpPerspective(
        texture, h, (w * s, hgt * s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=110
    )
    image = cv2.resize(big, (w, hgt), interpolation=cv2.INTER_AREA).astype(np.float64)
    noise = np.random.default_rng(seed).normal(0.0, 1.5, image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def chessboard_texture(board: Chessboard, px_per_m: float = 4000.0) -> tuple[np.ndarray, np.ndarray]:
    """The board's texture and its texel-to-board-frame map (see boards.py for the frame).

    Square (a, b) spans [a, a+1] x [b, b+1] squares; it is black when a + b is even, so
    the square diagonally outside the origin corner, (-1, -1), is black.
    """
    sq = board.square_m
    x0, y0 = -2 * sq, -2 * sq  # a white margin of one square around the squares
    width, height = (board.cols + 3) * sq, (board.rows + 3) * sq
    nx, ny = round(width * px_per_m), round(height * px_per_m)
    xs = x0 + (np.arange(nx) + 0.5) / px_per_m
    ys = y0 + (np.arange(ny) + 0.5) / px_per_m
    a = np.floor(xs / sq).astype(int)[None, :]
    b = np.floor(ys / sq).astype(int)[:, None]
    inside = (a >= -1) & (a <= board.cols - 1) & (b >= -1) & (b <= board.rows - 1)
    black = inside & ((a + b) % 2 == 0)
    texture = np.where(black, 25, 235).astype(np.uint8)
    tex_to_plane = np.array(
        [[1 / px_per_m, 0, x0 + 0.5 / px_per_m], [0, 1 / px_per_m, y0 + 0.5 / px_per_m], [0, 0, 1]]
    )
    return texture, tex_to_plane


def chessboard_photo(
    board: Chessboard, x_ct: np.ndarray, intrinsics: CameraIntrinsics, seed: int = 0
) -> np.ndarray:
    """A photo of ``board`` at X_CT (board frame in the camera frame)."""
    texture, tex_to_plane = chessboard_texture(board)
    return render_plane(
        texture, tex_to_plane, x_ct, intrinsics.matrix(), (intrinsics.width, intrinsics.height), seed
    )


def markers_photo(
    dictionary: str,
    centres: dict[int, tuple[float, float]],
    side_m: float,
    x_cb: np.ndarray,
    intrinsics: CameraIntrinsics,
    px_per_m: float = 3000.0,
) -> np.ndarray:
    """A photo of ArUco markers lying face up on the table plane z = 0 of the base frame."""
    xs = [c[0] for c in centres.values()]
    ys = [c[1] for c in centres.values()]
    x_min, x_max = min(xs) - 2 * side_m, max(xs) + 2 * side_m
    y_min, y_max = min(ys) - 2 * side_m, max(ys) + 2 * side_m
    nx, ny = int((x_max - x_min) * px_per_m), int((y_max - y_min) * px_per_m)
    texture = np.full((ny, nx), 235, np.uint8)
    aruco = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    side_px = round(side_m * px_per_m)
    for marker_id, (x, y) in centres.items():
        tile = cv2.aruco.generateImageMarker(aruco, marker_id, side_px)
        # Texel column a is base x; texel row b runs along base -y, so that the printed
        # marker is seen from above the right way round, not mirrored.
        col = round((x - x_min) * px_per_m - side_px / 2)
        row = round((y_max - y) * px_per_m - side_px / 2)
        texture[row : row + side_px, col : col + side_px] = tile
    tex_to_plane = np.array(
        [[1 / px_per_m, 0, x_min + 0.5 / px_per_m], [0, -1 / px_per_m, y_max - 0.5 / px_per_m], [0, 0, 1]]
    )
    return render_plane(
        texture, tex_to_plane, x_cb, intrinsics.matrix(), (intrinsics.width, intrinsics.height)
    )


def save(path: Path, gray: np.ndarray) -> Path:
    cv2.imwrite(str(path), gray)
    return path


# --------------------------------------------------------------------------- tests of the renderer

K_TEST = CameraIntrinsics(640, 640, 466.0, 466.0, 320.0, 320.0)


def test_rendered_chessboard_corners_are_where_the_camera_model_puts_them():
    board = Chessboard(9, 6, 0.025)
    x_ct = transform(rot("x", 180) @ rot("y", 15) @ rot("z", 10), [-0.1, -0.05, 0.45])
    gray = chessboard_photo(board, x_ct, K_TEST)
    found = find_chessboard(gray, board)
    assert found is not None
    pts = board.object_points()
    expected, _ = cv2.projectPoints(pts, cv2.Rodrigues(x_ct[:3, :3])[0], x_ct[:3, 3], K_TEST.matrix(), None)
    # OpenCV may start the grid at any corner: match each found corner to the nearest.
    expected = expected.reshape(-1, 2)
    nearest = np.linalg.norm(found[:, None, :] - expected[None, :, :], axis=2).min(axis=1)
    assert len(found) == len(expected)
    assert nearest.max() < 0.2


def test_rendered_markers_are_found_with_their_ids_near_their_projected_centres():
    from mlmd_plugins.calibration.boards import find_marker_centres

    centres = {3: (0.30, -0.10), 7: (0.50, 0.12), 11: (0.45, -0.15)}
    x_bc = Pose.from_xyz_rpy((0.40, 0.0, 0.45), (math.pi, 0.0, -math.pi / 2)).matrix()
    gray = markers_photo("DICT_4X4_50", centres, 0.04, np.linalg.inv(x_bc), K_TEST)
    seen = find_marker_centres(gray, "DICT_4X4_50")
    assert set(seen) == set(centres)
    from mlmd.camera import project

    pose = Pose.from_matrix(x_bc)
    for marker_id, (x, y) in centres.items():
        u, v, _ = project(np.array([[x, y, 0.0]]), K_TEST, pose)[0]
        assert np.hypot(*(seen[marker_id] - (u, v))) < 0.3
