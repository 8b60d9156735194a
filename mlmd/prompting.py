"""Prompts for people and for the record: the paper's check, a PNG, and a lossless file form.

Template text uses these placeholders, one per prompt segment:

    {dragged object}   an object image of a dragged object
    {base object}      an object image of a base object
    {scene image}      one scene image
    {scene images}     one or more scene images, separated by ", "
    {noun}             a novel noun (text)

The paper's prompt-generation check (section 4.4): the text equals the template, and
each image placeholder holds an image of the kind the template asks for.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mlmd.model import Category, DetectedObject, Prompt, PromptSegment, SegmentKind

PLACEHOLDERS = ("{dragged object}", "{base object}", "{scene image}", "{scene images}", "{noun}")


def placeholder_of(segment: PromptSegment) -> str | None:
    """The placeholder a segment fills, or None for plain text."""
    if segment.kind == SegmentKind.TEXT:
        return None
    if segment.kind == SegmentKind.NOUN:
        return "{noun}"
    if segment.kind == SegmentKind.SCENE_IMAGE:
        return "{scene image}"
    return "{dragged object}" if segment.category == Category.DRAGGED else "{base object}"


def token_text(prompt: Prompt) -> str:
    """The prompt with every non-text segment replaced by the placeholder it fills."""
    return "".join(placeholder_of(s) or s.text for s in prompt.segments)


def _template_pattern(template: str) -> re.Pattern[str]:
    parts = re.split(r"(\{scene images\})", template)
    regex = "".join(
        r"\{scene image\}(?:, \{scene image\})*" if p == "{scene images}" else re.escape(p) for p in parts
    )
    return re.compile(regex)


def check_prompt(prompt: Prompt) -> list[str]:
    """Every way ``prompt`` fails the paper's check against its template; empty: it passes."""
    problems = []
    text = token_text(prompt)
    if not _template_pattern(prompt.template).fullmatch(text):
        problems.append(f"text {text!r} does not equal the template {prompt.template!r}")
    for i, s in enumerate(prompt.segments):
        is_image = s.kind in (SegmentKind.OBJECT_IMAGE, SegmentKind.SCENE_IMAGE)
        if is_image and (s.image is None or s.image.ndim != 3 or s.image.shape[2] != 3 or s.image.size == 0):
            problems.append(f"segment {i} ({placeholder_of(s)}) holds no RGB image")
        if s.kind == SegmentKind.OBJECT_IMAGE and s.object is None:
            problems.append(f"segment {i} is an object image of no detected object")
        if s.kind == SegmentKind.NOUN and not s.text.strip():
            problems.append(f"segment {i} is an empty noun")
    return problems


# --------------------------------------------------------------------------- the record

_OBJECT_FIELDS = (
    "class_name",
    "category",
    "score",
    "box",
    "pixel_centre",
    "position",
    "height",
    "size",
    "yaw",
)


def save_prompt(prompt: Prompt, folder: Path) -> Path:
    """Write ``prompt.json`` and one PNG per image (lossless) into ``folder``; returns the JSON."""
    folder.mkdir(parents=True, exist_ok=True)
    images: dict[str, np.ndarray] = {}

    def image_ref(image: np.ndarray | None, name: str) -> str | None:
        if image is None:
            return None
        images[name] = image
        return f"{name}.png"

    def obj(o: DetectedObject, name: str) -> dict[str, Any]:
        d = {k: getattr(o, k) for k in _OBJECT_FIELDS}
        d["category"] = str(o.category)
        d["crop"] = image_ref(o.crop, f"{name}_crop")
        return d

    segments = []
    for i, s in enumerate(prompt.segments):
        segments.append({
            "kind": str(s.kind),
            "text": s.text,
            "image": image_ref(s.image, f"segment{i}"),
            "object": obj(s.object, f"segment{i}_object") if s.object is not None else None,
            "object_index": s.object_index,
            "objects": [obj(o, f"segment{i}_objects{j}") for j, o in enumerate(s.objects)],
        })  # fmt: skip
    for name, image in images.items():
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
    path = folder / "prompt.json"
    record = {
        "task": prompt.task,
        "template": prompt.template,
        "text": token_text(prompt),
        "segments": segments,
    }
    path.write_text(json.dumps(record, indent=1))
    return path


def load_prompt(folder: Path) -> Prompt:
    """Read back a prompt written by :func:`save_prompt`."""
    record = json.loads((folder / "prompt.json").read_text())

    def image(ref: str | None) -> np.ndarray | None:
        if ref is None:
            return None
        bgr = cv2.imread(str(folder / ref), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"{folder / ref}: missing or unreadable")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def obj(d: dict[str, Any]) -> DetectedObject:
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in _OBJECT_FIELDS}
        fields["category"] = Category(d["category"])
        return DetectedObject(**fields, crop=image(d["crop"]))

    segments = tuple(
        PromptSegment(
            kind=SegmentKind(s["kind"]),
            text=s["text"],
            image=image(s["image"]),
            object=obj(s["object"]) if s["object"] is not None else None,
            object_index=s["object_index"],
            objects=tuple(obj(o) for o in s["objects"]),
        )
        for s in record["segments"]
    )
    return Prompt(record["task"], record["template"], segments)


# --------------------------------------------------------------------------- for the operator

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_THUMB = 96
_WIDTH = 900
_PAD = 8


def render_prompt(prompt: Prompt) -> np.ndarray:
    """The prompt as one RGB image: its words with its images inline, wrapped to lines."""
    items: list[tuple[str, Any]] = []  # ("word", text) or ("image", (array, label))
    for s in prompt.segments:
        if s.kind in (SegmentKind.TEXT, SegmentKind.NOUN):
            words = s.text.split(" ")
            for j, w in enumerate(words):
                if w:
                    items.append(("word", (w, s.kind == SegmentKind.NOUN)))
                if j < len(words) - 1:
                    items.append(("space", None))
        elif s.image is not None:
            label = s.object.class_name if s.object is not None else f"scene: {len(s.objects)} obj."
            items.append(("image", (s.image, label)))
    lines: list[list[tuple[str, Any, int]]] = [[]]
    x = _PAD
    for kind, value in items:
        width = _item_width(kind, value)
        if x + width > _WIDTH - _PAD and lines[-1]:
            lines.append([])
            x = _PAD
        lines[-1].append((kind, value, x))
        x += width
    line_height = _THUMB + 28
    canvas = np.full((len(lines) * line_height + 2 * _PAD + 24, _WIDTH, 3), 255, np.uint8)
    cv2.putText(canvas, f"task {prompt.task}", (_PAD, 20), _FONT, 0.5, (90, 90, 90), 1, cv2.LINE_AA)
    for row, line in enumerate(lines):
        top = 24 + _PAD + row * line_height
        for kind, value, x in line:
            _draw_item(canvas, kind, value, x, top)
    return canvas


def _item_width(kind: str, value: Any) -> int:
    if kind == "space":
        return 8
    if kind == "image":
        return _THUMB + 6
    (w, _), _ = cv2.getTextSize(value[0], _FONT, 0.7, 2)
    return w


def _draw_item(canvas: np.ndarray, kind: str, value: Any, x: int, top: int) -> None:
    if kind == "word":
        word, is_noun = value
        colour = (200, 60, 20) if is_noun else (20, 20, 20)
        cv2.putText(canvas, word, (x, top + _THUMB // 2 + 8), _FONT, 0.7, colour, 2, cv2.LINE_AA)
    elif kind == "image":
        image, label = value
        h, w = image.shape[:2]
        scale = _THUMB / max(h, w)
        thumb = cv2.resize(
            image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA
        )
        canvas[top : top + thumb.shape[0], x : x + thumb.shape[1]] = thumb
        cv2.rectangle(canvas, (x, top), (x + thumb.shape[1], top + thumb.shape[0]), (120, 120, 120), 1)
        cv2.putText(canvas, label[:16], (x, top + _THUMB + 16), _FONT, 0.4, (80, 80, 80), 1, cv2.LINE_AA)


def write_prompt_record(prompt: Prompt, folder: Path) -> None:
    """A job's record of its prompt: ``prompt.json``, its images and ``prompt.png``."""
    save_prompt(prompt, folder)
    save_prompt_png(prompt, folder / "prompt.png")


def save_prompt_png(prompt: Prompt, path: Path) -> Path:
    """Write the operator's picture of the prompt."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(render_prompt(prompt), cv2.COLOR_RGB2BGR))
    return path
