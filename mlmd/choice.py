"""Which task a demo shows: the classifier's probabilities, weighed by the templates.

The classifier gives a probability for every video type. Each task template is a reading
of a demo: it fills a prompt only when the demo has that task's structure (one object
put into a container, every object of one shape gathered, two containers visited and
home again...), and raises ``StageError`` otherwise. Whether a template reads a demo is
evidence about the demo's task, as reliable as the templates are: a template reads a demo
of its own task with probability ``READS_OWN`` and one of another task with probability
``READS_OTHER`` (both measured by ``mlmd bench tasks``, its template-readings table). The
confidence of a task is its posterior given the classifier and the readings tried so far,

    P(task | readings) ~ p(task) * prod over tried templates t of P(t reads or not | task).

Probability the classifier gave to no listed type (or to a task without a template) is
one more hypothesis, under which every template reads as it would another task's demo.
The chosen task is the most probable one whose template reads the demo: among readers the
likelihoods are alike, so the classifier orders them. Less probable templates are tried
until no reading of theirs could take the chosen task below the cell's threshold; below
it, the job waits for the operator (confirm or override) rather than guessing.

A template that reads pause frames gets them detected when it is first tried (the runner
detects them at DETECT only for the labelled task's template), so trying it is fair.

A reading outweighs the classifier by a lot: with every other template refusing, the only
reader of a demo the classifier gave 2 % is chosen at 90 %; at 0.1 % it is held (31 %).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from mlmd.components import StageError
from mlmd.model import VIDEO_TYPES, JobRequest, Prompt, TaskLabel, task_of_video_type

#: how often a task's template reads a demo of its own task: ``mlmd bench tasks`` measured
#: 95-100 % a task in the simulated cell (600 MLM(N) jobs); 0.9 keeps a refusal short of proof
READS_OWN = 0.9
#: how often a task's template reads a demo of another video type: measured 0.4 % over all
#: such pairs, the worst pair 7 % (task 5's demos read by task 1's template when a part in
#: the container was missed); 2 % stands for the pairs a cell's own templates may add
READS_OTHER = 0.02


@dataclass(frozen=True)
class TaskChoice:
    """The task chosen for a demo, its prompt, its confidence (its posterior, see the module
    docstring), the classifier's own probability for it, and the tasks whose templates
    refused the demo, with their reasons."""

    task: int
    video_type: str
    prompt: Prompt
    confidence: float
    refused: Mapping[int, str]
    classifier_p: float

    def sure(self, threshold: float) -> bool:
        """Whether the job may go on without the operator."""
        return self.confidence >= threshold


def candidates(
    label: TaskLabel, job: JobRequest, known: Mapping[int, object]
) -> list[tuple[int, str, float]]:
    """(task, video type, probability) of the registered tasks the classifier gives more
    than 0, most probable first."""
    out = []
    for video_type, p in sorted(label.probabilities.items(), key=lambda kv: -kv[1]):
        if p <= 0 or video_type not in VIDEO_TYPES:
            continue  # a type no task is demonstrated with (a classifier's own) is no candidate
        task = task_of_video_type(video_type, job)
        if task in known:
            out.append((task, video_type, float(p)))
    return out


def posterior(
    prior: Mapping[int, float],
    readings: Mapping[int, bool],
    own: float = READS_OWN,
    other: float = READS_OTHER,
) -> dict[int, float]:
    """P(task | classifier, readings) for every task of ``prior`` (its probabilities, which
    may sum to less than 1: the rest is a hypothesis of its own) given which templates
    read the demo (``readings``: task -> read)."""

    def log_likelihood(task: int | None) -> float:
        total = 0.0
        for t, read in readings.items():
            q = own if t == task else other
            total += math.log(q if read else 1.0 - q)
        return total

    rest = max(0.0, 1.0 - sum(prior.values()))
    logs = {t: math.log(p) + log_likelihood(t) for t, p in prior.items() if p > 0}
    if rest > 1e-12:
        logs[None] = math.log(rest) + log_likelihood(None)
    top = max(logs.values())
    weights = {t: math.exp(v - top) for t, v in logs.items()}
    total = sum(weights.values())
    return {t: weights.get(t, 0.0) / total for t in prior}


def choose_task(
    label: TaskLabel,
    job: JobRequest,
    fill: Callable[[int], Prompt],
    known: Mapping[int, object],
    threshold: float,
) -> TaskChoice:
    """The most probable task whose template reads the demo (``fill(task)`` returns its
    prompt or raises ``StageError``), with its posterior as confidence. Less probable
    tasks are tried while their readings could take that below ``threshold``. Raises the
    most probable task's ``StageError`` when no template reads the demo."""
    order = candidates(label, job, known)
    prior = {task: p for task, _, p in order}
    readings: dict[int, bool] = {}
    refused: dict[int, str] = {}
    chosen: tuple[int, str, Prompt] | None = None
    first_error: StageError | None = None
    for k, (task, video_type, _) in enumerate(order):
        if chosen is not None and _sure_whatever_is_left(prior, readings, order[k:], chosen[0], threshold):
            break
        try:
            prompt = fill(task)
        except StageError as exc:
            readings[task] = False
            refused[task] = str(exc)
            first_error = first_error or exc
            continue
        readings[task] = True
        if chosen is None:
            chosen = (task, video_type, prompt)
    if chosen is None:
        if first_error is not None:
            raise first_error
        raise StageError(f"no task template for the classified video type {label.video_type}")
    task, video_type, prompt = chosen
    confidence = posterior(prior, readings)[task]
    return TaskChoice(task, video_type, prompt, confidence, refused, prior[task])


def _sure_whatever_is_left(
    prior: Mapping[int, float],
    readings: Mapping[int, bool],
    untried: list[tuple[int, str, float]],
    chosen: int,
    threshold: float,
) -> bool:
    """Whether ``chosen`` stays at ``threshold`` even if every untried template read the
    demo too: only then is trying them not worth it. (Expecting them to refuse, as the
    reliabilities alone would, took a task-5 demo that task 1's template also read as
    task 1, at 55 % against 44 %.)"""
    worst = {**readings, **{task: True for task, _, _ in untried}}
    return posterior(prior, worst)[chosen] >= threshold
