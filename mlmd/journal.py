"""The durable journal: every job and every transition, in SQLite (WAL) under the state dir.

A transition is written, and committed, *before* it takes effect: the daemon journals
"CLASSIFY -> DETECT" and only then starts detecting. After a crash the last journaled
state of a job is therefore the state it must resume in, and a job found in EXECUTE is
one whose motion may have reached the robot.

Transitions are compare-and-set on the job's current state, so an operator's command
arriving on the control socket can never race the job loop into an undeclared path.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mlmd.machine import TERMINAL, Outcome, State, next_state

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    origin TEXT NOT NULL,
    request TEXT NOT NULL,
    state TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS transitions (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(id),
    at REAL NOT NULL,
    from_state TEXT,
    outcome TEXT NOT NULL,
    to_state TEXT NOT NULL,
    detail TEXT NOT NULL DEFAULT '',
    data TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS transitions_job ON transitions(job_id, seq);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state);
"""


class StaleTransition(Exception):
    """The job was no longer in the state the transition started from."""


@dataclass(frozen=True)
class JobRecord:
    """A job as the journal holds it."""

    id: str
    state: State
    created_at: float
    updated_at: float
    origin: str
    request: Mapping[str, Any]
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "state": str(self.state),
            "created_at": self.created_at,
            "updated_at": self.updated_at,
            "origin": self.origin,
            "request": dict(self.request),
            "reason": self.reason,
        }


@dataclass(frozen=True)
class TransitionRecord:
    seq: int
    job_id: str
    at: float
    from_state: State | None
    outcome: str
    to_state: State
    detail: str
    data: Mapping[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "at": self.at,
            "from": str(self.from_state) if self.from_state else None,
            "outcome": self.outcome,
            "to": str(self.to_state),
            "detail": self.detail,
            "data": dict(self.data),
        }


class Journal:
    """The job journal in ``path`` (an SQLite file, WAL mode, synchronous=FULL)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        # FULL: a committed transition survives power loss, not only a killed process.
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA busy_timeout=5000")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # ----------------------------------------------------------------- writing

    def create_job(self, job_id: str, origin: str, request: Mapping[str, Any]) -> JobRecord:
        """Record a new job in AWAIT_DEMO."""
        now = time.time()
        with self._lock, self._db:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute(
                "INSERT INTO jobs (id, created_at, updated_at, origin, request, state) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (job_id, now, now, origin, json.dumps(dict(request)), State.AWAIT_DEMO),
            )
            self._db.execute(
                "INSERT INTO transitions (job_id, at, from_state, outcome, to_state, detail) "
                "VALUES (?, ?, NULL, 'created', ?, ?)",
                (job_id, now, State.AWAIT_DEMO, f"submitted via {origin}"),
            )
        return self.get(job_id)

    def transition(
        self,
        job_id: str,
        from_state: State,
        outcome: Outcome,
        detail: str = "",
        data: Mapping[str, Any] | None = None,
    ) -> State:
        """Journal ``from_state --outcome--> next`` and return the next state.

        Raises :class:`mlmd.machine.TransitionError` for an undeclared transition and
        :class:`StaleTransition` if the job is no longer in ``from_state``.
        """
        to_state = next_state(from_state, outcome)
        now = time.time()
        with self._lock, self._db:
            self._db.execute("BEGIN IMMEDIATE")
            row = self._db.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                raise KeyError(f"no job {job_id!r}")
            if row[0] != from_state:
                raise StaleTransition(f"job {job_id} is in {row[0]}, not {from_state}")
            reason = detail if to_state in (State.FAILED, State.ABORTED, State.INTERRUPTED) else ""
            self._db.execute(
                "UPDATE jobs SET state = ?, updated_at = ?, reason = ? WHERE id = ?",
                (to_state, now, reason, job_id),
            )
            self._db.execute(
                "INSERT INTO transitions (job_id, at, from_state, outcome, to_state, detail, data) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (job_id, now, from_state, outcome, to_state, detail, json.dumps(dict(data or {}))),
            )
        return to_state

    # ----------------------------------------------------------------- reading

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    @staticmethod
    def _job(row: tuple) -> JobRecord:
        return JobRecord(row[0], State(row[5]), row[1], row[2], row[3], json.loads(row[4]), row[6])

    _JOB_COLUMNS = "id, created_at, updated_at, origin, request, state, reason"

    def get(self, job_id: str) -> JobRecord:
        rows = self._query(f"SELECT {self._JOB_COLUMNS} FROM jobs WHERE id = ?", (job_id,))
        if not rows:
            raise KeyError(f"no job {job_id!r}")
        return self._job(rows[0])

    def find(self, job_id: str) -> JobRecord | None:
        try:
            return self.get(job_id)
        except KeyError:
            return None

    def jobs(self, limit: int = 50) -> list[JobRecord]:
        """The newest jobs first."""
        rows = self._query(
            f"SELECT {self._JOB_COLUMNS} FROM jobs ORDER BY created_at DESC, id DESC LIMIT ?", (limit,)
        )
        return [self._job(r) for r in rows]

    def unfinished(self) -> list[JobRecord]:
        """Jobs not in a terminal state, oldest first (the order they run in)."""
        marks = ",".join("?" * len(TERMINAL))
        rows = self._query(
            f"SELECT {self._JOB_COLUMNS} FROM jobs WHERE state NOT IN ({marks}) ORDER BY created_at, id",
            tuple(str(s) for s in TERMINAL),
        )
        return [self._job(r) for r in rows]

    def transitions(self, job_id: str) -> list[TransitionRecord]:
        rows = self._query(
            "SELECT seq, job_id, at, from_state, outcome, to_state, detail, data FROM transitions "
            "WHERE job_id = ? ORDER BY seq",
            (job_id,),
        )
        return [
            TransitionRecord(
                r[0], r[1], r[2], State(r[3]) if r[3] else None, r[4], State(r[5]), r[6], json.loads(r[7])
            )
            for r in rows
        ]

    def last_data(self, job_id: str, outcome: Outcome) -> Mapping[str, Any] | None:
        """The data of the job's latest transition with ``outcome`` (an operator's override)."""
        rows = self._query(
            "SELECT data FROM transitions WHERE job_id = ? AND outcome = ? ORDER BY seq DESC LIMIT 1",
            (job_id, str(outcome)),
        )
        return json.loads(rows[0][0]) if rows else None

    def counts(self) -> dict[str, int]:
        return {state: n for state, n in self._query("SELECT state, COUNT(*) FROM jobs GROUP BY state")}
