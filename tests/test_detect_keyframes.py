"""The opencv detector on hard demo key frames (no depth): a dark container on a dark,
noisy table; large blobs that are not containers."""

from __future__ import annotations

import cv2
import numpy as np
from mlmd_plugins.detectors.colour_segment import segment_colour, smoothed

from tests.test_detect_colour import depthless
from tests.test_detect_opencv import WHITE, detector
from tests.test_detect_scenes import Prism, draw_scene


def _classes(scene) -> list[str]:
    return sorted(o.class_name for o in scene.objects)


def test_a_dark_container_on_a_dark_noisy_table_is_one_blob() -> None:
    container = Prism("black_container", 0.40, 0.0, colour=(20, 20, 22))
    capture = depthless(draw_scene([container], light=0.35))
    rng = np.random.default_rng(4)
    noisy = np.clip(capture.rgb + rng.normal(0, 4, capture.rgb.shape), 0, 255).astype(np.uint8)
    scene = detector().detect(_with(capture, noisy))
    assert _classes(scene) == ["black_container"]


def test_a_large_blob_of_another_size_is_no_container() -> None:
    capture = depthless(draw_scene([Prism("square", 0.45, 0.1)]))
    rgb = capture.rgb.copy()
    cv2.rectangle(rgb, (400, 400), (580, 580), WHITE, -1)  # a white sheet, larger than a container
    scene = detector().detect(_with(capture, rgb))
    assert _classes(scene) == ["square"]
    image = smoothed(rgb, 1.0)
    blobs, _ = segment_colour(image, 12000.0, (300.0, 1500.0))
    assert any(b.container for b in blobs)  # it was a candidate, refused by its size


def _pixel(capture, prism: Prism) -> tuple[float, float]:
    from mlmd.camera import project

    u, v, _ = project(np.array([[prism.x, prism.y, 0.0]]), capture.intrinsics, capture.camera_pose)[0]
    return float(u), float(v)


def _with(capture, rgb):
    import dataclasses

    return dataclasses.replace(capture, rgb=rgb)
