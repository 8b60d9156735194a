"""The classical detector ``opencv``: depth segmentation, top faces, shape templates.

Training-free. Objects are what stands above the table in the depth image (so shadows,
table texture and dim light do not matter to finding them); each object's top face is
classified against the catalogue's shapes (see :mod:`.shape_features`), and the white and
black containers, which share a shape, by their grey level against the table's.

Settings (``stages.detector.settings`` in the cell config), all optional:

``min_height_mm`` (5)
    what stands lower than this above the table is table.
``light_threshold`` (1.0)
    a top face brighter than this times the table's grey is ``light``, else ``dark``.
``appearance`` ({white_container: light, black_container: dark})
    class -> ``light``, ``dark`` or ``any``, for classes that shape alone cannot tell apart.
``min_score`` (0.0)
    detections whose shape match scores lower are dropped.
"""

from __future__ import annotations

from collections.abc import Mapping

from mlmd.components import Component, ComponentContext
from mlmd.config import ConfigError
from mlmd.model import DetectedScene, SceneCapture

from . import geometry
from .categories import category_of
from .settings import SettingsReader

DEFAULT_APPEARANCE = {"white_container": "light", "black_container": "dark"}


class OpenCVDetector(Component):
    """Depth-first classical detector; see the module docstring for its settings."""

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell
        read = SettingsReader(context, "stages.detector.settings")
        self.geometry = geometry.Settings(min_height=read.number("min_height_mm", 5.0, low=0.5) / 1000.0)
        self.light_threshold = read.number("light_threshold", 1.0, low=0.0)
        self.min_score = read.number("min_score", 0.0, low=0.0, high=1.0)
        self.appearance: Mapping[str, str] = read.mapping(
            "appearance", DEFAULT_APPEARANCE, choices=("light", "dark", "any")
        )
        read.done()
        self.templates: list = []

    def configure(self) -> None:
        from .shape_features import build_templates

        source = self.cell.source or "cell config"
        try:
            self.templates = build_templates(tuple(self.cell.classes), self.geometry.shape_resolution)
        except KeyError as exc:
            raise ConfigError(
                source,
                "classes",
                f"the opencv detector needs a catalogue shape for every class: {exc.args[0]}",
            ) from None

    def detect(self, capture: SceneCapture) -> DetectedScene:
        from .shape_features import classify, describe

        if not self.templates:
            self.configure()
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
