"""``fdi-hil``: plant and diagnoser together, judged from the bus like a test bench.

Two ways to run, one verdict (``docs/architecture.md``, "The bench"):

* ``--interface virtual`` (default): the plant, the ECU and the bench in one process on
  python-can's virtual bus, in simulated time, as fast as it goes (``inprocess``). The
  plant is the scenario's simulator, or a recorded drive (``--trace``, with a truth file
  in place of the scenario: ``plant.TracePlayer``).
* any other interface (``socketcan`` on ``vcan0`` ...): the plant and the ECU as separate
  processes in real time, recorded by a third (``processes``).

The verdict comes only from the ECU's FDI_DTC frames as seen on the bus, never from the
ECU's internal state; ``checks`` compares it with what was injected.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path

from ecu_fdi.contract.cli import add_version, guarded, require_extra
from ecu_fdi.contract.errors import FdiError
from plant_sim.bench.checks import checks, compare_reference

EPILOG = """\
examples:
  fdi-hil scenarios/paper_fig16.toml --report report.json --plot fig16.png
  fdi-hil truth.toml --trace drive.log                # judge a recorded drive against its truth file
  fdi-hil scenarios/paper_fig17.toml --noise none
  fdi-hil scenarios/single/ks1.toml --monitor        # watch it live (ecu-fdi monitor's view), in real time
  fdi-hil scenarios/nominal.toml --seed 3
  fdi-hil scenarios/paper_fig16.toml --interface socketcan --channel vcan0 --log bus.log --reference
  fdi-hil scenarios/nominal.toml --interface socketcan --extra-traffic 'cangen vcan0 -g 5' --time-scale 2

On a real bus the plant and the ECU are separate processes and `candump -L` records the
bus (--log keeps the record); `ecu-fdi replay bus.log --time-scale X` replays it.

--monitor shows the bench's bus live in the terminal, as `ecu-fdi monitor` shows a real
one, and paces the in-process run to real time (--time-scale X: X times slower, 0.5 twice
as fast); times and rates on the screen are simulated. Ctrl-C stops the run (exit 130).

The report's "checks" compare each injected fault with the detections: the right
component confirmed within --max-latency s of onset, testFailed cleared within
--max-clear s after the window, the estimate within --max-est-error, and no DTC for
anything that was not injected. Exit code 0 when all checks pass, 1 otherwise, 2 on
bad input.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fdi-hil",
        description=(
            "Run the plant simulator and the FDI ECU together on a CAN bus and judge the ECU from its DTC frames."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "scenario",
        metavar="SCENARIO",
        help="scenario TOML (see scenarios/); with --trace, the drive's truth TOML "
        "(name and [[faults]] as in a scenario, times from the trace's first frame)",
    )
    p.add_argument(
        "--trace",
        metavar="DRIVE.log",
        help="virtual interface: play this recorded drive (any trace format) "
        "instead of simulating; SCENARIO is then its truth file",
    )
    p.add_argument("--interface", default="virtual", help="python-can interface (default: virtual, in one process)")
    p.add_argument("--channel", default="vcan0", help="channel (default: vcan0)")
    p.add_argument(
        "--report", metavar="REPORT.json", help="write injected faults, detections, checks and frame counts as JSON"
    )
    p.add_argument("--plot", metavar="PNG", help="plot residuals with thresholds and fault windows (needs matplotlib)")
    p.add_argument("--log", metavar="OUT.log", help="record every bus frame as a candump -L log")
    p.add_argument("--noise", choices=("default", "none"), help="override the scenario's sensor noise")
    p.add_argument("--seed", type=int, help="override the scenario's noise seed")
    p.add_argument("--calibration", metavar="CAL.toml", help="diagnoser calibration")
    p.add_argument(
        "--bench-faults",
        action="store_true",
        help="inject the scenario's faults from the bench over the bus (HIL_FaultInject) instead of inside the plant",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        metavar="X",
        help="non-virtual interfaces, and the virtual one with --monitor: run X times slower than real time "
        "(default 1)",
    )
    p.add_argument(
        "--monitor",
        action="store_true",
        help="virtual interface: watch the run live in the terminal (the view of `ecu-fdi monitor`), paced to "
        "real time or --time-scale",
    )
    p.add_argument(
        "--extra-traffic",
        metavar="CMD",
        help="non-virtual interfaces: also run CMD beside the plant, e.g. 'cangen vcan0 -g 5' (bus sharing)",
    )
    p.add_argument(
        "--reference",
        action="store_true",
        help="non-virtual interfaces: also run the scenario on the virtual bus and check that the detections match",
    )
    p.add_argument(
        "--ref-tolerance",
        type=float,
        default=0.015,
        metavar="S",
        help="check with --reference: |detection time on the bus - on the virtual bus| (default 0.015)",
    )
    p.add_argument(
        "--max-latency",
        type=float,
        default=1.0,
        metavar="S",
        help="check: confirmation latency after onset (default 1.0)",
    )
    p.add_argument(
        "--max-clear",
        type=float,
        default=1.5,
        metavar="S",
        help="check: testFailed cleared after the window (default 1.5)",
    )
    p.add_argument(
        "--max-est-error",
        type=float,
        default=0.03,
        metavar="X",
        help="check: |estimated - injected| change (default 0.03)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    add_version(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return guarded(_main, build_parser().parse_args(argv), "fdi-hil")


@contextmanager
def watched(args, name: str):
    """With ``--monitor``: the monitor's view of the bench's bus, the run paced at ``--time-scale``;
    yields the hooks of :func:`~plant_sim.bench.inprocess.run_plant` (none without it)."""
    if not args.monitor:
        yield {}
        return
    from ecu_fdi.contract.dbc import default_database
    from ecu_fdi.shell.monitor import PacedView

    pace = "real time" if args.time_scale == 1 else f"1 simulated s per {args.time_scale:g} s"
    with PacedView(default_database(), time_scale=args.time_scale, source=f"fdi-hil {name}, {pace}") as view:
        yield {"on_frame": view.on_frame, "at": view.at}


@contextmanager
def sim_progress(total_s: float, desc: str, quiet: bool):
    """A progress bar in simulated seconds on stderr (none with ``quiet``); yields its update."""
    if quiet:
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(
        total=total_s,
        unit=" sim-s",
        file=sys.stderr,
        desc=desc,
        leave=False,
        bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]",
    )
    try:
        yield bar.update
    finally:
        bar.close()


def _main(args) -> int:
    require_extra("fdi-hil", "bench", "numba", "tqdm")
    from ecu_fdi.core.calibration import load_calibration
    from plant_sim.scenario import load_scenario

    if args.time_scale <= 0:
        raise FdiError(f"--time-scale: expected a positive number, got {args.time_scale}")
    if args.interface == "virtual" and (args.extra_traffic or args.reference):
        raise FdiError(
            "--extra-traffic and --reference: expected a real bus (--interface socketcan ...), got the virtual one"
        )
    if args.monitor and args.interface != "virtual":
        raise FdiError(
            "--monitor: expected the virtual interface (the bench in one process); on a real bus, watch it "
            f"with 'ecu-fdi monitor --interface {args.interface} --channel {args.channel}'"
        )
    if not args.ref_tolerance > 0:
        raise FdiError(f"--ref-tolerance: expected a positive number of seconds, got {args.ref_tolerance}")
    path = Path(args.scenario)
    cal = load_calibration(args.calibration)
    if args.trace is not None:
        from plant_sim.bench.plant import load_truth

        scenario = load_truth(path)  # a truth file: name and faults
        duration, noise, seed = 0.0, "recorded", None
    else:
        scenario = load_scenario(path)
        duration = scenario.duration_s
        noise = args.noise or scenario.sensors.noise
        seed = args.seed if args.seed is not None else scenario.seed
    name = scenario.name
    injected = [
        {"component": f.component, "change": f.change, "start_s": f.start_s, "end_s": f.end_s} for f in scenario.faults
    ]
    if args.trace is not None:
        if args.interface != "virtual":
            raise FdiError(
                "--trace: expected the virtual interface (a recorded drive is played in one process), "
                f"got {args.interface!r}"
            )
        if args.bench_faults or args.noise or args.seed is not None:
            raise FdiError("--trace: a recorded drive takes no --bench-faults, --noise or --seed")
        from plant_sim.bench.inprocess import run_plant
        from plant_sim.bench.plant import TracePlayer

        plant = TracePlayer(args.trace)  # the reader says what is wrong with the trace
        with sim_progress(duration, f"{name} (recorded)", True) as progress, watched(args, name) as hooks:
            res = run_plant(plant, cal=cal, channel=args.channel, log=args.log, progress=progress, **hooks)
        duration = plant.t
    elif args.interface == "virtual":
        from plant_sim.bench.inprocess import run_virtual

        with sim_progress(duration, name, args.quiet or args.monitor) as progress, watched(args, name) as hooks:
            res = run_virtual(
                scenario,
                cal=cal,
                noise=args.noise,
                seed=args.seed,
                channel=args.channel,
                bench_faults=args.bench_faults,
                log=args.log,
                progress=progress,
                **hooks,
            )
    else:
        if args.bench_faults:
            raise FdiError(
                "--bench-faults: only with --interface virtual for now (the separate-process plant reads "
                "HIL_FaultInject frames itself; send them with cansend)"
            )
        from plant_sim.bench.processes import run_processes

        with sim_progress(duration, f"{name} on {args.interface}:{args.channel}", args.quiet) as progress:
            res = run_processes(path, scenario, args, progress=progress)
    detections = res.dtcs.detections()
    other = res.dtcs.other_dtcs()
    report = {
        "scenario": name,
        "interface": args.interface,
        "duration_s": duration,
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
        from plant_sim.bench.inprocess import run_virtual

        ref = run_virtual(
            scenario, cal=cal, noise=args.noise, seed=args.seed, channel=f"fdi-hil-reference-{os.getpid()}"
        )
        report["reference"] = compare_reference(detections, ref.dtcs.detections(), args.ref_tolerance)
        ok = ok and report["reference"]["ok"]
    print(
        f"{name}: {args.interface}, noise {noise}, seed {seed}, {duration:g} s "
        f"{'played' if args.trace else 'simulated'} in {res.wall_s:.1f} s"
    )
    for line in res.dtcs.timeline_lines():
        print("  " + line)
    for c in report["checks"][:-1]:
        if c["detected"]:
            print(
                f"  {c['component']} @ {c['start_s']:g} s: detected after {c['latency_s']:.3f} s, cleared "
                f"{c['clear_after_s']} s after the window, estimate error {c['estimate_error']}  "
                f"{'ok' if c['ok'] else 'FAIL'}"
            )
        else:
            print(f"  {c['component']} @ {c['start_s']:g} s: NOT detected  FAIL")
    unexpected = report["checks"][-1]["unexpected_dtcs"]
    print(
        f"  unexpected DTCs: {len(unexpected)}"
        + ("" if not unexpected else "  " + ", ".join(d["dtc"] for d in unexpected))
    )
    fr = res.frames
    if fr:
        print(
            f"  ECU frames: {fr.get('received')} accepted, rejected {fr.get('rejected')}, unknown {fr.get('unknown')}"
        )
    if res.processes:
        pr = res.processes
        print(f"  record: {pr['record']} by {pr['recorder']}; ECU {pr['ecu']}")
    if "reference" in report:
        ref = report["reference"]
        for pair in ref["pairs"]:
            print(
                f"  vs virtual bus: {pair['dtc']} {pair['bus_s']:.4f} s here, {pair['virtual_s']:.4f} s there (delta "
                f"{pair['delta_s'] * 1e3:+.1f} ms)"
            )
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

        plot_residuals(
            args.plot, res.residuals, res.dtcs, injected, title=f"{name} ({args.interface}, noise {noise}, seed {seed})"
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
