"""Hardware-in-the-loop on a real SocketCAN bus: plant and ECU as separate processes.

One HIL run per session (the module fixture), judged by several tests:
``fdi-hil --interface socketcan`` starts ``ecu-fdi run`` and ``plant-sim run`` as two
processes on ``vcan0``, ``candump -L vcan0`` records the bus from a third, and
``cangen`` sends unknown traffic beside them. The verdict comes from the ECU's FDI_DTC
frames in the candump record. ``--reference`` runs the same scenario on the virtual bus
in-process for comparison.

Runs natively where vcan0 exists, else inside the emulated kernel (tests/vcan_gate.py),
where Python is ~20x slower than on the host: hence ``--time-scale 20``.

What is asserted is what the system does, never how late the machine was (that is
measured by ``tools/bench_vcan.py``):

* the ECU's frames are a function of the frames it received: ``ecu-fdi replay`` of the
  record sends them again, byte for byte, on the same ticks (the record carries the
  kernel's stamps, which the live ECU times its frames by);
* each frame the bus shows is put on the tick that made it (the replay tells which), so
  detections and counts are compared on the ECU's own time base, not by when a frame
  reached the bus;
* the verdict equals the virtual bus's when the ECU had the virtual bus's inputs, which
  the record shows: every plant frame on the tick of its sample. On a busy machine the
  paced plant can miss deadlines (frames a tick or more late, or a silence longer than
  the ECU's timeout); then the ECU's reactions must be those the record justifies (lost
  communication only for a node that really went silent, an overrun DTC only with an
  overrun), and no suspension DTC the virtual bus does not have.

Frames stamped out of order: the kernel stamps a frame when it is queued on the sending
CPU and hands it to the sockets from that CPU's queue, so frames of two CPUs sent at
nearly the same time can reach candump (and the ECU) in the other order than their
stamps (a dozen per run here, up to ~4 ms). The live ECU takes frames in arrival order
and a frame waits behind the one before it; :func:`in_arrival_order` gives the record
that view. Senders of our own (canplayer, can.player) are pinned to one CPU, so that
their frames arrive in the order sent.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import shutil
import subprocess
import sys
import time
import types
from contextlib import redirect_stdout
from pathlib import Path

import bus_faults as bf
import can
import pytest
import vcan_gate

from ecu_fdi.contract.dbc import default_database, is_diagnostic
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.logio import CandumpWriter, read_trace
from ecu_fdi.contract.names import SENSOR_NODES
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dtc import OVERRUN, node_dtc
from ecu_fdi.shell.verdict import DtcMonitor
from plant_sim.bench import hil, processes

FILES = Path(__file__).resolve().parent / "files"
ROOT = Path(__file__).resolve().parent.parent
DB = default_database()
CAL = load_calibration()
DT = CAL.ecu.dt
SCALE = 20.0
SCENARIO = FILES / "vcan_hil.toml"
PROBE_ID = 0x7F0  # not in the DBC: marks the start and end of a recording
ECU_IDS = frozenset(m.frame_id for m in DB.messages if "FDI_ECU" in m.senders and not is_diagnostic(DB, m))
DBC_IDS = frozenset(m.frame_id for m in DB.messages)
PLANT_IDS = frozenset(m.frame_id for m in DB.messages if set(m.senders) & set(SENSOR_NODES))
CONSUMED = bf.consumed_messages(DB)
STATUS = DB.get_message_by_name("FDI_Status")
STATS = DB.get_message_by_name("FDI_BusStats")
DTC_MSG = DB.get_message_by_name("FDI_DTC")
MISSING = {node_dtc(n, "missing").code: n for n in SENSOR_NODES}
STAMP_EPS = 2e-6 / SCALE  # ECU seconds: candump writes stamps truncated to 1 us, the live ECU read them whole


# ----------------------------------------------------------------------------- record helpers
def in_arrival_order(frames) -> tuple[list[Frame], int]:
    """The record as the live ECU took it: each frame stamped no earlier than the one
    before it (a frame that arrived behind a later-stamped one is seen with it), and how
    many frames that moved."""
    out, moved, latest = [], 0, -math.inf
    for f in frames:
        if f.timestamp < latest:
            out.append(dataclasses.replace(f, timestamp=latest))
            moved += 1
        else:
            out.append(f)
            latest = f.timestamp
    return out, moved


def on_ecu_time(frames, scale: float = SCALE) -> list[Frame]:
    """Frames on the ECU's time base: the first frame is ECU time 0 (the live ECU's origin
    with --start-on-traffic), a stamp maps to (stamp - first) / scale."""
    t0 = frames[0].timestamp
    return [dataclasses.replace(f, timestamp=(f.timestamp - t0) / scale) for f in frames]


#: nodes silent beyond the receive timeout in a window of the record (tests/bus_faults.py)
silent_nodes = functools.partial(bf.silent_nodes, db=DB, timeout_cycles=CAL.rx.timeout_cycles)


def unjustified(other_dtcs: list[dict], frames, overruns: int) -> list[dict]:
    """The U-code DTCs that the record does not explain: lost communication of a node that
    did not go silent on the bus in the second before, an overrun DTC without an overrun."""
    bad = []
    for e in other_dtcs:
        if e["dtc"] == OVERRUN.code:
            ok = overruns > 0
        elif e["dtc"] in MISSING:
            ok = MISSING[e["dtc"]] in silent_nodes(frames, e["detected_s"] - 1.0, e["detected_s"])
        else:
            ok = False
        if not ok:
            bad.append(e)
    return bad


@dataclasses.dataclass
class Timing:
    """How the plant's frames reached the ECU, against their sample times."""

    same_frames: bool  # the frames of the plan, bit for bit, in the order sent
    moved: int  # frames that reached another tick than their sample's (the virtual bus's)
    worst_lag_s: float  # ECU seconds

    @property
    def on_plan(self) -> bool:
        return self.same_frames and self.moved == 0


def timing_against_plan(arrived: list[Frame], planned: list[Frame]) -> Timing:
    """``arrived``: the record on ECU time, in arrival order; ``planned``: the plant's
    frames stamped with their sample times (a ``--no-realtime`` log, any origin). The
    kernel stamps a frame on the sending CPU, so stamp order is the order sent."""
    plant = sorted(
        (f for f in arrived if f.arbitration_id in PLANT_IDS and not f.is_extended_id), key=lambda f: f.timestamp
    )
    p0 = planned[0].timestamp
    same = [(f.arbitration_id, f.data) for f in plant] == [(f.arbitration_id, f.data) for f in planned]
    moved, worst = 0, -math.inf
    for f, p in zip(plant, planned):
        k = round((p.timestamp - p0) / DT)  # the sample's index: the tick that sees it on the virtual bus
        j = math.floor(f.timestamp / DT + 0.5)  # the first tick (j + 1/2) dt after the frame's ECU time
        moved += j != k
        worst = max(worst, f.timestamp - k * DT)
    return Timing(same, moved, worst)


def pin_to_one_cpu() -> None:
    """preexec_fn of a sender: on one CPU its frames go through one kernel queue, in order."""
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def plant_offline_log(path: Path, scenario: Path = SCENARIO) -> list[Frame]:
    """``plant-sim run SCENARIO --no-realtime --log``: the plant's frames at their sample
    times (in this process: its imports are paid already)."""
    from plant_sim.cli import main as plant_sim_main

    with redirect_stdout(io.StringIO()) as out:
        code = plant_sim_main(
            [
                "run",
                str(scenario),
                "--interface",
                "virtual",
                "--channel",
                f"plan-{os.getpid()}",
                "--no-realtime",
                "--log",
                str(path),
            ]
        )
    assert code == 0, out.getvalue()
    return list(read_trace(path))


def replay_record(record: Path, out_dir: Path, time_scale: float) -> tuple[list[Frame], dict, int]:
    """``ecu-fdi replay --time-scale`` over the record in arrival order: (its frames, its
    report, how many frames of the record were stamped before the one ahead of them)."""
    frames, moved = in_arrival_order(read_trace(record))
    trace = record
    if moved:
        trace = out_dir / "arrival-order.log"
        with CandumpWriter(trace, vcan_gate.CHANNEL) as w:
            for f in frames:
                w.write(f)
    out, report = out_dir / "replay.log", out_dir / "replay.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ecu_fdi.shell.cli",
            "replay",
            str(trace),
            "--time-scale",
            str(time_scale),
            "--out",
            str(out),
            "--report",
            str(report),
            "-q",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    return list(read_trace(out)), json.loads(report.read_text()), moved


@dataclasses.dataclass
class Paired:
    """The live ECU's frames (from the record, ECU time) against the replay's (stamped with
    the ECU time of their tick), up to the live ECU's first overrun: a tick that overran
    skipped ticks, which a replay of the record cannot know (none on an idle machine)."""

    live: list[Frame]
    replayed: list[Frame]
    n_live: int  # the live ECU's frames in all
    cut_s: float | None  # ECU time of the last tick compared, when cut at an overrun

    def same_bits(self) -> list[tuple[Frame, Frame]]:
        """The pairs whose bytes differ; only FDI_BusStats' RxUnknown by one may (see the test)."""
        return [(a, b) for a, b in zip(self.live, self.replayed) if a.data != b.data]


def pair_with_replay(arrived: list[Frame], replayed: list[Frame]) -> Paired:
    live = [f for f in arrived if f.arbitration_id in ECU_IDS]
    n = len(live)
    cut_s = None
    overrun_at = next(
        (
            i
            for i, f in enumerate(live)
            if f.arbitration_id == STATUS.frame_id and STATUS.decode(f.data)["OverrunCount"] > 0
        ),
        None,
    )
    if overrun_at is not None:
        # the frames before the last FDI_Status without an overrun are those of clean ticks
        clean = max((i for i, f in enumerate(live[:overrun_at]) if f.arbitration_id == STATUS.frame_id), default=0)
        n = clean
        cut_s = replayed[clean].timestamp if clean < len(replayed) else None
    return Paired(live[:n], replayed[:n], len(live), cut_s)


# ----------------------------------------------------------------------------- the run
@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The HIL run on vcan0: (exit code, report, path of the candump record).

    ``--ref-tolerance 1.0``: fdi-hil compares the detection times of the bus (stamps of
    the DTC frames, which lag their ticks by the machine's latency) with the virtual bus's;
    the tests compare the ECU's own tick times instead, so fdi-hil's verdict is given the
    fault's detection window, as --max-latency."""
    tmp = tmp_path_factory.mktemp("hil")
    report, log = tmp / "report.json", tmp / "bus.log"
    rc = hil.main(
        [
            str(SCENARIO),
            "--interface",
            "socketcan",
            "--channel",
            vcan_gate.CHANNEL,
            "--time-scale",
            str(SCALE),
            "--report",
            str(report),
            "--log",
            str(log),
            "-q",
            "--reference",
            "--ref-tolerance",
            "1.0",
            "--extra-traffic",
            f"cangen {vcan_gate.CHANNEL} -e -g 20",
            "--max-latency",
            "1.0",
            "--max-est-error",
            "0.05",
        ]
    )
    return rc, json.loads(report.read_text()), log


@pytest.fixture(scope="module")
def arrived(run) -> list[Frame]:
    """The record on the ECU's time base, as the live ECU took it (arrival order)."""
    _, _, log = run
    return on_ecu_time(in_arrival_order(read_trace(log))[0])


@pytest.fixture(scope="module")
def planned(tmp_path_factory) -> Path:
    """The plant's offline log of the scenario: its frames at their sample times."""
    path = tmp_path_factory.mktemp("plan") / "plant.log"
    plant_offline_log(path)
    return path


@pytest.fixture(scope="module")
def replayed(run, arrived, tmp_path_factory):
    """``ecu-fdi replay --time-scale`` of the record: (paired frames, replay report, frames reordered)."""
    _, _, log = run
    frames, report, moved = replay_record(log, tmp_path_factory.mktemp("replay"), SCALE)
    return pair_with_replay(arrived, frames), report, moved


def _own(dets: list[dict], until: float | None) -> list[tuple]:
    return [(d["dtc"], d["component"], d["detected_s"]) for d in dets if until is None or d["detected_s"] <= until]


@pytest.mark.vcan
def test_plant_and_ecu_as_separate_processes_on_vcan0_match_the_virtual_bus(run, arrived, planned):
    rc, rep, log = run
    assert rep["interface"] == "socketcan"
    assert rep["processes"]["recorder"].endswith("candump"), rep["processes"]
    ecu, ref = rep["processes"]["ecu"], rep["reference"]
    duration = rep["duration_s"]
    own = [d for d in rep["processes"]["ecu_detections"] if d["detected_s"] <= duration]
    timing = timing_against_plan(arrived, list(read_trace(planned)))
    silent = silent_nodes(arrived, 0.0, duration, tail=False)
    print(
        f"plant frames off their sample's tick: {timing.moved} (worst {timing.worst_lag_s * 1e3:.2f} ms of ECU time); "
        f"nodes silent beyond the timeout: {sorted(silent) or 'none'}; ECU {ecu}"
    )
    print(
        f"detections: the ECU's own {_own(own, None)}, the bus's {_own(rep['detections'], None)}, "
        f"the virtual bus's {[(p['dtc'], p['virtual_s']) for p in ref['pairs']]}; other DTCs {rep['other_dtcs']}"
    )
    # the plant sent the frames of its offline log, bit for bit, in order
    assert timing.same_frames
    # the ECU process got every frame of the plant over the kernel bus and accepted it or
    # counted why not; nothing on vcan0 corrupts a frame or reorders a message's frames
    rejected = rep["frames"]["rejected"]
    assert rejected["crc"] == rejected["counter"] == 0, rejected
    assert rep["frames"]["received"] + sum(v for k, v in rejected.items() if k != "timeout") == sum(
        1 for f in arrived if f.arbitration_id in CONSUMED and not f.is_extended_id
    )
    # the bus shows what the ECU decided, after it decided it
    assert [(d["dtc"], d["component"]) for d in rep["detections"]] == [(d["dtc"], d["component"]) for d in own]
    assert all(b["detected_s"] >= a["detected_s"] for a, b in zip(own, rep["detections"]))
    # no suspension DTC that the virtual bus does not have, and no other DTC the record does not explain
    assert {d["dtc"] for d in own} <= set(ref["virtual_dtcs"]), (own, ref)
    assert {d["component"] for d in own} <= {f["component"] for f in rep["injected"]}
    assert unjustified(rep["other_dtcs"], arrived, ecu["overruns"]) == []
    if silent or ecu["overruns"]:
        # the machine starved the plant (a silence beyond the timeout: lost communication, the
        # filters restart) or the ECU (an overrun): the verdict is the record's, see above
        print("the plant or the ECU was stalled beyond what the ECU tolerates: verdict as the record justifies it")
        return
    # the right component confirmed, nothing else (no comm loss, no overrun), every check passed
    assert [d["component"] for d in own] == ["Ks1"], own
    assert rep["other_dtcs"] == [], rep["other_dtcs"]
    assert all(c["ok"] for c in rep["checks"]), rep["checks"]
    assert ref["same_dtcs"] and ref["ok"], ref
    assert rc == 0
    if timing.on_plan and not any(v for k, v in rejected.items() if k != "timeout"):
        # the ECU had the virtual bus's inputs, on the same ticks: it confirms on the same tick
        assert [(d["dtc"], d["detected_s"]) for d in own] == [(p["dtc"], p["virtual_s"]) for p in ref["pairs"]], (
            own,
            ref,
        )
    else:
        print("the plant missed deadlines: some frames reached a later tick than on the virtual bus")


@pytest.mark.vcan
def test_replaying_the_candump_record_gives_the_live_ecu_frames_bit_for_bit(run, arrived, replayed):
    """``ecu-fdi replay --time-scale`` over the record: the live ECU timed its frames by the
    kernel's stamps, the ones candump wrote, so the replay runs the core on the same
    inputs and sends the same frames (ids and bytes), tick for tick; hence the same
    detections, and the bus's detections put on their ticks are the ECU's own."""
    _, rep, _ = run
    paired, rp, reordered = replayed
    ecu = rep["processes"]["ecu"]
    print(
        f"ECU {ecu}; {reordered} record frames came behind a later-stamped one; "
        f"compared {len(paired.live)} of the live ECU's {paired.n_live} frames"
        + ("" if paired.cut_s is None else f" (up to its first overrun, ECU time {paired.cut_s:.4f} s)")
    )
    if ecu["overruns"] == 0:
        assert paired.cut_s is None and len(paired.live) == paired.n_live
    live, replayed_frames = paired.live, paired.replayed
    assert paired.n_live > 1000 and len(replayed_frames) == len(live)
    assert [f.arbitration_id for f in live] == [f.arbitration_id for f in replayed_frames]
    # Bit for bit, but for one thing: candump writes the kernel stamp truncated to 1 us, the
    # live ECU read it from python-can as a float; a cangen frame within ~1 us of a tick
    # boundary can fall on the other side, which moves FDI_BusStats' RxUnknown by one.
    differ = paired.same_bits()
    for a, b in differ:
        assert a.arbitration_id == STATS.frame_id, (
            f"0x{a.arbitration_id:X} at {b.timestamp:.4f} s differs: live {a.data.hex()} replay {b.data.hex()}"
        )
        da, db_ = STATS.decode(a.data), STATS.decode(b.data)
        assert abs(da["RxUnknown"] - db_["RxUnknown"]) <= 1 and {
            k: v for k, v in da.items() if k not in ("RxUnknown", "E2E_CRC")
        } == {k: v for k, v in db_.items() if k not in ("RxUnknown", "E2E_CRC")}
    assert len(differ) <= 2
    # no frame goes out before its tick's deadline, half a step after the tick's ECU time
    # (how much later is the machine's: tools/bench_vcan.py measures it)
    assert all(a.timestamp >= b.timestamp + 0.5 * DT - STAMP_EPS for a, b in zip(live, replayed_frames))
    # the detections: the very ticks the live ECU reported
    until = paired.cut_s if paired.cut_s is not None else rep["duration_s"]
    replay_dets = _own(rp["detections"], until)
    ecu_dets = _own(rep["processes"]["ecu_detections"], until)
    assert replay_dets == ecu_dets, (replay_dets, ecu_dets)
    assert ecu_dets or silent_nodes(arrived, 0.0, until, tail=False)  # none only if the plant went silent
    # ... and the FDI_DTC frames on the bus, each put on the tick that made it, say the same
    on_ticks = DtcMonitor(DB)
    for a, b in zip(live, replayed_frames):
        on_ticks.on_frame(dataclasses.replace(a, timestamp=b.timestamp))
    assert _own(on_ticks.detections(), until) == ecu_dets
    assert [d["dtc"] for d in rep["detections"] if d["detected_s"] <= until] == [d for d, _, _ in ecu_dets]


@pytest.mark.vcan
def test_unknown_traffic_beside_the_run_changes_nothing_and_is_counted_on_the_bus(run, arrived, replayed):
    """cangen sent random extended-id frames all through the run: the verdict above is
    unchanged (same as the virtual bus, which had none), and FDI_BusStats counts them:
    the count each FDI_BusStats frame carries is the number of cangen frames the record
    shows before the tick that made it."""
    _, rep, _ = run
    paired, _, _ = replayed
    foreign = [f.timestamp for f in arrived if f.is_extended_id]
    assert len(foreign) > 500, "cangen sent nothing?"
    assert rep["frames"]["unknown"] == len(foreign)
    counts = [
        (b.timestamp, STATS.decode(a.data)["RxUnknown"])
        for a, b in zip(paired.live, paired.replayed)
        if a.arbitration_id == STATS.frame_id
    ]
    assert len(counts) > 10 and counts[-1][1] > 0
    assert all(m <= n for (_, m), (_, n) in zip(counts, counts[1:]))
    for t, n in counts:
        # the tick at ECU time t sees the frames stamped before t (within the stamps' 1 us)
        lo = sum(1 for x in foreign if x < t - STAMP_EPS)
        hi = sum(1 for x in foreign if x < t + STAMP_EPS)
        assert lo <= n <= hi, (t, n, lo, hi)


@pytest.mark.vcan
def test_the_record_parses_with_python_can_and_cantools_decode(run):
    _, _, log = run
    ours = list(read_trace(log))
    theirs = list(can.LogReader(str(log)))
    assert len(theirs) == len(ours)
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in theirs] == [
        (f.arbitration_id, f.data, f.is_extended_id) for f in ours
    ]
    cantools = shutil.which("cantools", path=str(Path(sys.executable).parent)) or "cantools"
    head = "".join(log.read_text().splitlines(keepends=True)[:400])
    proc = subprocess.run(
        [cantools, "decode", str(ROOT / "dbc" / "fdi_vehicle.dbc")], input=head, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert "CORNER_FL(" in proc.stdout and "SpringForce_FL:" in proc.stdout


@pytest.mark.vcan
def test_canplayer_playing_the_plants_offline_log_drives_the_live_ecu_to_the_same_detections(planned, tmp_path):
    """plant-sim logs the scenario offline (``--log``, ``--no-realtime``); can-utils'
    ``canplayer`` plays the log onto vcan0 and a live ``ecu-fdi run`` diagnoses it while
    candump records the bus. The log is stretched SCALE times for the emulator (canplayer
    keeps a log's timing and has no time scale of its own); the ECU runs with the same
    ``--time-scale``. Its detections must be those of a replay of what it received (the
    record), tick for tick; and those of the replay of the original log when canplayer
    kept the log's timing (on a busy machine it may not: then the same DTCs, unless the
    bus went silent beyond the ECU's timeout)."""
    from ecu_fdi.core.ecu import Ecu
    from ecu_fdi.shell.replay import replay

    frames = list(read_trace(planned))
    slow, record = tmp_path / "plant-slow.log", tmp_path / "bus.log"
    with CandumpWriter(slow, vcan_gate.CHANNEL) as w:
        for f in frames:
            w.write(
                dataclasses.replace(
                    f,
                    timestamp=frames[0].timestamp + (f.timestamp - frames[0].timestamp) * SCALE,
                    channel=vcan_gate.CHANNEL,
                )
            )  # canplayer -I plays onto the log's interface
    offline_ecu = Ecu()
    offline = replay(frames, offline_ecu)

    args = types.SimpleNamespace(interface="socketcan", channel=vcan_gate.CHANNEL, time_scale=SCALE, calibration=None)
    ecu_report = tmp_path / "ecu.json"
    recorder = processes.Recorder("socketcan", vcan_gate.CHANNEL, record)
    ecu = None
    try:
        ecu = processes.start_ecu(args, ecu_report)  # candump is up by then (the ECU's imports take seconds)
        player = subprocess.run(
            ["canplayer", "-I", str(slow)],
            capture_output=True,
            text=True,
            timeout=4.0 * SCALE * 3,
            preexec_fn=pin_to_one_cpu,
        )
        assert player.returncode == 0, player.stderr
        time.sleep(0.1 * SCALE)  # the ECU's ticks after the last frame
    finally:
        processes.stop_process(ecu)
        recorder.stop()
    live = json.loads(ecu_report.read_text())
    arrived = on_ecu_time(in_arrival_order(read_trace(record))[0])
    record_ecu = Ecu()
    res = replay(arrived, record_ecu)  # already on ECU time
    paired = pair_with_replay(arrived, res.out_frames)
    timing = timing_against_plan(arrived, frames)
    silent = silent_nodes(arrived, 0.0, frames[-1].timestamp - frames[0].timestamp, tail=False)
    print(
        "live ECU:",
        {
            k: live[k]
            for k in ("ticks", "overruns", "late_ticks", "max_late_s", "send_errors", "other_dtcs", "detections")
        },
    )
    print(
        f"canplayer's frames off their sample's tick: {timing.moved} (worst {timing.worst_lag_s * 1e3:.2f} ms of ECU "
        "time); "
        f"silent nodes {sorted(silent) or 'none'}"
    )
    assert timing.same_frames  # canplayer played the log, frame for frame
    want = offline.dtcs.detections()
    got = live["detections"]
    # the ECU accepted the frames the replay of the record accepts; with the log's timing
    # (no silence, so no timeout), every frame of the log, as in its offline replay
    assert live["frames"]["received"] == record_ecu.receiver.report()["received"]
    # the live ECU's detections are the replay's of what it received, tick for tick
    until = paired.cut_s
    assert _own(got, until) == _own(res.dtcs.detections(), until)
    assert [d["dtc"] for d in want] == ["C1A10-92"]
    assert {d["dtc"] for d in got} <= {d["dtc"] for d in want}
    if silent or live["overruns"]:
        print("canplayer or the ECU was stalled beyond what the ECU tolerates: detections as the record justifies them")
        return
    assert live["frames"]["received"] == offline_ecu.receiver.report()["received"]
    assert [(d["dtc"], d["component"]) for d in got] == [(d["dtc"], d["component"]) for d in want]
    if timing.on_plan:
        assert _own(got, None) == _own(want, None), (got, want)  # the same ticks as the offline replay
    else:
        print("canplayer missed the log's timing: some frames reached a later tick than in the offline replay")


@pytest.mark.vcan
def test_python_can_player_plays_our_log_onto_vcan0_frame_for_frame(planned, tmp_path):
    """``python -m can.player`` (python-can's own tool) plays a plant log onto vcan0;
    candump's record of the bus holds the same frames, in the same order."""
    log, rec = tmp_path / "plant.log", tmp_path / "played.log"
    plant_offline_log(log, FILES / "vcan_short.toml")
    sent = list(read_trace(log))
    recorder = processes.Recorder("socketcan", vcan_gate.CHANNEL, rec)
    try:
        _probe(rec, b"start")  # candump is recording
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "can.player",
                "-i",
                "socketcan",
                "-c",
                vcan_gate.CHANNEL,
                "--ignore-timestamps",
                "-g",
                "0.0005",
                str(log),
            ],
            capture_output=True,
            text=True,
            timeout=600,
            preexec_fn=pin_to_one_cpu,
        )
        assert proc.returncode == 0, proc.stderr
        _probe(rec, b"end")  # candump has written every frame before this one
    finally:
        recorder.stop()
    got = [f for f in read_trace(rec) if f.arbitration_id != PROBE_ID]
    assert len(sent) > 500
    assert [(f.arbitration_id, f.data) for f in got] == [(f.arbitration_id, f.data) for f in sent]


def _probe(path: Path, payload: bytes, timeout: float = 120.0) -> None:
    """Send probe frames until candump has written one with ``payload`` to ``path``."""
    needle = f"{PROBE_ID:03X}#{payload.hex().upper()}"
    bus = can.Bus(interface="socketcan", channel=vcan_gate.CHANNEL, ignore_config=True)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            bus.send(can.Message(arbitration_id=PROBE_ID, data=payload, is_extended_id=False))
            time.sleep(0.1)
            if path.exists() and needle in path.read_text(encoding="ascii", errors="replace"):
                return
        pytest.fail(f"candump -L {vcan_gate.CHANNEL} wrote no probe frame within {timeout:g} s (hang guard)")
    finally:
        bus.shutdown()
