"""Receive path: DBC-driven checks, the AUTOSAR E2E state machine, timeouts and what a tick sees.

Frames are built with the sender side (``ecu_fdi.contract.e2e.Protector``) from the shipped DBC. Expected
values are the physical values that were encoded (chosen on the DBC grid), expected counts
come from the AUTOSAR rules applied by hand to the calibration, and the DBC facts used
(5 ms and 10 ms cycles, ranges) are the ones written in ``dbc/fdi_vehicle.dbc``.

The property-based test is derandomized (fixed seed); to reproduce a failure run
``pytest tests/test_rx.py -k property`` and read the falsifying example hypothesis prints.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu_fdi.contract.config import from_table, read_toml
from ecu_fdi.contract.dbc import DEFAULT_DBC, default_database, load_database
from ecu_fdi.contract.e2e import COUNTER_SIGNAL, CRC_SIGNAL, Protector
from ecu_fdi.contract.errors import ConfigError, ContractError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import CHANNEL_INDEX, CHANNELS, SENSOR_NODES
from ecu_fdi.core.calibration import DEFAULT_CALIBRATION, RxConfig
from ecu_fdi.core.rx import REASONS, Receiver
from ecu_fdi.core.tick import NodeStatus

DB = default_database()
NODE = {name: i for i, name in enumerate(SENSOR_NODES)}
FL_CHANNELS = ("SpringForce_FL", "WheelSpeedZ_FL")

#: One in-range value per consumed signal, each a multiple of its DBC resolution.
NOMINAL = {
    "CORNER_FL": {"SpringForce_FL": 3800.5, "WheelSpeedZ_FL": 0.0124},
    "CORNER_FR": {"SpringForce_FR": 3790.0, "WheelSpeedZ_FR": -0.0216},
    "CORNER_RL": {"SpringForce_RL": 3300.5, "WheelSpeedZ_RL": 0.0302},
    "CORNER_RR": {"SpringForce_RR": 3310.0, "WheelSpeedZ_RR": -0.0098},
    "BMU_Velocity": {"BodyVx": 20.004, "BodyVy": -0.123, "BodyVz": 0.0142},
    "BMU_Rate": {"BodyRateX": 0.0123, "BodyRateY": -0.0456, "BodyRateZ": 0.1001},
    "BMU_Attitude": {"BodyRoll": 0.0101, "BodyPitch": -0.0202},
    "PT_WheelTorque": {
        "MotorTorque_FL": 150.5,
        "MotorTorque_FR": 150.0,
        "MotorTorque_RL": -20.5,
        "MotorTorque_RR": 0.0,
    },
}


class Sender:
    """A sensor node's transmit side for one message: protected frames stamped with time."""

    def __init__(self, name: str) -> None:
        self.p = Protector(DB, name)
        self.msg = self.p.message

    def data(self, **signals: float) -> bytes:
        return self.p.encode({**NOMINAL[self.msg.name], **signals})

    def frame(self, t: float, **signals: float) -> Frame:
        return Frame(t, self.msg.frame_id, self.data(**signals))

    def unchecked(self, t: float, **signals: float) -> Frame:
        """Counter and CRC set correctly, but values not range-checked (a faulty sender)."""
        payload = {**NOMINAL[self.msg.name], **signals, CRC_SIGNAL: 0, COUNTER_SIGNAL: self.p.counter}
        data = bytearray(self.msg.encode(payload, scaling=True, padding=False, strict=False))
        data[0] = self.p.spec.crc(data)
        self.p.counter = (self.p.counter + 1) % 16
        return Frame(t, self.msg.frame_id, bytes(data))


def values_of(rx: Receiver, t: float, names=FL_CHANNELS) -> list[float]:
    inp = rx.tick_input(t)
    return [float(inp.values[CHANNEL_INDEX[n]]) for n in names]


def make_valid(rx: Receiver, s: Sender, t0: float = 0.0, n: int | None = None) -> float:
    """Send enough clean frames (5 ms apart) to make the message VALID; returns the next send time."""
    n = 1 + rx.cal.min_ok_state_init if n is None else n
    for k in range(n):
        rx.on_frame(s.frame(t0 + 0.005 * k))
    assert rx.message_states()[s.msg.name]["state"] == "VALID"
    return t0 + 0.005 * n


def flip(frame: Frame, byte: int, mask: int) -> Frame:
    data = bytearray(frame.data)
    data[byte] ^= mask
    return Frame(frame.timestamp, frame.arbitration_id, bytes(data))


# ---------------------------------------------------------------------------- valid stream
@pytest.mark.parametrize("min_ok", [1, 3, 5])
def test_valid_stream_reaches_valid_after_configured_frames_and_publishes(min_ok):
    cal = RxConfig(min_ok_state_init=min_ok, min_ok_state_invalid=max(min_ok, 5))
    rx, s = Receiver(DB, cal), Sender("CORNER_FL")
    # AUTOSAR: the first good frame moves NODATA -> INIT with a cleared window, then
    # MinOkStateInit OKs are needed: VALID at frame 1 + min_ok.
    for k in range(1, min_ok + 1):
        rx.on_frame(s.frame(0.005 * k, SpringForce_FL=1000.0 + k))
        inp = rx.tick_input(0.005 * k + 0.001)
        assert not inp.valid[CHANNEL_INDEX["SpringForce_FL"]]
        assert math.isnan(inp.values[CHANNEL_INDEX["SpringForce_FL"]])
        assert inp.node_status[NODE["CORNER_FL"]] == NodeStatus.MISSING
    k = min_ok + 1
    rx.on_frame(s.frame(0.005 * k, SpringForce_FL=1000.0 + k, WheelSpeedZ_FL=-1.2346))
    inp = rx.tick_input(0.005 * k + 0.001)
    assert inp.valid[CHANNEL_INDEX["SpringForce_FL"]] and inp.valid[CHANNEL_INDEX["WheelSpeedZ_FL"]]
    assert inp.values[CHANNEL_INDEX["SpringForce_FL"]] == 1000.0 + k
    assert inp.values[CHANNEL_INDEX["WheelSpeedZ_FL"]] == pytest.approx(-1.2346, abs=1e-12)
    assert inp.node_status[NODE["CORNER_FL"]] == NodeStatus.OK
    assert rx.counts["received"] == k
    assert all(rx.counts[r] == 0 for r in REASONS)


def test_channel_mapping_follows_dbc_signal_names_and_senders():
    rx = Receiver(DB, RxConfig())
    senders = {name: Sender(name) for name in NOMINAL}
    for k in range(4):
        for s in senders.values():
            rx.on_frame(s.frame(0.005 * k))
    inp = rx.tick_input(0.02)
    expected = {sig: v for sigs in NOMINAL.values() for sig, v in sigs.items()}
    assert set(expected) == set(CHANNELS)
    for name, v in expected.items():
        assert inp.values[CHANNEL_INDEX[name]] == pytest.approx(v, abs=1e-12), name
    assert inp.valid.all() and inp.fresh.all()
    assert (inp.node_status == NodeStatus.OK).all()
    # A node is OK only if all its messages are: BMU sends three.
    rx2 = Receiver(DB, RxConfig())
    for k in range(4):
        for name in ("BMU_Velocity", "BMU_Rate"):
            rx2.on_frame(senders[name].frame(0.005 * k))
    assert rx2.tick_input(0.02).node_status[NODE["BMU"]] == NodeStatus.MISSING


# ---------------------------------------------------------------------------- per-frame rejections
def test_corrupted_crc_is_counted_and_changes_nothing():
    rx, s = Receiver(DB, RxConfig()), Sender("CORNER_FL")
    t = make_valid(rx, s)
    corruptions = ((0, 0x01), (1, 0x10), (2, 0x80), (3, 0xFF), (5, 0x10), (7, 0x24))
    for byte, mask in corruptions:
        before = values_of(rx, t)
        bad = flip(s.frame(t, SpringForce_FL=-999.5, WheelSpeedZ_FL=2.0), byte, mask)
        rx.on_frame(bad)
        inp = rx.tick_input(t + 0.001)
        assert [inp.values[CHANNEL_INDEX[n]] for n in FL_CHANNELS] == before
        assert not inp.fresh.any()
        s.p.counter = (s.p.counter - 1) % 16  # the lost frame's counter is reused (keeps the test about CRC only)
        for _ in range(8):  # a window of good frames between two errors keeps the message VALID
            t += 0.005
            rx.on_frame(s.frame(t))
        assert rx.message_states()["CORNER_FL"]["state"] == "VALID"
    c = rx.counts
    assert c["crc"] == len(corruptions) and c["counter"] == 0 and c["received"] == 4 + 8 * len(corruptions)


def test_repeated_counter_is_rejected_and_values_unchanged():
    rx, s = Receiver(DB, RxConfig()), Sender("CORNER_FL")
    t = make_valid(rx, s)
    before = values_of(rx, t)
    s.p.counter = (s.p.counter - 1) % 16  # same counter as the last frame, valid CRC, new values
    rx.on_frame(s.frame(t, SpringForce_FL=5000.0))
    assert values_of(rx, t + 0.001) == before
    assert rx.counts["counter"] == 1 and rx.counts["crc"] == 0
    rx.on_frame(s.frame(t + 0.005, SpringForce_FL=5001.0))  # back in sequence
    assert values_of(rx, t + 0.006)[0] == 5001.0


def test_counter_jump_above_max_delta_is_rejected_then_resynchronised():
    rx, s = Receiver(DB, RxConfig()), Sender("CORNER_FL")
    max_delta = s.p.spec.max_delta_counter
    assert max_delta == 3  # BA_DEF_DEF_ "E2E_MaxDeltaCounter" 3 in the DBC
    t = make_valid(rx, s)
    # Delta max_delta (max_delta - 1 frames lost) is OKSOMELOST: accepted.
    s.p.counter = (s.p.counter + max_delta - 1) % 16
    rx.on_frame(s.frame(t, SpringForce_FL=111.0))
    assert values_of(rx, t + 0.001)[0] == 111.0 and rx.counts["counter"] == 0
    # Delta max_delta + 1: wrong sequence, rejected, values unchanged.
    s.p.counter = (s.p.counter + max_delta) % 16
    rx.on_frame(s.frame(t + 0.005, SpringForce_FL=222.0))
    assert values_of(rx, t + 0.006)[0] == 111.0 and rx.counts["counter"] == 1
    # AUTOSAR P04/P05: the wrong-sequence frame became the reference, so the next frame is OK.
    rx.on_frame(s.frame(t + 0.010, SpringForce_FL=333.0))
    assert values_of(rx, t + 0.011)[0] == 333.0
    assert rx.counts["counter"] == 1 and rx.message_states()["CORNER_FL"]["state"] == "VALID"


def test_counter_wraps_modulo_16_without_rejections():
    rx, s = Receiver(DB, RxConfig()), Sender("PT_WheelTorque")
    for k in range(40):
        rx.on_frame(s.frame(0.005 * k, MotorTorque_RR=float(k)))
    assert rx.counts["received"] == 40 and rx.counts["counter"] == 0
    assert values_of(rx, 0.2, ("MotorTorque_RR",)) == [39.0]


@pytest.mark.parametrize(
    ("spring", "wheel", "accepted"),
    [
        # SpringForce_FL is [-16000|16000] N at 0.5 N, WheelSpeedZ_FL [-6.5|6.5] m/s at 0.2 mm/s.
        (16000.5, 1.0, False),  # one LSB beyond the maximum; the other signal in range
        (-16383.5, 1.0, False),  # far below the minimum (raw -32767)
        (0.0, 6.5002, False),  # the other signal one LSB beyond
        (0.0, -6.5002, False),
        (16000.0, -6.5, True),  # the limits themselves are in range (exact raw-space comparison)
        (-16000.0, 6.5, True),
    ],
)
def test_out_of_range_rejects_the_whole_frame(spring, wheel, accepted):
    rx, s = Receiver(DB, RxConfig()), Sender("CORNER_FL")
    t = make_valid(rx, s)
    before = values_of(rx, t)
    rx.on_frame(s.unchecked(t, SpringForce_FL=spring, WheelSpeedZ_FL=wheel))
    got = values_of(rx, t + 0.001)
    if accepted:
        assert got == pytest.approx([spring, wheel], abs=1e-12)
        assert rx.counts["range"] == 0
    else:
        assert got == before  # neither of the frame's signals is applied
        assert rx.counts["range"] == 1 and rx.counts["received"] == 4


@pytest.mark.parametrize("length", [0, 1, 7, 9, 64])
def test_wrong_length_is_rejected(length):
    rx, s = Receiver(DB, RxConfig()), Sender("CORNER_FL")
    t = make_valid(rx, s)
    before = values_of(rx, t)
    data = s.data(SpringForce_FL=42.0)
    data = (data * 8)[:length]
    rx.on_frame(Frame(t, s.msg.frame_id, data))
    assert values_of(rx, t + 0.001) == before
    assert rx.counts["dlc"] == 1 and rx.counts["crc"] == 0


def test_unknown_not_consumed_remote_and_error_frames_are_counted_and_ignored():
    rx = Receiver(DB, RxConfig())
    rx.on_frame(Frame(0.0, 0x7FF, bytes(8)))  # no such id in the DBC
    rx.on_frame(Frame(0.0, 0x110, Sender("CORNER_FL").data(), is_extended_id=True))  # 29-bit 0x110 is another id
    # receivers are not FDI_ECU; FDI_Status and FDI_DTC are the ECU's own output (as in a bus record)
    for name in ("PT_Steering", "HIL_FaultInject", "FDI_Status", "FDI_DTC"):
        p = Protector(DB, name)
        payload = {sig.name: 0 for sig in p.message.signals if sig.name not in (CRC_SIGNAL, COUNTER_SIGNAL)}
        if name == "FDI_DTC":
            payload["DTC"] = 0x123456
        rx.on_frame(Frame(0.0, p.message.frame_id, p.encode(payload)))
    rx.on_frame(Frame(0.0, 0x110, b"", is_remote_frame=True))
    rx.on_frame(Frame(0.0, 0x0, b"", is_error_frame=True))
    c = rx.counts
    assert (c["unknown"], c["not_consumed"], c["own"], c["remote"], c["error_frames"]) == (2, 2, 2, 1, 1)
    assert c["received"] == 0 and all(c[r] == 0 for r in REASONS)
    assert all(m["state"] == "NODATA" for m in rx.message_states().values())
    inp = rx.tick_input(0.001)
    assert np.isnan(inp.values).all() and not inp.valid.any() and not inp.fresh.any()


# ---------------------------------------------------------------------------- timeouts
def test_silence_times_out_at_timeout_cycles_times_cycle_and_recovers():
    rx, s = Receiver(DB, RxConfig(timeout_cycles=4.0, first_timeout_s=0.0)), Sender("CORNER_FL")
    t = make_valid(rx, s)
    last = t - 0.005  # timestamp of the last frame
    ci = CHANNEL_INDEX["SpringForce_FL"]
    timeout = 4.0 * 0.005  # 4 cycles of the DBC's 5 ms
    inp = rx.tick_input(last + timeout - 0.001)
    assert inp.valid[ci] and inp.node_status[NODE["CORNER_FL"]] == NodeStatus.OK and rx.counts["timeout"] == 0
    inp = rx.tick_input(last + timeout + 0.001)
    assert not inp.valid[ci] and inp.node_status[NODE["CORNER_FL"]] == NodeStatus.MISSING
    assert rx.counts["timeout"] == 1
    held = inp.values[ci]
    for k in range(2, 40):  # one event, however long the silence
        inp = rx.tick_input(last + timeout + 0.005 * k)
    assert rx.counts["timeout"] == 1 and inp.values[ci] == held  # last valid sample held, flagged invalid
    # Resume; the sender's counter ran on while its frames were lost: no counter rejection.
    s.p.counter = (s.p.counter + 7) % 16
    t = last + 0.5
    for k in range(rx.cal.min_ok_state_init):
        rx.on_frame(s.frame(t + 0.005 * k, SpringForce_FL=700.0 + k))
        inp = rx.tick_input(t + 0.005 * k + 0.001)
        # requalification: min_ok_state_init good frames after a timeout
        expect_valid = k == rx.cal.min_ok_state_init - 1
        assert inp.valid[ci] == expect_valid
        assert inp.node_status[NODE["CORNER_FL"]] == (NodeStatus.OK if expect_valid else NodeStatus.MISSING)
    assert inp.values[ci] == 700.0 + rx.cal.min_ok_state_init - 1
    assert rx.counts["counter"] == 0
    # A second silence is a second event.
    rx.tick_input(t + 1.0)
    assert rx.counts["timeout"] == 2


def test_each_message_times_out_on_its_own_dbc_cycle_time():
    rx = Receiver(DB, RxConfig(timeout_cycles=4.0, first_timeout_s=0.0))
    vel, rate, att = Sender("BMU_Velocity"), Sender("BMU_Rate"), Sender("BMU_Attitude")
    for k in range(8):
        rx.on_frame(vel.frame(0.005 * k))
        rx.on_frame(rate.frame(0.005 * k))
        if k % 2 == 0:
            rx.on_frame(att.frame(0.005 * k))  # 10 ms cycle
    last_att = 0.030
    k = 8
    while True:  # velocity and rate go on, attitude stopped
        t = 0.005 * k
        rx.on_frame(vel.frame(t))
        rx.on_frame(rate.frame(t))
        inp = rx.tick_input(t + 0.0001)
        if t + 0.0001 - last_att <= 0.040:  # 4 x 10 ms
            assert inp.valid[CHANNEL_INDEX["BodyRoll"]], t
        else:
            break
        k += 1
    assert not inp.valid[CHANNEL_INDEX["BodyRoll"]] and not inp.valid[CHANNEL_INDEX["BodyPitch"]]
    assert inp.valid[CHANNEL_INDEX["BodyVx"]] and inp.valid[CHANNEL_INDEX["BodyRateZ"]]
    assert inp.node_status[NODE["BMU"]] == NodeStatus.MISSING
    assert rx.counts["timeout"] == 1


def test_first_timeout_for_messages_never_seen():
    rx = Receiver(DB, RxConfig(first_timeout_s=0.5))
    fl = Sender("CORNER_FL")
    rx.tick_input(0.0)
    for k in range(100):  # only CORNER_FL talks
        rx.on_frame(fl.frame(0.005 * k + 0.001))
        rx.tick_input(0.005 * (k + 1))
    assert rx.counts["timeout"] == 0  # 0.495 s after the first tick
    for k in range(100, 102):
        rx.on_frame(fl.frame(0.005 * k + 0.001))
        inp = rx.tick_input(0.005 * (k + 1))
    assert rx.counts["timeout"] == len(NOMINAL) - 1  # every other consumed message, once
    assert inp.node_status[NODE["CORNER_FL"]] == NodeStatus.OK
    assert (np.delete(inp.node_status, NODE["CORNER_FL"]) == NodeStatus.MISSING).all()
    off = Receiver(DB, RxConfig(first_timeout_s=0.0))
    off.tick_input(0.0)
    off.tick_input(100.0)
    assert off.counts["timeout"] == 0


# ---------------------------------------------------------------------------- state machine
def test_error_burst_drives_valid_to_invalid_and_good_frames_bring_it_back():
    cal = RxConfig()  # window 8, MaxErrorStateValid 2, MinOkStateInvalid 5, MaxErrorStateInvalid 0
    rx, s = Receiver(DB, cal), Sender("CORNER_FL")
    t = make_valid(rx, s, n=1 + 8)  # a full window of OKs
    before = values_of(rx, t)
    for k in range(cal.max_error_state_valid + 1):
        rx.on_frame(flip(s.frame(t), 4, 0x01))
        s.p.counter = (s.p.counter - 1) % 16
        inp = rx.tick_input(t + 0.001)
        still_valid = k < cal.max_error_state_valid  # VALID while errors <= MaxErrorStateValid
        assert inp.node_status[NODE["CORNER_FL"]] == (NodeStatus.OK if still_valid else NodeStatus.INVALID)
        assert inp.valid[CHANNEL_INDEX["SpringForce_FL"]] == still_valid
        t += 0.005
    assert rx.message_states()["CORNER_FL"]["state"] == "INVALID"
    # Back to VALID needs MaxErrorStateInvalid = 0 errors left in the window of 8, i.e. 8 good
    # frames after the burst (which also gives >= MinOkStateInvalid OKs). Until then nothing is used.
    for k in range(cal.window_size):
        rx.on_frame(s.frame(t, SpringForce_FL=2000.0 + k))
        inp = rx.tick_input(t + 0.001)
        last = k == cal.window_size - 1
        assert inp.node_status[NODE["CORNER_FL"]] == (NodeStatus.OK if last else NodeStatus.INVALID), k
        assert values_of(rx, t + 0.001) == ([2000.0 + k, before[1]] if last else before)
        t += 0.005
    assert rx.counts["crc"] == cal.max_error_state_valid + 1


def test_repeats_count_as_neither_ok_nor_error():
    # A sender stuck on one counter: each REPEATED takes a window slot without being OK, so
    # after window_size repeats no OK is left and MinOkStateValid = 1 fails: VALID -> INVALID.
    cal = RxConfig()
    rx, s = Receiver(DB, cal), Sender("CORNER_FL")
    t = make_valid(rx, s)
    stuck = s.frame(t)
    rx.on_frame(stuck)
    for k in range(cal.window_size):
        rx.on_frame(Frame(t + 0.005 * (k + 1), stuck.arbitration_id, stuck.data))
        state = rx.message_states()["CORNER_FL"]
        assert state["error_count"] == 0
        assert state["state"] == ("INVALID" if k == cal.window_size - 1 else "VALID"), k
    assert rx.counts["counter"] == cal.window_size
    assert rx.tick_input(t + 0.05).node_status[NODE["CORNER_FL"]] == NodeStatus.INVALID


def test_errors_during_init_lead_to_invalid():
    cal = RxConfig()  # MaxErrorStateInit 1
    rx, s = Receiver(DB, cal), Sender("CORNER_FL")
    rx.on_frame(s.frame(0.0))  # NODATA -> INIT
    for k in range(cal.max_error_state_init + 1):
        rx.on_frame(flip(s.frame(0.005 * (k + 1)), 2, 0x40))
    assert rx.message_states()["CORNER_FL"]["state"] == "INVALID"
    # Only corrupted frames from the start: NODATA (no data yet), reported MISSING.
    rx2 = Receiver(DB, cal)
    for k in range(20):
        rx2.on_frame(flip(s.frame(0.005 * k), 3, 0x01))
    assert rx2.message_states()["CORNER_FL"]["state"] == "NODATA"
    assert rx2.tick_input(0.1).node_status[NODE["CORNER_FL"]] == NodeStatus.MISSING


def test_fresh_latches_exactly_once_per_new_sample():
    rx = Receiver(DB, RxConfig())
    fl, rr = Sender("CORNER_FL"), Sender("CORNER_RR")
    t = make_valid(rx, fl)
    fl_idx = [CHANNEL_INDEX[n] for n in FL_CHANNELS]
    inp = rx.tick_input(t)
    assert inp.fresh[fl_idx].all() and inp.fresh.sum() == 2
    assert not rx.tick_input(t + 0.001).fresh.any()  # no new sample: not fresh again
    rx.on_frame(fl.frame(t + 0.002))
    rx.on_frame(fl.frame(t + 0.003))  # two samples between ticks: one fresh flag
    assert rx.tick_input(t + 0.004).fresh.sum() == 2
    assert not rx.tick_input(t + 0.005).fresh.any()
    rx.on_frame(flip(fl.frame(t + 0.006), 3, 0x08))  # rejected: not fresh
    assert not rx.tick_input(t + 0.007).fresh.any()
    for k in range(rx.cal.min_ok_state_init):  # accepted but INIT: not published, not fresh
        rx.on_frame(rr.frame(t + 0.008 + 0.001 * k))
    assert not rx.tick_input(t + 0.012).fresh.any()
    rx.on_frame(rr.frame(t + 0.013))  # the frame that makes it VALID is published
    inp = rx.tick_input(t + 0.014)
    assert inp.fresh[[CHANNEL_INDEX["SpringForce_RR"], CHANNEL_INDEX["WheelSpeedZ_RR"]]].all()
    assert inp.fresh.sum() == 2


# ---------------------------------------------------------------------------- contract and configuration
def _patched_dbc(tmp_path: Path, old: str, new: str) -> Path:
    text = DEFAULT_DBC.read_text()
    assert old in text
    path = tmp_path / "patched.dbc"
    path.write_text(text.replace(old, new))
    return path


def test_missing_channel_is_a_contract_error(tmp_path):
    db = load_database(_patched_dbc(tmp_path, "SpringForce_FL", "SpringForce_XX"))
    with pytest.raises(ContractError, match="SpringForce_FL"):
        Receiver(db, RxConfig())


def test_channel_not_received_by_the_ecu_is_a_contract_error(tmp_path):
    # BMU_Attitude stays consumed (BodyRoll still goes to FDI_ECU), but BodyPitch no longer does.
    old = ' SG_ BodyPitch : 32|16@1- (0.0001,0) [-1.5|1.5] "rad" FDI_ECU'
    db = load_database(_patched_dbc(tmp_path, old, old.replace("FDI_ECU", "HIL_BENCH")))
    with pytest.raises(ContractError, match="BodyPitch"):
        Receiver(db, RxConfig())


def test_consumed_message_without_e2e_is_a_contract_error(tmp_path):
    db = load_database(_patched_dbc(tmp_path, 'BA_ "E2E_DataID" BO_ 289 4370;', ""))
    with pytest.raises(ContractError, match="BMU_Rate"):
        Receiver(db, RxConfig())


def test_default_rx_table_matches_the_dataclass_defaults():
    # the shipped table writes every default out, and adds the vehicle's gradient limits
    # (a unit-level RxConfig checks no gradient: tests/test_gradient.py covers it)
    table = read_toml(DEFAULT_CALIBRATION)["rx"]
    shipped = from_table(RxConfig, table, "default.toml: [rx]")
    assert set(shipped.max_rate) == {
        "SpringForce",
        "WheelSpeedZ",
        "BodyV",
        "BodyRate",
        "BodyRoll",
        "BodyPitch",
        "MotorTorque",
    }
    assert dataclasses.replace(shipped, max_rate={}) == RxConfig()


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"timeout_cycles": 1.0}, "timeout_cycles"),
        ({"window_size": 0}, "window_size"),
        ({"min_ok_state_valid": 0}, "min_ok_state_valid"),
        ({"min_ok_state_init": 6}, "min_ok_state_init"),  # > min_ok_state_invalid 5
        ({"max_error_state_invalid": 2}, "max_error_state_init"),  # > max_error_state_init 1
        ({"window_size": 4}, "min_ok_state_invalid"),  # 5 + 0 > 4
        ({"first_timeout_s": -1.0}, "first_timeout_s"),
        ({"windowsize": 8}, "windowsize"),  # typo: unknown key
    ],
)
def test_invalid_rx_tables_are_config_errors(table, key):
    with pytest.raises(ConfigError, match=key):
        from_table(RxConfig, table, "cal.toml: [rx]")


def test_report_is_json_ready_and_consistent():
    rx, s = Receiver(DB, RxConfig()), Sender("CORNER_FL")
    t = make_valid(rx, s)
    rx.on_frame(flip(s.frame(t), 3, 1))
    rx.on_frame(Frame(t, 0x7FF, b""))
    rep = json.loads(json.dumps(rx.report()))
    assert rep["received"] == 4 and rep["unknown"] == 1 and rep["not_consumed"] == 0
    assert rep["rejected"] == {"crc": 1, "counter": 0, "timeout": 0, "range": 0, "gradient": 0, "dlc": 0}
    states = json.loads(json.dumps(rx.message_states()))
    assert states["CORNER_FL"]["rejected"]["crc"] == 1 and states["CORNER_FL"]["node"] == "CORNER_FL"
    assert states["CORNER_FL"]["window"][-1] == "ERROR" and states["CORNER_RR"]["state"] == "NODATA"


# ---------------------------------------------------------------------------- property-based
_MESSAGES = ("CORNER_FL", "BMU_Velocity", "PT_WheelTorque")  # 2, 3 and 4 signals; dense enough to reach VALID
_SIGNALS = {name: tuple(NOMINAL[name]) for name in _MESSAGES}

_op = st.tuples(
    st.integers(0, len(_MESSAGES) - 1),  # which message
    st.sampled_from(["good", "good", "good", "flip", "dlc", "repeat", "jump", "range", "stale"]),
    st.integers(0, 7),  # byte to corrupt / signal to push out of range / how far back to replay
    st.integers(1, 255),  # xor mask (a burst of at most 8 bits: CRC-8 detects every one)
    st.integers(0, 2**32 - 1),  # seed for the signal values
    st.integers(0, 3),  # time step in ms (mostly within the 20 ms timeout per message, sometimes not)
)


def _raw_value(sig, seed: int, k: int) -> float:
    """An in-range value of ``sig`` on its DBC grid, from ``seed``."""
    lo = math.ceil((sig.minimum - sig.offset) / sig.scale)
    hi = math.floor((sig.maximum - sig.offset) / sig.scale)
    raw = lo + (seed * (k + 7919)) % (hi - lo + 1)
    return raw * sig.scale + sig.offset


@settings(derandomize=True, max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_op, min_size=1, max_size=150))
def test_property_corruption_never_reaches_the_values(ops):
    rx = Receiver(DB, RxConfig())
    senders = [Sender(name) for name in _MESSAGES]
    genuine: list[set[tuple[float, ...]]] = [set() for _ in _MESSAGES]  # contents of correctly protected frames
    history: list[list[bytes]] = [[] for _ in _MESSAGES]
    expect = {"flip": 0, "dlc": 0}
    sent = 0
    t = 0.0
    for mi, kind, idx, mask, seed, dt_ms in ops:
        s = senders[mi]
        t += dt_ms * 1e-3
        names = _SIGNALS[s.msg.name]
        sigs = {name: _raw_value(s.msg.get_signal_by_name(name), seed, k) for k, name in enumerate(names)}
        if kind == "range":
            name = _SIGNALS[s.msg.name][idx % len(_SIGNALS[s.msg.name])]
            sig = s.msg.get_signal_by_name(name)
            sigs[name] = sig.maximum + sig.scale if seed % 2 else sig.minimum - sig.scale
            frame = s.unchecked(t, **sigs)
        elif kind == "stale" and history[mi]:
            frame = Frame(t, s.msg.frame_id, history[mi][-1 - idx % len(history[mi])])
        else:
            if kind == "repeat":
                s.p.counter = (s.p.counter - 1) % 16
            elif kind == "jump":
                s.p.counter = (s.p.counter + 4 + idx) % 16
            data = s.p.encode(sigs)
            frame = Frame(t, s.msg.frame_id, data)
            if kind not in ("flip", "dlc"):  # sent intact: its content may legitimately be published
                decoded = s.msg.decode(data)
                genuine[mi].add(tuple(decoded[n] for n in _SIGNALS[s.msg.name]))
                history[mi].append(data)
            if kind == "flip":
                frame = flip(frame, idx, mask)
                expect["flip"] += 1
            elif kind == "dlc":
                frame = Frame(t, s.msg.frame_id, data[: idx % 8])
                expect["dlc"] += 1
        rx.on_frame(frame)
        sent += 1
        inp = rx.tick_input(t + 1e-4)
        for mj, name in enumerate(_MESSAGES):
            vals = tuple(float(inp.values[CHANNEL_INDEX[n]]) for n in _SIGNALS[name])
            assert all(math.isnan(v) for v in vals) or vals in genuine[mj], (name, vals)
    c = rx.counts
    assert c["crc"] == expect["flip"] and c["dlc"] == expect["dlc"]
    assert c["received"] + c["crc"] + c["counter"] + c["range"] + c["dlc"] == sent
