"""Hardware-in-the-loop on a real SocketCAN bus: plant and ECU as separate processes.

One HIL run per session (the module fixture), judged by several tests:
``fdi-hil --interface socketcan`` starts ``ecu-fdi run`` and ``plant-sim run`` as two
processes on ``vcan0``, ``candump -L vcan0`` records the bus from a third, and
``cangen`` sends unknown traffic beside them. The verdict comes from the ECU's FDI_DTC
frames in the candump record. ``--reference`` runs the same scenario on the virtual bus
in-process for comparison.

Runs natively where vcan0 exists, else inside the emulated kernel (tests/vcan_gate.py),
where Python is ~20x slower than on the host: hence ``--time-scale 20`` (at 10 the plant
still missed a few of its deadlines there; a missed ECU deadline is an overrun, U3000-48,
which fails the verdict).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path

import can
import pytest

import vcan_gate
from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.logio import read_trace
from plant_sim.bench import hil, processes

FILES = Path(__file__).resolve().parent / "files"
ROOT = Path(__file__).resolve().parent.parent
DB = default_database()
DT = 0.005
SCALE = 20.0
SCENARIO = FILES / "vcan_hil.toml"
ECU_IDS = frozenset(m.frame_id for m in DB.messages if "FDI_ECU" in m.senders)
DBC_IDS = frozenset(m.frame_id for m in DB.messages)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The HIL run on vcan0: (exit code, report, path of the candump record)."""
    tmp = tmp_path_factory.mktemp("hil")
    report, log = tmp / "report.json", tmp / "bus.log"
    rc = hil.main(
        [str(SCENARIO), "--interface", "socketcan", "--channel", vcan_gate.CHANNEL,
         "--time-scale", str(SCALE), "--report", str(report), "--log", str(log), "-q",
         "--reference", "--extra-traffic", f"cangen {vcan_gate.CHANNEL} -e -g 20",
         "--max-latency", "1.0", "--max-est-error", "0.05"]
    )
    return rc, json.loads(report.read_text()), log


@pytest.mark.vcan
def test_plant_and_ecu_as_separate_processes_on_vcan0_match_the_virtual_bus(run):
    rc, rep, log = run
    assert rep["interface"] == "socketcan"
    assert rep["processes"]["recorder"].endswith("candump"), rep["processes"]
    # the right component confirmed, nothing else (no comm loss, no overrun), every check passed
    assert [d["component"] for d in rep["detections"]] == ["Ks1"], rep
    assert rep["other_dtcs"] == [], rep["other_dtcs"]
    assert rep["processes"]["ecu"]["overruns"] == 0, rep["processes"]
    assert all(c["ok"] for c in rep["checks"]), rep["checks"]
    # ... at the time the in-process virtual-bus run of the same scenario confirms it
    ref = rep["reference"]
    assert ref["same_dtcs"] and ref["ok"], ref
    assert rc == 0
    # the ECU process saw the plant's frames over the kernel bus, all of them
    assert rep["frames"]["received"] == sum(1 for f in read_trace(log) if f.arbitration_id in _consumed())
    assert rep["frames"]["rejected"]["crc"] == rep["frames"]["rejected"]["counter"] == 0


def _consumed() -> set[int]:
    return {m.frame_id for m in DB.messages if any("FDI_ECU" in s.receivers for s in m.signals) and "FDI_ECU" not in m.senders}


@pytest.mark.vcan
def test_replaying_the_candump_record_gives_the_live_ecu_frames_bit_for_bit(run, tmp_path):
    """``ecu-fdi replay --time-scale`` over the record: the live ECU timed its frames by the
    kernel's stamps, the ones candump wrote, so the replay runs the core on the same
    inputs and sends the same frames (ids and bytes), each within one step of the time
    the live ECU sent it; hence the same detections."""
    _, rep, log = run
    assert rep["processes"]["ecu"]["overruns"] == 0, "a live tick overran: its skipped ticks cannot be replayed"
    out, report = tmp_path / "replay.log", tmp_path / "replay.json"
    proc = subprocess.run([sys.executable, "-m", "ecu_fdi.shell.cli", "replay", str(log), "--time-scale", str(SCALE),
                           "--out", str(out), "--report", str(report), "-q"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    frames = list(read_trace(log))
    t0 = frames[0].timestamp
    live = [((f.timestamp - t0) / SCALE, f.arbitration_id, f.data) for f in frames if f.arbitration_id in ECU_IDS]
    replayed = [(f.timestamp, f.arbitration_id, f.data) for f in read_trace(out)][: len(live)]
    assert len(live) > 1000 and len(replayed) == len(live)
    assert [i for _, i, _ in live] == [i for _, i, _ in replayed]
    # Bit for bit, but for one thing: candump writes the kernel stamp truncated to 1 us, the
    # live ECU read it from python-can as a float; a cangen frame within ~1 us of a tick
    # boundary can fall on the other side, which moves FDI_BusStats' RxUnknown by one.
    stats = DB.get_message_by_name("FDI_BusStats")
    differ = [(a, b) for a, b in zip(live, replayed) if a[2] != b[2]]
    for (t, i, a), (_, _, b) in differ:
        assert i == stats.frame_id, f"0x{i:X} at {t:.4f} s differs: live {a.hex()} replay {b.hex()}"
        da, db_ = stats.decode(a), stats.decode(b)
        assert abs(da["RxUnknown"] - db_["RxUnknown"]) <= 1 and {k: v for k, v in da.items() if k not in ("RxUnknown", "E2E_CRC")} == \
            {k: v for k, v in db_.items() if k not in ("RxUnknown", "E2E_CRC")}
    assert len(differ) <= 2
    # on the bus half a step after the tick's ECU time, plus the tick's computing time
    lags = [tl - tr for (tl, _, _), (tr, _, _) in zip(live, replayed)]
    assert 0.5 * DT < min(lags) and max(lags) < 2 * DT, (min(lags), max(lags))
    # the detections: the very ticks the live ECU reported, and within one step (plus
    # that computing time) of what the bus saw
    rp = json.loads(report.read_text())
    replay_dets = [(d["dtc"], d["detected_s"]) for d in rp["detections"] if d["detected_s"] <= rep["duration_s"]]
    ecu_dets = [(d["dtc"], d["detected_s"]) for d in rep["processes"]["ecu_detections"] if d["detected_s"] <= rep["duration_s"]]
    bus_dets = [(d["dtc"], d["detected_s"]) for d in rep["detections"]]
    assert replay_dets == ecu_dets and len(ecu_dets) == 1
    assert [c for c, _ in bus_dets] == [c for c, _ in replay_dets]
    assert all(0.0 < a - b < max(lags) + 1e-9 for (_, a), (_, b) in zip(bus_dets, replay_dets))


@pytest.mark.vcan
def test_unknown_traffic_beside_the_run_changes_nothing_and_is_counted_on_the_bus(run):
    """cangen sent random extended-id frames all through the run: the verdict above is
    unchanged (same as the virtual bus, which had none), and FDI_BusStats counts them."""
    _, rep, log = run
    frames = list(read_trace(log))
    t0 = frames[0].timestamp
    foreign = [(f.timestamp - t0) / SCALE for f in frames if f.is_extended_id]
    assert len(foreign) > 500, "cangen sent nothing?"
    assert rep["frames"]["unknown"] == len(foreign)
    stats = DB.get_message_by_name("FDI_BusStats")
    counts = [((f.timestamp - t0) / SCALE, stats.decode(f.data)["RxUnknown"]) for f in frames if f.arbitration_id == stats.frame_id]
    assert counts and counts[-1][1] > 0
    for t, n in counts:
        # the count at a tick: every foreign frame stamped before it (the frame goes out
        # half a step after its tick, plus computing time)
        before = sum(1 for x in foreign if x < t - 2 * DT)
        upto = sum(1 for x in foreign if x < t)
        assert before <= n <= upto, (t, n, before, upto)


@pytest.mark.vcan
def test_the_record_parses_with_python_can_and_cantools_decode(run):
    _, _, log = run
    ours = list(read_trace(log))
    theirs = list(can.LogReader(str(log)))
    assert len(theirs) == len(ours)
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in theirs] == \
        [(f.arbitration_id, f.data, f.is_extended_id) for f in ours]
    cantools = shutil.which("cantools", path=str(Path(sys.executable).parent)) or "cantools"
    head = "".join(log.read_text().splitlines(keepends=True)[:400])
    proc = subprocess.run([cantools, "decode", str(ROOT / "dbc" / "fdi_vehicle.dbc")], input=head, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "CORNER_FL(" in proc.stdout and "SpringForce_FL:" in proc.stdout


@pytest.mark.vcan
def test_canplayer_playing_the_plants_offline_log_drives_the_live_ecu_to_the_same_detections(tmp_path):
    """plant-sim logs the scenario offline (``--log``, ``--no-realtime``); can-utils'
    ``canplayer`` plays the log onto vcan0 and a live ``ecu-fdi run`` diagnoses it. The
    log is stretched SCALE times for the emulator (canplayer keeps a log's timing and has
    no time scale of its own); the ECU runs with the same ``--time-scale``. Its detections
    must be those of ``ecu-fdi replay`` over the original log."""
    from ecu_fdi.contract.logio import CandumpWriter

    log, slow = tmp_path / "plant.log", tmp_path / "plant-slow.log"
    proc = subprocess.run([sys.executable, "-m", "plant_sim.cli", "run", str(SCENARIO), "--interface", "virtual",
                           "--no-realtime", "--log", str(log)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    frames = list(read_trace(log))
    with CandumpWriter(slow, vcan_gate.CHANNEL) as w:
        for f in frames:
            w.write(dataclasses.replace(f, timestamp=frames[0].timestamp + (f.timestamp - frames[0].timestamp) * SCALE))
    offline = tmp_path / "replay.json"
    proc = subprocess.run([sys.executable, "-m", "ecu_fdi.shell.cli", "replay", str(log), "--report", str(offline), "-q"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr

    args = types.SimpleNamespace(interface="socketcan", channel=vcan_gate.CHANNEL, time_scale=SCALE, calibration=None)
    ecu_report = tmp_path / "ecu.json"
    ecu = processes.start_ecu(args, ecu_report)
    try:
        player = subprocess.run(["canplayer", "-I", str(slow)], capture_output=True, text=True, timeout=4.0 * SCALE * 3)
        assert player.returncode == 0, player.stderr
        time.sleep(0.1 * SCALE)
    finally:
        processes.stop_process(ecu)
    live = json.loads(ecu_report.read_text())
    want = json.loads(offline.read_text())
    print("live ECU:", {k: live[k] for k in ("ticks", "overruns", "send_errors", "other_dtcs", "detections")})
    assert live["overruns"] == 0, live["other_dtcs"]
    assert live["frames"]["received"] == want["frames"]["received"]
    got = [(d["dtc"], d["detected_s"]) for d in live["detections"]]
    exp = [(d["dtc"], d["detected_s"] - frames[0].timestamp) for d in want["detections"]]
    assert [c for c, _ in got] == [c for c, _ in exp] == ["C1A10-92"]
    # canplayer's own timing jitter moves a frame to the next tick at most: within 2 steps
    assert all(abs(a - b) <= 2 * DT + 1e-9 for (_, a), (_, b) in zip(got, exp)), (got, exp)


@pytest.mark.vcan
def test_python_can_player_plays_our_log_onto_vcan0_frame_for_frame(tmp_path):
    """``python -m can.player`` (python-can's own tool) plays a plant log onto vcan0;
    candump's record of the bus holds the same frames, in the same order."""
    log, rec = tmp_path / "plant.log", tmp_path / "played.log"
    proc = subprocess.run([sys.executable, "-m", "plant_sim.cli", "run", str(FILES / "vcan_short.toml"), "--interface",
                           "virtual", "--no-realtime", "--log", str(log)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    sent = list(read_trace(log))
    recorder = processes.Recorder("socketcan", vcan_gate.CHANNEL, rec)
    try:
        time.sleep(1.0)  # candump up
        proc = subprocess.run([sys.executable, "-m", "can.player", "-i", "socketcan", "-c", vcan_gate.CHANNEL,
                               "--ignore-timestamps", "-g", "0.0005", str(log)], capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        time.sleep(1.0)
    finally:
        recorder.stop()
    got = list(read_trace(rec))
    assert len(sent) > 500
    assert [(f.arbitration_id, f.data) for f in got] == [(f.arbitration_id, f.data) for f in sent]
