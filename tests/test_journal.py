from __future__ import annotations

from pathlib import Path

import pytest

from mlmd.journal import Journal, StaleTransition
from mlmd.machine import Outcome, State, TransitionError


def test_transitions_are_recorded_in_order_with_reasons(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "journal.db")
    journal.create_job("a", "inbox", {"nouns": ["dax"]})
    assert journal.transition("a", State.AWAIT_DEMO, Outcome.OK, "demo ok") == State.CLASSIFY
    assert journal.transition("a", State.CLASSIFY, Outcome.FAIL, "bad video", {"x": 1}) == State.FAILED
    record = journal.get("a")
    assert record.state == State.FAILED
    assert record.reason == "bad video"
    assert record.request == {"nouns": ["dax"]}
    steps = journal.transitions("a")
    assert [(t.from_state, t.outcome, t.to_state) for t in steps] == [
        (None, "created", State.AWAIT_DEMO),
        (State.AWAIT_DEMO, "ok", State.CLASSIFY),
        (State.CLASSIFY, "fail", State.FAILED),
    ]
    assert steps[-1].data == {"x": 1}
    assert steps[0].at <= steps[1].at <= steps[2].at


def test_compare_and_set_refuses_a_stale_state(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "journal.db")
    journal.create_job("a", "socket", {})
    journal.transition("a", State.AWAIT_DEMO, Outcome.OK)
    with pytest.raises(StaleTransition):
        journal.transition("a", State.AWAIT_DEMO, Outcome.OK)
    with pytest.raises(TransitionError):
        journal.transition("a", State.CLASSIFY, Outcome.CONFIRM)
    assert journal.get("a").state == State.CLASSIFY


def test_survives_reopening_and_lists_unfinished(tmp_path: Path) -> None:
    path = tmp_path / "journal.db"
    journal = Journal(path)
    for job in ("a", "b", "c"):
        journal.create_job(job, "inbox", {})
    journal.transition("b", State.AWAIT_DEMO, Outcome.CANCEL, "operator")
    journal.close()
    again = Journal(path)
    assert [r.id for r in again.unfinished()] == ["a", "c"]
    assert again.get("b").state == State.ABORTED
    assert again.counts() == {"AWAIT_DEMO": 2, "ABORTED": 1}
    assert again._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_unknown_job(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "journal.db")
    with pytest.raises(KeyError):
        journal.get("nope")
    assert journal.find("nope") is None
