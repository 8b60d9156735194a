"""Task 7, "take out": the worked example of a task added by a third-party package.

The operator demonstrates lifting an object out of a container and putting it down on
the table. The prompt is "Take the {dragged object} out of the {base object}."; the goal
is that the object ends on the table, in no container. Everything here uses only mlmd's
public API (``mlmd.model``, ``mlmd.components``, ``mlmd.goals``); nothing in mlmd changes.

Install with ``pip install -e examples/mlmd-take-out``; ``mlmd plugins`` then lists task 7,
and a job with ``task: 7`` in its job.yaml (or a classifier that knows the video type)
uses it.
"""

from __future__ import annotations

import numpy as np

from mlmd import hookimpl
from mlmd.components import StageError
from mlmd.goals import point_in_polygon, target_region
from mlmd.model import (
    Category,
    DetectedObject,
    DetectedScene,
    ExecutionReport,
    JobRequest,
    ObservedDemo,
    Prompt,
    PromptSegment,
    SegmentKind,
)

MOVED_M = 0.015  # a centre that shifts more than this has moved


def _inside(obj: DetectedObject, container: DetectedObject, xy: tuple[float, float] | None = None) -> bool:
    region = target_region(container.class_name, container.position[0], container.position[1], container.yaw)
    return point_in_polygon(xy or obj.position[:2], region)


def _holder(obj: DetectedObject, objects: tuple[DetectedObject, ...]) -> DetectedObject | None:
    return next((c for c in objects if c.category == Category.BASE and _inside(obj, c)), None)


class TakeOut:
    """Take the dragged object out of the container it is in."""

    task = 7
    video_type = "take_out"
    template = "Take the {dragged object} out of the {base object}."

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        start, end = observed.start.objects, observed.end.objects
        taken = []
        for before in (o for o in start if o.category == Category.DRAGGED and _holder(o, start)):
            after = [o for o in end if o.class_name == before.class_name]
            if (
                after
                and min(np.hypot(*np.subtract(a.position[:2], before.position[:2])) for a in after) > MOVED_M
            ):
                taken.append(before)
        if len(taken) != 1:
            raise StageError(
                f"take out: the demo should take one object out of a container, it took {len(taken)}"
            )
        cls = taken[0].class_name
        candidates = [
            i for i, o in enumerate(scene.objects) if o.class_name == cls and _holder(o, scene.objects)
        ]
        if len(candidates) != 1:
            raise StageError(
                f"take out: expected one {cls} in a container in the scene, found {len(candidates)}"
            )
        d = candidates[0]
        b = scene.objects.index(_holder(scene.objects[d], scene.objects))
        obj, box = scene.objects[d], scene.objects[b]
        return Prompt(self.task, self.template, (
            PromptSegment(SegmentKind.TEXT, "Take the "),
            PromptSegment(SegmentKind.OBJECT_IMAGE, image=obj.crop, object=obj, object_index=d),
            PromptSegment(SegmentKind.TEXT, " out of the "),
            PromptSegment(SegmentKind.OBJECT_IMAGE, image=box.crop, object=box, object_index=b),
            PromptSegment(SegmentKind.TEXT, "."),
        ))  # fmt: skip

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        d, b = (s.object_index for s in prompt.segments if s.kind == SegmentKind.OBJECT_IMAGE)
        final = report.final_poses.get(d)
        return final is not None and not _inside(scene.objects[d], scene.objects[b], final.position[:2])


@hookimpl
def register_task_templates(register):
    register(TakeOut())
