"""The pinhole camera model between pixels, depth and the robot base frame.

A capture's ``camera_pose`` is X_BC (camera frame in the base frame, OpenCV axes: z along
the optical axis, x right, y down). Depth images hold the distance along the optical
axis in millimetres, as a RealSense reports it; 0 means no reading.
"""

from __future__ import annotations

import numpy as np

from mlmd.model import CameraIntrinsics, Pose


def project(points_base: np.ndarray, intrinsics: CameraIntrinsics, camera_pose: Pose) -> np.ndarray:
    """Base-frame points (N, 3) to pixels (N, 2) and their depths along the axis (N,).

    Returns an (N, 3) array of (u, v, z_camera). Distortion is not applied: mlmd works on
    undistorted images (a real scene source undistorts with the calibrated model).
    """
    pts = np.atleast_2d(np.asarray(points_base, dtype=float))
    x_cb = np.linalg.inv(camera_pose.matrix())
    cam = pts @ x_cb[:3, :3].T + x_cb[:3, 3]
    z = cam[:, 2]
    u = intrinsics.fx * cam[:, 0] / z + intrinsics.cx
    v = intrinsics.fy * cam[:, 1] / z + intrinsics.cy
    return np.stack([u, v, z], axis=1)


def back_project(
    pixels: np.ndarray, depth_m: np.ndarray | float, intrinsics: CameraIntrinsics, camera_pose: Pose
) -> np.ndarray:
    """Pixels (N, 2) with depths along the optical axis (N,) in metres to base-frame points (N, 3)."""
    px = np.atleast_2d(np.asarray(pixels, dtype=float))
    z = np.broadcast_to(np.asarray(depth_m, dtype=float), (len(px),))
    cam = np.stack(
        [(px[:, 0] - intrinsics.cx) / intrinsics.fx * z, (px[:, 1] - intrinsics.cy) / intrinsics.fy * z, z],
        axis=1,
    )
    x_bc = camera_pose.matrix()
    return cam @ x_bc[:3, :3].T + x_bc[:3, 3]


def pixel_on_plane(
    pixels: np.ndarray, plane_z: float, intrinsics: CameraIntrinsics, camera_pose: Pose
) -> np.ndarray:
    """Where the rays through ``pixels`` (N, 2) meet the horizontal plane z = ``plane_z``
    in the base frame: (N, 3). Used where depth is missing or for flat objects."""
    px = np.atleast_2d(np.asarray(pixels, dtype=float))
    rays_cam = np.stack(
        [
            (px[:, 0] - intrinsics.cx) / intrinsics.fx,
            (px[:, 1] - intrinsics.cy) / intrinsics.fy,
            np.ones(len(px)),
        ],
        axis=1,
    )
    x_bc = camera_pose.matrix()
    rays = rays_cam @ x_bc[:3, :3].T
    origin = x_bc[:3, 3]
    t = (plane_z - origin[2]) / rays[:, 2]
    return origin + rays * t[:, None]


def table_depth_m(
    pixel: tuple[float, float], table_z: float, intrinsics: CameraIntrinsics, camera_pose: Pose
) -> float:
    """The depth the camera reads for the bare table at ``pixel`` (H_c of eq. 2 there)."""
    point = pixel_on_plane(np.array([pixel]), table_z, intrinsics, camera_pose)
    return float(project(point, intrinsics, camera_pose)[0, 2])
