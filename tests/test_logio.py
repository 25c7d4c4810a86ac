"""candump -L logs: our writer is read by python-can and cantools; bad lines name file and line."""

import subprocess
import sys

import can
import pytest

from ecu_fdi.contract.dbc import DEFAULT_DBC, default_database
from ecu_fdi.contract.e2e import Protector
from ecu_fdi.contract.errors import TraceError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.logio import BadLine, CandumpWriter, parse_candump_line, read_candump, read_trace


def sample_frames():
    p = Protector(default_database(), "CORNER_FL")
    return [
        Frame(0.005 * k, 0x110, p.encode({"SpringForce_FL": 3800.0 + k, "WheelSpeedZ_FL": 0.01 * k})) for k in range(10)
    ]


def test_round_trip_and_python_can_reads_it(tmp_path):
    path = tmp_path / "t.log"
    frames = sample_frames() + [
        Frame(0.1, 0x1ABCDE, b"\x01", is_extended_id=True),
        Frame(0.2, 0x123, b"", is_remote_frame=True),
    ]
    with CandumpWriter(path) as w:
        for f in frames:
            w.write(f)
    back = list(read_candump(path))
    assert [(f.arbitration_id, f.data, f.is_extended_id, f.is_remote_frame) for f in back] == [
        (f.arbitration_id, f.data, f.is_extended_id, f.is_remote_frame) for f in frames
    ]
    assert [f.timestamp for f in back] == pytest.approx([f.timestamp for f in frames])
    theirs = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in theirs] == [f.arbitration_id for f in frames]
    assert [bytes(m.data) for m in theirs[:10]] == [f.data for f in frames[:10]]


def test_cantools_decode_reads_it(tmp_path):
    path = tmp_path / "t.log"
    with CandumpWriter(path) as w:
        for f in sample_frames():
            w.write(f)
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(DEFAULT_DBC)],
        stdin=open(path),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert out.count("CORNER_FL(") == 10 and "SpringForce_FL: 3809.0 N" in out


@pytest.mark.parametrize(
    "line, reason",
    [
        ("(0.1) vcan0 12G#00", "bad id"),
        ("(x) vcan0 123#00", "bad timestamp"),
        ("(0.1) vcan0 123#0", "odd number"),
        ("(0.1) vcan0 123#000102030405060708", "at most 8"),
        ("(0.1) vcan0", "expected"),
        ("(0.1) vcan0 123##G00", "CAN FD"),  # a flags digit that is not hex
    ],
)
def test_bad_lines_are_reported_with_line_number(tmp_path, line, reason):
    path = tmp_path / "bad.log"
    path.write_text("(0.0) vcan0 110#00\n" + line + "\n")
    with pytest.raises(TraceError, match=rf"bad.log:2: .*{reason}"):
        list(read_candump(path))
    bad: list[BadLine] = []
    frames = list(read_candump(path, skip_bad=True, bad=bad))
    assert len(frames) == 1 and [b.lineno for b in bad] == [2]


def test_non_frame_text_is_an_error_but_comments_are_not(tmp_path):
    path = tmp_path / "c.log"
    path.write_text("# comment\n\n(0.0) vcan0 110#00\ngarbage\n")
    with pytest.raises(TraceError, match="c.log:4"):
        list(read_candump(path))


def test_other_formats_go_through_python_can(tmp_path):
    path = tmp_path / "t.asc"
    with can.Logger(str(path)) as logger:
        for f in sample_frames()[:3]:
            logger(
                can.Message(
                    timestamp=100.0 + f.timestamp, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False
                )
            )
    frames = list(read_trace(path))
    assert [f.arbitration_id for f in frames] == [0x110] * 3


def test_missing_trace_is_a_trace_error(tmp_path):
    with pytest.raises(TraceError, match="no such trace"):
        list(read_trace(tmp_path / "none.log"))


def test_error_frame_flag_parsed():
    f = parse_candump_line("(1.0) vcan0 20000004#0000000000000000")
    assert f.is_error_frame and f.arbitration_id == 4
