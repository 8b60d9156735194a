"""The paper's baseline, "vima_oneshot": VIMA's one-shot imitation (paper section 4.1).

It reproduces the motion between the demo's first and last frame without understanding
the task: the one dragged object that moved between the START and END key frames is
picked where it was at START and put down where it was at END, in the demo's
coordinates. It does not look where the objects are now (only which scene object of that
class the step is meant for, as every step must name one), so it fails when the objects
have moved since the demo; it handles one object only (the one that moved furthest).
When nothing lies under the suction cup at the pick, the simulated cup picks nothing and
the goal fails: that is the baseline's honest result, not an error of the pipeline.
"""

from __future__ import annotations

import math

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import ConfigError
from mlmd.model import (
    ActionSequence,
    Category,
    DetectedObject,
    DetectedScene,
    ObservedDemo,
    PickPlace,
    Prompt,
)
from mlmd.shapes import shape_of
from mlmd.standing import surface_under

from .geometry import RELEASE_GAP_M, tcp_pose

#: an object whose centre shifted more than this between START and END has moved (m)
MOVE_THRESHOLD_M = 0.015


def moved_object(observed: ObservedDemo) -> tuple[DetectedObject, DetectedObject]:
    """The dragged object that moved furthest from START to END: (at START, at END).

    Objects of one class are paired nearest first; StageError when nothing moved.
    """
    if not observed.key_frames:
        raise StageError("vima_oneshot: the observed demo has no key frames")
    start = [o for o in observed.start.objects if o.category == Category.DRAGGED]
    end = [o for o in observed.end.objects if o.category == Category.DRAGGED]
    pairs = []
    for cls in sorted({o.class_name for o in start} & {o.class_name for o in end}):
        left = [o for o in start if o.class_name == cls]
        right = [o for o in end if o.class_name == cls]
        costs = sorted(
            (math.dist(p.position[:2], q.position[:2]), i, j)
            for i, p in enumerate(left)
            for j, q in enumerate(right)
        )
        used_i: set[int] = set()
        used_j: set[int] = set()
        for d, i, j in costs:
            if i not in used_i and j not in used_j:
                used_i.add(i)
                used_j.add(j)
                pairs.append((d, left[i], right[j]))
    moved = [p for p in pairs if p[0] > MOVE_THRESHOLD_M]
    if not moved:
        raise StageError("vima_oneshot: no object moved between the demo's first and last frame")
    _, before, after = max(moved, key=lambda p: p[0])
    return before, after


class VimaOneShot(Component):
    """Implements :class:`mlmd.components.ActionPredictor` as the paper's baseline."""

    name = "vima_oneshot"
    reads_pauses = False  # the prompt carries what the pauses showed; the demo's START and END do the rest

    def __init__(self, context: ComponentContext) -> None:
        if context.settings:
            raise ConfigError(
                context.cell.source,
                f"stages.predictor.settings.{next(iter(context.settings))}",
                "the vima_oneshot predictor takes no settings",
            )
        self.table_z = float(context.cell.table.height)

    def predict(self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo) -> ActionSequence:
        """One step: the demo's moved object from its START place to its END place."""
        before, after = moved_object(observed)
        same = [i for i, o in enumerate(scene.objects) if o.class_name == before.class_name]
        if not same:
            raise StageError(f"vima_oneshot: the scene holds no {before.class_name} to move")
        # the step must name a scene object; the one nearest the demo's pick is meant
        index = min(same, key=lambda i: math.dist(scene.objects[i].position[:2], before.position[:2]))
        height = shape_of(before.class_name).height  # demo frames have no depth
        x0, y0 = before.position[:2]
        x1, y1 = after.position[:2]
        pick = tcp_pose(
            x0, y0, surface_under(x0, y0, observed.start.objects, self.table_z) + height, before.yaw
        )
        end_surface = surface_under(x1, y1, observed.end.objects, self.table_z)
        place = tcp_pose(x1, y1, end_surface + height + RELEASE_GAP_M, after.yaw)
        step = PickPlace(index, before.class_name, pick, place, "demo end position")
        return ActionSequence(prompt.task, (step,), self.name)
