"""Grounding prompt images in the scene: by class and crop appearance, refusing with a reason."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from mlmd_plugins.predictors.grounding import AMBIGUITY_MARGIN, ground_object, ground_segment

from mlmd.appearance import LOOK_ALIKE, similarity
from mlmd.components import StageError
from mlmd.model import PromptSegment, SegmentKind
from tests.test_predict_tasks import crop_of, make_case


def _two_squares(colours=((0.8, 0.1, 0.1), (0.1, 0.3, 0.8))):
    """A task 1 scene with a second square beside the first, of the given colours."""
    case = make_case(1, 0, False)
    scene = case.scene
    d = case.prompt.segments[1].object_index
    dragged = scene.objects[d]
    first = replace(dragged, class_name="square", crop=crop_of(colours[0], 1))
    second = replace(
        dragged,
        class_name="square",
        position=(dragged.position[0] + 0.05, *dragged.position[1:]),
        crop=crop_of(colours[1], 2),
    )
    objects = list(scene.objects)
    objects[d] = first
    objects.append(second)
    return replace(scene, objects=tuple(objects)), d, len(objects) - 1


def test_similarity_is_one_for_a_crop_itself_and_lower_for_another_colour() -> None:
    red, blue = crop_of((0.8, 0.1, 0.1), 1), crop_of((0.1, 0.3, 0.8), 2)
    assert similarity(red, red) == pytest.approx(1.0)
    assert similarity(red, crop_of((0.8, 0.1, 0.1), 5)) > similarity(red, blue) + 0.2
    assert similarity(red, None) == 0.0


def test_the_crop_decides_between_two_objects_of_one_class() -> None:
    scene, red, blue = _two_squares()
    probe = replace(scene.objects[blue], crop=crop_of((0.1, 0.3, 0.8), 9))  # another view of blue
    assert ground_object(probe, scene, "dragged object") == blue
    probe = replace(scene.objects[red], crop=crop_of((0.8, 0.1, 0.1), 9))
    assert ground_object(probe, scene, "dragged object") == red


def test_a_wrong_prompt_index_is_not_trusted() -> None:
    scene, red, blue = _two_squares()
    seg = PromptSegment(SegmentKind.OBJECT_IMAGE, object=scene.objects[blue], object_index=red)
    assert ground_segment(seg, scene, "dragged object") == blue


def test_the_prompt_index_tells_identical_objects_apart() -> None:
    scene, a, b = _two_squares(((0.8, 0.1, 0.1), (0.8, 0.1, 0.1)))
    probe = replace(scene.objects[a], crop=crop_of((0.8, 0.1, 0.1), 9))  # looks like both
    for index in (a, b):
        seg = PromptSegment(SegmentKind.OBJECT_IMAGE, object=probe, object_index=index)
        assert ground_segment(seg, scene, "dragged object") == index


def test_identical_objects_without_an_index_are_refused_as_ambiguous() -> None:
    scene, a, _ = _two_squares(((0.8, 0.1, 0.1), (0.8, 0.1, 0.1)))
    probe = replace(scene.objects[a], crop=crop_of((0.8, 0.1, 0.1), 9))  # seen in another view
    seg = PromptSegment(SegmentKind.OBJECT_IMAGE, object=probe, object_index=None)
    with pytest.raises(StageError, match=r"2 objects of class square look alike"):
        ground_segment(seg, scene, "dragged object")


def test_a_missing_class_is_refused_naming_what_the_scene_holds() -> None:
    case = make_case(1, 0, False)
    probe = replace(case.scene.objects[0], class_name="letter_q")
    with pytest.raises(StageError, match=r"no letter_q in the detected scene \(it holds 0: "):
        ground_object(probe, case.scene, "dragged object")


def test_an_image_without_a_detection_is_refused() -> None:
    case = make_case(1, 0, False)
    seg = PromptSegment(SegmentKind.OBJECT_IMAGE, image=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(StageError, match="not an object image with a detection"):
        ground_segment(seg, case.scene, "base object")


def test_the_prompt_index_holds_among_look_alikes_the_light_scored_apart() -> None:
    # two reds, one in the scene's shade a little darker: the crop scores them a few
    # hundredths apart, within what light does to twins, so the prompt's index stands
    scene, a, b = _two_squares(((0.8, 0.1, 0.1), (0.6, 0.075, 0.075)))
    probe = replace(scene.objects[a], crop=crop_of((0.8, 0.1, 0.1), 9))
    scores = [similarity(probe.crop, scene.objects[i].crop) for i in (a, b)]
    assert AMBIGUITY_MARGIN < scores[0] - scores[1] < LOOK_ALIKE
    seg = PromptSegment(SegmentKind.OBJECT_IMAGE, object=probe, object_index=b)
    assert ground_segment(seg, scene, "dragged object") == b
