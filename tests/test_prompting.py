from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlmd.model import Category, DetectedObject, Prompt, PromptSegment, SegmentKind
from mlmd.prompting import check_prompt, load_prompt, render_prompt, save_prompt, save_prompt_png, token_text


def _object(cls: str, category: Category, seed: int) -> DetectedObject:
    crop = np.random.default_rng(seed).integers(0, 255, (30, 40, 3), dtype=np.uint8)
    return DetectedObject(
        cls,
        category,
        0.9,
        (1.0, 2.0, 41.0, 32.0),
        (21.0, 17.0),
        (0.4, 0.05, 0.025),
        0.025,
        (0.03, 0.03),
        0.3,
        crop,
    )


def _prompt(kinds: tuple[Category, Category] = (Category.DRAGGED, Category.BASE)) -> Prompt:
    d, b = _object("square", kinds[0], 1), _object("white_container", kinds[1], 2)
    template = "This is a {noun}{dragged object}, this is a {noun}{base object}, put the {noun} into {noun}."
    return Prompt(3, template, (
        PromptSegment(SegmentKind.TEXT, "This is a "), PromptSegment(SegmentKind.NOUN, "dax"),
        PromptSegment(SegmentKind.OBJECT_IMAGE, image=d.crop, object=d, object_index=0),
        PromptSegment(SegmentKind.TEXT, ", this is a "), PromptSegment(SegmentKind.NOUN, "blicket"),
        PromptSegment(SegmentKind.OBJECT_IMAGE, image=b.crop, object=b, object_index=1),
        PromptSegment(SegmentKind.TEXT, ", put the "), PromptSegment(SegmentKind.NOUN, "dax"),
        PromptSegment(SegmentKind.TEXT, " into "), PromptSegment(SegmentKind.NOUN, "blicket"),
        PromptSegment(SegmentKind.TEXT, "."),
    ))  # fmt: skip


def test_a_well_formed_prompt_passes_the_check() -> None:
    prompt = _prompt()
    assert check_prompt(prompt) == []
    assert prompt.text() == (
        "This is a dax{object_image}, this is a blicket{object_image}, put the dax into blicket."
    )


def test_an_image_of_the_wrong_kind_fails_the_check() -> None:
    problems = check_prompt(_prompt((Category.BASE, Category.BASE)))
    assert len(problems) == 1 and "does not equal the template" in problems[0]


def test_missing_image_fails_the_check() -> None:
    good = _prompt()
    segments = list(good.segments)
    segments[2] = PromptSegment(
        SegmentKind.OBJECT_IMAGE, image=None, object=segments[2].object, object_index=0
    )
    problems = check_prompt(Prompt(good.task, good.template, tuple(segments)))
    assert problems == ["segment 2 ({dragged object}) holds no RGB image"]


@pytest.mark.parametrize(("count", "ok"), [(1, True), (3, True), (0, False)])
def test_scene_images_placeholder_takes_one_or_more(count: int, ok: bool) -> None:
    d = _object("round", Category.DRAGGED, 3)
    scene = np.zeros((64, 64, 3), np.uint8)
    segments = [
        PromptSegment(SegmentKind.TEXT, "Follow the motion of "),
        PromptSegment(SegmentKind.OBJECT_IMAGE, image=d.crop, object=d, object_index=0),
        PromptSegment(SegmentKind.TEXT, ", "),
    ]
    for i in range(count):
        segments.append(PromptSegment(SegmentKind.SCENE_IMAGE, image=scene, objects=(d,)))
        if i < count - 1:
            segments.append(PromptSegment(SegmentKind.TEXT, ", "))
    segments.append(PromptSegment(SegmentKind.TEXT, "."))
    prompt = Prompt(4, "Follow the motion of {dragged object}, {scene images}.", tuple(segments))
    assert (check_prompt(prompt) == []) is ok


def test_save_and_load_are_lossless(tmp_path: Path) -> None:
    prompt = _prompt()
    save_prompt(prompt, tmp_path / "p")
    again = load_prompt(tmp_path / "p")
    assert token_text(again) == token_text(prompt)
    assert [s.kind for s in again.segments] == [s.kind for s in prompt.segments]
    for a, b in zip(again.segments, prompt.segments, strict=True):
        if b.image is not None:
            assert np.array_equal(a.image, b.image)
        if b.object is not None:
            assert a.object.class_name == b.object.class_name and a.object.category == b.object.category
            assert a.object.position == b.object.position and np.array_equal(a.object.crop, b.object.crop)
    assert check_prompt(again) == []


def test_render_shows_the_images(tmp_path: Path) -> None:
    prompt = _prompt()
    image = render_prompt(prompt)
    assert image.shape[1] == 900 and image.dtype == np.uint8
    assert (image != 255).any(axis=2).sum() > 2 * 30 * 40  # both crops and the words are drawn
    path = save_prompt_png(prompt, tmp_path / "prompt.png")
    assert path.stat().st_size > 1000
