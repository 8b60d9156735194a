"""The six tasks of the paper (section 3.1) as task templates.

Each template knows its video type, its template text (placeholders in braces, see
:mod:`mlmd.prompting`), how to fill it from the observed demo and the detected scene,
and its goal over the final object poses. Object images are crops of the *current* scene's
detections, grounded by class and appearance; scene images are demo key frames with the
objects found in them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mlmd.components import StageError
from mlmd.goals import object_in_target
from mlmd.model import (
    Category,
    DetectedObject,
    DetectedScene,
    ExecutionReport,
    JobRequest,
    KeyFrame,
    ObservedDemo,
    Pose,
    Prompt,
    PromptSegment,
    SegmentKind,
)
from mlmd.shapes import shape_of

from .reading import container_holding, containers_then, ground, match, moved_between, one_moved, xy

#: How close (m) an object's centre must come to a demonstrated position (tasks 2 and 4).
POSITION_TOLERANCE = 0.02
#: How far (m) an object that must stay still may have been nudged (task 4).
STAY_TOLERANCE = 0.01
#: two sightings of a container within this distance (m) are the same container
SAME_PLACE_M = 0.02


def text(s: str) -> PromptSegment:
    return PromptSegment(SegmentKind.TEXT, s)


def noun(s: str) -> PromptSegment:
    return PromptSegment(SegmentKind.NOUN, s)


def object_image(scene: DetectedScene, index: int) -> PromptSegment:
    obj = scene.objects[index]
    return PromptSegment(SegmentKind.OBJECT_IMAGE, image=obj.crop, object=obj, object_index=index)


def scene_image(frame: KeyFrame) -> PromptSegment:
    return PromptSegment(SegmentKind.SCENE_IMAGE, image=frame.image, objects=frame.objects)


def object_indices(prompt: Prompt) -> list[int]:
    """The scene indices of the prompt's object images, in order."""
    return [
        s.object_index
        for s in prompt.segments
        if s.kind == SegmentKind.OBJECT_IMAGE and s.object_index is not None
    ]


def final_pose(report: ExecutionReport, scene: DetectedScene, index: int) -> Pose:
    """Where object ``index`` ended; an object the backend did not report stayed put."""
    if index in report.final_poses:
        return report.final_poses[index]
    o = scene.objects[index]
    return Pose.from_xyz_rpy(o.position, (0.0, 0.0, o.yaw))


def is_in(report: ExecutionReport, scene: DetectedScene, obj: int, container: int) -> bool:
    part = final_pose(report, scene, obj)
    target = final_pose(report, scene, container)
    return object_in_target(scene.objects[obj].class_name, part, scene.objects[container].class_name, target)


def near(report: ExecutionReport, scene: DetectedScene, obj: int, point: Sequence[float], tol: float) -> bool:
    p = final_pose(report, scene, obj).position
    return float(np.hypot(p[0] - point[0], p[1] - point[1])) <= tol


class TaskTemplate:
    """What every task shares: its number, video type, template and name."""

    task: int
    video_type: str
    template: str
    name: str
    #: fill reads only the demo's START and END (the runner then skips the PAUSE frames)
    reads_pauses = False

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        raise NotImplementedError


class SimpleManipulation(TaskTemplate):
    """Task 1: put the dragged object into the base object."""

    task, video_type, name = 1, "simple_manipulation", "simple manipulation"
    template = "Put the {dragged object} into the {base object}."

    def read(self, observed: ObservedDemo, scene: DetectedScene) -> tuple[int, int]:
        moved = one_moved(observed.start, observed.end, self.name)
        into = container_holding(moved.after, observed.end.objects)
        if into is None:
            raise StageError(f"{self.name}: the demo's {moved.after.class_name} did not end in a container")
        was_in = container_holding(moved.before, observed.start.objects)
        if was_in is not None and float(np.linalg.norm(xy(was_in) - xy(into))) < SAME_PLACE_M:
            # back where it started, as after a pick in order and restore (task 6)
            what = moved.after.class_name
            raise StageError(f"{self.name}: the demo's {what} ended in the container it started in")
        dragged = ground(moved.before, scene, "dragged object")
        base = ground(into, scene, "base object")
        return dragged, base

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        d, b = self.read(observed, scene)
        segments = (
            text("Put the "),
            object_image(scene, d),
            text(" into the "),
            object_image(scene, b),
            text("."),
        )
        return Prompt(self.task, self.template, segments)

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        d, b = object_indices(prompt)[:2]
        return is_in(report, scene, d, b)


class NovelNoun(SimpleManipulation):
    """Task 3: task 1 told with two novel nouns, bound to the images that introduce them."""

    task, video_type, name = 3, "simple_manipulation", "novel noun"
    template = "This is a {noun}{dragged object}, this is a {noun}{base object}, put the {noun} into {noun}."

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        if len(job.nouns) != 2:
            raise StageError(
                f"novel noun: the job must give two nouns (job.yaml nouns), it gave {list(job.nouns)}"
            )
        a, b = job.nouns
        d, c = self.read(observed, scene)
        segments = (
            text("This is a "), noun(a), object_image(scene, d), text(", this is a "), noun(b),
            object_image(scene, c), text(", put the "), noun(a), text(" into "), noun(b), text("."),
        )  # fmt: skip
        return Prompt(self.task, self.template, segments)


class Rearrange(TaskTemplate):
    """Task 2: rearrange the scene to the demo's final arrangement (freeing occupied spots)."""

    task, video_type, name = 2, "rearrange", "rearrange"
    template = "Rearrange to this {scene image}."

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        # A rearrangement is of the scene: several objects to new places on the table. One
        # object moved reads as a follow motion; objects put into a container, as tasks 1,
        # 5 or 6 (and that reading is what tells these demos apart, see mlmd.choice).
        moved = moved_between(observed.start, observed.end)
        if len(moved) < 2:
            what = ", ".join(m.before.class_name for m in moved) or "none"
            n = len(moved)
            raise StageError(f"rearrange: the demo should move two objects or more, it moved {n} ({what})")
        boxed = [m.after.class_name for m in moved if container_holding(m.after, observed.end.objects)]
        if boxed:
            raise StageError(f"rearrange: the demo put {', '.join(boxed)} into a container, not on the table")
        return Prompt(
            self.task, self.template, (text("Rearrange to this "), scene_image(observed.end), text("."))
        )

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        goal = next(s for s in prompt.segments if s.kind == SegmentKind.SCENE_IMAGE)
        targets = targets_in_scene(goal.objects, scene)
        for index, obj in targets.items():
            if not near(report, scene, index, obj.position, POSITION_TOLERANCE):
                return False
        for index, obj in enumerate(scene.objects):  # the other objects keep clear of the spots
            if index in targets or obj.category != Category.DRAGGED:
                continue
            p = final_pose(report, scene, index).position
            for spot in targets.values():
                clearance = shape_of(obj.class_name).radius + shape_of(spot.class_name).radius
                if float(np.hypot(p[0] - spot.position[0], p[1] - spot.position[1])) < clearance * 0.9:
                    return False
        return True


def targets_in_scene(
    arrangement: Sequence[DetectedObject], scene: DetectedScene
) -> dict[int, DetectedObject]:
    """Scene object index -> where the arrangement wants it (dragged objects, by class)."""
    wanted = [o for o in arrangement if o.category == Category.DRAGGED]
    present = [o for o in scene.objects if o.category == Category.DRAGGED]
    pairs = match(present, wanted)
    return {next(i for i, s in enumerate(scene.objects) if s is p): q for p, q in pairs}


class FollowMotion(TaskTemplate):
    """Task 4: move the dragged object through every demonstrated position, in order."""

    task, video_type, name = 4, "follow_motion", "follow motion"
    reads_pauses = True  # every demonstrated position is a pause
    template = "Follow the motion of {dragged object}, {scene images}."

    def positions(self, observed: ObservedDemo) -> tuple[DetectedObject, list[KeyFrame]]:
        moved = one_moved(observed.start, observed.end, self.name)
        if container_holding(moved.after, observed.end.objects) is not None:
            # a motion that ends in a container puts the object there: tasks 1 and 6
            raise StageError(f"follow motion: the demo's {moved.after.class_name} ended in a container")
        cls = moved.before.class_name
        frames, last = [], moved.before
        for frame in (*observed.pauses(), observed.end):
            seen = [o for o in frame.objects if o.class_name == cls]
            if not seen:
                continue  # the hand covers it: not a position
            here = min(seen, key=lambda o: float(np.linalg.norm(xy(o) - xy(last))))
            if float(np.linalg.norm(xy(here) - xy(last))) > POSITION_TOLERANCE:
                frames.append(frame)
                last = here
            elif frame is observed.end and frames:
                frames[-1] = frame  # the last pause was the final position: show the clean end
        if not frames or frames[-1] is not observed.end:
            raise StageError(
                "follow motion: the object's final position is not visible at the end of the demo"
            )
        return moved.before, frames

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        dragged, frames = self.positions(observed)
        d = ground(dragged, scene, "dragged object")
        segments: list[PromptSegment] = [text("Follow the motion of "), object_image(scene, d), text(", ")]
        for i, frame in enumerate(frames):
            segments += [scene_image(frame)] + ([text(", ")] if i < len(frames) - 1 else [])
        segments.append(text("."))
        return Prompt(self.task, self.template, tuple(segments))

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        d = object_indices(prompt)[0]
        cls = scene.objects[d].class_name
        last = [s for s in prompt.segments if s.kind == SegmentKind.SCENE_IMAGE][-1]
        end = [o for o in last.objects if o.class_name == cls]
        if not end:
            return False
        target = min(end, key=lambda o: float(np.linalg.norm(xy(o) - xy(scene.objects[d]))))
        if not near(report, scene, d, target.position, POSITION_TOLERANCE):
            return False
        return all(
            near(report, scene, i, o.position, STAY_TOLERANCE)
            for i, o in enumerate(scene.objects)
            if i != d and o.category == Category.DRAGGED
        )


def repeated_shape(scene: DetectedScene) -> str:
    """The one dragged class the scene holds more than once ("the same shape objects")."""
    counts: dict[str, int] = {}
    for o in scene.of_category(Category.DRAGGED):
        counts[o.class_name] = counts.get(o.class_name, 0) + 1
    repeated = [c for c, n in counts.items() if n > 1]
    if len(repeated) != 1:
        raise StageError(f"same shape: expected one shape present more than once, found {repeated or 'none'}")
    return repeated[0]


class SameShape(TaskTemplate):
    """Task 5: put every object of the shape shown (more than once) into the base object."""

    task, video_type, name = 5, "same_shape", "same shape"
    template = "Put the same shape objects into {base object}."

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        moved = moved_between(observed.start, observed.end)
        if not moved:
            raise StageError("same shape: nothing moved in the demo")
        into = {c.class_name for m in moved if (c := container_holding(m.after, observed.end.objects))}
        if len(into) != 1:
            raise StageError(
                f"same shape: the demo should fill one container, it filled {sorted(into) or 'none'}"
            )
        container = next(c for m in moved if (c := container_holding(m.after, observed.end.objects)))
        repeated_shape(scene)  # the scene must say which shape is meant
        b = ground(container, scene, "base object")
        return Prompt(
            self.task,
            self.template,
            (text("Put the same shape objects into "), object_image(scene, b), text(".")),
        )

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        b = object_indices(prompt)[0]
        shape = repeated_shape(scene)
        for i, o in enumerate(scene.objects):
            if o.category != Category.DRAGGED:
                continue
            if is_in(report, scene, i, b) != (o.class_name == shape):
                return False
        return True


class PickInOrderRestore(TaskTemplate):
    """Task 6: into one container, then another, finally back into its initial container."""

    task, video_type, name = 6, "pick_in_order_restore", "pick in order then restore"
    reads_pauses = True  # the stops are pauses
    template = (
        "Put the {dragged object} into {base object}, then {base object}, "
        "finally restore it into its initial container."
    )

    def stops(
        self, observed: ObservedDemo, scene: DetectedScene
    ) -> tuple[DetectedObject, list[DetectedObject]]:
        dragged = [o for o in observed.start.objects if o.category == Category.DRAGGED]
        if len(dragged) != 1:
            raise StageError(
                f"pick in order: the demo's first frame should show one dragged object, not {len(dragged)}"
            )
        obj = dragged[0]
        # the containers stay put in this task: the first frame's, which the hand does not
        # hide, are the ones the object stops in (in a pause the hand may cover one); the
        # scene's add those the first frame missed, while the scene is not rearranged
        containers = containers_then(observed.start, scene)
        home = container_holding(obj, containers)
        stops: list[DetectedObject] = []
        for frame in (*observed.pauses(), observed.end):
            held = (container_holding(o, containers) for o in self._dragged_in(frame.objects, obj.class_name))
            holder = next((h for h in held if h is not None), None)
            if holder is None or (stops and float(np.linalg.norm(xy(holder) - xy(stops[-1]))) < SAME_PLACE_M):
                continue
            if home is not None and not stops and float(np.linalg.norm(xy(holder) - xy(home))) < SAME_PLACE_M:
                continue  # still at home
            stops.append(holder)
        if home is None:
            raise StageError("pick in order: the dragged object does not start in a container")
        if len(stops) < 3 or float(np.linalg.norm(xy(stops[-1]) - xy(home))) > SAME_PLACE_M:
            raise StageError(
                f"pick in order: the demo should visit two containers and come home; read {len(stops)} stops "
                "(at each stop, let go and hold still a moment)"
            )
        return obj, stops[:2]

    @staticmethod
    def _dragged_in(objects: Sequence[DetectedObject], class_name: str) -> list[DetectedObject]:
        """What may be the dragged object in a key frame: those of its class (the stop is the
        one a container holds: the hand in view can pass for a part of its class), or the
        only dragged object seen (under the hand's shadow its outline can read as a
        neighbouring class)."""
        dragged = [o for o in objects if o.category == Category.DRAGGED]
        same = [o for o in dragged if o.class_name == class_name]
        return same or (dragged if len(dragged) == 1 else [])

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        obj, (first, second) = self.stops(observed, scene)
        d = ground(obj, scene, "dragged object")
        # the stops are other containers than the one the object starts in (a look-alike)
        home = container_holding(scene.objects[d], scene.objects)
        away = (scene.objects.index(home),) if home is not None else ()
        a = ground(first, scene, "first container", exclude=away)
        b = ground(second, scene, "second container", exclude=(a, *away))
        segments = (
            text("Put the "), object_image(scene, d), text(" into "), object_image(scene, a), text(", then "),
            object_image(scene, b), text(", finally restore it into its initial container."),
        )  # fmt: skip
        return Prompt(self.task, self.template, segments)

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        d = object_indices(prompt)[0]
        home = container_holding(scene.objects[d], scene.objects)
        if home is None:
            return False
        return is_in(report, scene, d, scene.objects.index(home))


ALL_TASKS: tuple[type[TaskTemplate], ...] = (
    SimpleManipulation, Rearrange, NovelNoun, FollowMotion, SameShape, PickInOrderRestore,
)  # fmt: skip
