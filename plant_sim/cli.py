"""``plant-sim``: run a scenario on a CAN bus, or check a scenario file.

The command is a thin shell (``docs/architecture.md#thin-shells``) around
:class:`plant_sim.runner.PlantSession`:
it owns the bus, the clock and the output files. ``can.Message`` appears only here, at
the edge (``ecu_fdi.contract.frame.to_message`` / ``from_message``).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import sys
import time

import can

from ecu_fdi.contract.bus import open_bus
from ecu_fdi.contract.cli import add_version, guarded, require_extra
from ecu_fdi.contract.errors import BusError, TraceError
from ecu_fdi.contract.frame import from_message, to_message
from ecu_fdi.contract.logio import CandumpWriter
from plant_sim.scenario import DEFAULT_SIGMA, load_scenario

EXIT_OK, EXIT_ERROR, EXIT_INTERRUPTED = 0, 2, 130

#: Epoch time of simulated t = 0 in --log files (2026-01-01 00:00:00 UTC): a fixed real date,
#: so runs stay byte-identical and tools that expect wall-clock stamps (can-utils log2asc)
#: convert them exactly. Readers of our logs take times relative to the first frame.
LOG_START = 1_767_225_600.0


def stamped(frame, start: float):
    """``frame`` with its simulated time moved to the log's epoch start."""
    return dataclasses.replace(frame, timestamp=start + frame.timestamp)


DESCRIPTION = """\
Simulate the 14-DoF vehicle of a scenario file and emit its sensor frames (dbc/fdi_vehicle.dbc:
corner modules, body motion unit, powertrain/steering; AUTOSAR-style counter + CRC) on a CAN
bus, paced in real time. Bench fault commands (HIL_FaultInject, HIL_SensorFaultInject) read from the bus are applied
while running.

A scenario is a TOML file:
  name = "paper-fig16"
  duration_s = 25.0
  seed = 7                                  # sensor-noise seed
  vehicle = "default"                       # "default" | "bmw320i" | path to a vehicle TOML
  [inputs]
  motor_torque_nm = [95.0, 95.0, 0.0, 0.0]  # N m, wheels FL FR RL RR
  steering = { t_s = [0, 6, 7.5, 9], delta_rad = [0, 0, 0.04, 0] }   # piecewise linear
  # or: speed_profile = { t_s = [0, 5, 8], mps = [0, 15, 0] }   # target speed, driver model
  road = [ { kind = "sine", amplitude_mps = 1.0, omega_radps = 20.0 },  # vertical road speed in time
           { kind = "zero" }, { kind = "zero" },
           { kind = "iso8608", class = "C", seed = 1 } ]             # a track over distance
  [[payload]]                               # optional loads: kg, CoM in the unloaded body frame
  mass_kg = 80.0
  x_m = -0.3
  y_m = 0.35
  z_m = 0.0
  [[faults]]
  component = "Ks1"                         # Ks1..Ks4, Bs1..Bs4
  change = -0.05                            # relative change of the nominal value
  start_s = 5.0
  end_s = 11.5
  [sensors]
  noise = "default"                         # "default" | "none"; also sigma = {...}, bias = {...}
The full schema is in the docstring of plant_sim/scenario.py; scenarios/ has examples.
"""

EPILOG = """\
examples:
  plant-sim check scenarios/paper_fig16.toml
  plant-sim run scenarios/paper_fig16.toml                       # virtual bus, real time
  plant-sim run scenarios/paper_fig16.toml --no-realtime --log fig16.log --truth fig16.npz
  plant-sim run scenarios/nominal.toml --interface socketcan --channel vcan0
  cantools decode dbc/fdi_vehicle.dbc < fig16.log                 # read the log back

python-can's virtual interface connects buses of one process only (fdi-hil runs
plant, ECU and bench in one process on it); to reach other processes use socketcan (vcan0).

exit status: 0 done, 2 error (bad scenario, bus that cannot be opened, unwritable output),
130 interrupted (Ctrl-C; the bus is shut down and the log and truth files are written).
"""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="plant-sim", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run",
        help="simulate a scenario and emit its frames on a CAN bus",
        description="Simulate SCENARIO and emit its sensor frames on a CAN bus.\n\n" + DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    run.add_argument(
        "--interface", "-i", default="virtual", help="python-can interface (default: virtual; e.g. socketcan)"
    )
    run.add_argument("--channel", "-c", default="vcan0", help="bus channel (default: vcan0)")
    run.add_argument(
        "--log",
        metavar="OUT.log",
        help="write every frame as a candump -L log, stamped in simulated time from --log-start",
    )
    run.add_argument(
        "--log-start",
        type=float,
        default=LOG_START,
        metavar="EPOCH",
        help=f"epoch time (s) of simulated t = 0 in the log (default {LOG_START:.0f}: 2026-01-01 00:00:00 UTC)",
    )
    run.add_argument(
        "--truth", metavar="OUT", help="write the ground truth (.npz: states, inputs, exact outputs, faults)"
    )
    run.add_argument(
        "--no-realtime",
        action="store_true",
        help="run as fast as possible (progress bar on stderr) instead of real-time pacing",
    )
    run.add_argument(
        "--time-scale",
        type=_positive_float,
        default=1.0,
        metavar="X",
        help="wall seconds per simulated second when paced (X > 1 runs slower; default 1)",
    )
    run.add_argument("--seed", type=_seed, help="sensor-noise seed (overrides the scenario's)")
    run.add_argument("--noise", choices=("default", "none"), help="sensor noise (overrides the scenario's)")
    run.add_argument("--debug", action="store_true", help="show tracebacks of errors")

    check = sub.add_parser(
        "check",
        help="validate a scenario file and summarise it",
        description="Validate SCENARIO (and its vehicle) and print a summary.",
    )
    check.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    check.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    return parser


# =========================================================================================
# run
# =========================================================================================
def _check_writable(path: str, what: str) -> None:
    """Fail now, not after a long run, if ``path`` cannot be written."""
    try:
        with open(path, "wb"):
            pass
    except OSError as exc:
        raise TraceError(f"{path}: cannot write {what}: {exc.strerror}") from None


class _Pacer:
    """Absolute deadlines t_wall0 + t_sim * scale (no drift); counts overruns.

    A sample overruns when its frames are ready later than one sample period after its
    deadline, i.e. when the next deadline has already passed.
    """

    def __init__(self, scale: float, period: float) -> None:
        self.scale = scale
        self.late_limit = period * scale
        self.t0 = time.perf_counter()
        self.overruns = 0
        self.max_late = 0.0

    def wait(self, t_sim: float) -> None:
        deadline = self.t0 + t_sim * self.scale
        now = time.perf_counter()
        if now < deadline:
            time.sleep(deadline - now)
            return
        late = now - deadline
        self.max_late = max(self.max_late, late)
        if late > self.late_limit:
            self.overruns += 1


def _run(args: argparse.Namespace) -> int:
    require_extra("plant-sim", "plant", "numba", "tqdm")
    from plant_sim.runner import PlantSession

    scenario = load_scenario(args.scenario)
    session = PlantSession(scenario, noise=args.noise, seed=args.seed, record_truth=args.truth is not None)
    if args.truth:
        _check_writable(args.truth, "truth file")
    writer = CandumpWriter(args.log, channel=args.channel) if args.log else None
    bus = None
    progress = None
    interrupted = False
    pacer = None
    wall0 = time.perf_counter()
    try:
        bus = open_bus(args.interface, args.channel)
        if args.no_realtime:
            from tqdm import tqdm

            progress = tqdm(
                total=session.n_samples,
                unit="sample",
                file=sys.stderr,
                dynamic_ncols=True,
                desc=f"plant-sim {scenario.name}",
                mininterval=0.2,
            )
        pending = 0
        # the first sample (t = 0) also loads the compiled plant: compute it before the clock starts
        frames = session.advance()
        if not args.no_realtime:
            # keep full garbage collections from scanning the long-lived setup mid-run
            gc.collect()
            gc.freeze()
            pacer = _Pacer(args.time_scale, session.sample_period)
        while True:
            for frame in frames:
                try:
                    bus.send(to_message(frame))
                except (can.CanError, OSError) as exc:
                    raise BusError(
                        f"CAN interface {args.interface!r} channel {args.channel!r}: "
                        f"cannot send frame 0x{frame.arbitration_id:X}: {exc}"
                    ) from None
                if writer is not None:
                    writer.write(stamped(frame, args.log_start))
            # bench commands that arrived meanwhile take effect now (non-blocking read)
            while (msg := bus.recv(timeout=0)) is not None:
                frame = dataclasses.replace(from_message(msg), timestamp=session.t)
                session.handle_frame(frame)
                if writer is not None:
                    writer.write(stamped(frame, args.log_start))
            if progress is not None:
                pending += 1
                if pending >= 100:
                    progress.update(pending)
                    pending = 0
            if session.done:
                break
            frames = session.advance()
            if pacer is not None:
                pacer.wait(session.t)
        if progress is not None:
            progress.update(pending)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if progress is not None:
            progress.close()
        if bus is not None:
            bus.shutdown()
        if writer is not None:
            writer.close()
    wall = time.perf_counter() - wall0
    truth_note = ""
    if args.truth and session.k >= 0:
        truth = session.truth()
        truth.save(args.truth)
        truth_note = f"truth: {args.truth} ({len(truth)} samples)"
    _report(session, args, wall, pacer, writer, truth_note, interrupted)
    return EXIT_INTERRUPTED if interrupted else EXIT_OK


def _report(session, args, wall: float, pacer, writer, truth_note: str, interrupted: bool) -> None:
    stats = session.stats()
    t_sim = session.t if session.k >= 0 else 0.0
    factor = t_sim / wall if wall > 0 else float("inf")
    head = "interrupted at" if interrupted else "done:"
    print(
        f"plant-sim: {head} t = {t_sim:.3f} s of {session.scenario.duration_s:g} s "
        f"(scenario {session.scenario.name!r}, {wall:.2f} s wall, {factor:.1f}x real time)"
    )
    per = ", ".join(f"{name} {n}" for name, n in stats["frames"].items())
    print(f"frames sent: {stats['frames_total']} on {args.interface}:{args.channel} ({per})")
    if pacer is not None:
        print(
            f"deadline overruns: {pacer.overruns} (late by more than one {session.sample_period * 1e3:g} ms "
            f"sample period; max lateness {pacer.max_late * 1e3:.2f} ms)"
        )
    else:
        print("deadline overruns: n/a (--no-realtime)")
    print(f"bench commands: {stats['bench_applied']} applied, {stats['bench_rejected']} rejected")
    if stats["sensor_bench_applied"] or stats["sensor_bench_rejected"]:
        print(
            f"bench sensor-fault commands: {stats['sensor_bench_applied']} applied, "
            f"{stats['sensor_bench_rejected']} rejected"
        )
    if writer is not None:
        print(f"log: {writer.path} ({writer.count} frames)")
    if truth_note:
        print(truth_note)


# =========================================================================================
# check
# =========================================================================================
def _check(args: argparse.Namespace) -> int:
    require_extra("plant-sim", "plant", "numba")
    from plant_sim.runner import PlantSession

    scenario = load_scenario(args.scenario)
    session = PlantSession(scenario)  # builds the sensor model and the inputs: validates against the DBC too
    v = session.vehicle
    inputs = scenario.inputs
    print(f"{args.scenario}: OK")
    print(f"  name: {scenario.name}" + (f" ({scenario.description})" if scenario.description else ""))
    print(
        f"  duration: {scenario.duration_s:g} s, step {scenario.step_s * 1e3:g} ms (RK4), "
        f"sensor grid {session.sample_period * 1e3:g} ms, {session.n_samples} samples"
    )
    print(
        f"  vehicle: {scenario.vehicle} -> {v.name or scenario.vehicle_ref()}: m {v.m:g} kg, a/b {v.a:g}/{v.b:g} m, "
        f"Ks {list(v.Ks)} N/m, Bs {list(v.Bs)} N s/m"
    )
    tp = inputs.torque_profile
    for q in scenario.payload:
        print(f"  payload: {q.mass_kg:g} kg at ({q.x_m:g}, {q.y_m:g}, {q.z_m:g}) m (unloaded body frame)")
    if scenario.payload:
        print(f"  loaded: m {session.vehicle.m:g} kg, a/b {session.vehicle.a:.3f}/{session.vehicle.b:.3f} m, "
              f"h {session.vehicle.h:.3f} m")  # fmt: skip
    if inputs.speed_profile is not None:
        vp = inputs.speed_profile
        print(f"  driver model: target speed, {len(vp.t_s)} breakpoints, max {max(vp.mps):g} m/s")
    elif len(tp.t_s) == 1:
        print(f"  motor torque: {list(tp.nm[0])} N m (constant)")
    else:
        print(f"  motor torque: piecewise linear, {len(tp.t_s)} breakpoints over {tp.t_s[0]:g}..{tp.t_s[-1]:g} s")
    sp = inputs.steering_profile
    print(
        f"  steering: piecewise linear, {len(sp.t_s)} breakpoints, max |delta| {max(abs(d) for d in sp.delta_rad):g} "
        "rad"
    )
    for corner, road in zip(("FL", "FR", "RL", "RR"), inputs.road, strict=True):
        if road.kind == "sine":
            height = road.amplitude_mps / road.omega_radps
            desc = f"sine {road.amplitude_mps:g} m/s at {road.omega_radps:g} rad/s (height amplitude {height:.4g} m)"
        elif road.kind == "iso8608":
            desc = f"ISO 8608 class {road.road_class} over distance, seed {road.seed}"
        else:
            desc = "flat"
        print(f"  road {corner}: {desc}")
    if scenario.faults:
        for fault in sorted(scenario.faults, key=lambda f: f.start_s):
            print(f"  fault: {fault.component} {fault.change * 100:+g} % during {fault.start_s:g}..{fault.end_s:g} s")
    else:
        print("  faults: none")
    sens = scenario.sensors
    overrides = {k: s for k, s in sens.sigma.items() if DEFAULT_SIGMA.get(k) != s}
    print(
        f"  sensors: noise {sens.noise}, seed {scenario.seed}"
        + (f", sigma overrides {overrides}" if overrides else "")
        + (f", bias {sens.bias}" if sens.bias else "")
    )
    print(
        "  frames: "
        + ", ".join(f"{p.name} every {p.divisor * session.sample_period * 1e3:g} ms" for p in session.sensors.messages)
    )
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    add_version(parser)
    args = parser.parse_args(argv)
    return guarded(_run if args.command == "run" else _check, args, "plant-sim")


if __name__ == "__main__":
    sys.exit(main())
