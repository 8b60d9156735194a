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
from pathlib import Path

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import CellConfig
from mlmd.jobfiles import JOB_YAML, SCENE_DEPTH, SCENE_RGB, find_demo, read_demo, read_scene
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


class SyntheticDemoSource(Component):
    """Gives the job's demo video, rendering the job first when the folder has none."""

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell

    def get_demo(self, job: JobRequest) -> Demo:
        ensure_job_files(job, self.cell)
        return read_demo(job.folder)


class SyntheticSceneSource(Component):
    """Gives the job's RGB-D scene with the cell's camera model, rendering it when absent."""

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell

    def capture(self, job: JobRequest) -> SceneCapture:
        ensure_job_files(job, self.cell)
        return read_scene(job.folder, self.cell.camera)
