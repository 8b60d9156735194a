"""Calibration targets: chessboards and ArUco markers, and finding them in photos.

A chessboard is named by its *inner* corners, ``COLSxROWS`` (``9x6`` has 10 x 7 squares).
Its frame, used by ``mlmd calibrate extrinsics``: the origin is the inner corner next to
a black corner square; x runs along the COLS side, y along the ROWS side towards the
other black corner square, z = x cross y out of the printed face. With COLS and ROWS of
different parity (9x6, 7x4, ...) exactly one corner of the board fits that, so the frame
is fixed by the print itself and a board turned by 180 degrees cannot be mistaken.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class CalibrationError(Exception):
    """Calibration cannot go on; the message names the photo, file or option at fault."""


@dataclass(frozen=True)
class Chessboard:
    """A chessboard target: inner corners ``cols`` x ``rows``, square side in metres."""

    cols: int
    rows: int
    square_m: float

    @staticmethod
    def parse(spec: str, square_mm: float) -> Chessboard:
        """``"9x6"`` and a square side in millimetres; CalibrationError naming ``--board`` else."""
        match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", spec or "")
        if not match:
            raise CalibrationError(f"--board: expected inner corners as COLSxROWS such as 9x6, got {spec!r}")
        cols, rows = int(match[1]), int(match[2])
        if cols < 3 or rows < 3:
            raise CalibrationError(f"--board: expected at least 3x3 inner corners, got {spec!r}")
        if not square_mm > 0:
            raise CalibrationError(f"--square-mm: expected a side length > 0 in mm, got {square_mm}")
        return Chessboard(cols, rows, square_mm / 1000.0)

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """The inner corners in OpenCV's detection order (row by row), board plane z = 0."""
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        return np.hstack([grid * self.square_m, np.zeros((len(grid), 1))]).astype(np.float64)


def read_gray(path: Path) -> np.ndarray:
    """A photo as an 8-bit grey image; CalibrationError naming it when it cannot be read."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CalibrationError(f"{path}: cannot be read as an image")
    return image


def find_chessboard(gray: np.ndarray, board: Chessboard) -> np.ndarray | None:
    """The board's inner corners (N, 2) refined to sub-pixel, in OpenCV's order; None if absent."""
    import cv2

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, board.pattern_size, flags=flags)
    if not found:
        return None
    # The refinement window must stay inside one square: a third of the smallest
    # square's side in the image, clamped to OpenCV's usual 3..11 pixels.
    grid = corners.reshape(board.rows, board.cols, 2)
    side = min(
        np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
        np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
    )
    half = int(np.clip(side / 3.0, 3, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    refined = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
    return refined.reshape(-1, 2).astype(np.float64)


def _patch_mean(gray: np.ndarray, point: np.ndarray, radius: int) -> float | None:
    u, v = round(point[0]), round(point[1])
    h, w = gray.shape
    if not (radius <= u < w - radius and radius <= v < h - radius):
        return None
    return float(gray[v - radius : v + radius + 1, u - radius : u + radius + 1].mean())


@dataclass(frozen=True)
class BoardOrigin:
    """Which grid corner is the board frame's origin and the grid steps along its x and y."""

    row: int
    col: int
    row_step: int
    col_step: int


def origin_candidates(
    gray: np.ndarray, corners: np.ndarray, board: Chessboard, path: Path
) -> list[BoardOrigin]:
    """The grid corners whose outer corner square is black (two for a board of mixed parity).

    The colour of the square diagonally outside a grid corner is sampled in the photo; the
    darker two of the four are black. Raises CalibrationError naming the photo when the
    board's parity leaves its orientation open or the outer squares are not in the photo.
    """
    if (board.cols - board.rows) % 2 == 0:
        raise CalibrationError(
            f"--board {board.cols}x{board.rows}: inner corners of the same parity look the same turned by "
            "180 degrees; use a board whose counts differ in parity, such as 9x6"
        )
    grid = corners.reshape(board.rows, board.cols, 2)
    samples = []
    for row, col in ((0, 0), (0, board.cols - 1), (board.rows - 1, 0), (board.rows - 1, board.cols - 1)):
        rs, cs = (1 if row == 0 else -1), (1 if col == 0 else -1)
        corner = grid[row, col]
        step_c, step_r = grid[row, col + cs] - corner, grid[row + rs, col] - corner
        outside = corner - 0.5 * step_c - 0.5 * step_r
        radius = max(1, int(min(np.linalg.norm(step_c), np.linalg.norm(step_r)) / 6))
        value = _patch_mean(gray, outside, radius)
        if value is None:
            raise CalibrationError(
                f"{path}: the board's outer corner squares must be in the photo to tell its orientation"
            )
        samples.append((value, BoardOrigin(row, col, rs, cs)))
    samples.sort(key=lambda s: s[0])
    dark, light = samples[:2], samples[2:]
    if light[0][0] - dark[1][0] < 20:  # grey levels: black and white squares must differ clearly
        raise CalibrationError(f"{path}: cannot tell the black corner squares from the white ones")
    return [origin for _, origin in dark]


def board_points_from(origin: BoardOrigin, board: Chessboard) -> np.ndarray:
    """Board-frame coordinates (N, 3) of the detected corners (OpenCV order) for ``origin``."""
    rows, cols = np.mgrid[0 : board.rows, 0 : board.cols]
    x = (cols - origin.col) * origin.col_step * board.square_m
    y = (rows - origin.row) * origin.row_step * board.square_m
    return np.stack([x.ravel(), y.ravel(), np.zeros(rows.size)], axis=1)


# --------------------------------------------------------------------------- ArUco


@dataclass(frozen=True)
class MarkerMap:
    """ArUco marker ids and the base-frame positions of their centres (metres)."""

    dictionary: str
    centres: dict[int, tuple[float, float, float]]


def aruco_dictionary(name: str):  # -> cv2.aruco.Dictionary
    """OpenCV's predefined dictionary by name (``DICT_4X4_50`` or ``4X4_50``)."""
    import cv2

    key = name.upper()
    key = key if key.startswith("DICT_") else f"DICT_{key}"
    if not hasattr(cv2.aruco, key):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise CalibrationError(f"--aruco: unknown dictionary {name!r}; expected one of {', '.join(known)}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def load_marker_map(path: Path, dictionary: str) -> MarkerMap:
    """Read a markers file: ``markers: {ID: [x, y, z], ...}`` in metres, base frame.

    Errors name the file and the key, like the cell config's.
    """
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read the markers file: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{path}: not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, dict) or not isinstance(data.get("markers"), dict):
        raise CalibrationError(f"{path}: markers: expected a mapping of marker id to [x, y, z] in metres")
    centres = {}
    for key, value in data["markers"].items():
        if isinstance(key, bool) or not isinstance(key, int) or key < 0:
            raise CalibrationError(f"{path}: markers.{key}: expected an integer marker id >= 0")
        if (
            not isinstance(value, list)
            or len(value) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        ):
            raise CalibrationError(f"{path}: markers.{key}: expected [x, y, z] in metres, got {value!r}")
        centres[key] = (float(value[0]), float(value[1]), float(value[2]))
    if len(centres) < 4:
        raise CalibrationError(f"{path}: markers: expected at least 4 markers, got {len(centres)}")
    return MarkerMap(dictionary, centres)


def _diagonal_crossing(quad: np.ndarray) -> np.ndarray:
    # The image of a square's centre is where its diagonals cross, exactly, under any
    # perspective; the mean of the four corners is not.
    p0, p1, p2, p3 = quad
    d1, d2 = p2 - p0, p3 - p1
    a = np.array([d1, -d2]).T
    t = np.linalg.solve(a, p1 - p0)[0]
    return p0 + t * d1


def find_marker_centres(gray: np.ndarray, dictionary: str) -> dict[int, np.ndarray]:
    """Detected ArUco markers: id -> image position (u, v) of the marker's centre."""
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # default is whole pixels
    detector = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return {}
    quads = [c.reshape(4, 2).astype(np.float64) for c in corners]
    return {int(i): _diagonal_crossing(q) for i, q in zip(ids.ravel(), quads, strict=True)}
