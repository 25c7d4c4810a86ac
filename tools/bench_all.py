#!/usr/bin/env python3
"""Every benchmark figure, each as a ratio against its peer measured in the same run (`make bench`).

Runs, each as a subprocess (so numba, the GC and the pool of one do not colour another):

  plant     tools/bench_plant.py     plant real-time factor vs CommonRoad's multi-body model
                                     (same RK4, same 1 ms step)
  replay    tools/bench_replay.py    ecu-fdi replay all-in vs a bare can.LogReader loop
  kalman    tools/bench_kalman.py    the ECU's vectorised Kalman bank vs filterpy's KalmanFilter
                                     over the same 20 channels (estimates checked equal)
  campaign  tools/bench_campaign.py  campaign runs/min with 1 and 2 workers (records checked equal),
                                     and simulated driving hours per wall hour with 2 workers
  live      tools/bench_live.py      the live ECU's CPU share of one core at 200 Hz on vcan0 with the
                                     plant's full frame load: measured through tools/with-vcan (in
                                     the emulated kernel here), scaled to native by the emulator's
                                     measured slowdown (both shown)

Each benchmark's own lines are shown as it runs; at the end one table gives, per figure,
ours, the peer, the ratio, the target and whether it is met. Ratio: ours' speed over the
peer's (> 1: ours is faster; for the campaign, the scaling from 1 to 2 workers); a figure
with no peer (campaign sim-h per wall-h, live ECU CPU share) has its ratio to the target,
>= 1 when met. A peer that is not installed (the `bench` extra: pip install '.[bench]') is
reported in its row, as is a live ECU figure with no vcan0 to be had.

About 1.5 minutes on the idle 2-core reference machine without live (--quick: about 30 s);
live adds several minutes in the emulated kernel (VM boot, imports over 9p, an 80 s run at
--time-scale 20), --quick or not. Figures vary with the machine's load. Exit
status: 0 when every benchmark ran (a target not met is a figure, not a failure; nor is a
figure that cannot be had here); 1 when a benchmark crashed or one of its correctness
checks failed (a speed compared against a different answer is not a figure).

    .venv/bin/python tools/bench_all.py [--quick] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
ROOT = TOOLS.parent

#: name -> (script, arguments, arguments with --quick)
BENCHES: dict[str, tuple[str, list[str], list[str]]] = {
    "plant": ("bench_plant.py", [], ["--repeat", "1", "--peer-duration", "3"]),
    "replay": ("bench_replay.py", [], ["--repeat", "1"]),
    "kalman": ("bench_kalman.py", [], ["--steps", "1000", "--repeat", "1"]),
    "campaign": ("bench_campaign.py", [], ["--runs", "12"]),
    "live": ("bench_live.py", [], ["--quick"]),  # the VM's minutes are its boot and imports, not its size
}
HEADER = ("figure", "unit", "ours", "peer", "ratio", "target", "result")


def run_bench(name: str, quick: bool, index: int, total: int) -> dict:
    """Run one benchmark script, echoing its output indented; returns its JSON (or a crash)."""
    script, full_args, quick_args = BENCHES[name]
    args = quick_args if quick else full_args
    with tempfile.TemporaryDirectory(prefix=f"bench_{name}_") as tmp:
        out = Path(tmp) / "figures.json"
        cmd = [sys.executable, str(TOOLS / script), *args, "--json", str(out)]
        print(f"[{index}/{total}] {name}: {script} {' '.join(args)}".rstrip(), flush=True)
        t0 = time.perf_counter()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
        ) as proc:
            assert proc.stdout is not None
            tail: list[str] = []
            for line in proc.stdout:
                print(f"      {line}", end="", flush=True)
                tail = (tail + [line.rstrip()])[-3:]
            rc = proc.wait()
        wall = time.perf_counter() - t0
        result = None
        if rc == 0:
            try:
                result = json.loads(out.read_text())
            except (OSError, ValueError) as exc:
                tail = [f"no figures from {script}: {exc}"]
    status = "done" if result is not None else f"CRASHED (exit {rc})"
    print(f"[{index}/{total}] {name}: {status} in {wall:.1f} s", flush=True)
    if result is None:
        return {
            "bench": name,
            "crashed": f"{script} exit {rc}: {tail[-1] if tail else 'no output'}",
            "rows": [],
            "checks": [],
        }
    return result


def fmt(v: float | None) -> str:
    if v is None:
        return "—"
    a = abs(v)
    if a >= 1000:
        return f"{v:,.0f}"
    return f"{v:.0f}" if a >= 100 else f"{v:.1f}" if a >= 10 else f"{v:.2f}"


def table_rows(results: list[dict]) -> list[tuple[str, ...]]:
    out = []
    for res in results:
        if res.get("crashed"):
            out.append((res["bench"], "", "", "", "", "", f"CRASHED: {res['crashed']}"))
            continue
        for r in res["rows"]:
            if r.get("peer_missing"):
                result = r["peer_missing"]
            else:
                result = "—" if r["met"] is None else "met" if r["met"] else "NOT met"
                if r.get("note"):
                    result += f" ({r['note']})"
            ratio = "—" if r["ratio"] is None else f"{r['ratio']:.2f}x"
            out.append((r["figure"], r["unit"], fmt(r["ours"]), fmt(r["peer"]), ratio, r["target"], result))
    return out


def print_table(rows: list[tuple[str, ...]]) -> None:
    widths = [max(len(row[i]) for row in [HEADER, *rows]) for i in range(len(HEADER) - 1)]
    right = {2, 3, 4}  # numbers

    def line(row: tuple[str, ...]) -> str:
        cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))]
        return "  ".join([*cells, row[-1]]).rstrip()

    print(line(HEADER))
    print("  ".join("-" * w for w in widths) + "  " + "-" * len(HEADER[-1]))
    for row in rows:
        print(line(row))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="smaller sizes (fewer repeats, a shorter peer run, 12 campaign runs, fewer native live references)",
    )
    ap.add_argument(
        "--only",
        action="append",
        metavar="NAME",
        default=None,
        help=f"run only this benchmark ({', '.join(BENCHES)}); repeat or comma-separate for several",
    )
    args = ap.parse_args(argv)
    names = list(BENCHES)
    if args.only:
        wanted = [n.strip() for item in args.only for n in item.split(",") if n.strip()]
        unknown = [n for n in wanted if n not in BENCHES]
        if unknown:
            ap.error(f"--only: expected names among {', '.join(BENCHES)}, got {', '.join(unknown)}")
        names = [n for n in BENCHES if n in wanted]

    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    print(
        f"benchmarks: {', '.join(names)}{' (quick sizes)' if args.quick else ''}; "
        f"{len(os.sched_getaffinity(0))} CPU(s), load average {load}; Python {sys.version.split()[0]}",
        flush=True,
    )
    t0 = time.perf_counter()
    results = [run_bench(name, args.quick, i, len(names)) for i, name in enumerate(names, 1)]

    print()
    print(
        f"All figures ({time.perf_counter() - t0:.0f} s; ratio = ours' speed / the peer's, "
        "> 1: ours faster; campaign: 2 workers / 1; no peer: figure vs target, >= 1 met):"
    )
    print_table(table_rows(results))
    checks = [c for res in results for c in res["checks"]]
    if checks:
        print("\nCorrectness checks:")
        for c in checks:
            print(f"  {'ok  ' if c['ok'] else 'FAIL'}  {c['check']}: {c['value']}")
    crashed = [res["bench"] for res in results if res.get("crashed")]
    failed = [c["check"] for c in checks if not c["ok"]]
    if crashed or failed:
        print(
            f"\nerror: {len(crashed)} benchmark(s) crashed ({', '.join(crashed) or 'none'}), "
            f"{len(failed)} check(s) failed",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        sys.exit(130)
