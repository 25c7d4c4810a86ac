#!/usr/bin/env python3
"""Benchmark: real-time factor of the plant (simulated s per wall s), with frame emission on.

Ours: a :class:`plant_sim.runner.PlantSession` over a 25 s scenario (default
``scenarios/paper_fig16.toml``) at the default step (RK4, 1 ms), emitting every sensor
frame of the DBC (noise, quantisation, E2E counter and CRC, ``Frame`` objects); with
``--bus virtual`` each frame is also sent on a python-can virtual bus.

Peer, in the same run: CommonRoad's multi-body model
(``vehiclemodels.vehicle_dynamics_mb.vehicle_dynamics_mb``, 29 states,
``parameters_vehicle2`` = BMW 320i, ``init_mb``) under the same classical RK4 at 1 kHz in
a Python loop, driven through the same steering manoeuvre (as a steering rate) with a
constant acceleration. The peer emits no frames; it gets the integrator only.

numba's first-run cost (compile, or load from its cache: the kernels are ``cache=True``) is
measured separately before the timed runs, printed with how many kernels came from the
cache, and excluded; ``--cold-compile`` also times a first run with an empty numba cache
in a subprocess (what a fresh checkout pays once).

Targets: ours >= 20x CommonRoad MB (the ratio of the real-time factors, both measured in
this run; issue "Speed", item 2) and ours >= 20x real time. Figures vary with the load of
the machine; the ratio, measured in one run, much less than either factor.

    .venv/bin/python tools/bench_plant.py [--scenario PATH] [--peer-duration S] [--bus virtual] [--repeat N]
                                          [--cold-compile] [--json PATH]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCENARIO = ROOT / "scenarios" / "paper_fig16.toml"
#: targets: ours / CommonRoad MB, and ours in x real time
TARGET_RATIO = 20.0
TARGET_RTF = 20.0


def numba_cache_counts() -> tuple[int, int]:
    """(kernel specialisations loaded from numba's cache, compiled) so far in this process, over the plant's kernels."""
    from plant_sim import model, packing

    hits = misses = 0
    for mod in (model, packing):
        for obj in vars(mod).values():
            stats = getattr(obj, "stats", None)
            if stats is not None and hasattr(obj, "signatures"):
                hits += sum(stats.cache_hits.values())
                misses += sum(stats.cache_misses.values())
    return hits, misses


def warm_up(scenario_path: Path) -> float:
    """Time the numba compile / cache-load: a session's first chunks, both RK4 kernels' and the packer's."""
    from plant_sim.runner import PlantSession

    t0 = time.perf_counter()
    for path in (scenario_path, ROOT / "scenarios" / "iso8608_c.toml"):  # the plain and the distance-road RK4
        warm = PlantSession(path)
        for _ in range(2 * warm.chunk_samples + 1):
            warm.advance()
    return time.perf_counter() - t0


def cold_compile(scenario_path: Path) -> float:
    """The first-run cost with an empty numba cache, in a subprocess (s)."""
    with tempfile.TemporaryDirectory(prefix="bench_plant_numba_") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(ROOT)}
        code = (
            "import sys; from pathlib import Path; sys.path.insert(0, sys.argv[2]); "
            "import bench_plant as b; import plant_sim.runner; print(b.warm_up(Path(sys.argv[1])))"
        )
        out = subprocess.run(
            [sys.executable, "-c", code, str(scenario_path), str(Path(__file__).resolve().parent)],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    return float(out.stdout.strip().splitlines()[-1])


def bench_ours(scenario_path: Path, bus_name: str | None, repeat: int) -> dict:
    from plant_sim.runner import PlantSession
    from plant_sim.scenario import load_scenario

    scenario = load_scenario(scenario_path)
    # compile / cache-load of the numba code, outside the measurement
    import plant_sim.packing  # noqa: F401  (imported, not yet compiled: the warm-up alone is timed)

    compile_s = warm_up(scenario_path)
    cache_hits, cache_misses = numba_cache_counts()

    bus = send = None
    if bus_name:
        import can

        from ecu_fdi.contract.frame import to_message

        bus = can.Bus(interface=bus_name, channel="bench_plant", ignore_config=True)
        send = bus.send
    best = math.inf
    frames = 0
    try:
        for _ in range(repeat):
            session = PlantSession(scenario)
            t0 = time.perf_counter()
            n = 0
            while not session.done:
                out = session.advance()
                n += len(out)
                if send is not None:
                    for frame in out:
                        send(to_message(frame))
            best = min(best, time.perf_counter() - t0)
            frames = n
    finally:
        if bus is not None:
            bus.shutdown()
    return {
        "sim_s": scenario.duration_s,
        "wall_s": best,
        "rtf": scenario.duration_s / best,
        "frames": frames,
        "compile_s": compile_s,
        "numba_cache_hits": cache_hits,
        "numba_compiled": cache_misses,
        "dt": session.dt,
        "name": scenario.name,
        "steering": scenario.inputs.steering_profile,
    }


def bench_peer(duration: float, steering, dt: float = 1e-3, repeat: int = 1) -> dict:
    """CommonRoad's multi-body model over ``duration`` s, the best wall time of ``repeat`` runs
    from the same start (as ours: one run of either varied by 1.7x on this machine)."""
    from vehiclemodels.init_mb import init_mb
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
    from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb

    p = parameters_vehicle2()
    x0 = [float(v) for v in init_mb([0.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0], p)]  # 5 m/s, straight
    assert len(x0) == 29, len(x0)
    # the same manoeuvre: steering rate = slope of our piecewise-linear steering profile
    t_s = np.asarray(steering.t_s, dtype=float)
    d_s = np.asarray(steering.delta_rad, dtype=float)
    slopes = (np.diff(d_s) / np.diff(t_s)).tolist() if len(t_s) > 1 else []
    t_list = t_s.tolist()

    def steer_rate(t: float) -> float:
        i = int(np.searchsorted(t_list, t, side="right")) - 1
        return slopes[i] if 0 <= i < len(slopes) else 0.0

    accel = 0.45  # m/s^2, about our drive: 2 x 95 N m / R over the vehicle's mass
    n_steps = int(round(duration / dt))
    h2, h6 = 0.5 * dt, dt / 6.0
    f = vehicle_dynamics_mb

    # The model indexes its state element by element, so plain float lists are its fastest
    # form (about 2.4x faster than numpy arrays here): the peer gets its best case.
    def run_once() -> tuple[float, list[float]]:
        x = list(x0)
        t0 = time.perf_counter()
        for k in range(n_steps):
            t = k * dt
            u = [steer_rate(t + h2), accel]  # input held over the step (evaluated at its midpoint)
            k1 = f(x, u, p)
            k2 = f([a + h2 * b for a, b in zip(x, k1)], u, p)
            k3 = f([a + h2 * b for a, b in zip(x, k2)], u, p)
            k4 = f([a + dt * b for a, b in zip(x, k3)], u, p)
            # classical RK4: x += dt/6 (k1 + 2 k2 + 2 k3 + k4)
            x = [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
        return time.perf_counter() - t0, x

    wall, x = min((run_once() for _ in range(max(1, repeat))), key=lambda r: r[0])
    if not all(math.isfinite(v) for v in x):
        raise RuntimeError("peer model diverged")
    return {"sim_s": duration, "wall_s": wall, "rtf": duration / wall, "v_end": float(x[3])}


PEER_MISSING = "peer not installed: pip install '.[bench]'"


def rows(ours: dict, peer: dict | None) -> tuple[list[dict], list[dict]]:
    """Table rows and checks for tools/bench_all.py: the ratio to CommonRoad MB, the real-time factor."""
    versus = {
        "figure": "plant (frames on) vs CommonRoad MB, same RK4 1 kHz",
        "unit": "x real time",
        "ours": ours["rtf"],
        "peer": None,
        "ratio": None,
        "target": f">= {TARGET_RATIO:g}x CommonRoad MB",
        "met": None,
    }
    if peer is None:
        versus["peer_missing"] = PEER_MISSING
    else:
        ratio = ours["rtf"] / peer["rtf"]
        versus.update(peer=peer["rtf"], ratio=ratio, met=ratio >= TARGET_RATIO)
    realtime = {
        "figure": "plant real-time factor, frame emission on",
        "unit": "x real time",
        "ours": ours["rtf"],
        "peer": None,
        "ratio": None,
        "target": f">= {TARGET_RTF:g}x real time",
        "met": ours["rtf"] >= TARGET_RTF,
    }
    first = {
        "figure": "plant numba first run (excluded above)",
        "unit": "s",
        "ours": ours["compile_s"],
        "peer": None,
        "ratio": None,
        "target": "—",
        "met": None,
        "note": f"{ours['numba_compiled']} compiled, {ours['numba_cache_hits']} from the cache",
    }
    return [versus, realtime, first], []


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO, help="scenario for our plant (25 s default)")
    parser.add_argument("--peer-duration", type=float, default=10.0, help="simulated seconds of the peer (default 10)")
    parser.add_argument("--bus", choices=("virtual",), help="also send every frame on a python-can bus")
    parser.add_argument(
        "--repeat", type=int, default=3, help="runs of ours and of the peer; the best of each is reported (default 3)"
    )
    parser.add_argument(
        "--cold-compile", action="store_true", help="also time a first run with an empty numba cache (a subprocess)"
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON to PATH")
    args = parser.parse_args(argv)

    ours = bench_ours(args.scenario, args.bus, max(1, args.repeat))
    print(
        f"numba first run (excluded): {ours['compile_s']:.2f} s, {ours['numba_compiled']} kernel(s) compiled, "
        f"{ours['numba_cache_hits']} loaded from the cache"
    )
    if args.cold_compile:
        ours["cold_compile_s"] = cold_compile(args.scenario)
        print(f"numba first run with an empty cache (excluded): {ours['cold_compile_s']:.2f} s")
    print(
        f"ours : {ours['name']}, {ours['sim_s']:g} s simulated in {ours['wall_s']:.3f} s wall, "
        f"RK4 dt {ours['dt'] * 1e3:g} ms, {ours['frames']} frames emitted"
        f"{' and sent on a virtual bus' if args.bus else ''}: {ours['rtf']:.1f}x real time"
    )
    peer = None
    if importlib.util.find_spec("vehiclemodels") is None:  # the bench extra is not installed
        print(f"peer : {PEER_MISSING}")
        print(
            f"target (>= {TARGET_RTF:g}x real time): {'met' if ours['rtf'] >= TARGET_RTF else 'NOT met'}; "
            "the ratio to CommonRoad MB is not measured"
        )
    else:
        peer = bench_peer(args.peer_duration, ours["steering"], ours["dt"], args.repeat)
        print(
            f"peer : CommonRoad multi-body (29 states, BMW 320i), RK4 dt {ours['dt'] * 1e3:g} ms in Python, "
            f"{peer['sim_s']:g} s simulated in {peer['wall_s']:.3f} s wall: {peer['rtf']:.1f}x real time"
        )
        ratio = ours["rtf"] / peer["rtf"]
        print(f"ratio: ours / CommonRoad MB = {ratio:.2f}")
        print(f"target >= {TARGET_RATIO:g}x CommonRoad MB: {'met' if ratio >= TARGET_RATIO else 'NOT met'}")
        print(f"target >= {TARGET_RTF:g}x real time: {'met' if ours['rtf'] >= TARGET_RTF else 'NOT met'}")
    if args.json:
        table, checks = rows(ours, peer)
        raw = {k: v for k, v in ours.items() if k != "steering"}
        args.json.write_text(
            json.dumps(
                {"bench": "plant", "rows": table, "checks": checks, "raw": {"ours": raw, "peer": peer}}, indent=1
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
