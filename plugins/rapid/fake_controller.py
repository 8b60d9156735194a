"""A fake IRB120 controller that speaks mlmd's RAPID protocol and fails like a real one.

It is the hardware-in-the-loop fake of the tests and of ``mlmd fake-controller``: an
asyncio TCP server that behaves as MlmdComm.mod and MlmdMotion.mod do on a controller
(docs/protocol.md). It keeps a motion queue of fixed capacity, moves a simulated arm
within the IRB120's joint and speed limits (optionally faster than real time), refuses
what the real one refuses (out-of-limit targets, too-fast points, bad frames, a wrong
version, a repeated sequence number) and stops and clears its path when the PC is lost.

Faults are injected on demand (:class:`Faults`): split and merged frames, delayed
replies, a dropped connection, a controller restart, a motion fault, BUSY replies, a
controller that stops answering. Each one-shot fault fires once per controller.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field, fields

import numpy as np

from mlmd.config import IRB120_LIMITS_DEG, IRB120_SPEEDS_DEG_S

from .protocol import (
    PROTOCOL_VERSION,
    Ack,
    Busy,
    Done,
    Error,
    ErrorCode,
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

MIN_HEARTBEAT_S, MAX_HEARTBEAT_S = 0.05, 10.0
#: before a HELLO the controller waits this long for one
HELLO_WAIT_S = 5.0
MAX_POINT_S, MAX_DWELL_S = 300.0, 10.0


@dataclass(frozen=True)
class Faults:
    """Faults to inject. Counts are of motion commands (POINT, GRIPPER) received."""

    split: bool = False  # every reply written in three pieces, with pauses between
    merge: bool = False  # replies held back and written several in one segment
    delay_s: float = 0.0  # every reply sent this much later
    drop_after: int | None = None  # drop the link after the Nth motion command (once)
    restart_after: int | None = None  # restart the controller after the Nth (once)
    restart_s: float = 0.3  # how long a restart refuses connections
    error_after: int | None = None  # a motion fault while executing the Nth (once)
    busy: int = 0  # answer BUSY to this many motion commands, from the 2nd on
    silent_after: int | None = None  # stop answering after the Nth, until the next link (once)

    @staticmethod
    def parse(text: str) -> Faults:
        """Parse ``"split,delay_s=0.05,drop_after=4"``; ValueError names a bad entry."""
        kinds = {f.name: f for f in fields(Faults)}
        values: dict[str, object] = {}
        for entry in filter(None, (e.strip() for e in text.split(","))):
            name, _, raw = entry.partition("=")
            name = name.strip().replace("-", "_")
            if name not in kinds:
                raise ValueError(f"unknown fault {name!r}; expected one of {', '.join(kinds)}")
            if kinds[name].type == "bool":
                if raw:
                    raise ValueError(f"fault {name!r} takes no value")
                values[name] = True
                continue
            if not raw:
                raise ValueError(f"fault {name!r} needs a value, as in {name}=3")
            try:
                number = float(raw) if kinds[name].type == "float" else int(raw)
            except ValueError:
                raise ValueError(f"fault {name!r}: expected a number, got {raw!r}") from None
            if number < 0:
                raise ValueError(f"fault {name!r}: expected a number >= 0, got {raw!r}")
            values[name] = number
        return Faults(**values)  # type: ignore[arg-type]


@dataclass(frozen=True)
class FakeConfig:
    """The simulated controller: the IRB120's limits, its queue, time scale and faults."""

    limits_deg: tuple[tuple[float, float], ...] = IRB120_LIMITS_DEG
    max_speed_deg_s: tuple[float, ...] = IRB120_SPEEDS_DEG_S
    speed_tolerance: float = 0.02
    capacity: int = 16
    time_scale: float = 1.0  # wall seconds per robot second: 0.05 runs 20x real time
    home_deg: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0)
    faults: Faults = field(default_factory=Faults)
    tick_s: float = 0.005

    def __post_init__(self) -> None:
        if not 1 <= self.capacity <= 0xFFFF:
            raise ValueError(f"capacity must be in 1..65535, got {self.capacity}")
        if self.time_scale <= 0:
            raise ValueError(f"time_scale must be > 0, got {self.time_scale}")
        if len(self.home_deg) != 6 or not self._within(self.home_deg):
            raise ValueError(f"home_deg must be 6 angles within the limits, got {self.home_deg}")

    def _within(self, joints: tuple[float, ...]) -> bool:
        return all(lo <= v <= hi for v, (lo, hi) in zip(joints, self.limits_deg, strict=True))


@dataclass
class _Link:
    """One PC connection and its ordered outbox."""

    writer: asyncio.StreamWriter
    outbox: asyncio.Queue = field(default_factory=asyncio.Queue)
    hello: bool = False
    heartbeat_s: float = HELLO_WAIT_S
    silent: bool = False
    closed: bool = False
    task: asyncio.Task | None = None

    def abort(self) -> None:
        self.closed = True
        self.writer.transport.abort()


class FakeController:
    """The simulated controller. Run it in an event loop with :meth:`start`, or in a
    background thread with :func:`running_fake_controller`.

    What it did is kept for tests: ``executed`` (kind, seq, target) of every completed
    motion command in order, ``aborted`` (seqs of commands cut short), ``accepted``
    (every seq queued), ``events`` (stops, link losses, restarts, with reasons).
    """

    def __init__(self, config: FakeConfig | None = None) -> None:
        self.config = config or FakeConfig()
        self.joints = np.array(self.config.home_deg, dtype=float)
        self.gripper_closed = False
        self.boot_id = random.getrandbits(32)
        self.state = State.IDLE
        self.last_accepted = 0
        self.last_done = 0
        self.executed: list[tuple[str, int, tuple[float, ...] | bool]] = []
        self.aborted: list[int] = []
        self.accepted: list[int] = []
        self.events: list[tuple[str, str]] = []
        self.port = 0
        self._queue: deque[Point | Gripper] = deque()
        self._planned_end = self.joints.copy()
        self._generation = 0  # bumped by every stop: a running motion sees it and ends
        self._wake: asyncio.Event | None = None
        self._link: _Link | None = None
        self._server: asyncio.base_events.Server | None = None
        self._executor: asyncio.Task | None = None
        self._received = 0
        self._busy_left = self.config.faults.busy
        self._fired: set[str] = set()
        self._fault_seq: int | None = None
        self._restarting_until = 0.0

    # ----------------------------------------------------------------- lifecycle

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Listen on ``host:port`` (0: any free port); return the bound port."""
        self._wake = asyncio.Event()
        self._server = await asyncio.start_server(self._serve, host, port)
        self.port = self._server.sockets[0].getsockname()[1]
        self._executor = asyncio.create_task(self._run_queue())
        return self.port

    async def close(self) -> None:
        """Stop serving, stop the robot and drop the link."""
        if self._link:
            self._link.abort()
        if self._server:
            self._server.close()
        if self._executor:
            self._executor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._executor

    def call(self, fn, *args):  # type: ignore[no-untyped-def]
        """Run ``fn(*args)`` in the loop of a controller started by
        :func:`running_fake_controller`, from another thread; return its result."""

        async def go():  # type: ignore[no-untyped-def]
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(go(), self._loop).result(5)  # type: ignore[attr-defined]

    @property
    def depth(self) -> int:
        return len(self._queue)

    # ----------------------------------------------------------------- robot

    def _stop_robot(self, reason: str, state: State = State.STOPPED) -> None:
        # StopMove; ClearPath: the running motion ends where it is, the queue is emptied.
        self._generation += 1
        self._queue.clear()
        self._planned_end = self.joints.copy()
        self.state = state
        self.events.append(("stop", reason))

    def _refusal(self, msg: Point | Gripper) -> tuple[ErrorCode, str] | None:
        if msg.seq <= self.last_accepted:
            return ErrorCode.SEQUENCE, f"seq {msg.seq} not above the last accepted {self.last_accepted}"
        if isinstance(msg, Gripper):
            if not 0 <= msg.dwell_s <= MAX_DWELL_S:
                return ErrorCode.BAD_FRAME, f"dwell {msg.dwell_s} s outside 0..{MAX_DWELL_S}"
            return None
        if not (math.isfinite(msg.duration_s) and 0 < msg.duration_s <= MAX_POINT_S):
            return ErrorCode.BAD_FRAME, f"duration {msg.duration_s} s outside (0, {MAX_POINT_S}]"
        target = np.asarray(msg.joints_deg, dtype=float)
        for j, (v, (lo, hi)) in enumerate(zip(target, self.config.limits_deg, strict=True)):
            if not (math.isfinite(v) and lo <= v <= hi):
                return ErrorCode.JOINT_LIMIT, f"axis {j + 1} target {v:.2f} deg outside [{lo}, {hi}]"
        speed = np.abs(target - self._planned_end) / msg.duration_s
        for j, (v, vmax) in enumerate(zip(speed, self.config.max_speed_deg_s, strict=True)):
            if v > vmax * (1 + self.config.speed_tolerance):
                return ErrorCode.SPEED_LIMIT, f"axis {j + 1} needs {v:.1f} deg/s, max {vmax}"
        return None

    async def _run_queue(self) -> None:
        assert self._wake is not None
        while True:
            if not self._queue:
                if self.state is State.MOVING:
                    self.state = State.IDLE
                self._wake.clear()
                await self._wake.wait()
                continue
            cmd = self._queue.popleft()
            generation = self._generation
            if not await self._execute(cmd, generation):
                continue
            self.last_done = cmd.seq
            kind, value = ("point", cmd.joints_deg) if isinstance(cmd, Point) else ("gripper", cmd.closed)
            self.executed.append((kind, cmd.seq, value))
            state = State.MOVING if self._queue else State.IDLE
            self._send(Done(cmd.seq, self.depth, state, self._joints()))

    async def _execute(self, cmd: Point | Gripper, generation: int) -> bool:
        """Run one command; False if a stop cut it short."""
        scale = self.config.time_scale
        if isinstance(cmd, Gripper):
            self.gripper_closed = cmd.closed
            return await self._wait(cmd.dwell_s * scale, generation, cmd.seq)
        start, target = self.joints.copy(), np.asarray(cmd.joints_deg, dtype=float)
        wall = cmd.duration_s * scale
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        faulty = cmd.seq == self._fault_seq
        while True:
            await asyncio.sleep(min(self.config.tick_s, wall))
            if generation != self._generation:
                self.aborted.append(cmd.seq)
                return False
            fraction = min(1.0, (loop.time() - t0) / wall)
            self.joints = start + fraction * (target - start)
            if faulty and fraction >= 0.5:
                self._fault_seq = None
                self.aborted.append(cmd.seq)
                self._stop_robot("motion supervision", State.FAULT)
                self._send(Error(cmd.seq, ErrorCode.MOTION_FAULT, "50056 joint collision on axis 2"))
                return False
            if fraction >= 1.0:
                return True

    async def _wait(self, seconds: float, generation: int, seq: int) -> bool:
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while loop.time() < end:
            await asyncio.sleep(min(self.config.tick_s, end - loop.time()))
            if generation != self._generation:
                self.aborted.append(seq)
                return False
        return generation == self._generation

    def _joints(self) -> tuple[float, ...]:
        return tuple(float(v) for v in self.joints)

    # ----------------------------------------------------------------- links

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        if loop.time() < self._restarting_until:
            writer.transport.abort()  # still booting: nobody listens
            return
        if self._link is not None:
            # the RAPID task only accepts once it has given up on the old link
            self._lose_pc(self._link, "a new connection replaced the old one")
        link = _Link(writer)
        link.task = asyncio.create_task(self._write_out(link))
        self._link = link
        reason = "the PC closed the connection"
        decoder = FrameDecoder()
        try:
            while not link.closed:
                try:
                    data = await asyncio.wait_for(reader.read(4096), timeout=link.heartbeat_s)
                except TimeoutError:
                    reason = f"no frame for {link.heartbeat_s:.2f} s (heartbeat lost)"
                    break
                except ConnectionError:
                    break
                if not data:
                    break
                try:
                    items = decoder.feed(data)
                except ProtocolError as exc:
                    self._send(Error(0, exc.code, exc.message), link)
                    reason = f"unreadable stream: {exc.message}"
                    await asyncio.sleep(0.05)  # let the ERROR go out before the close
                    break
                for item in items:
                    if link.closed:
                        break
                    if isinstance(item, ProtocolError):
                        self._send(Error(item.seq, item.code, item.message), link)
                    else:
                        self._on_message(item, link)
        finally:
            if self._link is link:
                self._lose_pc(link, reason)

    def _lose_pc(self, link: _Link, reason: str) -> None:
        if self._link is link:
            self._link = None
        self.events.append(("link lost", reason))
        if self._queue or self.state is State.MOVING:
            self._stop_robot(f"PC lost: {reason}")
        else:
            self._generation += 1
        link.closed = True
        link.outbox.put_nowait(None)

    def _send(self, msg: Message, link: _Link | None = None) -> None:
        link = link or self._link
        if link is not None and not link.closed and not link.silent:
            link.outbox.put_nowait(msg)

    async def _write_out(self, link: _Link) -> None:
        """Write a link's replies in order, with the injected faults on the way."""
        faults = self.config.faults
        try:
            while True:
                msg = await link.outbox.get()
                if msg is None:
                    break
                batch = [encode(msg)]
                if faults.merge:  # gather what comes within 20 ms into one write
                    with contextlib.suppress(TimeoutError):
                        while len(batch) < 4:
                            more = await asyncio.wait_for(link.outbox.get(), 0.02)
                            if more is None:
                                link.outbox.put_nowait(None)
                                break
                            batch.append(encode(more))
                if faults.delay_s:
                    await asyncio.sleep(faults.delay_s)
                data = b"".join(batch)
                pieces = (
                    [data[:3], data[3 : len(data) // 2], data[len(data) // 2 :]] if faults.split else [data]
                )
                for piece in pieces:
                    link.writer.write(piece)
                    await link.writer.drain()
                    if faults.split:
                        await asyncio.sleep(0.003)
        except (ConnectionError, RuntimeError):
            pass
        finally:
            link.writer.close()

    # ----------------------------------------------------------------- messages

    def _on_message(self, msg: Message, link: _Link) -> None:
        if isinstance(msg, Hello):
            self._on_hello(msg, link)
        elif not link.hello:
            self._send(Error(msg.seq, ErrorCode.NOT_READY, "send HELLO first"), link)
        elif isinstance(msg, Heartbeat):
            self._send(
                Status(msg.seq, self.state, self.depth, self.last_accepted, self.last_done, self._joints()),
                link,
            )
        elif isinstance(msg, Stop):
            self._stop_robot("STOP from the PC")
            self._send(Ack(msg.seq, 0, self.config.capacity, self.last_done), link)
        elif isinstance(msg, Point | Gripper):
            self._on_motion(msg, link)
        else:
            self._send(Error(msg.seq, ErrorCode.BAD_FRAME, f"{type(msg).__name__} is a reply"), link)

    def _on_hello(self, msg: Hello, link: _Link) -> None:
        if msg.version != PROTOCOL_VERSION:
            text = f"controller speaks version {PROTOCOL_VERSION}, PC sent {msg.version}"
            self._send(Error(msg.seq, ErrorCode.BAD_VERSION, text), link)
            link.outbox.put_nowait(None)  # the ERROR goes out, then the link closes
            link.closed = True
            return
        link.hello = True
        link.heartbeat_s = min(MAX_HEARTBEAT_S, max(MIN_HEARTBEAT_S, msg.heartbeat_timeout_ms / 1000.0))
        if self.state is State.STOPPED and not self._queue:
            self.state = State.IDLE
        self._send(
            HelloAck(
                msg.seq,
                PROTOCOL_VERSION,
                self.config.capacity,
                self.boot_id,
                self.last_accepted,
                self.last_done,
                self.depth,
                self.state,
                self._joints(),
            ),
            link,
        )

    def _on_motion(self, msg: Point | Gripper, link: _Link) -> None:
        self._received += 1
        n, faults = self._received, self.config.faults
        if self._busy_left and n >= 2:
            self._busy_left -= 1
            self._send(Busy(msg.seq, self.depth, self.config.capacity), link)
            return
        refusal = self._refusal(msg)
        if refusal is not None:
            # a stream with a hole in it must not go on
            self._stop_robot(f"refused seq {msg.seq}: {refusal[1]}")
            self._send(Error(msg.seq, *refusal), link)
            return
        if self.depth >= self.config.capacity:
            self._send(Busy(msg.seq, self.depth, self.config.capacity), link)
            return
        if self._once("error", faults.error_after, n):
            self._fault_seq = msg.seq
        self._queue.append(msg)
        self.accepted.append(msg.seq)
        self.last_accepted = msg.seq
        if isinstance(msg, Point):
            self._planned_end = np.asarray(msg.joints_deg, dtype=float)
        self.state = State.MOVING
        assert self._wake is not None
        self._wake.set()
        self._send(Ack(msg.seq, self.depth, self.config.capacity, self.last_done), link)
        if self._once("drop", faults.drop_after, n):
            self.events.append(("fault", f"dropping the link after motion command {n}"))
            link.abort()
            self._lose_pc(link, "connection dropped (injected)")
        elif self._once("restart", faults.restart_after, n):
            self._restart(link)
        elif self._once("silent", faults.silent_after, n):
            self.events.append(("fault", f"silent after motion command {n}"))
            link.silent = True

    def _once(self, name: str, after: int | None, n: int) -> bool:
        if after is None or n != after or name in self._fired:
            return False
        self._fired.add(name)
        return True

    def _restart(self, link: _Link) -> None:
        self.events.append(("fault", "controller restart (injected)"))
        link.abort()
        self._lose_pc(link, "controller restarting")
        self._stop_robot("controller restart")
        self._restarting_until = asyncio.get_running_loop().time() + self.config.faults.restart_s
        # a restarted controller has forgotten everything but where the arm is
        self.boot_id = (self.boot_id + 1 + random.getrandbits(16)) & 0xFFFFFFFF
        self.last_accepted = self.last_done = 0
        self.state = State.IDLE


# --------------------------------------------------------------------------- running it


@contextlib.contextmanager
def running_fake_controller(
    config: FakeConfig | None = None, host: str = "127.0.0.1", port: int = 0
) -> Iterator[FakeController]:
    """Run a fake controller in a background thread with its own event loop.

    Yields the controller; its ``port`` is the bound port (``port=0`` picks a free one).
    Read its records (``executed``, ``events``...) once the work is done; use
    :meth:`call` to act on it while it runs.
    """
    controller = FakeController(config)
    loop = asyncio.new_event_loop()
    started = threading.Event()
    failure: list[BaseException] = []

    def run() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(controller.start(host, port))
        except BaseException as exc:
            failure.append(exc)
            started.set()
            return
        started.set()
        loop.run_forever()
        loop.run_until_complete(controller.close())
        rest = asyncio.all_tasks(loop)
        for task in rest:
            task.cancel()
        loop.run_until_complete(asyncio.gather(*rest, return_exceptions=True))
        loop.close()

    thread = threading.Thread(target=run, name="fake-irb120", daemon=True)
    thread.start()
    started.wait(10)
    if failure:
        raise failure[0]
    controller._loop = loop  # type: ignore[attr-defined]
    try:
        yield controller
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)


async def serve(config: FakeConfig, host: str, port: int) -> None:
    """Serve until cancelled (``mlmd fake-controller``)."""
    controller = FakeController(config)
    bound = await controller.start(host, port)
    print(
        f"fake IRB120 controller on {host}:{bound} (protocol {PROTOCOL_VERSION}, queue {config.capacity}, "
        f"time scale {config.time_scale}, faults {config.faults})",
        flush=True,
    )
    try:
        await asyncio.Event().wait()
    finally:
        await controller.close()
