"""The grounded predictor on scenes built from the synthetic cell's ground truth (no rendering).

A job is drawn with the synthetic cell's layouts (the demo's objects and transfers, the
current scene, its goals); its detections are built from the truth (crops
are patches of each object's colour), the observed demo's key frames from the transfers,
and the prompt by the real task template. The steps are then played back kinematically
(the part follows the cup, lands on what is under it) and judged by the synthetic goals.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mlmd.components import ComponentContext
from mlmd.config import ConfigError, load_cell_config, shipped_config
from mlmd.model import (
    Category,
    Demo,
    DetectedObject,
    DetectedScene,
    JobRequest,
    KeyFrame,
    KeyFrameKind,
    ObservedDemo,
    SceneCapture,
)
from mlmd.shapes import shape_of

CELL = load_cell_config(shipped_config())


# --------------------------------------------------------------------------- helpers


def crop_of(colour, seed: int, size: int = 24) -> np.ndarray:
    """A crop like a detector's: the object's colour in the middle on table grey, with noise."""
    rng = np.random.default_rng(seed)
    img = np.full((size, size, 3), 150.0)
    m = size // 5
    img[m:-m, m:-m] = np.asarray(colour) * 255.0
    img += rng.normal(0.0, 3.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def detection(o, on_table_plane: bool = False, crop_seed: int = 0) -> DetectedObject:
    """A PlacedObject as a detector reports it: top-face centre, height (0 for base objects
    and in demo frames, which have no depth), scaled footprint size, yaw, crop."""
    import cv2

    base = o.is_container
    (_, _), (w, h), _ = cv2.minAreaRect(o.outline().astype(np.float32))
    z = CELL.table.height + (0.0 if (base or on_table_plane) else o.top)
    return DetectedObject(
        class_name=o.class_name,
        category=Category.BASE if base else Category.DRAGGED,
        score=0.99,
        box=(0.0, 0.0, 10.0, 10.0),
        pixel_centre=(5.0, 5.0),
        position=(o.x, o.y, z),
        height=0.0 if (base or on_table_plane) else o.height,
        size=(float(max(w, h)), float(min(w, h))),
        yaw=o.yaw,
        crop=crop_of(o.colour, o.id * 7 + crop_seed),
    )


def scene_of(objects) -> DetectedScene:
    k = CELL.camera.intrinsics.intrinsics()
    capture = SceneCapture(
        np.zeros((k.height, k.width, 3), np.uint8),
        np.zeros((k.height, k.width), np.uint16),
        k,
        CELL.camera.pose.pose(),
    )
    return DetectedScene(capture, tuple(detection(o) for o in objects))


def observed_of(layout) -> ObservedDemo:
    """Key frames from the layout's transfers: START, a PAUSE after every carry but the
    last (the demonstrator lets go between carries), END."""
    state = {o.id: o for o in layout.objects}

    def frame(i: int, kind: KeyFrameKind) -> KeyFrame:
        objects = tuple(detection(o, on_table_plane=True, crop_seed=1) for o in state.values())
        return KeyFrame(i, float(i), kind, np.zeros((8, 8, 3), np.uint8), objects)

    frames = [frame(0, KeyFrameKind.START)]
    for n, t in enumerate(layout.transfers, 1):
        state[t.object_id] = t.target
        frames.append(frame(n, KeyFrameKind.PAUSE if n < len(layout.transfers) else KeyFrameKind.END))
    demo = Demo(video=Path("demo.mp4"), fps=30.0, frame_count=100, width=640, height=640)
    return ObservedDemo(demo, tuple(frames))


@dataclass
class Case:
    """One drawn job: its layout, current scene (placed objects), detections, demo, prompt, goals."""

    task: int
    seed: int
    layout: object
    objects: tuple
    scene: DetectedScene
    observed: ObservedDemo
    prompt: object
    goals: tuple


@functools.lru_cache(maxsize=64)
def make_case(task: int, seed: int, moved: bool | None = None) -> Case:
    from mlmd_plugins.synthetic.layouts import current_scene, goals, make_layout
    from mlmd_plugins.tasks.templates import ALL_TASKS

    rng = np.random.default_rng([seed, task, 99])
    layout = make_layout(task, rng)
    objects = current_scene(layout, rng, bool(rng.random() < 0.5) if moved is None else moved)
    scene = scene_of(objects)
    observed = observed_of(layout)
    template = next(t for t in ALL_TASKS if t.task == task)()
    request = JobRequest(f"t{task}-{seed}", Path("."), nouns=layout.nouns)
    prompt = template.fill(observed, scene, request)
    return Case(task, seed, layout, objects, scene, observed, prompt, goals(layout, objects))


def grounded(**settings):
    from mlmd_plugins.predictors.grounded import GroundedPredictor

    return GroundedPredictor(ComponentContext(CELL, settings, Path("."), "grounded"))


def play(case: Case, steps):
    """Play the steps back like the simulated cup: a step picks the part whose outline holds
    the pick point (none: nothing moves), the part turns by place yaw - pick yaw and lands
    on what is under its centre. Returns (final poses by id, releases in order)."""
    from mlmd_plugins.synthetic.scene import CONTAINER_FLOOR, inside

    parts = {o.id: o for o in case.objects}
    ids = [o.id for o in case.objects]
    releases = []
    for step in steps:
        px, py, _ = step.pick.position
        held = next(
            (i for i, o in parts.items() if not o.is_container and inside(np.array([[px, py]]), o.outline())),
            None,
        )
        if held is None:
            continue
        o = parts[held]
        turn = step.place.yaw() - step.pick.yaw()
        c, s = math.cos(turn), math.sin(turn)
        dx, dy = o.x - px, o.y - py  # the part keeps its offset from the cup
        x = step.place.position[0] + c * dx - s * dy
        y = step.place.position[1] + s * dx + c * dy
        host = [
            c_ for c_ in parts.values() if c_.is_container and inside(np.array([[x, y]]), c_.inner_outline())
        ]
        parts[held] = o.moved(x, y, o.yaw + turn, CONTAINER_FLOOR if host else 0.0)
        releases.append((held, (x, y, o.yaw + turn)))
    final = {i: (parts[i].x, parts[i].y, parts[i].yaw) for i in ids}
    return final, releases


def judge(case: Case, steps) -> bool:
    """The synthetic ground truth's success for these steps."""
    from mlmd_plugins.synthetic.truth import succeeded

    objects = {o.id: o for o in case.objects}
    view = SimpleNamespace(by_id=lambda i: SimpleNamespace(placed=lambda: objects[i]))
    truth = SimpleNamespace(goals=case.goals, current_scene=view, scene_moved=False)  # the strict judgement
    final, releases = play(case, steps)
    return succeeded(truth, final, releases)


# --------------------------------------------------------------------------- tests


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("moved", [False, True])
def test_each_task_reaches_its_goal(task: int, moved: bool) -> None:
    predictor = grounded()
    for seed in range(12):
        case = make_case(task, seed, moved)
        actions = predictor.predict(case.prompt, case.scene, case.observed)
        assert actions.task == task and actions.predictor == "grounded"
        assert actions.steps, f"task {task} seed {seed}: no steps"
        assert judge(case, actions.steps), f"task {task} seed {seed} moved={moved}: goal not met"


def test_steps_follow_the_planner_conventions() -> None:
    case = make_case(1, 3, moved=True)
    (step,) = grounded().predict(case.prompt, case.scene, case.observed).steps
    obj = case.scene.objects[step.object_index]
    box = next(o for o in case.scene.objects if o.category == Category.BASE and o.class_name in step.target)
    assert step.object_class == obj.class_name
    # the pick is the object's top-face centre, the pose's yaw is the object's
    assert np.allclose(step.pick.position, obj.position)
    assert step.pick.yaw() == pytest.approx(obj.yaw, abs=1e-9)
    # the place: the container's floor + the object's height + 2 mm
    floor = box.position[2] + shape_of(box.class_name).floor
    assert step.place.position[2] == pytest.approx(floor + obj.height + 0.002, abs=1e-9)


def test_same_shape_parts_are_stacked_at_the_container_centre_unturned() -> None:
    for seed in range(4):
        case = make_case(5, seed, True)
        steps = grounded().predict(case.prompt, case.scene, case.observed).steps
        assert len(steps) >= 2
        box = case.scene.objects[
            next(i for i, o in enumerate(case.scene.objects) if o.class_name in steps[0].target)
        ]
        top = box.position[2] + shape_of(box.class_name).floor
        for step in steps:
            # every part's centre on the container's, each one on the last one's top face
            assert math.dist(step.place.position[:2], box.position[:2]) < 1e-9, f"seed {seed}"
            height = case.scene.objects[step.object_index].height
            assert step.place.position[2] == pytest.approx(top + height + 0.002, abs=1e-9)
            top += height
            # at the centre every yaw fits: no part is turned (a turn swings its detection error)
            assert step.place.yaw() == pytest.approx(step.pick.yaw(), abs=1e-9), f"seed {seed}"
        final, _ = play(case, steps)
        for step in steps:
            x, y, _ = final[case.objects[step.object_index].id]
            assert math.dist((x, y), box.position[:2]) < 1e-9


def _assert_side_by_side(predictor, seeds) -> None:
    from mlmd_plugins.synthetic.scene import hulls_overlap

    for seed in seeds:
        case = make_case(5, seed, True)
        steps = predictor.predict(case.prompt, case.scene, case.observed).steps
        assert len(steps) >= 2
        final, _ = play(case, steps)
        ids = {case.objects[s.object_index].id for s in steps}
        placed = [o.moved(*final[o.id]) for o in case.objects if o.id in ids]
        for a in range(len(placed)):
            for b in range(a + 1, len(placed)):
                assert not hulls_overlap(placed[a].outline(), placed[b].outline(), 0.0), f"seed {seed}"


def test_same_shape_parts_lie_side_by_side_when_stacking_is_off() -> None:
    _assert_side_by_side(grounded(stack_height_m=0), range(4))


def test_a_stack_that_would_rise_too_high_is_laid_side_by_side() -> None:
    def stack_height(seed: int) -> float:
        case = make_case(5, seed, True)
        steps = grounded().predict(case.prompt, case.scene, case.observed).steps
        return sum(case.scene.objects[s.object_index].height for s in steps)

    heights = {seed: stack_height(seed) for seed in range(12)}
    tall = [seed for seed, h in heights.items() if h > 0.06]
    low = [seed for seed, h in heights.items() if h <= 0.06]
    assert tall and low, heights
    _assert_side_by_side(grounded(stack_height_m=0.06), tall)
    case = make_case(5, low[0], True)
    steps = grounded(stack_height_m=0.06).predict(case.prompt, case.scene, case.observed).steps
    assert all(s.place.position[:2] == steps[0].place.position[:2] for s in steps)


@pytest.mark.parametrize(
    ("settings", "named"),
    [
        ({"stack_hight_m": 0.05}, "stack_height_m"),
        ({"stack_height_m": -0.1}, "[0, 0.3)"),
        ({"tool_clearance_m": True}, "got True"),
    ],
)
def test_predictor_settings_are_checked(settings, named) -> None:
    with pytest.raises(ConfigError) as err:
        grounded(**settings)
    assert named in str(err.value) and next(iter(settings)) in str(err.value)


def test_rearrange_moves_the_occupant_first_to_a_free_spot() -> None:
    case = make_case(2, 4, moved=False)
    steps = grounded().predict(case.prompt, case.scene, case.observed).steps
    occupant = case.layout.occupant
    ids = [case.objects[s.object_index].id for s in steps]
    spot = case.layout.transfers[0].target
    # the occupant leaves before the object whose spot it sits on arrives
    assert ids.index(occupant.id) < ids.index(spot.id)
    first = steps[ids.index(occupant.id)]
    assert first.target == "free spot"
    x, y, _ = first.place.position
    assert 0.25 <= x <= 0.55 and abs(y) <= 0.25
    assert math.hypot(x - spot.x, y - spot.y) > spot.radius() + occupant.radius()


def test_follow_motion_visits_every_position_in_order() -> None:
    case = make_case(4, 2)
    steps = grounded().predict(case.prompt, case.scene, case.observed).steps
    transfers = case.layout.transfers
    assert len(steps) == len(transfers)
    for step, t in zip(steps, transfers, strict=True):
        assert step.place.position[:2] == pytest.approx((t.target.x, t.target.y), abs=1e-9)
    # each step picks the part where the one before put it
    for a, b in itertools.pairwise(steps):
        assert b.pick.position[:2] == pytest.approx(a.place.position[:2], abs=1e-9)
    assert len({s.object_index for s in steps}) == 1


def test_pick_in_order_visits_both_containers_then_comes_home() -> None:
    case = make_case(6, 5, moved=True)
    steps = grounded().predict(case.prompt, case.scene, case.observed).steps
    assert [s.target for s in steps] == ["first container", "second container", "initial container"]
    order = case.layout.container_order
    by_id = {o.id: o for o in case.objects}
    from mlmd_plugins.synthetic.scene import inside

    for step, cid in zip(steps, order, strict=True):
        assert inside(np.array([step.place.position[:2]]), by_id[cid].inner_outline())


def test_novel_nouns_bind_to_their_images_in_any_order() -> None:
    from mlmd_plugins.predictors.grounded import bind_nouns

    from mlmd.model import Prompt

    case = make_case(3, 1)
    segs = list(case.prompt.segments)
    nouns = [i for i, s in enumerate(segs) if s.kind == "noun"]
    # swap the instruction's two nouns: "put the {B} into {A}" means the other way round
    a, b = nouns[2], nouns[3]
    segs[a], segs[b] = segs[b], segs[a]
    what, where = bind_nouns(Prompt(3, case.prompt.template, tuple(segs)))
    assert what.category == Category.BASE and where.category == Category.DRAGGED
    what, where = bind_nouns(case.prompt)
    assert what.category == Category.DRAGGED and where.category == Category.BASE


def test_an_unknown_noun_is_refused() -> None:
    from mlmd.components import StageError
    from mlmd.model import Prompt, PromptSegment, SegmentKind

    case = make_case(3, 1)
    segs = list(case.prompt.segments)
    last_noun = max(i for i, s in enumerate(segs) if s.kind == SegmentKind.NOUN)
    segs[last_noun] = PromptSegment(SegmentKind.NOUN, "zorblax")
    with pytest.raises(StageError, match="zorblax"):
        grounded().predict(Prompt(3, case.prompt.template, tuple(segs)), case.scene, case.observed)


def test_a_scene_without_the_prompted_object_is_refused() -> None:
    from mlmd.components import StageError

    case = make_case(1, 2)
    dragged = case.prompt.segments[1].object
    kept = tuple(o for o in case.scene.objects if o.class_name != dragged.class_name)
    with pytest.raises(StageError, match=f"no {dragged.class_name}"):
        grounded().predict(case.prompt, replace(case.scene, objects=kept), case.observed)


def test_free_spot_is_the_nearest_grid_point_that_fits_however_far_it_lies() -> None:
    from mlmd_plugins.predictors.geometry import (
        FREE_X,
        FREE_Y,
        GRID_M,
        TABLE_CLEARANCE_M,
        Footprint,
        free_spot,
        grid_points,
        hulls_overlap,
    )

    xs, ys = np.arange(0.25, 0.3, GRID_M), np.arange(-0.1, 0.0, GRID_M)
    assert grid_points(xs, ys).tolist() == [[x, y] for x in xs for y in ys]
    part = make_case(2, 4, moved=False).scene.objects[0]
    hull = Footprint.of(part).placed(0.0, 0.0, 0.3)
    (x0, x1), (y0, y1) = FREE_X, FREE_Y
    grid = grid_points(np.arange(x0, x1 + 1e-9, GRID_M), np.arange(y0, y1 + 1e-9, GRID_M))

    def brute(near, blocked):
        """Every grid point tested, the nearest that fits."""
        best = None
        for x, y in grid:
            h = hull + np.array([x, y])
            (lx, ly), (hx, hy) = h.min(axis=0), h.max(axis=0)
            inside = lx >= x0 and hx <= x1 and ly >= y0 and hy <= y1
            if inside and not any(hulls_overlap(h, b, TABLE_CLEARANCE_M) for b in blocked):
                d = math.hypot(x - near[0], y - near[1])
                if best is None or d < best[0] - 1e-12:
                    best = (d, (float(x), float(y)))
        return None if best is None else best[1]

    rng = np.random.default_rng(3)
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    # a wide block on the spot asked for: the nearest free spot is hundreds of points away
    cases = [((0.4, 0.0), [square * 0.06 + (0.4, 0.0)])]
    for _ in range(4):
        blocked = [square * rng.uniform(0.01, 0.04) + rng.uniform((x0, y0), (x1, y1)) for _ in range(5)]
        cases.append((tuple(rng.uniform((x0, y0), (x1, y1))), blocked))
    for near, blocked in cases:
        assert free_spot(part, near, 0.3, blocked) == pytest.approx(brute(near, blocked), abs=1e-9)
    # the whole table blocked: no spot
    everything = [np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])]
    assert free_spot(part, (0.4, 0.0), 0.3, everything) is None
