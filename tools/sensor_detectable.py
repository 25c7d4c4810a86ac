#!/usr/bin/env python3
"""Which sensor faults of which size the ECU reports, on a scenario (docs/method.md#per-channel-and-kind).

For each ``SIGNAL:KIND:SIZE`` the scenario runs with that sensor fault from ``--onset`` to
the end, its frames straight into the ECU (no bus), and the line says which DTCs were
confirmed after the onset, whether one names the channel (its own C1Bxx, or for a dropout
its node's U code) and whether a component was blamed alone (C1A1x / C1A2x)::

    python tools/sensor_detectable.py scenarios/nominal.toml SpringForce_FR:offset:150 BodyVz:offset:0.012

Deterministic (the scenario's seed); about 0.3 s of one core per simulated second.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def run(scenario_path: Path, signal: str, kind: str, size: float, onset: float, duration: float | None) -> dict:
    from ecu_fdi.contract.dbc import default_database
    from ecu_fdi.contract.uds import CONFIRMED_DTC, dtc_to_str
    from ecu_fdi.core.ecu import Ecu, FrameTicker
    from plant_sim.bench.campaign.sensor_score import _names_channel
    from plant_sim.runner import PlantSession
    from plant_sim.scenario import SensorFaultSpec, load_scenario

    sc = load_scenario(scenario_path)
    fault = SensorFaultSpec(signal, kind, size, onset)
    sc = dataclasses.replace(sc, duration_s=duration or sc.duration_s, sensor_faults=(fault,))
    sc.validate(str(scenario_path))
    db = default_database()
    plant = PlantSession(sc, db=db)
    ticker = FrameTicker(Ecu(None, db))
    confirmed: dict[str, float] = {}
    while not plant.done:
        for f in plant.advance():
            for out in ticker.feed(f):
                for e in out.events:
                    code = dtc_to_str(e.dtc)
                    if e.status & CONFIRMED_DTC and code not in confirmed:
                        confirmed[code] = out.t
    after = {c: t for c, t in confirmed.items() if t >= onset}
    naming = sorted((t, c) for c, t in after.items() if _names_channel(c, signal, kind))
    return {
        "confirmed_after_onset": sorted(after),
        "detected": bool(naming),
        "delay_s": naming[0][0] - onset if naming else None,
        "blamed_alone": sorted(c for c in after if c[:4] in ("C1A1", "C1A2")),
        "before_onset": sorted(c for c, t in confirmed.items() if t < onset),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("faults", nargs="+", metavar="SIGNAL:KIND:SIZE")
    ap.add_argument("--onset", type=float, default=8.0, help="onset of each fault, s (default 8)")
    ap.add_argument("--duration", type=float, default=None, help="cut the scenario to this, s")
    args = ap.parse_args(argv)
    from ecu_fdi.contract.errors import FdiError

    for spec in args.faults:
        try:
            signal, kind, size = spec.split(":")
            res = run(args.scenario, signal, kind, float(size), args.onset, args.duration)
        except (ValueError, FdiError) as exc:
            print(f"error: {spec}: {exc}", file=sys.stderr)
            return 2
        delay = "" if res["delay_s"] is None else f" after {res['delay_s']:.2f} s"
        print(
            f"{spec}: {'detected' + delay if res['detected'] else 'not detected'}; "
            f"blamed alone: {', '.join(res['blamed_alone']) or 'none'}; "
            f"confirmed after onset: {', '.join(res['confirmed_after_onset']) or 'none'}"
            + (f"; before onset: {', '.join(res['before_onset'])}" if res["before_onset"] else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
