"""The DTC table: unique codes, the J2012 layout, C codes for components, U codes for comm."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu_fdi.contract.errors import FdiError
from ecu_fdi.contract.names import COMPONENTS, SENSOR_NODES
from ecu_fdi.core import dtc


def test_codes_are_unique_24_bit_numbers_and_texts():
    codes = [d.dtc for d in dtc.DTC_TABLE]
    assert len(set(codes)) == len(codes)
    assert all(0 <= c <= 0xFFFFFF for c in codes)
    assert len({d.text for d in dtc.DTC_TABLE}) == len(dtc.DTC_TABLE)
    assert all(d.cause for d in dtc.DTC_TABLE)


@pytest.mark.parametrize(
    ("text", "number"),
    [
        # SAE J2012: letter in bits 15-14 of the base (P 00, C 01, B 10, U 11), then 2 + 12 bits
        ("P0300-00", 0x030000),
        ("C1A10-92", 0x5A1092),
        ("B1234-56", 0x923456),
        ("U0100-87", 0xC10087),
        ("U3000-48", 0xF00048),
        ("U3000-44", 0xF00044),
    ],
)
def test_j2012_text_and_number(text, number):
    assert dtc.dtc_to_str(number) == text
    assert dtc.str_to_dtc(text) == number
    assert dtc.str_to_dtc(text.lower()) == number


@settings(derandomize=True, max_examples=300)  # derandomised: the same examples on every run
@given(st.integers(min_value=0, max_value=0xFFFFFF))
def test_string_round_trip_for_every_24_bit_value(number):
    assert dtc.str_to_dtc(dtc.dtc_to_str(number)) == number


@pytest.mark.parametrize("bad", ["C1A1-92", "X1A10-92", "C4A10-92", "C1A10-9G", "C1A10", "", 42])
def test_malformed_text_is_an_error_naming_the_input(bad):
    with pytest.raises(FdiError, match="expected"):
        dtc.str_to_dtc(bad)


def test_out_of_range_number_is_an_error():
    with pytest.raises(FdiError, match="expected an integer 0..0xFFFFFF"):
        dtc.dtc_to_str(0x1000000)


def test_each_component_has_its_own_chassis_code_with_performance_failure_type():
    springs = [dtc.component_dtc(f"Ks{i}").code for i in range(1, 5)]
    dampers = [dtc.component_dtc(f"Bs{i}").code for i in range(1, 5)]
    assert springs == ["C1A10-92", "C1A11-92", "C1A12-92", "C1A13-92"]
    assert dampers == ["C1A20-92", "C1A21-92", "C1A22-92", "C1A23-92"]
    for c in COMPONENTS:
        d = dtc.component_dtc(c)
        assert d.kind is dtc.Kind.COMPONENT and d.subject == c
        assert d.dtc >> 22 == 0b01  # chassis
        assert d.dtc & 0xFF == 0x92  # performance or incorrect operation


def test_not_isolable_is_a_chassis_code_distinct_from_the_components():
    d = dtc.NOT_ISOLABLE
    assert d.code[0] == "C" and d.kind is dtc.Kind.NOT_ISOLABLE
    assert d.dtc not in {dtc.component_dtc(c).dtc for c in COMPONENTS}


def test_each_sensor_node_has_network_codes_for_timeout_and_invalid_data():
    for node in SENSOR_NODES:
        missing, invalid = dtc.node_dtc(node, "missing"), dtc.node_dtc(node, "invalid")
        assert missing.code[0] == invalid.code[0] == "U"
        assert missing.dtc & 0xFF == 0x87 and invalid.dtc & 0xFF == 0x81
        assert missing.dtc >> 8 == invalid.dtc >> 8  # one base code per node, two failure types
        assert missing.subject == invalid.subject == node
    bases = {dtc.node_dtc(n, "missing").dtc >> 8 for n in SENSOR_NODES}
    assert len(bases) == len(SENSOR_NODES)


def test_overrun_has_its_own_network_code():
    assert dtc.OVERRUN.code == "U3000-48"
    assert dtc.OVERRUN.kind is dtc.Kind.ECU


def test_an_unreadable_dtc_memory_has_the_control_modules_data_memory_code():
    d = dtc.MEMORY_LOST
    assert (d.code, d.dtc) == ("U3000-44", 0xF00044) and d.dtc & 0xFF == dtc.FTB_DATA_MEMORY == 0x44
    assert d.kind is dtc.Kind.ECU and d.subject == "ECU"
    assert d.severity is dtc.Severity.MAINTENANCE_ONLY and not d.warning_indicator
    assert d.text == "Control module: DTC memory unreadable, defaults used"
    assert dtc.by_code("U3000-44") is d and d is not dtc.OVERRUN
    # appended after the older rows (the Dem slots of those did not move); only the sensor rows follow
    i = dtc.DTC_TABLE.index(d)
    assert i == 24 and dtc.DTC_TABLE[i - 1] is dtc.BASELINE_DISCARDED
    assert all(dtc.is_sensor_dtc(x.dtc) for x in dtc.DTC_TABLE[i + 1 :])


def test_severity_and_lamp_follow_the_kind():
    # only a suspension fault asks for a halt and the lamp; a refused or discarded baseline is
    # maintenance (a worn part the learning refused still fails its own test against the old values)
    for d in dtc.DTC_TABLE:
        suspension = d.kind in (dtc.Kind.COMPONENT, dtc.Kind.NOT_ISOLABLE)
        assert d.warning_indicator is suspension
        assert d.severity is (dtc.Severity.CHECK_AT_NEXT_HALT if suspension else dtc.Severity.MAINTENANCE_ONLY)


def test_each_sensor_channel_has_chassis_codes_appended_after_the_older_rows():
    from ecu_fdi.contract.names import CHANNELS

    first = dtc.DTC_TABLE.index(dtc.MEMORY_LOST) + 1
    sensor_rows = dtc.DTC_TABLE[first:]
    assert {d.subject for d in sensor_rows} == set(CHANNELS)
    for ch in CHANNELS:
        implausible = dtc.sensor_dtc(ch, "implausible")
        assert implausible.code[0] == "C" and implausible.dtc & 0xFF == 0x64 and implausible.subject == ch
        if ch.startswith("MotorTorque_"):  # not watched for stuck: a coasting wheel's torque holds still
            with pytest.raises(FdiError, match="no stuck DTC"):
                dtc.sensor_dtc(ch, "stuck")
        else:
            stuck = dtc.sensor_dtc(ch, "stuck")
            assert stuck.dtc & 0xFF == 0x2A and stuck.dtc >> 8 == implausible.dtc >> 8  # one base per channel
    assert len({d.dtc >> 8 for d in sensor_rows}) == len(CHANNELS)
    assert len(sensor_rows) == len(dtc.STUCK_CHANNELS) + len(CHANNELS) + 4
    assert not any(dtc.is_sensor_dtc(d.dtc) for d in dtc.DTC_TABLE[:first])
    for corner in ("FL", "FR", "RL", "RR"):  # the spring-force sensors' zero (the damper residuals' mean)
        bias = dtc.sensor_dtc(f"SpringForce_{corner}", "bias")
        assert bias.dtc & 0xFF == 0x28 and bias.dtc >> 8 == dtc.sensor_dtc(f"SpringForce_{corner}", "stuck").dtc >> 8
    with pytest.raises(FdiError, match="no bias DTC"):
        dtc.sensor_dtc("BodyVx", "bias")
    with pytest.raises(FdiError, match="expected 'stuck', 'implausible' or 'bias'"):
        dtc.sensor_dtc("BodyVx", "bent")
    with pytest.raises(FdiError, match="expected one of"):
        dtc.sensor_dtc("SteerAngle", "stuck")


def test_lookups_reject_unknown_names():
    with pytest.raises(FdiError, match="expected one of"):
        dtc.component_dtc("Ks5")
    with pytest.raises(FdiError, match="expected one of"):
        dtc.node_dtc("ABS", "missing")
    with pytest.raises(FdiError, match="expected 'missing' or 'invalid'"):
        dtc.node_dtc("BMU", "late")
    with pytest.raises(FdiError, match="DTC table"):
        dtc.by_code("P0300-00")
    assert dtc.by_code("C1A21-92") is dtc.component_dtc("Bs2")
    assert dtc.by_code(0x5A2192) is dtc.component_dtc("Bs2")


def test_format_table_lists_every_dtc_with_its_text_and_cause():
    text = dtc.format_table()
    for d in dtc.DTC_TABLE:
        assert d.code in text and d.text in text and d.cause in text
    assert len(text.splitlines()) == 1 + 2 * len(dtc.DTC_TABLE)


def test_bench_decoder_reads_the_same_text():
    from ecu_fdi.shell import verdict

    for d in dtc.DTC_TABLE:
        assert verdict.dtc_to_str(d.dtc) == d.code
