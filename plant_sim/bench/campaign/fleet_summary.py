"""The numbers of a fleet report: learning per car, load per trip, road A apart, the targets.

:func:`summarise_fleet` turns the car records (:func:`~.fleet_run.learn_car`) and the trip
records (:func:`~.fleet_run.execute_trip`) into numbers only, JSON-able and deterministic.
**Definitions** (on top of :mod:`plant_sim.bench.campaign.summary`, whose figures the fleet
report has too, as ``body``):

* ``body``: every figure of a campaign report (:func:`~.summary.summarise`: rates with Wilson
  intervals by component, delays, estimate errors, false alarms per hour with the Poisson
  bound, smallest change, confusion, per road and manoeuvre, failed runs) over the trips on
  roads **B-D** (the ok trips of road A are left out of it; failed trips are in it).
* ``road_a``: the faulty trips on road A, each *correct* (isolated), *no verdict* (missed: the
  tests did not complete or did not conclude), *imprecise* (only candidate sets, each
  containing the faulty part) or *wrong* (another part named alone, or a candidate set
  without the faulty part); and the false alarms of its healthy driving, which are wrong
  verdicts too. There, "not completed" is allowed and a wrong verdict is not.
* ``false_alarms_all_roads``: false alarms (:mod:`~.run` scoring: a C-code episode opening in
  healthy driving) over the healthy driving of every ok trip, roads A-D: the figure of the
  target.
* ``learning``: per car, ``learned / true - 1`` of every Ks and Bs (and the learning's
  1-sigma when it reports one); over the learned cars: the largest ``|error|`` of the
  springs, the 95th percentile of ``|error|`` of the dampers and the share within +-2 %;
  ``Ks_abs_z``, ``Bs_abs_z``: ``|error| / sigma``, whether the learning knows its own
  accuracy (the ECU widens its tests by that sigma: a z far above 2 is an overconfident
  baseline).
* ``load``: per trip, the ECU's last load estimate against the payload's truth
  (:func:`~.fleet_run.load_error`): mass error in % of the loaded sprung mass, CoG x and y
  errors in cm; over the trips with an estimate: median and 95th percentile of each ``|error|``.
* ``size_bins``: per family, correct isolation (Wilson) and isolation delay (median, p95) by
  ``|change|`` (relative to the car as built) in :data:`SIZE_EDGES`, roads B-D.
* ``by_road``: all classes, A included; ``by_manoeuvre``: a trip counts under every
  manoeuvre kind its drive has (``cruise``: none).
* ``targets``: the issue's table, each with its value and ``met`` (True / False; no data is
  not met): see :func:`targets`.
* ``limit``: the tests' decisions (dampers within 60 s and 5 min, the damper estimate) and the
  efficiency against Lorden's bound per component (:mod:`~.limit_summary`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.names import COMPONENTS
from plant_sim.bench.campaign.fleet import FleetSpec
from plant_sim.bench.campaign.limit_summary import limit_summary
from plant_sim.bench.campaign.sensor_score import sensor_targets, summarise_sensor
from plant_sim.bench.campaign.summary import _fa_rate, _groups, _quantiles, _rate, summarise

#: |change| bin edges per family (relative to the car as built)
SIZE_EDGES = {"spring": (0.03, 0.05, 0.10, 0.20, 0.30), "damper": (0.10, 0.20, 0.40, 0.60)}
FAMILY_PREFIX = {"spring": "Ks", "damper": "Bs"}
#: rows of the issue's targets table: (key, figure, target)
TARGET_ROWS = (
    ("false_alarms", "false alarms, healthy driving", "0 in >= 10 h (95 % upper bound <= 0.3 per hour)"),
    ("springs_5", "springs, abs change >= 5 %, roads B-D", ">= 99 % correct isolation, delay p95 <= 1 s"),
    ("springs_3", "springs, abs change >= 3 %, roads B-D", ">= 95 % correct isolation"),
    ("spring_estimate", "spring estimate error", "<= 0.5 pp median"),
    ("baseline", "learned baseline", "Ks ±0.5 % (every spring), Bs ±2 % (95 % of dampers)"),
    ("load", "load", "mass ±0.5 %, CoG x/y ±1 cm (p95 over trips)"),
)


@dataclass(frozen=True)
class _BodyView:
    """What :func:`~.summary.summarise` reads of a spec, for a fleet."""

    name: str
    description: str
    seed: int
    source: object
    duration_s: float
    n_runs: int
    components: tuple[str, ...]
    fault: object


@dataclass(frozen=True)
class _SizeRange:
    size: tuple[float, float]


def body_view(spec: FleetSpec, mean_duration_s: float) -> _BodyView:
    lo = min(spec.fault.spring_size[0], spec.fault.damper_size[0])
    hi = max(spec.fault.spring_size[1], spec.fault.damper_size[1])
    return _BodyView(
        spec.name,
        spec.description,
        spec.seed,
        spec.source,
        mean_duration_s,
        spec.n_runs,
        spec.components,
        _SizeRange((lo, hi)),
    )


def _road(r: dict) -> str:
    return str(((r.get("params") or {}).get("road") or {}).get("class", "?"))


def _ok(records: Sequence[dict]) -> list[dict]:
    return [r for r in records if r.get("status") == "ok"]


def _abs_q(values: list[float]) -> dict:
    a = [abs(v) for v in values]
    q = _quantiles(a)
    return {**q, "max": max(a) if a else None}


def learning_summary(cars: Sequence[dict]) -> dict:
    rows = []
    ks_err: list[float] = []
    bs_err: list[float] = []
    z: dict[str, list[float]] = {"Ks": [], "Bs": []}
    for c in sorted(cars, key=lambda r: r["car"]):
        err = c.get("learned_error") or {}
        sig = c.get("learned_sigma") or {}
        if c["status"] == "ok":
            for k, e in err.items():
                if sig.get(k):
                    z[k[:2]].append(abs(e) / sig[k])
        rows.append(
            {
                "car": c["car"],
                "status": c["status"],
                "method": (c.get("learn") or {}).get("method"),
                "message": (c.get("learn") or {}).get("message") or c.get("error"),
                "error_pct": {k: 100.0 * v for k, v in err.items()},
                "sigma_pct": {k: 100.0 * v for k, v in (c.get("learned_sigma") or {}).items()} or None,
            }
        )
        if c["status"] == "ok":
            ks_err += [100.0 * err[k] for k in COMPONENTS if k.startswith("Ks")]
            bs_err += [100.0 * err[k] for k in COMPONENTS if k.startswith("Bs")]
    bs_abs = np.abs(bs_err)
    return {
        "cars": len(cars),
        "learned": sum(c["status"] == "ok" for c in cars),
        "not_learned": sum(c["status"] == "not_learned" for c in cars),
        "failed": sum(c["status"] == "error" for c in cars),
        "Ks_abs_error_pct": _abs_q(ks_err),
        "Bs_abs_error_pct": _abs_q(bs_err),
        "Ks_within_0.5pct": float(np.mean(np.abs(ks_err) <= 0.5)) if ks_err else None,
        "Bs_within_2pct": float(np.mean(bs_abs <= 2.0)) if bs_err else None,
        # |error| / the learning's own 1-sigma: about 1 (p95 about 2) when the learning knows its accuracy
        "Ks_abs_z": _abs_q(z["Ks"]),
        "Bs_abs_z": _abs_q(z["Bs"]),
        "per_car": rows,
    }


def load_summary(ok: Sequence[dict]) -> dict:
    rows = []
    for r in ok:
        load = r["outcome"].get("load") or {}
        rows.append(
            {
                "index": r["index"],
                "car": r.get("car"),
                "trip": r.get("trip"),
                "payload_kg": (load.get("truth") or {}).get("payload_kg"),
                "mass_error_pct": load.get("mass_error_pct"),
                "cog_x_error_cm": load.get("cog_x_error_cm"),
                "cog_y_error_cm": load.get("cog_y_error_cm"),
                "estimated_s": load.get("estimated_s"),
                "source": load.get("source"),
            }
        )
    have = [x for x in rows if x["mass_error_pct"] is not None]
    return {
        "trips": len(rows),
        "estimated": len(have),
        "without_estimate": len(rows) - len(have),
        "mass_abs_error_pct": _abs_q([x["mass_error_pct"] for x in have]),
        "cog_x_abs_error_cm": _abs_q([x["cog_x_error_cm"] for x in have]),
        "cog_y_abs_error_cm": _abs_q([x["cog_y_error_cm"] for x in have]),
        "time_to_estimate_s": _quantiles([x["estimated_s"] for x in have if x["estimated_s"] is not None]),
        "per_trip": rows,
    }


def _class_a_verdict(r: dict) -> str:
    o, comp = r["outcome"], r["params"]["component"]
    if o["isolated"]:
        return "correct"
    if o["reported"] is None:
        return "no_verdict"
    if o["reported"] == "ambiguous":
        onset, end = r["params"]["onset_s"], r["params"]["end_s"]
        window = [d for d in o["detections"] if onset <= d["t"] <= end]
        return "imprecise" if all(comp in d["candidates"] for d in window) else "wrong"
    return "wrong"


def road_a_summary(ok_a: Sequence[dict]) -> dict:
    faulty = [r for r in ok_a if r["params"]["component"] is not None]
    verdicts = {"correct": 0, "no_verdict": 0, "imprecise": 0, "wrong": 0}
    wrong_trips = []
    for r in faulty:
        v = _class_a_verdict(r)
        verdicts[v] += 1
        if v == "wrong":
            wrong_trips.append(r["index"])
    alarms = [(r["index"], a) for r in ok_a for a in r["outcome"]["false_alarms"]]
    hours = sum(float(r["outcome"]["exposure_s"]) for r in ok_a) / 3600.0
    return {
        "trips": len(ok_a),
        "faulty": len(faulty),
        "verdicts": verdicts,
        "isolation": _rate(verdicts["correct"], len(faulty)),
        "false_alarms": _fa_rate(len(alarms), hours),
        "exposure_h": hours,
        "wrong_verdicts": verdicts["wrong"] + len(alarms),
        "wrong_trips": sorted(set(wrong_trips) | {i for i, _ in alarms}),
    }


def size_bins(ok_bd: Sequence[dict]) -> dict:
    out = {}
    for fam, edges in SIZE_EDGES.items():
        runs = [r for r in ok_bd if (r["params"]["component"] or "").startswith(FAMILY_PREFIX[fam])]
        bins = []
        for lo, hi in zip(edges, edges[1:]):
            last = hi == edges[-1]
            members = [
                r["outcome"]
                for r in runs
                if lo <= abs(r["params"]["change"]) < hi or (last and abs(r["params"]["change"]) == hi)
            ]
            iso = [o for o in members if o["isolated"]]
            bins.append(
                {
                    "lo": lo,
                    "hi": hi,
                    "isolation": _rate(len(iso), len(members)),
                    "detection": _rate(sum(bool(o["detected"]) for o in members), len(members)),
                    "isolation_delay_s": _quantiles([o["isolation_delay_s"] for o in iso]),
                }
            )
        out[fam] = bins
    return out


def _spring_trips(ok_bd: Sequence[dict], min_size: float) -> list[dict]:
    return [
        r
        for r in ok_bd
        if (r["params"]["component"] or "").startswith("Ks") and abs(r["params"]["change"]) >= min_size - 1e-12
    ]


def _manoeuvres(r: dict) -> list[str]:
    events = ((r.get("params") or {}).get("drive") or {}).get("events") or []
    kinds = sorted({e["kind"] for e in events})
    return kinds or ["cruise"]


def by_manoeuvre(ok: Sequence[dict]) -> list[dict]:
    kinds = sorted({k for r in ok for k in _manoeuvres(r)})
    out = []
    for k in kinds:
        members = [r for r in ok if k in _manoeuvres(r)]
        g = _groups(members, lambda p, k=k: k)
        out += g
    return out


def targets(s: dict, ok_all: Sequence[dict], ok_bd: Sequence[dict]) -> list[dict]:
    """The issue's targets table: value and met per row (no data: not met)."""
    rows: dict[str, dict] = {}
    fa = s["false_alarms_all_roads"]
    hours = fa["hours"]
    k = fa["all"]["events"]
    upper = fa["all"]["upper95_per_hour"]
    rows["false_alarms"] = {
        "value": f"{k} in {hours:.2f} h (95 % upper bound {'—' if upper is None else f'{upper:.3g}'} per hour)",
        "met": bool(k == 0 and hours >= 10.0 and upper is not None and upper <= 0.3),
        "note": "" if hours >= 10.0 else f"exposure {hours:.2f} h < 10 h: not enough healthy driving to show it",
    }
    for key, size, need_rate, need_delay in (("springs_5", 0.05, 0.99, 1.0), ("springs_3", 0.03, 0.95, None)):
        runs = _spring_trips(ok_bd, size)
        iso = [r["outcome"] for r in runs if r["outcome"]["isolated"]]
        rate = _rate(len(iso), len(runs))
        delay = _quantiles([o["isolation_delay_s"] for o in iso])
        met = rate["rate"] is not None and rate["rate"] >= need_rate
        value = (
            "no trips"
            if not runs
            else f"{len(iso)}/{len(runs)} = {100 * rate['rate']:.1f} % [{100 * rate['ci95'][0]:.1f}, "
            f"{100 * rate['ci95'][1]:.1f}]"
        )
        if need_delay is not None:
            met = met and delay["p95"] is not None and delay["p95"] <= need_delay
            p95 = "—" if delay["p95"] is None else f"{delay['p95']:.2f} s"
            value += f", isolation delay p95 {p95}"
        demonstrated = rate["ci95"] is not None and rate["ci95"][0] >= need_rate
        rows[key] = {
            "value": value,
            "met": bool(met),
            "note": "95 % lower bound clears the target" if demonstrated else "95 % lower bound below the target",
            "rate": rate,
            "isolation_delay_s": delay,
        }
    errs = [
        100.0 * r["outcome"]["est_error"]
        for r in ok_bd
        if (r["params"]["component"] or "").startswith("Ks") and r["outcome"].get("est_error") is not None
    ]
    built = [
        100.0 * (r["outcome"]["estimated_change"] - r["params"]["change"])
        for r in ok_bd
        if (r["params"]["component"] or "").startswith("Ks") and r["outcome"].get("estimated_change") is not None
    ]
    med = float(np.median(np.abs(errs))) if errs else None
    med_built = float(np.median(np.abs(built))) if built else None
    rows["spring_estimate"] = {
        "value": "no estimates" if med is None else f"median |error| {med:.2f} pp over {len(errs)} trips",
        "met": med is not None and med <= 0.5,
        "note": "vs the car's learned calibration (what the ECU can know)"
        + ("" if med_built is None else f"; vs the car as built {med_built:.2f} pp"),
    }
    lrn = s["learning"]
    ks_max = lrn["Ks_abs_error_pct"]["max"]
    bs_share = lrn["Bs_within_2pct"]
    all_learned = lrn["learned"] == lrn["cars"]
    rows["baseline"] = {
        "value": (
            "no learned car"
            if ks_max is None
            else f"Ks max |error| {ks_max:.2f} %, Bs within ±2 %: {100 * bs_share:.1f} % "
            f"(p95 |error| {lrn['Bs_abs_error_pct']['p95']:.2f} %), {lrn['learned']}/{lrn['cars']} cars learned"
        ),
        "met": bool(all_learned and ks_max is not None and ks_max <= 0.5 and bs_share is not None and bs_share >= 0.95),
        "note": "" if all_learned else "every car must learn",
    }
    ld = s["load"]
    m95, x95, y95 = (ld[k]["p95"] for k in ("mass_abs_error_pct", "cog_x_abs_error_cm", "cog_y_abs_error_cm"))
    rows["load"] = {
        "value": (
            "no load estimate"
            if m95 is None
            else f"p95 |error|: mass {m95:.2f} %, CoG x {x95:.2f} cm, CoG y {y95:.2f} cm over {ld['estimated']} trips"
        ),
        "met": bool(m95 is not None and ld["without_estimate"] == 0 and m95 <= 0.5 and x95 <= 1.0 and y95 <= 1.0),
        "note": "" if ld["without_estimate"] == 0 else f"{ld['without_estimate']} trips without an estimate",
    }
    return [{"key": key, "figure": fig, "target": tgt, **rows[key]} for key, fig, tgt in TARGET_ROWS]


def summarise_fleet(
    spec: FleetSpec, cars: Sequence[dict], records: Sequence[dict], factors: Sequence[float] | None = None
) -> dict:
    """The fleet's figures (module docstring), JSON-able and free of timing."""
    ok = _ok(records)
    ok_a = [r for r in ok if _road(r) == "A"]
    ok_bd = [r for r in ok if _road(r) != "A"]
    body_records = [r for r in records if not (r.get("status") == "ok" and _road(r) == "A")]
    durations = [float(r["params"]["duration_s"]) for r in ok]
    mean_duration = float(np.mean(durations)) if durations else 0.0
    body = summarise(body_view(spec, mean_duration), body_records, factors)
    exposure = float(sum(float(r["outcome"]["exposure_s"]) for r in ok))
    alarms = [a for r in ok for a in r["outcome"]["false_alarms"]]
    features: dict[str, bool] = {}
    for r in [*cars, *records]:
        for k, v in ((r.get("params") or {}).get("plant_features") or {}).items():
            features[k] = features.get(k, True) and bool(v)
    applied: dict[str, bool] = {}
    for c in cars:
        for k, v in ((c.get("params") or {}).get("tolerance_applied") or {}).items():
            applied[k] = applied.get(k, True) and bool(v)
    s = {
        "fleet": {
            "name": spec.name,
            "description": spec.description,
            "seed": spec.seed,
            "spec": None if spec.source is None else str(spec.source),
            "cars": spec.fleet.cars,
            "trips_per_car": spec.fleet.trips_per_car,
            "planned_trips": spec.n_runs,
            "trips": len(records),
            "ok_trips": len(ok),
            "faulty_trips": sum(r["params"]["component"] is not None for r in ok),
            "healthy_trips": sum(r["params"]["component"] is None for r in ok),
            "driving_h": sum(durations) / 3600.0,
            "learn_method": spec.learn.method,
            "learn_duration_s": spec.learn.duration_s,
            "plant_features": features,
            "tolerance_applied": applied,
        },
        "learning": learning_summary(cars),
        "load": load_summary(ok),
        "road_a": road_a_summary(ok_a),
        "false_alarms_all_roads": {
            "exposure_s": exposure,
            "hours": exposure / 3600.0,
            "all": _fa_rate(len(alarms), exposure / 3600.0),
        },
        "size_bins": size_bins(ok_bd),
        "by_road": _groups(ok, lambda p: str((p.get("road") or {}).get("class", "?"))),
        "by_manoeuvre": by_manoeuvre(ok),
        "failed_cars": [
            {"car": c["car"], "status": c["status"], "error": c.get("error", "unknown error")}
            for c in cars
            if c["status"] != "ok"
        ],
        "body": body,
    }
    s["targets"] = targets(s, ok, ok_bd)
    s["limit"] = limit_summary(ok_bd)
    if spec.sensor_fault.fraction > 0:  # sensor_score.py
        s["sensor_faults"] = summarise_sensor(ok)
        s["targets"] += sensor_targets(s["sensor_faults"], s["false_alarms_all_roads"])
    return s
