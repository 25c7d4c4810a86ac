"""The DBC with other tools: strict encoders accept every frame the ECU sends (the "not
available" estimate included), and the C code ``cantools generate_c_source`` makes of it,
the contract a real ECU would be built from, compiles with ``gcc -Wall -Wextra -Werror``
and packs the same bytes as the Python side."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys

import cantools
import pytest
from cantools.database.can.c_source import camel_to_snake_case

from ecu_fdi.contract.dbc import DEFAULT_DBC, load_database
from ecu_fdi.contract.e2e import COUNTER_SIGNAL, CRC_SIGNAL
from ecu_fdi.core.tx import NOT_AVAILABLE, Transmitter, est_not_available, not_available_raw
from ecu_fdi.shell.verdict import DtcMonitor

DB = load_database()
DTC_MSG = DB.get_message_by_name("FDI_DTC")
EST = DTC_MSG.get_signal_by_name("DTC_EstChange")
GCC = shutil.which("gcc")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror"]


def _dtc_signals(est):
    return {
        CRC_SIGNAL: 0,
        COUNTER_SIGNAL: 0,
        "DTC": 0x5A1092,
        "DTC_Status": 0x09,
        "DTC_EstChange": est,
        "DTC_Candidates": 0x01,
    }


def _raw_est(data: bytes) -> int:
    return DTC_MSG.decode(data, decode_choices=False, scaling=False)["DTC_EstChange"]


def test_strict_cantools_encodes_the_not_available_estimate():
    by_name = DTC_MSG.encode(_dtc_signals(NOT_AVAILABLE), strict=True)
    by_value = DTC_MSG.encode(_dtc_signals(est_not_available(DB)), strict=True)
    assert by_name == by_value
    assert _raw_est(by_name) == not_available_raw(EST) == -2048
    assert DTC_MSG.decode(by_name)["DTC_EstChange"] == NOT_AVAILABLE
    assert DTC_MSG.decode(by_name)["DTC"] == "C1A10-92"
    with pytest.raises(cantools.database.EncodeError):  # one LSB below the n/a value is still refused
        DTC_MSG.encode(_dtc_signals(est_not_available(DB) - EST.scale), strict=True)


@pytest.mark.parametrize("est", [math.nan, -5.0, -1.0235, -1.0, -0.05, 0.0, 0.4, 1.0, 3.0])
def test_every_dtc_frame_the_ecu_sends_encodes_strictly(est):
    frame = Transmitter(DB, 0.005).dtc_frame(0.0, 0x5A1092, 0x09, est, ("Ks1",))
    decoded = DTC_MSG.decode(frame.data, decode_choices=False)
    assert DTC_MSG.encode(decoded, strict=True) == frame.data  # a strict encoder sends the same bytes


def test_a_real_estimate_never_goes_out_as_not_available():
    tx = Transmitter(DB, 0.005)
    na = not_available_raw(EST)
    assert _raw_est(tx.dtc_frame(0.0, 0x5A1092, 0x09, math.nan, ("Ks1",)).data) == na
    for est in (-1.0234, -1.0235, -1.024, -1.0241, -1.1, -5.0, -math.inf):
        assert _raw_est(tx.dtc_frame(0.0, 0x5A1092, 0x09, est, ("Ks1",)).data) == na + 1, est
    # and the bench reads them so: the n/a raw value is "no estimate", one LSB above it an estimate
    mon = DtcMonitor(DB)
    none = mon.on_frame(tx.dtc_frame(0.0, 0x5A1092, 0x09, math.nan, ("Ks1",)))
    low = mon.on_frame(tx.dtc_frame(0.1, 0x5A1092, 0x09, -5.0, ("Ks1",)))
    assert none.est_change is None
    assert low.est_change == pytest.approx(-1.0235)


def test_estimates_inside_the_old_range_keep_their_raw_values():
    # the bytes on the bus did not move: raw = round(est / 0.0005) on [-1, 1], as with the range [-1|1]
    tx = Transmitter(DB, 0.005)
    for k in range(-2000, 2001, 7):
        est = k * 0.0005
        assert _raw_est(tx.dtc_frame(0.0, 0x5A1092, 0x09, est, ("Ks1",)).data) == k


def test_cantools_writes_and_rereads_the_dbc_strictly():
    again = cantools.database.load_string(DB.as_dbc_string(), database_format="dbc", strict=True)
    for m in DB.messages:
        m2 = again.get_message_by_name(m.name)
        assert (m2.frame_id, m2.length, m2.send_type, m2.cycle_time) == (
            m.frame_id,
            m.length,
            m.send_type,
            m.cycle_time,
        )
        for s in m.signals:
            s2 = m2.get_signal_by_name(s.name)
            assert (s2.minimum, s2.maximum, s2.comment) == (s.minimum, s.maximum, s.comment), s.name
            assert {int(k): str(v) for k, v in (s2.choices or {}).items()} == {
                int(k): str(v) for k, v in (s.choices or {}).items()
            }


# -- the generated C contract ----------------------------------------------------------------


def _c_literal(value: int) -> str:
    return f"({value})" if value < 0 else f"{value}u"


def _c_main() -> str:
    """A C program that checks every value-table entry against the generated range checks
    and prints the FDI_DTC frame packed with the n/a estimate and the DTC C1A10-92."""
    checks = []
    for m in DB.messages:
        for s in m.signals:
            fn = f"fdi_vehicle_{camel_to_snake_case(m.name)}_{camel_to_snake_case(s.name)}_is_in_range"
            for raw, name in (s.choices or {}).items():
                checks.append(
                    f'    if (!{fn}({_c_literal(int(raw))})) {{ printf("out of range: {s.name} {name}\\n"); bad = 1; }}'
                )
    return "\n".join(
        [
            "#include <stdio.h>",
            "#include <string.h>",
            '#include "fdi_vehicle.h"',
            "",
            "int main(void)",
            "{",
            "    struct fdi_vehicle_fdi_dtc_t msg;",
            "    uint8_t data[FDI_VEHICLE_FDI_DTC_LENGTH];",
            "    int bad = 0;",
            "    int i;",
            *checks,
            "    memset(&msg, 0, sizeof(msg));",
            "    msg.dtc_est_change = FDI_VEHICLE_FDI_DTC_DTC_EST_CHANGE_N_A_CHOICE;",
            "    msg.dtc = FDI_VEHICLE_FDI_DTC_DTC_C1_A10_92_CHOICE;",
            "    msg.dtc_status = 0x09u;",
            "    msg.dtc_candidates = 0x01u;",
            "    if (fdi_vehicle_fdi_dtc_pack(&data[0], &msg, sizeof(data)) != (int)sizeof(data)) {",
            '        printf("pack failed\\n");',
            "        return 2;",
            "    }",
            "    for (i = 0; i < (int)sizeof(data); i++) {",
            '        printf("%02x", data[i]);',
            "    }",
            '    printf("\\n");',
            "    return bad;",
            "}",
            "",
        ]
    )


@pytest.fixture(scope="module")
def c_source(tmp_path_factory):
    out = tmp_path_factory.mktemp("c_contract")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "cantools",
            "generate_c_source",
            "--database-name",
            "fdi_vehicle",
            "-o",
            str(out),
            str(DEFAULT_DBC),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    assert (out / "fdi_vehicle.c").is_file() and (out / "fdi_vehicle.h").is_file()
    return out


def test_generated_c_source_names_the_value_tables(c_source):
    header = (c_source / "fdi_vehicle.h").read_text()
    assert "#define FDI_VEHICLE_FDI_DTC_DTC_EST_CHANGE_N_A_CHOICE (-2048)" in header
    assert "#define FDI_VEHICLE_FDI_DTC_DTC_C1_A10_92_CHOICE (5902482u)" in header
    assert "#define FDI_VEHICLE_FDI_STATUS_ECU_STATE_OVERRUN_CHOICE (3u)" in header


@pytest.mark.skipif(GCC is None, reason="gcc not installed: the C code generated from the DBC is not compiled here")
def test_generated_c_source_compiles_with_gcc_warnings_as_errors(c_source):
    proc = subprocess.run(
        [GCC, *CFLAGS, "-c", "fdi_vehicle.c", "-o", "fdi_vehicle.o"],
        cwd=c_source,
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr


@pytest.mark.skipif(GCC is None, reason="gcc not installed: the C code generated from the DBC is not compiled here")
def test_generated_c_packs_the_not_available_estimate_as_python_does(c_source):
    (c_source / "main.c").write_text(_c_main())
    build = subprocess.run(
        [GCC, *CFLAGS, "main.c", "fdi_vehicle.c", "-o", "contract_check"],
        cwd=c_source,
        capture_output=True,
        text=True,
        check=False,
    )
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(c_source / "contract_check")], capture_output=True, text=True, check=False)
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.strip() == DTC_MSG.encode(_dtc_signals(NOT_AVAILABLE), strict=True).hex()
