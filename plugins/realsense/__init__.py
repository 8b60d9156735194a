"""The RealSense D435 scene and demo source (issue 5); pyrealsense2 is an optional extra.

Select it in a cell config with ``stages.scene_source.use: realsense`` and/or
``stages.demo_source.use: realsense``; settings (all optional): ``serial``, ``fps``,
``width``/``height`` (default: camera.intrinsics'), ``warmup_frames``, ``exposure_us``,
``timeout_ms``, and for the demo source ``record_s`` and ``start_delay_s``. Without
pyrealsense2 installed, configuring either raises a ConfigError that says how to install it.
"""

from __future__ import annotations

from mlmd import hookimpl


def _scene_source(context):
    from mlmd_plugins.realsense.sources import RealSenseSceneSource

    return RealSenseSceneSource(context)


def _demo_source(context):
    from mlmd_plugins.realsense.sources import RealSenseDemoSource

    return RealSenseDemoSource(context)


@hookimpl
def register_scene_sources(register):
    register("realsense", _scene_source)


@hookimpl
def register_demo_sources(register):
    register("realsense", _demo_source)
