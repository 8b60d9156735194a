"""The classical detector ``opencv``: depth segmentation, top faces, shape templates.

Training-free. Objects are what stands above the table in the depth image (so shadows,
table texture and dim light do not matter to finding them), one per top face (see
:func:`.geometry.segment`); each object's top face is classified against the catalogue's
shapes, sampled on the camera's pixel lattice as a measured face is (see
:mod:`.shape_features`), and the white and black containers, which share a shape, by
their grey level against the table's.

Settings (``stages.detector.settings`` in the cell config), all optional:

``min_height_mm`` (5)
    what stands lower than this above the table is table.
``light_threshold`` (1.0)
    a top face brighter than this times the table's grey is ``light``, else ``dark``.
``appearance`` ({white_container: light, black_container: dark})
    class -> ``light``, ``dark`` or ``any``, for classes that shape alone cannot tell apart.
``min_score`` (0.0)
    detections whose shape match scores lower are dropped.
``max_shape_distance`` (60)
    captures without depth only: a blob farther than this from every class's template
    (squared distance in template spreads) is no catalogue object (a hand, a shadow).
``colour_chroma`` (0.28), ``colour_light_ratio`` (1.3), ``colour_dark_ratio`` (0.65)
    captures without depth only: what differs from the table in colour, brightness
    above or below it (see :mod:`.colour_segment`).
``workers`` (auto)
    processes that detect a job's captures side by side (:mod:`.workers`), started when
    the detector is activated; ``auto`` is one a core (at most 4) on a machine of two
    cores or more, else 0; 0 detects on threads of the daemon's own process.

A capture without depth (a demonstration's key frame) is segmented by colour instead,
its objects placed on the table plane at their catalogue heights (:mod:`.colour_detect`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING

import structlog

from mlmd.components import Component, ComponentContext
from mlmd.config import ConfigError
from mlmd.model import DetectedScene, SceneCapture

from . import geometry
from .categories import category_of
from .settings import SettingsReader

if TYPE_CHECKING:
    from .workers import DetectorWorkers

DEFAULT_APPEARANCE = {"white_container": "light", "black_container": "dark"}
#: at most this many detector worker processes
MAX_WORKERS = 4

log = structlog.get_logger("mlmd.detectors.opencv")


def auto_workers() -> int:
    """One worker a core, at most MAX_WORKERS; none on one core (nothing to gain)."""
    cores = os.cpu_count() or 1
    return min(cores, MAX_WORKERS) if cores >= 2 else 0


class OpenCVDetector(Component):
    """Depth-first classical detector; see the module docstring for its settings."""

    thread_safe = True  # detect() only reads what configure() built

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell
        self.context = context
        read = SettingsReader(context, "stages.detector.settings")
        self.workers = read.count_or_auto("workers", auto_workers())
        self.geometry = geometry.Settings(min_height=read.number("min_height_mm", 5.0, low=0.5) / 1000.0)
        self.light_threshold = read.number("light_threshold", 1.0, low=0.0)
        self.min_score = read.number("min_score", 0.0, low=0.0, high=1.0)
        self.appearance: Mapping[str, str] = read.mapping(
            "appearance", DEFAULT_APPEARANCE, choices=("light", "dark", "any")
        )
        self.max_distance = read.number("max_shape_distance", 60.0, low=0.0)
        from .colour_segment import ColourSettings

        self.colour = ColourSettings(
            chroma_min=read.number("colour_chroma", 0.28, low=0.01),
            light_ratio=read.number("colour_light_ratio", 1.3, low=1.0),
            dark_ratio=read.number("colour_dark_ratio", 0.65, low=0.0, high=1.0),
        )
        read.done()
        self.templates: list = []
        self.colour_templates: list = []
        self._workers: DetectorWorkers | None = None  # once activated with workers

    def configure(self) -> None:
        from .shape_features import build_templates

        source = self.cell.source or "cell config"
        try:
            classes, res, pixel = tuple(self.cell.classes), self.geometry.shape_resolution, self._pixel()
            # both as the camera samples a face (its pixel lattice, a ragged edge): in a demo
            # frame, blurred, a hexagon's corners round off, and against sharp polygons it
            # read as a round or a flower (of the 600 bench demos' key frames without the
            # hand: 43 -> 38 objects wrong or missed)
            self.templates = build_templates(classes, res, pixel=pixel)
            self.colour_templates = build_templates(classes, res, filled_containers=True, pixel=pixel)
        except KeyError as exc:
            raise ConfigError(
                source,
                "classes",
                f"the opencv detector needs a catalogue shape for every class: {exc.args[0]}",
            ) from None

    def activate(self) -> None:
        """Compute the camera's per-pixel rays on the table plane now: 0.5 s, which the
        first job after a start would otherwise spend in DETECT (they are kept after).
        Then start the worker processes, if any; should they fail to start, captures are
        detected on threads here."""
        camera = self.cell.camera
        geometry.camera_maps(
            camera.intrinsics.intrinsics(), camera.pose.pose(), float(self.cell.table.height)
        )
        if self.workers and self._workers is None:
            from .workers import DetectorWorkers

            # a worker's own detector detects in its process: it has no workers itself
            own = dataclasses.replace(self.context, settings={**self.context.settings, "workers": 0})
            workers = DetectorWorkers(OpenCVDetector, own, self.workers, self)
            try:
                workers.start()
            except Exception as exc:  # no processes here: threads still detect
                workers.close()
                log.warning("detector_workers_not_started", error=str(exc))
                return
            self._workers = workers

    def deactivate(self) -> None:
        workers, self._workers = self._workers, None
        if workers is not None:
            workers.close()

    def detections(self) -> DetectorWorkers | None:
        """Where the runner detects several captures at once: the worker processes, once
        started (None: on threads)."""
        return self._workers

    def _pixel(self) -> float:
        """What one image pixel spans (m) on a face 2 cm above the table, below the camera."""
        k = self.cell.camera.intrinsics.intrinsics()
        above = float(self.cell.camera.pose.pose().position[2]) - self.cell.table.height - 0.02
        return max(above, 0.05) / max(k.fx, k.fy)

    def detect(self, capture: SceneCapture) -> DetectedScene:
        from .colour_segment import has_depth
        from .shape_features import classify, describe

        if not self.templates:
            self.configure()
        k = capture.intrinsics
        sizes_agree = capture.depth_mm.shape == capture.rgb.shape[:2] == (k.height, k.width)
        if sizes_agree and not has_depth(capture.depth_mm):
            return self._detect_without_depth(capture)
        table_z = self.cell.table.height
        unit = self.cell.camera.depth_unit_m
        heights = geometry.height_map(capture, table_z, unit)
        regions = geometry.segment(heights, capture, table_z, self.geometry)
        level = geometry.table_grey(capture, heights)
        objects = []
        for region in regions:
            m = geometry.measure(region, capture, heights, table_z, level, self.geometry)
            if m is None:
                continue
            features = describe(m.shape_mask, m.shape_resolution)
            if features is None:
                continue
            match = classify(features, m.brightness, self.templates, self.appearance, self.light_threshold)
            if match.score < self.min_score:
                continue
            category = category_of(self.cell.classes, match.class_name)
            objects.append(
                geometry.detected_object(
                    m, match.class_name, category, match.score, capture, table_z, self.geometry
                )
            )
        objects.sort(key=lambda o: (o.pixel_centre[1], o.pixel_centre[0]))
        return DetectedScene(capture=capture, objects=tuple(objects))

    def _detect_without_depth(self, capture: SceneCapture) -> DetectedScene:
        from .colour_detect import ColourDetection, detect_without_depth

        job = ColourDetection(
            cell=self.cell,
            templates=self.colour_templates,
            appearance=self.appearance,
            light_threshold=self.light_threshold,
            min_score=self.min_score,
            max_distance=self.max_distance,
            geometry=self.geometry,
            colour=self.colour,
        )
        objects = sorted(
            detect_without_depth(capture, job), key=lambda o: (o.pixel_centre[1], o.pixel_centre[0])
        )
        return DetectedScene(capture=capture, objects=tuple(objects))
