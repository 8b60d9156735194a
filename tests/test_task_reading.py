from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mlmd_plugins.tasks.reading import (
    AMBIGUITY_MARGIN,
    container_holding,
    ground,
    moved_between,
)

from mlmd.appearance import LOOK_ALIKE, similarity
from mlmd.components import NeedsOperator, StageError
from mlmd.model import Category, DetectedObject, DetectedScene, KeyFrame, KeyFrameKind, Pose, SceneCapture


def _obj(cls: str, x: float, y: float, shade: int = 200) -> DetectedObject:
    category = Category.BASE if cls.endswith("container") else Category.DRAGGED
    crop = np.full((16, 16, 3), shade, np.uint8)
    return DetectedObject(
        cls, category, 0.9, (0, 0, 16, 16), (8, 8), (x, y, 0.02), 0.02, (0.03, 0.03), 0.0, crop
    )


def _scene(*objects: DetectedObject) -> DetectedScene:
    return DetectedScene(
        SceneCapture(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint16), None, Pose((0, 0, 0))),
        objects,
    )


def _frame(*objects: DetectedObject) -> KeyFrame:
    return KeyFrame(0, 0.0, KeyFrameKind.START, np.zeros((4, 4, 3), np.uint8), objects)


def test_moved_objects_are_paired_by_class_and_nearest() -> None:
    start = _frame(_obj("round", 0.30, 0.00), _obj("round", 0.40, 0.10), _obj("square", 0.5, 0.0))
    end = _frame(_obj("round", 0.30, 0.00), _obj("round", 0.45, -0.10), _obj("square", 0.5, 0.005))
    moved = moved_between(start, end)
    assert len(moved) == 1
    assert moved[0].before.position[:2] == (0.40, 0.10)
    assert moved[0].after.position[:2] == (0.45, -0.10)


def test_container_holding_uses_the_inner_outline() -> None:
    box = _obj("white_container", 0.40, 0.0)
    assert container_holding(_obj("round", 0.42, 0.02), [box]) is box
    assert container_holding(_obj("round", 0.40, 0.06), [box]) is None  # over the wall, not in


def test_grounding_by_appearance_then_by_place_then_asks() -> None:
    scene = _scene(_obj("round", 0.3, 0.0, shade=40), _obj("round", 0.5, 0.0, shade=220))
    assert ground(_obj("round", 0.5, 0.0, shade=40), scene, "dragged object") == 0  # the look decides
    twins = _scene(_obj("white_container", 0.3, 0.1), _obj("white_container", 0.5, -0.1))
    assert ground(_obj("white_container", 0.49, -0.1), twins, "base object") == 1  # the place decides
    with pytest.raises(NeedsOperator, match="equally well"):
        ground(_obj("white_container", 0.40, 0.0), twins, "base object")
    with pytest.raises(StageError, match="is not in the scene"):
        ground(_obj("hexagon", 0.4, 0.0), twins, "dragged object")


def test_a_look_alike_where_the_demo_showed_it_beats_a_slightly_better_look() -> None:
    # dim demo, bright scene: three white containers score a few hundredths apart, the
    # best-looking one elsewhere; the one at the demo's place is the one meant
    shaded = _obj("white_container", 0.375, 0.143, shade=150)
    scene = _scene(
        _obj("white_container", 0.517, -0.072, shade=175),
        _obj("white_container", 0.375, 0.142, shade=185),
        _obj("white_container", 0.307, -0.003, shade=160),
    )
    scores = [similarity(shaded.crop, o.crop) for o in scene.objects]
    assert scores[2] - scores[1] > AMBIGUITY_MARGIN and max(scores) - scores[1] < LOOK_ALIKE
    assert ground(shaded, scene, "first container") == 1
    # a clearly other look is another object, wherever it stands (a moved scene)
    other = _scene(_obj("round", 0.3, 0.0, shade=40), _obj("round", 0.5, 0.0, shade=220))
    assert ground(_obj("round", 0.5, 0.0, shade=40), other, "dragged object") == 0


def _key(kind: KeyFrameKind, *objects: DetectedObject) -> KeyFrame:
    return KeyFrame(0, 0.0, kind, np.zeros((4, 4, 3), np.uint8), objects)


def test_pick_in_order_reads_its_stops_though_the_hand_hides_a_container_or_misleads_the_class() -> None:
    from mlmd_plugins.tasks.templates import PickInOrderRestore

    from mlmd.model import ObservedDemo

    home, first, second = (
        _obj("white_container", *xy) for xy in ((0.40, 0.10), (0.30, -0.10), (0.50, -0.10))
    )
    part = "letter_e"
    start = _key(KeyFrameKind.START, home, first, second, _obj(part, 0.40, 0.10))
    # in the first pause the hand covers the container the part was put in
    at_first = _key(KeyFrameKind.PAUSE, home, second, _obj(part, 0.30, -0.10))
    # in the second, the hand's shadow makes the part read as another letter
    at_second = _key(KeyFrameKind.PAUSE, home, first, second, _obj("letter_g", 0.50, -0.10))
    end = _key(KeyFrameKind.END, home, first, second, _obj(part, 0.40, 0.10))
    observed = ObservedDemo(None, (start, at_first, at_second, end))  # type: ignore[arg-type]
    obj, stops = PickInOrderRestore().stops(observed, _scene())  # a scene that shows nothing adds nothing
    assert obj.class_name == part
    assert stops == [first, second]
    # the hand at the image's edge passes for a part of its class, listed first: the stop
    # is the one a container holds (dim/task6/seed0035)
    phantom = _key(KeyFrameKind.PAUSE, home, second, _obj(part, 0.66, -0.26), _obj(part, 0.30, -0.10))
    haunted = ObservedDemo(None, (start, phantom, at_second, end))  # type: ignore[arg-type]
    assert PickInOrderRestore().stops(haunted, _scene())[1] == [first, second]
    # two dragged objects in a frame, neither of the part's class: that stop is not read
    crowded = _key(
        KeyFrameKind.PAUSE, home, first, second, _obj("letter_g", 0.50, -0.10), _obj("round", 0.2, 0)
    )
    with pytest.raises(StageError, match="read 2 stops"):
        crowded_demo = ObservedDemo(None, (start, at_first, crowded, end))  # type: ignore[arg-type]
        PickInOrderRestore().stops(crowded_demo, _scene())


def test_pick_in_order_never_grounds_a_stop_in_the_container_the_object_starts_in() -> None:
    from mlmd_plugins.tasks.templates import PickInOrderRestore

    from mlmd.model import JobRequest, ObservedDemo

    # the demo (before the scene was rearranged): home white, stops black then white
    d_home, d_first, d_second = (
        _obj("white_container", 0.30, 0.10),
        _obj("black_container", 0.40, -0.10),
        _obj("white_container", 0.50, 0.10),
    )
    frames = (
        _key(KeyFrameKind.START, d_home, d_first, d_second, _obj("round", 0.30, 0.10)),
        _key(KeyFrameKind.PAUSE, d_home, d_first, d_second, _obj("round", 0.40, -0.10)),
        _key(KeyFrameKind.PAUSE, d_home, d_first, d_second, _obj("round", 0.50, 0.10)),
        _key(KeyFrameKind.END, d_home, d_first, d_second, _obj("round", 0.30, 0.10)),
    )
    # now: the home container stands where the second stop was shown, the other white elsewhere
    home, first, second = (
        _obj("white_container", 0.49, 0.11),
        _obj("black_container", 0.40, -0.10),
        _obj("white_container", 0.30, -0.20),
    )
    scene = _scene(home, first, second, _obj("round", 0.49, 0.11))
    observed = ObservedDemo(None, frames)  # type: ignore[arg-type]
    prompt = PickInOrderRestore().fill(observed, scene, JobRequest("j", Path("/tmp")))
    images = [s.object_index for s in prompt.segments if s.kind == "object_image"]
    assert images == [3, 1, 2]  # the round, the black stop, the white that is not home


def test_each_template_refuses_the_demos_of_other_tasks() -> None:
    from mlmd_plugins.tasks.templates import FollowMotion, Rearrange, SimpleManipulation

    from mlmd.model import JobRequest, ObservedDemo

    job = JobRequest("j", Path("/tmp"))
    box = _obj("white_container", 0.40, 0.10)

    def demo(start, end):
        return ObservedDemo(None, (_key(KeyFrameKind.START, *start), _key(KeyFrameKind.END, *end)))  # type: ignore[arg-type]

    one_into_box = demo([box, _obj("round", 0.30, -0.10)], [box, _obj("round", 0.40, 0.10)])
    two_on_table = demo(
        [box, _obj("round", 0.30, -0.10), _obj("square", 0.50, -0.10)],
        [box, _obj("round", 0.35, -0.20), _obj("square", 0.55, 0.00)],
    )
    back_home = demo([box, _obj("round", 0.40, 0.10)], [box, _obj("round", 0.41, 0.11)])
    scene = _scene(box, _obj("round", 0.30, -0.10), _obj("square", 0.50, -0.10))

    def reads(template, observed) -> bool:
        try:
            template.fill(observed, scene, job)
        except StageError:
            return False
        return True

    assert reads(SimpleManipulation(), one_into_box)
    assert not reads(Rearrange(), one_into_box)  # one object, and into a container
    assert not reads(FollowMotion(), one_into_box)  # a motion that ends in a container
    assert reads(Rearrange(), two_on_table)
    assert not reads(SimpleManipulation(), two_on_table) and not reads(FollowMotion(), two_on_table)
    assert not reads(SimpleManipulation(), back_home)  # ended where it started: task 6's demo


def test_pick_in_order_takes_a_container_the_demo_frames_missed_from_an_unmoved_scene() -> None:
    from mlmd_plugins.tasks.templates import PickInOrderRestore

    from mlmd.model import ObservedDemo

    home, first = _obj("white_container", 0.40, 0.10), _obj("white_container", 0.30, -0.10)
    dark = _obj("black_container", 0.50, -0.10)
    part = "letter_g"
    # a black container in a shadow on a dark table: no demo frame finds it
    frames = (
        _key(KeyFrameKind.START, home, first, _obj(part, 0.40, 0.10)),
        _key(KeyFrameKind.PAUSE, home, first, _obj(part, 0.30, -0.10)),
        _key(KeyFrameKind.PAUSE, home, first, _obj(part, 0.50, -0.10)),
        _key(KeyFrameKind.END, home, first, _obj(part, 0.40, 0.10)),
    )
    observed = ObservedDemo(None, frames)  # type: ignore[arg-type]
    with pytest.raises(StageError, match="read 2 stops"):
        PickInOrderRestore().stops(observed, _scene())
    # the scene (with depth) finds it, and the containers the demo saw have not moved
    scene = _scene(_obj("white_container", 0.401, 0.099), _obj("white_container", 0.30, -0.10), dark)
    _, stops = PickInOrderRestore().stops(observed, scene)
    assert [s.position[:2] for s in stops] == [(0.30, -0.10), (0.50, -0.10)]
    # a rearranged scene says nothing about where the demo's containers were
    moved = _scene(_obj("white_container", 0.45, 0.15), _obj("white_container", 0.30, -0.10), dark)
    with pytest.raises(StageError, match="read 2 stops"):
        PickInOrderRestore().stops(observed, moved)
