"""Demo and scene sources that read a job's own folder: the video and the RGB-D PNGs.

The camera model of a capture read from files is the cell config's (intrinsics and the
calibrated camera pose), since a PNG carries neither.
"""

from __future__ import annotations

import time
from pathlib import Path

from mlmd import hookimpl
from mlmd.components import Component, ComponentContext, StageError
from mlmd.jobfiles import DEMO_NAMES, SCENE_DEPTH, SCENE_RGB, find_demo
from mlmd.model import Demo, JobRequest, SceneCapture


def probe_video(path: Path) -> Demo:
    """Open a video with OpenCV and read its frame rate, length and size."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise StageError(f"{path}: cannot be opened as a video")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        ok, _ = cap.read()
    finally:
        cap.release()
    if not ok or count <= 0 or width <= 0:
        raise StageError(f"{path}: holds no decodable frames")
    if fps <= 0:
        raise StageError(f"{path}: has no frame rate")
    return Demo(video=path, fps=fps, frame_count=count, width=width, height=height)


class FolderDemoSource(Component):
    def get_demo(self, job: JobRequest) -> Demo:
        path = find_demo(job.folder)
        if path is None:
            raise StageError(f"{job.folder}: no demo video; expected one of {', '.join(DEMO_NAMES)}")
        return probe_video(path)


class FolderSceneSource(Component):
    def __init__(self, context: ComponentContext) -> None:
        self.camera = context.cell.camera

    def capture(self, job: JobRequest) -> SceneCapture:
        import cv2
        import numpy as np

        intrinsics = self.camera.intrinsics.intrinsics()
        rgb_path, depth_path = job.folder / SCENE_RGB, job.folder / SCENE_DEPTH
        for path in (rgb_path, depth_path):
            if not path.is_file():
                raise StageError(f"{path}: missing; a job folder needs {SCENE_RGB} and {SCENE_DEPTH}")
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise StageError(f"{rgb_path}: not a readable image")
        depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
            raise StageError(f"{depth_path}: expected a single-channel 16-bit PNG of millimetres")
        expected = (intrinsics.height, intrinsics.width)
        for path, image in ((rgb_path, bgr), (depth_path, depth)):
            if image.shape[:2] != expected:
                raise StageError(
                    f"{path}: is {image.shape[1]}x{image.shape[0]}, the cell camera is "
                    f"{intrinsics.width}x{intrinsics.height}"
                )
        return SceneCapture(
            rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            depth_mm=depth,
            intrinsics=intrinsics,
            camera_pose=self.camera.pose.pose(),
            captured_at=time.time(),
        )


@hookimpl
def register_demo_sources(register):
    register("job_folder", lambda context: FolderDemoSource())


@hookimpl
def register_scene_sources(register):
    register("job_folder", FolderSceneSource)
