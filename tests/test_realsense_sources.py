"""The RealSense sources: the missing-module error always; with pyrealsense2 installed, the
scene and demo sources on pyrealsense2's software device (injected colour and depth
frames, depth aligned to colour by rs.align), since no camera is attached here."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import structlog
from mlmd_plugins.realsense.device import CameraSettings, intrinsics_differences
from mlmd_plugins.realsense.sources import RealSenseDemoSource, RealSenseSceneSource

from mlmd.components import ComponentContext
from mlmd.config import ConfigError, load_cell_config, shipped_config
from mlmd.jobfiles import probe_video
from mlmd.model import JobRequest

W, H = 96, 64


def small_cell(fx: float = 80.0):
    cell = load_cell_config(shipped_config())
    intrinsics = dataclasses.replace(
        cell.camera.intrinsics, width=W, height=H, fx=fx, fy=fx, cx=W / 2, cy=H / 2
    )
    return dataclasses.replace(cell, camera=dataclasses.replace(cell.camera, intrinsics=intrinsics))


def context(settings=None, cell=None) -> ComponentContext:
    return ComponentContext(cell or small_cell(), settings or {}, Path("/nonexistent"), "realsense")


def test_without_pyrealsense2_configure_names_the_stage_and_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import now raises ImportError
    for source, key in ((RealSenseSceneSource, "scene_source"), (RealSenseDemoSource, "demo_source")):
        with pytest.raises(ConfigError) as err:
            source(context()).configure()
        assert err.value.key == f"stages.{key}.use"
        assert "pip install 'mlmd[realsense]'" in str(err.value) and "libusb-1.0-0" in str(err.value)


def test_bad_settings_name_the_key():
    with pytest.raises(ConfigError) as err:
        RealSenseSceneSource(context({"fps": 0}))
    assert err.value.key == "stages.scene_source.settings.fps"
    with pytest.raises(ConfigError) as err:
        RealSenseDemoSource(context({"record_s": -1}))
    assert err.value.key == "stages.demo_source.settings.record_s"
    with pytest.raises(ConfigError) as err:
        RealSenseDemoSource(context({"serial_number": "x"}))
    assert err.value.key == "stages.demo_source.settings.serial_number"


def test_intrinsics_differences_beyond_one_percent():
    cell = small_cell()
    k = cell.camera.intrinsics.intrinsics()
    assert intrinsics_differences(k, k) == []
    assert intrinsics_differences(dataclasses.replace(k, fx=k.fx * 1.005), k) == []
    assert intrinsics_differences(dataclasses.replace(k, fx=k.fx * 1.02), k) == [
        f"fx {k.fx * 1.02:.2f} vs {k.fx:.2f}"
    ]
    assert "size" in intrinsics_differences(dataclasses.replace(k, width=640), k)[0]


# --------------------------------------------------------------------------- software device


class SoftwareCamera:
    """A RealSense software device with colour and depth sensors, fed on each wait_for_frames,
    behind the same start / wait_for_frames / stop / depth_scale_m as PipelineCamera."""

    def __init__(self, rs, settings: CameraSettings, width: int, height: int, depth: bool, *, fx: float,
                 depth_units: float, rgb: np.ndarray, depth_raw: np.ndarray) -> None:  # fmt: skip
        self.rs, self.width, self.height, self.want_depth = rs, width, height, depth
        self.rgb, self.depth_raw, self.depth_scale_m = rgb, depth_raw, depth_units
        self.frame = 0
        self.started = self.stopped = 0
        self.device = rs.software_device()
        self.depth_sensor = self.device.add_sensor("Depth")
        self.color_sensor = self.device.add_sensor("Color")
        self.depth_profile = self.depth_sensor.add_video_stream(
            self._stream(rs.stream.depth, 0, 2, rs.format.z16, fx)
        )
        self.color_profile = self.color_sensor.add_video_stream(
            self._stream(rs.stream.color, 1, 3, rs.format.rgb8, fx)
        )
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_units)
        same = rs.extrinsics()
        same.rotation, same.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self.depth_profile.register_extrinsics_to(self.color_profile, same)
        self.device.create_matcher(rs.matchers.default)
        self.sync = rs.syncer()

    def _stream(self, kind, uid: int, bpp: int, fmt, fx: float):
        rs = self.rs
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height, intrinsics.fx, intrinsics.fy = self.width, self.height, fx, fx
        intrinsics.ppx, intrinsics.ppy = self.width / 2, self.height / 2
        intrinsics.model, intrinsics.coeffs = rs.distortion.brown_conrady, [0.0] * 5
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid, stream.fmt, stream.bpp = kind, 0, uid, fmt, bpp
        stream.width, stream.height, stream.fps, stream.intrinsics = self.width, self.height, 30, intrinsics
        return stream

    def start(self) -> None:
        self.started += 1
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        self.depth_sensor.start(self.sync)
        self.color_sensor.start(self.sync)

    def _inject(self, sensor, profile, pixels: np.ndarray, bpp: int) -> None:
        rs = self.rs
        frame = rs.software_video_frame()
        frame.pixels, frame.bpp, frame.stride = pixels, bpp, self.width * bpp
        frame.timestamp, frame.frame_number = self.frame * 1000 / 30, self.frame
        frame.domain = rs.timestamp_domain.hardware_clock
        frame.profile = profile.as_video_stream_profile()
        if bpp == 2:
            frame.depth_units = self.depth_scale_m
        sensor.on_video_frame(frame)

    def wait_for_frames(self):
        for _ in range(20):
            self.frame += 1
            self._inject(self.depth_sensor, self.depth_profile, self.depth_raw, 2)
            self._inject(self.color_sensor, self.color_profile, self.rgb, 3)
            frames = self.sync.wait_for_frames(2000)
            if frames.size() == 2:
                return frames
        raise AssertionError("the software device never gave colour and depth together")

    def stop(self) -> None:
        self.stopped += 1
        for sensor in (self.depth_sensor, self.color_sensor):
            sensor.stop()
            sensor.close()


@pytest.fixture
def rs():
    # ImportError too: the wheel without Debian's libusb-1.0-0 cannot load, which is no camera either
    return pytest.importorskip("pyrealsense2", exc_type=ImportError)


def scene_images():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth_raw = np.full((H, W), 4500, np.uint16)  # 450 mm at 0.1 mm per unit
    depth_raw[20:40, 30:60] = 4000  # a 50 mm high block
    return rgb, depth_raw


def test_scene_source_gives_aligned_depth_in_mm_and_the_device_intrinsics(rs):
    rgb, depth_raw = scene_images()
    cameras = []

    def factory(rs_, settings, width, height, depth):
        cameras.append(SoftwareCamera(rs_, settings, width, height, depth, fx=84.0, depth_units=1e-4,
                                      rgb=rgb, depth_raw=depth_raw))  # fmt: skip
        return cameras[-1]

    cell = small_cell(fx=80.0)
    source = RealSenseSceneSource(context({"warmup_frames": 0}, cell), camera_factory=factory)
    source.configure()
    with structlog.testing.capture_logs() as logs:
        capture = source.capture(JobRequest("j1", Path("/nonexistent")))
    assert np.array_equal(capture.rgb, rgb)
    assert capture.depth_mm.dtype == np.uint16 and capture.depth_mm.shape == (H, W)
    # Aligned to colour through identical optics: the same depths, now in millimetres.
    assert np.median(capture.depth_mm[25:35, 35:55]) == 400
    assert np.median(capture.depth_mm[50:, :]) == 450
    assert np.mean(capture.depth_mm == np.rint(depth_raw / 10)) > 0.95
    # The device's own intrinsics (84 px) are used, and a warning says the config's (80) differ.
    assert (capture.intrinsics.fx, capture.intrinsics.width) == (84.0, W)
    assert capture.camera_pose == cell.camera.pose.pose()
    assert any(e["log_level"] == "warning" and "fx 84.00 vs 80.00" in e["differences"] for e in logs)
    assert cameras[0].started == cameras[0].stopped == 1  # the device is let go after each capture


def test_demo_source_records_demo_mp4_when_the_folder_has_none(rs, tmp_path):
    _, depth_raw = scene_images()
    # Smooth, so a lossy codec keeps it: a grey ramp with a pure red block.
    rgb = np.repeat(np.linspace(40, 200, W, dtype=np.uint8)[None, :, None], H, axis=0).repeat(3, axis=2)
    rgb[16:48, 24:72] = (230, 20, 20)
    made = []

    def factory(rs_, settings, width, height, depth):
        made.append(depth)
        return SoftwareCamera(rs_, settings, width, height, depth, fx=80.0, depth_units=1e-4,
                              rgb=rgb, depth_raw=depth_raw)  # fmt: skip

    source = RealSenseDemoSource(
        context({"record_s": 0.5, "fps": 30, "warmup_frames": 0}), camera_factory=factory
    )
    source.configure()
    demo = source.get_demo(JobRequest("j2", tmp_path))
    assert demo.video == tmp_path / "demo.mp4" and demo.video.is_file()
    assert (demo.frame_count, demo.width, demo.height, demo.fps) == (15, W, H, 30.0)
    assert not list(tmp_path.glob(".demo.recording*"))
    import cv2

    ok, first = cv2.VideoCapture(str(demo.video)).read()
    assert ok and np.abs(first[..., ::-1].astype(int) - rgb).mean() < 8  # lossy, but the same picture
    assert tuple(first[32, 48]) == pytest.approx((20, 20, 230), abs=25)  # written as BGR: red stays red

    # A folder that already has its demo is not recorded again.
    made.clear()
    again = source.get_demo(JobRequest("j3", tmp_path))
    assert again == probe_video(tmp_path / "demo.mp4") and made == []


def test_a_cell_selecting_realsense_fails_to_build_with_the_config_file_named(monkeypatch, tmp_path):
    from mlmd.plugins import Plugins

    text = (
        shipped_config()
        .read_text()
        .replace("scene_source: {use: synthetic}", "scene_source: {use: realsense}")
    )
    path = tmp_path / "cell.yaml"
    path.write_text(text)
    cell = load_cell_config(path)
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(ConfigError) as err:
        Plugins.for_cell(cell).build(cell, "scene_source", tmp_path / "data")
    assert str(err.value).startswith(
        f"{path}: stages.scene_source.use: the realsense plugin needs pyrealsense2"
    )
