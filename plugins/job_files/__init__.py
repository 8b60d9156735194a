"""Demo and scene sources that read a job's own folder: the video and the RGB-D PNGs.

The camera model of a capture read from files is the cell config's (intrinsics and the
calibrated camera pose), since a PNG carries neither.
"""

from __future__ import annotations

from mlmd import hookimpl
from mlmd.components import Component, ComponentContext
from mlmd.jobfiles import read_demo, read_scene
from mlmd.model import Demo, JobRequest, SceneCapture


class FolderDemoSource(Component):
    def get_demo(self, job: JobRequest) -> Demo:
        return read_demo(job.folder)


class FolderSceneSource(Component):
    def __init__(self, context: ComponentContext) -> None:
        self.camera = context.cell.camera

    def capture(self, job: JobRequest) -> SceneCapture:
        return read_scene(job.folder, self.camera)


@hookimpl
def register_demo_sources(register):
    register("job_folder", lambda context: FolderDemoSource())


@hookimpl
def register_scene_sources(register):
    register("job_folder", FolderSceneSource)
