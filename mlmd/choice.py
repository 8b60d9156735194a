"""Which task a demo shows: the classifier's probabilities, weighed by the templates.

The classifier gives a probability for every video type. Each task template is a reading
of a demo: it fills a prompt only when the demo has that task's structure (one object
put into a container, every object of one shape gathered, two containers visited and
home again...), and raises ``StageError`` otherwise. A template that cannot read the demo
is evidence that the demo is not of its task, so its probability is taken out: the chosen
task is the most probable one whose template reads the demo, and its confidence is its
probability over what is left,

    confidence = p(chosen) / (1 - sum of p over the tasks whose templates could not read it).

Probability the classifier gave to no listed type, and tasks not tried, stay in the
denominator: a demo is only believed more surely when a reading was actually refused.
A task below ``CANDIDATE_FLOOR`` is not chosen on its own (nor are its demo's pause
frames read for it); it is tried when the choice is unsure, so that its refusal counts,
and when no likelier template reads the demo it is only proposed: the job waits for the
operator. Below the cell's threshold the job waits as well, as it would for an unsure
classification.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from mlmd.components import StageError
from mlmd.model import VIDEO_TYPES, JobRequest, Prompt, TaskLabel, task_of_video_type

#: a video type this improbable is not chosen as the demo's task
CANDIDATE_FLOOR = 0.05


@dataclass(frozen=True)
class TaskChoice:
    """The task chosen for a demo, its prompt, its confidence (see the module docstring),
    and the tasks whose templates refused the demo, with their reasons."""

    task: int
    video_type: str
    prompt: Prompt
    confidence: float
    refused: Mapping[int, str]
    proposed_only: bool = False  # below the floor: for the operator to confirm

    def sure(self, threshold: float) -> bool:
        """Whether the job may go on without the operator."""
        return not self.proposed_only and self.confidence >= threshold


def candidates(
    label: TaskLabel, job: JobRequest, known: Mapping[int, object], floor: float = CANDIDATE_FLOOR
) -> list[tuple[int, str, float]]:
    """(task, video type, probability) of the registered tasks the classifier gives at
    least ``floor``, most probable first."""
    out = []
    for video_type, p in sorted(label.probabilities.items(), key=lambda kv: -kv[1]):
        if p < floor or p <= 0 or video_type not in VIDEO_TYPES:
            continue  # a type no task is demonstrated with (a classifier's own) is no candidate
        task = task_of_video_type(video_type, job)
        if task in known:
            out.append((task, video_type, float(p)))
    return out


def choose_task(
    label: TaskLabel,
    job: JobRequest,
    fill: Callable[[int], Prompt],
    known: Mapping[int, object],
    threshold: float,
) -> TaskChoice:
    """The most probable task whose template reads the demo (``fill(task)`` returns its
    prompt or raises ``StageError``); below ``CANDIDATE_FLOOR`` only proposed. Less
    probable tasks are tried only while the confidence is below ``threshold``. Raises the
    most probable task's ``StageError`` when no template reads the demo."""
    refused: dict[int, str] = {}
    refused_mass = 0.0
    chosen: tuple[int, str, float, Prompt] | None = None
    first_error: StageError | None = None
    for task, video_type, p in candidates(label, job, known, floor=0.0):
        if chosen is not None and _confidence(chosen[2], refused_mass) >= threshold:
            break
        try:
            prompt = fill(task)
        except StageError as exc:
            refused[task] = str(exc)
            refused_mass += p
            first_error = first_error or exc
            continue
        if chosen is None:
            chosen = (task, video_type, p, prompt)
            if p < CANDIDATE_FLOOR:
                break  # only a proposal: the operator decides, the rest needs no trying
    if chosen is None:
        if first_error is not None:
            raise first_error
        raise StageError(f"no task template for the classified video type {label.video_type}")
    task, video_type, p, prompt = chosen
    confidence = _confidence(p, refused_mass)
    return TaskChoice(task, video_type, prompt, confidence, refused, proposed_only=p < CANDIDATE_FLOOR)


def _confidence(p: float, refused_mass: float) -> float:
    return min(1.0, p / max(1e-9, 1.0 - refused_mass))
