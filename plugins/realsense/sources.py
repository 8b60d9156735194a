"""The RealSense scene source (aligned RGB-D) and demo source (records demo.mp4).

Each opens the device only for as long as it needs it (one capture, one recording): the
demo and the scene are taken at different stages of a job, and a RealSense can be held
by one pipeline at a time, so neither source keeps it from the other.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import structlog
from mlmd_plugins.realsense.device import (
    CameraSettings,
    PipelineCamera,
    capture_from_frameset,
    import_pyrealsense2,
    intrinsics_differences,
)

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import parse
from mlmd.jobfiles import find_demo, probe_video
from mlmd.model import Demo, JobRequest, SceneCapture

log = structlog.get_logger("mlmd.realsense")

#: (rs module, settings, width, height, depth wanted) -> a camera with start/wait_for_frames/stop.
CameraFactory = Callable[[Any, CameraSettings, int, int, bool], Any]


class _RealSenseSource(Component):
    kind = ""

    def __init__(self, context: ComponentContext, camera_factory: CameraFactory = PipelineCamera) -> None:
        self.context = context
        self.camera_factory = camera_factory
        self.rs: Any = None
        cell = context.cell
        self.settings: CameraSettings = parse(
            CameraSettings, dict(context.settings), file=cell.source, key=f"stages.{self.kind}.settings"
        )
        self.width = self.settings.width or cell.camera.intrinsics.width
        self.height = self.settings.height or cell.camera.intrinsics.height

    def configure(self) -> None:
        self.rs = import_pyrealsense2(self.context.cell.source, f"stages.{self.kind}.use")

    def _camera(self, depth: bool) -> Any:
        if self.rs is None:
            self.configure()
        return self.camera_factory(self.rs, self.settings, self.width, self.height, depth)


class RealSenseSceneSource(_RealSenseSource):
    """Aligned colour and depth from the camera, with the device's own intrinsics and
    the cell config's calibrated camera pose."""

    kind = "scene_source"

    def capture(self, job: JobRequest) -> SceneCapture:
        camera = self._camera(depth=True)
        camera.start()
        try:
            frames = camera.wait_for_frames()
            capture = capture_from_frameset(
                frames,
                self.rs.align(self.rs.stream.color),
                camera.depth_scale_m,
                self.context.cell.camera.pose.pose(),
            )
        finally:
            camera.stop()
        differences = intrinsics_differences(
            capture.intrinsics, self.context.cell.camera.intrinsics.intrinsics()
        )
        if differences:
            # The device's own model is used either way; a large difference means the
            # config (and so its extrinsics) was calibrated for another camera or mode.
            log.warning(
                "realsense intrinsics differ from the cell config's by more than 1%",
                differences=differences,
                config=str(self.context.cell.source),
            )
        return capture


class RealSenseDemoSource(_RealSenseSource):
    """The job folder's demo video if it has one; otherwise records ``record_s`` seconds."""

    kind = "demo_source"

    def get_demo(self, job: JobRequest) -> Demo:
        existing = find_demo(job.folder)
        if existing is not None:
            return probe_video(existing)
        return probe_video(self.record(job))

    def record(self, job: JobRequest):
        """Record the colour stream into ``demo.mp4`` (mp4v) in the job folder."""
        s = self.settings
        target = job.folder / "demo.mp4"
        partial = job.folder / ".demo.recording.mp4"  # never taken for a demo half-written
        count = max(1, round(s.record_s * s.fps))
        camera = self._camera(depth=False)
        camera.start()
        writer = cv2.VideoWriter(
            str(partial), cv2.VideoWriter_fourcc(*"mp4v"), float(s.fps), (self.width, self.height)
        )
        if not writer.isOpened():
            camera.stop()
            raise StageError(f"{partial}: OpenCV cannot write an mp4v video here")
        try:
            if s.start_delay_s:
                log.info("realsense demo starts soon", job=job.job_id, in_s=s.start_delay_s)
                time.sleep(s.start_delay_s)
            log.info("realsense recording demo", job=job.job_id, seconds=s.record_s, fps=s.fps)
            for _ in range(count):
                color = camera.wait_for_frames().get_color_frame()
                if not color:
                    raise StageError("RealSense: a frame without colour while recording the demo")
                rgb = np.asanyarray(color.get_data())
                if rgb.shape[:2] != (self.height, self.width):
                    raise StageError(
                        f"RealSense: colour frames are {rgb.shape[1]}x{rgb.shape[0]}, "
                        f"expected {self.width}x{self.height}"
                    )
                writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        except BaseException:
            writer.release()
            partial.unlink(missing_ok=True)
            raise
        finally:
            camera.stop()
        writer.release()
        os.replace(partial, target)
        return target
