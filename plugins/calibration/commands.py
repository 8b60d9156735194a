"""``mlmd calibrate intrinsics`` and ``mlmd calibrate extrinsics``: arguments and runs."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from mlmd_plugins.calibration.boards import CalibrationError, Chessboard, load_marker_map
from mlmd_plugins.calibration.solve import POOR_ERROR_PX, rpy_from_rotation

BOARD_HELP = "the chessboard's inner corners, COLSxROWS (default: %(default)s)"


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="the cell config file to update")
    parser.add_argument("--dry-run", action="store_true", help="print the result, write nothing")


def setup_intrinsics(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("photos", nargs="+", help="photos of the chessboard (at least 5 where it is found)")
    parser.add_argument("--board", default="9x6", help=BOARD_HELP)
    parser.add_argument(
        "--square-mm", type=float, default=25.0, help="square side in mm (default: %(default)s)"
    )
    parser.add_argument(
        "--free-k3", action="store_true", help="fit the 6th-order radial term too (wide-angle lenses only)"
    )
    _common(parser)


def setup_extrinsics(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("photo", help="one photo from the cell camera of the target on the table")
    parser.add_argument("--board", default="9x6", help=BOARD_HELP)
    parser.add_argument(
        "--square-mm", type=float, default=25.0, help="square side in mm (default: %(default)s)"
    )
    parser.add_argument(
        "--board-origin",
        metavar="X,Y,Z",
        help="base-frame position (m) of the board's origin corner (see docs/calibration.md); "
        "write --board-origin=-0.1,0.2,0 when X is negative",
    )
    parser.add_argument(
        "--board-yaw-deg", type=float, default=0.0, help="angle of the board's x axis from base x, degrees"
    )
    parser.add_argument(
        "--aruco", metavar="DICT", help="use ArUco markers of this dictionary, e.g. DICT_4X4_50"
    )
    parser.add_argument(
        "--markers", metavar="FILE.yaml", help="with --aruco: marker ids and base-frame centres"
    )
    _common(parser)


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def _rounded(values, digits: int) -> list[float]:
    return [round(float(v), digits) for v in values]


def _write(config: Path, updates: dict, dry_run: bool) -> None:
    from mlmd_plugins.calibration.configfile import apply_camera_updates, write_camera_updates

    if dry_run:
        apply_camera_updates(config, updates)  # still check that the result would be valid
        print(f"dry run: {config} not changed")
        return
    backup, kept = write_camera_updates(config, updates)
    print(f"wrote {', '.join('camera.' + k for k in updates)} to {config} (previous file: {backup})")
    if not kept:
        _warn(f"{config}: could not be updated line by line; rewritten without its comments")


def run_intrinsics(args: argparse.Namespace) -> int:
    from mlmd_plugins.calibration.solve import calibrate_intrinsics

    try:
        board = Chessboard.parse(args.board, args.square_mm)
        result = calibrate_intrinsics([Path(p) for p in args.photos], board, free_k3=args.free_k3)
    except CalibrationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for path in result.skipped:
        _warn(f"{path}: no {board.cols}x{board.rows} chessboard found; photo not used")
    k = result.intrinsics
    print(f"{len(result.per_photo_px)} photos used; reprojection error {result.rms_px:.3f} px RMS")
    for path, err in result.per_photo_px.items():
        print(f"  {path}: {err:.3f} px")
    print(f"  {k.width}x{k.height}  fx {k.fx:.2f}  fy {k.fy:.2f}  cx {k.cx:.2f}  cy {k.cy:.2f}")
    print("  distortion " + " ".join(f"{d:.5g}" for d in k.distortion))
    if result.rms_px > POOR_ERROR_PX:
        worst = max(result.per_photo_px, key=result.per_photo_px.get)
        _warn(
            f"POOR CALIBRATION: {result.rms_px:.2f} px RMS is above {POOR_ERROR_PX} px. Check the square "
            f"size, that the board is flat, and retake blurred photos (worst: {worst})."
        )
    updates = {
        "intrinsics": {
            "width": k.width,
            "height": k.height,
            "fx": round(k.fx, 3),
            "fy": round(k.fy, 3),
            "cx": round(k.cx, 3),
            "cy": round(k.cy, 3),
            "distortion": [float(f"{d:.6g}") for d in k.distortion],
            "reprojection_error_px": round(result.rms_px, 4),
        }
    }
    _write(Path(args.config), updates, args.dry_run)
    return 0


def _origin(text: str | None) -> tuple[float, float, float]:
    if text is None:
        raise CalibrationError("--board-origin: required with a chessboard (X,Y,Z in metres, base frame)")
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise CalibrationError(
            f"--board-origin: expected X,Y,Z in metres such as 0.35,0.05,0.003, got {text!r}"
        )
    return values  # type: ignore[return-value]


def run_extrinsics(args: argparse.Namespace) -> int:
    from mlmd_plugins.calibration.solve import (
        board_pose_in_base,
        extrinsics_from_chessboard,
        extrinsics_from_markers,
    )

    from mlmd.config import load_cell_config

    config = Path(args.config)
    cell = load_cell_config(config)
    intrinsics = cell.camera.intrinsics.intrinsics()
    try:
        if args.aruco or args.markers:
            if not (args.aruco and args.markers):
                raise CalibrationError(
                    "--aruco and --markers go together: the dictionary and the markers file"
                )
            result = extrinsics_from_markers(
                Path(args.photo), load_marker_map(Path(args.markers), args.aruco), intrinsics
            )
        else:
            board = Chessboard.parse(args.board, args.square_mm)
            x_bt = board_pose_in_base(_origin(args.board_origin), math.radians(args.board_yaw_deg))
            result = extrinsics_from_chessboard(Path(args.photo), board, x_bt, intrinsics)
    except CalibrationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    pose = result.camera_pose
    rpy = [math.degrees(a) for a in rpy_from_rotation(pose.rotation())]
    old = cell.camera.pose.pose()
    moved_mm = 1000 * float(np.linalg.norm(np.subtract(pose.position, old.position)))
    turn = old.rotation().T @ pose.rotation()
    turned_deg = math.degrees(math.acos(float(np.clip((np.trace(turn) - 1) / 2, -1, 1))))
    print(f"{result.points} points; reprojection error {result.rms_px:.3f} px RMS")
    xyz_text, rpy_text = ", ".join(f"{v:.4f}" for v in pose.position), ", ".join(f"{a:.3f}" for a in rpy)
    print(f"  camera xyz {xyz_text} m  rpy {rpy_text} deg")
    print(f"  {moved_mm:.1f} mm and {turned_deg:.2f} deg from the config's previous pose")
    if result.rms_px > POOR_ERROR_PX:
        _warn(
            f"POOR CALIBRATION: {result.rms_px:.2f} px RMS is above {POOR_ERROR_PX} px. Check the target's "
            "measured position, the square size or marker centres, and the intrinsics."
        )
    updates = {
        "pose": {"xyz": _rounded(pose.position, 5), "rpy_deg": _rounded(rpy, 4)},
        "pose_reprojection_error_px": round(result.rms_px, 4),
    }
    _write(config, updates, args.dry_run)
    return 0
