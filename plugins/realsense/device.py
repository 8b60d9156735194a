"""The RealSense camera behind the scene and demo sources, and its frames as mlmd's types.

pyrealsense2 is imported here only, lazily, so that mlmd runs without it. The frame
conversion is a plain function of a frameset (colour + depth), so it is tested with
pyrealsense2's software device as well as used with a real D435 pipeline.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from mlmd.components import StageError
from mlmd.config import ConfigError
from mlmd.model import CameraIntrinsics, Pose, SceneCapture

log = structlog.get_logger("mlmd.realsense")

INSTALL_HINT = (
    "the realsense plugin needs pyrealsense2: pip install 'mlmd[realsense]', and Debian's "
    "libusb-1.0-0 (apt install libusb-1.0-0)"
)
#: Device and config intrinsics further apart than this (relative) get a warning.
INTRINSICS_TOLERANCE = 0.01


def import_pyrealsense2(file: Path | None, key: str) -> Any:
    """The pyrealsense2 module, or ConfigError naming the config key that selected it."""
    try:
        import pyrealsense2
    except ImportError as exc:
        raise ConfigError(file, key, f"{INSTALL_HINT}; importing it failed: {exc}") from None
    return pyrealsense2


@dataclass(frozen=True)
class CameraSettings:
    """``stages.<kind>.settings`` of the realsense sources; width/height default to the
    cell config's camera.intrinsics."""

    serial: str | None = None
    fps: int = 30
    width: int | None = None
    height: int | None = None
    warmup_frames: int = 30  # let auto-exposure settle before the frame that counts
    exposure_us: float | None = None  # fixed colour exposure; auto when absent
    timeout_ms: int = 5000
    record_s: float = 10.0  # the demo source's recording length
    start_delay_s: float = 0.0  # the demo source's pause before it records, for the operator

    def __post_init__(self) -> None:
        from mlmd.config import Invalid

        for key in ("fps", "warmup_frames", "timeout_ms", "width", "height"):
            value = getattr(self, key)
            if value is not None and value < (0 if key == "warmup_frames" else 1):
                raise Invalid(
                    key, f"expected an integer >= {0 if key == 'warmup_frames' else 1}, got {value}"
                )
        if not self.record_s > 0:
            raise Invalid("record_s", f"expected a number of seconds > 0, got {self.record_s}")
        if self.start_delay_s < 0:
            raise Invalid("start_delay_s", f"expected a number of seconds >= 0, got {self.start_delay_s}")
        if self.exposure_us is not None and not self.exposure_us > 0:
            raise Invalid("exposure_us", f"expected microseconds > 0, got {self.exposure_us}")


def intrinsics_from_profile(profile: Any) -> CameraIntrinsics:
    """mlmd's intrinsics from a pyrealsense2 video stream profile (the device's own)."""
    i = profile.as_video_stream_profile().get_intrinsics()
    return CameraIntrinsics(
        int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy), tuple(i.coeffs)
    )


def intrinsics_differences(device: CameraIntrinsics, config: CameraIntrinsics) -> list[str]:
    """Human-readable differences beyond INTRINSICS_TOLERANCE between two camera models."""
    if (device.width, device.height) != (config.width, config.height):
        return [f"size {device.width}x{device.height} vs {config.width}x{config.height}"]
    out = []
    for name in ("fx", "fy", "cx", "cy"):
        a, b = getattr(device, name), getattr(config, name)
        if abs(a - b) > INTRINSICS_TOLERANCE * abs(b):
            out.append(f"{name} {a:.2f} vs {b:.2f}")
    return out


def capture_from_frameset(
    frameset: Any, align: Any, depth_scale_m: float, camera_pose: Pose, captured_at: float | None = None
) -> SceneCapture:
    """A SceneCapture from a colour + depth frameset: depth aligned to the colour image.

    ``align`` is ``rs.align(rs.stream.color)``; ``depth_scale_m`` is the device's metres
    per depth unit. Depth comes out in millimetres (uint16, 0 = no reading), the
    intrinsics are those of the device's colour stream.
    """
    aligned = align.process(frameset)
    color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
    if not color or not depth:
        raise StageError("RealSense: the frameset lacks a colour or a depth frame")
    rgb = np.asanyarray(color.get_data()).copy()
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise StageError(f"RealSense: expected an RGB8 colour frame, got {rgb.dtype} {rgb.shape}")
    raw = np.asanyarray(depth.get_data())
    depth_mm = np.clip(np.rint(raw.astype(np.float64) * (depth_scale_m * 1000.0)), 0, 65535).astype(np.uint16)
    return SceneCapture(
        rgb=rgb,
        depth_mm=depth_mm,
        intrinsics=intrinsics_from_profile(color.get_profile()),
        camera_pose=camera_pose,
        captured_at=time.time() if captured_at is None else captured_at,
    )


class PipelineCamera:
    """A RealSense device through ``rs.pipeline``: colour (RGB8) and optionally depth (Z16)."""

    def __init__(self, rs: Any, settings: CameraSettings, width: int, height: int, depth: bool) -> None:
        self.rs, self.settings, self.width, self.height, self.depth = rs, settings, width, height, depth
        self.pipeline: Any = None
        self.depth_scale_m = 0.001

    def start(self) -> None:
        rs, s = self.rs, self.settings
        config = rs.config()
        if s.serial:
            config.enable_device(s.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, s.fps)
        if self.depth:
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, s.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            which = f"serial {s.serial}" if s.serial else "any RealSense"
            raise StageError(
                f"RealSense: cannot start {which} at {self.width}x{self.height} {s.fps} fps: {exc}"
            ) from None
        self.pipeline = pipeline
        device = profile.get_device()
        if self.depth:
            self.depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
        if s.exposure_us is not None:
            sensor = device.first_color_sensor()
            sensor.set_option(rs.option.enable_auto_exposure, 0)
            sensor.set_option(rs.option.exposure, float(s.exposure_us))
        for _ in range(s.warmup_frames):
            self.wait_for_frames()

    def wait_for_frames(self) -> Any:
        try:
            return self.pipeline.wait_for_frames(self.settings.timeout_ms)
        except RuntimeError as exc:
            raise StageError(f"RealSense: no frames within {self.settings.timeout_ms} ms: {exc}") from None

    def stop(self) -> None:
        if self.pipeline is not None:
            pipeline, self.pipeline = self.pipeline, None
            pipeline.stop()
