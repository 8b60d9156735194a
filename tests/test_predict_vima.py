"""The paper's baseline, vima_oneshot: it replays the demo's one motion in demo coordinates."""

from __future__ import annotations

from pathlib import Path

import pytest
from mlmd_plugins.predictors.vima import VimaOneShot

from mlmd.components import ComponentContext, StageError
from mlmd.model import ObservedDemo
from tests.test_predict_tasks import CELL, judge, make_case


def baseline() -> VimaOneShot:
    return VimaOneShot(ComponentContext(CELL, {}, Path("."), "vima_oneshot"))


def test_it_succeeds_when_nothing_moved_since_the_demo() -> None:
    for seed in range(8):
        case = make_case(1, seed, moved=False)
        actions = baseline().predict(case.prompt, case.scene, case.observed)
        assert len(actions.steps) == 1 and actions.predictor == "vima_oneshot"
        assert judge(case, actions.steps), f"seed {seed}"


def test_it_fails_when_the_objects_have_moved() -> None:
    results = []
    for seed in range(8):
        case = make_case(1, seed, moved=True)
        actions = baseline().predict(case.prompt, case.scene, case.observed)
        (step,) = actions.steps
        transfer = case.layout.transfers[0]
        start = next(o for o in case.layout.objects if o.id == transfer.object_id)
        # demo coordinates: picked where the object was at the demo's start, put where it ended
        assert step.pick.position[:2] == pytest.approx((start.x, start.y), abs=1e-9)
        assert step.place.position[:2] == pytest.approx((transfer.target.x, transfer.target.y), abs=1e-9)
        results.append(judge(case, actions.steps))
    assert not any(results)


def test_it_handles_one_object_only() -> None:
    case = make_case(5, 0, moved=False)
    actions = baseline().predict(case.prompt, case.scene, case.observed)
    assert len(actions.steps) == 1
    assert len(case.layout.transfers) >= 2
    assert not judge(case, actions.steps)


def test_a_demo_where_nothing_moved_is_refused() -> None:
    case = make_case(1, 0, moved=False)
    still = ObservedDemo(case.observed.demo, (case.observed.start, case.observed.start))
    with pytest.raises(StageError, match="no object moved"):
        baseline().predict(case.prompt, case.scene, still)
