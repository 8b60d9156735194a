"""Reading a demonstration: which objects moved, where to, and grounding them in the scene.

All comparisons are in the robot base frame (demo key frames and the scene are seen by
the same calibrated camera), on the table plane: demo frames carry no depth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mlmd.appearance import LOOK_ALIKE, similarity
from mlmd.components import NeedsOperator, StageError
from mlmd.goals import point_in_polygon, target_region
from mlmd.model import Category, DetectedObject, DetectedScene, KeyFrame

#: An object whose centre shifts more than this between two key frames has moved (m).
MOVE_THRESHOLD = 0.015
#: Two candidates whose appearance scores differ by less than this are equally likely.
AMBIGUITY_MARGIN = 0.02
#: ...and when one of them is nearer to where the demo showed it by this much (m), it is the one.
POSITION_MARGIN = 0.03
#: a scene object this close to where the demo showed an object of its class has not moved (m)
STILL_M = 0.02


def xy(obj: DetectedObject) -> np.ndarray:
    return np.asarray(obj.position[:2], dtype=float)


@dataclass(frozen=True)
class Moved:
    """An object seen at ``before`` in one key frame and at ``after`` in a later one."""

    before: DetectedObject
    after: DetectedObject

    @property
    def shift(self) -> float:
        return float(np.linalg.norm(xy(self.after) - xy(self.before)))


def match(
    a: Sequence[DetectedObject], b: Sequence[DetectedObject]
) -> list[tuple[DetectedObject, DetectedObject]]:
    """Pair the objects of two views, class by class, nearest first.

    Identical objects are interchangeable, so pairing the nearest of a class is as good as
    knowing which was which. Objects without a partner are left out.
    """
    pairs = []
    for cls in sorted({o.class_name for o in a} & {o.class_name for o in b}):
        left = [o for o in a if o.class_name == cls]
        right = [o for o in b if o.class_name == cls]
        costs = sorted(
            (float(np.linalg.norm(xy(p) - xy(q))), i, j)
            for i, p in enumerate(left)
            for j, q in enumerate(right)
        )
        used_i, used_j = set(), set()
        for _, i, j in costs:
            if i not in used_i and j not in used_j:
                pairs.append((left[i], right[j]))
                used_i.add(i)
                used_j.add(j)
    return pairs


def moved_between(a: KeyFrame, b: KeyFrame, category: Category = Category.DRAGGED) -> list[Moved]:
    """Objects of ``category`` that moved from key frame ``a`` to key frame ``b``."""
    pairs = match(
        [o for o in a.objects if o.category == category], [o for o in b.objects if o.category == category]
    )
    return [Moved(p, q) for p, q in pairs if float(np.linalg.norm(xy(p) - xy(q))) > MOVE_THRESHOLD]


def container_holding(obj: DetectedObject, objects: Sequence[DetectedObject]) -> DetectedObject | None:
    """The base object whose floor holds ``obj``'s centre, if any."""
    for other in objects:
        if other.category != Category.BASE or other is obj:
            continue
        region = target_region(other.class_name, other.position[0], other.position[1], other.yaw)
        if point_in_polygon(obj.position[:2], region):
            return other
    return None


def containers_then(first: KeyFrame, scene: DetectedScene) -> list[DetectedObject]:
    """The containers of the demo: those its first frame shows, and, when every one of them
    is still where it was (the scene is not rearranged), the scene's others too. A demo
    frame has no depth, and a black container in a shadow on a dark table can be missed
    there; the scene, seen with depth, finds it."""
    seen = [o for o in first.objects if o.category == Category.BASE]
    now = [o for o in scene.objects if o.category == Category.BASE]

    def still(o: DetectedObject, among: Sequence[DetectedObject]) -> bool:
        return any(
            c.class_name == o.class_name and float(np.linalg.norm(xy(c) - xy(o))) <= STILL_M for c in among
        )

    if not seen or not all(still(o, now) for o in seen):
        return seen
    return seen + [o for o in now if not still(o, seen)]


def ground(obj: DetectedObject, scene: DetectedScene, role: str, exclude: Sequence[int] = ()) -> int:
    """The index of the scene object that ``obj`` (seen in the demo) is: same class; then a
    look-alike still where the demo showed it; then the closest appearance; then, between
    identical-looking ones, the clearly nearest. Raises when there is none, or when two are
    equally likely."""
    candidates = [
        i for i, o in enumerate(scene.objects) if o.class_name == obj.class_name and i not in exclude
    ]
    if not candidates:
        seen = ", ".join(sorted({o.class_name for o in scene.objects})) or "nothing"
        raise StageError(
            f"the {role} of the demo, a {obj.class_name}, is not in the scene (the scene has {seen})"
        )
    if len(candidates) == 1:
        return candidates[0]
    scores = sorted(((similarity(obj.crop, scene.objects[i].crop), i) for i in candidates), reverse=True)
    # the same camera sees demo and scene: a look-alike still where the demo showed the
    # object is that object, whatever the light made of the scores
    still = _clearly_nearest(obj, scene, [i for s, i in scores if scores[0][0] - s < LOOK_ALIKE])
    if still is not None and still[0] <= STILL_M:
        return still[1]
    if scores[0][0] - scores[1][0] >= AMBIGUITY_MARGIN:
        return scores[0][1]
    # identical-looking objects: the one nearest where the demo showed it, if clearly so
    alike = [i for s, i in scores if scores[0][0] - s < AMBIGUITY_MARGIN]
    nearest = _clearly_nearest(obj, scene, alike)
    if nearest is not None:
        return nearest[1]
    raise NeedsOperator(
        f"the {role} ({obj.class_name}) matches {len(alike)} objects of the scene equally well, "
        "in look and in place; which one is meant?"
    )


def _clearly_nearest(
    obj: DetectedObject, scene: DetectedScene, indices: Sequence[int]
) -> tuple[float, int] | None:
    """(distance, index) of the scene object among ``indices`` nearest to ``obj``, when the
    next one is ``POSITION_MARGIN`` farther (or there is none)."""
    by_distance = sorted((float(np.linalg.norm(xy(scene.objects[i]) - xy(obj))), i) for i in indices)
    if not by_distance:
        return None
    if len(by_distance) > 1 and by_distance[1][0] - by_distance[0][0] < POSITION_MARGIN:
        return None
    return by_distance[0]


def one_moved(observed_from: KeyFrame, observed_to: KeyFrame, task_name: str) -> Moved:
    """The single dragged object a one-object task moved; a clear error otherwise."""
    moved = moved_between(observed_from, observed_to)
    if len(moved) != 1:
        what = ", ".join(m.before.class_name for m in moved) or "none"
        raise StageError(
            f"{task_name}: the demo should move exactly one object, it moved {len(moved)} ({what})"
        )
    return moved[0]
