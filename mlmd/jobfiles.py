"""The files of a job: its input folder (as dropped in the inbox) and its record folder.

An input folder holds::

    demo.mp4            the demonstration video (.mp4, .avi, .mkv or .mov)
    scene_rgb.png       the current scene, colour        (optional where a camera captures)
    scene_depth.png     the current scene, 16-bit depth in millimetres
    job.yaml            optional: nouns, task override, plugin options
    READY               optional: take the folder at once instead of waiting for it to settle

Each job's record lives in ``<state_dir>/jobs/<job id>/``: ``input/`` (the folder, moved
there so it is never taken twice), ``stages/`` (each stage's output, written before the
transition that follows it is journaled) and whatever the stages save for the operator.
"""

from __future__ import annotations

import os
import pickle
import secrets
import shutil
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from mlmd.components import StageError
from mlmd.config import CameraConfig, ConfigError
from mlmd.model import Demo, JobRequest, SceneCapture

JOB_YAML = "job.yaml"
READY_MARKER = "READY"
DEMO_NAMES = tuple(f"demo{ext}" for ext in (".mp4", ".avi", ".mkv", ".mov"))
SCENE_RGB = "scene_rgb.png"
SCENE_DEPTH = "scene_depth.png"
JOB_KEYS = ("nouns", "task", "options")


def new_job_id() -> str:
    """A sortable, unique job id: UTC time plus random hex."""
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + secrets.token_hex(3)


def find_demo(folder: Path) -> Path | None:
    """The demo video in a job folder, if there is one."""
    for name in DEMO_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def read_job_options(folder: Path) -> dict[str, Any]:
    """Read and check ``job.yaml``: ``nouns`` (list of strings), ``task`` (1-6), ``options``."""
    path = folder / JOB_YAML
    if not path.exists():
        return {}
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(path, "", f"not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, "", f"expected a mapping with keys {list(JOB_KEYS)}")
    for key in data:
        if key not in JOB_KEYS:
            raise ConfigError(path, str(key), f"unknown key; expected one of {list(JOB_KEYS)}")
    nouns = data.get("nouns", [])
    if not isinstance(nouns, list) or not all(isinstance(n, str) and n.strip() for n in nouns):
        raise ConfigError(path, "nouns", f"expected a list of non-empty strings, got {nouns!r}")
    task = data.get("task")
    # The paper's tasks are 1-6; a plugin may add more, so only the form is checked here
    # and the runner checks the number against the registered task templates.
    if task is not None and (isinstance(task, bool) or not isinstance(task, int) or task < 1):
        raise ConfigError(path, "task", f"expected a task number (1-6, or a plugin's task), got {task!r}")
    options = data.get("options", {})
    if not isinstance(options, dict):
        raise ConfigError(path, "options", f"expected a mapping, got {options!r}")
    return {"nouns": [n.strip() for n in nouns], "task": task, "options": options}


def request_from_record(job_id: str, folder: Path, request: Mapping[str, Any], origin: str) -> JobRequest:
    """The JobRequest of a journaled job (its request JSON and its input folder)."""
    return JobRequest(
        job_id=job_id,
        folder=folder,
        nouns=tuple(request.get("nouns", ())),
        task_override=request.get("task"),
        options=dict(request.get("options", {})),
        origin=origin,
    )


class JobStore:
    """The record folders of all jobs, under ``<state_dir>/jobs``.

    The outputs this store saved for the job it saved last are also kept in memory, and
    a load of one of them returns that object rather than reading the file again (a job
    reads its scene and key frames, megabytes, in three or four later stages). Values
    loaded are shared, so stages treat them as read-only, as the frozen data types ask.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # a file and its kept copy change together
        self._kept_job = ""
        self._kept: dict[str, object] = {}

    def folder(self, job_id: str) -> Path:
        return self.root / job_id

    def input_folder(self, job_id: str) -> Path:
        return self.folder(job_id) / "input"

    def save_stage(self, job_id: str, state: str, value: object) -> None:
        """Save a stage's output atomically (write, fsync, rename)."""
        target = self.folder(job_id) / "stages" / f"{state}.pkl"
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{state}.")
        try:
            with os.fdopen(fd, "wb") as f:
                pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
                f.flush()
                os.fsync(f.fileno())
            with self._lock:
                os.replace(tmp, target)
                if job_id != self._kept_job:
                    self._kept_job, self._kept = job_id, {}
                self._kept[state] = value
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def keep_artifacts(self, job_id: str, paths: Sequence[Path]) -> tuple[Path, ...]:
        """Copy files a component made (a recording of the run) into the job's record."""
        folder = self.folder(job_id) / "artifacts"
        kept = []
        for path in paths:
            if Path(path).is_file():
                folder.mkdir(parents=True, exist_ok=True)
                kept.append(Path(shutil.copy2(path, folder / Path(path).name)))
        return tuple(kept)

    def load_stage(self, job_id: str, state: str) -> Any:
        """Load a stage's saved output; ``KeyError`` when the stage has not finished."""
        with self._lock:
            if job_id == self._kept_job and state in self._kept:
                return self._kept[state]
        path = self.folder(job_id) / "stages" / f"{state}.pkl"
        if not path.exists():
            raise KeyError(f"job {job_id} has no saved output of {state}")
        with path.open("rb") as f:
            return pickle.load(f)  # our own files, written by save_stage


# --------------------------------------------------------------------------- reading files


def probe_video(path: Path) -> Demo:
    """Open a demo video with OpenCV and read its frame rate, length and size."""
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


def read_demo(folder: Path) -> Demo:
    """The demo video of a job folder, probed; a clear error when there is none."""
    path = find_demo(folder)
    if path is None:
        raise StageError(f"{folder}: no demo video; expected one of {', '.join(DEMO_NAMES)}")
    return probe_video(path)


def read_scene(folder: Path, camera: CameraConfig) -> SceneCapture:
    """The RGB-D scene of a job folder, with the cell camera's model (a PNG carries none)."""
    import cv2
    import numpy as np

    intrinsics = camera.intrinsics.intrinsics()
    rgb_path, depth_path = folder / SCENE_RGB, folder / SCENE_DEPTH
    for path in (rgb_path, depth_path):
        if not path.is_file():
            raise StageError(f"{path}: missing; a job folder needs {SCENE_RGB} and {SCENE_DEPTH}")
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
