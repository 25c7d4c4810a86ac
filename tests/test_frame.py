"""Frame, the project's frame type: its own constructor keeps every dataclass property."""

from __future__ import annotations

import dataclasses
import pickle

import pytest

from ecu_fdi.contract.frame import Frame, from_message, to_message


def test_positional_keyword_and_default_construction_agree():
    a = Frame(1.5, 0x110, b"\x01\x02", True, False, True, "vcan0", True)
    b = Frame(
        timestamp=1.5,
        arbitration_id=0x110,
        data=b"\x01\x02",
        is_extended_id=True,
        is_remote_frame=False,
        is_error_frame=True,
        channel="vcan0",
        is_fd=True,
    )
    assert a == b and hash(a) == hash(b)
    c = Frame(2.0, 0x7FF, b"")
    assert (c.is_extended_id, c.is_remote_frame, c.is_error_frame, c.channel, c.is_fd) == (False,) * 3 + (None, False)
    assert repr(c) == (
        "Frame(timestamp=2.0, arbitration_id=2047, data=b'', is_extended_id=False, is_remote_frame=False, "
        "is_error_frame=False, channel=None, is_fd=False)"
    )
    assert c.dlc == 0 and a.dlc == 2


def test_it_is_frozen_replaceable_and_picklable():
    f = Frame(1.0, 0x120, b"\xaa" * 8, channel="can0")
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.data = b""  # type: ignore[misc]
    g = dataclasses.replace(f, timestamp=2.0)
    assert (g.timestamp, g.data, g.channel) == (2.0, f.data, "can0") and f.timestamp == 1.0
    assert pickle.loads(pickle.dumps(f)) == f
    assert [x.name for x in dataclasses.fields(Frame)][:3] == ["timestamp", "arbitration_id", "data"]
    with pytest.raises(TypeError):
        Frame(1.0, 0x120)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        Frame(1.0, 0x120, b"", bogus=True)  # type: ignore[call-arg]


def test_python_can_round_trip():
    f = Frame(3.25, 0x1ABCDE, b"\x00\x11", True, False, False, "vcan0", False)
    assert from_message(to_message(f)) == f
