"""The service loop, ``mlmd serve``: inbox, control socket, watchdog, signals.

One job loop (the main thread) runs one stage at a time, oldest unfinished job first,
and feeds the systemd watchdog between stages, so a hung stage trips the watchdog. The
control socket runs on its own thread and only journals operator decisions or asks the
loop (and, when executing, the backend) to stop.

State directory layout::

    daemon.lock     held (flock) for the daemon's lifetime: a second daemon is refused
    journal.db      the SQLite journal (WAL)
    control.sock    the control socket (unless the config puts it elsewhere)
    inbox/          job folders dropped by operators or tools
    jobs/<id>/      each job's record: input/, stages/, prompt and run artifacts
    data/<stage>/   components' own files
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import structlog

from mlmd import jobfiles
from mlmd.config import CellConfig, ConfigError
from mlmd.inbox import complete_folders, take
from mlmd.jobfiles import JobStore
from mlmd.journal import Journal
from mlmd.machine import HOLDING, Outcome, State
from mlmd.plugins import Plugins
from mlmd.runner import JobRunner, build_components
from mlmd.sdnotify import Notifier

log = structlog.get_logger("mlmd.daemon")


class DaemonError(Exception):
    """The daemon cannot start (state directory locked, bad config)."""


def resolve_state_dir(cell: CellConfig, override: Path | None = None) -> Path:
    """The state directory: the CLI's, the config's, systemd's $STATE_DIRECTORY, or ~/.local."""
    if override is not None:
        return override
    if cell.daemon.state_dir is not None:
        return cell.daemon.state_dir
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    return Path.home() / ".local" / "state" / "mlmd"


def control_socket_path(cell: CellConfig, state_dir: Path) -> Path:
    return state_dir / cell.daemon.control_socket


class StateLock:
    """An exclusive flock on ``<state_dir>/daemon.lock``, naming the holder when refused."""

    def __init__(self, state_dir: Path) -> None:
        self.path = state_dir / "daemon.lock"
        self._fd: int | None = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o640)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DaemonError(
                f"another mlmd daemon (pid {holder}) is using the state directory {self.path.parent}"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class Daemon:
    """The cell controller service."""

    def __init__(self, cell: CellConfig, plugins: Plugins, state_dir: Path | None = None) -> None:
        self.cell = cell
        self.plugins = plugins
        self.state_dir = resolve_state_dir(cell, state_dir)
        self.inbox = self.state_dir / cell.daemon.inbox
        self.socket_path = control_socket_path(cell, self.state_dir)
        self.notifier = Notifier()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._lock = StateLock(self.state_dir)
        self.runner: JobRunner | None = None
        self._control: Any = None
        self._components: dict[str, Any] = {}
        self._last_ping = 0.0

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Lock the state dir, open the journal, build the cell, recover, listen."""
        from mlmd.control import ControlServer

        self._lock.acquire()
        try:
            journal = Journal(self.state_dir / "journal.db")
            store = JobStore(self.state_dir / "jobs")
            self.inbox.mkdir(parents=True, exist_ok=True)
            self._components = build_components(self.cell, self.plugins, self.state_dir / "data")
            for component in self._components.values():
                getattr(component, "activate", lambda: None)()
            self.runner = JobRunner(self.cell, self.plugins, journal, store, self._components, self._ping)
            for job_id in self.runner.recover():
                log.warning("job_interrupted", job_id=job_id)
            self._control = ControlServer(self.socket_path, self.handle)
            self._control.start()
        except BaseException:
            self._deactivate()
            self._lock.release()
            raise
        pending = len(journal.unfinished())
        log.info(
            "daemon_ready",
            cell=self.cell.name,
            state_dir=str(self.state_dir),
            unfinished=pending,
            socket=str(self.socket_path),
        )
        self.notifier.ready(f"cell {self.cell.name}: {pending} unfinished jobs")

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop the loop and bring the robot to a safe stop at once (signal-safe enough:
        sets flags and asks the backend to stop)."""
        if self._stop.is_set():
            return
        log.info("daemon_stopping", reason=reason)
        self.notifier.stopping()
        self._stop.set()
        self._wake.set()
        if self.runner is not None:
            self.runner.shutting_down = True
            self.runner.stop_robot()

    def serve_forever(self) -> None:
        """Run the job loop until :meth:`request_stop`, then shut down cleanly."""
        signal.signal(signal.SIGTERM, lambda *_: self.request_stop("SIGTERM"))
        signal.signal(signal.SIGINT, lambda *_: self.request_stop("SIGINT"))
        try:
            while not self._stop.is_set():
                self._ping()
                self.intake()
                job_id = self.next_job()
                if job_id is None:
                    self._wake.wait(0.25)
                    self._wake.clear()
                    continue
                self.runner.step(job_id)  # type: ignore[union-attr]
        finally:
            self.close()

    def close(self) -> None:
        if self._control is not None:
            self._control.close()
            self._control = None
        self._deactivate()
        if self.runner is not None:
            self.runner.journal.close()
        self._lock.release()
        log.info("daemon_stopped")

    def _deactivate(self) -> None:
        for component in self._components.values():
            try:
                getattr(component, "deactivate", lambda: None)()
                getattr(component, "shutdown", lambda: None)()
            except Exception:
                log.exception("component_shutdown_failed")
        self._components = {}

    def _ping(self) -> None:
        now = time.monotonic()
        if now - self._last_ping >= 1.0:
            self.notifier.watchdog()
            self._last_ping = now

    # ----------------------------------------------------------------- jobs

    def next_job(self) -> str | None:
        """The oldest job that has work to do (not terminal, not held for the operator)."""
        for record in self.runner.journal.unfinished():  # type: ignore[union-attr]
            if record.state not in HOLDING:
                return record.id
        return None

    def intake(self) -> list[str]:
        """Take every complete inbox folder as a new job."""
        taken = []
        for folder in complete_folders(self.inbox, self.cell.jobs.inbox_settle_s):
            job_id = jobfiles.new_job_id()
            try:
                take(folder, self.runner.store.input_folder(job_id))  # type: ignore[union-attr]
            except OSError as exc:
                log.warning("inbox_take_failed", folder=str(folder), error=str(exc))
                continue
            self._create(job_id, "inbox", name=folder.name)
            taken.append(job_id)
        return taken

    def submit(self, folder: Path, nouns: list[str] | None = None, task: int | None = None) -> str:
        """A job from a folder given on the control socket: copied, the original kept."""
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"{folder}: not a folder (a job folder holds demo.mp4, scene_rgb.png, ...)")
        job_id = jobfiles.new_job_id()
        destination = self.runner.store.input_folder(job_id)  # type: ignore[union-attr]
        shutil.copytree(folder, destination)
        overrides = {"nouns": nouns, "task": task}
        self._create(job_id, "socket", name=folder.name, overrides=overrides)
        self._wake.set()
        return job_id

    def _create(self, job_id: str, origin: str, name: str, overrides: dict | None = None) -> None:
        runner = self.runner
        assert runner is not None
        folder = runner.store.input_folder(job_id)
        try:
            request = jobfiles.read_job_options(folder)
            error = None
        except ConfigError as exc:
            request, error = {}, str(exc)
        for key, value in (overrides or {}).items():
            if value:
                request[key] = value
        request["name"] = name
        runner.journal.create_job(job_id, origin, request)
        log.info("job_created", job_id=job_id, origin=origin, name=name)
        if error:
            runner.journal.transition(job_id, State.AWAIT_DEMO, Outcome.FAIL, error)
            log.warning("job_rejected", job_id=job_id, reason=error)

    # ----------------------------------------------------------------- control

    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        """Answer one control-socket request (runs on the control thread)."""
        runner = self.runner
        assert runner is not None
        op = request["op"]
        if op == "status":
            return {
                "pid": os.getpid(),
                "cell": self.cell.name,
                "config": str(self.cell.source),
                "state_dir": str(self.state_dir),
                "jobs": runner.journal.counts(),
                "components": {k: getattr(self.cell.stages, k).use for k in self._components},
            }
        if op == "jobs":
            return {"jobs": [r.as_dict() for r in runner.journal.jobs(int(request.get("limit", 50)))]}
        if op == "job":
            record = runner.journal.get(_job_id(request))
            return {
                "job": record.as_dict(),
                "transitions": [t.as_dict() for t in runner.journal.transitions(record.id)],
            }
        if op == "submit":
            task = request.get("task")
            job_id = self.submit(
                Path(str(request.get("folder", ""))),
                request.get("nouns"),
                int(task) if task is not None else None,
            )
            return {"job": job_id}
        if op in ("confirm", "override", "reject", "cancel"):
            task = request.get("task")
            state = runner.operator(_job_id(request), op, int(task) if task is not None else None)
            self._wake.set()
            return {"state": str(state)}
        raise ValueError(
            f"unknown op {op!r}; expected status, jobs, job, submit, confirm, override, reject or cancel"
        )


def _job_id(request: dict[str, Any]) -> str:
    job = request.get("job")
    if not isinstance(job, str) or not job:
        raise ValueError("this request needs 'job': a job id")
    return job
