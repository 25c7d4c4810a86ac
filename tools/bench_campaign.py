#!/usr/bin/env python3
"""Benchmark: campaign throughput in runs per minute and simulated hours per wall hour, with 1 and 2 workers.

Runs the same runs of a campaign spec (default ``campaigns/smoke.toml``; ``--runs N``: its
first N indices) twice through :func:`plant_sim.bench.campaign.execute.run_campaign`: with
``workers=1`` (in this process, one run after the other) and ``workers=2`` (a local
process pool). Each figure is the wall time of the whole ``run_campaign`` call:

* 1 worker: after one untimed warm-up run in this process (imports, numba cache-load),
  which is measured and printed but excluded;
* 2 workers: pool start-up included (the warm-up in this process, already done here,
  and forking the two workers), as a user of ``fdi-campaign --workers 2`` pays it.

Scaling = runs/min with 2 workers over runs/min with 1 (target >= 1.8x on 2 cores, see
docs/architecture.md#performance-targets). Throughput = the driving time the runs simulated
(``fdi-campaign``'s count: :func:`plant_sim.bench.campaign.cli.simulated_seconds`, the runs
that completed) over the wall time, in simulated hours per wall hour (target >= 200 with
2 workers on 2 cores); it is also printed for 1 worker. On a shared machine others' load caps it, so the
machine's own 2-process scaling (two CPU-bound loops at once against one) is measured just
before and just after the 2-worker run and printed next to it. The two executions must
give identical records (``json.dumps(.., sort_keys=True)`` equal) and no run may fail:
both are checked and printed. Prints figures; asserts nothing.

    .venv/bin/python tools/bench_campaign.py [--spec PATH] [--runs N] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SPEC = ROOT / "campaigns" / "smoke.toml"
TARGET_SCALING = 1.8
#: simulated driving hours per wall hour with 2 workers on 2 cores
TARGET_SIM_H = 200.0
#: iterations of the parallel-ceiling probe (about 0.3 s of pure Python)
BURN_LOOPS = 6_000_000


def _burn(barrier, out) -> None:
    barrier.wait()
    t0 = time.perf_counter()
    s = 0
    for i in range(BURN_LOOPS):
        s += i * i
    out.put(time.perf_counter() - t0)


def parallel_ceiling() -> float:
    """This machine's 2-process scaling right now: two CPU-bound pure-Python loops at once
    against one alone (2.0 on two idle cores; less when others use them)."""
    ctx = multiprocessing.get_context("spawn")
    best = {1: float("inf"), 2: float("inf")}
    for n in (1, 2, 1, 2):  # best of two each: a probe, not a benchmark
        barrier, out = ctx.Barrier(n), ctx.Queue()
        procs = [ctx.Process(target=_burn, args=(barrier, out)) for _ in range(n)]
        for proc in procs:
            proc.start()
        best[n] = min(best[n], max(out.get() for _ in procs))
        for proc in procs:
            proc.join()
    return 2.0 * best[1] / best[2]


def timed_campaign(spec, indices: list[int], workers: int) -> tuple[float, list[dict]]:
    from plant_sim.bench.campaign.execute import run_campaign

    t0 = time.perf_counter()
    records = run_campaign(spec, indices, workers=workers)
    return time.perf_counter() - t0, records


def bench(spec_path: Path, runs: int | None) -> dict:
    from plant_sim.bench.campaign.cli import simulated_seconds
    from plant_sim.bench.campaign.execute import default_workers
    from plant_sim.bench.campaign.run import execute
    from plant_sim.bench.campaign.spec import load_spec

    spec = load_spec(spec_path)
    n = spec.n_runs if runs is None else runs
    if not 2 <= n <= spec.n_runs:  # with one run, run_campaign starts no pool
        raise SystemExit(f"error: --runs: expected 2..{spec.n_runs} (the runs of {spec_path}), got {n}")
    indices = list(range(n))
    t0 = time.perf_counter()
    warm = execute(spec, indices[0])
    warm_s = time.perf_counter() - t0
    load0 = os.getloadavg()[0]
    t1, rec1 = timed_campaign(spec, indices, 1)
    ceiling = [parallel_ceiling()]
    t2, rec2 = timed_campaign(spec, indices, 2)
    ceiling.append(parallel_ceiling())
    failed: dict[int, dict] = {}
    for r in [warm, *rec1, *rec2]:
        if r["status"] != "ok":
            failed.setdefault(r["index"], r)  # a run that fails in both executions counts once
    errors = [failed[i] for i in sorted(failed)]
    sim_1, sim_2 = simulated_seconds(rec1, spec), simulated_seconds(rec2, spec)
    return {
        "spec": str(spec_path),
        "name": spec.name,
        "runs": n,
        "duration_s": spec.duration_s,
        "cpus": default_workers(),
        "warmup_s": warm_s,
        "wall_1": t1,
        "wall_2": t2,
        "rpm_1": 60.0 * n / t1,
        "rpm_2": 60.0 * n / t2,
        "scaling": t1 / t2,
        "sim_s_1": sim_1,
        "sim_s_2": sim_2,
        "sim_h_per_h_1": sim_1 / t1,
        "sim_h_per_h_2": sim_2 / t2,
        "ceiling_before": ceiling[0],
        "ceiling_after": ceiling[1],
        "load_start": load0,
        "identical": json.dumps(rec1, sort_keys=True) == json.dumps(rec2, sort_keys=True),
        "errors": [f"run {r['index']}: {r.get('error')}" for r in errors],
    }


def rows(r: dict) -> tuple[list[dict], list[dict]]:
    """Table rows and checks for tools/bench_all.py."""
    table = [
        {
            "figure": f"campaign {r['name']} ({r['runs']} runs), 1 worker",
            "unit": "runs/min",
            "ours": r["rpm_1"],
            "peer": None,
            "ratio": None,
            "target": "—",
            "met": None,
        },
        {
            "figure": f"campaign {r['name']} ({r['runs']} runs), 2 workers vs 1",
            "unit": "runs/min",
            "ours": r["rpm_2"],
            "peer": r["rpm_1"],
            "ratio": r["scaling"],
            "target": f">= {TARGET_SCALING}x on 2 cores" + ("" if r["cpus"] >= 2 else f" (here {r['cpus']} CPU)"),
            "met": r["scaling"] >= TARGET_SCALING,
            "note": f"machine ceiling {min(r['ceiling_before'], r['ceiling_after']):.2f}.."
            f"{max(r['ceiling_before'], r['ceiling_after']):.2f}x",
        },
        {
            "figure": "campaign, simulated hours per wall hour, 2 cores",
            "unit": "sim-h/wall-h",
            "ours": r["sim_h_per_h_2"],
            "peer": None,
            "ratio": r["sim_h_per_h_2"] / TARGET_SIM_H,
            "target": f">= {TARGET_SIM_H:g}" + ("" if r["cpus"] >= 2 else f" (here {r['cpus']} CPU)"),
            "met": r["sim_h_per_h_2"] >= TARGET_SIM_H,
            "note": f"ratio to the target; {r['name']}, {r['runs']} runs of {r['duration_s']:g} s; "
            f"1 worker {r['sim_h_per_h_1']:.1f}",
        },
    ]
    checks = [
        {
            "check": "campaign records, 1 worker = 2 workers",
            "value": "identical" if r["identical"] else "DIFFER",
            "ok": r["identical"],
        },
        {"check": "campaign runs without error", "value": f"{len(r['errors'])} failed", "ok": not r["errors"]},
    ]
    return table, checks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", type=Path, default=DEFAULT_SPEC, help="campaign spec (default campaigns/smoke.toml)")
    ap.add_argument("--runs", type=int, help="run only the first N indices, N >= 2 (default: all the spec's runs)")
    ap.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON to PATH")
    args = ap.parse_args(argv)

    from ecu_fdi.contract.errors import FdiError

    try:
        r = bench(args.spec, args.runs)
    except (FdiError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        f"spec: {r['spec']} ({r['name']}), runs 0..{r['runs'] - 1} of {r['duration_s']:g} s each; "
        f"{r['cpus']} CPU(s) available"
    )
    print(f"warm-up run in this process (imports, numba cache-load; excluded): {r['warmup_s']:.2f} s")
    print(
        f"1 worker : {r['wall_1']:7.2f} s wall, {r['rpm_1']:7.1f} runs/min, {r['sim_h_per_h_1']:6.1f} sim-h per "
        f"wall-h ({r['sim_s_1']:g} s simulated)"
    )
    print(
        f"2 workers: {r['wall_2']:7.2f} s wall, {r['rpm_2']:7.1f} runs/min, {r['sim_h_per_h_2']:6.1f} sim-h per "
        f"wall-h ({r['sim_s_2']:g} s simulated), pool start-up included"
    )
    print(
        f"scaling  : {r['scaling']:.2f}x (target >= {TARGET_SCALING}x on 2 cores: "
        f"{'met' if r['scaling'] >= TARGET_SCALING else 'NOT met'})"
    )
    print(
        f"throughput: {r['sim_h_per_h_2']:.1f} sim-h per wall-h with 2 workers (target >= {TARGET_SIM_H:g} on 2 "
        f"cores: {'met' if r['sim_h_per_h_2'] >= TARGET_SIM_H else 'NOT met'}; "
        f"{r['sim_h_per_h_2'] / TARGET_SIM_H:.2f}x the target)"
    )
    print(
        f"machine  : 2 CPU-bound processes vs 1 scale {r['ceiling_before']:.2f}x just before the 2-worker run, "
        f"{r['ceiling_after']:.2f}x just after (2.0 when both cores are free); load average "
        f"{r['load_start']:.2f} at the start"
    )
    print(
        f"records  : 1 worker and 2 workers {'identical' if r['identical'] else 'DIFFER'}; "
        f"{len(r['errors'])} run(s) failed" + "".join(f"\n  {e}" for e in r["errors"][:5])
    )
    if args.json:
        table, checks = rows(r)
        args.json.write_text(json.dumps({"bench": "campaign", "rows": table, "checks": checks, "raw": r}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
