"""The "rapid" robot backend: streams a plan to MlmdComm.mod on an IRB120 controller.

One ``execute`` is one TCP session (docs/protocol.md): connect, HELLO, then every plan
item as motion commands (a Move as timed MoveAbsJ points, a GripperCommand as one
gripper command, in plan order), never more in flight than the controller's queue
holds, and wait for the DONE of each. A heartbeat thread keeps the link alive and
notices a silent controller.

After a dropped link it reconnects and asks the controller what it has executed
(HELLO_ACK's last_done): executed commands are never sent again; the rest go out again
with new sequence numbers. A controller that restarted (another boot id) has lost its
queue and may have stopped anywhere: the run fails. Every failure stops the robot
(STOP, or the controller's own stop when the link is lost) and returns a report with
``completed=False`` and the reason. ``stop()`` may be called from any thread and sends
STOP at once.
"""

from __future__ import annotations

import contextlib
import itertools
import queue
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import parse
from mlmd.model import ExecutionReport, GripperCommand, JointTrajectory, Move, Plan
from mlmd.safety import ensure_safe

from . import units
from .protocol import (
    PROTOCOL_VERSION,
    Ack,
    Busy,
    Done,
    Error,
    FrameDecoder,
    Gripper,
    Heartbeat,
    Hello,
    HelloAck,
    Message,
    Point,
    ProtocolError,
    State,
    Status,
    Stop,
    encode,
)

NAME = "rapid"


@dataclass(frozen=True)
class RapidSettings:
    """``stages.backend.settings`` of a cell that uses the "rapid" backend."""

    host: str = "127.0.0.1"
    port: int = 11000
    connect_timeout_s: float = 2.0
    heartbeat_s: float = 0.1  # how often the PC sends HEARTBEAT
    heartbeat_timeout_s: float = 0.6  # silence after which either side gives the link up
    reply_timeout_s: float = 1.0  # a request unanswered this long means the link is gone
    reconnect_window_s: float = 5.0  # how long to try to get a lost link back
    gripper_dwell_s: float = 0.2  # wait after each gripper change (vacuum build-up)
    min_point_dt_s: float = 0.05  # trajectory samples closer than this are thinned out
    start_tolerance_deg: float = 1.0  # the robot must be this close to the plan's start
    stall_margin_s: float = 3.0  # no DONE for (longest point x 2 + this) fails the run

    def __post_init__(self) -> None:
        from mlmd.config import Invalid

        if not 0 < self.port < 65536:
            raise Invalid("port", f"expected a TCP port in 1..65535, got {self.port}")
        for key in ("connect_timeout_s", "heartbeat_s", "heartbeat_timeout_s", "reply_timeout_s"):
            if getattr(self, key) <= 0:
                raise Invalid(key, f"expected a number > 0, got {getattr(self, key)}")
        if self.heartbeat_timeout_s <= 2 * self.heartbeat_s:
            raise Invalid(
                "heartbeat_timeout_s",
                f"expected more than twice heartbeat_s ({self.heartbeat_s}), got {self.heartbeat_timeout_s}",
            )
        for key in ("reconnect_window_s", "gripper_dwell_s", "min_point_dt_s", "start_tolerance_deg"):
            if getattr(self, key) < 0:
                raise Invalid(key, f"expected a number >= 0, got {getattr(self, key)}")


# --------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class Command:
    """One motion command to send: a point or a gripper change, of plan item ``item``."""

    item: int
    point: tuple[tuple[float, ...], float, bool] | None = None  # joints deg, duration s, fine
    closed: bool = False
    dwell_s: float = 0.0

    def message(self, seq: int) -> Point | Gripper:
        if self.point is not None:
            joints, duration, fine = self.point
            return Point(seq, joints, duration, fine)
        return Gripper(seq, self.closed, self.dwell_s)

    @property
    def duration_s(self) -> float:
        return self.point[1] if self.point is not None else self.dwell_s


def thin_samples(times: np.ndarray, min_dt: float) -> list[int]:
    """Indices of the samples to send after the first (the start, where the robot is):
    each at least ``min_dt`` after the one before, always ending with the last sample."""
    n = len(times)
    keep: list[int] = []
    last = float(times[0])
    for i in range(1, n):
        if i == n - 1 or float(times[i]) - last >= min_dt:
            keep.append(i)
            last = float(times[i])
    if len(keep) >= 2 and float(times[keep[-1]] - times[keep[-2]]) < min_dt:
        del keep[-2]  # merge a short last interval into the one before
    return keep


def move_points(trajectory: JointTrajectory, min_dt: float) -> list[tuple[tuple[float, ...], float, bool]]:
    """A trajectory as (joints in degrees, time from the previous point, fine) points."""
    times = np.asarray(trajectory.times, dtype=float)
    q = np.asarray(trajectory.positions, dtype=float)
    keep = thin_samples(times, min_dt)
    out = []
    previous = 0
    for i in keep:
        out.append((units.joints_to_rapid(q[i]), float(times[i] - times[previous]), i == len(times) - 1))
        previous = i
    return out


def plan_commands(plan: Plan, settings: RapidSettings) -> list[Command]:
    """Every plan item as motion commands, in plan order."""
    out: list[Command] = []
    for index, item in enumerate(plan.items):
        if isinstance(item, Move):
            for point in move_points(item.trajectory, settings.min_point_dt_s):
                out.append(Command(index, point=point))
        elif isinstance(item, GripperCommand):
            out.append(Command(index, closed=item.closed, dwell_s=settings.gripper_dwell_s))
        else:
            raise StageError(f"plan item {index} is a {type(item).__name__}, expected Move or GripperCommand")
    return out


# --------------------------------------------------------------------------- the link


@dataclass(frozen=True)
class LinkLost:
    """Put in a link's event queue when it is gone."""

    reason: str


class Link:
    """A TCP connection to the controller: a reader thread feeding ``events``, a lock
    around writes (so STOP from another thread goes out between two frames), and a
    heartbeat thread started after the handshake."""

    def __init__(self, settings: RapidSettings, next_seq) -> None:  # type: ignore[no-untyped-def]
        self.settings = settings
        self.next_seq = next_seq
        self.events: queue.Queue = queue.Queue()
        self.alive = True
        self.last_rx = time.monotonic()
        self._lock = threading.Lock()
        self.sock = socket.create_connection((settings.host, settings.port), settings.connect_timeout_s)
        self.sock.settimeout(None)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._reader = threading.Thread(target=self._read, name="rapid-reader", daemon=True)
        self._reader.start()
        self._beater: threading.Thread | None = None

    def send(self, msg: Message) -> None:
        """Write one frame; a failed write loses the link (no exception)."""
        data = encode(msg)
        with self._lock:
            if not self.alive:
                return
            try:
                self.sock.sendall(data)
            except OSError as exc:
                self._lose_locked(f"send failed: {exc}")

    def lose(self, reason: str) -> None:
        with self._lock:
            self._lose_locked(reason)

    def _lose_locked(self, reason: str) -> None:
        if not self.alive:
            return
        self.alive = False
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
        self.events.put(LinkLost(reason))

    def close(self) -> None:
        self.lose("closed by the PC")

    def start_heartbeat(self) -> None:
        self._beater = threading.Thread(target=self._beat, name="rapid-heartbeat", daemon=True)
        self._beater.start()

    def _read(self) -> None:
        decoder = FrameDecoder()
        while self.alive:
            try:
                data = self.sock.recv(4096)
            except OSError as exc:
                self.lose(f"receive failed: {exc}")
                return
            if not data:
                self.lose("the controller closed the connection")
                return
            self.last_rx = time.monotonic()
            try:
                items = decoder.feed(data)
            except ProtocolError as exc:
                self.lose(f"unreadable stream from the controller: {exc.message}")
                return
            for item in items:
                self.events.put(item)

    def _beat(self) -> None:
        s = self.settings
        while self.alive:
            time.sleep(s.heartbeat_s)
            silent = time.monotonic() - self.last_rx
            if silent > s.heartbeat_timeout_s:
                self.lose(f"no frame from the controller for {silent:.2f} s")
                return
            self.send(Heartbeat(self.next_seq()))


# --------------------------------------------------------------------------- the run


class Abort(Exception):
    """The run cannot go on; the robot is to be stopped and the reason reported."""


@dataclass
class Run:
    """The state of one execute: what was sent, accepted and done."""

    commands: list[Command]
    boot_id: int = 0
    capacity: int = 1
    depth: int = 0
    next: int = 0  # index of the next command to send
    seq_of: dict[int, int] = field(default_factory=dict)  # command index -> seq it went out with
    index_of: dict[int, int] = field(default_factory=dict)  # seq -> command index
    done: set[int] = field(default_factory=set)  # command indices executed
    pending: tuple[int, int, float] | None = None  # (seq, command index, sent at) awaiting a reply
    retry_at: float = 0.0  # after BUSY: do not send before this
    last_progress: float = field(default_factory=time.monotonic)
    reconnects: int = 0
    resent: int = 0

    def first_not_done(self) -> int:
        return next((i for i in range(len(self.commands)) if i not in self.done), len(self.commands))


class RapidBackend(Component):
    """Executes plans on an IRB120 through MlmdComm.mod (or the fake controller)."""

    def __init__(self, context: ComponentContext) -> None:
        self.cell = context.cell
        self.settings: RapidSettings = parse(
            RapidSettings, dict(context.settings), file=context.cell.source, key="stages.backend.settings"
        )
        self._seq = itertools.count(1)
        self._seq_lock = threading.Lock()
        self._stop = threading.Event()
        self._link: Link | None = None

    # ----------------------------------------------------------------- interface

    def execute(self, plan: Plan, scene: object) -> ExecutionReport:
        """Stream ``plan`` to the controller; see the module docstring."""
        ensure_safe(plan, self.cell)  # defence in depth: the runner has checked it too
        commands = plan_commands(plan, self.settings)
        self._stop.clear()
        run = Run(commands)
        try:
            first = self._open_session()
        except (OSError, Abort) as exc:
            raise StageError(
                f"cannot start a session with the controller at "
                f"{self.settings.host}:{self.settings.port}: {exc}"
            ) from None
        try:
            run.boot_id, run.capacity, run.depth = first.boot_id, first.capacity, first.depth
            self._check_start(plan, first)
            self._stream(run)
        except Abort as exc:
            self._halt()
            return self._report(plan, run, False, str(exc))
        except BaseException:
            self._halt()
            raise
        finally:
            self._close()
        return self._report(plan, run, True, "")

    def stop(self) -> None:
        """Stop the robot now (from any thread): STOP goes out at once."""
        self._stop.set()
        link = self._link
        if link is not None:
            link.send(Stop(self._next_seq()))  # no-op if the link is down: then the robot stops anyway

    def deactivate(self) -> None:
        if self._link is not None:
            self.stop()
            self._close()

    # ----------------------------------------------------------------- session

    def _next_seq(self) -> int:
        with self._seq_lock:
            return next(self._seq)

    def _raise_seq_floor(self, floor: int) -> None:
        # seqs must stay above all the controller has accepted in this boot
        with self._seq_lock:
            current = next(self._seq)
            self._seq = itertools.count(max(current, floor + 1))

    def _open_session(self) -> HelloAck:
        """Connect, HELLO, check the answer, start the heartbeat."""
        s = self.settings
        link = Link(s, self._next_seq)
        hello_seq = self._next_seq()
        link.send(Hello(hello_seq, PROTOCOL_VERSION, round(s.heartbeat_timeout_s * 1000)))
        deadline = time.monotonic() + s.reply_timeout_s + s.connect_timeout_s
        while True:
            try:
                event = link.events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                link.close()
                raise Abort("no answer to HELLO") from None
            if isinstance(event, LinkLost):
                raise Abort(f"the link went down during the handshake: {event.reason}")
            if isinstance(event, Error):
                link.close()
                raise Abort(f"the controller refused HELLO: {event.code.name}: {event.message}")
            if isinstance(event, HelloAck) and event.seq == hello_seq:
                break
        if event.version != PROTOCOL_VERSION:
            link.close()
            raise Abort(f"the controller speaks protocol {event.version}, mlmd speaks {PROTOCOL_VERSION}")
        self._raise_seq_floor(event.last_accepted)
        link.start_heartbeat()
        self._link = link
        return event

    def _check_start(self, plan: Plan, hello: HelloAck) -> None:
        moves = plan.moves()
        start = units.joints_to_rapid(moves[0].trajectory.positions[0])
        gap = max(abs(a - b) for a, b in zip(start, hello.joints_deg, strict=True))
        if gap > self.settings.start_tolerance_deg:
            raise StageError(
                f"the robot stands at {[round(v, 2) for v in hello.joints_deg]} deg, the plan starts at "
                f"{[round(v, 2) for v in start]} deg ({gap:.2f} deg apart, tolerance "
                f"{self.settings.start_tolerance_deg}); nothing was sent"
            )

    def _close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            link.close()

    def _halt(self) -> None:
        """Stop the robot: STOP, and wait briefly for its ACK. If the link is down the
        controller has stopped by itself (it stops whenever it loses the PC)."""
        link = self._link
        if link is None or not link.alive:
            return
        seq = self._next_seq()
        link.send(Stop(seq))
        deadline = time.monotonic() + self.settings.reply_timeout_s
        while link.alive and time.monotonic() < deadline:
            try:
                event = link.events.get(timeout=0.05)
            except queue.Empty:
                continue
            if isinstance(event, Ack) and event.seq == seq:
                return

    # ----------------------------------------------------------------- streaming

    def _stream(self, run: Run) -> None:
        s = self.settings
        while len(run.done) < len(run.commands):
            if self._stop.is_set():
                raise Abort("stopped on request (cancel, SIGTERM or operator); the robot was sent STOP")
            link = self._link
            assert link is not None
            now = time.monotonic()
            self._maybe_send(run, link, now)
            try:
                event = link.events.get(timeout=0.02)
            except queue.Empty:
                event = None
            if isinstance(event, LinkLost):
                self._reconnect(run, event.reason)
                continue
            if event is not None:
                self._handle(run, event)
            now = time.monotonic()
            if run.pending is not None and now - run.pending[2] > s.reply_timeout_s:
                link.lose(f"no reply to seq {run.pending[0]} within {s.reply_timeout_s} s")
            elif self._outstanding(run) and now - run.last_progress > self._stall_limit(run):
                raise Abort(
                    f"no progress for {now - run.last_progress:.1f} s: the controller reports "
                    f"queue depth {run.depth} but finishes nothing"
                )

    def _maybe_send(self, run: Run, link: Link, now: float) -> None:
        if run.pending is not None or run.next >= len(run.commands) or now < run.retry_at:
            return
        if run.depth >= run.capacity:
            return  # flow control: wait for a DONE
        index = run.next
        seq = self._next_seq()
        run.pending = (seq, index, now)
        run.seq_of[index] = seq
        run.index_of[seq] = index
        link.send(run.commands[index].message(seq))

    def _outstanding(self, run: Run) -> bool:
        return any(i not in run.done for i in run.seq_of)

    def _stall_limit(self, run: Run) -> float:
        waiting = [run.commands[i].duration_s for i in run.seq_of if i not in run.done]
        return 2 * max(waiting, default=0.0) + self.settings.stall_margin_s

    def _handle(self, run: Run, event: object) -> None:
        pending_seq = run.pending[0] if run.pending else None
        if isinstance(event, Ack):
            if event.seq == pending_seq:
                run.next = run.pending[1] + 1  # type: ignore[index]
                run.pending = None
                run.last_progress = time.monotonic()
            run.depth = event.depth
        elif isinstance(event, Busy):
            if event.seq == pending_seq:
                index = run.pending[1]  # type: ignore[index]
                del run.seq_of[index], run.index_of[event.seq]
                run.pending = None
                run.retry_at = time.monotonic() + 0.02
            run.depth = event.depth
        elif isinstance(event, Done):
            index = run.index_of.get(event.seq)
            if index is None:
                raise Abort(f"DONE for seq {event.seq}, which this run never sent")
            run.done.add(index)
            run.depth = event.depth
            run.last_progress = time.monotonic()
            run.retry_at = 0.0
        elif isinstance(event, Status):
            run.depth = event.depth
            if event.state in (State.STOPPED, State.FAULT) and self._outstanding(run) and run.pending is None:
                raise Abort(f"the controller reports {event.state.name} with motions outstanding")
        elif isinstance(event, Error):
            what = f"seq {event.seq}" if event.seq else "the stream"
            raise Abort(f"the controller refused {what}: {event.code.name}: {event.message}")
        elif isinstance(event, ProtocolError):
            raise Abort(f"unreadable frame from the controller: {event.message}")

    def _reconnect(self, run: Run, reason: str) -> None:
        """Get the link back and resume after what the controller has executed."""
        s = self.settings
        self._close()
        deadline = time.monotonic() + s.reconnect_window_s
        backoff = 0.05
        last_error = reason
        while True:
            if self._stop.is_set():
                raise Abort("stopped on request while the link was down; the controller stops on link loss")
            if time.monotonic() > deadline:
                raise Abort(
                    f"link lost ({reason}) and not back within {s.reconnect_window_s} s "
                    f"(last try: {last_error}); the controller stops the robot when it loses the PC"
                )
            try:
                hello = self._open_session()
                break
            except (OSError, Abort) as exc:
                last_error = str(exc)
                time.sleep(backoff)
                backoff = min(0.5, backoff * 2)
        run.reconnects += 1
        if hello.boot_id != run.boot_id:
            raise Abort(
                f"the controller restarted while the link was down (boot id {run.boot_id:#x} -> "
                f"{hello.boot_id:#x}): its queue is lost and the robot stopped mid-plan"
            )
        for index, seq in list(run.seq_of.items()):
            if seq <= hello.last_done:
                run.done.add(index)
            elif hello.depth == 0 or seq > hello.last_accepted:
                # cleared by the controller's stop, or never accepted: it goes out again
                del run.seq_of[index]
                run.index_of.pop(seq, None)
        run.pending = None
        run.depth = hello.depth
        not_sent = [i for i in range(len(run.commands)) if i not in run.seq_of]
        run.resent += sum(1 for i in not_sent if i < run.next)
        run.next = not_sent[0] if not_sent else len(run.commands)
        run.last_progress = time.monotonic()

    # ----------------------------------------------------------------- report

    def _report(self, plan: Plan, run: Run, completed: bool, reason: str) -> ExecutionReport:
        last_of: dict[int, int] = {}
        for index, command in enumerate(run.commands):
            last_of[command.item] = index
        executed = 0
        for item in range(len(plan.items)):
            if item in last_of and last_of[item] in run.done:
                executed += 1
            else:
                break
        detail = reason or "every plan item executed"
        detail += (
            f" ({executed}/{len(plan.items)} items, {len(run.done)}/{len(run.commands)} commands, "
            f"{run.reconnects} reconnect(s), {run.resent} command(s) sent again after being cleared)"
        )
        return ExecutionReport(
            backend=NAME,
            completed=completed and executed == len(plan.items),
            items_executed=executed,
            items_total=len(plan.items),
            detail=detail,
        )


def make_backend(context: ComponentContext) -> RapidBackend:
    """The factory registered as the "rapid" backend."""
    return RapidBackend(context)
