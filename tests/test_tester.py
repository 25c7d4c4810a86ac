"""fdi-tester against the real diagnostic server, in one process.

The ECU is the core of a faulty drive (``tests/golden/inputs/bs2.log.gz``: Bs2 +5 %,
DTC C1A21-92 confirmed), power-cycled, then served by ``LiveEcu`` with its UDS server on
the pure-Python ISO-TP stack, on a python-can virtual bus of its own (a virtual bus
crosses threads, not processes). ``fdi-tester``'s ``main`` talks to it over that bus,
exactly as the command line does. No sensor frames reach the live ECU, so its
lost-communication DTCs (U1A10-87 ...) fail and confirm within its first seconds: the
tests look at the suspension DTCs.
"""

import contextlib
import copy
import json
import math
import threading
import time
import uuid

import can
import pytest
from replayed import replay_input

import ecu_fdi
from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.contract.uds import DIDS, ROUTINES
from ecu_fdi.core.dtc import DTC_TABLE, dtc_to_str
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.core.signature import FSM
from ecu_fdi.shell.live import LiveEcu
from ecu_fdi.shell.nvm import Nvm
from ecu_fdi.shell.tester import UsageError, dtc_text, main, parse_dtc
from ecu_fdi.shell.uds import LiveServices

BS2_DTC = "C1A21-92"
#: Generous: the tests judge what the ECU answers, not how fast (a loaded CI machine).
TIMEOUT = "3"


@pytest.fixture(scope="module")
def faulty_core():
    ecu, _ = replay_input("bs2.log.gz")
    ecu.power_cycle()
    return ecu


@pytest.fixture
def faulty_ecu(faulty_core):
    return copy.deepcopy(faulty_core)  # each test changes its own ECU (a clear, a learning)


@contextlib.contextmanager
def serving(ecu, nvm=None, interface="virtual", channel=None, uds="python"):
    """The live ECU with its UDS server, by default on a virtual bus of its own; yields the channel."""
    channel = channel or f"tester-{uuid.uuid4()}"
    bus = can.Bus(interface=interface, channel=channel)
    services = LiveServices(rebuild=Ecu, nvm=nvm, uds=uds, interface=interface, channel=channel)
    live = LiveEcu(bus, ecu, services=[services])
    failure = []

    def run():
        try:
            live.run()
        except BaseException as exc:  # the server's own failure: reported by the test
            failure.append(exc)

    thread = threading.Thread(target=run, name="live-ecu", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 10.0
        while (services.server is None or live.ticks < 2) and thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert services.server is not None, "the UDS server did not start"
        yield channel
    finally:
        live.stop()
        thread.join(timeout=10.0)
        bus.shutdown()
        if failure:  # the root cause of whatever the tester saw (no answer)
            raise AssertionError(f"the live ECU failed: {failure[0]!r}") from failure[0]
    assert not thread.is_alive(), "the live ECU did not stop"


def run_tester(capsys, channel, *args, timeout=TIMEOUT):
    """``fdi-tester --interface virtual --channel CHANNEL ARGS``: (exit code, stdout, stderr)."""
    capsys.readouterr()
    code = main(["--interface", "virtual", "--channel", channel, "--timeout", timeout, *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def status_of(capsys, channel, dtc):
    code, out, _ = run_tester(capsys, channel, "--json", "dtcs", "--mask", "FF")
    assert code == 0
    return {d["dtc"]: d for d in json.loads(out)["dtcs"]}[dtc]["status"]


# -- without an ECU ----------------------------------------------------------------------------


def test_dtc_text_is_the_tables_own_for_every_dtc():
    for row in DTC_TABLE:
        assert dtc_text(row.dtc) == dtc_to_str(row.dtc)
        assert parse_dtc(dtc_to_str(row.dtc)) == row.dtc
        assert parse_dtc(dtc_to_str(row.dtc).lower()) == row.dtc
        assert parse_dtc(f"0x{row.dtc:06X}") == row.dtc
    for bad in ("C1A2-92", "X1A21-92", "C4A21-92", "C1A21", "12345", "0x1000000", ""):
        with pytest.raises(UsageError, match="expected the J2012 text"):
            parse_dtc(bad)


def test_bad_input_exits_2_saying_what_was_expected_before_any_bus_is_opened(capsys):
    channel = f"nobody-{uuid.uuid4()}"
    code, _, err = run_tester(capsys, channel, "snapshot", "C1A2X-92")
    assert code == 2 and "DTC: expected the J2012 text" in err and "'C1A2X-92'" in err
    code, _, err = run_tester(capsys, channel, "read", "learnedBaselin")
    assert code == 2 and "DID: expected a number or a name" in err and "0xFD01 learnedBaseline" in err
    code, _, err = run_tester(capsys, channel, "write-tolerance", "70%")
    assert code == 2 and "expected 0.50 % .. 50.00 %, got 70 %" in err
    code, _, err = run_tester(capsys, channel, "write-tolerance", "5%", "5%")
    assert code == 2 and "expected 1 or 8 values" in err
    code, _, err = run_tester(capsys, channel, "write", "0xF195", "1")
    assert code == 2 and "is not writable; writable: 0xFD20 operatorTolerance" in err
    code, _, err = run_tester(capsys, channel, "dtcs", "--mask", "1FF")
    assert code == 2 and "expected a status mask byte" in err
    code, _, err = run_tester(capsys, channel, "--kernel-isotp", "dtcs")
    assert code == 2 and "--kernel-isotp needs --interface socketcan" in err
    assert "Traceback" not in err


def test_help_lists_the_contracts_dids_and_routines(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for d in DIDS:
        assert f"0x{d.did:04X}  {d.name}" in out
    for r in ROUTINES:
        assert f"0x{r.rid:04X}  {r.name}" in out
    assert "exit codes" in out
    assert main(["read", "--help"]) == 0 and "0xFD20  operatorTolerance" in capsys.readouterr().out
    assert main(["dtcs", "--help"]) == 0 and "default mask 0xAF" in capsys.readouterr().out


def test_an_absent_ecu_is_exit_3_with_where_and_what_to_check(capsys):
    channel = f"nobody-{uuid.uuid4()}"
    code, out, err = run_tester(capsys, channel, "dtcs", timeout="0.2")
    assert code == 3 and out == ""
    assert err.strip() == (
        f"error: no answer from 0x7E0/0x7E8 on virtual:{channel} within 0.2 s: "
        "is `ecu-fdi run` running on that bus (with its UDS server)?"
    )


# -- against the server ------------------------------------------------------------------------


def test_dtcs_lists_the_confirmed_damper_fault_with_its_status_bits(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "dtcs")
        assert code == 0, err
        line = next(x for x in out.splitlines() if x.startswith(BS2_DTC))
        assert line.split()[1] == "0xEC"  # pending, confirmed, failed since the clear, lamp; new cycle
        assert line.split()[2:] == ["PDTC", "CDTC", "TFSLC", "TNCTOC", "WIR"]
        suspension = [x.split()[0] for x in out.splitlines()[1:] if x.startswith("C")]
        assert suspension == [BS2_DTC]

        code, out, _ = run_tester(capsys, channel, "--json", "dtcs", "--mask", "08")
        assert code == 0
        got = json.loads(out)
        assert got["mask"] == 0x08
        dtc = {d["dtc"]: d for d in got["dtcs"]}[BS2_DTC]
        assert dtc["number"] == "0x5A2192" and dtc["status"] == 0xEC and "CDTC" in dtc["bits"]


def test_snapshot_decodes_the_failure_of_the_damper(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "--json", "snapshot", BS2_DTC)
        assert code == 0, err
        got = json.loads(out)
        assert got["dtc"] == BS2_DTC and got["status"] & 0x08
        assert [r["record"] for r in got["snapshots"]] == [1, 2]
        bs2_residuals = {i + 1 for i in range(FSM.shape[0]) if FSM[i, COMPONENTS.index("Bs2")]}
        for record in got["snapshots"]:
            dids = {d["name"]: d["value"] for d in record["dids"]}
            assert set(dids) == {
                "snapshotTime",
                "snapshotSpeed",
                "snapshotMass",
                "snapshotResidual",
                "snapshotEstimate",
            }
            residual = dids["snapshotResidual"]
            assert residual["residual"] in bs2_residuals
            assert math.isfinite(residual["threshold"]) and residual["threshold"] > 0
            assert math.isfinite(residual["value"])
            assert 3.0 <= dids["snapshotTime"]["t"] <= 10.0  # the fault's window in the drive
            assert dids["snapshotEstimate"]["estimate"] > 0  # a damper 5 % harder: a positive change
            assert dids["snapshotMass"]["mass"] > 0
        extended = {r["name"]: r["value"] for r in got["extended"]}
        assert extended["occurrenceCounter"] >= 1
        assert extended["failedOperationCycles"] >= 1
        assert extended["cyclesSinceLastFailed"] is not None

        code, out, _ = run_tester(capsys, channel, "snapshot", "0x5A2192")
        assert code == 0
        assert out.splitlines()[0].startswith(f"{BS2_DTC}  0xEC")
        assert "snapshot 0x01 (first failure since the last clear)" in out
        assert f"residual Res{min(bs2_residuals)}" in out or any(f"residual Res{i}" in out for i in bs2_residuals)
        assert "0x01 occurrenceCounter" in out


def test_dtcs_with_snapshots_prints_each_dtcs_records(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "dtcs", "--snapshots")
        assert code == 0, err
        block = out.split(BS2_DTC, 1)[1]
        assert "snapshot 0x01" in block and "snapshot 0x02" in block
        assert "snapshotResidual" in block and "threshold" in block
        assert "extended data" in block and "0x05 failedOperationCycles" in block


def test_a_dtc_not_in_the_table_is_refused_with_the_nrcs_name_and_number(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "snapshot", "C1A99-92")
        assert code == 1 and out == ""
        assert err.strip() == (
            "error: ECU refused ReadDTCInformation: requestOutOfRange (0x31): C1A99-92 is not a DTC of the ECU's table"
        )
        code, _, err = run_tester(capsys, channel, "clear", "C1A99-92")
        assert code == 1 and "ECU refused ClearDiagnosticInformation: requestOutOfRange (0x31)" in err


def test_clear_leaves_no_suspension_dtc_confirmed(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "clear")
        assert code == 0, err
        assert out.strip() == "cleared all DTCs"
        code, out, _ = run_tester(capsys, channel, "--json", "dtcs", "--mask", "08")
        assert code == 0
        confirmed = [d["dtc"] for d in json.loads(out)["dtcs"]]
        assert not [d for d in confirmed if d.startswith("C")], confirmed  # U codes: no sensor frames here
        assert status_of(capsys, channel, BS2_DTC) == 0x50  # as after a clear (docs/uds.md 0x14)


def test_clear_of_one_dtc_clears_that_one(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "clear", BS2_DTC)
        assert code == 0, err
        assert out.strip() == f"cleared {BS2_DTC}"
        assert status_of(capsys, channel, BS2_DTC) == 0x50


def test_read_gives_the_software_version_and_decoded_dids_with_units(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "--json", "read", "0xF195", "activeDiagnosticSession")
        assert code == 0, err
        version, session = json.loads(out)
        assert version == {"did": "0xF195", "name": "SystemSupplierECUSoftwareVersion", "value": ecu_fdi.__version__}
        assert session["value"] == {"session": "default"}

        # without --timeout: the default P2 of the first answer
        capsys.readouterr()
        assert main(["--interface", "virtual", "--channel", channel, "read", "learnedBaseline", "FD03"]) == 0
        out = capsys.readouterr().out
        assert out.startswith("0xFD01 learnedBaseline\n  source     CALIBRATION\n")
        assert "N/m" in out and "N*s/m" in out
        assert "0xFD03 learningProgress\n  state    IDLE\n" in out


def test_learn_start_then_status_is_learning(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "learn", "status")
        assert code == 0, err
        assert out.startswith("baseline learning: IDLE")
        code, out, err = run_tester(capsys, channel, "learn", "start")
        assert code == 0, err
        assert out.strip() == "baseline learning started (LEARNING)"
        code, out, err = run_tester(capsys, channel, "--json", "learn", "status")
        assert code == 0, err
        got = json.loads(out)
        assert got["state"] == "LEARNING" and got["progress"]["state"] == "LEARNING"
        # the tester went back to the default session; the learning runs on
        code, out, _ = run_tester(capsys, channel, "--json", "read", "F186")
        assert json.loads(out)[0]["value"] == {"session": "default"}
        code, _, err = run_tester(capsys, channel, "learn", "start")
        assert code == 1
        assert "ECU refused RoutineControl: conditionsNotCorrect (0x22): a learning is already running" in err
        code, out, _ = run_tester(capsys, channel, "--json", "read", "F186")
        assert json.loads(out)[0]["value"] == {"session": "default"}  # left after the refusal too
        code, out, err = run_tester(capsys, channel, "learn", "stop")
        assert code == 0, err
        assert out.startswith("baseline learning stopped: ")  # no drive since the start: INSUFFICIENT


def test_session_and_reset(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "session", "extended")
        assert code == 0, err
        assert out.startswith("session extended (P2 50 ms, P2* 5000 ms)")
        code, out, _ = run_tester(capsys, channel, "read", "F186")
        assert "session  extended" in out  # within S3 of the last request
        code, out, err = run_tester(capsys, channel, "reset")
        assert code == 0, err
        code, out, err = run_tester(capsys, channel, "read", "F186")
        assert code == 0, err
        assert "session  default" in out  # the restarted ECU


def test_write_tolerance_is_read_back(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(
            capsys, channel, "--json", "write-tolerance", "4%", "4%", "4%", "4%", "8%", "8%", "8%", "8%"
        )
        assert code == 0, err
        got = json.loads(out)["value"]
        assert [round(got[c], 6) for c in COMPONENTS] == [0.04] * 4 + [0.08] * 4
        code, out, err = run_tester(capsys, channel, "write", "operatorTolerance", "0.05")
        assert code == 0, err
        assert out.startswith("wrote 0xFD20 operatorTolerance\n  Ks1  5.00 %\n")


def test_cycle_restarts_the_operation_cycle(capsys, faulty_ecu):
    with serving(faulty_ecu) as channel:
        code, out, err = run_tester(capsys, channel, "cycle")
        assert code == 0, err
        assert out.strip() == "operation cycle ended, a new one started"
        # the damper was not tested in the cycle that ended: still confirmed, not failed in the new one
        assert status_of(capsys, channel, BS2_DTC) & 0x08


def test_a_durable_clear_waits_through_the_response_pending_answers(capsys, faulty_ecu, tmp_path):
    # with an NvM the ECU answers 0x78 first and 54 once the cleared memory is on disk
    with serving(faulty_ecu, nvm=Nvm(tmp_path)) as channel:
        answers = can.Bus(interface="virtual", channel=channel, can_filters=[{"can_id": 0x7E8, "can_mask": 0x7FF}])
        try:
            code, out, err = run_tester(capsys, channel, "clear")
            seen = []
            while (msg := answers.recv(timeout=0.5)) is not None:
                seen.append(bytes(msg.data[:4]))
        finally:
            answers.shutdown()
        assert code == 0, err
        assert out.strip() == "cleared all DTCs"
        assert seen.index(bytes.fromhex("037f1478")) < seen.index(bytes.fromhex("0154cccc")), seen
        assert status_of(capsys, channel, BS2_DTC) == 0x50
    assert sorted(p.name for p in tmp_path.glob("dem.*.json")) == ["dem.a.json", "dem.b.json"]


@pytest.mark.vcan
def test_the_kernel_iso_tp_sockets_on_vcan0(capsys, faulty_ecu):
    # the server's kernel transport, read by the tester's pure stack on socketcan (its kernel
    # socket reads the same server in tests/test_workshop_vcan.py, and udsoncan's in the conformance suite)
    with serving(faulty_ecu, interface="socketcan", channel="vcan0", uds="kernel"):
        for transport in ("--python-isotp",):
            capsys.readouterr()
            base = ["--interface", "socketcan", "--channel", "vcan0", transport, "--timeout", TIMEOUT]
            assert main([*base, "--json", "read", "0xF195"]) == 0, capsys.readouterr().err
            assert json.loads(capsys.readouterr().out)[0]["value"] == ecu_fdi.__version__
            assert main([*base, "--json", "dtcs", "--snapshots"]) == 0, capsys.readouterr().err  # multi-frame
            dtc = {d["dtc"]: d for d in json.loads(capsys.readouterr().out)["dtcs"]}[BS2_DTC]
            assert [r["record"] for r in dtc["snapshots"]] == [1, 2] and len(dtc["extended"]) == 5
            assert main([*base, "write-tolerance", "6%"]) == 0, capsys.readouterr().err  # a multi-frame request
            assert "Bs4  6.00 %" in capsys.readouterr().out
