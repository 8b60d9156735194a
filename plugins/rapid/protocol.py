"""The mlmd <-> RAPID wire protocol: frames, messages and their codec (docs/protocol.md).

Every frame is little-endian and at most :data:`MAX_FRAME` (1024) bytes, the most a
RAPID ``rawbytes`` holds::

    u32 length     bytes that follow this field (8 .. 1020)
    u16 type       a MsgType
    u16 reserved   0
    u32 seq        the request's sequence number; a reply echoes it
    ...            the type's payload (fixed size per type, except ERROR)

Numbers in payloads are RAPID's units: joint angles in degrees, times in seconds, as
``float32`` (RAPID's ``num``). Conversion from SI happens in :mod:`.units` only.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

PROTOCOL_VERSION = 1
MAX_FRAME = 1024
LENGTH_FIELD = 4
HEADER = struct.Struct("<IHHI")  # length, type, reserved, seq
MIN_LENGTH = HEADER.size - LENGTH_FIELD
MAX_LENGTH = MAX_FRAME - LENGTH_FIELD
MAX_TEXT = 80  # RAPID's string limit
DOF = 6
U32_MAX = 0xFFFFFFFF


class MsgType(enum.IntEnum):
    """Frame types: requests from the PC below 0x80, replies from the controller above."""

    HELLO = 0x01
    POINT = 0x02
    GRIPPER = 0x03
    STOP = 0x04
    HEARTBEAT = 0x05
    HELLO_ACK = 0x81
    ACK = 0x82
    BUSY = 0x83
    DONE = 0x84
    STATUS = 0x85
    ERROR = 0x86


class ErrorCode(enum.IntEnum):
    """Codes of ERROR replies."""

    BAD_FRAME = 1  # bad length, unknown type, wrong payload size, bad value
    BAD_VERSION = 2  # HELLO with a version the controller does not speak
    NOT_READY = 3  # a motion or stop before the HELLO
    JOINT_LIMIT = 4  # a target outside the axis range
    SPEED_LIMIT = 5  # a point that would need an axis faster than its maximum
    SEQUENCE = 6  # a motion whose seq is not above every seq accepted so far
    MOTION_FAULT = 7  # the controller stopped the robot (supervision, motors off, ...)
    INTERNAL = 8


class State(enum.IntEnum):
    """The controller's motion state, in HELLO_ACK, DONE and STATUS."""

    IDLE = 0  # queue empty, standing still
    MOVING = 1  # executing the queue
    STOPPED = 2  # stopped by STOP, by the PC being lost, or by a refused command
    FAULT = 3  # stopped by a controller fault


#: POINT flags
FLAG_FINE = 0x1  # stop exactly at this point (the last point of a move); else fly by


class ProtocolError(Exception):
    """A frame that cannot be read. ``fatal`` means the byte stream lost its framing."""

    def __init__(self, code: ErrorCode, message: str, fatal: bool = False, seq: int = 0) -> None:
        super().__init__(message)
        self.code, self.message, self.fatal, self.seq = code, message, fatal, seq


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class Hello:
    """Opens a session: the PC's protocol version and how long the controller may hear
    nothing before it treats the PC as lost (milliseconds)."""

    seq: int
    version: int = PROTOCOL_VERSION
    heartbeat_timeout_ms: int = 1000


@dataclass(frozen=True)
class Point:
    """A MoveAbsJ: go to ``joints_deg`` in ``duration_s`` from the previous point."""

    seq: int
    joints_deg: tuple[float, ...]
    duration_s: float
    fine: bool = False


@dataclass(frozen=True)
class Gripper:
    """Set the gripper output in the motion stream, then wait ``dwell_s``."""

    seq: int
    closed: bool
    dwell_s: float = 0.0


@dataclass(frozen=True)
class Stop:
    """Stop the robot now and clear the queue (StopMove, ClearPath)."""

    seq: int


@dataclass(frozen=True)
class Heartbeat:
    """Keeps the link alive; answered with STATUS."""

    seq: int


@dataclass(frozen=True)
class HelloAck:
    """The controller's answer to HELLO, and what it has done so far in this boot."""

    seq: int
    version: int
    capacity: int
    boot_id: int
    last_accepted: int
    last_done: int
    depth: int
    state: State
    joints_deg: tuple[float, ...]


@dataclass(frozen=True)
class Ack:
    """A command was accepted: the queue depth after it, the capacity, the last DONE."""

    seq: int
    depth: int
    capacity: int
    last_done: int


@dataclass(frozen=True)
class Busy:
    """A motion command was not queued because the queue is full; send it again later."""

    seq: int
    depth: int
    capacity: int


@dataclass(frozen=True)
class Done:
    """The motion command ``seq`` has been executed."""

    seq: int
    depth: int
    state: State
    joints_deg: tuple[float, ...]


@dataclass(frozen=True)
class Status:
    """The answer to HEARTBEAT."""

    seq: int
    state: State
    depth: int
    last_accepted: int
    last_done: int
    joints_deg: tuple[float, ...]


@dataclass(frozen=True)
class Error:
    """A refusal or a fault; ``seq`` is the request or motion it concerns (0 if none)."""

    seq: int
    code: ErrorCode
    message: str = ""


Message = Hello | Point | Gripper | Stop | Heartbeat | HelloAck | Ack | Busy | Done | Status | Error
MOTION_TYPES = (Point, Gripper)

_JOINTS = "6f"
_LAYOUTS: dict[MsgType, struct.Struct] = {
    MsgType.HELLO: struct.Struct("<HHI"),  # version, reserved, heartbeat_timeout_ms
    MsgType.POINT: struct.Struct("<" + _JOINTS + "fI"),  # joints, duration, flags
    MsgType.GRIPPER: struct.Struct("<HHf"),  # closed, reserved, dwell
    MsgType.STOP: struct.Struct("<"),
    MsgType.HEARTBEAT: struct.Struct("<"),
    MsgType.HELLO_ACK: struct.Struct("<HHIIIHH" + _JOINTS),
    MsgType.ACK: struct.Struct("<HHI"),  # depth, capacity, last_done
    MsgType.BUSY: struct.Struct("<HH"),  # depth, capacity
    MsgType.DONE: struct.Struct("<HH" + _JOINTS),  # depth, state, joints
    MsgType.STATUS: struct.Struct("<HHII" + _JOINTS),  # state, depth, last_accepted, last_done, joints
}
_ERROR_HEAD = struct.Struct("<HH")  # code, text length; then the ASCII text

_TYPE_OF: dict[type, MsgType] = {
    Hello: MsgType.HELLO,
    Point: MsgType.POINT,
    Gripper: MsgType.GRIPPER,
    Stop: MsgType.STOP,
    Heartbeat: MsgType.HEARTBEAT,
    HelloAck: MsgType.HELLO_ACK,
    Ack: MsgType.ACK,
    Busy: MsgType.BUSY,
    Done: MsgType.DONE,
    Status: MsgType.STATUS,
    Error: MsgType.ERROR,
}


def _joints(values: tuple[float, ...]) -> tuple[float, ...]:
    if len(values) != DOF:
        raise ValueError(f"expected {DOF} joint values, got {len(values)}")
    return tuple(float(v) for v in values)


def _payload(msg: Message) -> bytes:
    t = _TYPE_OF[type(msg)]
    if isinstance(msg, Hello):
        return _LAYOUTS[t].pack(msg.version, 0, msg.heartbeat_timeout_ms)
    if isinstance(msg, Point):
        return _LAYOUTS[t].pack(*_joints(msg.joints_deg), msg.duration_s, FLAG_FINE if msg.fine else 0)
    if isinstance(msg, Gripper):
        return _LAYOUTS[t].pack(1 if msg.closed else 0, 0, msg.dwell_s)
    if isinstance(msg, Stop | Heartbeat):
        return b""
    if isinstance(msg, HelloAck):
        return _LAYOUTS[t].pack(
            msg.version,
            msg.capacity,
            msg.boot_id,
            msg.last_accepted,
            msg.last_done,
            msg.depth,
            int(msg.state),
            *_joints(msg.joints_deg),
        )
    if isinstance(msg, Ack):
        return _LAYOUTS[t].pack(msg.depth, msg.capacity, msg.last_done)
    if isinstance(msg, Busy):
        return _LAYOUTS[t].pack(msg.depth, msg.capacity)
    if isinstance(msg, Done):
        return _LAYOUTS[t].pack(msg.depth, int(msg.state), *_joints(msg.joints_deg))
    if isinstance(msg, Status):
        return _LAYOUTS[t].pack(
            int(msg.state), msg.depth, msg.last_accepted, msg.last_done, *_joints(msg.joints_deg)
        )
    if isinstance(msg, Error):
        # RAPID strings hold 80 characters of ASCII; anything else would not survive.
        text = msg.message.encode("ascii", "replace")[:MAX_TEXT]
        return _ERROR_HEAD.pack(int(msg.code), len(text)) + text
    raise TypeError(f"not a protocol message: {msg!r}")


def encode(msg: Message) -> bytes:
    """The complete frame of ``msg``, length prefix included."""
    if not 0 <= msg.seq <= U32_MAX:
        raise ValueError(f"seq must fit in 32 bits, got {msg.seq}")
    payload = _payload(msg)
    length = MIN_LENGTH + len(payload)
    frame = HEADER.pack(length, int(_TYPE_OF[type(msg)]), 0, msg.seq) + payload
    assert len(frame) <= MAX_FRAME, "every layout fits in one RAPID rawbytes"
    return frame


def decode(type_code: int, seq: int, payload: bytes) -> Message:
    """Build the message of one frame's type and payload; ProtocolError if it is wrong."""
    try:
        t = MsgType(type_code)
    except ValueError:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"unknown frame type 0x{type_code:02x}", seq=seq) from None
    if t is MsgType.ERROR:
        return _decode_error(seq, payload)
    layout = _LAYOUTS[t]
    if len(payload) != layout.size:
        raise ProtocolError(
            ErrorCode.BAD_FRAME,
            f"{t.name} payload is {len(payload)} bytes, expected {layout.size}",
            seq=seq,
        )
    v = layout.unpack(payload)
    try:
        return _build(t, seq, v)
    except ValueError as exc:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"{t.name}: {exc}", seq=seq) from None


def _build(t: MsgType, seq: int, v: tuple) -> Message:
    if t is MsgType.HELLO:
        return Hello(seq, v[0], v[2])
    if t is MsgType.POINT:
        return Point(seq, tuple(v[:6]), v[6], bool(v[7] & FLAG_FINE))
    if t is MsgType.GRIPPER:
        if v[0] not in (0, 1):
            raise ValueError(f"closed must be 0 or 1, got {v[0]}")
        return Gripper(seq, bool(v[0]), v[2])
    if t is MsgType.STOP:
        return Stop(seq)
    if t is MsgType.HEARTBEAT:
        return Heartbeat(seq)
    if t is MsgType.HELLO_ACK:
        return HelloAck(seq, v[0], v[1], v[2], v[3], v[4], v[5], State(v[6]), tuple(v[7:13]))
    if t is MsgType.ACK:
        return Ack(seq, v[0], v[1], v[2])
    if t is MsgType.BUSY:
        return Busy(seq, v[0], v[1])
    if t is MsgType.DONE:
        return Done(seq, v[0], State(v[1]), tuple(v[2:8]))
    return Status(seq, State(v[0]), v[1], v[2], v[3], tuple(v[4:10]))


def _decode_error(seq: int, payload: bytes) -> Error:
    if len(payload) < _ERROR_HEAD.size:
        raise ProtocolError(
            ErrorCode.BAD_FRAME, f"ERROR payload is {len(payload)} bytes, expected >= 4", seq=seq
        )
    code, n = _ERROR_HEAD.unpack_from(payload)
    if n > MAX_TEXT or len(payload) != _ERROR_HEAD.size + n:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"ERROR text length {n} does not match the frame", seq=seq)
    try:
        error_code = ErrorCode(code)
    except ValueError:
        error_code = ErrorCode.INTERNAL
    return Error(seq, error_code, payload[_ERROR_HEAD.size :].decode("ascii", "replace"))


class FrameDecoder:
    """Reassembles frames from a byte stream that may split or merge them."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Message | ProtocolError]:
        """Add received bytes; return what the buffer now completes, in order.

        A well-framed frame that cannot be read comes back as a (non-fatal)
        ProtocolError in its place, so the caller can answer it and go on. A length out
        of range raises a fatal ProtocolError: the stream cannot be re-synchronised.
        """
        self._buffer += data
        out: list[Message | ProtocolError] = []
        while len(self._buffer) >= LENGTH_FIELD:
            (length,) = struct.unpack_from("<I", self._buffer)
            if not MIN_LENGTH <= length <= MAX_LENGTH:
                raise ProtocolError(
                    ErrorCode.BAD_FRAME,
                    f"frame length {length} outside {MIN_LENGTH}..{MAX_LENGTH}",
                    fatal=True,
                )
            total = LENGTH_FIELD + length
            if len(self._buffer) < total:
                break
            _, type_code, _, seq = HEADER.unpack_from(self._buffer)
            payload = bytes(self._buffer[HEADER.size : total])
            del self._buffer[:total]
            try:
                out.append(decode(type_code, seq, payload))
            except ProtocolError as exc:
                out.append(exc)
        return out

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame."""
        return len(self._buffer)
