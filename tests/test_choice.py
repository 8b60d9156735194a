"""The task a demo shows: the classifier's probabilities weighed by which templates read
the demo (mlmd.choice)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mlmd.choice import READS_OTHER, READS_OWN, choose_task, posterior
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


A, B = READS_OWN, READS_OTHER


def _share(mine: float, others: list[float]) -> float:
    return mine / (mine + sum(others))


def test_a_probable_task_that_reads_the_demo_is_taken_without_trying_others() -> None:
    fill = _Templates({2, 4})
    choice = choose_task(_label(rearrange=0.8, follow_motion=0.15), JOB, fill, KNOWN, 0.6)
    # task 2 reads: under task 2 that is A, under task 4 or the unlisted 5 % it is B
    expected = _share(0.8 * A, [0.15 * B, 0.05 * B])
    assert (choice.task, fill.tried) == (2, [2])
    assert choice.confidence == pytest.approx(expected) and choice.classifier_p == pytest.approx(0.8)


def test_a_refused_top_task_gives_way_to_the_next_reader() -> None:
    fill = _Templates({4})
    choice = choose_task(_label(rearrange=0.55, follow_motion=0.40, same_shape=0.05), JOB, fill, KNOWN, 0.6)
    assert choice.task == 4 and choice.video_type == "follow_motion"
    # 2 refused, 4 read; same shape never tried
    expected = _share(0.40 * (1 - B) * A, [0.55 * (1 - A) * B, 0.05 * (1 - B) * B])
    assert choice.confidence == pytest.approx(expected) and choice.sure(0.6)
    assert list(choice.refused) == [2] and "cannot read" in choice.refused[2]
    assert fill.tried == [2, 4]


def test_the_only_reader_is_taken_at_2_percent_and_held_at_a_tenth_of_one() -> None:
    for p, sure in ((0.02, True), (0.001, False)):
        label = _label(rearrange=0.5, same_shape=0.3, simple_manipulation=0.2 - p, follow_motion=p)
        fill = _Templates({4})
        choice = choose_task(label, JOB, fill, KNOWN, 0.6)
        refusers = [q * (1 - A) * B * (1 - B) ** 2 for q in (0.5, 0.3, 0.2 - p)]
        expected = _share(p * A * (1 - B) ** 3, refusers)
        assert choice.task == 4 and fill.tried == [2, 5, 1, 4]
        assert choice.confidence == pytest.approx(expected) and choice.sure(0.6) is sure
    # the module docstring's figures: the only reader, every other template refusing
    for p, figure in ((0.02, 0.90), (0.001, 0.31)):
        choice = choose_task(_label(rearrange=1 - p, follow_motion=p), JOB, _Templates({4}), KNOWN, 0.6)
        assert choice.confidence == pytest.approx(figure, abs=0.005)


def test_two_readers_share_the_belief_and_the_job_waits() -> None:
    # 0.35 reads, but 0.30 more could read it too: tried, and it does; the rest refuse
    fill = _Templates({4, 5})
    label = _label(follow_motion=0.35, same_shape=0.30, rearrange=0.20, simple_manipulation=0.15)
    choice = choose_task(label, JOB, fill, KNOWN, 0.6)
    assert fill.tried == [4, 5, 2, 1]
    # both read: their likelihoods are alike, so the classifier shares the belief
    assert choice.task == 4 and choice.confidence == pytest.approx(0.35 / 0.65, rel=0.01)
    assert not choice.sure(0.6)
    readings = {4: True, 5: True, 2: False, 1: False}
    assert posterior({4: 0.35, 5: 0.30, 2: 0.20, 1: 0.15}, readings)[5] == pytest.approx(
        0.30 / 0.65, rel=0.01
    )


def test_trying_stops_once_no_reading_could_make_the_choice_unsure() -> None:
    # 0.55 reads; 0.44 could still read it: tried. 0.01 could not matter: never tried
    fill = _Templates({1})
    label = _label(simple_manipulation=0.55, same_shape=0.44, follow_motion=0.01)
    choice = choose_task(label, JOB, fill, KNOWN, 0.6)
    assert fill.tried == [1, 5] and choice.task == 1 and choice.sure(0.6)


def test_nouns_make_task_3() -> None:
    nouns = JobRequest("j", Path("/tmp"), nouns=("blicket", "wug"))
    choice = choose_task(_label(simple_manipulation=0.9, rearrange=0.1), nouns, _Templates({3}), KNOWN, 0.6)
    assert choice.task == 3


def test_when_no_template_reads_the_demo_the_most_probable_tasks_reason_is_raised() -> None:
    with pytest.raises(StageError, match="task 2 cannot read"):
        choose_task(_label(rearrange=0.6, follow_motion=0.4), JOB, _Templates(set()), KNOWN, 0.6)
