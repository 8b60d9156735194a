"""Grounding the prompt's images in the detected scene: which scene object each one means.

An object image of the prompt carries the detection it was cropped from and that
detection's index in the scene; neither is trusted blindly. The scene object it means is
the one of the same class whose crop looks most like the image's crop. The prompt's index
is kept when it is among the candidates that may be look-alikes of the best one
(``appearance.LOOK_ALIKE``: identical objects are told apart by it, whatever the light
made of their scores); otherwise the appearance decides, and when nothing settles it the
grounding fails with the reason.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

from mlmd.appearance import LOOK_ALIKE, similarity
from mlmd.components import StageError
from mlmd.model import Category, DetectedObject, DetectedScene, PromptSegment, SegmentKind

#: two candidates whose similarity differs by less than this look the same
AMBIGUITY_MARGIN = 0.04


def _listing(scene: DetectedScene) -> str:
    return ", ".join(f"{i}: {o.class_name}" for i, o in enumerate(scene.objects)) or "nothing"


def candidates(
    obj: DetectedObject, scene: DetectedScene, role: str, exclude: Collection[int] = ()
) -> list[tuple[float, int]]:
    """(similarity, index) of every scene object of ``obj``'s class, best first; StageError
    when there is none."""
    found = [
        (similarity(obj.crop, o.crop), i)
        for i, o in enumerate(scene.objects)
        if o.class_name == obj.class_name and i not in exclude
    ]
    if not found:
        raise StageError(
            f"cannot ground the {role}: no {obj.class_name} in the detected scene "
            f"(it holds {_listing(scene)})"
        )
    return sorted(found, key=lambda c: (-c[0], c[1]))


def ground_object(
    obj: DetectedObject,
    scene: DetectedScene,
    role: str,
    hint: int | None = None,
    exclude: Collection[int] = (),
) -> int:
    """The index of the scene object that ``obj`` shows: same class, best appearance.

    ``hint`` (the prompt's index) is taken when it may be a look-alike of the best one;
    StageError when no candidate is left or two look alike and no hint settles it.
    """
    ranked = candidates(obj, scene, role, exclude)
    best = ranked[0][0]
    if hint is not None and hint in [i for score, i in ranked if score > best - LOOK_ALIKE]:
        return hint
    tied = [i for score, i in ranked if score >= best - AMBIGUITY_MARGIN]
    if len(tied) == 1:
        return tied[0]
    scores = ", ".join(f"object {i} ({score:.2f})" for score, i in ranked if i in tied)
    raise StageError(
        f"cannot ground the {role}: {len(tied)} objects of class {obj.class_name} look alike "
        f"({scores}) and the prompt does not say which one is meant"
    )


def ground_segment(
    segment: PromptSegment, scene: DetectedScene, role: str, exclude: Collection[int] = ()
) -> int:
    """The scene index an object-image segment means (see :func:`ground_object`)."""
    if segment.kind != SegmentKind.OBJECT_IMAGE or segment.object is None:
        raise StageError(
            f"cannot ground the {role}: the prompt's segment is not an object image with a detection"
        )
    hint = segment.object_index
    if hint is not None and not (0 <= hint < len(scene.objects)):
        hint = None  # an index outside the scene says nothing
    return ground_object(segment.object, scene, role, hint, exclude)


def object_images(segments: Sequence[PromptSegment]) -> list[PromptSegment]:
    return [s for s in segments if s.kind == SegmentKind.OBJECT_IMAGE]


def scene_images(segments: Sequence[PromptSegment]) -> list[PromptSegment]:
    return [s for s in segments if s.kind == SegmentKind.SCENE_IMAGE]


def expect_category(segment: PromptSegment, category: Category, role: str) -> None:
    """StageError unless the object image shows an object of ``category``."""
    if segment.category != category:
        shown = segment.object.class_name if segment.object is not None else "nothing"
        raise StageError(f"the {role} image should show a {category} object, it shows a {shown}")
