"""The synthetic camera as demo source and scene source of the simulated cell.

For a job whose folder lacks the demo or the scene, the source renders the job from its
options (``options: {task: N, seed: S, lighting: bright|dim}``) into the folder, without
overwriting files already there; then it reads the files back through OpenCV exactly as
a file source would, so the rest of the pipeline sees what it would see from a camera.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import CellConfig
from mlmd.jobfiles import DEMO_NAMES, JOB_YAML, SCENE_DEPTH, SCENE_RGB, find_demo
from mlmd.model import TASKS, Demo, JobRequest, SceneCapture

from .job import TRUTH_FILE, write_job_folder
from .render import LIGHTINGS

_LOCK = threading.Lock()  # demo and scene sources of one daemon may ask at once


def job_options(job: JobRequest) -> tuple[int, int, str]:
    """(task, seed, lighting) from a job's options, checked; StageError names the option."""
    opts = job.options or {}
    task = opts.get("task")
    if isinstance(task, bool) or task not in TASKS:
        raise StageError(
            f"{job.folder / JOB_YAML}: options.task: the synthetic camera needs a task number in "
            f"{sorted(TASKS)} to render this job, got {task!r}"
        )
    seed = opts.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise StageError(f"{job.folder / JOB_YAML}: options.seed: expected an integer >= 0, got {seed!r}")
    lighting = opts.get("lighting", "bright")
    if lighting not in LIGHTINGS:
        raise StageError(
            f"{job.folder / JOB_YAML}: options.lighting: expected one of {list(LIGHTINGS)}, got {lighting!r}"
        )
    return int(task), int(seed), str(lighting)


def ensure_job_files(job: JobRequest, cell: CellConfig) -> None:
    """Render the job into its folder unless its demo and scene are already there."""
    folder = job.folder
    with _LOCK:
        complete = (
            find_demo(folder) is not None
            and (folder / SCENE_RGB).is_file()
            and (folder / SCENE_DEPTH).is_file()
        )
        if complete:
            return
        task, seed, lighting = job_options(job)
        with tempfile.TemporaryDirectory(dir=folder, prefix=".synthetic-") as tmp:
            write_job_folder(Path(tmp), task, seed, lighting, cell)
            has_demo = find_demo(folder) is not None
            for name in (SCENE_RGB, SCENE_DEPTH, TRUTH_FILE, "demo.mp4"):
                if name == "demo.mp4" and has_demo:
                    continue
                if not (folder / name).exists():
                    shutil.move(str(Path(tmp) / name), folder / name)


def read_demo(path: Path) -> Demo:
    """Open a video and read its frame rate, length and size."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise StageError(f"{path}: cannot be opened as a video")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        ok, _ = cap.read()
    finally:
        cap.release()
    if not ok or count <= 0 or fps <= 0:
        raise StageError(f"{path}: holds no decodable frames with a frame rate")
    return Demo(video=path, fps=fps, frame_count=count, width=width, height=height)


class SyntheticDemoSource(Component):
    """Gives the job's demo video, rendering the job first when the folder has none."""

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell

    def get_demo(self, job: JobRequest) -> Demo:
        ensure_job_files(job, self.cell)
        path = find_demo(job.folder)
        if path is None:
            raise StageError(f"{job.folder}: no demo video; expected one of {', '.join(DEMO_NAMES)}")
        return read_demo(path)


class SyntheticSceneSource(Component):
    """Gives the job's RGB-D scene with the cell's camera model, rendering it when absent."""

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell

    def capture(self, job: JobRequest) -> SceneCapture:
        ensure_job_files(job, self.cell)
        camera = self.cell.camera
        intrinsics = camera.intrinsics.intrinsics()
        rgb_path, depth_path = job.folder / SCENE_RGB, job.folder / SCENE_DEPTH
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise StageError(f"{rgb_path}: not a readable image")
        depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
            raise StageError(f"{depth_path}: expected a single-channel 16-bit PNG of millimetres")
        for path, image in ((rgb_path, bgr), (depth_path, depth)):
            if image.shape[:2] != (intrinsics.height, intrinsics.width):
                raise StageError(
                    f"{path}: is {image.shape[1]}x{image.shape[0]}, the cell camera is "
                    f"{intrinsics.width}x{intrinsics.height}"
                )
        return SceneCapture(
            rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            depth_mm=depth,
            intrinsics=intrinsics,
            camera_pose=camera.pose.pose(),
            captured_at=time.time(),
        )
