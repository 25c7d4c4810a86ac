"""vcan0 figures: frames per second (python-can against can-utils), and how late frames reach the bus.

Run it where vcan0 exists, or through the emulated kernel::

    tools/with-vcan .venv/bin/python tools/bench_vcan.py [--frames N] [--time-scale X] [--paced N]

Throughput, for N 8-byte frames:

* ``cangen`` (can-utils, C) sending as fast as it can, ``candump`` recording: the
  machine's ceiling, the peer;
* python-can ``bus.send`` sending, ``candump`` recording: what the plant can emit;
* ``cangen`` flooding, python-can ``bus.recv`` receiving: what the ECU's receive thread
  can take (frames it could not take are dropped by the kernel);

each with its ratio to the peer, and the share of a full 500 kbit/s and 1 Mbit/s bus
(an 8-byte standard frame is about 111 bits with stuffing: 4,500 and 9,000 frames/s).

Lag, the distribution (min, median, p95, p99, max) in wall milliseconds and in ECU ticks
(one tick is ``dt`` = 5 ms of ECU time, ``dt * X`` wall at ``--time-scale X``):

* **paced sender**: python-can sends ``--paced`` frames on a 5 ms x X grid (what the
  paced plant does); lag = the kernel's stamp of each frame (read on a second socket,
  the stamp ``candump -L`` writes) minus the time the sender meant to send it;
* **HIL run** (``fdi-hil`` on tests/files/vcan_hil.toml, as tests/test_hil_vcan.py runs
  it: separate plant and ECU processes, ``candump -L`` recording, ``cangen`` beside):
  - the plant's frames: the record's stamp (on ECU time, the record's first frame is 0)
    minus the sample time of the same frame in the plant's ``--no-realtime`` log; a frame
    later than half a step reaches the ECU one tick later than on the virtual bus;
  - the ECU's frames, all of them and its FDI_DTC frames alone: the record's stamp minus
    the ECU time of the tick that made the frame (``ecu-fdi replay --time-scale X`` of
    the record gives every frame's tick, bit for bit); by design a frame goes out half a
    step after its tick's ECU time, plus the tick's computing time;
  - the ECU's own counts (overruns, late ticks caught up, worst lateness), the plant's
    deadline overruns, and the detection as the ECU, the bus and the virtual bus saw it.

Nothing is asserted: these figures measure the machine, which the tests must not
(tests/test_hil_vcan.py asserts what the system does, on its own time base). They vary
with the machine's load; run it beside a CPU hog to see a busy machine's.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script from anywhere

CHANNEL = "vcan0"
BUS_500K, BUS_1M = 4500.0, 9000.0  # 8-byte standard frames per second, with bit stuffing
DT = 0.005  # the ECU's step (calibration ecu.dt), the plant's sample grid
PACED_ID = 0x7E1  # not in the DBC
HIL_SCENARIO = ROOT / "tests" / "files" / "vcan_hil.toml"
IN_VM = os.environ.get("FDI_VCAN_VM") == "1"


# =========================================================================================
# throughput
# =========================================================================================
def _candump_count(start_sender, n_sent: int) -> tuple[float, int]:
    """(sender's frames/s, frames candump recorded) while ``start_sender()`` sends.

    candump writes to a file (a pipe read by Python would be the bottleneck). A receiver
    that cannot keep up loses frames when its socket buffer overflows: that shows in the
    count, not in the sender's rate.
    """
    with tempfile.TemporaryFile("w+") as out:
        dump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=out, stderr=subprocess.DEVNULL)
        time.sleep(0.5)  # candump has bound its socket
        t0 = time.perf_counter()
        start_sender()
        dt = time.perf_counter() - t0
        time.sleep(1.0)  # the last frames reach candump
        dump.terminate()
        dump.wait()
        out.seek(0)
        seen = sum(1 for _ in out)
    return n_sent / dt, seen


def throughput(bus: can.BusABC, n: int) -> None:
    def cangen() -> None:
        # -g 0: no gap; -L 8 -D i: 8 data bytes; -I 123: one id; -n: this many; -p 1: poll on ENOBUFS
        subprocess.run(
            ["cangen", CHANNEL, "-g", "0", "-L", "8", "-D", "i", "-I", "123", "-n", str(n), "-p", "1"], check=True
        )

    peer, peer_seen = _candump_count(cangen, n)

    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)

    def pysend() -> None:
        for _ in range(n):
            while True:
                try:
                    bus.send(msg)
                    break
                except can.CanOperationError:  # ENOBUFS: let the queue drain
                    time.sleep(0.0005)

    ours_tx, tx_seen = _candump_count(pysend, n)

    gen = subprocess.Popen(["cangen", CHANNEL, "-g", "0", "-L", "8", "-D", "i", "-I", "123", "-n", str(n), "-p", "1"])
    t0 = time.perf_counter()
    got = 0
    t_last = t0
    while got < n and bus.recv(timeout=1.0) is not None:
        got += 1
        t_last = time.perf_counter()
    gen.wait()
    ours_rx = got / (t_last - t0) if got else 0.0  # up to the last frame received, not the timeout after it
    while bus.recv(timeout=0.2) is not None:  # what is left of the flood
        pass

    print(f"throughput, {n} frames of 8 bytes")
    print(f"  cangen sends (peer)            {peer:10,.0f} frames/s  (candump recorded {peer_seen} of {n})")
    print(
        f"  python-can bus.send            {ours_tx:10,.0f} frames/s  ({ours_tx / peer:.2f}x the peer; candump "
        f"recorded {tx_seen} of {n})"
    )
    print(
        f"  python-can bus.recv of cangen  {ours_rx:10,.0f} frames/s  ({ours_rx / peer:.2f}x the peer; {got} of {n} "
        "received)"
    )
    for name, rate in (("python-can send", ours_tx), ("python-can recv", ours_rx)):
        print(f"  {name}: {rate / BUS_500K:.2f}x a full 500 kbit/s bus, {rate / BUS_1M:.2f}x a full 1 Mbit/s bus")


# =========================================================================================
# lag
# =========================================================================================
def distribution(lags_s, scale: float) -> dict:
    """min, median, p95, p99, max of wall lags in ms and in ECU ticks (dt * scale wall)."""
    a = np.asarray(lags_s, dtype=float)
    if a.size == 0:
        return {"n": 0}
    q = {
        "min": a.min(),
        "median": np.median(a),
        "p95": np.percentile(a, 95),
        "p99": np.percentile(a, 99),
        "max": a.max(),
    }
    return {
        "n": int(a.size),
        "ms": {k: round(float(v) * 1e3, 3) for k, v in q.items()},
        "ticks": {k: round(float(v) / (DT * scale), 3) for k, v in q.items()},
    }


def show(label: str, d: dict) -> None:
    if d["n"] == 0:
        print(f"  {label}: no frames")
        return
    ms, tk = d["ms"], d["ticks"]
    print(f"  {label} ({d['n']} frames)")
    print("      " + "  ".join(f"{k} {ms[k]:8.2f}" for k in ms) + "  ms wall")
    print("      " + "  ".join(f"{k} {tk[k]:8.3f}" for k in tk) + "  ticks")


def paced_lag(bus: can.BusABC, n: int, scale: float) -> list[float]:
    """Lags (wall s) of ``n`` frames sent on a ``DT * scale`` grid: kernel stamp - intended time."""
    rx = can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True)
    rx.set_filters([{"can_id": PACED_ID, "can_mask": 0x7FF, "extended": False}])
    stamps: dict[int, float] = {}
    done = threading.Event()

    def read() -> None:
        while not done.is_set() or len(stamps) < n:
            msg = rx.recv(timeout=0.5)
            if msg is None:
                if done.is_set():
                    return
                continue
            stamps[struct.unpack_from("<I", msg.data)[0]] = msg.timestamp

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    period = DT * scale
    intended = []
    t0 = time.time() + 0.2
    for i in range(n):
        target = t0 + i * period
        delay = target - time.time()
        if delay > 0:
            time.sleep(delay)
        intended.append(target)
        bus.send(can.Message(arbitration_id=PACED_ID, data=struct.pack("<I", i), is_extended_id=False))
    done.set()
    reader.join(timeout=10)
    rx.shutdown()
    return [stamps[i] - intended[i] for i in range(n) if i in stamps]


def _running_max(values):
    latest = -math.inf
    for v in values:
        latest = max(latest, v)
        yield latest


def hil_lag(scale: float, tmp: Path) -> dict:
    """One HIL run as tests/test_hil_vcan.py does it; the lags of its plant and ECU frames."""
    from plant_sim import cli as plant_cli
    from plant_sim.bench import hil

    report, record, offline = tmp / "report.json", tmp / "bus.log", tmp / "plant.log"
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink):
        rc = plant_cli.main(
            [
                "run",
                str(HIL_SCENARIO),
                "--interface",
                "virtual",
                "--channel",
                f"bench-vcan-{os.getpid()}",
                "--no-realtime",
                "--log",
                str(offline),
            ]
        )
    if rc != 0:
        sys.exit(f"bench_vcan: error: plant-sim --no-realtime failed ({rc}): {sink.getvalue()}")
    t_wall = time.perf_counter()
    with contextlib.redirect_stdout(sink):
        hil_rc = hil.main(
            [
                str(HIL_SCENARIO),
                "--interface",
                "socketcan",
                "--channel",
                CHANNEL,
                "--time-scale",
                str(scale),
                "--report",
                str(report),
                "--log",
                str(record),
                "-q",
                "--reference",
                "--extra-traffic",
                f"cangen {CHANNEL} -e -g 20",
            ]
        )
    t_wall = time.perf_counter() - t_wall
    return analyse_hil(tmp, scale, hil_rc, t_wall)


def analyse_hil(tmp: Path, scale: float, hil_rc: int | None = None, t_wall: float | None = None) -> dict:
    """The lags of a HIL run's record (``bus.log``, ``report.json``, ``plant.log`` in ``tmp``)."""
    from ecu_fdi.contract.dbc import default_database
    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.core.ecu import Ecu, FrameClock
    from ecu_fdi.shell.replay import replay

    db = default_database()
    ecu_ids = frozenset(m.frame_id for m in db.messages if "FDI_ECU" in m.senders)
    dtc_id = db.get_message_by_name("FDI_DTC").frame_id
    report, record, offline = tmp / "report.json", tmp / "bus.log", tmp / "plant.log"
    rep = json.loads(report.read_text())
    frames = list(read_trace(record))
    clock = FrameClock(1.0, scale)  # the ECU's mapping: the record's first frame is ECU time 0
    # The kernel stamps a frame when it is queued on the sending CPU and delivers it from
    # that CPU's queue: frames sent from two CPUs at nearly the same time can reach candump
    # (and the ECU) in the other order than their stamps (counted). Stamp order is the order
    # sent; the live ECU takes frames in arrival order, a frame waiting behind the one
    # before it (as tests/test_hil_vcan.py replays the record).
    backwards = sum(1 for a, b in zip(frames, frames[1:]) if b.timestamp < a.timestamp)
    arrival, latest = [], -math.inf
    for f in frames:
        latest = max(latest, f.timestamp)
        arrival.append((clock.ecu_time(f.timestamp), clock.ecu_time(latest), f))  # (stamp, as the ECU took it, frame)

    # the plant's frames against their sample times (the --no-realtime log: the same frames, in the order sent)
    plan = list(read_trace(offline))
    p0 = plan[0].timestamp
    live_plant = sorted(
        (x for x in arrival if not x[2].is_extended_id and x[2].arbitration_id not in ecu_ids), key=lambda x: x[0]
    )
    same = [(f.arbitration_id, f.data) for _, _, f in live_plant] == [(b.arbitration_id, b.data) for b in plan]
    plant_lags = [(t - (b.timestamp - p0)) * scale for (t, _, _), b in zip(live_plant, plan)]
    # the tick that sees a frame: the first (j + 1/2) dt after its ECU time; on the virtual bus, its sample's
    moved = sum(
        1 for (_, ta, _), b in zip(live_plant, plan) if math.floor(ta / DT + 0.5) != round((b.timestamp - p0) / DT)
    )

    # the ECU's frames against the ticks that made them (the replay of the record)
    arrived = [dataclasses.replace(f, timestamp=m) for f, m in zip(frames, _running_max(f.timestamp for f in frames))]
    res = replay(arrived, Ecu(), time_scale=scale, monitor_residuals=False)
    live_ecu = [(t, f) for t, _, f in arrival if f.arbitration_id in ecu_ids]
    pairs = list(zip(live_ecu, res.out_frames))
    ecu_ids_same = all(a.arbitration_id == b.arbitration_id for (_, a), b in pairs)
    ecu_lags = [(t - b.timestamp) * scale for (t, _), b in pairs]
    dtc_lags = [(t - b.timestamp) * scale for (t, a), b in pairs if a.arbitration_id == dtc_id]
    bytes_differ = sum(1 for (_, a), b in pairs if a.data != b.data)

    ecu = rep.get("processes", {}).get("ecu", {})
    plant_lines = rep.get("processes", {}).get("plant", [])
    return {
        "time_scale": scale,
        "hil_exit": hil_rc,
        "wall_s": None if t_wall is None else round(t_wall, 1),
        "plant": distribution(plant_lags, scale),
        "plant_frames_as_planned": same,
        "plant_frames_on_another_tick": moved,
        "plant_deadline_overruns": next((ln for ln in plant_lines if ln.startswith("deadline overruns")), "?"),
        "ecu": distribution(ecu_lags, scale),
        "ecu_dtc": distribution(dtc_lags, scale),
        "record_frames": len(frames),
        "record_stamped_before_predecessor": backwards,
        "ecu_frames_paired": len(pairs),
        "ecu_ids_as_replayed": ecu_ids_same,
        "ecu_frames_bytes_differ": bytes_differ,
        "ecu_counts": {k: ecu.get(k) for k in ("ticks", "overruns", "late_ticks", "max_late_s", "send_errors")},
        "detections": {
            "ecu": [
                (d["dtc"], d["detected_s"])
                for d in (rep.get("processes", {}).get("ecu_detections") or [])
                if d["detected_s"] <= rep["duration_s"]
            ],
            "bus": [(d["dtc"], d["detected_s"]) for d in rep["detections"]],
            "virtual": [(p["dtc"], p["virtual_s"]) for p in rep.get("reference", {}).get("pairs", [])],
        },
        "other_dtcs": [d["dtc"] for d in rep["other_dtcs"]],
    }


def lag(bus: can.BusABC, paced: int, scale: float, hil_run: bool, keep: Path | None = None) -> dict:
    out: dict = {"paced": distribution(paced_lag(bus, paced, scale), scale), "time_scale": scale}
    print(
        f"lag on {CHANNEL} (one tick = {DT * 1e3:g} ms of ECU time = {DT * scale * 1e3:g} ms wall at --time-scale "
        f"{scale:g})"
    )
    show(f"paced python-can sender, {DT * scale * 1e3:g} ms grid: kernel stamp - intended send time", out["paced"])
    if not hil_run:
        return out
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        h = hil_lag(scale, keep)
    else:
        with tempfile.TemporaryDirectory(prefix="bench-vcan-") as tmp:
            h = hil_lag(scale, Path(tmp))
    out["hil"] = h
    show_hil(h)
    return out


def show_hil(h: dict) -> None:
    print(
        f"  HIL run ({HIL_SCENARIO.name}, fdi-hil --time-scale {h['time_scale']:g}, cangen beside; {h['wall_s']} s "
        "wall, "
        f"fdi-hil exit {h['hil_exit']})"
    )
    show("plant frames: record stamp - sample time", h["plant"])
    print(
        f"      frames as planned (ids, bytes, order): {h['plant_frames_as_planned']}; "
        f"{h['plant_frames_on_another_tick']} reached another tick than their sample's (than on the virtual bus)"
    )
    print(f"      plant: {h['plant_deadline_overruns']}")
    show("ECU frames: record stamp - ECU time of their tick (half a step by design, plus computing)", h["ecu"])
    show("ECU FDI_DTC frames alone", h["ecu_dtc"])
    print(
        f"      record: {h['record_frames']} frames, {h['record_stamped_before_predecessor']} stamped before the frame "
        "candump wrote before them (sent from another CPU at nearly the same time)"
    )
    print(
        f"      {h['ecu_frames_paired']} ECU frames paired with the replay's (same ids: {h['ecu_ids_as_replayed']}; "
        f"bytes differ in {h['ecu_frames_bytes_differ']}: FDI_BusStats RxUnknown at a tick edge, see the test)"
    )
    c = h["ecu_counts"]
    print(
        f"      ECU: {c['ticks']} ticks, {c['overruns']} overruns, {c['late_ticks']} late ticks caught up "
        f"(worst {None if c['max_late_s'] is None else round(c['max_late_s'] * 1e3, 2)} ms of ECU time), "
        f"{c['send_errors']} send errors"
    )
    d = h["detections"]
    print(
        f"      detections (ECU s): the ECU's own {d['ecu']}, the bus's {d['bus']}, the virtual bus's {d['virtual']}; "
        f"other DTCs {h['other_dtcs']}"
    )
    for (code, own), (_, virt) in zip(d["ecu"], d["virtual"]):
        print(f"      {code}: the ECU confirmed it {(own - virt) / DT:+.1f} ticks from the virtual bus's tick")


# =========================================================================================
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_vcan", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--frames", type=int, default=10000, metavar="N", help="frames per throughput measurement (default 10000)"
    )
    p.add_argument("--paced", type=int, default=400, metavar="N", help="frames of the paced sender (default 400)")
    p.add_argument(
        "--time-scale",
        type=float,
        default=None,
        metavar="X",
        help="slow-down of the lag runs (default: 20 in the emulated kernel, as the tests; 1 natively)",
    )
    p.add_argument("--no-throughput", action="store_true", help="only the lag figures")
    p.add_argument("--no-hil", action="store_true", help="no HIL run (only the paced sender's lag)")
    p.add_argument("--json", metavar="OUT.json", help="also write the figures as JSON")
    p.add_argument("--keep", metavar="DIR", help="keep the HIL run's record, report and plant log in DIR")
    p.add_argument(
        "--from",
        dest="from_dir",
        metavar="DIR",
        help="only analyse the HIL run kept in DIR by --keep (no vcan0 needed; give its --time-scale)",
    )
    args = p.parse_args(argv)
    if args.frames <= 0 or args.paced <= 0:
        p.error("--frames and --paced: expected positive numbers")
    scale = args.time_scale if args.time_scale is not None else (20.0 if IN_VM else 1.0)
    if not scale > 0:
        p.error(f"--time-scale: expected a positive number, got {scale}")
    if args.from_dir:
        print(
            f"lag on {CHANNEL}, the HIL run kept in {args.from_dir} (one tick = {DT * 1e3:g} ms of ECU time = "
            f"{DT * scale * 1e3:g} ms wall at --time-scale {scale:g})"
        )
        show_hil(analyse_hil(Path(args.from_dir), scale))
        return 0
    for tool in ("cangen", "candump"):
        if shutil.which(tool) is None:
            sys.exit(f"bench_vcan: error: {tool} not found (apt install can-utils)")
    try:
        bus = can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True)
    except OSError as exc:
        sys.exit(f"bench_vcan: error: no SocketCAN {CHANNEL} here ({exc}); run it through tools/with-vcan")
    where = "emulated kernel (tools/vcan_vm.py)" if IN_VM else "native"
    print(f"vcan0, {where}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    figures: dict = {"where": where}
    try:
        if not args.no_throughput:
            throughput(bus, args.frames)
        figures["lag"] = lag(bus, args.paced, scale, not args.no_hil, Path(args.keep) if args.keep else None)
    finally:
        bus.shutdown()
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
