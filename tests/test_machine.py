from __future__ import annotations

import itertools

import pytest

from mlmd.machine import (
    HOLDING,
    TERMINAL,
    TRANSITIONS,
    WORKING,
    Outcome,
    State,
    TransitionError,
    next_state,
    operator_outcome,
    outcomes_of,
)

HAPPY_PATH = [
    State.AWAIT_DEMO,
    State.CLASSIFY,
    State.DETECT,
    State.PROMPT,
    State.PLAN,
    State.EXECUTE,
    State.DONE,
]

EXPECTED = {
    (State.AWAIT_DEMO, Outcome.OK): State.CLASSIFY,
    (State.CLASSIFY, Outcome.OK): State.DETECT,
    (State.CONFIRM_TASK, Outcome.CONFIRM): State.DETECT,
    (State.CONFIRM_TASK, Outcome.OVERRIDE): State.DETECT,
    (State.CONFIRM_TASK, Outcome.REJECT): State.ABORTED,
    (State.DETECT, Outcome.OK): State.PROMPT,
    (State.PROMPT, Outcome.OK): State.PLAN,
    (State.PROMPT, Outcome.UNSURE): State.CONFIRM_TASK,
    (State.PLAN, Outcome.OK): State.EXECUTE,
    (State.PLAN, Outcome.HOLD): State.CONFIRM_PLAN,
    (State.CONFIRM_PLAN, Outcome.CONFIRM): State.EXECUTE,
    (State.CONFIRM_PLAN, Outcome.REJECT): State.ABORTED,
    (State.EXECUTE, Outcome.OK): State.DONE,
    (State.EXECUTE, Outcome.CRASH): State.INTERRUPTED,
    (State.INTERRUPTED, Outcome.CONFIRM): State.DETECT,
    (State.INTERRUPTED, Outcome.REJECT): State.ABORTED,
}


def test_happy_path_is_the_pipeline() -> None:
    for here, there in itertools.pairwise(HAPPY_PATH):
        assert next_state(here, Outcome.OK) == there


@pytest.mark.parametrize(("state", "outcome"), sorted(EXPECTED))
def test_every_declared_transition(state: State, outcome: Outcome) -> None:
    assert next_state(state, outcome) == EXPECTED[(state, outcome)]


@pytest.mark.parametrize("state", sorted(set(State) - TERMINAL))
def test_failed_and_aborted_reachable_from_every_live_state(state: State) -> None:
    assert next_state(state, Outcome.FAIL) == State.FAILED
    assert next_state(state, Outcome.CANCEL) == State.ABORTED


def test_table_holds_exactly_the_expected_transitions() -> None:
    live = set(State) - TERMINAL
    expected = dict(EXPECTED)
    for state in live:
        expected[(state, Outcome.FAIL)] = State.FAILED
        expected[(state, Outcome.CANCEL)] = State.ABORTED
    assert dict(TRANSITIONS) == expected


@pytest.mark.parametrize("state", list(State))
@pytest.mark.parametrize("outcome", list(Outcome))
def test_undeclared_transitions_raise(state: State, outcome: Outcome) -> None:
    if (state, outcome) in TRANSITIONS:
        return
    with pytest.raises(TransitionError, match=str(state)):
        next_state(state, outcome)


def test_terminal_states_declare_nothing() -> None:
    for state in TERMINAL:
        assert outcomes_of(state) == frozenset()


def test_every_state_is_reachable_from_await_demo() -> None:
    seen, frontier = {State.AWAIT_DEMO}, [State.AWAIT_DEMO]
    while frontier:
        state = frontier.pop()
        for (s, _), target in TRANSITIONS.items():
            if s == state and target not in seen:
                seen.add(target)
                frontier.append(target)
    assert seen == set(State)


def test_operator_actions_only_where_declared() -> None:
    assert operator_outcome(State.CONFIRM_TASK, "override") == Outcome.OVERRIDE
    assert operator_outcome(State.CONFIRM_PLAN, "confirm") == Outcome.CONFIRM
    assert operator_outcome(State.CLASSIFY, "cancel") == Outcome.CANCEL
    with pytest.raises(TransitionError):
        operator_outcome(State.CONFIRM_PLAN, "override")
    with pytest.raises(TransitionError):
        operator_outcome(State.DETECT, "confirm")
    with pytest.raises(TransitionError, match="not an operator action"):
        operator_outcome(State.CONFIRM_PLAN, "ok")
    with pytest.raises(TransitionError, match="unknown"):
        operator_outcome(State.CONFIRM_PLAN, "approve")


def test_holding_and_working_are_disjoint_and_cover_live_states() -> None:
    assert not (set(WORKING) & HOLDING)
    assert set(WORKING) | HOLDING | TERMINAL == set(State)
