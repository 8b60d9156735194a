"""Scene layouts of the six tasks (paper 3.1) with their distractors, and what success means.

A layout is the demo's initial scene, the transfers the demonstrator makes, and the goals
a job's robot must reach. Distractors: task 1 and 3 may show the other container and a
spare object; task 2's current scene has an object sitting on a target spot; task 4 has a
second object that stays still; task 5 has objects of other shapes; task 6 has unused
containers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mlmd.model import TASKS

from .scene import (
    CONTAINER_CLASSES,
    DRAGGED_CLASSES,
    PlacedObject,
    Placer,
    new_object,
    place_inside,
)

#: How close (m) an object's centre must come to a demonstrated position to count as there.
POSITION_TOLERANCE = 0.02

NOVEL_NOUNS = (
    "dax",
    "blicket",
    "wug",
    "zup",
    "fep",
    "toma",
    "gazzer",
    "kiki",
    "bouba",
    "modi",
    "pilk",
    "zorb",
)


@dataclass(frozen=True)
class Transfer:
    """One carry of the demo: ``object_id`` to ``target`` (its pose after the place).
    ``container_id`` is the container it lands in, if any; ``pause`` makes the hand let go
    and step back for a moment so the camera sees the object there (task 4)."""

    object_id: int
    target: PlacedObject
    container_id: int | None = None
    pause: bool = False


@dataclass(frozen=True)
class Goal:
    """What must hold at the end of a job. ``kind``: ``inside`` (every outline vertex in
    the floor of container ``target_id``), ``at`` (centre within ``tolerance`` of
    ``position``), ``stays`` (centre within ``tolerance`` of where it was), ``not_inside``
    (not in container ``target_id``), ``clear`` (centre at least ``tolerance`` from
    ``position``: a spot that must be freed), ``visit`` (put down inside container
    ``target_id`` on the way, visits in the order of the goals: task 6)."""

    object_id: int
    kind: str
    target_id: int | None = None
    position: tuple[float, float] | None = None
    tolerance: float = 0.0


@dataclass(frozen=True)
class TaskLayout:
    task: int
    objects: tuple[PlacedObject, ...]
    transfers: tuple[Transfer, ...]
    nouns: tuple[str, ...] = ()
    container_order: tuple[int, ...] = ()
    occupant: PlacedObject | None = None

    def by_id(self, ident: int) -> PlacedObject:
        return next(o for o in self.objects if o.id == ident)


def _classes(rng: np.random.Generator, n: int, exclude: tuple[str, ...] = ()) -> list[str]:
    pool = [c for c in DRAGGED_CLASSES if c not in exclude]
    return [str(c) for c in rng.choice(pool, size=n, replace=False)]


def make_layout(task: int, rng: np.random.Generator) -> TaskLayout:
    """A random layout of ``task`` (1-6), placed without overlap within the robot's reach."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
    builders = {1: _simple, 2: _rearrange, 3: _novel, 4: _follow, 5: _same_shape, 6: _order_restore}
    for _ in range(20):  # a crowded draw can fail to fit; draw again
        try:
            return builders[task](rng)
        except RuntimeError:
            continue
    raise RuntimeError(f"could not lay out task {task}")


def _simple(rng: np.random.Generator, task: int = 1) -> TaskLayout:
    placer = Placer(rng)
    target_class = str(rng.choice(CONTAINER_CLASSES))
    container = placer.place(new_object(rng, target_class, 0))
    objects = [container]
    if rng.random() < 0.5:
        other = next(c for c in CONTAINER_CLASSES if c != target_class)
        objects.append(placer.place(new_object(rng, other, len(objects))))
    dragged_class, spare_class = _classes(rng, 2)
    dragged = placer.place(new_object(rng, dragged_class, len(objects)))
    objects.append(dragged)
    if rng.random() < 0.5:
        objects.append(placer.place(new_object(rng, spare_class, len(objects))))
    target = place_inside(rng, dragged, container)
    nouns = tuple(str(n) for n in rng.choice(NOVEL_NOUNS, size=2, replace=False)) if task == 3 else ()
    return TaskLayout(task, tuple(objects), (Transfer(dragged.id, target, container.id),), nouns=nouns)


def _novel(rng: np.random.Generator) -> TaskLayout:
    return _simple(rng, task=3)


def _rearrange(rng: np.random.Generator) -> TaskLayout:
    placer = Placer(rng)
    n = int(rng.integers(2, 4))
    classes = _classes(rng, n + 1)
    objects = [placer.place(new_object(rng, c, i)) for i, c in enumerate(classes[:n])]
    transfers = tuple(Transfer(o.id, placer.spot(o)) for o in objects)
    # In the job's scene another object sits on the first target spot (moved away first).
    first = transfers[0].target
    occupant = new_object(rng, classes[n], n)
    occupant = occupant.moved(
        first.x + rng.uniform(-0.005, 0.005), first.y + rng.uniform(-0.005, 0.005), float(rng.uniform(-3, 3))
    )
    return TaskLayout(2, tuple(objects), transfers, occupant=occupant)


def _follow(rng: np.random.Generator) -> TaskLayout:
    placer = Placer(rng)
    moving_class, still_class = _classes(rng, 2)
    moving = placer.place(new_object(rng, moving_class, 0))
    still = placer.place(new_object(rng, still_class, 1))
    n = int(rng.integers(2, 4))
    transfers = tuple(Transfer(moving.id, placer.spot(moving), pause=True) for _ in range(n))
    return TaskLayout(4, (moving, still), transfers)


def _same_shape(rng: np.random.Generator) -> TaskLayout:
    placer = Placer(rng)
    container = placer.place(new_object(rng, str(rng.choice(CONTAINER_CLASSES)), 0))
    same = _classes(rng, 1)[0]
    n_same = int(rng.integers(2, 4))
    others = _classes(rng, int(rng.integers(1, 3)), exclude=(same,))
    objects = [container]
    for c in [same] * n_same + others:
        objects.append(placer.place(new_object(rng, c, len(objects))))
    placed: list[PlacedObject] = []
    transfers = []
    for o in objects[1 : 1 + n_same]:
        target = place_inside(rng, o, container, placed)
        placed.append(target)
        transfers.append(Transfer(o.id, target, container.id))
    return TaskLayout(5, tuple(objects), tuple(transfers))


def _order_restore(rng: np.random.Generator) -> TaskLayout:
    placer = Placer(rng)
    # the two stops are of different colours so their order can be told apart
    first, second = (str(c) for c in rng.permutation(CONTAINER_CLASSES))
    classes = [str(rng.choice(CONTAINER_CLASSES)), first, second]
    classes.append(str(rng.choice(CONTAINER_CLASSES)))  # an unused container
    containers = [placer.place(new_object(rng, c, i), max_tries=4000) for i, c in enumerate(classes)]
    dragged = new_object(rng, _classes(rng, 1)[0], len(containers))
    dragged = place_inside(rng, dragged, containers[0])
    order = (containers[1].id, containers[2].id, containers[0].id)
    # The operator lets go and holds still at each stop (as in task 4), so that the camera
    # sees which container the object is in: that is how the order is read from the demo.
    transfers = tuple(
        Transfer(dragged.id, place_inside(rng, dragged, containers[c]), containers[c].id, pause=True)
        for c in order
    )
    return TaskLayout(6, (*containers, dragged), transfers, container_order=order)


# --------------------------------------------------------------------------- the job's scene


def current_scene(layout: TaskLayout, rng: np.random.Generator, moved: bool) -> tuple[PlacedObject, ...]:
    """The scene the robot acts on: the demo's initial objects, re-placed at random when
    ``moved`` (what sits in a container moves with it), plus task 2's occupant.

    Demonstrated positions (task 2's targets, task 4's waypoints) stay free of other objects.
    """
    objects = list(layout.objects)
    if moved:
        objects = _replace_all(layout, rng)
    if layout.occupant is not None:
        objects.append(layout.occupant)
    return tuple(objects)


def _replace_all(layout: TaskLayout, rng: np.random.Generator) -> list[PlacedObject]:
    for _ in range(20):
        placer = Placer(rng)
        if layout.occupant is not None:
            placer.block(layout.occupant.outline())
        for t in layout.transfers:
            if t.container_id is None:
                placer.block(t.target.outline())
        try:
            out: dict[int, PlacedObject] = {}
            contained = [o for o in layout.objects if o.z > 0]
            for o in sorted(layout.objects, key=lambda o: not o.is_container):
                if o.z > 0:
                    continue
                out[o.id] = placer.place(o)
            for o in contained:
                host = _host(layout, o)
                out[o.id] = place_inside(rng, o, out[host.id])
            return [out[o.id] for o in layout.objects]
        except RuntimeError:
            continue
    return list(layout.objects)


def _host(layout: TaskLayout, obj: PlacedObject) -> PlacedObject:
    from .scene import is_inside

    for c in layout.objects:
        if c.is_container and is_inside(obj, c):
            return c
    raise RuntimeError(f"object {obj.id} is raised but in no container")


def goals(layout: TaskLayout, scene: tuple[PlacedObject, ...]) -> tuple[Goal, ...]:
    """What success means for a job acting on ``scene`` (paper 4.4)."""
    t = layout.task
    if t in (1, 3, 5):
        out = [Goal(tr.object_id, "inside", tr.container_id) for tr in layout.transfers]
        moved = {tr.object_id for tr in layout.transfers}
        container = layout.transfers[0].container_id
        out += [
            Goal(o.id, "not_inside", container)
            for o in scene
            if not o.is_container and o.id not in moved and t == 5
        ]
        return tuple(out)
    if t == 2:
        out = [
            Goal(tr.object_id, "at", position=(tr.target.x, tr.target.y), tolerance=POSITION_TOLERANCE)
            for tr in layout.transfers
        ]
        if layout.occupant is not None:
            spot = layout.transfers[0].target
            clearance = spot.radius() + layout.occupant.radius()
            out.append(Goal(layout.occupant.id, "clear", position=(spot.x, spot.y), tolerance=clearance))
        return tuple(out)
    if t == 4:
        last = layout.transfers[-1].target
        still = next(o for o in scene if o.id != last.id)
        return (
            Goal(last.id, "at", position=(last.x, last.y), tolerance=POSITION_TOLERANCE),
            Goal(still.id, "stays", position=(still.x, still.y), tolerance=0.01),
        )
    dragged = layout.transfers[-1].object_id
    visits = tuple(Goal(dragged, "visit", c) for c in layout.container_order[:-1])
    return (*visits, Goal(dragged, "inside", layout.container_order[-1]))
