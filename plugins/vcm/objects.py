"""The demo's objects: what the cell's detector saw move between START and END.

The TimeSformer and the changes head read pixels: how much of the table changed, in how
many regions, where. What tells the confused video types apart is a count of objects,
which regions only approximate (two parts side by side are one region; a part put
beside another merges with it). The detector reads START and END as a job does anyway
(DETECT, beside CLASSIFY): each frame's containers and dragged objects, with their
places on the table. From the two lists, ``OBJECT_FEATURES`` numbers:

- containers at START and at END (a part covering a container's rim can hide it at END);
- dragged objects at START and at END, on the table and in a container (by START's
  containers: containers do not move in any of the tasks);
- moved: START's dragged objects with none of END's within ``MATCH_M``; arrived: END's
  with none of START's there; of those arrived, in a container and on the table; stayed;
- how many classes arrived (one: a same-shape demo), and whether every object moved
  (a rearrangement moves them all, a follow-motion demo one of two).

On the 300 test demos of ``weights/bench.json`` the counts set the video types apart
almost without overlap: a follow motion moves one of two objects on a table without
containers, a rearrangement all two or three; a simple demo puts one object into a
container, a same-shape demo two or three of three to five.

A small head reads them (:class:`ObjectsHead`: standardised, then the average of a few
one-hidden-layer MLPs, as the changes head is) and is fused with the others (see
:mod:`.classifier`).
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from mlmd.model import Category, DetectedObject, ObservedDemo

from .changes import MemberAverage, fit_members

#: a dragged object this close (m, on the table) to one in the other frame has not moved
MATCH_M = 0.015
#: counts are capped here (a scene holds at most four containers and five parts)
MAX_COUNT = 6
OBJECT_FEATURES = 13


def object_features(start: Sequence[DetectedObject], end: Sequence[DetectedObject]) -> np.ndarray:
    """The ``OBJECT_FEATURES`` numbers (float32, counts over 3) of a demo's START and END
    detections."""
    containers = [o for o in start if o.category == Category.BASE]
    start_parts = [o for o in start if o.category != Category.BASE]
    end_parts = [o for o in end if o.category != Category.BASE]
    moved = [o for o in start_parts if not _near_any(o, end_parts)]
    arrived = [o for o in end_parts if not _near_any(o, start_parts)]
    arrived_in = sum(_inside(o, containers) for o in arrived)
    end_containers = sum(o.category == Category.BASE for o in end)
    counts = [
        len(containers),
        end_containers,
        sum(not _inside(o, containers) for o in start_parts),
        sum(_inside(o, containers) for o in start_parts),
        sum(not _inside(o, containers) for o in end_parts),
        sum(_inside(o, containers) for o in end_parts),
        len(moved),
        len(arrived),
        arrived_in,
        len(arrived) - arrived_in,
        len(start_parts) - len(moved),
        len({o.class_name for o in arrived}),
    ]
    every_one_moved = float(bool(moved) and len(moved) == len(start_parts))
    return np.array([min(c, MAX_COUNT) / 3 for c in counts] + [every_one_moved], np.float32)


def demo_objects(observed: ObservedDemo) -> np.ndarray:
    """:func:`object_features` of a demo's START and END key frames as detected."""
    return object_features(observed.start.objects, observed.end.objects)


def _near_any(obj: DetectedObject, others: Sequence[DetectedObject]) -> bool:
    x, y = obj.position[:2]
    return any(np.hypot(x - o.position[0], y - o.position[1]) < MATCH_M for o in others)


def _inside(obj: DetectedObject, containers: Sequence[DetectedObject]) -> bool:
    """Whether the object's image centre lies in a container's image box."""
    u, v = obj.pixel_centre
    return any(c.box[0] <= u <= c.box[2] and c.box[1] <= v <= c.box[3] for c in containers)


class ObjectsHead(MemberAverage):
    """Video-type log-probabilities from a demo's :func:`object_features`."""

    def __init__(
        self, classes: int, mean: np.ndarray | None = None, std: np.ndarray | None = None, members: int = 1
    ) -> None:
        super().__init__(OBJECT_FEATURES, classes, mean, std, members)


def fit_objects_head(
    features: np.ndarray, labels: Sequence[int], classes: int, seed: int, label_smoothing: float, members: int
) -> ObjectsHead:
    """An :class:`ObjectsHead` fitted as :func:`.changes.fit_changes_head` fits its head."""
    x = np.asarray(features, np.float32)
    if x.ndim != 2 or x.shape[1] != OBJECT_FEATURES:
        raise ValueError(f"object features of shape {x.shape}: expected (N, {OBJECT_FEATURES})")
    return fit_members(
        ObjectsHead(classes, members=members), x, labels, seed, label_smoothing=label_smoothing
    )


def check_recorded_by(cell: Path, videos: Sequence[Path]) -> None:
    """StageError naming the first of ``videos`` that the camera of the cell config
    ``cell`` did not record (another frame size): its detector could not read them, and
    a training run says so before it trains rather than after."""
    from mlmd.components import StageError
    from mlmd.config import load_cell_config
    from mlmd.jobfiles import probe_video

    k = load_cell_config(Path(cell)).camera.intrinsics
    for video in videos:
        demo = probe_video(Path(video))
        if (demo.width, demo.height) != (k.width, k.height):
            raise StageError(
                f"{video}: {demo.width}x{demo.height}, but the camera of {cell} is {k.width}x{k.height}; "
                "--cell names the cell whose camera recorded the demos"
            )


class ObjectReader:
    """A cell's detector reading demo videos' START and END as a job does (no depth, the
    cell's camera, the two at once where the detector allows: :func:`mlmd.runner.observe_demo`
    in :func:`mlmd.runner.detecting`), for training and benchmarking the classifier
    outside the runner. ``cell``: the cell config whose camera recorded the demos (for the
    320 px renders of the shipped weights' data, ``weights/render_cell_320.yaml``). Use it
    as a context manager: it holds the detector and its detection pool until closed."""

    def __init__(self, cell: Path) -> None:
        from mlmd.config import load_cell_config
        from mlmd.model import SceneCapture
        from mlmd.plugins import Plugins
        from mlmd.runner import detecting

        self.cell_path = Path(cell)
        config = load_cell_config(self.cell_path)
        k = config.camera.intrinsics.intrinsics()
        blank = np.zeros((k.height, k.width, 3), np.uint8)
        self.capture = SceneCapture(
            blank, np.zeros((k.height, k.width), np.uint16), k, config.camera.pose.pose(), 0.0
        )
        with ExitStack() as held:  # undone at once should any step fail
            data = held.enter_context(tempfile.TemporaryDirectory(prefix="mlmd-objects-"))
            self.detector = Plugins.for_cell(config).build(config, "detector", Path(data))
            getattr(self.detector, "activate", lambda: None)()
            held.callback(getattr(self.detector, "deactivate", lambda: None))
            self._pool = held.enter_context(detecting(self.detector))
            self._held = held.pop_all()

    def __enter__(self) -> ObjectReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """The pool shut down, the detector deactivated, its data folder removed."""
        self._held.close()

    def observe(self, video: Path) -> ObservedDemo:
        """The video's key frames with START and END detected (PAUSE frames unread)."""
        from mlmd.jobfiles import probe_video
        from mlmd.runner import observe_demo

        return observe_demo(probe_video(Path(video)), self.detector, self.capture, False, self._pool)

    def read(self, video: Path) -> np.ndarray:
        """:func:`demo_objects` of a video."""
        return demo_objects(self.observe(video))

    def read_all(self, videos: Sequence[Path], progress=None) -> np.ndarray:
        """(N, ``OBJECT_FEATURES``) of videos; ``progress(done, total)`` after each."""
        rows = []
        for k, video in enumerate(videos):
            rows.append(self.read(video))
            if progress is not None:
                progress(k + 1, len(videos))
        return np.stack(rows) if rows else np.zeros((0, OBJECT_FEATURES), np.float32)
