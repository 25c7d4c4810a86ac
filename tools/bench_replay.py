#!/usr/bin/env python3
"""Benchmark: offline replay throughput, all-in, against python-can's bare log reader.

Measures, on the same candump -L file, in the same run:

* ``for m in can.LogReader(path): pass`` — the standard reader's own parsing, frames/s;
* ``ecu-fdi replay`` all-in (read, decode, check, step, evaluate, encode outputs), frames/s;
* the ratio (target: replay >= 0.5 x the bare reader, and >= 10 x a full 1 Mbit/s bus,
  ~9,000 frames/s);
* the core's cost per step and the Kalman filter's cost per step.

The trace is made by the plant (``--scenario``, default the paper's Fig. 16 run) unless
``--trace`` names one. Prints figures; asserts nothing (timing belongs here, not in tests).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parent.parent


def make_trace(scenario_path: Path, out: Path) -> int:
    from ecu_fdi.contract.logio import CandumpWriter
    from plant_sim.runner import PlantSession
    from plant_sim.scenario import load_scenario

    session = PlantSession(load_scenario(scenario_path))
    n = 0
    with CandumpWriter(out) as w:
        while not session.done:
            for f in session.advance():
                w.write(f)
                n += 1
    return n


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


#: frames/s of a 1 Mbit/s bus full of the shortest 8-byte standard frames (nominal, not measured)
FULL_BUS_FPS = 9009


def rows(fig: dict) -> tuple[list[dict], list[dict]]:
    """Table rows and checks for tools/bench_all.py."""
    full, bare = fig["fps_replay"], fig["fps_logreader"]
    return [
        {
            "figure": "replay all-in vs bare can.LogReader",
            "unit": "frames/s",
            "ours": full,
            "peer": bare,
            "ratio": full / bare,
            "target": ">= 0.5x LogReader",
            "met": full / bare >= 0.5,
        },
        {
            "figure": "replay vs a full 1 Mbit/s bus (nominal)",
            "unit": "frames/s",
            "ours": full,
            "peer": FULL_BUS_FPS,
            "ratio": full / FULL_BUS_FPS,
            "target": ">= 10x a full bus",
            "met": full / FULL_BUS_FPS >= 10.0,
        },
    ], []


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trace", type=Path, help="candump -L log to replay (default: generate one from --scenario)")
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper_fig16.toml")
    ap.add_argument("--repeat", type=int, default=3, help="take the best of N runs (default 3)")
    ap.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON to PATH")
    args = ap.parse_args(argv)

    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.core.ecu import Ecu
    from ecu_fdi.shell.replay import replay

    tmp = None
    trace = args.trace
    if trace is None:
        tmp = tempfile.TemporaryDirectory()
        trace = Path(tmp.name) / "bench.log"
        print(f"generating trace from {args.scenario.name} ...", file=sys.stderr)
        make_trace(args.scenario, trace)
    n_lines = sum(1 for _ in open(trace))

    def bare():
        for _m in can.LogReader(str(trace)):
            pass

    def ours_read_only():
        for _f in read_trace(trace):
            pass

    results = {}

    def full():
        ecu = Ecu()
        results["res"] = replay(read_trace(trace), ecu, keep_frames=False)
        results["ecu"] = ecu

    t_bare = best_of(bare, args.repeat)
    t_read = best_of(ours_read_only, args.repeat)
    t_full = best_of(full, args.repeat)
    ticks = results["res"].ticks

    # Per-step costs: time the core alone on recorded tick inputs, and the filter alone.
    ecu = Ecu()
    inputs = []
    from ecu_fdi.core.ecu import FrameClock

    clock = FrameClock(ecu.dt)
    for f in read_trace(trace):
        for t in clock.due(f.timestamp):
            inputs.append(ecu.receiver.tick_input(t))
        ecu.on_frame(f)
    core = Ecu().core
    t0 = time.perf_counter()
    for inp in inputs:
        core.step(inp)
    core_us = (time.perf_counter() - t0) / len(inputs) * 1e6
    import numpy as np

    bank = core.residuals.bank  # the one Kalman bank of all residual channels
    z = np.zeros(bank.x.shape[1])
    u = np.zeros(bank.x.shape[1])
    mask = np.ones_like(z, dtype=bool)
    reps = 20000
    t0 = time.perf_counter()
    for _ in range(reps):
        bank.predict(u)
        bank.update(z, mask)
    filt_us = (time.perf_counter() - t0) / reps * 1e6
    n_channels = bank.x.shape[1]

    fps_bare, fps_read, fps_full = n_lines / t_bare, n_lines / t_read, n_lines / t_full
    print(f"trace: {trace.name}, {n_lines:,} frames, {ticks:,} ECU ticks")
    print(f"bare can.LogReader          : {fps_bare:12,.0f} frames/s")
    print(f"our candump reader alone    : {fps_read:12,.0f} frames/s  ({fps_read / fps_bare:.2f} x LogReader)")
    print(
        f"replay all-in               : {fps_full:12,.0f} frames/s  ({fps_full / fps_bare:.2f} x LogReader; target "
        ">= 0.5)"
    )
    print(
        f"                              {fps_full / FULL_BUS_FPS:12.1f} x a full 1 Mbit/s bus "
        f"({FULL_BUS_FPS:,} frames/s; target >= 10)"
    )
    print(f"core step (residuals, evaluation, Dem, TX): {core_us:8.1f} us/step")
    print(f"Kalman filter step ({n_channels} channels)           : {filt_us:8.2f} us/step")
    if args.json:
        fig = {
            "trace": str(trace) if tmp is None else None,
            "frames": n_lines,
            "ticks": ticks,
            "fps_logreader": fps_bare,
            "fps_reader": fps_read,
            "fps_replay": fps_full,
            "core_us": core_us,
            "kalman_us": filt_us,
            "n_channels": n_channels,
        }
        table, checks = rows(fig)
        args.json.write_text(json.dumps({"bench": "replay", "rows": table, "checks": checks, "raw": fig}, indent=1))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
