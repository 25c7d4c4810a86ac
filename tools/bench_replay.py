#!/usr/bin/env python3
"""Benchmark: offline replay throughput, all-in and as a command, against python-can's bare reader.

Measures, on the same ``candump -L`` file (default: a 5-minute drive on an ISO 8608 class-C
road at 10 m/s, made by the plant from ``scenarios/iso8608_c.toml``; ``--trace`` names
another), in the same run:

* ``for m in can.LogReader(path): pass``: the standard reader's own parsing, frames/s (the peer);
* our candump reader alone (``read_trace``), frames/s;
* ``replay`` all-in, in process (read, decode, check, step, evaluate, encode outputs, the
  bench's DTC and residual views): frames/s, and its ratio to the bare reader (target >= 1.0x);
* the ``ecu-fdi replay`` command on the trace, start-up included (Python, imports, the DBC,
  the ECU's construction, the compiled kernels loaded from their cache), wall time against
  the bare in-process read of the same trace (target >= 0.9x), with the start-up alone
  (the same command on a 1-frame trace) printed next to it;
* the compiled kernels' first-run cost (``ecu_fdi.core.jit``: the same command with an empty
  numba cache, less the same with the cache filled) and the replay without the compiler
  (``ECU_FDI_NO_JIT=1``), whose frames must equal the compiled run's (a check);
* the core's cost per step and the Kalman filter's cost per step.

Prints figures; asserts nothing (timing belongs here, not in tests), but a replay without
the compiler that sends other frames is a failed check (exit 1 from tools/bench_all.py).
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

import can

ROOT = Path(__file__).resolve().parent.parent


def make_trace(scenario_path: Path, out: Path, duration_s: float | None = None) -> int:
    """The plant's candump log of ``scenario_path`` (its duration, or ``duration_s``) into ``out``."""
    import tomllib

    from ecu_fdi.contract.logio import CandumpWriter
    from plant_sim.runner import PlantSession
    from plant_sim.scenario import load_scenario, scenario_from_table

    if duration_s is None:
        scenario = load_scenario(scenario_path)
    else:
        table = tomllib.loads(scenario_path.read_text())
        table["duration_s"] = duration_s
        scenario = scenario_from_table(table, str(scenario_path), source=scenario_path.resolve())
    session = PlantSession(scenario)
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
#: the `ecu-fdi` command as installed beside this interpreter (else the module it runs)
_SCRIPT = Path(sys.executable).parent / "ecu-fdi"
ECU_FDI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "ecu_fdi.shell.cli"]


def rows(fig: dict) -> tuple[list[dict], list[dict]]:
    """Table rows and checks for tools/bench_all.py."""
    full, bare = fig["fps_replay"], fig["fps_logreader"]
    cmd_ratio = fig["t_bare_read_s"] / fig["t_command_s"]
    table = [
        {
            "figure": "replay all-in vs bare can.LogReader",
            "unit": "frames/s",
            "ours": full,
            "peer": bare,
            "ratio": full / bare,
            "target": ">= 1.0x LogReader",
            "met": full / bare >= 1.0,
        },
        {
            "figure": f"ecu-fdi replay command, {fig['duration_s'] / 60:.0f}-min drive, start-up incl., vs bare read",
            "unit": "s",
            # as speeds: the ratio is the bare read's time over the command's
            "ours": fig["t_command_s"],
            "peer": fig["t_bare_read_s"],
            "ratio": cmd_ratio,
            "target": ">= 0.9x bare read",
            "met": cmd_ratio >= 0.9,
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
    ]
    checks = []
    if fig.get("no_jit_same") is not None:
        checks.append(
            {
                "check": "replay without the compiler (ECU_FDI_NO_JIT=1) sends the compiled run's frames",
                "ok": fig["no_jit_same"],
                "value": "identical" if fig["no_jit_same"] else "DIFFERENT",
            }
        )
    return table, checks


def run_command(args: list[str], env: dict | None = None) -> tuple[float, bytes]:
    """Wall time of one command and its stdout (it must succeed)."""
    t = time.perf_counter()
    out = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, check=True).stdout
    return time.perf_counter() - t, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trace", type=Path, help="candump -L log to replay (default: generate one from --scenario)")
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "iso8608_c.toml")
    ap.add_argument(
        "--duration", type=float, default=300.0, metavar="S", help="drive length made from --scenario (default 300 s)"
    )
    ap.add_argument("--repeat", type=int, default=2, help="take the best of N runs (default 2)")
    ap.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON to PATH")
    args = ap.parse_args(argv)

    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.core import jit
    from ecu_fdi.core.ecu import Ecu
    from ecu_fdi.shell.replay import replay

    tmp = tempfile.TemporaryDirectory()
    work = Path(tmp.name)
    trace = args.trace
    if trace is None:
        trace = work / "bench.log"
        print(f"generating a {args.duration:.0f} s trace from {args.scenario.name} ...", file=sys.stderr, flush=True)
        make_trace(args.scenario, trace, args.duration)
    with open(trace) as fh:
        n_lines = sum(1 for _ in fh)
        fh.seek(0)
        first_line = next(fh)
    one = work / "one.log"
    one.write_text(first_line)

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

    print("timing the bare reader, our reader, the replay all-in ...", file=sys.stderr, flush=True)
    full()  # warm: the kernels loaded from their cache, the first allocations
    t_bare = best_of(bare, args.repeat)
    t_read = best_of(ours_read_only, args.repeat)
    t_full = best_of(full, args.repeat)
    ticks = results["res"].ticks
    duration_s = ticks * Ecu().dt

    # The command, start-up included, against the bare in-process read; its start-up alone
    print("timing the ecu-fdi replay command ...", file=sys.stderr, flush=True)
    out_a, out_b = work / "a.log", work / "b.log"
    t_cmd = min(run_command([*ECU_FDI, "replay", str(trace), "--out", str(out_a)])[0] for _ in range(args.repeat))
    t_start = min(run_command([*ECU_FDI, "replay", str(one)])[0] for _ in range(args.repeat))

    # The kernels' first run (an empty numba cache) against a warm one; the replay without them
    no_jit_same = None
    t_cold = t_warm = t_nojit = None
    if jit.BACKEND == "numba":
        print("timing the kernels' first compile and the replay without the compiler ...", file=sys.stderr, flush=True)
        env = {**os.environ, "NUMBA_CACHE_DIR": str(work / "numba-cache")}
        t_cold = run_command([*ECU_FDI, "replay", str(one)], env)[0]
        t_warm = min(run_command([*ECU_FDI, "replay", str(one)], env)[0] for _ in range(args.repeat))
        t_nojit = run_command(
            [*ECU_FDI, "replay", str(trace), "--out", str(out_b)], {**os.environ, "ECU_FDI_NO_JIT": "1"}
        )[0]
        no_jit_same = out_a.read_bytes() == out_b.read_bytes()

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
    print(f"trace: {trace.name}, {n_lines:,} frames, {ticks:,} ECU ticks ({duration_s:.0f} s of driving)")
    print(f"bare can.LogReader          : {fps_bare:12,.0f} frames/s  ({t_bare:.2f} s)")
    print(f"our candump reader alone    : {fps_read:12,.0f} frames/s  ({fps_read / fps_bare:.2f} x LogReader)")
    print(
        f"replay all-in               : {fps_full:12,.0f} frames/s  ({fps_full / fps_bare:.3f} x LogReader; target "
        f">= 1.0), {duration_s / t_full:.1f} x real time"
    )
    print(
        f"                              {fps_full / FULL_BUS_FPS:12.1f} x a full 1 Mbit/s bus "
        f"({FULL_BUS_FPS:,} frames/s; target >= 10)"
    )
    print(
        f"ecu-fdi replay command      : {t_cmd:8.2f} s wall, start-up included ({t_start:.2f} s of it on a 1-frame "
        f"trace); bare in-process read {t_bare:.2f} s: {t_bare / t_cmd:.3f} x (target >= 0.9)"
    )
    if t_cold is not None:
        print(
            f"compiled kernels ({jit.BACKEND}): first run {t_cold:.2f} s vs {t_warm:.2f} s with the cache filled: "
            f"{t_cold - t_warm:.2f} s to compile, once per install"
        )
        print(
            f"without the compiler (ECU_FDI_NO_JIT=1): the command takes {t_nojit:.2f} s ({t_cmd / t_nojit:.2f} x "
            f"the compiled speed); frames {'identical' if no_jit_same else 'DIFFERENT'}"
        )
    else:
        print(f"kernels: {jit.BACKEND}")
    print(f"core step (residuals, evaluation, Dem, TX): {core_us:8.1f} us/step")
    print(f"Kalman filter step ({n_channels} channels)           : {filt_us:8.2f} us/step")
    if args.json:
        fig = {
            "trace": str(trace) if args.trace else None,
            "frames": n_lines,
            "ticks": ticks,
            "duration_s": duration_s,
            "fps_logreader": fps_bare,
            "fps_reader": fps_read,
            "fps_replay": fps_full,
            "t_bare_read_s": t_bare,
            "t_command_s": t_cmd,
            "t_startup_s": t_start,
            "t_compile_cold_s": t_cold,
            "t_compile_warm_s": t_warm,
            "t_no_jit_s": t_nojit,
            "no_jit_same": no_jit_same,
            "kernels": jit.BACKEND,
            "core_us": core_us,
            "kalman_us": filt_us,
            "n_channels": n_channels,
        }
        table, checks = rows(fig)
        args.json.write_text(json.dumps({"bench": "replay", "rows": table, "checks": checks, "raw": fig}, indent=1))
    tmp.cleanup()
    return 0 if no_jit_same is not False else 1


if __name__ == "__main__":
    sys.exit(main())
