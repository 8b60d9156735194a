"""The task a demo shows: the classifier's probabilities weighed by which templates read
the demo (mlmd.choice)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mlmd.choice import CANDIDATE_FLOOR, choose_task
from mlmd.components import StageError
from mlmd.model import JobRequest, Prompt, TaskLabel, task_of_video_type

KNOWN = {t: object() for t in range(1, 7)}
JOB = JobRequest("j", Path("/tmp"))


def _label(**probabilities: float) -> TaskLabel:
    top = max(probabilities, key=lambda k: probabilities[k])
    return TaskLabel(task_of_video_type(top, JOB), top, probabilities)


class _Templates:
    """fill(task): a prompt for the tasks that read the demo, StageError for the others."""

    def __init__(self, readers: set[int]) -> None:
        self.readers, self.tried = readers, []

    def __call__(self, task: int) -> Prompt:
        self.tried.append(task)
        if task not in self.readers:
            raise StageError(f"task {task} cannot read this demo")
        return Prompt(task, "t", ())


def test_a_sure_top_task_that_reads_the_demo_is_taken_without_trying_others() -> None:
    fill = _Templates({2, 4})
    choice = choose_task(_label(rearrange=0.8, follow_motion=0.15), JOB, fill, KNOWN, 0.6)
    assert (choice.task, choice.confidence, fill.tried) == (2, pytest.approx(0.8), [2])


def test_a_refused_top_task_gives_its_probability_to_the_rest() -> None:
    fill = _Templates({4})
    choice = choose_task(_label(rearrange=0.55, follow_motion=0.40, same_shape=0.05), JOB, fill, KNOWN, 0.6)
    assert choice.task == 4 and choice.video_type == "follow_motion"
    assert choice.confidence == pytest.approx(0.40 / (1 - 0.55))
    assert list(choice.refused) == [2] and "cannot read" in choice.refused[2]


def test_untried_and_unlisted_mass_keeps_a_reading_unsure() -> None:
    # 0.35 reads, nothing was refused above it, 0.65 elsewhere: not believed more
    fill = _Templates({4, 5})
    choice = choose_task(_label(follow_motion=0.35, same_shape=0.30), JOB, fill, KNOWN, 0.6)
    assert choice.task == 4 and choice.confidence == pytest.approx(0.35)
    assert fill.tried == [4, 5]  # the next was tried (it might have been refused), then no more


def test_an_improbable_reading_is_only_proposed_and_nouns_make_task_3() -> None:
    fill = _Templates({1, 3})
    low = CANDIDATE_FLOOR / 2
    label = _label(rearrange=1 - low, simple_manipulation=low)
    choice = choose_task(label, JOB, fill, KNOWN, 0.6)
    assert (choice.task, fill.tried) == (1, [2, 1])
    assert choice.confidence == pytest.approx(1.0) and choice.proposed_only and not choice.sure(0.6)
    nouns = JobRequest("j", Path("/tmp"), nouns=("blicket", "wug"))
    choice = choose_task(_label(simple_manipulation=0.9, rearrange=0.1), nouns, _Templates({3}), KNOWN, 0.6)
    assert choice.task == 3


def test_when_no_template_reads_the_demo_the_most_probable_tasks_reason_is_raised() -> None:
    with pytest.raises(StageError, match="task 2 cannot read"):
        choose_task(_label(rearrange=0.6, follow_motion=0.4), JOB, _Templates(set()), KNOWN, 0.6)


def test_improbable_tasks_are_tried_to_refuse_their_share_and_never_chosen_alone() -> None:
    # top refused; the runner-up reads it at 5.7%; the rest (below the floor) refuse too
    label = _label(simple_manipulation=0.894, same_shape=0.057, follow_motion=0.03, rearrange=0.019)
    fill = _Templates({5})
    choice = choose_task(label, JOB, fill, KNOWN, 0.6)
    assert choice.task == 5 and choice.confidence == pytest.approx(0.057 / (1 - 0.894 - 0.03))
    assert fill.tried == [1, 5, 4]  # sure enough once follow motion refused: rearrange not tried
    assert choice.sure(0.6)
    # a reading only below the floor is proposed to the operator, never taken alone
    proposal = choose_task(label, JOB, _Templates({4}), KNOWN, 0.6)
    assert proposal.task == 4 and proposal.proposed_only and not proposal.sure(0.6)
