"""The cell camera's pinhole model: base-frame points to pixels, pixels to rays and back.

Everything the renderer draws goes through :class:`CameraModel`, built from the cell
config's intrinsics and camera pose (X_BC, OpenCV convention: z along the optical axis,
x right, y down), so a pixel of a rendered image maps to the robot base frame exactly as
a detector will map it back. No mm-per-pixel scale exists anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mlmd.config import CellConfig
from mlmd.model import CameraIntrinsics, Pose


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics plus the camera pose in the base frame."""

    intrinsics: CameraIntrinsics
    pose: Pose

    @staticmethod
    def from_cell(cell: CellConfig) -> CameraModel:
        """The camera of a cell config."""
        return CameraModel(cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose())

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.intrinsics.width, self.intrinsics.height

    @property
    def centre(self) -> np.ndarray:
        """The camera's optical centre in the base frame."""
        return np.asarray(self.pose.position, dtype=float)

    def _distorted(self) -> bool:
        return any(abs(k) > 0 for k in self.intrinsics.distortion)

    def to_camera(self, points_base: np.ndarray) -> np.ndarray:
        """Base-frame points (N, 3) in the camera frame (N, 3)."""
        rot = self.pose.rotation()
        return (np.asarray(points_base, dtype=float) - self.centre) @ rot

    def project(self, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths along the optical axis (N,) of base-frame points (N, 3)."""
        pc = self.to_camera(np.atleast_2d(points_base))
        z = pc[:, 2]
        if self._distorted():
            import cv2

            uv, _ = cv2.projectPoints(
                pc.reshape(-1, 1, 3),
                np.zeros(3),
                np.zeros(3),
                self.intrinsics.matrix(),
                np.asarray(self.intrinsics.distortion, dtype=float),
            )
            return uv.reshape(-1, 2), z
        k = self.intrinsics
        uv = np.stack([k.fx * pc[:, 0] / z + k.cx, k.fy * pc[:, 1] / z + k.cy], axis=1)
        return uv, z

    def back_project(self, u: float, v: float, depth: float) -> np.ndarray:
        """The base-frame point seen at pixel (u, v) at ``depth`` metres along the optical axis."""
        ray = self.rays_at(np.array([[u, v]], dtype=float))[0]
        return self.centre + depth * ray

    def rays_at(self, pixels: np.ndarray) -> np.ndarray:
        """Base-frame ray directions (N, 3) of pixels (N, 2), scaled so that a step of 1 along
        a ray is 1 m along the optical axis (so ray-plane distances are depths)."""
        pixels = np.asarray(pixels, dtype=float).reshape(-1, 2)
        k = self.intrinsics
        if self._distorted():
            import cv2

            norm = cv2.undistortPoints(
                pixels.reshape(-1, 1, 2), k.matrix(), np.asarray(k.distortion, dtype=float)
            ).reshape(-1, 2)
        else:
            norm = np.stack([(pixels[:, 0] - k.cx) / k.fx, (pixels[:, 1] - k.cy) / k.fy], axis=1)
        dirs_cam = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
        return dirs_cam @ self.pose.rotation().T

    def ray_grid(self) -> np.ndarray:
        """Rays of every pixel centre, (H, W, 3) float32, for the renderer."""
        w, h = self.size
        uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        rays = self.rays_at(np.stack([uu.ravel(), vv.ravel()], axis=1))
        return rays.reshape(h, w, 3).astype(np.float32)

    def table_depth(self, table_z: float = 0.0) -> float:
        """Depth of the table plane at the principal point (the camera height for a top-down camera)."""
        ray = self.rays_at(np.array([[self.intrinsics.cx, self.intrinsics.cy]]))[0]
        return float((table_z - self.centre[2]) / ray[2])
