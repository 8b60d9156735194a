"""The calibration maths: intrinsics from several board photos, the camera pose from one.

Frames: B is the robot base, C the camera (OpenCV axes), T the target (board or the base
plane itself for markers). X_AB is frame B in frame A, as in mlmd.camera.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mlmd_plugins.calibration.boards import (
    CalibrationError,
    Chessboard,
    MarkerMap,
    board_points_from,
    find_chessboard,
    find_marker_centres,
    origin_candidates,
    read_gray,
)

from mlmd.model import CameraIntrinsics, Pose

#: Fewest photos with a board that ``calibrate intrinsics`` accepts.
MIN_PHOTOS = 5
#: Above this RMS reprojection error (pixels) a calibration is poor.
POOR_ERROR_PX = 1.0


def rpy_from_rotation(r: np.ndarray) -> tuple[float, float, float]:
    """Fixed-axis roll, pitch, yaw (radians) with R = Rz(yaw) Ry(pitch) Rx(roll).

    The inverse of :meth:`mlmd.model.Pose.from_xyz_rpy`. At pitch = +-90 degrees roll and
    yaw are not apart; roll is then taken as 0.
    """
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-9:
        return 0.0, pitch, math.atan2(-r[0, 1], r[1, 1])
    return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])


def pose_from_rt(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV's (rvec, tvec) as a 4x4 transform."""
    import cv2

    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float))[0]
    m[:3, 3] = np.asarray(tvec, dtype=float).ravel()
    return m


def rms_error(observed: np.ndarray, projected: np.ndarray) -> float:
    """Root mean square distance in pixels between two (N, 2) point sets."""
    return float(np.sqrt(np.mean(np.sum((observed - projected) ** 2, axis=1))))


# --------------------------------------------------------------------------- intrinsics


@dataclass(frozen=True)
class IntrinsicsResult:
    """Calibrated intrinsics, their RMS reprojection error and each photo's own."""

    intrinsics: CameraIntrinsics
    rms_px: float
    per_photo_px: dict[Path, float]
    skipped: tuple[Path, ...]  # photos where no board was found


def calibrate_intrinsics(
    photos: Sequence[Path], board: Chessboard, free_k3: bool = False
) -> IntrinsicsResult:
    """Intrinsics from chessboard photos (findChessboardCorners, cornerSubPix, calibrateCamera).

    The distortion model is OpenCV's (k1, k2, p1, p2, k3) with k3 held at 0 unless
    ``free_k3``: for ordinary lenses such as a RealSense's, k3 only fits the noise where
    the photos do not reach the corners of the view, and bends the corners badly.

    Photos without a board are skipped and listed; fewer than MIN_PHOTOS with a board,
    unreadable photos and photos of another size raise CalibrationError naming them.
    """
    import cv2

    object_points, image_points, used, skipped = [], [], [], []
    size: tuple[int, int] | None = None
    first: Path | None = None
    for path in photos:
        gray = read_gray(Path(path))
        shape = (gray.shape[1], gray.shape[0])
        if size is None:
            size, first = shape, Path(path)
        elif shape != size:
            raise CalibrationError(
                f"{path}: is {shape[0]}x{shape[1]}, but {first} is {size[0]}x{size[1]}; "
                "all photos must come from the same camera mode"
            )
        corners = find_chessboard(gray, board)
        if corners is None:
            skipped.append(Path(path))
            continue
        object_points.append(board.object_points().astype(np.float32))
        image_points.append(corners.astype(np.float32).reshape(-1, 1, 2))
        used.append(Path(path))
    if len(used) < MIN_PHOTOS:
        missing = "".join(f"\n  {p}: no {board.cols}x{board.rows} chessboard found" for p in skipped)
        raise CalibrationError(
            f"only {len(used)} of {len(photos)} photos show the {board.cols}x{board.rows} board; "
            f"at least {MIN_PHOTOS} are needed, at different tilts and places in the view{missing}"
        )
    assert size is not None
    flags = 0 if free_k3 else cv2.CALIB_FIX_K3
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        object_points, image_points, size, None, None, flags=flags
    )
    per_photo = {}
    for path, obj, img, rvec, tvec in zip(used, object_points, image_points, rvecs, tvecs, strict=True):
        projected, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
        per_photo[path] = rms_error(img.reshape(-1, 2), projected.reshape(-1, 2))
    intrinsics = CameraIntrinsics(
        width=size[0],
        height=size[1],
        fx=float(k[0, 0]),
        fy=float(k[1, 1]),
        cx=float(k[0, 2]),
        cy=float(k[1, 2]),
        distortion=tuple(float(d) for d in np.ravel(dist)),
    )
    return IntrinsicsResult(intrinsics, float(rms), per_photo, tuple(skipped))


# --------------------------------------------------------------------------- extrinsics


@dataclass(frozen=True)
class ExtrinsicsResult:
    """The camera pose in the base frame (X_BC) and the RMS reprojection error of the fit."""

    camera_pose: Pose
    rms_px: float
    points: int


def _solve_pnp(
    points: np.ndarray, pixels: np.ndarray, intrinsics: CameraIntrinsics
) -> tuple[np.ndarray, float]:
    """X_CT (target in camera) from target points and their pixels, and the RMS error."""
    import cv2

    k, dist = intrinsics.matrix(), np.asarray(intrinsics.distortion, dtype=float)
    # IPPE is made for planar targets (boards, markers on the table), SQPnP takes any
    # layout; Levenberg-Marquardt then refines either answer.
    centred = points - points.mean(axis=0)
    # planar: the points' RMS distance from their best plane is under 0.1 mm
    planar = np.linalg.svd(centred, compute_uv=False)[-1] < 1e-4 * np.sqrt(len(points))
    method = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    ok, rvec, tvec = cv2.solvePnP(points, pixels, k, dist, flags=method)
    if not ok:
        raise CalibrationError("solvePnP found no camera pose for the target")
    rvec, tvec = cv2.solvePnPRefineLM(points, pixels, k, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(points, rvec, tvec, k, dist)
    return pose_from_rt(rvec, tvec), rms_error(pixels, projected.reshape(-1, 2))


def board_pose_in_base(origin_xyz: Sequence[float], yaw_rad: float) -> np.ndarray:
    """X_BT of a board lying face up on the table: its origin and its x axis's yaw."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = origin_xyz
    return m


def extrinsics_from_chessboard(
    photo: Path, board: Chessboard, x_bt: np.ndarray, intrinsics: CameraIntrinsics
) -> ExtrinsicsResult:
    """X_BC = X_BT (X_CT)^-1 from one photo of a chessboard at a known pose X_BT."""
    gray = read_gray(photo)
    _check_size(photo, gray, intrinsics)
    corners = find_chessboard(gray, board)
    if corners is None:
        raise CalibrationError(f"{photo}: no {board.cols}x{board.rows} chessboard found")
    # Of the two corners next to a black corner square, the origin is the one whose
    # frame has z out of the printed face, i.e. towards the camera.
    for origin in origin_candidates(gray, corners, board, photo):
        x_ct, rms = _solve_pnp(board_points_from(origin, board), corners, intrinsics)
        if float(x_ct[:3, 2] @ x_ct[:3, 3]) < 0:
            x_bc = x_bt @ np.linalg.inv(x_ct)
            return ExtrinsicsResult(Pose.from_matrix(x_bc), rms, len(corners))
    raise CalibrationError(f"{photo}: the board's printed face does not face the camera")


def extrinsics_from_markers(
    photo: Path, markers: MarkerMap, intrinsics: CameraIntrinsics
) -> ExtrinsicsResult:
    """X_BC from ArUco markers whose centres are known in the base frame (at least 4 seen)."""
    gray = read_gray(photo)
    _check_size(photo, gray, intrinsics)
    seen = find_marker_centres(gray, markers.dictionary)
    common = sorted(set(seen) & set(markers.centres))
    if len(common) < 4:
        raise CalibrationError(
            f"{photo}: {len(common)} of the listed markers found (ids seen: {sorted(seen) or 'none'}, "
            f"listed: {sorted(markers.centres)}); at least 4 are needed"
        )
    points = np.array([markers.centres[i] for i in common], dtype=float)
    pixels = np.array([seen[i] for i in common], dtype=float)
    if np.linalg.matrix_rank(points[1:] - points[0], tol=1e-3) < 2:
        raise CalibrationError(f"{photo}: the markers found lie on one line; spread them over the table")
    x_cb, rms = _solve_pnp(points, pixels, intrinsics)
    return ExtrinsicsResult(Pose.from_matrix(np.linalg.inv(x_cb)), rms, len(common))


def _check_size(photo: Path, gray: np.ndarray, intrinsics: CameraIntrinsics) -> None:
    if (gray.shape[1], gray.shape[0]) != (intrinsics.width, intrinsics.height):
        raise CalibrationError(
            f"{photo}: is {gray.shape[1]}x{gray.shape[0]}, but the config's camera.intrinsics are for "
            f"{intrinsics.width}x{intrinsics.height}; calibrate the intrinsics in this mode first"
        )
