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
--out logs. Formats, by suffix (also gzipped, e.g. .asc.gz): .log (candump -L, our own
parser), .asc .csv .trc (text), .blf .mf4 .db (binary; .mf4 needs asammdf:
pip install 'suspension-fdi[mdf]'). Every format is judged alike.

Bad input gets 'error: TRACE[:POS]: what' and exit 2, never a traceback. POS is a
line number in the text formats, 'byte N' in a .blf, 'frame N' (the N-th frame) else:
  a line or frame that does not parse      error at its line / frame, unless --skip-bad
  a truncated or corrupt file              error where it breaks (an .asc must close its
                                           Begin Triggerblock, a .blf hold every object whole)
  not of its format, or a bad file header  error, even with --skip-bad (so is an .mf4 that
                                           asammdf cannot open)
  no frames (empty, or every line skipped) error: TRACE: no frames: why
  time that runs backwards                 error at the frame that goes back
  a format whose package is missing        error naming what to install
--skip-bad counts and reports the bad lines (text formats) and goes on. A binary
trace cannot be resynchronised: a frame that fails the checks is skipped alone, but a
corrupt or cut object ends the readable part; the frames before it are kept and the
skipped rest is reported with its position.

A gap of more than 5 s between frames is a power cycle of the ECU (power off and on),
not ticked through: reported, and the time replay takes stays bounded by the trace's
content. CAN FD and extended frames of other nodes are counted as unknown and ignored;
a DBC id arriving as a CAN FD frame is rejected and counted as 'fd'. CSV has no CAN FD
flag: only its frames of more than 8 bytes are known to be CAN FD.
"""

EPILOG_RUN = """\
examples:
  ecu-fdi run                                  # python-can virtual bus 'vcan0' (in-process only)
  ecu-fdi run --interface socketcan --channel vcan0
  ecu-fdi run --interface socketcan --channel can0 --duration 60

  ecu-fdi run --interface socketcan --channel vcan0 --nvm nvm/   # and in another terminal:
  fdi-tester --interface socketcan --channel vcan0 dtcs --snapshots

Runs the core at the calibration's fixed rate (default 200 Hz) on a monotonic clock with
absolute deadlines, counts overruns (reported in FDI_Status and as DTC U3000-48) and
stops cleanly on SIGINT/SIGTERM. On socketcan, frames are timed by the kernel's receive
stamps, the ones `candump -L` records: `ecu-fdi replay REC.log --time-scale X` of such a
record runs the core on the same inputs (bit for bit, unless a tick overran).

It answers UDS on ISO-TP (requests 0x7E0 physical, 0x7DF functional; answers 0x7E8):
docs/uds.md is the contract (services, DIDs, routines, security). With --nvm DIR its DTC
memory (statuses, counters, snapshots), learned baseline and settings survive a restart
and a pulled fuse; without it the ECU remembers nothing across runs.
"""


EPILOG_LEARN = """\
examples:
  ecu-fdi learn drive1.log drive2.log --out car42.toml
  ecu-fdi replay trip.log --calibration car42.toml

Learns what the drives identify: the four spring rates and damper rates always (else it
fails), the sprung mass and the roll and pitch inertias where the drives excite them
(else they keep the base calibration's values, with its production tolerance as their
uncertainty). The drives must be healthy: learning refuses a value beyond the
production tolerance of the nominal one (docs/calibration.md#baseline-learning), since a
worn car must not become its own reference. Rough roads (ISO 8608 class B-C) and some
cornering and braking teach fastest: about 10 minutes are enough.

The result is the base calibration (--calibration, default the shipped one) with the
learned values in [vehicle], their relative 1-sigma in [uncertainty] and their origin in
[baseline] (calibration id, software version, drives). It is what a live ECU stores in its
--nvm after FDI_LearnRequest Start and Stop around the same drives, number for number.

Exit 0 with the calibration written; exit 2, nothing written, when the drives do not
identify every spring and damper (the message says how much more driving, and what
kind) or when a learned value is implausible (e.g. 'Ks2 -18 %').
"""


def _nvm(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--nvm",
        metavar="DIR",
        help="non-volatile memory directory (docs/uds.md#non-volatile-memory): the DTC memory (statuses, "
        "counters, snapshots), a baseline learned on the bus (FDI_LearnRequest or UDS routine 0x0201; it takes "
        "precedence over --calibration's vehicle values) and the operator's settings are stored there and "
        "used from the next start; without it the ECU keeps no memory across runs",
    )


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--calibration",
        metavar="CAL.toml",
        help="diagnoser calibration (default: the shipped one for the default vehicle)",
    )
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

    p = sub.add_parser(
        "replay",
        help="run the diagnoser offline over a recorded trace",
        epilog=EPILOG_REPLAY,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "trace",
        metavar="TRACE",
        help="candump -L log (.log) or any python-can format by suffix (.asc .blf .trc .csv .mf4 ...)",
    )
    p.add_argument("--out", metavar="OUT.log", help="write the frames the ECU would have sent, as a candump -L log")
    p.add_argument("--report", metavar="REPORT.json", help="write detections and frame counts as JSON")
    p.add_argument("--plot", metavar="PNG", help="plot residuals and thresholds (needs matplotlib)")
    p.add_argument(
        "--skip-bad",
        action="store_true",
        help="count and report malformed lines (in a binary trace: bad frames, the unreadable rest) "
        "instead of stopping",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        metavar="X",
        help="the trace was recorded X times slower than real time (a live run with --time-scale X): "
        "ECU time = (t - first timestamp) / X, as the live ECU computed it",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no timeline")
    p.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="timeline of every status-bit change (also the test-completed bits)",
    )
    _nvm(p)
    _common(p)

    p = sub.add_parser(
        "run",
        help="run the live ECU on a CAN bus",
        epilog=EPILOG_RUN,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--interface", default="virtual", help="python-can interface (default: virtual)")
    p.add_argument("--channel", default="vcan0", help="channel (default: vcan0)")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds of ECU time (default: run until SIGINT/SIGTERM)",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        metavar="X",
        help="run X times slower than real time (for slow machines; default 1)",
    )
    p.add_argument("--report", metavar="REPORT.json", help="write detections and frame counts as JSON at the end")
    p.add_argument(
        "--start-on-traffic",
        action="store_true",
        help="start the fixed-rate schedule at the first received frame (bench use: the sensors boot after the ECU)",
    )
    p.add_argument(
        "--timestamps",
        choices=("auto", "bus", "arrival"),
        default="auto",
        help="frame time: the bus's receive timestamp (SocketCAN: the kernel's, as candump records it) "
        "or the arrival in this process; auto = bus on socketcan, arrival otherwise",
    )
    p.add_argument(
        "--uds",
        choices=("auto", "kernel", "python", "off"),
        default="auto",
        help="the UDS server's ISO-TP: kernel (the CAN_ISOTP socket, module can-isotp), python (can-isotp's "
        "user-space stack, on any interface) or off; auto = kernel on socketcan (python if the module is "
        "missing), python otherwise",
    )
    p.add_argument(
        "--serial",
        default="FDI-000000000001",
        help="ECU serial number, as DID 0xF18C answers it (up to 16 ASCII characters; default: %(default)s)",
    )
    _nvm(p)
    _common(p)

    p = sub.add_parser(
        "learn",
        help="learn the car's own springs, dampers and body from healthy drives; write a calibration",
        epilog=EPILOG_LEARN,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("traces", nargs="+", metavar="TRACE", help="healthy drives of the car (any replay format)")
    p.add_argument("--out", required=True, metavar="CAL.toml", help="the learned calibration to write")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no table")
    _common(p)

    p = sub.add_parser(
        "monitor",
        help="watch a CAN bus live: residuals, ECU state, DTCs, load and learning, frame rates and rejects",
        description="A live terminal view of a CAN bus, from the frames on it alone: the ECU's residuals\n"
        "against their thresholds, its test states, the DTCs with their status bits and texts,\n"
        "the load estimate and the learning progress; per message id the frame rate, and the\n"
        "frames that do not decode or fail their E2E checks (CRC, alive counter).",
        epilog="""\
examples:
  ecu-fdi monitor                                   # socketcan vcan0, redrawn 4 times a second
  ecu-fdi monitor --interface socketcan --channel can0 --refresh-hz 10
  ecu-fdi monitor --duration 10 > snapshot.txt      # not a terminal: one view, at the end
  fdi-hil scenarios/single/ks1.toml --monitor       # the bench in one process, watched in real time

Ctrl-C (or SIGTERM) ends it, exit 0. Any python-can interface works; a python-can
'virtual' bus does not cross processes, so to watch the in-process bench use
fdi-hil --monitor. Rates are frames per second over the last --window seconds, timed
by arrival here. 'crc', 'cnt', 'lost' count E2E failures a receiver sees (CRC wrong,
alive counter repeated or out of sequence, frames missing by a counter jump), 'bad'
frames that do not decode (wrong length, CAN FD, bad content); the ECU's own receive
counts are its FDI_BusStats.
""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--interface", default="socketcan", help="python-can interface (default: socketcan)")
    p.add_argument("--channel", default="vcan0", help="channel (default: vcan0)")
    p.add_argument("--refresh-hz", type=float, default=4.0, metavar="HZ", help="redraws per second (default 4)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument(
        "--window", type=float, default=1.0, metavar="S", help="sliding window of the frame rates (default 1 s)"
    )
    p.add_argument("--dbc", metavar="FILE.dbc", help="bus contract (default: dbc/fdi_vehicle.dbc)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")

    p = sub.add_parser("dtcs", help="print the DTC table")
    p.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    return parser


def _load(args: argparse.Namespace):
    from ecu_fdi.contract.dbc import default_database, load_database
    from ecu_fdi.core.calibration import load_calibration

    cal = load_calibration(args.calibration)
    db = load_database(args.dbc) if args.dbc else default_database()
    return cal, db


def cmd_replay(args: argparse.Namespace) -> int:
    from ecu_fdi.contract.errors import TraceError
    from ecu_fdi.contract.logio import CandumpWriter, TraceReader
    from ecu_fdi.core.ecu import MAX_GAP_S, TimeError
    from ecu_fdi.shell.replay import replay
    from ecu_fdi.shell.startup import make_ecu, persist

    if args.time_scale is not None and not args.time_scale > 0:
        raise FdiError(f"--time-scale: expected a positive number, got {args.time_scale}")
    trace = Path(args.trace)
    if not trace.is_file():
        raise TraceError(f"{trace}: no such trace file")
    reader = TraceReader(trace, skip_bad=args.skip_bad)
    reader.check()  # the format and its package, before the ECU is built
    cal, db = _load(args)
    ecu, startup = make_ecu(cal, db, args.nvm)
    bad = reader.bad
    progress = None
    bar = None
    if not args.quiet and sys.stderr.isatty() or (not args.quiet and trace.stat().st_size > 2_000_000):
        from ecu_fdi.shell.progress import frame_progress

        bar = frame_progress(f"replay {trace.name}")
        progress = bar.update
    started = time.perf_counter()
    try:
        on_tick = (lambda out: persist(out, startup.nvm)) if startup.nvm is not None else None
        res = replay(
            reader, ecu, on_tick=on_tick, keep_frames=bool(args.out), progress=progress, time_scale=args.time_scale
        )
    except TimeError as exc:  # the core knows stamps, the reader where they came from
        raise reader.error(str(exc), reader.where()) from exc
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    if res.frames_in == 0:
        raise reader.error(f"no frames: {reader.no_frames()}")
    if startup.nvm is not None:  # the drive ended: its operation cycle too, and the DTC memory is written
        from ecu_fdi.core.dcm import DEM_BLOCK, EVIDENCE_BLOCK

        dem = ecu.core.diagnostics.dem
        dem.end_operation_cycle()
        startup.nvm.write(DEM_BLOCK, dem.to_record())
        evidence = ecu.core.evidence_record()
        if evidence is not None:
            startup.nvm.write(EVIDENCE_BLOCK, evidence)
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
        "bad_lines": [{"line": b.lineno, "position": b.where, "reason": b.reason} for b in bad],
        "power_cycles": [{"from_s": round(a, 6), "to_s": round(b, 6)} for a, b in res.power_cycles],
        "ticks": res.ticks,
        "baseline": _baseline_report(ecu, startup),
    }
    if not args.quiet:
        if startup.discarded:
            print(f"baseline: {startup.discarded} (DTC C1A41-56)")
        r = startup.restored
        if r is not None and r.dem_problem:
            print(f"DTC memory: {r.dem_problem}: starting empty (DTC U3000-44)")
        lines = res.dtcs.timeline_lines(every_change=args.verbose)
        print(f"DTC timeline ({len(lines)} changes):" if lines else "DTC timeline: no DTC failed")
        for line in lines:
            print("  " + line)
        fr = report["frames"]
        print(
            f"frames: {res.frames_in} read, {fr['received']} accepted, rejected {fr['rejected']}, ignored "
            f"{fr.get('unknown', 0)} unknown / {fr.get('not_consumed', 0)} not consumed / {fr.get('own', 0)} the "
            f"ECU's own / {fr.get('fd', 0)} CAN FD with a DBC id"
        )
        if bad:
            first = bad[0]
            by_line = first.lineno is not None
            what = "malformed line(s), first at line" if by_line else "bad part(s) of the file, first at"
            print(f"skipped {len(bad)} {what} {first.where}: {first.reason}")
        if res.power_cycles:
            gaps = ", ".join(f"{a:.3f} s -> {b:.3f} s" for a, b in res.power_cycles[:5])
            more = f" and {len(res.power_cycles) - 5} more" if len(res.power_cycles) > 5 else ""
            print(
                f"power cycles: {len(res.power_cycles)} (gaps of more than {MAX_GAP_S:g} s between frames: the ECU "
                f"powered off and on, not ticked through): {gaps}{more}"
            )
        print(f"{res.ticks} ticks in {wall:.2f} s ({res.frames_in / wall if wall > 0 else 0:,.0f} frames/s)")
    if args.report:
        _write_json(args.report, report)
    if args.plot:
        from ecu_fdi.shell.plot import plot_residuals

        plot_residuals(args.plot, res.residuals, res.dtcs, title=f"replay of {trace.name}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from ecu_fdi.contract.bus import open_bus
    from ecu_fdi.shell.startup import make_ecu

    if args.time_scale <= 0:
        raise FdiError(f"--time-scale: expected a positive number, got {args.time_scale}")
    if not (args.serial.isascii() and args.serial.isprintable() and 0 < len(args.serial) <= 16):
        raise FdiError(f"--serial: expected 1 to 16 printable ASCII characters (DID 0xF18C), got {args.serial!r}")
    cal, db = _load(args)
    ecu, startup = make_ecu(cal, db, args.nvm)
    _say_startup(startup)
    stamps = args.timestamps if args.timestamps != "auto" else ("bus" if args.interface == "socketcan" else "arrival")
    bus = open_bus(args.interface, args.channel)
    try:
        return _run_live(args, cal, db, ecu, bus, stamps, startup)
    finally:
        bus.shutdown()  # this command opened the bus, so it closes it (after the loop's Notifier stopped)


def _say_startup(startup) -> None:
    """What the start-up discarded or could not read, on stderr (each also has its DTC)."""
    if startup.discarded:
        print(f"ecu-fdi: baseline: {startup.discarded} (DTC C1A41-56)", file=sys.stderr)
    r = startup.restored
    if r is not None and r.dem_problem:
        print(f"ecu-fdi: DTC memory: {r.dem_problem}: starting empty (DTC U3000-44)", file=sys.stderr)
    if r is not None and r.settings_problem:
        print(f"ecu-fdi: settings: {r.settings_problem}: ignored, the calibration's are used", file=sys.stderr)
    if r is not None and r.evidence_problem:
        print(f"ecu-fdi: {r.evidence_problem}; the sequential tests start afresh", file=sys.stderr)


def _run_live(args: argparse.Namespace, cal, db, ecu, bus, stamps: str, startup) -> int:
    from ecu_fdi.core.dcm import Identity
    from ecu_fdi.shell.live import LiveEcu
    from ecu_fdi.shell.startup import make_ecu
    from ecu_fdi.shell.uds import LiveServices
    from ecu_fdi.shell.verdict import DtcMonitor

    def rebuild():  # ECUReset: the ECU afresh from the calibration and what the NvM holds
        new, st = make_ecu(cal, db, args.nvm)
        _say_startup(st)
        print("  ECU reset (UDS 0x11): restarted from its calibration and non-volatile memory", flush=True)
        return new

    services = LiveServices(
        rebuild,
        nvm=startup.nvm,
        uds=args.uds,
        interface=args.interface,
        channel=args.channel,
        identity=Identity(serial=args.serial),
    )
    live = LiveEcu(bus, ecu, time_scale=args.time_scale, stamps=stamps, services=[services])
    live.install_signal_handlers()
    dtcs = DtcMonitor(db)

    def watch(out):
        if out.store_baseline is not None or out.erase_baseline:  # written by the NvM keeper's thread
            print(f"  baseline: {live.ecu.core.control.message}", flush=True)
        for f in out.frames:
            n = len(dtcs.main_timeline)
            dtcs.on_frame(f)
            if len(dtcs.main_timeline) > n:  # a main status change: print it as it happens
                print("  " + dtcs.timeline_lines()[-1], flush=True)

    print(
        f"ecu-fdi: running on {args.interface}:{args.channel} at {cal.ecu.rate_hz:g} Hz, UDS {args.uds} (Ctrl-C stops)",
        file=sys.stderr,
        flush=True,
    )
    live.run(duration_s=args.duration, on_tick=watch, start_on_traffic=args.start_on_traffic)
    ecu = live.ecu  # the one running at the end (an ECUReset rebuilds it)
    server = services.server
    if server is not None:
        print(
            f"UDS: {server.answered} answers over {services.transport_kind}, {live.restarts} ECU resets",
            file=sys.stderr,
        )
    fr = ecu.receiver.report()
    print(
        f"ticks {live.ticks}, overruns {live.overruns} (late but caught up {live.late_ticks}, worst "
        f"{live.max_late_s * 1e3:.1f} ms), frames sent {live.sent} (send errors {live.send_errors}), received "
        f"{fr['received']}, rejected {fr['rejected']}",
        file=sys.stderr,
    )
    if args.report:
        _write_json(
            args.report,
            {
                "interface": args.interface,
                "detections": dtcs.detections(),
                "other_dtcs": dtcs.other_dtcs(),
                "frames": fr,
                "ticks": live.ticks,
                "overruns": live.overruns,
                "late_ticks": live.late_ticks,
                "max_late_s": round(live.max_late_s, 6),
                "sent": live.sent,
                "send_errors": live.send_errors,
                "timestamps": stamps,
                "stamp0": live.stamp0,  # the stamp of ECU time 0 (bus or arrival clock)
                "baseline": _baseline_report(ecu, startup),
            },
        )
    return 0


def _baseline_report(ecu, startup) -> dict:
    """The report's ``baseline`` block: which values were used, and what learning did."""
    control = ecu.core.control
    return {
        "source_at_start": startup.source,
        "source": control.source,
        "discarded": startup.discarded,
        "learning": control.state,
        "message": control.message,
        "nvm": str(startup.nvm.dir) if startup.nvm is not None else None,
    }


def cmd_learn(args: argparse.Namespace) -> int:
    from ecu_fdi.contract.errors import TraceError
    from ecu_fdi.contract.logio import TraceReader
    from ecu_fdi.core.ecu import TimeError
    from ecu_fdi.shell.learn import LearnError, learn_drives, write_calibration

    readers = []
    for name in args.traces:
        trace = Path(name)
        if not trace.is_file():
            raise TraceError(f"{trace}: no such trace file")
        reader = TraceReader(trace)
        reader.check()
        readers.append(reader)
    cal, db = _load(args)
    bar = None
    progress = None
    if not args.quiet:
        from ecu_fdi.shell.progress import frame_progress

        bar = frame_progress(f"learn from {len(readers)} drive(s)")
        progress = bar.update
    current = readers[0]

    def track(reader):  # the drive being read, for the position of a time error
        nonlocal current
        current = reader
        yield from reader

    try:
        outcome = learn_drives([track(r) for r in readers], cal, db, progress=progress, learned_from=args.traces)
    except TimeError as exc:
        raise current.error(str(exc), current.where()) from exc
    finally:
        if bar is not None:
            bar.close()
    if not outcome.ok:
        hint = " (DTC C1A40-64)" if outcome.state == "IMPLAUSIBLE" else ""
        raise LearnError(f"{outcome.message}{hint}; nothing written to {args.out}")
    write_calibration(args.out, outcome.calibration, outcome)
    if not args.quiet:
        r = outcome.result
        print(f"learned from {len(readers)} drive(s), {r.driven_s / 60.0:.1f} min of usable driving:")
        for name, value, sig, theta, ok in zip(r.names, r.value, r.rel_sigma, r.theta, r.identified, strict=True):
            tag = "" if ok else "  (not identified: kept, known to its tolerance)"
            print(f"  {name:<4} {value:12.2f}  +- {100 * sig:.3f} %  ({100 * theta:+.2f} % vs nominal){tag}")
        print(f"wrote {args.out}")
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


def cmd_monitor(args: argparse.Namespace) -> int:
    from ecu_fdi.shell.monitor import run_monitor

    return run_monitor(args)


def main(argv: list[str] | None = None) -> int:
    handlers = {"replay": cmd_replay, "run": cmd_run, "learn": cmd_learn, "dtcs": cmd_dtcs, "monitor": cmd_monitor}
    args = build_parser().parse_args(argv)
    return guarded(handlers[args.command], args, "ecu-fdi")


if __name__ == "__main__":
    sys.exit(main())
