"""Robustness under bad input, end to end: plant frames -> bus faults -> ECU -> its DTC frames.

Each case mangles the plant's frame stream of a short healthy run (``tests/files/
rb_nominal.toml``: 4 s, every wheel excited, default noise, fixed seed) with a bus fault
from ``tests/bus_faults.py``, replays it through a fresh ECU on the replay frame clock, and
judges the ECU the way a bench does: from its ``FDI_DTC`` frames (``DtcMonitor``), its
``FDI_Status`` frames and ``receiver.report()``. None of them may ever yield a suspension
DTC (a C code) or an exception (docs/contract.md#robustness-under-bad-input).

Where the expectations come from:

* rejected-frame counts: the number of frames the mangler acted on (the test's own
  injection), and the number of consumed frames counted from the DBC (the ECU consumes
  a message when it receives one of its signals and does not send it);
* lost-communication DTCs: the U code of the node from the DTC table, failure type 0x87
  (missing message, timeout) or 0x81 (invalid data, E2E state INVALID); timing from the
  calibration (timeout 4 cycles, comm debounce 20 ms / 100 ms) with generous margins;
* which residuals a node's loss suspends: docs/method.md#inputs-of-each-residual (Res_i uses corner i and the
  body speeds; Res5..7 use the corner forces ResA..ResD, i.e. corners 1+2, 1+3, 1+4, the
  body DBG (BMU) and the motor torque (PTS)).

The property-based test is derandomized (``derandomize=True``: the same examples on every
run); to reproduce a failure run ``pytest tests/test_robustness.py -k property`` and read
the falsifying example hypothesis prints (a list of ``Op``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bus_faults as bf
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from ecu_fdi.contract.dbc import ECU_NODE, default_database, is_diagnostic
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import CHANNEL_INDEX, SENSOR_NODES
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dtc import OVERRUN, dtc_to_str, node_dtc

DB = default_database()
CAL = load_calibration()
DT = CAL.ecu.dt
NOMINAL = bf.FILES / "rb_nominal.toml"
DURATION = 4.0
TEST_FAILED = 0x01
OVERRUN_CODE = OVERRUN.code

#: Messages the ECU consumes, from the DBC: it receives a signal and is not a sender.
CONSUMED = frozenset(
    m.frame_id
    for m in DB.messages
    if any(ECU_NODE in s.receivers for s in m.signals) and ECU_NODE not in m.senders and not is_diagnostic(DB, m)
)
#: ...of which those with a deadline (cyclic: the sensors'); a command (FDI_LearnRequest) has none
MONITORED = frozenset(i for i in CONSUMED if DB.get_message_by_frame_id(i).cycle_time)

#: Residuals (1..7) that use a node's signals (docs/method.md#inputs-of-each-residual).
USES = {
    "CORNER_FL": {1, 5, 6, 7},  # Res1; ResA enters Res5 = A+B, Res6 = A+C, Res7 = -A+D
    "CORNER_FR": {2, 5},
    "CORNER_RL": {3, 6},
    "CORNER_RR": {4, 7},
    "BMU": {1, 2, 3, 4, 5, 6, 7},  # corner speeds Z_i from vz, wx, wy; body forces from all velocities
    "PTS": {5, 6, 7},  # TM in the pitch equation Ty' of the body DBG
}

#: Consumed messages per sensor node (what times out when the node goes silent).
NODE_CONSUMED = {node: sorted(i for i in bf.node_ids(DB, node) if i in CONSUMED) for node in SENSOR_NODES}


@dataclass
class Outcome:
    report: dict
    dtcs: object  # DtcMonitor
    status: list  # decoded FDI_Status frames (t, signals)
    ecu: object
    bus_stats: list = None  # decoded FDI_BusStats frames (t, signals)


@pytest.fixture(scope="module", autouse=True)
def _kalman_design_once():
    with bf.kalman_design_cached():
        yield


@pytest.fixture(scope="module")
def stream() -> list[Frame]:
    return bf.plant_stream(NOMINAL)


def run(frames: list[Frame]) -> Outcome:
    ecu, res = bf.run_replay(frames)
    stats = DB.get_message_by_name("FDI_BusStats")
    bus_stats = [(f.timestamp, stats.decode(f.data)) for f in res.out_frames if f.arbitration_id == stats.frame_id]
    return Outcome(ecu.receiver.report(), res.dtcs, bf.decode_status(res.out_frames, DB), ecu, bus_stats)


def consumed_count(frames: list[Frame]) -> int:
    """Frames with a consumed id, as a receiver classifies them (standard id, data frame)."""
    return sum(
        1
        for f in frames
        if f.arbitration_id in CONSUMED and not (f.is_extended_id or f.is_remote_frame or f.is_error_frame)
    )


def failed_codes(out: Outcome) -> set[str]:
    """Every DTC whose testFailed bit was ever set in an FDI_DTC frame."""
    return {dtc_to_str(r.dtc) for r in out.dtcs.timeline if r.status & TEST_FAILED}


def assert_no_suspension_dtc(out: Outcome) -> None:
    c_codes = sorted(c for c in failed_codes(out) if c.startswith("C"))
    assert not c_codes, f"suspension DTCs under bad input: {c_codes}; detections {out.dtcs.detections()}"
    assert out.dtcs.detections() == []


def rejected(out: Outcome, **expected: int) -> None:
    """The report's rejection counts: the given ones, all others zero."""
    want = {reason: expected.get(reason, 0) for reason in ("crc", "counter", "timeout", "range", "gradient", "dlc")}
    assert out.report["rejected"] == want


def status_between(out: Outcome, t0: float, t1: float) -> list[dict]:
    rows = [sig for t, sig in out.status if t0 <= t < t1]
    assert rows, f"no FDI_Status frame in [{t0}, {t1})"
    return rows


def completed_share(rows: list[dict], j: int) -> float:
    return sum(1 for sig in rows if not sig[f"ResNotCompleted_{j}"]) / len(rows)


# ------------------------------------------------------------------------------ baseline
def test_clean_stream_gives_no_dtc_and_counts_every_frame(stream):
    """The reference for every case below: the unmangled stream is quiet and fully accepted,
    and the residual tests do complete (so "no C code" below is not vacuous)."""
    out = run(stream)
    assert failed_codes(out) == set()
    assert out.report["received"] == consumed_count(stream)
    rejected(out)
    assert out.report["not_consumed"] == len(stream) - consumed_count(stream)  # PT_Steering: for the bench only
    assert out.report["unknown"] == out.report["remote"] == out.report["error_frames"] == 0
    rows = status_between(out, 1.5, DURATION)
    for j in range(1, 8):
        assert completed_share(rows, j) >= 0.5, f"Res{j} completed in only {completed_share(rows, j):.0%} of 1.5-4 s"
    assert all(not any(sig[f"CommLost_{n}"] for n in SENSOR_NODES) for sig in rows)


# ------------------------------------------------------------------------------ CRC
@pytest.mark.parametrize(
    "message, byte, mask",
    [
        ("CORNER_FL", 0, 0x01),  # the CRC byte itself
        ("BMU_Rate", 3, 0x80),  # a data bit (BodyRateX sign), CRC left as sent
        ("PT_WheelTorque", 1, 0x0F),  # the alive counter nibble
    ],
)
def test_sparse_crc_errors_are_counted_and_raise_no_dtc(stream, message, byte, mask):
    """One corrupted frame in 20: rejected, the sample is simply missing; E2E stays VALID."""
    m = bf.corrupt(stream, bf.Select(bf.ids_of(DB, message), 1.0, 3.5, every=20), byte=byte, mask=mask)
    assert m.n == 25  # 2.5 s of a 5 ms message
    out = run(m.frames)
    rejected(out, crc=m.n)
    assert out.report["received"] == consumed_count(stream) - m.n
    assert failed_codes(out) == set()
    # the bench sees the count on the bus: FDI_BusStats, every 100 ms
    t_last, last = out.bus_stats[-1]
    assert t_last > 3.5 and last["RxRejected"] == m.n and last["TxFailed"] == 0
    assert [sig["RxRejected"] for t, sig in out.bus_stats if t < 1.0] == [0] * sum(
        1 for t, _ in out.bus_stats if t < 1.0
    )


@pytest.mark.parametrize(
    "node, message, kind",
    [
        ("CORNER_FL", "CORNER_FL", "crc"),
        ("BMU", "BMU_Rate", "crc"),
        ("PTS", "PT_WheelTorque", "crc"),
        ("CORNER_RR", "CORNER_RR", "range"),
        ("BMU", "BMU_Velocity", "range"),
    ],
)
def test_dense_errors_on_one_node_make_it_invalid(stream, node, message, kind):
    """Every other frame bad for 1 s: E2E INVALID -> U code 0x81 of that node, its residuals
    not completed, no suspension DTC; good frames again -> VALID, testFailed clears."""
    sel = bf.Select(bf.ids_of(DB, message), 1.5, 2.5, every=2)
    if kind == "crc":
        m = bf.corrupt(stream, sel)
    else:
        sig = next(s for s in DB.get_message_by_name(message).signals if s.name not in ("E2E_CRC", "E2E_Counter"))
        m = bf.set_signal(stream, DB, sel, **{sig.name: sig.maximum + sig.scale})  # one LSB beyond the DBC max
    assert m.n == 100
    out = run(m.frames)
    rejected(out, **{kind: m.n})
    assert_no_suspension_dtc(out)

    invalid = node_dtc(node, "invalid").code
    assert invalid.startswith("U") and invalid.endswith("-81")
    episodes = out.dtcs.other_dtcs()
    assert [e["dtc"] for e in episodes] == [invalid], episodes  # no 0x87: the good half keeps arriving
    ep = episodes[0]
    # 3 errors in the 8-frame window after 15 ms, then the 20 ms comm debounce
    assert 1.5 < ep["detected_s"] <= 1.6
    # back to VALID after 5 clean frames (25 ms), then the 100 ms pass debounce
    assert ep["cleared_s"] is not None and 2.5 < ep["cleared_s"] <= 3.0

    rows = status_between(out, 1.65, 2.5)
    for sig in rows:
        assert sig[f"CommLost_{node}"] == 1
        assert sig["EcuState"] == 2  # DEGRADED: some tests suspended by signal loss (DBC value table)
        for j in USES[node]:
            assert sig[f"ResNotCompleted_{j}"] == 1, f"Res{j} uses {node} and must not complete while it is INVALID"
    for j in set(range(1, 8)) - USES[node]:
        assert completed_share(rows, j) >= 0.5, f"Res{j} does not use {node}; it should go on being tested"
    assert all(not sig[f"CommLost_{node}"] for sig in status_between(out, 3.0, DURATION))


# ------------------------------------------------------------------------------ counter
@pytest.mark.parametrize("message", ["CORNER_FR", "BMU_Attitude", "PT_WheelTorque"])
def test_repeated_counter_frames_are_counted_and_raise_no_dtc(stream, message):
    """A frame delivered twice (a gateway repeat): the copy is REPEATED, the original counts."""
    m = bf.repeat(stream, bf.Select(bf.ids_of(DB, message), 1.0, 3.5, every=10))
    assert m.n > 0
    out = run(m.frames)
    rejected(out, counter=m.n)
    assert out.report["received"] == consumed_count(stream)  # every original accepted
    assert failed_codes(out) == set()


def test_counter_jump_costs_one_frame_and_raises_no_dtc(stream):
    """Two frames lost in a row (delta 3 = E2E_MaxDeltaCounter) pass as OKSOMELOST; a frame
    replayed out of order (delta 15) is a wrong sequence, rejected once."""
    lost = bf.drop(stream, bf.Select(bf.ids_of(DB, "CORNER_RL"), 2.0, 2.009)).frames  # 2.000 and 2.005 lost
    out = run(lost)
    rejected(out)
    assert out.report["received"] == consumed_count(stream) - 2
    swapped = bf.apply_ops(stream, DB, [bf.Op("swap", (_index_of(stream, "CORNER_RL", 2.0) + 0.5) / len(stream), 0)])
    out = run(swapped)
    rejected(out, counter=1)  # the older frame now comes second: delta 15
    assert out.report["received"] == consumed_count(stream) - 1
    assert failed_codes(out) == set()


def _index_of(frames: list[Frame], message: str, t: float) -> int:
    fid = DB.get_message_by_name(message).frame_id
    return next(i for i, f in enumerate(frames) if f.arbitration_id == fid and f.timestamp >= t)


# ------------------------------------------------------------------------------ silence
@pytest.mark.parametrize("node", SENSOR_NODES)
def test_silent_node_gives_its_missing_dtc_and_recovers(stream, node):
    """A node silent from 1.5 to 2.5 s: every one of its consumed messages times out once,
    U code 0x87 of the node, its residuals suspended, never a C code (also not after its
    return, when the filters restart); testFailed clears once it is back."""
    m = bf.silence(stream, DB, node, 1.5, 2.5)
    out = run(m.frames)
    rejected(out, timeout=len(NODE_CONSUMED[node]))
    assert out.report["received"] == consumed_count(m.frames)
    assert_no_suspension_dtc(out)

    missing = node_dtc(node, "missing").code
    assert missing.startswith("U") and missing.endswith("-87")
    episodes = out.dtcs.other_dtcs()
    assert [e["dtc"] for e in episodes] == [missing], episodes
    ep = episodes[0]
    # timeout after 4 x 5 ms without a frame (last frame at 1.495 s), then the 20 ms debounce
    assert 1.5 < ep["detected_s"] <= 1.6
    # requalified after a few frames, then the 100 ms pass debounce
    assert ep["cleared_s"] is not None and 2.5 < ep["cleared_s"] <= 3.0

    rows = status_between(out, 1.6, 2.5)
    for sig in rows:
        assert sig[f"CommLost_{node}"] == 1
        for j in USES[node]:
            assert sig[f"ResNotCompleted_{j}"] == 1, f"Res{j} uses {node} and must not complete while it is silent"
    for j in set(range(1, 8)) - USES[node]:
        assert completed_share(rows, j) >= 0.5, f"Res{j} does not use {node}; it should go on being tested"


@pytest.mark.parametrize("node", ["CORNER_RR", "BMU"])
def test_node_silent_from_power_up_or_to_the_end(stream, node):
    """Never seen: the first timeout (ComFirstTimeout) gives 0x87; lost for good: it never clears."""
    never = bf.silence(stream, DB, node, -1.0, DURATION + 1.0)
    out = run(never.frames)
    assert_no_suspension_dtc(out)
    episodes = out.dtcs.other_dtcs()
    assert [e["dtc"] for e in episodes] == [node_dtc(node, "missing").code]
    assert episodes[0]["detected_s"] <= CAL.rx.first_timeout_s + 0.1 and episodes[0]["cleared_s"] is None
    assert out.report["received"] == consumed_count(never.frames)

    gone = bf.silence(stream, DB, node, 2.0, DURATION + 1.0)
    out = run(gone.frames)
    assert_no_suspension_dtc(out)
    episodes = out.dtcs.other_dtcs()
    assert [e["dtc"] for e in episodes] == [node_dtc(node, "missing").code]
    assert 2.0 < episodes[0]["detected_s"] <= 2.1 and episodes[0]["cleared_s"] is None


def test_every_node_silent_at_once_is_a_bus_off_without_c_codes(stream):
    """The whole bus gone for 0.5 s (a bus-off): one 0x87 per sensor node, all recover."""
    m = bf.drop(stream, bf.Select(None, 2.0, 2.5))
    out = run(m.frames)
    assert_no_suspension_dtc(out)
    episodes = out.dtcs.other_dtcs()
    assert sorted(e["dtc"] for e in episodes) == sorted(node_dtc(n, "missing").code for n in SENSOR_NODES)
    assert all(e["cleared_s"] is not None and 2.5 < e["cleared_s"] <= 3.0 for e in episodes)
    rejected(out, timeout=len(MONITORED))


# ------------------------------------------------------------------------------ range
@pytest.mark.parametrize(
    "message, signal, value",
    [
        ("CORNER_RL", "SpringForce_RL", 16000.5),  # one LSB (0.5 N) above the DBC maximum 16000
        ("CORNER_FR", "WheelSpeedZ_FR", -6.5002),  # one LSB below the minimum -6.5
        ("BMU_Velocity", "BodyVz", 6.0002),
        ("PT_WheelTorque", "MotorTorque_RR", -2000.5),
    ],
)
def test_sparse_out_of_range_frames_are_counted_and_raise_no_dtc(stream, message, signal, value):
    m = bf.set_signal(stream, DB, bf.Select(bf.ids_of(DB, message), 1.0, 3.5, every=25), **{signal: value})
    assert m.n > 0
    out = run(m.frames)
    rejected(out, range=m.n)
    assert out.report["received"] == consumed_count(stream) - m.n
    assert failed_codes(out) == set()


def test_out_of_range_drops_the_whole_frame(stream):
    """The last CORNER_RL frame carries an out-of-range spring force and a plausible but
    distinctive wheel speed: neither may reach the diagnoser."""
    fid = DB.get_message_by_name("CORNER_RL").frame_id
    idx = [i for i, f in enumerate(stream) if f.arbitration_id == fid]
    last = stream[idx[-1]]
    m = bf.set_signal(
        stream,
        DB,
        bf.Select(frozenset({fid}), last.timestamp, math.inf),
        SpringForce_RL=-16000.5,
        WheelSpeedZ_RL=1.2346,
    )
    assert m.n == 1
    out = run(m.frames)
    rejected(out, range=1)
    before = DB.get_message_by_frame_id(fid).decode(stream[idx[-2]].data)
    seen = out.ecu.receiver.tick_input(last.timestamp + DT).values
    assert seen[CHANNEL_INDEX["WheelSpeedZ_RL"]] == pytest.approx(before["WheelSpeedZ_RL"], abs=1e-12)
    assert seen[CHANNEL_INDEX["SpringForce_RL"]] == pytest.approx(before["SpringForce_RL"], abs=1e-12)


# ------------------------------------------------------------------------------ DLC, ids
@pytest.mark.parametrize("length", [0, 4, 7])
def test_wrong_data_length_is_counted_and_raises_no_dtc(stream, length):
    m = bf.set_length(stream, bf.Select(bf.ids_of(DB, "CORNER_FR", "BMU_Rate"), 1.0, 3.5, every=30), length)
    assert m.n > 0
    out = run(m.frames)
    rejected(out, dlc=m.n)
    assert out.report["received"] == consumed_count(stream) - m.n
    assert failed_codes(out) == set()


def test_foreign_frames_are_counted_and_ignored(stream):
    """Unknown ids, an extended id that shadows a consumed standard id, DBC frames the ECU
    does not consume (the bench's command, the ECU's own output), remote and error frames."""
    fl = DB.get_message_by_name("CORNER_FL").frame_id
    times = [0.7 + 0.05 * k for k in range(60)]  # 0.7 .. 3.65 s
    unknown = [Frame(t, bf.UNKNOWN_ID, bytes(8)) for t in times[::3]]
    extended = [Frame(t, fl, bytes(8), is_extended_id=True) for t in times[1::3]]
    names = ["HIL_FaultInject", "FDI_Status", "FDI_DTC", "FDI_Residual"] * 5
    foreign = [
        Frame(t, DB.get_message_by_name(name).frame_id, bytes(8))
        for t, name in zip(times[2::3], names)
        if name == "HIL_FaultInject"
    ]
    # the ECU's own frames, as a record of the bus holds them: not received live, ignored in replay
    own = [
        Frame(t, DB.get_message_by_name(name).frame_id, bytes(8))
        for t, name in zip(times[2::3], names)
        if name != "HIL_FaultInject"
    ]
    remote = [Frame(t + 0.001, fl, b"", is_remote_frame=True) for t in times[::4]]
    errors = [Frame(t + 0.002, 0x004, bytes(8), is_error_frame=True) for t in times[::5]]
    m = bf.insert(stream, unknown + extended + foreign + own + remote + errors)
    out = run(m.frames)
    rejected(out)
    assert out.report["received"] == consumed_count(stream)
    assert out.report["unknown"] == len(unknown) + len(extended)
    assert out.report["not_consumed"] == len(stream) - consumed_count(stream) + len(foreign)
    assert out.report["own"] == len(own) == 15
    assert out.report["remote"] == len(remote)
    assert out.report["error_frames"] == len(errors)
    assert failed_codes(out) == set()
    # FDI_BusStats carries the counts to the bench (cyclic 100 ms, from the DBC)
    assert len(out.bus_stats) == pytest.approx(DURATION / 0.1, abs=1)
    last = out.bus_stats[-1][1]
    assert last["RxUnknown"] == len(unknown) + len(extended)
    assert last["RxNotConsumed"] == out.report["not_consumed"]
    assert last["RxRejected"] == 0
    unknown_seen = [sig["RxUnknown"] for _, sig in out.bus_stats]
    assert unknown_seen == sorted(unknown_seen) and unknown_seen[0] == 0  # counts since power-up


# ------------------------------------------------------------------------------ skipped ticks
def run_with_stall(frames: list[Frame], stall_at: float, stall_s: float) -> Outcome:
    """Replay where the ECU misses every tick in [stall_at, stall_at + stall_s), as a live
    ECU does when its process stalls (tools/GC pauses, a loaded host): the frames of the gap
    are all delivered before the next tick, which is flagged as an overrun (ecu_fdi.shell.live)."""
    from ecu_fdi.core.ecu import Ecu, FrameClock

    ecu = Ecu()
    clock = FrameClock(ecu.dt)
    out_frames, pending_overrun = [], False
    for f in frames:
        for t in clock.due(f.timestamp):
            if stall_at <= t < stall_at + stall_s:
                pending_overrun = True
                continue
            out_frames.extend(ecu.tick(t, overrun=pending_overrun).frames)
            pending_overrun = False
        ecu.on_frame(f)
    from ecu_fdi.shell.verdict import DtcMonitor

    mon = DtcMonitor(DB)
    for f in out_frames:
        mon.on_frame(f)
    return Outcome(ecu.receiver.report(), mon, bf.decode_status(out_frames, DB), ecu)


@pytest.mark.parametrize("stall_at, stall_s", [(1.0, 0.02), (2.0, 0.1), (2.7, 0.02), (3.1, 0.5)])
def test_skipped_ticks_restart_the_filters_and_raise_no_suspension_dtc(stream, stall_at, stall_s):
    """Ticks skipped by an overrun break the fixed step the running integrals assume: before
    the core restarted its filters at an overrun, each of these stalls gave a false C code
    (C1A30-92 and Ks1..Ks4). Now: the overrun DTC only, every residual not completed for the
    filter's settle time after the stall, then tested again."""
    out = run_with_stall(stream, stall_at, stall_s)
    assert_no_suspension_dtc(out)
    assert [e["dtc"] for e in out.dtcs.other_dtcs()] == [OVERRUN_CODE]
    resume = stall_at + stall_s
    settle = CAL.kalman.settle_s
    rows = status_between(out, resume + 2 * DT, resume + settle - 2 * DT)
    for j in range(1, 8):
        assert completed_share(rows, j) == 0.0, f"Res{j} completed while its filter was settling after the stall"
    if resume + settle + 1.0 < DURATION:
        late = status_between(out, resume + settle + 0.5, DURATION)
        for j in range(1, 8):
            assert completed_share(late, j) >= 0.5, f"Res{j} is not tested again after the stall"


# ------------------------------------------------------------------------------ property
_ops = st.lists(
    st.builds(bf.Op, st.sampled_from(bf.OP_KINDS), st.floats(0.0, 1.0), st.integers(0, 10_000)),
    min_size=1,
    max_size=12,
)


@settings(derandomize=True, max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=_ops)
def test_property_random_mangling_never_raises_nor_gives_a_c_code(stream, ops):
    frames = bf.apply_ops(stream, DB, ops)
    out = run(frames)
    assert_no_suspension_dtc(out)
    # every comm DTC is a U code of a sensor node or the ECU; nothing else can fail
    allowed = {node_dtc(n, k).code for n in SENSOR_NODES for k in ("missing", "invalid")}
    assert failed_codes(out) <= allowed
    event(f"comm DTCs failed: {len(failed_codes(out))}")  # --hypothesis-show-statistics
    event(f"frames rejected: {'some' if any(out.report['rejected'].values()) else 'none'}")
    # every frame is classified exactly once
    rep = out.report
    n_consumed = consumed_count(frames)
    assert rep["received"] + sum(v for k, v in rep["rejected"].items() if k != "timeout") == n_consumed
    assert rep["unknown"] + rep["not_consumed"] + rep["remote"] + rep["error_frames"] == len(frames) - n_consumed
