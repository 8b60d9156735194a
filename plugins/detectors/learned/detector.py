"""The detector ``learned``: the trained network finds boxes and classes in RGB, the
shared geometry measures each box's object from depth (eq. 2, base frame, footprint).
Where the weights file carries a refiner (``mlmd train refiner``, see ``refine.py``),
each box's class is decided again from its own pixels and heights.

Settings (``stages.detector.settings``), all optional:

``weights`` (the shipped ``weights/learned.pt``)
    a ``best.pt`` written by ``mlmd train detector``.
``conf`` (0.25), ``iou`` (0.6)
    score threshold and NMS overlap.
``threads`` (2)
    torch CPU threads.
``min_height_mm`` (5)
    as for the ``opencv`` detector.

Where a box holds no depth (a demo frame, a hole), the object is put on the table plane
through the box centre with its catalogue height, since nothing better is known.

Where a scene's time goes (the shipped weights, 2 cores): the network at its input size
(512 px) about 22 ms, with the depth geometry (heights, regions, their measurements, about
14 ms) on a second thread beside it; then the refiner, about 5 ms. ``mlmd bench detect``
measures the whole.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from mlmd.camera import pixel_on_plane, project
from mlmd.components import Component, ComponentContext
from mlmd.config import ConfigError
from mlmd.model import Category, DetectedObject, DetectedScene, SceneCapture
from mlmd.shapes import shape_of

from .. import geometry
from ..categories import category_of
from ..settings import SettingsReader

SHIPPED = Path(__file__).resolve().parent.parent / "weights" / "learned.pt"


class LearnedDetector(Component):
    """The trained anchor-free detector plus depth geometry."""

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell
        read = SettingsReader(context, "stages.detector.settings")
        self.weights = Path(read.text("weights", str(SHIPPED)) or SHIPPED)
        self.conf = read.number("conf", 0.25, low=0.0, high=1.0)
        self.iou = read.number("iou", 0.6, low=0.0, high=1.0)
        self.threads = read.integer("threads", 2, low=1)
        self.geometry = geometry.Settings(min_height=read.number("min_height_mm", 5.0, low=0.5) / 1000.0)
        read.done()
        self.model = None
        self.refiner = None
        self.names: tuple[str, ...] = ()
        self.size = 320
        self._depth_pool: ThreadPoolExecutor | None = None  # made by configure()

    def configure(self) -> None:
        import torch

        from .model import network_of
        from .refine import load_refiner

        where = self.cell.source or "cell config"
        if not self.weights.is_file():
            raise ConfigError(where, "stages.detector.settings.weights", f"no weights file at {self.weights}")
        state = torch.load(self.weights, map_location="cpu", weights_only=False)
        names = tuple(state["names"])
        unknown = [n for n in names if n not in self.cell.classes]
        if unknown:
            raise ConfigError(
                where,
                "classes",
                f"the detector's weights ({self.weights.name}) know {', '.join(unknown)}, which the classes "
                "table does not list; add them (with their category) or train on this cell's classes",
            )
        model = network_of(state)
        model.fuse().to(memory_format=torch.channels_last)  # see infer.predict
        torch.set_num_threads(self.threads)
        self.model, self.names, self.size = model, names, int(state["size"])
        self.refiner = load_refiner(state.get("refiner"), len(names))
        self._depth_pool = ThreadPoolExecutor(1, thread_name_prefix="learned-depth")

    def boxes(
        self, rgb: np.ndarray, heights: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Boxes (N, 4) in the capture's pixels, scores and class indices; ``heights``
        above the table (eq. 2) help the refiner, where the weights carry one."""
        if self.model is None:
            self.configure()
        return self._refined(rgb, heights, *self._network(rgb))

    def _network(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from ..learned.data import letterbox
        from .infer import predict
        from .model import STRIDES

        # sides a multiple of the coarsest stride keep the pyramid's two levels aligned
        image, scale = letterbox(rgb, self.size, multiple=max(STRIDES))
        boxes, scores, classes = predict(self.model, [image], self.conf, self.iou)[0]
        return boxes / scale, scores, classes

    def _refined(
        self,
        rgb: np.ndarray,
        heights: np.ndarray | None,
        boxes: np.ndarray,
        scores: np.ndarray,
        classes: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.refiner is None:
            return boxes, scores, classes
        from .refine import refine

        return refine(self.refiner, rgb, heights, boxes, scores, self.conf, self.iou)

    def _depth(
        self, capture: SceneCapture
    ) -> tuple[np.ndarray, list[geometry.Region], list[geometry.Measurement | None]]:
        """Heights above the table (eq. 2), the objects' regions and each one's measurement
        (which needs no box: a region is measured the same whichever box it falls in)."""
        table_z = self.cell.table.height
        heights = geometry.height_map(capture, table_z, self.cell.camera.depth_unit_m)
        regions = geometry.segment(heights, capture, table_z, self.geometry)
        level = geometry.table_grey(capture, heights)
        measured = [geometry.measure(r, capture, heights, table_z, level, self.geometry) for r in regions]
        return heights, regions, measured

    def detect(self, capture: SceneCapture) -> DetectedScene:
        if self.model is None:
            self.configure()
        # The depth geometry does not need the boxes, so it runs on a second thread while the
        # network runs: the small network leaves part of the second core idle between its
        # layers (measured on 2 cores: 5-9 ms a scene less at 512 px).
        assert self._depth_pool is not None
        depth = self._depth_pool.submit(self._depth, capture)
        found = self._network(capture.rgb)
        heights, regions, measured = depth.result()
        boxes, scores, classes = self._refined(capture.rgb, heights, *found)
        table_z = self.cell.table.height
        objects = []
        for box, score, cls in zip(boxes, scores, classes, strict=True):
            name = self.names[int(cls)]
            category = category_of(self.cell.classes, name)
            at = _region_in(box, regions)
            m = measured[at] if at is not None else None
            if m is None:
                objects.append(self._flat(box, name, category, float(score), capture))
            else:
                box_t = tuple(float(v) for v in box)
                objects.append(
                    geometry.detected_object(m, name, category, score, capture, table_z, self.geometry, box_t)
                )
        objects.sort(key=lambda o: (o.pixel_centre[1], o.pixel_centre[0]))
        return DetectedScene(capture=capture, objects=tuple(objects))

    def _flat(
        self, box, name: str, category: Category, score: float, capture: SceneCapture
    ) -> DetectedObject:
        k, pose, table_z = capture.intrinsics, capture.camera_pose, self.cell.table.height
        try:
            shape = shape_of(name)
            height, size = shape.height, shape.extent()
        except KeyError:
            height, size = 0.0, (0.0, 0.0)
        if category == Category.BASE:
            height = 0.0
        centre = np.array([[(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]])
        # the box's centre sees the object about halfway up its sides
        mid = pixel_on_plane(centre, table_z + height / 2, k, pose)[0]
        position = (float(mid[0]), float(mid[1]), table_z + height)
        u, v, _ = project(np.array([position]), k, pose)[0]
        box_t = tuple(float(b) for b in box)
        return DetectedObject(
            class_name=name,
            category=category,
            score=score,
            box=box_t,  # type: ignore[arg-type]
            pixel_centre=(float(u), float(v)),
            position=position,
            height=float(height),
            size=size,
            yaw=0.0,
            crop=geometry.crop(capture.rgb, box_t, self.geometry.crop_margin),  # type: ignore[arg-type]
        )


def _region_in(box, regions: list[geometry.Region]) -> int | None:
    """The index of the region most of whose pixels lie in ``box`` and that fills it most."""
    x1, y1, x2, y2 = box
    best, best_count = None, 0
    for i, r in enumerate(regions):
        inside = (r.cols >= x1) & (r.cols < x2) & (r.rows >= y1) & (r.rows < y2)
        count = int(inside.sum())
        if count > best_count and count >= 0.5 * len(r.rows):
            best, best_count = i, count
    return best
