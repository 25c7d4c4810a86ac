"""``ecu-fdi``: the diagnoser's command line (one module per job: replay, live run, DTC table).

Exit codes: 0 success, 2 bad input or environment (``error: ...`` on stderr, no traceback
unless ``--debug``), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ecu_fdi.contract.cli import add_version, guarded
from ecu_fdi.contract.errors import FdiError

EPILOG_REPLAY = """\
examples:
  ecu-fdi replay run.log                       # DTC timeline on stdout
  ecu-fdi replay run.log --out ecu.log --report report.json --plot residuals.png
  ecu-fdi replay capture.asc --skip-bad        # any python-can format, by suffix

The trace's timestamps drive the core (no wall clock): two runs give byte-identical
--out logs. A malformed line stops with 'error: TRACE:LINE: ...' (exit 2) unless
--skip-bad is given, which counts and reports such lines instead.
"""

EPILOG_RUN = """\
examples:
  ecu-fdi run                                  # python-can virtual bus 'vcan0' (in-process only)
  ecu-fdi run --interface socketcan --channel vcan0
  ecu-fdi run --interface socketcan --channel can0 --duration 60

Runs the core at the calibration's fixed rate (default 200 Hz) on a monotonic clock with
absolute deadlines, counts overruns (reported in FDI_Status and as DTC U3000-48) and
stops cleanly on SIGINT/SIGTERM. On socketcan, frames are timed by the kernel's receive
stamps, the ones `candump -L` records: `ecu-fdi replay REC.log --time-scale X` of such a
record runs the core on the same inputs (bit for bit, unless a tick overran).
"""


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", metavar="CAL.toml", help="diagnoser calibration (default: the shipped one for the default vehicle)")
    p.add_argument("--dbc", metavar="FILE.dbc", help="bus contract (default: dbc/fdi_vehicle.dbc)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ecu-fdi",
        description="Suspension fault detection and isolation ECU (Diagnostic Bond Graph residuals, "
        "Kalman derivatives, DTCs on CAN).",
    )
    add_version(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("replay", help="run the diagnoser offline over a recorded trace", epilog=EPILOG_REPLAY, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace", metavar="TRACE", help="candump -L log (.log) or any python-can format by suffix (.asc .blf .trc .csv .mf4 ...)")
    p.add_argument("--out", metavar="OUT.log", help="write the frames the ECU would have sent, as a candump -L log")
    p.add_argument("--report", metavar="REPORT.json", help="write detections and frame counts as JSON")
    p.add_argument("--plot", metavar="PNG", help="plot residuals and thresholds (needs matplotlib)")
    p.add_argument("--skip-bad", action="store_true", help="count and report malformed lines instead of stopping")
    p.add_argument("--time-scale", type=float, metavar="X",
                   help="the trace was recorded X times slower than real time (a live run with --time-scale X): "
                        "ECU time = (t - first timestamp) / X, as the live ECU computed it")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no timeline")
    p.add_argument("-v", "--verbose", action="store_true", help="timeline of every status-bit change (also the test-completed bits)")
    _common(p)

    p = sub.add_parser("run", help="run the live ECU on a CAN bus", epilog=EPILOG_RUN, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--interface", default="virtual", help="python-can interface (default: virtual)")
    p.add_argument("--channel", default="vcan0", help="channel (default: vcan0)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of ECU time (default: run until SIGINT/SIGTERM)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X", help="run X times slower than real time (for slow machines; default 1)")
    p.add_argument("--report", metavar="REPORT.json", help="write detections and frame counts as JSON at the end")
    p.add_argument("--start-on-traffic", action="store_true", help="start the fixed-rate schedule at the first received frame (bench use: the sensors boot after the ECU)")
    p.add_argument("--timestamps", choices=("auto", "bus", "arrival"), default="auto",
                   help="frame time: the bus's receive timestamp (SocketCAN: the kernel's, as candump records it) "
                        "or the arrival in this process; auto = bus on socketcan, arrival otherwise")
    _common(p)

    p = sub.add_parser("dtcs", help="print the DTC table")
    p.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    return parser


def _load(args: argparse.Namespace):
    from ecu_fdi.core.calibration import load_calibration
    from ecu_fdi.contract.dbc import default_database, load_database

    cal = load_calibration(args.calibration)
    db = load_database(args.dbc) if args.dbc else default_database()
    return cal, db


def cmd_replay(args: argparse.Namespace) -> int:
    from ecu_fdi.core.ecu import Ecu
    from ecu_fdi.contract.errors import TraceError
    from ecu_fdi.contract.logio import BadLine, CandumpWriter, read_trace
    from ecu_fdi.shell.replay import replay

    if args.time_scale is not None and not args.time_scale > 0:
        raise FdiError(f"--time-scale: expected a positive number, got {args.time_scale}")
    cal, db = _load(args)
    ecu = Ecu(cal, db)
    trace = Path(args.trace)
    if not trace.is_file():
        raise TraceError(f"{trace}: no such trace file")
    bad: list[BadLine] = []
    frames = read_trace(trace, skip_bad=args.skip_bad, bad=bad)
    progress = None
    bar = None
    if not args.quiet and sys.stderr.isatty() or (not args.quiet and trace.stat().st_size > 2_000_000):
        from ecu_fdi.shell.progress import frame_progress

        bar = frame_progress(f"replay {trace.name}")
        progress = bar.update
    started = time.perf_counter()
    try:
        res = replay(frames, ecu, keep_frames=bool(args.out), progress=progress, time_scale=args.time_scale)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    if args.out:
        with CandumpWriter(args.out) as w:
            for f in res.out_frames:
                w.write(f)
    report = {
        "trace": str(trace),
        "interface": "replay",
        "duration_s": None if res.t_first is None else round(res.t_last - res.t_first, 6),
        "detections": res.dtcs.detections(),
        "other_dtcs": res.dtcs.other_dtcs(),
        "frames": ecu.receiver.report(),
        "bad_lines": [{"line": b.lineno, "reason": b.reason} for b in bad],
        "ticks": res.ticks,
    }
    if not args.quiet:
        lines = res.dtcs.timeline_lines(every_change=args.verbose)
        print(f"DTC timeline ({len(lines)} changes):" if lines else "DTC timeline: no DTC failed")
        for line in lines:
            print("  " + line)
        fr = report["frames"]
        print(f"frames: {res.frames_in} read, {fr['received']} accepted, rejected {fr['rejected']}, ignored {fr.get('unknown', 0)} unknown / {fr.get('not_consumed', 0)} not consumed / {fr.get('own', 0)} the ECU's own")
        if bad:
            print(f"skipped {len(bad)} malformed line(s), first at line {bad[0].lineno}: {bad[0].reason}")
        print(f"{res.ticks} ticks in {wall:.2f} s ({res.frames_in / wall if wall > 0 else 0:,.0f} frames/s)")
    if args.report:
        _write_json(args.report, report)
    if args.plot:
        from ecu_fdi.shell.plot import plot_residuals

        plot_residuals(args.plot, res.residuals, res.dtcs, title=f"replay of {trace.name}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from ecu_fdi.contract.bus import open_bus
    from ecu_fdi.core.ecu import Ecu

    if args.time_scale <= 0:
        raise FdiError(f"--time-scale: expected a positive number, got {args.time_scale}")
    cal, db = _load(args)
    ecu = Ecu(cal, db)
    stamps = args.timestamps if args.timestamps != "auto" else ("bus" if args.interface == "socketcan" else "arrival")
    bus = open_bus(args.interface, args.channel)
    try:
        return _run_live(args, cal, db, ecu, bus, stamps)
    finally:
        bus.shutdown()  # this command opened the bus, so it closes it (after the loop's Notifier stopped)


def _run_live(args: argparse.Namespace, cal, db, ecu, bus, stamps: str) -> int:
    from ecu_fdi.shell.live import LiveEcu
    from ecu_fdi.shell.verdict import DtcMonitor

    live = LiveEcu(bus, ecu, time_scale=args.time_scale, stamps=stamps)
    live.install_signal_handlers()
    dtcs = DtcMonitor(db)

    def watch(out):
        for f in out.frames:
            n = len(dtcs.main_timeline)
            dtcs.on_frame(f)
            if len(dtcs.main_timeline) > n:  # a main status change: print it as it happens
                print("  " + dtcs.timeline_lines()[-1], flush=True)

    print(f"ecu-fdi: running on {args.interface}:{args.channel} at {cal.ecu.rate_hz:g} Hz (Ctrl-C stops)", file=sys.stderr, flush=True)
    live.run(duration_s=args.duration, on_tick=watch, start_on_traffic=args.start_on_traffic)
    fr = ecu.receiver.report()
    print(f"ticks {live.ticks}, overruns {live.overruns} (late but caught up {live.late_ticks}, worst {live.max_late_s * 1e3:.1f} ms), frames sent {live.sent} (send errors {live.send_errors}), received {fr['received']}, rejected {fr['rejected']}", file=sys.stderr)
    if args.report:
        _write_json(args.report, {"interface": args.interface, "detections": dtcs.detections(), "other_dtcs": dtcs.other_dtcs(), "frames": fr, "ticks": live.ticks, "overruns": live.overruns,
                                  "late_ticks": live.late_ticks, "max_late_s": round(live.max_late_s, 6),
                                  "sent": live.sent, "send_errors": live.send_errors, "timestamps": stamps})
    return 0


def cmd_dtcs(args: argparse.Namespace) -> int:
    from ecu_fdi.core.dtc import format_table

    print(format_table())
    return 0


def _write_json(path: str, obj: dict) -> None:
    try:
        Path(path).write_text(json.dumps(obj, indent=2) + "\n")
    except OSError as exc:
        raise FdiError(f"{path}: cannot write report: {exc.strerror}") from None


def main(argv: list[str] | None = None) -> int:
    handlers = {"replay": cmd_replay, "run": cmd_run, "dtcs": cmd_dtcs}
    args = build_parser().parse_args(argv)
    return guarded(handlers[args.command], args, "ecu-fdi")


if __name__ == "__main__":
    sys.exit(main())
