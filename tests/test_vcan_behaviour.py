"""What SocketCAN does that the virtual bus does not, on a real vcan0 (docs/architecture.md#on-socketcan).

One run per session (the module fixture): ``plant-sim run`` and ``ecu-fdi run`` as
separate processes on vcan0, ``candump -L`` recording, ``--time-scale 20`` (see
tests/test_hil_vcan.py). ECU times below are those of the record (its first frame is 0):

* 0.8 - 1.2 s  the ECU process is stopped (SIGSTOP): its socket's receive buffer fills
  and the kernel drops what does not fit; SIGCONT, and it reads the backlog;
* 2.5 s        the ECU is killed (SIGKILL) and a new one started; it resynchronises on
  the traffic when it is up (the new process was started beforehand and has paid its
  imports, 20 s and more in the emulator, so it is up within a fraction of a second);
* 4.5 - 5.5 s  Ks1 -10 % (tests/files/vcan_faults.toml), for the restarted ECU;
* 7.3 s        the plant is killed (SIGKILL); the ECU goes on to 7.7 s.

Those are the times the test aims at; it records when each signal was really sent (on
the kernel's clock, the record's) and judges against those. What it asserts is what the
ECU does, in its own ticks (one FDI_Residual frame every tick, FDI_Status every 4th),
never how late a frame reached the bus. On a busy machine the paced plant can fall silent
for longer than the ECU's receive timeout; lost communication is then what the ECU must
report, for that node, and the checks that need the plant's traffic say so and accept it
(see ``silent_nodes``).

The full TX queue has a run of its own: vcan0 normally has no queue at all, so the test
gives it a token-bucket qdisc (``tc qdisc ... tbf``) that lets a few frames a second
through; the kernel then refuses the ECU's other sends with ENOBUFS, which python-can
raises as ``CanOperationError`` at once.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import json
import math
import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import bus_faults as bf
import can
import pytest
import vcan_gate

from ecu_fdi.contract.dbc import cycle_time_s, default_database, is_diagnostic
from ecu_fdi.contract.logio import read_trace
from ecu_fdi.contract.names import SENSOR_NODES
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dtc import NOT_ISOLABLE, OVERRUN, dtc_to_str, node_dtc
from plant_sim.bench import processes

FILES = Path(__file__).resolve().parent / "files"
SCENARIO = FILES / "vcan_faults.toml"
DB = default_database()
CAL = load_calibration()
DT = CAL.ecu.dt
SCALE = 20.0
STOP, CONT, KILL_ECU, KILL_PLANT, END = 0.8, 1.2, 2.5, 7.3, 7.7  # aimed at; the session records the real times
FAULT = (4.5, 5.5)  # tests/files/vcan_faults.toml
ECU_IDS = frozenset(m.frame_id for m in DB.messages if "FDI_ECU" in m.senders and not is_diagnostic(DB, m))
STATUS = DB.get_message_by_name("FDI_Status")
STATS = DB.get_message_by_name("FDI_BusStats")
RESIDUAL = DB.get_message_by_name("FDI_Residual")
CONSUMED = bf.consumed_messages(DB)
MISSING = {node_dtc(n, "missing").code: n for n in SENSOR_NODES}
RESUMED_STATUS = 15  # FDI_Status frames (4 ticks each: 0.3 s of ECU time) after the ECU resumed


@dataclass
class Session:
    dtcs: object  # DtcMonitor over the whole record
    frames: list  # the record on the ECU's time base
    at: dict[str, float]  # ECU time at which each step really happened (see the fixture)
    ecu2: dict  # the restarted ECU's report (its own view, on its own time base)
    ecu2_origin: float  # ECU time (record) of the restarted ECU's time 0: its first frame
    plant_out: str
    rcvbuf: int

    def ecu_frames(self, t0: float, t1: float, frame_id: int | None = None) -> list:
        return [
            f
            for f in self.frames
            if f.arbitration_id in ECU_IDS
            and t0 <= f.timestamp < t1
            and (frame_id is None or f.arbitration_id == frame_id)
        ]

    def decoded(self, msg, t0: float, t1: float) -> list[tuple[float, dict]]:
        return [(f.timestamp, msg.decode(f.data)) for f in self.ecu_frames(t0, t1, msg.frame_id)]


# A new ECU process, started ahead: it imports what `ecu-fdi run` needs (20 s and more in
# the emulator) and waits; one line on stdin and it runs `ecu-fdi run ARGS`. At the end it
# says its time origin (LiveEcu.stamp0: the stamp of its first frame), so that its own
# report can be read on the record's time base. (`ecu-fdi run --report` does not write it.)
WARM_ECU = r"""
import sys
from ecu_fdi.shell import cli, live, verdict
from ecu_fdi.contract import bus, dbc
from ecu_fdi.core import calibration, ecu
import can.interfaces.socketcan
print("ready", file=sys.stderr, flush=True)
sys.stdin.readline()
_run = live.LiveEcu.run
def run(self, *args, **kwargs):
    try:
        return _run(self, *args, **kwargs)
    finally:
        print(f"stamp0 {self.stamp0!r}", file=sys.stderr, flush=True)
live.LiveEcu.run = run
sys.exit(cli.main(sys.argv[1:]))
"""


class WarmEcu:
    def __init__(self, args, report: Path) -> None:
        cmd = processes.ecu_command(args, report)
        assert cmd[1:3] == ["-m", "ecu_fdi.shell.cli"], cmd
        self.proc = subprocess.Popen(
            [cmd[0], "-c", WARM_ECU, *cmd[3:]],
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )

    def _line(self, word: str) -> None:
        line = self.proc.stderr.readline()
        if word not in line:
            self.proc.kill()
            raise AssertionError(
                f"the standby ECU did not say {word!r}: {line.strip()} {self.proc.stderr.read().strip()}"
            )

    def wait_ready(self) -> None:
        self._line("ready")

    def go(self) -> None:
        """Run ``ecu-fdi run``; returns once it says it is running."""
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()
        self._line("running")

    def stop(self) -> float:
        """SIGTERM; its stamp0."""
        out = processes.stop_process(self.proc)
        stamp0 = [line.split()[1] for line in out.splitlines() if line.startswith("stamp0 ")]
        assert stamp0 and stamp0[-1] != "None", out
        return float(stamp0[-1])


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Session:
    tmp = tmp_path_factory.mktemp("behaviour")
    record = tmp / "bus.log"
    args = SimpleNamespace(
        interface="socketcan", channel=vcan_gate.CHANNEL, time_scale=SCALE, calibration=None, noise=None, seed=None
    )
    recorder = processes.Recorder("socketcan", vcan_gate.CHANNEL, record)
    watch = can.Bus(interface="socketcan", channel=vcan_gate.CHANNEL, ignore_config=True)
    ecu = plant = None
    standby = WarmEcu(args, tmp / "ecu2.json")
    epoch: dict[str, float] = {}  # the kernel's clock (the record's) at each step
    try:
        # The ECU's socket gets a small receive buffer (the default is sized at socket
        # creation from net.core.rmem_default): the stall below must overflow it.
        with small_receive_buffer(RCVBUF):
            ecu = processes.start_ecu(args, tmp / "ecu1.json")
        standby.wait_ready()
        plant = subprocess.Popen(
            processes.plant_command(args, SCENARIO), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        first = watch.recv(timeout=300)
        assert first is not None, "the plant sent nothing"
        stamp_first = first.timestamp  # the kernel's stamp: ECU time 0 of the record
        watch.shutdown()
        watch = None

        def at(t_ecu: float) -> None:
            delay = stamp_first + t_ecu * SCALE - time.time()
            if delay > 0:
                time.sleep(delay)

        at(STOP)
        ecu.send_signal(signal.SIGSTOP)
        epoch["stop"] = time.time()  # after: a frame stamped later was sent by a stopped ECU
        at(CONT)
        epoch["cont"] = time.time()  # before: a frame stamped earlier was sent before it resumed
        ecu.send_signal(signal.SIGCONT)
        at(KILL_ECU)
        ecu.kill()
        epoch["kill_ecu"] = time.time()
        ecu.wait()
        standby.go()
        epoch["restart"] = time.time()  # it is running: its schedule starts with its next frame
        at(KILL_PLANT)
        plant.kill()
        epoch["kill_plant"] = time.time()
        plant_out = processes.stop_process(plant)
        at(END)
        epoch["end"] = time.time()
        stamp0 = standby.stop()
    finally:
        if watch is not None:
            watch.shutdown()
        for proc in (ecu, plant, standby.proc):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        recorder.stop()
    dtcs, _, frames = processes.judge_record(record, DB, SCALE, None)
    rec_first = next(iter(read_trace(record))).timestamp
    on_record = {k: (v - rec_first) / SCALE for k, v in epoch.items()}
    ecu2 = json.loads((tmp / "ecu2.json").read_text())
    print(
        "steps at ECU time:",
        {k: round(v, 4) for k, v in on_record.items()},
        "restarted ECU:",
        {k: ecu2.get(k) for k in ("ticks", "overruns", "late_ticks", "max_late_s", "send_errors")},
    )
    return Session(dtcs, frames, on_record, ecu2, (stamp0 - rec_first) / SCALE, plant_out, RCVBUF)


RMEM_DEFAULT = Path("/proc/sys/net/core/rmem_default")
RCVBUF = 16384  # bytes: a few dozen CAN frames


@contextlib.contextmanager
def small_receive_buffer(size: int):
    """Sockets created inside get ``size`` as their receive buffer (needs root; the VM is)."""
    old = RMEM_DEFAULT.read_text()
    try:
        RMEM_DEFAULT.write_text(str(size))
    except OSError as exc:
        pytest.skip(
            f"the receive-buffer overflow needs root to lower {RMEM_DEFAULT} ({exc.strerror}); "
            "run as root, or let the vcan gate use the VM (tools/with-vcan --vm)"
        )
    try:
        yield
    finally:
        RMEM_DEFAULT.write_text(old)


def suspension_dtcs(s: Session, t0: float, t1: float) -> list[dict]:
    return [d for d in s.dtcs.detections() if t0 <= d["detected_s"] < t1]


#: nodes silent beyond the receive timeout in a window of the record (tests/bus_faults.py)
silent_nodes = functools.partial(bf.silent_nodes, db=DB, timeout_cycles=CAL.rx.timeout_cycles)


def residuals_in(frames) -> int:
    """Ticks the ECU ran while sending ``frames``: one FDI_Residual frame each."""
    return sum(1 for f in frames if f.arbitration_id == RESIDUAL.frame_id)


def ticks_between_status(frames) -> list[int]:
    """FDI_Residual frames (ticks) between consecutive FDI_Status frames."""
    out, n, seen = [], 0, False
    for f in frames:
        if f.arbitration_id == STATUS.frame_id:
            if seen:
                out.append(n)
            seen, n = True, 0
        elif f.arbitration_id == RESIDUAL.frame_id:
            n += 1
    return out


@pytest.mark.vcan
def test_a_receive_burst_overflows_the_socket_buffer_the_ecu_flags_the_gap_and_recovers(session):
    s, at = session, session.at
    plant_ids = {m.frame_id for m in DB.messages if set(m.senders) & set(SENSOR_NODES)}
    sent_in_stall = sum(1 for f in s.frames if f.arbitration_id in plant_ids and at["stop"] < f.timestamp < at["cont"])
    # far more than the ECU's receive buffer holds (a CAN frame costs some 100s of bytes of skb)
    assert sent_in_stall * 100 > s.rcvbuf, (sent_in_stall, s.rcvbuf)
    # stopped: the ECU ran no tick in the stall (at most the rest of the one it was in went out)
    assert residuals_in(s.ecu_frames(at["stop"], at["cont"])) <= 1
    # It flagged the gap. The stall itself is an overrun (U3000-48) that restarts the
    # filters. The lost frames are a timeout if its first tick after SIGCONT ran before
    # its receive thread had read the backlog (then the counter reference is dropped, as
    # E2E deadline monitoring does), or counter jumps between the backlog and the frames
    # after it (rejected, FDI_BusStats); either way the data of the gap is not used.
    stats = s.decoded(STATS, 0.0, at["kill_ecu"])
    rejected_before = max((sig["RxRejected"] for t, sig in stats if t < at["stop"]), default=0)
    resumed_all = s.decoded(STATUS, at["cont"], at["kill_ecu"])
    resumed = resumed_all[:RESUMED_STATUS]
    rejected_after = max((sig["RxRejected"] for t, sig in stats if t > at["cont"]), default=0)
    episodes = [e for e in s.dtcs.other_dtcs() if at["stop"] < e["detected_s"] < at["kill_ecu"]]
    assert OVERRUN.code in {e["dtc"] for e in episodes}, s.dtcs.other_dtcs()
    lost_flag = [t for t, sig in resumed if any(sig[f"CommLost_{n}"] for n in SENSOR_NODES)]
    not_tested = [t for t, sig in resumed if all(sig[f"ResNotCompleted_{j}"] for j in range(1, 8))]
    info = (
        f"rejected {rejected_before} -> {rejected_after}; comm lost at {lost_flag}; all tests suspended at "
        f"{not_tested}; episodes {episodes}"
    )
    print(info)
    assert rejected_after > rejected_before or lost_flag, info
    assert not_tested, info  # the filters restarted: no verdict from the gap's data
    # no suspension DTC from it, and it recovered: comm restored, residual tests running
    assert suspension_dtcs(s, 0.0, at["kill_ecu"]) == []
    later = resumed_all[RESUMED_STATUS:]
    assert any(not any(sig[f"CommLost_{n}"] for n in SENSOR_NODES) for _, sig in later), "communication never came back"
    # every residual test completes again (the filters settle 0.5 s after the restart; a
    # later restart, an overrun or a silence of the plant on a busy machine, starts that over)
    again = [
        t
        for t, sig in later
        if t > at["cont"] + CAL.kalman.settle_s and not any(sig[f"ResNotCompleted_{j}"] for j in range(1, 8))
    ]
    if not again:
        overruns = [sig["OverrunCount"] for _, sig in later]
        restarted = (overruns and overruns[-1] > overruns[0]) or silent_nodes(s.frames, at["cont"], at["kill_ecu"])
        assert restarted, (
            "no FDI_Status frame after the burst had every residual test completed, and nothing restarted them"
        )
        print("the residual tests were restarted again before the kill (overrun or silence):", restarted)


@pytest.mark.vcan
def test_a_killed_and_restarted_ecu_resynchronises_and_its_dtcs_follow_the_fault(session):
    s, at = session, session.at
    restart = at["restart"]
    assert at["kill_ecu"] < s.ecu2_origin < FAULT[0] and restart < FAULT[0], (at, s.ecu2_origin)
    assert (
        residuals_in(s.ecu_frames(at["kill_ecu"], s.ecu2_origin)) <= 1
    )  # nobody home (the killed one's last tick at most)
    # cyclic again, on its own schedule: FDI_Status every 4th tick, FDI_Residual every tick
    ecu2 = sorted(s.ecu_frames(s.ecu2_origin, at["kill_plant"]), key=lambda f: f.timestamp)  # stamps: the order sent
    between = ticks_between_status(ecu2)
    assert len(between) > 50 and set(between) == {4}, collections.Counter(between)
    # the restarted ECU confirms the fault injected after its start, heals after it, and
    # reports nothing else (its DTC memory began empty: nothing carried over, see README)
    dets = suspension_dtcs(s, restart, at["kill_plant"])
    silent = silent_nodes(s.frames, s.ecu2_origin, at["kill_plant"], tail=False)
    # its tests complete once its filters settled, its noise level is known and its shortest
    # window filled; its start-up (imports, 20x slowed in the emulator) decides how long before
    # the fault that is
    ready = s.ecu2_origin + CAL.kalman.settle_s + CAL.evaluation.sigma_warmup_s + min(CAL.evaluation.windows_s)
    print(
        f"restarted ECU from {s.ecu2_origin:.3f} s, its tests complete from about {ready:.3f} s (fault at "
        f"{FAULT[0]} s); detections {dets}; silent beyond the timeout: {sorted(silent) or 'none'}"
    )
    # every episode is the fault's: Ks1 named alone, or a candidate set containing it
    nis = dtc_to_str(NOT_ISOLABLE.dtc)
    assert all("Ks1" in d["candidates"] for d in dets), dets
    alone = [d for d in dets if d["dtc"] != nis]
    assert {d["component"] for d in alone} <= {"Ks1"}, dets
    if ready <= FAULT[0] and not silent_nodes(s.frames, FAULT[0] - CAL.kalman.settle_s, FAULT[1] + 1.5):
        # Ks1 named alone once, confirmed after the onset within the bench's detection window
        # (fdi-hil --max-latency), healed after the fault. Before it, if the windows were slow
        # (seen twice under load in the emulator), a candidate set containing Ks1: the
        # sequential tests' decision, which a sensor shares ({Ks1}, C1A30-92,
        # docs/method.md#sequential-tests), or the windows' own ambiguity
        assert [d["component"] for d in alone] == ["Ks1"], dets
        d = alone[0]
        # the detection window counts from when Res1's test could run: the onset, or later if
        # an overrun or a silence restarted the filters after it (FDI_Status: ResNotCompleted_1)
        status = s.decoded(STATUS, FAULT[0], d["detected_s"])
        not_completed = [t for t, sig in status if sig["ResNotCompleted_1"]]
        overruns = [sig["OverrunCount"] for _, sig in status]
        runs_from = max([FAULT[0], *not_completed])
        print(
            f"Res1 not completed after the onset at {not_completed[:3]}..{not_completed[-1:]} "
            f"(overruns {overruns[:1]}..{overruns[-1:]}); the window counts from {runs_from:.3f} s"
        )
        assert FAULT[0] <= d["detected_s"] <= runs_from + 1.0, (runs_from, dets)
        assert d["cleared_s"] is not None and FAULT[1] < d["cleared_s"] <= FAULT[1] + 1.5
        assert all(FAULT[0] <= e["detected_s"] <= d["detected_s"] for e in dets), dets
    # no lost communication either, unless the plant really went silent (an overrun,
    # U3000-48, says the machine stalled the ECU, not what the bus did)
    lost = [e for e in s.dtcs.other_dtcs() if restart < e["detected_s"] < at["kill_plant"] and e["dtc"] != OVERRUN.code]
    unexplained = [
        e for e in lost if MISSING.get(e["dtc"]) not in silent_nodes(s.frames, e["detected_s"] - 1.0, e["detected_s"])
    ]
    assert unexplained == [], lost


@pytest.mark.vcan
def test_a_killed_plant_gives_lost_communication_for_every_node_and_no_suspension_dtc(session):
    s, at = session, session.at
    assert "Traceback" not in s.plant_out
    lost = [e for e in s.dtcs.other_dtcs() if e["detected_s"] > at["kill_plant"] and e["dtc"] != OVERRUN.code]
    want = {node_dtc(n, "missing").code for n in SENSOR_NODES}
    assert {e["dtc"] for e in lost} == want, s.dtcs.other_dtcs()
    # On the ECU's own ticks (its report, on the record's time base): a node is missing from
    # the first tick after the receive timeout of its first message to go quiet (4 cycles
    # after its last frame), and its DTC confirmed when the comm debounce (4 ticks) has
    # counted that tick and 3 more: within the tick before the timeout + debounce, whatever
    # the bus's lag.
    last = {}
    for f in s.frames:
        if f.arbitration_id in CONSUMED and not f.is_extended_id:
            last[f.arbitration_id] = f.timestamp
    own = [
        e
        for e in s.ecu2["other_dtcs"]
        if e["dtc"] in MISSING and s.ecu2_origin + e["detected_s"] > at["kill_plant"] - 0.1
    ]
    assert {e["dtc"] for e in own} == want, s.ecu2["other_dtcs"]
    for e in own:
        node = MISSING[e["dtc"]]
        expiry = min(
            last[fid] + CAL.rx.timeout_cycles * cycle_time_s(m)
            for fid, m in CONSUMED.items()
            if m.senders[0] == node and fid in last
        )
        t = s.ecu2_origin + e["detected_s"]
        assert expiry + CAL.dem.comm_fail_s - DT - 1e-6 <= t, (node, t, expiry)
        if s.ecu2["overruns"] == 0:  # an overrun skips ticks: the next one may come later
            assert t <= expiry + CAL.dem.comm_fail_s + 1e-6, (node, t, expiry)
    assert suspension_dtcs(s, at["kill_plant"], math.inf) == []
    # from then on every FDI_Status says so: all nodes lost, no residual test completed
    t_all_lost = max(e["detected_s"] for e in lost)
    after = s.decoded(STATUS, t_all_lost, math.inf)
    assert after and all(all(sig[f"CommLost_{n}"] for n in SENSOR_NODES) for _, sig in after)
    assert all(all(sig[f"ResNotCompleted_{j}"] for j in range(1, 8)) for _, sig in after)


@pytest.mark.vcan
def test_a_full_tx_queue_enobufs_keeps_the_ecu_running_counting_and_sending_afresh(tmp_path):
    tc = shutil.which("tc")
    if tc is None:
        pytest.fail("tc (iproute2) is needed to give vcan0 a TX queue")
    dev = vcan_gate.CHANNEL
    args = SimpleNamespace(interface="socketcan", channel=dev, time_scale=SCALE, calibration=None)
    record, report = tmp_path / "bus.log", tmp_path / "ecu.json"
    # ~8 frames/s of 16-byte CAN skbs get through, 2 can wait; the ECU sends ~13 a second here
    subprocess.run(
        [tc, "qdisc", "add", "dev", dev, "root", "tbf", "rate", "1kbit", "burst", "32", "limit", "32"],
        check=True,
        capture_output=True,
        text=True,
    )
    shaped = True
    recorder = processes.Recorder("socketcan", dev, record)
    ecu = None
    try:
        ecu = processes.start_ecu(args, report, start_on_traffic=False)
        time.sleep(1.0 * SCALE)
        t_unshape = time.time()  # before: frames stamped earlier went through the qdisc
        subprocess.run([tc, "qdisc", "del", "dev", dev, "root"], check=True, capture_output=True, text=True)
        shaped = False
        t_free = time.time()  # after: frames stamped later had no queue in their way
        time.sleep(1.0 * SCALE)
    finally:
        if shaped:
            subprocess.run([tc, "qdisc", "del", "dev", dev, "root"], capture_output=True)
        processes.stop_process(ecu)
        recorder.stop()
    rep = json.loads(report.read_text())
    print("ECU:", {k: rep.get(k) for k in ("ticks", "overruns", "late_ticks", "max_late_s", "sent", "send_errors")})
    # the loop went on through it: every tick tried its frames (one FDI_Residual at least),
    # and a refused frame is counted, not retried
    assert rep["ticks"] > 0 and rep["sent"] + rep["send_errors"] >= rep["ticks"]
    assert rep["send_errors"] > 50, rep
    raw = sorted(
        (f for f in read_trace(record) if f.arbitration_id in ECU_IDS), key=lambda f: f.timestamp
    )  # the order sent
    shaped = [f for f in raw if f.timestamp < t_unshape]
    free = [f for f in raw if f.timestamp > t_free]
    # while shaped, part of every cycle's frames got out (each cycle sends afresh): FDI_Status
    # frames went out, and ticks' FDI_Residual frames were lost (the round robin has gaps)
    assert any(f.arbitration_id == STATUS.frame_id for f in shaped)
    idx = [
        RESIDUAL.decode(f.data, decode_choices=False)["ResIndex"]
        for f in shaped
        if f.arbitration_id == RESIDUAL.frame_id
    ]
    assert idx and any((b - a) % 7 != 1 for a, b in zip(idx, idx[1:])), idx
    # ... and once the qdisc is gone every frame goes out again: every tick's FDI_Residual,
    # FDI_Status every 4th tick, and the failure count on the bus stops growing
    idx = [
        RESIDUAL.decode(f.data, decode_choices=False)["ResIndex"] for f in free if f.arbitration_id == RESIDUAL.frame_id
    ]
    assert len(idx) > 100 and all((b - a) % 7 == 1 for a, b in zip(idx, idx[1:])), idx
    between = ticks_between_status(free)
    assert len(between) > 20 and set(between) == {4}, collections.Counter(between)
    # (the first FDI_BusStats after the qdisc went may come from a tick whose earlier frames failed)
    counts = [STATS.decode(f.data)["TxFailed"] for f in free if f.arbitration_id == STATS.frame_id][1:]
    assert counts and set(counts) == {min(rep["send_errors"], 255)}, (counts, rep)
    # nothing was sent from the sensors: lost communication, never a suspension DTC
    assert not any(dtc.startswith("C") for dtc in (d["dtc"] for d in rep["detections"] + rep["other_dtcs"]))
