"""The bus contract: the DBC loads strictly, every range fits its scaling, E2E layout holds,
and it reads well in other tools: every signal has a comment, the DTC signal's value table
is the DTC table, "not available" values are declared and inside their ranges, the send
types are the Vector-standard ones, EcuState's values are read from its value table."""

import subprocess
import sys

import cantools
import pytest

from ecu_fdi.contract.dbc import DEFAULT_DBC, ECU_NODE, cycle_time_s, is_diagnostic, load_database, message_attribute
from ecu_fdi.contract.e2e import e2e_spec
from ecu_fdi.contract.errors import ContractError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import CHANNELS, SENSOR_NODES
from ecu_fdi.core.dtc import DTC_TABLE, dtc_to_str
from ecu_fdi.core.tx import NOT_AVAILABLE, EcuStates, ecu_states, est_not_available, not_available_raw

DB = load_database()
SENSOR_MESSAGES = [m for m in DB.messages if set(m.senders) & set(SENSOR_NODES)]


def raw_limits(sig):
    """Smallest and largest physical value the signal's raw field can carry."""
    if sig.is_signed:
        lo_raw, hi_raw = -(2 ** (sig.length - 1)), 2 ** (sig.length - 1) - 1
    else:
        lo_raw, hi_raw = 0, 2**sig.length - 1
    a, b = lo_raw * sig.scale + sig.offset, hi_raw * sig.scale + sig.offset
    return min(a, b), max(a, b)


def test_loads_strictly_with_cantools():
    db = cantools.database.load_file(str(DEFAULT_DBC), strict=True)
    assert {n.name for n in db.nodes} >= {*SENSOR_NODES, ECU_NODE, "HIL_BENCH"}


@pytest.mark.parametrize("sig", [s for m in DB.messages for s in m.signals], ids=lambda s: s.name)
def test_every_signal_range_fits_its_scaling(sig):
    assert sig.minimum is not None and sig.maximum is not None, f"{sig.name}: no range"
    lo, hi = raw_limits(sig)
    assert lo <= sig.minimum < sig.maximum <= hi, f"{sig.name}: [{sig.minimum}, {sig.maximum}] outside [{lo}, {hi}]"


@pytest.mark.parametrize("msg", SENSOR_MESSAGES, ids=lambda m: m.name)
def test_sensor_frames_have_cycle_time_and_e2e(msg):
    assert cycle_time_s(msg) in (0.005, 0.010)
    spec = e2e_spec(DB, msg)
    assert spec is not None and spec.data_id > 0
    assert msg.length == 8


def test_e2e_data_ids_are_unique():
    # every message but the UDS ones, which ISO-TP carries (no counter, no CRC of ours)
    ids = [message_attribute(DB, m, "E2E_DataID") for m in DB.messages if not is_diagnostic(DB, m)]
    assert len(ids) == len(set(ids)) and all(ids)


def test_the_uds_messages_are_the_diagnostic_servers_addresses():
    from ecu_fdi.contract.uds import FUNCTIONAL_REQUEST_ID, PHYSICAL_REQUEST_ID, RESPONSE_ID

    diag = {m.frame_id: m for m in DB.messages if is_diagnostic(DB, m)}
    assert set(diag) == {FUNCTIONAL_REQUEST_ID, PHYSICAL_REQUEST_ID, RESPONSE_ID}
    assert diag[RESPONSE_ID].senders == [ECU_NODE]
    assert all(m.senders == ["TESTER"] for i, m in diag.items() if i != RESPONSE_ID)
    assert all(m.length == 8 and not m.is_extended_frame for m in diag.values())


def test_every_consumed_channel_is_sent_to_the_ecu():
    consumed = {s.name for m in DB.messages for s in m.signals if ECU_NODE in s.receivers}
    assert set(CHANNELS) <= consumed


def test_signal_comments_state_resolution():
    for msg in SENSOR_MESSAGES:
        for sig in msg.signals:
            if sig.name.startswith("E2E_"):
                continue
            assert sig.comment and "resolution" in sig.comment.lower() and "range" in sig.comment.lower(), (
                f"{msg.name}.{sig.name}: comment must state resolution"
            )


def test_cantools_dump_prints_it():
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DEFAULT_DBC)], capture_output=True, text=True, check=True
    ).stdout
    assert "CORNER_FL" in out and "FDI_DTC" in out


def test_missing_or_broken_dbc_is_a_contract_error(tmp_path):
    with pytest.raises(ContractError, match="not found"):
        load_database(tmp_path / "none.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 1 X: 8 Y\n SG_ A : 0|80@1+ (1,0) [0|1] "" Y\n')
    with pytest.raises(ContractError, match="bad.dbc"):
        load_database(bad)


# -- readability in other tools ---------------------------------------------------------------

#: The Vector CANdb++ / interaction-layer definitions of the send-type attributes.
VECTOR_MSG_SEND_TYPES = [
    "Cyclic",
    "NotUsed",
    "NotUsed",
    "NotUsed",
    "NotUsed",
    "NotUsed",
    "NotUsed",
    "IfActive",
    "NoMsgSendType",
    "NotUsed",
]
VECTOR_SIG_SEND_TYPES = [
    "Cyclic",
    "OnWrite",
    "OnWriteWithRepetition",
    "OnChange",
    "OnChangeWithRepetition",
    "IfActive",
    "IfActiveWithRepetition",
    "NoSigSendType",
    "NotUsed",
    "NotUsed",
    "NotUsed",
    "NotUsed",
    "NotUsed",
]


def _physical(sig, raw):
    return raw * sig.scale + sig.offset


def test_every_signal_has_a_comment():
    missing = [f"{m.name}.{s.name}" for m in DB.messages for s in m.signals if not (s.comment or "").strip()]
    assert not missing, f"signals without a comment: {', '.join(missing)}"


def test_dtc_value_table_is_the_dtc_table_both_ways():
    sig = DB.get_message_by_name("FDI_DTC").get_signal_by_name("DTC")
    table = {int(raw): str(name) for raw, name in (sig.choices or {}).items()}
    expected = {d.dtc: d.code for d in DTC_TABLE}
    assert sorted(set(table) - set(expected)) == [], "DBC value-table entries that are not in DTC_TABLE"
    assert sorted(set(expected) - set(table)) == [], "DTC_TABLE rows missing from the DBC value table"
    assert table == expected
    assert table[0x5A1092] == "C1A10-92" == dtc_to_str(0x5A1092)
    assert len(sig.choices) == len(DTC_TABLE)  # no duplicate raw values hidden by the dict


@pytest.mark.parametrize("sig", [s for m in DB.messages for s in m.signals if s.choices], ids=lambda s: s.name)
def test_every_value_table_entry_lies_inside_its_signal_range(sig):
    # a strict encoder (cantools strict=True, the range checks of generated C code) accepts
    # every declared value, including "not available"
    tol = abs(sig.scale) * 1e-6
    for raw, name in sig.choices.items():
        value = _physical(sig, raw)
        assert sig.minimum - tol <= value <= sig.maximum + tol, (
            f"{sig.name} {name!r} = {value} outside [{sig.minimum}, {sig.maximum}]"
        )


def test_estimate_declares_its_not_available_value_at_the_range_minimum():
    sig = DB.get_message_by_name("FDI_DTC").get_signal_by_name("DTC_EstChange")
    raw = not_available_raw(sig)
    assert raw == -(2 ** (sig.length - 1)) == -2048  # the raw value on the bus since 1.0: unchanged
    assert sig.choices == {raw: NOT_AVAILABLE}
    assert est_not_available(DB) == pytest.approx(sig.minimum, abs=1e-12) == pytest.approx(-1.024)
    assert sig.maximum == 1 and sig.scale == 0.0005  # only the minimum was widened


def test_send_types_are_the_vector_standard_ones():
    defs = DB.dbc.attribute_definitions
    assert defs["GenMsgSendType"].choices == VECTOR_MSG_SEND_TYPES
    assert defs["GenSigSendType"].choices == VECTOR_SIG_SEND_TYPES
    for m in DB.messages:
        fast = message_attribute(DB, m, "GenMsgCycleTimeFast")
        if m.send_type == "Cyclic":
            assert m.cycle_time, f"{m.name}: cyclic without GenMsgCycleTime"
        elif m.send_type == "IfActive":  # cyclic while active, at GenMsgCycleTimeFast
            assert fast and fast == m.cycle_time, m.name
        elif m.send_type == "NoMsgSendType":  # only signal-triggered sends: never cyclic
            assert not m.cycle_time and not fast, m.name
        else:
            pytest.fail(f"{m.name}: GenMsgSendType {m.send_type!r} is not a send type of the standard")
        for s in m.signals:
            send = s.dbc.attributes.get("GenSigSendType") if s.dbc else None
            index = (
                send.value if send is not None else VECTOR_SIG_SEND_TYPES.index(defs["GenSigSendType"].default_value)
            )
            assert VECTOR_SIG_SEND_TYPES[index] in ("Cyclic", "OnWrite"), f"{m.name}.{s.name}"
    # the meaning of each message's sending, as before the standard names
    assert DB.get_message_by_name("HIL_FaultInject").send_type == "NoMsgSendType"  # was "Event"
    assert DB.get_message_by_name("FDI_DTC").send_type == "IfActive"  # was "CyclicAndSpontaneous"
    assert DB.get_message_by_name("FDI_LearnRequest").send_type == "NoMsgSendType"  # a command
    assert DB.get_message_by_name("HIL_SensorFaultInject").send_type == "NoMsgSendType"  # a command
    assert {m.name for m in DB.messages if m.send_type == "Cyclic"} == {m.name for m in DB.messages} - {
        "HIL_FaultInject",
        "HIL_SensorFaultInject",
        "FDI_LearnRequest",
        "FDI_DTC",
        "UDS_FunctionalRequest",  # on request: ISO-TP
        "UDS_PhysicalRequest",
        "UDS_Response",
    }


def _signal_send_type(msg, name):
    attr = DB.get_message_by_name(msg).get_signal_by_name(name).dbc.attributes.get("GenSigSendType")
    return VECTOR_SIG_SEND_TYPES[attr.value] if attr is not None else "Cyclic"


def test_event_driven_frames_are_triggered_by_their_signals():
    # NoMsgSendType: each command's signals are written and sent once
    for name in ("FI_Component", "FI_Change", "FI_Active"):
        assert _signal_send_type("HIL_FaultInject", name) == "OnWrite"
    assert _signal_send_type("FDI_LearnRequest", "LR_Command") == "OnWrite"
    for name in ("SFI_Kind", "SFI_Signal", "SFI_Size", "SFI_Active"):
        assert _signal_send_type("HIL_SensorFaultInject", name) == "OnWrite"
    # IfActive: the cyclic repeat of active DTCs, plus one frame per status change
    assert _signal_send_type("FDI_DTC", "DTC_Status") == "OnWrite"


def test_ecu_states_are_the_value_table_by_name():
    sig = DB.get_message_by_name("FDI_Status").get_signal_by_name("EcuState")
    states = ecu_states(DB)
    assert {name: getattr(states, name) for name in EcuStates._fields} == {str(n): r for r, n in sig.choices.items()}


def _dbc_with(tmp_path, old, new):
    text = DEFAULT_DBC.read_text()
    assert text.count(old) == 1
    path = tmp_path / "variant.dbc"
    path.write_text(text.replace(old, new))
    return load_database(path)


ECU_STATE_VAL = 'VAL_ 768 EcuState 0 "INIT" 1 "RUN" 2 "DEGRADED" 3 "OVERRUN" ;'


def test_the_ecu_sends_the_ecu_state_the_value_table_names(tmp_path):
    from ecu_fdi.core.ecu import Ecu

    db = _dbc_with(tmp_path, ECU_STATE_VAL, 'VAL_ 768 EcuState 3 "INIT" 2 "RUN" 1 "DEGRADED" 0 "OVERRUN" ;')
    assert ecu_states(db) == EcuStates(INIT=3, RUN=2, DEGRADED=1, OVERRUN=0)
    status = db.get_message_by_name("FDI_Status")
    out = Ecu(db=db).tick(0.0)  # no frames yet, filters settling: INIT
    frames = [f for f in out.frames if f.arbitration_id == status.frame_id]
    assert len(frames) == 1
    assert status.decode(frames[0].data, decode_choices=False)["EcuState"] == 3
    assert status.decode(frames[0].data)["EcuState"] == "INIT"


def test_an_ecu_state_value_table_without_a_state_is_a_contract_error(tmp_path):
    db = _dbc_with(tmp_path, ECU_STATE_VAL, 'VAL_ 768 EcuState 0 "INIT" 1 "RUN" 2 "DEGRADED" ;')
    with pytest.raises(ContractError, match="EcuState.*missing OVERRUN"):
        ecu_states(db)


def test_an_estimate_without_a_declared_not_available_value_is_a_contract_error(tmp_path):
    db = _dbc_with(tmp_path, 'VAL_ 769 DTC_EstChange -2048 "n/a" ;\n', "")
    with pytest.raises(ContractError, match="DTC_EstChange.*'n/a'"):
        est_not_available(db)


def test_cantools_decode_shows_dtc_texts_and_not_available():
    from ecu_fdi.contract.logio import format_candump
    from ecu_fdi.core.tx import Transmitter

    tx = Transmitter(DB, 0.005)
    frames: list[Frame] = [
        tx.dtc_frame(1.0, 0x5A1092, 0x09, float("nan"), ("Ks1",)),
        tx.dtc_frame(1.1, 0xDA1081, 0x09, 0.0, ()),
    ]
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(DEFAULT_DBC)],
        input="".join(format_candump(f) for f in frames),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    first, second = out.splitlines()
    assert "DTC: C1A10-92" in first and "DTC_EstChange: n/a" in first and "5902482" not in first
    assert "DTC: U1A10-81" in second and "DTC_EstChange: 0.0" in second
