"""The job state machine: states, their outcomes, and the explicit transition table.

    AWAIT_DEMO -> CLASSIFY -> DETECT -> PROMPT -> PLAN -> EXECUTE -> DONE
    (any working or holding state) -> FAILED / ABORTED

Three holding states wait for the operator:

* ``CONFIRM_TASK``: the classifier was unsure (top probability below the cell's
  threshold). ``confirm`` takes the label, ``override`` sets the task, ``reject`` aborts.
* ``CONFIRM_PLAN``: the cell holds every job before execution. ``confirm`` executes,
  ``reject`` aborts.
* ``INTERRUPTED``: the daemon died while the job was executing. The robot may have
  moved, so nothing is sent again until an operator confirms; the job then captures
  the scene again, detects and plans afresh from where things are now.

Every transition is a (state, outcome) pair in :data:`TRANSITIONS`; anything else
raises :class:`TransitionError`.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping


class State(enum.StrEnum):
    AWAIT_DEMO = "AWAIT_DEMO"
    CLASSIFY = "CLASSIFY"
    CONFIRM_TASK = "CONFIRM_TASK"
    DETECT = "DETECT"
    PROMPT = "PROMPT"
    PLAN = "PLAN"
    CONFIRM_PLAN = "CONFIRM_PLAN"
    EXECUTE = "EXECUTE"
    INTERRUPTED = "INTERRUPTED"
    DONE = "DONE"
    FAILED = "FAILED"
    ABORTED = "ABORTED"


class Outcome(enum.StrEnum):
    OK = "ok"  # the stage did its work
    UNSURE = "unsure"  # the classifier is below the confidence threshold
    HOLD = "hold"  # the cell holds the job for confirmation before execution
    CONFIRM = "confirm"  # the operator confirms
    OVERRIDE = "override"  # the operator sets the task
    REJECT = "reject"  # the operator rejects
    CANCEL = "cancel"  # the operator cancels
    FAIL = "fail"  # the stage failed; the detail is the reason
    CRASH = "crash"  # the daemon restarted and found the job mid-execution


TERMINAL: frozenset[State] = frozenset({State.DONE, State.FAILED, State.ABORTED})
HOLDING: frozenset[State] = frozenset({State.CONFIRM_TASK, State.CONFIRM_PLAN, State.INTERRUPTED})
WORKING: tuple[State, ...] = (
    State.AWAIT_DEMO,
    State.CLASSIFY,
    State.DETECT,
    State.PROMPT,
    State.PLAN,
    State.EXECUTE,
)

_S, _O = State, Outcome

#: Each state's own outcomes (FAIL and CANCEL are added to every non-terminal state).
_DECLARED: Mapping[State, Mapping[Outcome, State]] = {
    _S.AWAIT_DEMO: {_O.OK: _S.CLASSIFY},
    _S.CLASSIFY: {_O.OK: _S.DETECT},
    _S.CONFIRM_TASK: {_O.CONFIRM: _S.DETECT, _O.OVERRIDE: _S.DETECT, _O.REJECT: _S.ABORTED},
    _S.DETECT: {_O.OK: _S.PROMPT},
    # the task is settled once the templates have read the demo (mlmd.choice)
    _S.PROMPT: {_O.OK: _S.PLAN, _O.UNSURE: _S.CONFIRM_TASK},
    _S.PLAN: {_O.OK: _S.EXECUTE, _O.HOLD: _S.CONFIRM_PLAN},
    _S.CONFIRM_PLAN: {_O.CONFIRM: _S.EXECUTE, _O.REJECT: _S.ABORTED},
    _S.EXECUTE: {_O.OK: _S.DONE, _O.CRASH: _S.INTERRUPTED},
    _S.INTERRUPTED: {_O.CONFIRM: _S.DETECT, _O.REJECT: _S.ABORTED},
}


def _table() -> dict[tuple[State, Outcome], State]:
    table: dict[tuple[State, Outcome], State] = {}
    for state, outcomes in _DECLARED.items():
        for outcome, target in outcomes.items():
            table[(state, outcome)] = target
        table[(state, Outcome.FAIL)] = State.FAILED
        table[(state, Outcome.CANCEL)] = State.ABORTED
    return table


#: The whole transition table: (state, outcome) -> next state.
TRANSITIONS: Mapping[tuple[State, Outcome], State] = _table()


class TransitionError(Exception):
    """A transition that the table does not declare."""


def outcomes_of(state: State) -> frozenset[Outcome]:
    """The outcomes ``state`` declares (empty for terminal states)."""
    return frozenset(o for (s, o) in TRANSITIONS if s == state)


def next_state(state: State, outcome: Outcome) -> State:
    """The state that ``outcome`` leads to from ``state``; raises if undeclared."""
    try:
        return TRANSITIONS[(state, outcome)]
    except KeyError:
        allowed = ", ".join(sorted(outcomes_of(state))) or "none (terminal state)"
        raise TransitionError(
            f"no transition from {state} on {outcome!r}; {state} declares: {allowed}"
        ) from None


def operator_outcome(state: State, action: str) -> Outcome:
    """The outcome of an operator's ``confirm``, ``override``, ``reject`` or ``cancel``
    on a job in ``state``, refused with a reason when the state does not take it."""
    try:
        outcome = Outcome(action)
    except ValueError:
        raise TransitionError(f"unknown operator action {action!r}") from None
    if outcome not in (Outcome.CONFIRM, Outcome.OVERRIDE, Outcome.REJECT, Outcome.CANCEL):
        raise TransitionError(f"{action!r} is not an operator action")
    next_state(state, outcome)
    return outcome
