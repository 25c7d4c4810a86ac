"""``fdi-campaign``: a Monte Carlo validation campaign of the diagnoser, and its report.

A thin shell around :func:`plant_sim.bench.campaign.execute.run_campaign` and
:func:`plant_sim.bench.campaign.report.write_report`: it owns the output folder and the
progress bar. Records are appended to ``DIR/runs.jsonl`` as runs finish (an interrupted
or crashed campaign keeps what it did), and the file is rewritten sorted by run index
at the end, so two executions of the same spec give the same file byte for byte.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from ecu_fdi.contract.cli import add_version, guarded, require_extra
from ecu_fdi.contract.errors import FdiError

DESCRIPTION = """\
Run many varied plant + ECU runs drawn from a campaign spec (faults of every component over
a range of sizes, ISO 8608 and sine roads, speeds and steering manoeuvres, sensor noise seeds,
plant parameters dispersed around the ECU's calibration, healthy runs) and report detection
and isolation rates, detection delays, estimate errors, false alarms per hour of healthy
driving and the smallest change each component's test detects in 95 % of runs.

Each run is the plant as fast as it goes feeding its frames straight into the ECU core (the
path of `ecu-fdi replay`); it is judged from the ECU's DTC frames. Runs draw their seeds from
the spec's seed and their index: the same spec gives the same results on any number of
workers, locally or on a Dask cluster. A run that fails is reported with its index and seed
and does not stop the campaign.

A fleet spec (a [fleet] table: campaigns/fleet.toml) draws cars with production tolerance,
learns each car once from its own healthy drive (phase 1, the cars in parallel), then diagnoses
its trips (payload, road, speeds, manoeuvres, faults relative to the car as built) with that
car's learned calibration (phase 2); the report adds the learned baseline per car, the load
estimate per trip, road A apart and the targets. --only then names trips (their cars are
learned again, deterministically).

The spec schemas are in the docstrings of plant_sim/bench/campaign/spec.py and fleet.py;
campaigns/ has examples.
"""

EPILOG = """\
examples:
  fdi-campaign campaigns/smoke.toml --out smoke-report              # local, one worker per CPU
  fdi-campaign campaigns/smoke.toml --out roc --sweep               # + ROC over threshold factors
  fdi-campaign campaigns/full.toml --out full --scheduler tcp://10.0.0.5:8786
  fdi-campaign campaigns/smoke.toml --only 17 --out rerun-17        # rerun one run
  fdi-campaign campaigns/smoke.toml --only 17 --plot-runs --out rerun-17   # ... and plot its residuals

DIR gets summary.md (read it first), summary.json, runs.jsonl (one line per run: parameters,
seed, outcome), for a fleet cars.jsonl (one line per car: tolerance, learned vs true) and PNG
plots (with matplotlib: pip install '.[plot]'). At the end it prints the campaign's throughput:
the driving time the plant simulated (runs that completed, a fleet's learning drives and
follow-up drives included), the wall time, simulated hours per wall hour, and the workers.

exit status: 0 all runs completed (whatever their verdicts), 1 some runs failed (listed in
summary.md), 2 bad input (spec, options, output folder, unreachable scheduler), 130 interrupted
(Ctrl-C: the runs finished so far are in DIR/runs.jsonl and the report).
"""

DEFAULT_SWEEP = (0.5, 0.7, 1.0, 1.4, 2.0, 3.0)


def _factors(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, e.g. 0.5,1,2; got {text!r}") from None
    if not values or any(not 0.1 <= v <= 10.0 for v in values):
        raise argparse.ArgumentTypeError(f"expected threshold factors in 0.1..10, got {text!r}")
    return tuple(sorted(set(values)))


def _indices(text: str) -> list[int]:
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected run indices like 3 or 0-9,17; got {text!r}") from None
    return sorted(set(out))


def _workers(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of workers, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1 worker, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fdi-campaign",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("spec", metavar="SPEC.toml", help="campaign spec (see campaigns/)")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output folder (created; must not hold another campaign unless --force)",
    )
    p.add_argument(
        "--workers",
        type=_workers,
        metavar="N",
        help="local worker processes (default: the CPU count; 1 runs in this process)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask distributed cluster, e.g. tcp://host:8786 (pip install '.[cluster]')",
    )
    p.add_argument(
        "--sweep",
        nargs="?",
        type=_factors,
        const=DEFAULT_SWEEP,
        metavar="F,F,...",
        help=(
            "also replay every run with these evaluator threshold factors and plot ROC curves (default grid: "
            f"{','.join(f'{f:g}' for f in DEFAULT_SWEEP)})"
        ),
    )
    p.add_argument(
        "--only",
        type=_indices,
        metavar="I[,J-K]",
        help="run only these run indices (e.g. to rerun one from runs.jsonl)",
    )
    p.add_argument(
        "--plot-runs",
        action="store_true",
        help=(
            "with --only: also plot each run's residuals, thresholds, fault window and detections to DIR/run-I.png "
            "(as fdi-hil --plot)"
        ),
    )
    p.add_argument(
        "--calibration",
        metavar="CAL.toml",
        help="the ECU's calibration instead of the spec's 'calibration' (e.g. a car learned with ecu-fdi learn; "
        "in a fleet: what each car's learning starts from)",
    )
    p.add_argument("--force", action="store_true", help="overwrite a previous campaign's report in DIR")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    add_version(parser)
    return guarded(_main, parser.parse_args(argv), "fdi-campaign")


def _spec_arg(args: argparse.Namespace) -> str:
    """The spec's path and the --calibration given, if any, quoted for a shell."""
    out = shlex.quote(str(args.spec))
    return out + (f" --calibration {shlex.quote(args.calibration)}" if args.calibration else "")


def _rerun_command(spec_arg: str, index: int) -> str:
    """``spec_arg``: the spec's path, quoted where needed, and the --calibration given, if any."""
    return f"fdi-campaign {spec_arg} --only {index} --out rerun-{index}"


def simulated_seconds(records: list[dict], spec=None, cars: list[dict] | None = None) -> float:
    """Driving time the plant simulated for these records, in simulated seconds.

    A campaign run that completed simulated the spec's ``duration_s``; a fleet trip its own
    ``params["duration_s"]`` plus its follow-up drives (``outcome["episode"]["follow_ups"]``);
    a fleet car learned with ``[learn] method = "ecu"`` its learning drive
    (``params["learn_drive"]["duration_s"]``, also when the learning did not adopt a baseline;
    ``"truth"`` and ``"nominal"`` drive nothing). A run that failed counts nothing: how far
    its plant got is not recorded. With ``--sweep`` the plant drives each run once (its frames
    are replayed into one ECU per factor): counted once.
    """
    total = 0.0
    for r in records:
        if r.get("status") != "ok":
            continue
        params = r.get("params") or {}
        duration = params.get("duration_s", getattr(spec, "duration_s", None))
        if duration is None:
            raise ValueError(f"run {r.get('index')}: no duration (give the campaign spec)")
        total += float(duration)
        episode = (r.get("outcome") or {}).get("episode") or {}
        total += sum(float(f["duration_s"]) for f in episode.get("follow_ups", []))
    for c in cars or []:
        if c.get("status") in ("ok", "not_learned") and (c.get("learn") or {}).get("method") == "ecu":
            total += float(c["params"]["learn_drive"]["duration_s"])
    return total


def throughput_line(sim_s: float, wall_s: float, workers: int | None, scheduler: str | None) -> str:
    """The run's throughput: simulated driving hours per wall hour, and where it ran."""
    from plant_sim.bench.campaign.execute import default_workers

    where = (
        f"Dask scheduler {scheduler}"
        if scheduler
        else f"{workers} worker{'s' if workers != 1 else ''} on {default_workers()} CPU(s)"
    )
    rate = f"{sim_s / wall_s:.1f}" if wall_s > 0 else "—"
    return (
        f"fdi-campaign: throughput: {sim_s:.1f} s = {sim_s / 3600.0:.4f} h simulated driving in {wall_s:.1f} s = "
        f"{wall_s / 3600.0:.4f} h wall: {rate} sim-h per wall-h ({where})"
    )


def _main(args: argparse.Namespace) -> int:
    require_extra("fdi-campaign", "bench", "numba", "tqdm", "threadpoolctl")
    from plant_sim.bench.campaign.execute import default_workers, run_campaign
    from plant_sim.bench.campaign.fleet import FleetSpec, load_any_spec
    from plant_sim.bench.campaign.report import write_report

    spec = load_any_spec(args.spec, calibration=args.calibration)
    fleet = isinstance(spec, FleetSpec)
    if args.only is not None:
        bad = [i for i in args.only if not 0 <= i < spec.n_runs]
        if bad:
            raise FdiError(f"--only: expected run indices 0..{spec.n_runs - 1} of {args.spec}, got {bad[0]}")
    if args.plot_runs and (args.only is None or len(args.only) > 20):
        raise FdiError("--plot-runs: expected --only with at most 20 runs (one plot each)")
    indices = args.only if args.only is not None else list(range(spec.n_runs))
    factors = args.sweep if args.sweep else (1.0,)
    if args.sweep and 1.0 not in factors:
        factors = tuple(sorted((*factors, 1.0)))  # the report's main figures are at the design factor

    out = Path(args.out)
    runs_path = out / "runs.jsonl"
    if out.exists() and not out.is_dir():
        raise FdiError(f"--out {out}: expected a folder, got a file")
    if runs_path.exists() and not args.force:
        raise FdiError(f"--out {out}: holds a previous campaign (runs.jsonl); choose another folder or pass --force")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fh = open(runs_path, "w", encoding="utf-8")
    except OSError as exc:
        raise FdiError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None

    workers = 1 if args.scheduler is None and len(indices) <= 1 else (args.workers or default_workers())
    where = (
        f"Dask scheduler {args.scheduler}"
        if args.scheduler
        else ("this process" if workers == 1 else f"{workers} local worker processes")
    )
    sweep_text = f", threshold factors {list(factors)}" if len(factors) > 1 else ""
    if fleet:
        n_cars = len({spec.car_of(i)[0] for i in indices})
        print(
            f"fdi-campaign: {spec.name}: {n_cars} cars learned ({spec.learn.method}, {spec.learn.duration_s:g} s "
            f"each), then {len(indices)} trips of {spec.trip.duration_s[0]:g}..{spec.trip.duration_s[1]:g} s"
            f"{sweep_text} on {where}",
            file=sys.stderr,
        )
        return _fleet_main(args, spec, indices, factors, workers, out, runs_path, fh)
    print(
        f"fdi-campaign: {spec.name}: {len(indices)} runs of {spec.duration_s:g} s{sweep_text} on {where}",
        file=sys.stderr,
    )
    spec_arg = _spec_arg(args)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        tqdm.monitor_interval = 0  # no monitor thread: the local pool forks this process
        bar = tqdm(total=len(indices), unit="run", file=sys.stderr, desc=spec.name, dynamic_ncols=True)
    failures = 0
    done: list[dict] = []  # completion order; also what an interrupted campaign reports on

    def on_record(record: dict) -> None:
        nonlocal failures
        record["rerun"] = _rerun_command(spec_arg, record["index"])
        done.append(record)
        fh.write(json.dumps(record, sort_keys=True) + "\n")
        fh.flush()
        if record["status"] != "ok":
            failures += 1
            message = f"run {record['index']} (seed {record['seed']}) failed: {record['error']}"
            (bar.write if bar is not None else lambda m: print(m, file=sys.stderr))(message)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=failures, refresh=False)

    started = time.perf_counter()
    interrupted = False
    try:
        run_campaign(spec, indices, factors, workers=workers, scheduler=args.scheduler, on_record=on_record)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        fh.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    records = sorted(done, key=lambda r: r["index"])
    # runs.jsonl sorted by index: the same spec gives the same file wherever it ran
    runs_path.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records), encoding="utf-8")
    timing = {
        "workers": None if args.scheduler else workers,
        "scheduler": args.scheduler,
        "wall_s": wall,
        "runs_per_min": 60.0 * len(records) / wall if wall > 0 else None,
        "runs": len(records),
        "interrupted": interrupted,
        "simulated_s": simulated_seconds(records, spec),
    }
    result = write_report(out, spec, records, factors=factors if len(factors) > 1 else None, timing=timing)
    print(
        f"fdi-campaign: {len(records)} runs in {wall:.1f} s ({timing['runs_per_min']:.1f} runs/min), "
        f"{failures} failed; report: {out / 'summary.md'}",
        file=sys.stderr,
    )
    print(throughput_line(timing["simulated_s"], wall, timing["workers"], args.scheduler), file=sys.stderr)
    for name in result.get("files", []):
        print(f"  {name}", file=sys.stderr)
    if args.plot_runs and not interrupted:
        from plant_sim.bench.campaign.run import plot_run

        for i in indices:
            path = out / f"run-{i}.png"
            plot_run(spec, i, path)
            print(f"  {path}", file=sys.stderr)
    if interrupted:
        print(
            f"fdi-campaign: interrupted after {len(records)} of {len(indices)} runs; the report covers those",
            file=sys.stderr,
        )
        return 130
    return 1 if failures else 0


def _fleet_main(args, spec, indices, factors, workers, out: Path, runs_path: Path, fh) -> int:
    """A fleet: phase 1 (cars) then phase 2 (trips), cars.jsonl beside runs.jsonl."""
    from plant_sim.bench.campaign.execute import run_fleet
    from plant_sim.bench.campaign.report import write_fleet_report

    cars_path = out / "cars.jsonl"
    try:
        cfh = open(cars_path, "w", encoding="utf-8")
    except OSError as exc:
        fh.close()
        raise FdiError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None
    n_cars = len({spec.car_of(i)[0] for i in indices})
    spec_arg = _spec_arg(args)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        tqdm.monitor_interval = 0  # no monitor thread: the local pool forks this process
        bar = tqdm(
            total=n_cars + len(indices), unit="job", file=sys.stderr, desc=f"{spec.name} learn", dynamic_ncols=True
        )
    failures = 0
    cars: list[dict] = []
    done: list[dict] = []
    learn_end: float | None = None

    def say(message: str) -> None:
        (bar.write if bar is not None else lambda m: print(m, file=sys.stderr))(message)

    def on_car(record: dict) -> None:
        nonlocal learn_end
        cars.append(record)
        cfh.write(json.dumps(record, sort_keys=True) + "\n")
        cfh.flush()
        if record["status"] != "ok":
            say(f"car {record['car']} (seed {record['seed']}) not learned: {record.get('error')}")
        if bar is not None:
            bar.update(1)
            if len(cars) == n_cars:
                bar.set_description(f"{spec.name} trips", refresh=False)
        if len(cars) == n_cars:
            learn_end = time.perf_counter()

    def on_record(record: dict) -> None:
        nonlocal failures
        record["rerun"] = _rerun_command(spec_arg, record["index"])
        done.append(record)
        fh.write(json.dumps(record, sort_keys=True) + "\n")
        fh.flush()
        if record["status"] != "ok":
            failures += 1
            say(f"trip {record['index']} (car {record.get('car')}, seed {record['seed']}) failed: {record['error']}")
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=failures, refresh=False)

    started = time.perf_counter()
    interrupted = False
    cals: dict = {}
    try:
        run_fleet(
            spec,
            indices,
            factors,
            workers=workers,
            scheduler=args.scheduler,
            on_car=on_car,
            on_record=on_record,
            calibrations=cals,
        )
    except KeyboardInterrupt:
        interrupted = True
    finally:
        fh.close()
        cfh.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    cars = sorted(cars, key=lambda r: r["car"])
    records = sorted(done, key=lambda r: r["index"])
    cars_path.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in cars), encoding="utf-8")
    runs_path.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records), encoding="utf-8")
    learn_s = None if learn_end is None else learn_end - started
    timing = {
        "workers": None if args.scheduler else workers,
        "scheduler": args.scheduler,
        "wall_s": wall,
        "learn_s": learn_s,
        "runs_per_min": 60.0 * len(records) / wall if wall > 0 else None,
        "runs": len(records),
        "interrupted": interrupted,
        "simulated_s": simulated_seconds(records, spec, cars),
    }
    result = write_fleet_report(out, spec, cars, records, factors=factors if len(factors) > 1 else None, timing=timing)
    print(
        f"fdi-campaign: {len(cars)} cars and {len(records)} trips in {wall:.1f} s "
        f"(learning {'—' if learn_s is None else f'{learn_s:.1f} s'}), {failures} trips failed; "
        f"report: {out / 'summary.md'}",
        file=sys.stderr,
    )
    print(
        throughput_line(timing["simulated_s"], wall, timing["workers"], args.scheduler),
        file=sys.stderr,
    )
    for name in [*result.get("files", []), str(cars_path)]:
        print(f"  {name}", file=sys.stderr)
    if args.plot_runs and not interrupted:
        from plant_sim.bench.campaign.fleet_run import plot_trip

        for i in indices:
            cal = cals.get(spec.car_of(i)[0])
            if cal is None:
                continue
            path = out / f"run-{i}.png"
            plot_trip(spec, i, cal, path)
            print(f"  {path}", file=sys.stderr)
    if interrupted:
        print(
            f"fdi-campaign: interrupted after {len(cars)} cars and {len(records)} of {len(indices)} trips; "
            "the report covers those",
            file=sys.stderr,
        )
        return 130
    return 1 if failures or any(c["status"] != "ok" for c in cars) else 0


if __name__ == "__main__":
    sys.exit(main())
