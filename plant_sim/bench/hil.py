"""``fdi-hil``: plant and diagnoser together, judged from the bus like a test bench.

This is the bench, not the diagnoser: it lives in ``plant_sim`` because it drives the
plant, and ``ecu_fdi`` must never import ``plant_sim``.

Two ways to run, one verdict:

* ``--interface virtual`` (default, the embedded default): plant, ECU and bench in one
  process on python-can's virtual bus, in simulated time, as fast as it goes. Frames
  really cross the bus (three virtual bus ends: plant, ECU, bench). The ECU ticks on the
  same :class:`~ecu_fdi.core.ecu.FrameClock` as offline replay, so replaying the plant's log
  gives the same DTCs.
* any other interface (``socketcan`` on ``vcan0`` ...): the plant (``plant-sim run``) and
  the ECU (``ecu-fdi run``) run as separate processes in real time (``--time-scale`` slows
  both, on the same scaled clock), and a third one records the bus: ``candump -L`` on
  socketcan (:class:`Recorder`). This process is the bench: it starts and stops them,
  optionally runs other traffic beside them (``--extra-traffic``, e.g. cangen) and the
  same scenario on the virtual bus for comparison (``--reference``).

The verdict comes only from the ECU's FDI_DTC frames as seen on the bus (the record, on
the ECU's time base: :func:`judge_record`), never from the ECU's internal state.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ecu_fdi.contract.errors import BusError, FdiError

EPILOG = """\
examples:
  fdi-hil scenarios/paper_fig16.toml --report report.json --plot fig16.png
  fdi-hil scenarios/paper_fig17.toml --noise none
  fdi-hil scenarios/nominal.toml --seed 3
  fdi-hil scenarios/paper_fig16.toml --interface socketcan --channel vcan0 --log bus.log --reference
  fdi-hil scenarios/nominal.toml --interface socketcan --extra-traffic 'cangen vcan0 -g 5' --time-scale 2

On a real bus the plant and the ECU are separate processes and `candump -L` records the
bus (--log keeps the record); `ecu-fdi replay bus.log --time-scale X` replays it.

The report's "checks" compare each injected fault with the detections: the right
component confirmed within --max-latency s of onset, testFailed cleared within
--max-clear s after the window, the estimate within --max-est-error, and no DTC for
anything that was not injected. Exit code 0 when all checks pass, 1 otherwise, 2 on
bad input.
"""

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
    p.add_argument("--extra-traffic", metavar="CMD", help="non-virtual interfaces: also run CMD beside the plant, e.g. 'cangen vcan0 -g 5' (bus sharing)")
    p.add_argument("--reference", action="store_true", help="non-virtual interfaces: also run the scenario on the virtual bus and check that the detections match")
    p.add_argument("--ref-tolerance", type=float, default=0.015, metavar="S", help="check with --reference: |detection time on the bus - on the virtual bus| (default 0.015)")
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

    from ecu_fdi.contract.bus import open_bus
    from ecu_fdi.contract.dbc import default_database
    from ecu_fdi.contract.e2e import Protector
    from ecu_fdi.core.ecu import Ecu, FrameTicker
    from ecu_fdi.contract.frame import Frame, from_message, to_message
    from ecu_fdi.contract.logio import CandumpWriter
    from ecu_fdi.shell.verdict import DtcMonitor, ResidualMonitor

    db = db if db is not None else default_database()
    edges: list[tuple[float, int, float, bool]] = []
    if bench_faults:
        for idx, change, start, end in scenario.fault_windows():
            edges += [(start, idx, change, True), (end, idx, change, False)]
        edges.sort()
        scenario = dataclasses.replace(scenario, faults=())
    plant = PlantSession(scenario, db=db, noise=noise, seed=seed)
    ecu = Ecu(cal, db)
    ticker = FrameTicker(ecu)
    dtcs, resmon = DtcMonitor(db), ResidualMonitor(db)
    bench_tx = Protector(db, "HIL_FaultInject")
    kw = {"preserve_timestamps": True}
    buses = [open_bus("virtual", channel, **kw) for _ in range(3)]
    plant_bus, ecu_bus, bench_bus = buses
    writer = CandumpWriter(log, channel) if log else None
    started = time.perf_counter()
    try:
        last_t = 0.0
        while not plant.done:
            for f in plant.advance():
                plant_bus.send(to_message(f))
            # ECU: frames in arrival order, ticks on the frame clock
            while (msg := ecu_bus.recv(0)) is not None:
                for out in ticker.feed(from_message(msg)):
                    for out_f in out.frames:
                        ecu_bus.send(to_message(out_f))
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
    return HilResult(dtcs, resmon, ecu.receiver.report(), ticker.ticks, time.perf_counter() - started)


class Recorder:
    """A record of the bus in candump -L format, from a process of its own.

    ``candump -L CHANNEL`` (can-utils) where the interface is socketcan and candump is
    installed: a third process, with the kernel's timestamps. Otherwise an in-process
    python-can listener writing the same format (``msg.timestamp`` of the interface).
    """

    def __init__(self, interface: str, channel: str, path: Path) -> None:
        self.path = path
        self.tool = shutil.which("candump") if interface == "socketcan" else None
        self._proc = None
        self._bus = self._notifier = self._writer = None
        if self.tool:
            self._fh = open(path, "w", encoding="ascii")
            self._proc = subprocess.Popen([self.tool, "-L", channel], stdout=self._fh, stderr=subprocess.PIPE, text=True)
        else:
            import can

            from ecu_fdi.contract.bus import open_bus
            from ecu_fdi.contract.frame import from_message
            from ecu_fdi.contract.logio import CandumpWriter

            self._bus = open_bus(interface, channel)
            self._writer = CandumpWriter(path, channel)
            writer = self._writer

            class _Write(can.Listener):
                def on_message_received(self, msg):
                    writer.write(from_message(msg))

            self._notifier = can.Notifier(self._bus, [_Write()], timeout=0.05)

    def lines(self) -> int:
        """Lines written so far (candump buffers its output: a lower bound)."""
        try:
            with open(self.path, "rb") as fh:
                return sum(1 for _ in fh)
        except OSError:
            return 0

    def stop(self) -> None:
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.terminate()  # candump flushes and exits on SIGTERM
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._fh.close()
            if self._proc.returncode not in (0, -15):
                raise BusError(f"candump failed ({self._proc.returncode}): {self._proc.stderr.read().strip()}")
            self._proc.stderr.close()
        if self._notifier is not None:
            self._notifier.stop()
            self._bus.shutdown()
            self._writer.close()


def judge_record(path: Path, db, scale: float, duration_s: float | None):
    """(DtcMonitor, ResidualMonitor, frames) of a bus record, on the ECU's time base.

    ECU time 0 is the first frame of the record (the plant's first frame: the recorder and
    the ECU start before the plant, other traffic after it), and a stamp t maps to
    ``(t - t_first) / scale``, as in the live ECU. Frames after ``duration_s`` are not
    judged: once the plant has stopped, its sensors are silent and the ECU rightly
    reports lost communication.
    """
    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.shell.verdict import DtcMonitor, ResidualMonitor

    dtcs, resmon = DtcMonitor(db), ResidualMonitor(db)
    frames = []
    t0 = None
    for f in read_trace(path):
        if t0 is None:
            t0 = f.timestamp
        fr = dataclasses.replace(f, timestamp=(f.timestamp - t0) / scale)
        frames.append(fr)
        if duration_s is None or fr.timestamp <= duration_s:
            dtcs.on_frame(fr)
            resmon.on_frame(fr)
    return dtcs, resmon, frames


def ecu_command(args, report: Path, start_on_traffic: bool = True) -> list[str]:
    cmd = [sys.executable, "-m", "ecu_fdi.shell.cli", "run", "--interface", args.interface, "--channel", args.channel,
           "--time-scale", str(args.time_scale), "--report", str(report)]
    if start_on_traffic:
        cmd.append("--start-on-traffic")
    if getattr(args, "calibration", None):
        cmd += ["--calibration", args.calibration]
    return cmd


def plant_command(args, scenario_path: Path) -> list[str]:
    cmd = [sys.executable, "-m", "plant_sim.cli", "run", str(scenario_path), "--interface", args.interface,
           "--channel", args.channel, "--time-scale", str(args.time_scale)]
    if getattr(args, "noise", None):
        cmd += ["--noise", args.noise]
    if getattr(args, "seed", None) is not None:
        cmd += ["--seed", str(args.seed)]
    return cmd


def start_ecu(args, report: Path, env: dict | None = None, start_on_traffic: bool = True) -> subprocess.Popen:
    """``ecu-fdi run [--start-on-traffic]`` as a process; returns once it says it is running."""
    proc = subprocess.Popen(ecu_command(args, report, start_on_traffic), env=env or dict(os.environ, PYTHONUNBUFFERED="1"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    if "running" not in line:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        raise BusError(f"the ECU process did not start: {line.strip()} {proc.stderr.read().strip()}")
    return proc


def stop_process(proc: subprocess.Popen | None, timeout: float = 30.0) -> str:
    """SIGTERM, wait, SIGKILL if need be; returns what it wrote on its pipes."""
    if proc is None:
        return ""
    if proc.poll() is None:
        proc.terminate()
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return ((out or "") + (err or "")).strip()


def run_processes(scenario_path: Path, scenario, args, progress=None) -> HilResult:
    """Plant and ECU as separate processes on a real bus, recorded by a third; the verdict
    comes from that record (see :class:`Recorder`, :func:`judge_record`)."""
    from ecu_fdi.contract.dbc import default_database

    db = default_database()
    scale = args.time_scale
    tmp = Path(tempfile.mkdtemp(prefix="fdi-hil-"))
    record = Path(args.log) if args.log else tmp / "bus.log"
    ecu_report = tmp / "ecu.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    started = time.perf_counter()
    recorder = Recorder(args.interface, args.channel, record)
    ecu_proc = plant_proc = extra_proc = None
    plant_err = ecu_err = ""
    try:
        # The ECU first: it starts its schedule with the plant's first frame.
        ecu_proc = start_ecu(args, ecu_report, env)
        plant_proc = subprocess.Popen(plant_command(args, scenario_path), env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if args.extra_traffic:
            # Other traffic shares the bus once the plant is on it (the record's first frame
            # stays the plant's, the time base of judge_record).
            while recorder.lines() == 0 and plant_proc.poll() is None and ecu_proc.poll() is None:
                time.sleep(0.05)
            time.sleep(0.05 * scale)
            try:
                extra_proc = subprocess.Popen(shlex.split(args.extra_traffic), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            except OSError as exc:
                raise FdiError(f"--extra-traffic: cannot start {args.extra_traffic!r}: {exc.strerror}") from None
        plant_t0, shown = None, 0.0
        while plant_proc.poll() is None:
            if ecu_proc.poll() is not None:
                raise BusError(f"the ECU process ended during the run ({ecu_proc.returncode}): {stop_process(ecu_proc)}")
            time.sleep(0.1)
            if progress is not None:
                # simulated time from the wall clock since the plant's first frame (display only)
                if plant_t0 is None and recorder.lines() > 0:
                    plant_t0 = time.monotonic()
                if plant_t0 is not None:
                    t_sim = min((time.monotonic() - plant_t0) / scale, scenario.duration_s)
                    progress(t_sim - shown)
                    shown = t_sim
        plant_err = stop_process(plant_proc)
        if plant_proc.returncode != 0:
            raise BusError(f"plant-sim failed ({plant_proc.returncode}): {plant_err}")
        if extra_proc is not None:
            stop_process(extra_proc)
        time.sleep(0.1 * scale)  # the last frames reach the ECU, its last ticks the record
    finally:
        if extra_proc is not None and extra_proc.poll() is None:
            stop_process(extra_proc)
        ecu_err = stop_process(ecu_proc)
        if plant_proc is not None and plant_proc.poll() is None:
            stop_process(plant_proc)
        recorder.stop()
    dtcs, resmon, frames = judge_record(record, db, scale, scenario.duration_s)
    ecu_json = json.loads(ecu_report.read_text()) if ecu_report.exists() else {}
    res = HilResult(dtcs, resmon, ecu_json.get("frames", {}), int(ecu_json.get("ticks", 0)), time.perf_counter() - started, len(frames))
    res.processes = {
        "recorder": recorder.tool or "python-can (in the bench process)",
        "record": str(record),
        "plant": plant_err.splitlines()[-4:] if plant_err else [],
        "ecu": {k: ecu_json.get(k) for k in ("ticks", "overruns", "late_ticks", "max_late_s", "sent", "send_errors", "timestamps")},
        # the ECU's own view: DTC changes at the ECU time of the tick that made them (the
        # record shows them later by the transmit latency, half a step plus computing)
        "ecu_detections": ecu_json.get("detections"),
        "ecu_stderr": ecu_err.splitlines()[-2:] if ecu_err else [],
        "extra_traffic": args.extra_traffic,
    }
    return res


def compare_reference(bus: list[dict], virtual: list[dict], tolerance_s: float) -> dict:
    """The bus run's detections against the virtual-bus run of the same scenario: the same
    DTCs in the same order, each confirmed within ``tolerance_s`` of the virtual one."""
    same = [d["dtc"] for d in bus] == [d["dtc"] for d in virtual]
    pairs = []
    for b, v in zip(bus, virtual):
        delta = b["detected_s"] - v["detected_s"]
        pairs.append({"dtc": b["dtc"], "component": b["component"], "bus_s": b["detected_s"],
                      "virtual_s": v["detected_s"], "delta_s": round(delta, 6)})
    ok = same and all(abs(pr["delta_s"]) <= tolerance_s for pr in pairs)
    return {"same_dtcs": same, "virtual_dtcs": [d["dtc"] for d in virtual], "pairs": pairs, "tolerance_s": tolerance_s, "ok": ok}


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
    from ecu_fdi.contract.cli import guarded

    return guarded(_main, build_parser().parse_args(argv), "fdi-hil")


def _main(args) -> int:
    from plant_sim.scenario import load_scenario

    from ecu_fdi.core.calibration import load_calibration

    if args.time_scale <= 0:
        raise FdiError(f"--time-scale: expected a positive number, got {args.time_scale}")
    if args.interface == "virtual" and (args.extra_traffic or args.reference):
        raise FdiError("--extra-traffic and --reference: expected a real bus (--interface socketcan ...), got the virtual one")
    if not args.ref_tolerance > 0:
        raise FdiError(f"--ref-tolerance: expected a positive number of seconds, got {args.ref_tolerance}")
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
        bar = None
        progress = None
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=scenario.duration_s, unit=" sim-s", file=sys.stderr, desc=f"{scenario.name} on {args.interface}:{args.channel}",
                       leave=False, bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
            progress = bar.update
        try:
            res = run_processes(path, scenario, args, progress=progress)
        finally:
            if bar is not None:
                bar.close()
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
    if args.reference and args.interface != "virtual":
        ref = run_virtual(scenario, cal=cal, noise=args.noise, seed=args.seed, channel=f"fdi-hil-reference-{os.getpid()}")
        report["reference"] = compare_reference(detections, ref.dtcs.detections(), args.ref_tolerance)
        ok = ok and report["reference"]["ok"]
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
        print(f"  ECU frames: {fr.get('received')} accepted, rejected {fr.get('rejected')}, unknown {fr.get('unknown')}")
    if res.processes:
        pr = res.processes
        print(f"  record: {pr['record']} by {pr['recorder']}; ECU {pr['ecu']}")
    if "reference" in report:
        ref = report["reference"]
        for pair in ref["pairs"]:
            print(f"  vs virtual bus: {pair['dtc']} {pair['bus_s']:.4f} s here, {pair['virtual_s']:.4f} s there (delta {pair['delta_s'] * 1e3:+.1f} ms)")
        if not ref["same_dtcs"]:
            print(f"  vs virtual bus: different DTCs there: {ref['virtual_dtcs']}")
        print(f"  vs virtual bus: {'ok' if ref['ok'] else 'FAIL'} (tolerance {ref['tolerance_s'] * 1e3:g} ms)")
    print("verdict: PASS" if ok else "verdict: FAIL")
    if args.report:
        try:
            Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
        except OSError as exc:
            raise FdiError(f"{args.report}: cannot write report: {exc.strerror}") from None
    if args.plot:
        from ecu_fdi.shell.plot import plot_residuals

        plot_residuals(args.plot, res.residuals, res.dtcs, injected, title=f"{scenario.name} ({args.interface}, noise {noise}, seed {seed})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
