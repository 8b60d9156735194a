"""The RAPID modules cannot run here; these tests hold them to the protocol: the same
codes, payload sizes, limits and queue capacity as protocol.py and the fake controller,
and one identical shared-queue declaration in both tasks."""

from __future__ import annotations

import re

import pytest
from mlmd_plugins.rapid import protocol
from mlmd_plugins.rapid.fake_controller import FakeConfig
from mlmd_plugins.rapid.rapid import module_paths

from mlmd.config import IRB120_LIMITS_DEG, IRB120_SPEEDS_DEG_S

COMM_PATH, MOTION_PATH = module_paths()
COMM = COMM_PATH.read_text()
MOTION = MOTION_PATH.read_text()


def consts(text: str) -> dict[str, str]:
    return dict(re.findall(r"CONST \w+ (\w+(?:\{\d+\})?):=([^;]+);", text))


def numbers(text: str) -> list[float]:
    return [float(v) for v in text.strip("[]").split(",")]


def test_modules_are_whole_modules():
    for name, text in (("MlmdComm", COMM), ("MlmdMotion", MOTION)):
        assert text.startswith(f"MODULE {name}") and text.rstrip().endswith("ENDMODULE")
        for opening, closing in (("PROC ", "ENDPROC"), ("FUNC ", "ENDFUNC"), ("TRAP ", "ENDTRAP")):
            opened = len(re.findall(rf"^\s+{opening}", text, re.M))
            assert opened == len(re.findall(rf"^\s+{closing}\b", text, re.M)), (name, opening)
        for block in ("IF", "WHILE", "FOR"):
            # block IFs end with THEN; one-line IFs have no ENDIF
            opened = len(re.findall(rf"^\s+{block}\b.*{'THEN' if block == 'IF' else 'DO'}\s*$", text, re.M))
            assert opened == len(re.findall(rf"^\s+END{block}\b", text, re.M)), (name, block)


def test_codes_types_and_states_match_the_protocol():
    c = consts(COMM)
    assert int(c["MLMD_VERSION"]) == protocol.PROTOCOL_VERSION
    for t in protocol.MsgType:
        assert int(c[f"T_{t.name}"]) == int(t), t
    for code in protocol.ErrorCode:
        if code is not protocol.ErrorCode.INTERNAL:
            assert int(c[f"E_{code.name}"]) == int(code), code
    for s in protocol.State:
        assert int(c[f"S_{s.name}"]) == int(s), s
    assert int(c["F_FINE"]) == protocol.FLAG_FINE
    m = consts(MOTION)
    for name in ("S_IDLE", "S_MOVING", "S_FAULT"):
        assert m[name] == c[name]


def test_payload_sizes_match_the_layouts():
    c = COMM
    layouts = protocol._LAYOUTS
    headers = re.findall(r"Header T_(\w+),\w+(?:\{\w+\})?,(\d+);", c)
    assert {name for name, _ in headers} == {"HELLO_ACK", "ACK", "BUSY", "DONE", "STATUS"}
    for name, size in headers:
        assert layouts[protocol.MsgType[name]].size == int(size), name
    assert re.search(r"T_POINT THEN\s+IF PayloadIs\((\d+)\)", c).group(1) == str(
        layouts[protocol.MsgType.POINT].size
    )
    assert re.search(r"T_GRIPPER THEN\s+IF PayloadIs\((\d+)\)", c).group(1) == str(
        layouts[protocol.MsgType.GRIPPER].size
    )
    assert "IF NOT PayloadIs(8) RETURN" in c and layouts[protocol.MsgType.HELLO].size == 8
    assert "rxLen<8 OR rxLen>1020" in c and protocol.MAX_LENGTH == 1020 and protocol.MIN_LENGTH == 8
    code = "\n".join(line.split("!")[0] for line in c.splitlines())
    assert "PackRawBytes" in code and "\\Network" not in code  # little-endian, as the PC packs


def test_limits_speeds_and_capacity_match_the_fake_and_the_cell_defaults():
    c = consts(COMM)
    lo, hi = numbers(c["MLMD_LIM_LO{6}"]), numbers(c["MLMD_LIM_HI{6}"])
    assert list(zip(lo, hi, strict=True)) == [tuple(map(float, pair)) for pair in IRB120_LIMITS_DEG]
    assert numbers(c["MLMD_MAX_SPEED{6}"]) == list(map(float, IRB120_SPEEDS_DEG_S))
    assert float(c["MLMD_SPEED_TOL"]) == pytest.approx(1 + FakeConfig().speed_tolerance)
    assert int(c["MLMD_CAP"]) == int(consts(MOTION)["MLMD_CAP"]) == FakeConfig().capacity


def test_both_tasks_declare_the_same_shared_queue():
    def shared(text: str) -> str:
        return text[text.index("-- shared queue") : text.index("-- end shared")]

    assert shared(COMM) == shared(MOTION)
    cap = int(consts(COMM)["MLMD_CAP"])
    for decl in re.findall(r"PERS \w+ mlmdQ\w+\{(\d+)", shared(COMM)):
        assert int(decl) == cap


def test_a_lost_pc_stops_and_clears_the_path():
    trap = MOTION[MOTION.index("TRAP StopTrap") : MOTION.index("ENDTRAP")]
    assert trap.index("StopMove") < trap.index("ClearPath") < trap.index("ExitCycle")
    assert "IPers mlmdStopReq,stopInt" in MOTION
    lose = COMM[COMM.index("PROC LosePc") :]
    assert "RequestStop" in lose[: lose.index("ENDPROC")]
    serve = COMM[COMM.index("PROC Serve") :]
    assert "ClkRead(silence)>hbTimeout RETURN" in serve[: serve.index("ENDPROC")]
    assert "LosePc;" in COMM[COMM.index("PROC main") : COMM.index("PROC Serve")]
