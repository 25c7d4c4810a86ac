"""``fdi-hil``: plant and diagnoser together, judged from the bus like a test bench.

This is the bench, not the diagnoser: it lives in ``plant_sim`` because it drives the
plant, and ``ecu_fdi`` must never import ``plant_sim``.

Two ways to run, one verdict:

* ``--interface virtual`` (default, the embedded default): plant, ECU and bench in one
  process on python-can's virtual bus, in simulated time, as fast as it goes. Frames
  really cross the bus (three virtual bus ends: plant, ECU, bench). The ECU ticks on the
  same :class:`~ecu_fdi.ecu.FrameClock` as offline replay, so replaying the plant's log
  gives the same DTCs.
* any other interface (``socketcan`` on ``vcan0`` ...): the plant (``plant-sim run``) and
  the ECU (``ecu-fdi run``) run as separate processes in real time (``--time-scale`` slows
  both); this process is the bench on the same bus.

The verdict comes only from the ECU's FDI_DTC frames as seen on the bus
(:class:`~ecu_fdi.verdict.DtcMonitor`), never from the ECU's internal state.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ecu_fdi.errors import BusError, FdiError

EPILOG = """\
examples:
  fdi-hil scenarios/paper_fig16.toml --report report.json --plot fig16.png
  fdi-hil scenarios/paper_fig17.toml --noise none
  fdi-hil scenarios/nominal.toml --seed 3
  fdi-hil scenarios/paper_fig16.toml --interface socketcan --channel vcan0 --time-scale 2

The report's "checks" compare each injected fault with the detections: the right
component confirmed within --max-latency s of onset, testFailed cleared within
--max-clear s after the window, the estimate within --max-est-error, and no DTC for
anything that was not injected. Exit code 0 when all checks pass, 1 otherwise, 2 on
bad input.
"""

PLANT_FIRST_SAMPLE_S = 0.0  # the plant's first frames carry simulated time 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fdi-hil",
        description="Run the plant simulator and the FDI ECU together on a CAN bus and judge the ECU from its DTC frames.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", metavar="SCENARIO", help="scenario TOML (see scenarios/)")
    p.add_argument("--interface", default="virtual", help="python-can interface (default: virtual, in one process)")
    p.add_argument("--channel", default="vcan0", help="channel (default: vcan0)")
    p.add_argument("--report", metavar="REPORT.json", help="write injected faults, detections, checks and frame counts as JSON")
    p.add_argument("--plot", metavar="PNG", help="plot residuals with thresholds and fault windows (needs matplotlib)")
    p.add_argument("--log", metavar="OUT.log", help="record every bus frame as a candump -L log")
    p.add_argument("--noise", choices=("default", "none"), help="override the scenario's sensor noise")
    p.add_argument("--seed", type=int, help="override the scenario's noise seed")
    p.add_argument("--calibration", metavar="CAL.toml", help="diagnoser calibration")
    p.add_argument("--bench-faults", action="store_true", help="inject the scenario's faults from the bench over the bus (HIL_FaultInject) instead of inside the plant")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X", help="non-virtual interfaces: run X times slower than real time")
    p.add_argument("--max-latency", type=float, default=1.0, metavar="S", help="check: confirmation latency after onset (default 1.0)")
    p.add_argument("--max-clear", type=float, default=1.5, metavar="S", help="check: testFailed cleared after the window (default 1.5)")
    p.add_argument("--max-est-error", type=float, default=0.03, metavar="X", help="check: |estimated - injected| change (default 0.03)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


@dataclasses.dataclass
class HilResult:
    dtcs: object
    residuals: object
    frames: dict
    ticks: int
    wall_s: float
    bus_frames: int = 0
    processes: dict | None = None  # separate-process runs: the plant's summary, the ECU's overruns


def run_virtual(scenario, *, cal=None, db=None, noise=None, seed=None, channel="vcan0", bench_faults=False, log=None, progress=None) -> HilResult:
    """Plant, ECU and bench in one process on the virtual bus, in simulated time."""
    from plant_sim.runner import PlantSession

    from ecu_fdi.bus import open_bus
    from ecu_fdi.dbc import default_database
    from ecu_fdi.e2e import Protector
    from ecu_fdi.ecu import Ecu, FrameClock
    from ecu_fdi.frame import Frame, from_message, to_message
    from ecu_fdi.logio import CandumpWriter
    from ecu_fdi.verdict import DtcMonitor, ResidualMonitor

    db = db if db is not None else default_database()
    edges: list[tuple[float, int, float, bool]] = []
    if bench_faults:
        for idx, change, start, end in scenario.fault_windows():
            edges += [(start, idx, change, True), (end, idx, change, False)]
        edges.sort()
        scenario = dataclasses.replace(scenario, faults=())
    plant = PlantSession(scenario, db=db, noise=noise, seed=seed)
    ecu = Ecu(cal, db)
    clock = FrameClock(ecu.dt)
    dtcs, resmon = DtcMonitor(db), ResidualMonitor(db)
    bench_tx = Protector(db, "HIL_FaultInject")
    kw = {"preserve_timestamps": True}
    buses = [open_bus("virtual", channel, **kw) for _ in range(3)]
    plant_bus, ecu_bus, bench_bus = buses
    writer = CandumpWriter(log, channel) if log else None
    ticks = 0
    started = time.perf_counter()
    try:
        last_t = 0.0
        while not plant.done:
            for f in plant.advance():
                plant_bus.send(to_message(f))
            # ECU: frames in arrival order, ticks on the frame clock
            while (msg := ecu_bus.recv(0)) is not None:
                fr = from_message(msg)
                for t in clock.due(fr.timestamp):
                    for out_f in ecu.tick(t).frames:
                        ecu_bus.send(to_message(out_f))
                    ticks += 1
                ecu.on_frame(fr)
            # Bench: records everything, injects faults at the window edges
            while (msg := bench_bus.recv(0)) is not None:
                fr = from_message(msg)
                dtcs.on_frame(fr)
                resmon.on_frame(fr)
                if writer:
                    writer.write(fr)
            while edges and edges[0][0] <= plant.t:
                _, idx, change, active = edges.pop(0)
                data = bench_tx.encode({"FI_Component": idx + 1, "FI_Change": change, "FI_Active": int(active)})
                bench_bus.send(to_message(Frame(plant.t, bench_tx.message.frame_id, data)))
                if writer:
                    writer.write(Frame(plant.t, bench_tx.message.frame_id, data))
            # Plant: bench commands (and the ECU's frames, which it ignores)
            while (msg := plant_bus.recv(0)) is not None:
                plant.handle_frame(from_message(msg))
            if progress is not None and plant.t - last_t >= 0.5:
                progress(plant.t - last_t)
                last_t = plant.t
    finally:
        for bus in buses:
            bus.shutdown()
        if writer:
            writer.close()
    return HilResult(dtcs, resmon, ecu.receiver.report(), ticks, time.perf_counter() - started)


def run_processes(scenario_path: Path, scenario, args) -> HilResult:
    """Plant and ECU as separate processes on a real bus; this process is the bench."""
    from ecu_fdi.bus import open_bus
    from ecu_fdi.dbc import default_database
    from ecu_fdi.frame import Frame
    from ecu_fdi.logio import CandumpWriter
    from ecu_fdi.verdict import DtcMonitor, ResidualMonitor

    db = default_database()
    sensor_ids = {m.frame_id for m in db.messages if set(m.senders) & {"CORNER_FL", "CORNER_FR", "CORNER_RL", "CORNER_RR", "BMU", "PTS"}}
    scale = args.time_scale
    bench = open_bus(args.interface, args.channel)
    dtcs, resmon = DtcMonitor(db), ResidualMonitor(db)
    writer = CandumpWriter(args.log, args.channel) if args.log else None
    tmp = Path(tempfile.mkdtemp(prefix="fdi-hil-"))
    ecu_report = tmp / "ecu.json"
    py = sys.executable
    common = ["--interface", args.interface, "--channel", args.channel, "--time-scale", str(scale)]
    ecu_cmd = [py, "-m", "ecu_fdi.cli", "run", *common, "--report", str(ecu_report), "--start-on-traffic"]
    if args.calibration:
        ecu_cmd += ["--calibration", args.calibration]
    plant_cmd = [py, "-m", "plant_sim.cli", "run", str(scenario_path), *common]
    if args.noise:
        plant_cmd += ["--noise", args.noise]
    if args.seed is not None:
        plant_cmd += ["--seed", str(args.seed)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    started = time.perf_counter()
    ecu_proc = subprocess.Popen(ecu_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    frames_seen = 0
    plant_summary = ""
    try:
        # Wait until the ECU announces itself, so that it sees the plant's first frames.
        line = ecu_proc.stderr.readline()
        if "running" not in line:
            ecu_proc.wait(timeout=10)
            raise BusError(f"the ECU process did not start: {line.strip()} {ecu_proc.stderr.read().strip()}")
        plant_proc = subprocess.Popen(plant_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        t_ref = None
        tail_until = None
        while True:
            msg = bench.recv(timeout=0.1)
            if msg is not None:
                frames_seen += 1
                if t_ref is None and msg.arbitration_id in sensor_ids:
                    t_ref = msg.timestamp - PLANT_FIRST_SAMPLE_S * scale
                if t_ref is not None:
                    fr = Frame((msg.timestamp - t_ref) / scale, msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
                    # Judge the ECU over the scenario only: once the plant has stopped, its
                    # sensors are silent and the ECU rightly reports lost communication.
                    if fr.timestamp <= scenario.duration_s:
                        dtcs.on_frame(fr)
                        resmon.on_frame(fr)
                    if writer:
                        writer.write(fr)
            if tail_until is None and plant_proc.poll() is not None:
                plant_summary = plant_proc.stderr.read().strip()
                if plant_proc.returncode != 0:
                    raise BusError(f"plant-sim failed ({plant_proc.returncode}): {plant_summary}")
                tail_until = time.monotonic() + 0.5 * scale  # the last frames in flight
            if tail_until is not None and time.monotonic() >= tail_until:
                break
    finally:
        if ecu_proc.poll() is None:
            ecu_proc.terminate()
        try:
            ecu_proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            ecu_proc.kill()
        bench.shutdown()
        if writer:
            writer.close()
    frames = {}
    ecu_json = {}
    if ecu_report.exists():
        ecu_json = json.loads(ecu_report.read_text())
        frames = ecu_json.get("frames", {})
    res = HilResult(dtcs, resmon, frames, int(ecu_json.get("ticks", 0)), time.perf_counter() - started, frames_seen)
    res.processes = {"plant": plant_summary.splitlines()[-1:] if plant_summary else [], "ecu_overruns": ecu_json.get("overruns")}
    return res


def checks(injected: list[dict], detections: list[dict], other: list[dict], max_latency: float, max_clear: float, max_est: float) -> list[dict]:
    """Compare injected faults with detections; one entry per injected fault plus one for unexpected DTCs."""
    out = []
    used = set()
    for inj in injected:
        match = None
        for k, det in enumerate(detections):
            if k in used or det["component"] != inj["component"]:
                continue
            if inj["start_s"] - 0.05 <= det["detected_s"] <= inj["end_s"] + max_clear:
                match = k
                break
        entry = {"component": inj["component"], "start_s": inj["start_s"], "detected": match is not None}
        if match is not None:
            used.add(match)
            det = detections[match]
            latency = det["detected_s"] - inj["start_s"]
            clear = None if det["cleared_s"] is None else det["cleared_s"] - inj["end_s"]
            est_err = None if det["estimated_change"] is None else det["estimated_change"] - inj["change"]
            entry.update(latency_s=round(latency, 4), clear_after_s=None if clear is None else round(clear, 4), estimate_error=None if est_err is None else round(est_err, 4))
            entry["ok"] = latency <= max_latency and clear is not None and clear <= max_clear and est_err is not None and abs(est_err) <= max_est
        else:
            entry["ok"] = False
        out.append(entry)
    unexpected = [d for k, d in enumerate(detections) if k not in used] + list(other)
    out.append({"unexpected_dtcs": unexpected, "ok": not unexpected})
    return out


def main(argv: list[str] | None = None) -> int:
    from ecu_fdi.cli import guarded

    return guarded(_main, build_parser().parse_args(argv), "fdi-hil")


def _main(args) -> int:
    from plant_sim.scenario import load_scenario

    from ecu_fdi.calibration import load_calibration

    if args.time_scale <= 0:
        raise FdiError(f"--time-scale: expected a positive number, got {args.time_scale}")
    path = Path(args.scenario)
    scenario = load_scenario(path)
    cal = load_calibration(args.calibration)
    injected = [{"component": f.component, "change": f.change, "start_s": f.start_s, "end_s": f.end_s} for f in scenario.faults]
    noise = args.noise or scenario.sensors.noise
    seed = args.seed if args.seed is not None else scenario.seed
    if args.interface == "virtual":
        bar = None
        progress = None
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=scenario.duration_s, unit=" sim-s", file=sys.stderr, desc=scenario.name, leave=False, bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
            progress = bar.update
        try:
            res = run_virtual(scenario, cal=cal, noise=args.noise, seed=args.seed, channel=args.channel, bench_faults=args.bench_faults, log=args.log, progress=progress)
        finally:
            if bar is not None:
                bar.close()
    else:
        if args.bench_faults:
            raise FdiError("--bench-faults: only with --interface virtual for now (the separate-process plant reads HIL_FaultInject frames itself; send them with cansend)")
        res = run_processes(path, scenario, args)
    detections = res.dtcs.detections()
    other = res.dtcs.other_dtcs()
    report = {
        "scenario": scenario.name,
        "interface": args.interface,
        "duration_s": scenario.duration_s,
        "noise": noise,
        "seed": seed,
        "injected": injected,
        "detections": detections,
        "other_dtcs": other,
        "checks": checks(injected, detections, other, args.max_latency, args.max_clear, args.max_est_error),
        "frames": res.frames,
        "wall_s": round(res.wall_s, 3),
        **({"processes": res.processes} if res.processes else {}),
    }
    ok = all(c["ok"] for c in report["checks"])
    print(f"{scenario.name}: {args.interface}, noise {noise}, seed {seed}, {scenario.duration_s:g} s simulated in {res.wall_s:.1f} s")
    for line in res.dtcs.timeline_lines():
        print("  " + line)
    for c in report["checks"][:-1]:
        if c["detected"]:
            print(f"  {c['component']} @ {c['start_s']:g} s: detected after {c['latency_s']:.3f} s, cleared {c['clear_after_s']} s after the window, estimate error {c['estimate_error']}  {'ok' if c['ok'] else 'FAIL'}")
        else:
            print(f"  {c['component']} @ {c['start_s']:g} s: NOT detected  FAIL")
    unexpected = report["checks"][-1]["unexpected_dtcs"]
    print(f"  unexpected DTCs: {len(unexpected)}" + ("" if not unexpected else "  " + ", ".join(d["dtc"] for d in unexpected)))
    fr = res.frames
    if fr:
        print(f"  ECU frames: {fr.get('received')} accepted, rejected {fr.get('rejected')}")
    print("verdict: PASS" if ok else "verdict: FAIL")
    if args.report:
        try:
            Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
        except OSError as exc:
            raise FdiError(f"{args.report}: cannot write report: {exc.strerror}") from None
    if args.plot:
        from ecu_fdi.plot import plot_residuals

        plot_residuals(args.plot, res.residuals, res.dtcs, injected, title=f"{scenario.name} ({args.interface}, noise {noise}, seed {seed})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
