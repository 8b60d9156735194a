"""Task layouts, their distractors, the demo timelines and the success predicate (issue 3)."""

from __future__ import annotations

import numpy as np
import pytest
from mlmd_plugins.synthetic.demo import plan_demo
from mlmd_plugins.synthetic.hand import sample_demonstrator
from mlmd_plugins.synthetic.layouts import current_scene, goals, make_layout
from mlmd_plugins.synthetic.scene import (
    CONTAINER_REACH_X,
    CONTAINER_REACH_Y,
    REACH_X,
    REACH_Y,
    hulls_overlap,
    is_inside,
)

SEEDS = range(6)


def _footprints_ok(objects) -> None:
    loose = [o for o in objects if o.z == 0]
    for o in loose:
        out = o.outline()
        rx, ry = (CONTAINER_REACH_X, CONTAINER_REACH_Y) if o.is_container else (REACH_X, REACH_Y)
        assert rx[0] - 1e-9 <= out[:, 0].min() and out[:, 0].max() <= rx[1] + 1e-9
        assert ry[0] - 1e-9 <= out[:, 1].min() and out[:, 1].max() <= ry[1] + 1e-9
    for i, a in enumerate(loose):
        for b in loose[i + 1 :]:
            assert not hulls_overlap(a.outline(), b.outline()), (a.class_name, b.class_name)


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("seed", SEEDS)
def test_layouts_fit_in_reach_without_overlap(task, seed):
    rng = np.random.default_rng(seed)
    layout = make_layout(task, rng)
    _footprints_ok(layout.objects)
    _footprints_ok(current_scene(layout, rng, moved=True))
    for o in layout.objects:
        if o.z > 0:
            assert any(c.is_container and is_inside(o, c) for c in layout.objects)


@pytest.mark.parametrize("seed", SEEDS)
def test_task_distractors(seed):
    rng = np.random.default_rng(seed)
    # task 2: in the job's scene an object sits on the first target spot
    t2 = make_layout(2, rng)
    spot = t2.transfers[0].target
    scene = current_scene(t2, rng, moved=False)
    occupant = t2.occupant
    assert occupant is not None and occupant in scene
    assert np.hypot(occupant.x - spot.x, occupant.y - spot.y) < 0.01
    # task 4: a second object that never moves
    t4 = make_layout(4, rng)
    assert len(t4.objects) == 2 and {t.object_id for t in t4.transfers} == {t4.objects[0].id}
    assert len(t4.transfers) >= 2 and all(t.pause for t in t4.transfers)
    # task 5: objects of other shapes besides the same-shape ones moved
    t5 = make_layout(5, rng)
    moved = {t5.by_id(t.object_id).class_name for t in t5.transfers}
    assert len(moved) == 1 and len(t5.transfers) >= 2
    dragged = [o for o in t5.objects if not o.is_container]
    assert any(o.class_name not in moved for o in dragged)
    # task 6: the object starts in a container, visits two others in order, comes back; one unused
    t6 = make_layout(6, rng)
    containers = [o for o in t6.objects if o.is_container]
    item = next(o for o in t6.objects if not o.is_container)
    start = next(c for c in containers if is_inside(item, c))
    assert t6.container_order[-1] == start.id and len(t6.container_order) == 3
    assert len(set(t6.container_order)) == 3
    assert len(containers) > len(set(t6.container_order))
    assert [t.container_id for t in t6.transfers] == list(t6.container_order)


def test_task3_has_two_nouns_and_task1_none():
    assert len(make_layout(3, np.random.default_rng(0)).nouns) == 2
    assert make_layout(1, np.random.default_rng(0)).nouns == ()


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5, 6])
def test_demo_timeline(task):
    rng = np.random.default_rng(task)
    layout = make_layout(task, rng)
    who = sample_demonstrator(rng, (0.4, 0.0))
    script = plan_demo(layout, rng, who)
    assert 2.0 <= script.duration <= 10.0 + 1e-9
    assert len(script.carries) == len(layout.transfers)
    _, hand = script.objects_at(0.0)
    assert hand is None or np.hypot(hand.grasp[0] - 0.4, hand.grasp[1]) > 0.35  # starts out of view
    for carry in script.carries:
        assert carry.start < carry.pick < carry.place < carry.end
        mid = (carry.pick + carry.place) / 2
        objects, hand = script.objects_at(mid)
        held = next(o for o in objects if o.id == carry.object_id)
        assert hand is not None and hand.grip > 0.99
        assert held.z > 0.05  # lifted while carried
        after, _ = script.objects_at(carry.place + 1e-6)
        placed = next(o for o in after if o.id == carry.object_id)
        assert (placed.x, placed.y, placed.z) == pytest.approx(
            (carry.target.x, carry.target.y, carry.target.z)
        )
    pauses = [c.pause for c in script.carries if c.pause is not None]
    assert len(pauses) == (len(layout.transfers) if task in (4, 6) else 0)  # both hold still at each stop


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5, 6])
def test_goals_hold_after_the_demonstrated_moves_and_fail_before(task):
    """Applying the demo's transfers to the (unmoved) scene reaches every goal; the
    initial scene reaches not all of them."""
    from mlmd_plugins.synthetic.job import scene_truth
    from mlmd_plugins.synthetic.render import Frame
    from mlmd_plugins.synthetic.truth import goal_met

    rng = np.random.default_rng(10 + task)
    layout = make_layout(task, rng)
    scene = current_scene(layout, rng, moved=False)
    blank = Frame(
        np.zeros((640, 640, 3), np.uint8), np.zeros((640, 640), np.float32), np.zeros((640, 640), np.int16)
    )
    from mlmd_plugins.synthetic.camera import CameraModel

    from mlmd.model import CameraIntrinsics, Pose

    camera = CameraModel(
        CameraIntrinsics(640, 640, 466, 466, 320, 320), Pose((0.4, 0, 0.45), (0, 0.7071, -0.7071, 0))
    )
    truth_scene = scene_truth(scene, blank, camera, None, lambda n: "dragged")  # type: ignore[arg-type]
    final = {}
    for t in layout.transfers:
        final[t.object_id] = (t.target.x, t.target.y, t.target.yaw)
    if layout.occupant is not None:  # move the occupant off the spot, far away
        final[layout.occupant.id] = (0.3, -0.24, 0.0)
    gs = [g for g in goals(layout, scene) if g.kind != "visit"]
    assert gs
    assert all(goal_met(g, truth_scene, final) for g in gs)
    if task != 6:  # task 6 ends where it starts: its order is checked by visits (test_synthetic_job)
        assert not all(goal_met(g, truth_scene, {}) for g in gs)
