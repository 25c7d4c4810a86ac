"""Offline replay, end to end: ``plant-sim run --log`` -> ``ecu-fdi replay`` -> outputs and report.

The trace is a real plant log of a short fault scenario (``tests/files/rb_fault.toml``:
Ks1 -5 % during 2.0-3.5 s of 5.5 s, default noise, fixed seed), written by ``plant-sim run
--no-realtime --log``. ``ecu-fdi replay`` runs once in-process (``ecu_fdi.shell.cli.main``) and
once as the installed console script in a subprocess (the user's entry point, and a
second process: determinism must not depend on interpreter state).

Expectations come from outside the replay: the consumed-frame count from the trace and
the DBC; the report keys from docs/architecture.md#reports; the DTC of Ks1 from the DTC table;
the detection window from the injected fault and the acceptance limits of
docs/calibration.md#acceptance-limits
(confirmed within 1.0 s of onset, testFailed cleared within 1.5 s after the window,
estimate within 3 points, default noise); the reference detections from the in-process
HIL run (``plant_sim.bench.inprocess.run_virtual``), which must agree within one ECU step.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import bus_faults as bf
import can
import pytest

from ecu_fdi.contract.dbc import ECU_NODE, default_database, is_diagnostic
from ecu_fdi.contract.e2e import E2EStatus, check, counter_of, e2e_spec
from ecu_fdi.contract.logio import read_candump
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dtc import component_dtc
from ecu_fdi.shell.cli import main as ecu_main
from plant_sim.cli import main as plant_main
from plant_sim.scenario import load_scenario

BIN = Path(sys.executable).parent
ECU_FDI = BIN / "ecu-fdi"
DB = default_database()
DT = load_calibration().ecu.dt
FAULT = bf.FILES / "rb_fault.toml"
SCENARIO = load_scenario(FAULT)
INJECTED = SCENARIO.faults[0]

CONSUMED = frozenset(
    m.frame_id
    for m in DB.messages
    if any(ECU_NODE in s.receivers for s in m.signals) and ECU_NODE not in m.senders and not is_diagnostic(DB, m)
)
ECU_OUTPUT = {m.frame_id: m for m in DB.messages if ECU_NODE in m.senders and not is_diagnostic(DB, m)}
REJECT_KEYS = {"crc", "counter", "timeout", "range", "dlc"}
DETECTION_KEYS = {"component", "candidates", "dtc", "detected_s", "cleared_s", "estimated_change", "decided_by"}


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    rc = ecu_main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def run_script(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([str(ECU_FDI), *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module", autouse=True)
def _kalman_design_once():
    with bf.kalman_design_cached():  # in-process ECUs only; the subprocesses pay it themselves
        yield


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("replay")


@pytest.fixture(scope="module")
def plant_log(work) -> Path:
    """The plant's own log of the fault scenario (simulated timestamps)."""
    path = work / "plant.log"
    rc = plant_main(["run", str(FAULT), "--no-realtime", "--log", str(path), "--channel", "rb-replay-plant"])
    assert rc == 0 and path.stat().st_size > 0
    return path


@pytest.fixture(scope="module")
def replayed(work, plant_log) -> dict:
    """One in-process replay and one subprocess replay of the same trace."""
    out1, rep1 = work / "ecu1.log", work / "report1.json"
    rc = ecu_main(["replay", str(plant_log), "--out", str(out1), "--report", str(rep1), "-q"])
    assert rc == 0
    out2, rep2 = work / "ecu2.log", work / "report2.json"
    proc = run_script(["replay", str(plant_log), "--out", str(out2), "--report", str(rep2)])
    assert proc.returncode == 0, proc.stderr
    return {
        "out1": out1,
        "out2": out2,
        "report1": json.loads(rep1.read_text()),
        "report2": json.loads(rep2.read_text()),
        "stdout2": proc.stdout,
        "stderr2": proc.stderr,
    }


# ------------------------------------------------------------------------------ determinism
def test_two_replays_give_byte_identical_out_logs_and_reports(replayed):
    a, b = replayed["out1"].read_bytes(), replayed["out2"].read_bytes()
    assert len(a) > 0
    assert a == b
    assert replayed["report1"] == replayed["report2"]


def test_subprocess_replay_prints_the_dtc_timeline(replayed):
    out = replayed["stdout2"]
    assert "DTC timeline" in out
    assert component_dtc("Ks1").code in out
    assert "Traceback" not in replayed["stderr2"]


# ------------------------------------------------------------------------------ the --out log
def test_out_log_reads_back_with_python_can_and_decodes_with_cantools(replayed):
    msgs = list(can.LogReader(str(replayed["out1"])))
    assert msgs
    counters: dict[int, int] = {}
    last_t = -1.0
    for msg in msgs:
        assert not msg.is_extended_id and msg.arbitration_id in ECU_OUTPUT, hex(msg.arbitration_id)
        message = ECU_OUTPUT[msg.arbitration_id]
        assert len(msg.data) == message.length
        DB.decode_message(msg.arbitration_id, bytes(msg.data))  # cantools decodes every frame
        spec = e2e_spec(DB, message)
        prev = counters.get(msg.arbitration_id)
        # every frame protected, each message's counter +1 mod 16 (nothing lost, nothing repeated)
        assert check(spec, bytes(msg.data), prev) is E2EStatus.OK
        counters[msg.arbitration_id] = counter_of(bytes(msg.data))
        assert msg.timestamp >= last_t
        last_t = msg.timestamp
    assert set(counters) == set(ECU_OUTPUT)  # status, DTC and residual frames all present


def test_out_log_status_frames_are_cyclic_on_the_dbc_period(replayed):
    status = DB.get_message_by_name("FDI_Status")
    t = [m.timestamp for m in can.LogReader(str(replayed["out1"])) if m.arbitration_id == status.frame_id]
    period = status.cycle_time / 1000.0
    gaps = [b - a for a, b in zip(t, t[1:])]
    assert gaps and all(abs(g - period) < 1e-6 for g in gaps)
    assert t[-1] - t[0] == pytest.approx(SCENARIO.duration_s, abs=2 * period)


# ------------------------------------------------------------------------------ the report
def test_report_has_the_keys_of_the_issue_and_the_fault(replayed, plant_log):
    rep = replayed["report1"]
    assert {"interface", "duration_s", "detections", "frames"} <= set(rep)
    assert rep["duration_s"] == pytest.approx(SCENARIO.duration_s, abs=2 * DT)
    frames = rep["frames"]
    n_consumed = sum(1 for f in read_candump(plant_log) if f.arbitration_id in CONSUMED)
    assert frames["received"] == n_consumed
    assert set(frames["rejected"]) >= REJECT_KEYS
    assert all(frames["rejected"][k] == 0 for k in REJECT_KEYS)
    dets = rep["detections"]
    assert dets, "the injected Ks1 fault was not detected"
    for det in dets:
        assert set(det) == DETECTION_KEYS
    assert len(dets) == 1, dets
    det = dets[0]
    assert det["component"] == INJECTED.component and det["candidates"] == [INJECTED.component]
    assert det["dtc"] == component_dtc(INJECTED.component).code
    assert INJECTED.start_s < det["detected_s"] <= INJECTED.start_s + 1.0
    assert det["cleared_s"] is not None and INJECTED.end_s < det["cleared_s"] <= INJECTED.end_s + 1.5
    assert det["estimated_change"] == pytest.approx(INJECTED.change, abs=0.03)
    assert rep.get("other_dtcs", []) == []


# ------------------------------------------------------------------------------ same as the HIL run
def test_replay_of_the_plant_log_matches_the_in_process_hil_run(replayed):
    from plant_sim.bench.inprocess import run_virtual

    hil = run_virtual(SCENARIO, channel="rb-replay-hil")
    ref = hil.dtcs.detections()
    got = replayed["report1"]["detections"]
    assert ref, "the HIL run did not detect the injected fault"
    assert len(got) == len(ref)
    for g, r in zip(got, ref, strict=True):
        assert (g["component"], g["candidates"], g["dtc"]) == (r["component"], r["candidates"], r["dtc"])
        assert abs(g["detected_s"] - r["detected_s"]) <= DT + 1e-9
        assert (g["cleared_s"] is None) == (r["cleared_s"] is None)
        if r["cleared_s"] is not None:
            assert abs(g["cleared_s"] - r["cleared_s"]) <= DT + 1e-9
        assert g["estimated_change"] == pytest.approx(r["estimated_change"], abs=1e-3)
    assert [d["dtc"] for d in replayed["report1"].get("other_dtcs", [])] == [d["dtc"] for d in hil.dtcs.other_dtcs()]
    assert hil.frames["received"] == replayed["report1"]["frames"]["received"]


def test_replay_of_an_asc_conversion_gives_the_same_detections(replayed, plant_log, work, capsys):
    """Any python-can format by its suffix: the same trace as Vector ASC."""
    asc = work / "plant.asc"
    with can.Logger(str(asc)) as logger:
        for f in read_candump(plant_log):
            logger(
                can.Message(
                    timestamp=f.timestamp, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=f.is_extended_id
                )
            )
    rep = work / "asc.json"
    rc, _, err = run_cli(["replay", str(asc), "--report", str(rep), "-q"], capsys)
    assert rc == 0, err
    got = json.loads(rep.read_text())
    ref = replayed["report1"]
    assert got["frames"] == ref["frames"]

    def key(d):
        return d["dtc"], d["component"]

    assert [key(d) for d in got["detections"]] == [key(d) for d in ref["detections"]]
    for g, r in zip(got["detections"], ref["detections"], strict=True):
        assert abs(g["detected_s"] - r["detected_s"]) <= DT + 1e-9


# ------------------------------------------------------------------------------ bad input
BAD_LINE = 137


@pytest.fixture(scope="module")
def bad_trace(work, plant_log) -> Path:
    """The plant log with line BAD_LINE replaced by a line that is not a frame."""
    lines = plant_log.read_text().splitlines(keepends=True)
    lines[BAD_LINE - 1] = "(2.345000) vcan0 11G#0011\n"  # bad hex in the id
    path = work / "bad.log"
    path.write_text("".join(lines))
    return path


def test_malformed_line_is_an_error_with_file_and_line(bad_trace, capsys, work):
    rc, _, err = run_cli(["replay", str(bad_trace), "-q", "--out", str(work / "never.log")], capsys)
    assert rc == 2
    assert err.startswith(f"error: {bad_trace}:{BAD_LINE}: "), err
    assert "Traceback" not in err
    proc = run_script(["replay", str(bad_trace)])
    assert proc.returncode == 2
    assert f"error: {bad_trace}:{BAD_LINE}: " in proc.stderr
    assert "Traceback" not in proc.stderr


def test_skip_bad_counts_and_reports_the_line(bad_trace, capsys, work, replayed):
    rep = work / "skip.json"
    rc, out, err = run_cli(["replay", str(bad_trace), "--skip-bad", "--report", str(rep)], capsys)
    assert rc == 0, err
    report = json.loads(rep.read_text())
    assert [b["line"] for b in report["bad_lines"]] == [BAD_LINE]
    assert "skipped 1 malformed line" in out and str(BAD_LINE) in out
    # one frame fewer than the clean trace, if the bad line was a consumed frame's
    lost = 1 if int(_original_line_id(bad_trace), 16) in CONSUMED else 0
    assert report["frames"]["received"] == replayed["report1"]["frames"]["received"] - lost


def _original_line_id(bad_trace: Path) -> str:
    plant_line = (bad_trace.parent / "plant.log").read_text().splitlines()[BAD_LINE - 1]
    return plant_line.split()[2].split("#")[0]


@pytest.mark.parametrize("quiet", [True, False])
def test_missing_trace_is_exit_2_without_traceback(work, capsys, quiet):
    missing = work / "no-such.log"
    rc, _, err = run_cli(["replay", str(missing), *(["-q"] if quiet else [])], capsys)
    assert rc == 2
    assert err.startswith("error: ") and str(missing) in err
    if not quiet:  # the user's command line, as typed most often
        proc = run_script(["replay", str(missing)])
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr


def test_unknown_suffix_is_exit_2_without_traceback(work, plant_log, capsys):
    odd = work / "trace.xyz"
    odd.write_bytes(plant_log.read_bytes())
    rc, _, err = run_cli(["replay", str(odd), "-q"], capsys)
    assert rc == 2
    assert err.startswith("error: ") and str(odd) in err
    proc = run_script(["replay", str(odd)])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
