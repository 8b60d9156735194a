"""The "grounded" action predictor: reads the prompt, grounds it in the detected scene and
predicts the pick-and-place steps of each of the six tasks.

It implements :class:`mlmd.components.ActionPredictor`, the interface a learned (VIMA-style)
policy would implement too: prompt + detected scene (+ the observed demo) in, steps out.
What each task's prompt holds (see the task templates) and what the steps do:

1. "Put the {dragged object} into the {base object}.": one step, into the container.
2. "Rearrange to this {scene image}.": every dragged object of the arrangement to its
   position there; an object sitting on a target spot is first moved to a free spot.
3. "This is a {noun}{dragged object}, this is a {noun}{base object}, put the {noun} into
   {noun}.": each noun is bound to the image that follows it, the instruction resolved.
4. "Follow the motion of {dragged object}, {scene images}.": the object through every
   demonstrated position in order; the other objects stay.
5. "Put the same shape objects into {base object}.": every object of the shape the scene
   holds more than once, none of the others, stacked at the container's centre (each
   centre then lands on the container's: the paper's EID), each part turned no more than
   it must be (a turn swings the part's detection error around the cup); side by side when
   the stack would rise above ``stack_height_m``.
6. "Put the {dragged object} into {base object}, then {base object}, finally restore it
   into its initial container.": the initial container is the one holding it now.

Anything it cannot ground raises :class:`StageError` with the reason. Settings
(``stages.predictor.settings``):

* ``tool_clearance_m``: how far the tool's axis keeps from a container's walls when it sets
  a part down inside (the tool's radius plus the planner's padding; default 0.018);
* ``stack_height_m``: the highest a stack of parts of one class put into one container
  may rise above its floor (default 0.1: three parts of up to 33 mm, the catalogue's 25 mm
  ones with room for their size to vary); 0 puts them side by side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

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
    PromptSegment,
    SegmentKind,
)
from mlmd.standing import standing_heights, support_under

from .geometry import (
    RELEASE_GAP_M,
    Footprint,
    container_holding,
    container_slots,
    free_spot,
    hulls_overlap,
    tcp_pose,
    wrap,
)
from .grounding import expect_category, ground_object, ground_segment, object_images, scene_images

#: an object within this distance (m) of its target is left where it is (task 2)
IN_PLACE_M = 0.003
#: where the tool comes down into a container, its axis keeps this far from the walls (m):
#: the suction shaft's radius (12 mm) and the planner's collision padding (4 mm), and 2 mm
TOOL_CLEARANCE_M = 0.018
#: a target spot counts as occupied when another footprint comes this close to it (m)
SPOT_GAP_M = 0.004
#: the highest a stack of one class's parts in a container may rise above its floor (m)
STACK_HEIGHT_M = 0.1
#: the predictor's settings, each a length in metres within [0, most)
SETTINGS = {"tool_clearance_m": (TOOL_CLEARANCE_M, 0.05), "stack_height_m": (STACK_HEIGHT_M, 0.3)}


@dataclass
class _Tracked:
    """Where an object is while the steps are being predicted: centre, top z, yaw."""

    x: float
    y: float
    top: float
    yaw: float


class _Steps:
    """The steps being built and where every scene object stands after them."""

    def __init__(
        self, scene: DetectedScene, table_z: float, tool_clearance: float, stack_height: float
    ) -> None:
        self.scene = scene
        self.table_z = table_z
        self.tool_clearance = tool_clearance
        self.stack_height = stack_height
        self.at = {
            i: _Tracked(o.position[0], o.position[1], o.position[2], o.yaw)
            for i, o in enumerate(scene.objects)
        }
        self.steps: list[PickPlace] = []
        self.heights = standing_heights(scene, table_z)

    def objects_now(self) -> list[DetectedObject]:
        """The scene's objects at their current places (for surfaces and containers)."""
        from dataclasses import replace

        return [
            replace(o, position=(self.at[i].x, self.at[i].y, self.at[i].top), yaw=self.at[i].yaw)
            for i, o in enumerate(self.scene.objects)
        ]

    def hull(self, i: int) -> np.ndarray:
        t = self.at[i]
        return Footprint.of(self.scene.objects[i]).placed(t.x, t.y, t.yaw)

    def move(self, i: int, x: float, y: float, yaw: float, target: str) -> None:
        obj = self.scene.objects[i]
        if obj.category != Category.DRAGGED:
            raise StageError(f"object {i} is a {obj.class_name}, a base object: it is not moved")
        now = self.at[i]
        others = [o for k, o in enumerate(self.objects_now()) if k != i]
        surface = support_under(x, y, others, self.table_z)
        height = self.heights[i]
        pick = tcp_pose(now.x, now.y, now.top, now.yaw)
        place = tcp_pose(x, y, surface + height + RELEASE_GAP_M, yaw)
        self.steps.append(PickPlace(i, obj.class_name, pick, place, target))
        self.at[i] = _Tracked(x, y, surface + height, yaw)

    def contents(self, container: int, without: Sequence[int] = ()) -> list[int]:
        """The dragged objects lying in ``container`` now."""
        objects = self.objects_now()
        return [
            i
            for i, o in enumerate(objects)
            if i not in without
            and o.category == Category.DRAGGED
            and container_holding((o.position[0], o.position[1]), [objects[container]]) is not None
        ]

    def into(self, parts: Sequence[int], container: int, target: str) -> None:
        """Steps that put ``parts`` into ``container``, clear of its contents: stacked on one
        slot when they are of one class, the stack stays under ``stack_height`` and it fits,
        else side by side."""
        objects = self.objects_now()
        box = objects[container]
        obstacles = [self.hull(k) for k in self.contents(container, without=parts)]
        chosen = [objects[i] for i in parts]
        slots = None
        if self.stacks(parts):
            slots = container_slots(box, chosen, obstacles, self.tool_clearance, stack=True)
        if slots is None:  # no stack, or none fits: side by side
            slots = container_slots(box, chosen, obstacles, self.tool_clearance)
        if slots is None:
            names = ", ".join(o.class_name for o in chosen)
            raise StageError(
                f"{names} do not fit side by side into the {box.class_name} (object {container})"
            )
        for i, (x, y, yaw) in zip(parts, slots, strict=True):
            self.move(i, x, y, yaw, target)

    def stacks(self, parts: Sequence[int]) -> bool:
        """Whether ``parts`` go into a container on one stack: several of one class, no
        higher together than ``stack_height``."""
        classes = {self.scene.objects[i].class_name for i in parts}
        height = sum(self.heights[i] for i in parts)
        return len(parts) > 1 and len(classes) == 1 and height <= self.stack_height


class GroundedPredictor(Component):
    """Implements :class:`mlmd.components.ActionPredictor` by grounding the prompt."""

    name = "grounded"
    reads_pauses = False  # the prompt carries what the pauses showed; the demo's START and END do the rest

    def __init__(self, context: ComponentContext) -> None:
        self.table_z = float(context.cell.table.height)
        values = {key: default for key, (default, _) in SETTINGS.items()}
        for key, value in context.settings.items():
            where = f"stages.predictor.settings.{key}"
            if key not in SETTINGS:
                raise ConfigError(
                    context.cell.source, where, f"unknown setting; expected one of {', '.join(SETTINGS)}"
                )
            most = SETTINGS[key][1]
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < most:
                raise ConfigError(
                    context.cell.source, where, f"expected metres in [0, {most}), got {value!r}"
                )
            values[key] = float(value)
        self.tool_clearance = values["tool_clearance_m"]
        self.stack_height = values["stack_height_m"]

    def predict(self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo) -> ActionSequence:
        """The steps of ``prompt``'s task in ``scene``; StageError says what cannot be grounded."""
        tasks = {
            1: self._simple,
            2: self._rearrange,
            3: self._novel_noun,
            4: self._follow,
            5: self._same_shape,
            6: self._order_restore,
        }
        if prompt.task not in tasks:
            raise StageError(f"the grounded predictor knows tasks {sorted(tasks)}, not task {prompt.task}")
        steps = _Steps(scene, self.table_z, self.tool_clearance, self.stack_height)
        tasks[prompt.task](prompt, scene, observed, steps)
        return ActionSequence(prompt.task, tuple(steps.steps), self.name)

    # ----------------------------------------------------------------- tasks 1 and 3

    def _put_into(
        self, dragged: PromptSegment, base: PromptSegment, scene: DetectedScene, steps: _Steps
    ) -> None:
        expect_category(dragged, Category.DRAGGED, "dragged object")
        expect_category(base, Category.BASE, "base object")
        d = ground_segment(dragged, scene, "dragged object")
        b = ground_segment(base, scene, "base object")
        steps.into([d], b, scene.objects[b].class_name)

    def _simple(self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo, steps: _Steps) -> None:
        images = _count(prompt, object_images(prompt.segments), 2, "object images")
        self._put_into(images[0], images[1], scene, steps)

    def _novel_noun(
        self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo, steps: _Steps
    ) -> None:
        what, where = bind_nouns(prompt)
        self._put_into(what, where, scene, steps)

    # ----------------------------------------------------------------- task 2

    def _rearrange(self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo, steps: _Steps) -> None:
        arrangement = _count(prompt, scene_images(prompt.segments), 1, "scene images")[0]
        wanted = [o for o in arrangement.objects if o.category == Category.DRAGGED]
        if not wanted:
            raise StageError("rearrange: the scene image shows no dragged object to arrange")
        targets: dict[int, DetectedObject] = {}
        for obj in wanted:
            i = ground_object(obj, scene, f"{obj.class_name} of the scene image", exclude=targets.keys())
            targets[i] = obj
        spots = {
            i: Footprint.of(scene.objects[i]).placed(t.position[0], t.position[1], t.yaw)
            for i, t in targets.items()
        }
        for i, hull in spots.items():
            for k, o in enumerate(scene.objects):
                if o.category == Category.BASE and hulls_overlap(hull, steps.hull(k)):
                    raise StageError(
                        f"rearrange: the target spot of the {scene.objects[i].class_name} "
                        f"is under the {o.class_name}"
                    )
        pending = [
            i
            for i, t in targets.items()
            if math.dist(t.position[:2], scene.objects[i].position[:2]) > IN_PLACE_M
        ]

        def occupants(spot: int) -> list[int]:
            return [
                k
                for k, o in enumerate(scene.objects)
                if k != spot
                and o.category == Category.DRAGGED
                and hulls_overlap(steps.hull(k), spots[spot], SPOT_GAP_M)
            ]

        for _ in range(4 * len(scene.objects) + 4):  # every round places or frees one object
            if not pending:
                return
            free = [i for i in pending if not occupants(i)]
            if free:
                i = free[0]
                t = targets[i]
                steps.move(i, t.position[0], t.position[1], wrap(t.yaw), "arrangement position")
                pending.remove(i)
                continue
            # every pending spot is taken: move one taker off to a free spot
            i = pending[0]
            k = next((k for k in occupants(i) if k not in pending), occupants(i)[0])
            self._clear(k, steps, spots)
        raise StageError(
            "rearrange: the arrangement could not be reached (objects keep blocking each other's spots)"
        )

    def _clear(self, k: int, steps: _Steps, spots: dict[int, np.ndarray]) -> None:
        """Move object ``k`` to a free table spot, clear of everything and every target."""
        blocked = [steps.hull(j) for j in steps.at if j != k] + list(spots.values())
        now = steps.at[k]
        spot = free_spot(steps.scene.objects[k], (now.x, now.y), now.yaw, blocked)
        if spot is None:
            raise StageError(
                f"rearrange: no free spot on the table to move the {steps.scene.objects[k].class_name} to"
            )
        steps.move(k, spot[0], spot[1], now.yaw, "free spot")

    # ----------------------------------------------------------------- task 4

    def _follow(self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo, steps: _Steps) -> None:
        seg = _count(prompt, object_images(prompt.segments), 1, "object images")[0]
        expect_category(seg, Category.DRAGGED, "dragged object")
        d = ground_segment(seg, scene, "dragged object")
        cls = scene.objects[d].class_name
        frames = scene_images(prompt.segments)
        if not frames:
            raise StageError("follow motion: the prompt has no scene image of a position")
        start = [o for o in observed.start.objects if o.class_name == cls] if observed.key_frames else []
        last = np.asarray((start[0] if len(start) == 1 else scene.objects[d]).position[:2], float)
        for n, frame in enumerate(frames, 1):
            seen = [o for o in frame.objects if o.class_name == cls]
            if not seen:
                raise StageError(f"follow motion: scene image {n} does not show the {cls}")
            here = min(seen, key=lambda o: float(np.linalg.norm(np.asarray(o.position[:2]) - last)))
            hull = Footprint.of(scene.objects[d]).placed(here.position[0], here.position[1], here.yaw)
            for k, o in enumerate(scene.objects):
                if (
                    k != d
                    and hulls_overlap(hull, steps.hull(k))
                    and not (o.category == Category.BASE and _inside(hull, steps, k))
                ):
                    raise StageError(
                        f"follow motion: position {n} of the {cls} is taken by the {o.class_name}"
                    )
            steps.move(d, here.position[0], here.position[1], wrap(here.yaw), f"position {n}")
            last = np.asarray(here.position[:2], float)

    # ----------------------------------------------------------------- task 5

    def _same_shape(
        self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo, steps: _Steps
    ) -> None:
        seg = _count(prompt, object_images(prompt.segments), 1, "object images")[0]
        expect_category(seg, Category.BASE, "base object")
        b = ground_segment(seg, scene, "base object")
        shape = repeated_shape(scene, observed)
        parts = [
            i for i, o in enumerate(scene.objects) if o.class_name == shape and i not in steps.contents(b)
        ]
        steps.into(parts, b, scene.objects[b].class_name)

    # ----------------------------------------------------------------- task 6

    def _order_restore(
        self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo, steps: _Steps
    ) -> None:
        images = _count(prompt, object_images(prompt.segments), 3, "object images")
        expect_category(images[0], Category.DRAGGED, "dragged object")
        expect_category(images[1], Category.BASE, "first container")
        expect_category(images[2], Category.BASE, "second container")
        d = ground_segment(images[0], scene, "dragged object")
        a = ground_segment(images[1], scene, "first container")
        b = ground_segment(images[2], scene, "second container", exclude=(a,))
        obj = scene.objects[d]
        home = container_holding(obj.position[:2], scene.objects)
        if home is None:
            raise StageError(
                f"pick in order: the {obj.class_name} lies in no container now, so none can be restored"
            )
        for container, target in (
            (a, "first container"),
            (b, "second container"),
            (home, "initial container"),
        ):
            steps.into([d], container, target)


def _inside(hull: np.ndarray, steps: _Steps, container: int) -> bool:
    objects = steps.objects_now()
    return all(container_holding(p, [objects[container]]) is not None for p in hull)


def _count(prompt: Prompt, segments: list[PromptSegment], n: int, what: str) -> list[PromptSegment]:
    if len(segments) != n:
        raise StageError(f"task {prompt.task}'s prompt should hold {n} {what}, it holds {len(segments)}")
    return segments


def bind_nouns(prompt: Prompt) -> tuple[PromptSegment, PromptSegment]:
    """Task 3: bind each noun to the object image that follows it ("this is a {noun}{image}"),
    then resolve the instruction's two nouns ("put the {noun} into {noun}") to their images."""
    bound: dict[str, PromptSegment] = {}
    free: list[str] = []
    segments = prompt.segments
    for k, s in enumerate(segments):
        if s.kind != SegmentKind.NOUN:
            continue
        word = s.text.strip().lower()
        nxt = segments[k + 1] if k + 1 < len(segments) else None
        if nxt is not None and nxt.kind == SegmentKind.OBJECT_IMAGE:
            if word in bound:
                raise StageError(f"novel noun: the noun {s.text!r} is introduced twice")
            bound[word] = nxt
        else:
            free.append(word)
    if len(free) != 2:
        raise StageError(f"novel noun: the instruction should name two nouns, it names {len(free)}: {free}")
    unknown = [w for w in free if w not in bound]
    if unknown:
        raise StageError(f"novel noun: the noun {unknown[0]!r} is used but never introduced with an image")
    return bound[free[0]], bound[free[1]]


def repeated_shape(scene: DetectedScene, observed: ObservedDemo) -> str:
    """Task 5's shape: the dragged class the scene holds more than once; when several are,
    the one the demo moved."""
    counts: dict[str, int] = {}
    for o in scene.of_category(Category.DRAGGED):
        counts[o.class_name] = counts.get(o.class_name, 0) + 1
    repeated = sorted(c for c, n in counts.items() if n > 1)
    if len(repeated) == 1:
        return repeated[0]
    if observed.key_frames and len(repeated) > 1:
        moved = {
            o.class_name
            for o in observed.start.objects
            if o.category == Category.DRAGGED
            and all(
                math.dist(o.position[:2], e.position[:2]) > 0.015
                for e in observed.end.objects
                if e.class_name == o.class_name
            )
        }
        chosen = sorted(set(repeated) & moved)
        if len(chosen) == 1:
            return chosen[0]
    raise StageError(
        "same shape: the scene should hold one shape more than once; "
        f"shapes it holds more than once: {repeated or 'none'}"
    )
