"""Golden byte vectors for every frame type of the RAPID protocol, and the stream decoder.

The vectors are written out field by field from docs/protocol.md, not produced by the
codec: header (u32 length, u16 type, u16 reserved, u32 seq) then the payload.
float32 little-endian: 0.0 = 00000000, 30.0 = 0000f041, -45.5 = 000036c2,
90.0 = 0000b442, 0.5 = 0000003f, 0.25 = 0000803e.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from mlmd_plugins.rapid import units
from mlmd_plugins.rapid.protocol import (
    MAX_FRAME,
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
    Point,
    ProtocolError,
    State,
    Status,
    Stop,
    decode,
    encode,
)

from mlmd.model import Pose

J = (0.0, 30.0, -45.5, 0.0, 90.0, 0.0)
J_HEX = " 00000000 0000f041 000036c2 00000000 0000b442 00000000"
HOME_HEX = " 00000000 00000000 00000000 00000000 0000b442 00000000"
TEXT = "joint 2 out of range"

# header: length type reserved seq | payload fields, separated by spaces
GOLDEN = [
    # HELLO: version 1, reserved, heartbeat timeout 500 ms
    (Hello(1, 1, 500), "10000000 0100 0000 01000000 | 0100 0000 f4010000"),
    # POINT: 6 joints, 0.5 s, flags FINE
    (Point(2, J, 0.5, True), "28000000 0200 0000 02000000 |" + J_HEX + " 0000003f 01000000"),
    (Point(9, J, 0.5, False), "28000000 0200 0000 09000000 |" + J_HEX + " 0000003f 00000000"),
    # GRIPPER: closed, reserved, dwell 0.25 s
    (Gripper(3, True, 0.25), "10000000 0300 0000 03000000 | 0100 0000 0000803e"),
    (Gripper(8, False, 0.0), "10000000 0300 0000 08000000 | 0000 0000 00000000"),
    (Stop(4), "08000000 0400 0000 04000000"),
    (Heartbeat(5), "08000000 0500 0000 05000000"),
    # HELLO_ACK: version 1, capacity 16, boot id, last accepted 0, last done 0, depth 0, IDLE, joints
    (
        HelloAck(1, 1, 16, 0xDEADBEEF, 0, 0, 0, State.IDLE, (0, 0, 0, 0, 90, 0)),
        "34000000 8100 0000 01000000 | 0100 1000 efbeadde 00000000 00000000 0000 0000" + HOME_HEX,
    ),
    # ACK: depth 3, capacity 16, last done 1
    (Ack(2, 3, 16, 1), "10000000 8200 0000 02000000 | 0300 1000 01000000"),
    # BUSY: depth 16, capacity 16
    (Busy(6, 16, 16), "0c000000 8300 0000 06000000 | 1000 1000"),
    # DONE: depth 2, MOVING, joints
    (Done(2, 2, State.MOVING, J), "24000000 8400 0000 02000000 | 0200 0100" + J_HEX),
    # STATUS: MOVING, depth 2, last accepted 3, last done 2, joints
    (
        Status(5, State.MOVING, 2, 3, 2, J),
        "2c000000 8500 0000 05000000 | 0100 0200 03000000 02000000" + J_HEX,
    ),
    # ERROR: JOINT_LIMIT, 20 characters of ASCII
    (
        Error(7, ErrorCode.JOINT_LIMIT, TEXT),
        "20000000 8600 0000 07000000 | 0400 1400 " + TEXT.encode("ascii").hex(),
    ),
]


def unhex(text: str) -> bytes:
    return bytes.fromhex(text.replace("|", ""))


@pytest.mark.parametrize(("msg", "golden"), GOLDEN, ids=[f"{type(m).__name__}-{m.seq}" for m, _ in GOLDEN])
def test_golden_frames_encode_and_decode(msg, golden):
    frame = unhex(golden)
    assert encode(msg) == frame
    assert FrameDecoder().feed(frame) == [msg]


def test_every_message_type_has_a_golden_vector():
    from mlmd_plugins.rapid.protocol import MsgType

    covered = {struct.unpack_from("<H", unhex(g), 4)[0] for _, g in GOLDEN}
    assert covered == {int(t) for t in MsgType}


def test_split_and_merged_frames_are_reassembled():
    stream = b"".join(unhex(g) for _, g in GOLDEN)
    decoder = FrameDecoder()
    out = []
    for i in range(0, len(stream), 5):  # 5-byte pieces split every frame, header included
        out.extend(decoder.feed(stream[i : i + 5]))
    assert out == [m for m, _ in GOLDEN] and decoder.buffered == 0
    assert FrameDecoder().feed(stream) == [m for m, _ in GOLDEN]  # all merged in one read


def test_length_out_of_range_is_fatal():
    for length in (0, 7, MAX_FRAME - 3, 0xFFFFFFFF):
        with pytest.raises(ProtocolError) as err:
            FrameDecoder().feed(struct.pack("<IHHI", length, 1, 0, 1))
        assert err.value.fatal and err.value.code is ErrorCode.BAD_FRAME


def test_unknown_type_and_wrong_payload_are_reported_in_place():
    good = encode(Heartbeat(1))
    unknown = struct.pack("<IHHI", 8, 0x42, 0, 2)
    short_point = struct.pack("<IHHI", 12, 2, 0, 3) + b"\0\0\0\0"
    out = FrameDecoder().feed(good + unknown + short_point + good)
    assert out[0] == Heartbeat(1) and out[3] == Heartbeat(1)
    assert isinstance(out[1], ProtocolError) and not out[1].fatal and out[1].seq == 2
    assert "unknown frame type 0x42" in out[1].message
    assert isinstance(out[2], ProtocolError) and "POINT payload is 4 bytes, expected 32" in out[2].message


def test_bad_values_are_refused():
    with pytest.raises(ProtocolError, match="closed must be 0 or 1"):
        decode(0x03, 1, struct.pack("<HHf", 7, 0, 0.0))
    with pytest.raises(ValueError, match="6 joint values"):
        encode(Point(1, (1.0, 2.0), 1.0))
    with pytest.raises(ValueError, match="32 bits"):
        encode(Heartbeat(2**32))


def test_error_text_is_cut_to_rapid_string_length():
    frame = encode(Error(1, ErrorCode.INTERNAL, "x" * 200))
    assert len(frame) == 12 + 4 + 80
    (msg,) = FrameDecoder().feed(frame)
    assert msg.message == "x" * 80


def test_units_convert_si_to_rapid_and_back():
    assert units.joints_to_rapid([0.0, math.pi / 2, -math.pi]) == pytest.approx((0.0, 90.0, -180.0))
    assert np.allclose(units.joints_from_rapid([90.0, -45.0]), [math.pi / 2, -math.pi / 4])
    pose = Pose((0.374, 0.0, 0.63), (-0.7071067811865476, 0.0, -0.7071067811865476, 0.0))
    trans, orient = units.pose_to_rapid(pose)
    assert trans == pytest.approx((374.0, 0.0, 630.0))
    # w first, non-negative w: the same rotation as the input quaternion
    assert orient == pytest.approx((0.7071067811865476, 0.0, 0.7071067811865476, 0.0))
    back = units.pose_from_rapid(trans, orient)
    assert back.position == pytest.approx(pose.position)
    assert np.allclose(back.rotation(), pose.rotation())
