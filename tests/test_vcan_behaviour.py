"""What SocketCAN does that the virtual bus does not, on a real vcan0 (docs/architecture.md#on-socketcan).

One run per session (the module fixture): ``plant-sim run`` and ``ecu-fdi run`` as
separate processes on vcan0, ``candump -L`` recording, ``--time-scale 20`` (see
tests/test_hil_vcan.py). ECU times below are those of the record (its first frame is 0):

* 0.8 - 1.2 s  the ECU process is stopped (SIGSTOP): its socket's receive buffer fills
  and the kernel drops what does not fit; SIGCONT, and it reads the backlog;
* 2.5 s        the ECU is killed (SIGKILL) and a new one started; it resynchronises on
  the traffic when it is up (about 1.1 s of ECU time later under the emulator: 22 s of
  imports at --time-scale 20);
* 4.5 - 5.5 s  Ks1 -10 % (tests/files/vcan_faults.toml), for the restarted ECU;
* 7.3 s        the plant is killed (SIGKILL); the ECU goes on to 7.7 s.

The full TX queue has a run of its own: vcan0 normally has no queue at all, so the test
gives it a token-bucket qdisc (``tc qdisc ... tbf``) that lets a few frames a second
through; the kernel then refuses the ECU's other sends with ENOBUFS, which python-can
raises as ``CanOperationError`` at once.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

import vcan_gate
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.contract.dbc import default_database
from ecu_fdi.core.dtc import OVERRUN, node_dtc
from ecu_fdi.contract.names import SENSOR_NODES
from plant_sim.bench import processes

FILES = Path(__file__).resolve().parent / "files"
SCENARIO = FILES / "vcan_faults.toml"
DB = default_database()
CAL = load_calibration()
SCALE = 20.0
STOP, CONT, KILL_ECU, KILL_PLANT, END = 0.8, 1.2, 2.5, 7.3, 7.7
FAULT = (4.5, 5.5)  # tests/files/vcan_faults.toml
ECU_IDS = frozenset(m.frame_id for m in DB.messages if "FDI_ECU" in m.senders)
STATUS = DB.get_message_by_name("FDI_Status")
STATS = DB.get_message_by_name("FDI_BusStats")


@dataclass
class Session:
    dtcs: object  # DtcMonitor over the whole record
    frames: list  # the record on the ECU's time base
    restart_s: float  # ECU time at which the new ECU said it was running
    plant_out: str
    rcvbuf: int

    def ecu_frames(self, t0: float, t1: float, frame_id: int | None = None) -> list:
        return [f for f in self.frames if f.arbitration_id in ECU_IDS and t0 <= f.timestamp < t1
                and (frame_id is None or f.arbitration_id == frame_id)]

    def decoded(self, msg, t0: float, t1: float) -> list[tuple[float, dict]]:
        return [(f.timestamp, msg.decode(f.data)) for f in self.ecu_frames(t0, t1, msg.frame_id)]


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Session:
    tmp = tmp_path_factory.mktemp("behaviour")
    record = tmp / "bus.log"
    args = SimpleNamespace(interface="socketcan", channel=vcan_gate.CHANNEL, time_scale=SCALE, calibration=None, noise=None, seed=None)
    recorder = processes.Recorder("socketcan", vcan_gate.CHANNEL, record)
    watch = can.Bus(interface="socketcan", channel=vcan_gate.CHANNEL, ignore_config=True)
    ecu = plant = None
    try:
        # The ECU's socket gets a small receive buffer (the default is sized at socket
        # creation from net.core.rmem_default): the stall below must overflow it.
        with small_receive_buffer(RCVBUF):
            ecu = processes.start_ecu(args, tmp / "ecu1.json")
        plant = subprocess.Popen(processes.plant_command(args, SCENARIO), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        first = watch.recv(timeout=300)
        assert first is not None, "the plant sent nothing"
        t_first = time.monotonic()
        watch.shutdown()
        watch = None

        def at(t_ecu: float) -> None:
            delay = t_first + t_ecu * SCALE - time.monotonic()
            if delay > 0:
                time.sleep(delay)

        at(STOP)
        ecu.send_signal(signal.SIGSTOP)
        at(CONT)
        ecu.send_signal(signal.SIGCONT)
        at(KILL_ECU)
        ecu.kill()
        ecu.wait()
        ecu = processes.start_ecu(args, tmp / "ecu2.json")
        restart_s = (time.monotonic() - t_first) / SCALE
        at(KILL_PLANT)
        plant.kill()
        plant_out = processes.stop_process(plant)
        at(END)
        processes.stop_process(ecu)
    finally:
        if watch is not None:
            watch.shutdown()
        for proc in (ecu, plant):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        recorder.stop()
    dtcs, _, frames = processes.judge_record(record, DB, SCALE, None)
    return Session(dtcs, frames, restart_s, plant_out, RCVBUF)


RMEM_DEFAULT = Path("/proc/sys/net/core/rmem_default")
RCVBUF = 16384  # bytes: a few dozen CAN frames


@contextlib.contextmanager
def small_receive_buffer(size: int):
    """Sockets created inside get ``size`` as their receive buffer (needs root; the VM is)."""
    old = RMEM_DEFAULT.read_text()
    try:
        RMEM_DEFAULT.write_text(str(size))
    except OSError as exc:
        pytest.skip(f"the receive-buffer overflow needs root to lower {RMEM_DEFAULT} ({exc.strerror}); "
                    "run as root, or let the vcan gate use the VM (tools/with-vcan --vm)")
    try:
        yield
    finally:
        RMEM_DEFAULT.write_text(old)


def suspension_dtcs(s: Session, t0: float, t1: float) -> list[dict]:
    return [d for d in s.dtcs.detections() if t0 <= d["detected_s"] < t1]


@pytest.mark.vcan
def test_a_receive_burst_overflows_the_socket_buffer_the_ecu_flags_the_gap_and_recovers(session):
    s = session
    plant_ids = {m.frame_id for m in DB.messages if "FDI_ECU" not in m.senders and "HIL_BENCH" not in m.senders}
    sent_in_stall = sum(1 for f in s.frames if f.arbitration_id in plant_ids and STOP < f.timestamp < CONT)
    # far more than the ECU's receive buffer holds (a CAN frame costs some 100s of bytes of skb)
    assert sent_in_stall * 100 > s.rcvbuf, (sent_in_stall, s.rcvbuf)
    # stopped: the ECU sent nothing in the stall (its last and first frames frame it)
    assert not s.ecu_frames(STOP + 0.02, CONT - 0.02)
    # It flagged the gap. The stall itself is an overrun (U3000-48) that restarts the
    # filters. The lost frames are a timeout if its first tick after SIGCONT ran before
    # its receive thread had read the backlog (then the counter reference is dropped, as
    # E2E deadline monitoring does), or counter jumps between the backlog and the frames
    # after it (rejected, FDI_BusStats); either way the data of the gap is not used.
    stats = s.decoded(STATS, 0.0, KILL_ECU)
    rejected_before = max(sig["RxRejected"] for t, sig in stats if t < STOP)
    rejected_after = max(sig["RxRejected"] for t, sig in stats if t > CONT + 0.2)
    episodes = [e for e in s.dtcs.other_dtcs() if STOP < e["detected_s"] < KILL_ECU]
    assert OVERRUN.code in {e["dtc"] for e in episodes}, s.dtcs.other_dtcs()
    resumed = s.decoded(STATUS, CONT - 0.05, CONT + 0.3)
    lost_flag = [t for t, sig in resumed if any(sig[f"CommLost_{n}"] for n in SENSOR_NODES)]
    not_tested = [t for t, sig in resumed if all(sig[f"ResNotCompleted_{j}"] for j in range(1, 8))]
    info = (f"rejected {rejected_before} -> {rejected_after}; comm lost at {lost_flag}; all tests suspended at "
            f"{not_tested}; episodes {episodes}")
    print(info)
    assert rejected_before == 0, info
    assert rejected_after > 0 or lost_flag, info
    assert not_tested, info  # the filters restarted: no verdict from the gap's data
    # no suspension DTC from it, and it recovered: comm restored, residual tests running
    assert suspension_dtcs(s, 0.0, KILL_ECU) == []
    late = s.decoded(STATUS, KILL_ECU - 0.4, KILL_ECU)
    assert late and all(not any(sig[f"CommLost_{n}"] for n in SENSOR_NODES) for _, sig in late)
    # every residual test completes again (the filters settle 0.5 s after the restart;
    # under the emulator a later overrun may restart them once more, hence "again", not "from then on")
    again = [t for t, sig in s.decoded(STATUS, CONT + 0.5, KILL_ECU) if not any(sig[f"ResNotCompleted_{j}"] for j in range(1, 8))]
    assert again, "no FDI_Status frame after the burst had every residual test completed"


@pytest.mark.vcan
def test_a_killed_and_restarted_ecu_resynchronises_and_its_dtcs_follow_the_fault(session):
    s = session
    assert KILL_ECU < s.restart_s < FAULT[0], f"the new ECU was up at {s.restart_s:.2f} s"
    assert not s.ecu_frames(KILL_ECU + 0.02, s.restart_s - 0.02)  # nobody home
    status = s.decoded(STATUS, s.restart_s, KILL_PLANT)
    assert len(status) >= 0.9 * (KILL_PLANT - s.restart_s) / 0.02  # cyclic again, on its own schedule
    # the restarted ECU confirms the fault injected after its start, heals after it, and
    # reports nothing else (its DTC memory began empty: nothing carried over, see README)
    dets = suspension_dtcs(s, s.restart_s, KILL_PLANT)
    assert [d["component"] for d in dets] == ["Ks1"], dets
    d = dets[0]
    assert FAULT[0] <= d["detected_s"] <= FAULT[0] + 1.0
    assert d["cleared_s"] is not None and FAULT[1] < d["cleared_s"] <= FAULT[1] + 1.5
    # and no lost communication either (an overrun, U3000-48, is the emulator's, not the fault state's)
    assert [e for e in s.dtcs.other_dtcs() if s.restart_s < e["detected_s"] < KILL_PLANT and e["dtc"] != OVERRUN.code] == []


@pytest.mark.vcan
def test_a_killed_plant_gives_lost_communication_for_every_node_and_no_suspension_dtc(session):
    s = session
    assert "Traceback" not in s.plant_out
    lost = [e for e in s.dtcs.other_dtcs() if e["detected_s"] > KILL_PLANT and e["dtc"] != OVERRUN.code]
    want = {node_dtc(n, "missing").code for n in SENSOR_NODES}
    assert {e["dtc"] for e in lost} == want, s.dtcs.other_dtcs()
    # timeout (4 cycles = 20 ms) + comm debounce (20 ms) after the last frame, and the
    # SIGKILL lands up to one 5 ms sample after KILL_PLANT: well within 0.1 s
    limit = KILL_PLANT + CAL.rx.timeout_cycles * 0.005 + CAL.dem.comm_fail_s + 0.06
    assert all(e["detected_s"] <= limit for e in lost), (limit, lost)
    assert suspension_dtcs(s, KILL_PLANT, END + 1.0) == []
    last = s.decoded(STATUS, END - 0.1, END + 1.0)
    assert last and all(all(sig[f"CommLost_{n}"] for n in SENSOR_NODES) for _, sig in last)
    assert all(all(sig[f"ResNotCompleted_{j}"] for j in range(1, 8)) for _, sig in last)


@pytest.mark.vcan
def test_a_full_tx_queue_enobufs_keeps_the_ecu_running_counting_and_sending_afresh(tmp_path):
    tc = shutil.which("tc")
    if tc is None:
        pytest.fail("tc (iproute2) is needed to give vcan0 a TX queue")
    dev = vcan_gate.CHANNEL
    args = SimpleNamespace(interface="socketcan", channel=dev, time_scale=SCALE, calibration=None)
    record, report = tmp_path / "bus.log", tmp_path / "ecu.json"
    # ~8 frames/s of 16-byte CAN skbs get through, 2 can wait; the ECU sends ~14 a second here
    subprocess.run([tc, "qdisc", "add", "dev", dev, "root", "tbf", "rate", "1kbit", "burst", "32", "limit", "32"],
                   check=True, capture_output=True, text=True)
    shaped = True
    recorder = processes.Recorder("socketcan", dev, record)
    ecu = None
    try:
        ecu = processes.start_ecu(args, report, start_on_traffic=False)
        t_start = time.monotonic()
        time.sleep(1.0 * SCALE)
        subprocess.run([tc, "qdisc", "del", "dev", dev, "root"], check=True, capture_output=True, text=True)
        shaped = False
        t_free = (time.monotonic() - t_start) / SCALE
        time.sleep(1.0 * SCALE)
    finally:
        if shaped:
            subprocess.run([tc, "qdisc", "del", "dev", dev, "root"], capture_output=True)
        processes.stop_process(ecu)
        recorder.stop()
    rep = __import__("json").loads(report.read_text())
    # the loop kept its rate through it: no overrun, every tick run
    assert rep["overruns"] == 0 and rep["ticks"] >= 0.95 * 2.0 / 0.005
    assert rep["send_errors"] > 50, rep
    frames = [f for f in processes.judge_record(record, DB, SCALE, None)[2] if f.arbitration_id in ECU_IDS]
    t0 = frames[0].timestamp
    stats = [(f.timestamp - t0, STATS.decode(f.data)["TxFailed"]) for f in frames if f.arbitration_id == STATS.frame_id]
    status = [f.timestamp - t0 for f in frames if f.arbitration_id == STATUS.frame_id]
    # while shaped, part of every cycle's frames got out (each cycle sends afresh) ...
    shaped = [t for t in status if t < t_free - 0.05]
    assert 0 < len(shaped) < 0.9 * (t_free - 0.05) / 0.02, (len(shaped), t_free)
    # ... and once the qdisc is gone every frame goes out again and the count stops growing
    free_part = [n for t, n in stats if t > t_free + 0.2]
    assert free_part and len(set(free_part)) == 1 and free_part[0] == min(rep["send_errors"], 255), (free_part, rep)
    late = [t for t in status if t > t_free + 0.2]
    assert len(late) >= 0.9 * (status[-1] - t_free - 0.2) / 0.02  # FDI_Status every 20 ms again
    # nothing was sent from the sensors: lost communication, never a suspension DTC
    assert not any(dtc.startswith("C") for dtc in (d["dtc"] for d in rep["detections"] + rep["other_dtcs"]))
