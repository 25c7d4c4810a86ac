#!/usr/bin/env python3
"""Measure the smallest detectable relative change of each component.

For each of Ks1..Ks4, Bs1..Bs4 it runs that component's single-fault scenario
(``scenarios/single/<component>.toml``, road input at every wheel) through plant, virtual
bus and ECU (``plant_sim.bench.inprocess.run_virtual``), with the fault's magnitude swept upwards,
both signs, and prints the smallest magnitude that is confirmed for the right component
(never another) during the fault window, for every seed given. Prints a table; asserts
nothing.

    python tools/min_detectable.py                    # default noise, seed of the scenario
    python tools/min_detectable.py --seeds 1 2 3 --noise none
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIZES = (0.005, 0.0075, 0.01, 0.0125, 0.015, 0.02, 0.025, 0.03, 0.04, 0.05)


def isolated(component: str, change: float, seed: int | None, noise: str) -> tuple[bool, float | None]:
    from plant_sim.bench.inprocess import run_virtual
    from plant_sim.scenario import load_scenario

    base = load_scenario(ROOT / "scenarios" / "single" / f"{component.lower()}.toml")
    fault = dataclasses.replace(base.faults[0], change=change)
    res = run_virtual(dataclasses.replace(base, faults=(fault,)), noise=noise, seed=seed)
    det, other = res.dtcs.detections(), res.dtcs.other_dtcs()
    ok = bool(det) and not other and all(d["component"] == component for d in det)
    ok = ok and fault.start_s < det[0]["detected_s"] < fault.end_s
    return ok, (det[0]["detected_s"] - fault.start_s) if ok else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--components", nargs="*", default=["Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4"])
    ap.add_argument("--seeds", nargs="*", type=int, default=[None], help="noise seeds (default: the scenario's)")
    ap.add_argument("--noise", choices=("default", "none"), default="default")
    args = ap.parse_args()
    print(
        f"smallest |change| confirmed for the right component within the window (noise {args.noise}, seeds "
        f"{args.seeds})"
    )
    print(f"{'component':10} {'decrease':>10} {'latency':>9} {'increase':>10} {'latency':>9}")
    for comp in args.components:
        row = [comp]
        for sign in (-1.0, 1.0):
            found = None
            for size in SIZES:
                results = [isolated(comp, sign * size, seed, args.noise) for seed in args.seeds]
                if all(ok for ok, _ in results):
                    found = (size, max(lat for _, lat in results))
                    break
                print(f"  {comp} {sign * size:+.4f}: not isolated for every seed", file=sys.stderr)
            row += [f"{found[0] * 100:.2f} %" if found else "> 5 %", f"{found[1]:.2f} s" if found else "-"]
        print(f"{row[0]:10} {row[1]:>10} {row[2]:>9} {row[3]:>10} {row[4]:>9}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
