"""``summary.md`` of a fleet: the targets, learning per car, load per trip, road A, then every
section of a campaign report over roads B-D (:func:`~.markdown.body_lines`)."""

from __future__ import annotations

from plant_sim.bench.campaign.fleet import FleetSpec
from plant_sim.bench.campaign.markdown import _pct, _per_h, _rate_cell, _s, _table, body_lines
from plant_sim.bench.campaign.sensor_score import sensor_markdown

#: per-trip load rows shown in summary.md (summary.json has all)
LOAD_ROWS_SHOWN = 40
CAR_ROWS_SHOWN = 60
FEATURE_TEXT = {
    "payload": "payloads (the plant's with_payload; composed by the campaign instead)",
    "speed_profile": "speed profiles with braking and stops (driven at a constant speed instead)",
    "roads_over_distance": "ISO 8608 roads over distance (time roads at the mean speed instead)",
}


def _f(x: float | None, fmt: str = "+.2f") -> str:
    return "—" if x is None else format(x, fmt)


def _met(row: dict) -> str:
    return "**met**" if row["met"] else "**not met**"


def limit_lines(lim: dict) -> list[str]:
    """The targets of "to the limit" and the efficiency per component (:mod:`~.limit_summary`)."""
    L = ["## To the limit: the tests' decisions and the bound", ""]
    L += _table(
        ["figure", "target", "value", "", "note"],
        [[t["figure"], t["target"], t["value"], _met(t), t["note"]] for t in lim["targets"]],
    )
    L += [
        "",
        "Decisions: a suspension DTC's testFailed (confirmed or pending), roads B-D. A damper the "
        "sequential tests found alone is pending in its trip and confirmed the next trip it fails again. "
        "Efficiency: the decision's detection delay over Lorden's bound from the trip's own information "
        "(docs/campaigns.md#the-bound).",
        "",
    ]
    rows = []
    for e in lim["efficiency"]:
        q, b, d = e["efficiency"], e["bound_s"], e["delay_s"]
        rows.append(
            [
                e["component"],
                str(e["runs"]),
                str(e["bound_not_reached"]),
                str(e["with_efficiency"]),
                _f(q["median"], ".2f"),
                _f(q["p95"], ".2f"),
                _f(e["isolation_efficiency"]["median"], ".2f"),
                _f(b["median"], ".3f"),
                _f(d["median"], ".3f"),
            ]
        )
    L += _table(
        [
            "component",
            "runs",
            "bound not reached",
            "detected",
            "efficiency median",
            "p95",
            "isolation efficiency median",
            "bound median s",
            "delay median s",
        ],
        rows,
    )
    L.append("")
    by = lim.get("decided_by") or {}
    if by:
        L.append(
            "Which test named the part first, in the correctly isolated trips (FDI_Evidence): "
            + "; ".join(f"{fam}s: " + ", ".join(f"{k} {v}" for k, v in c.items()) for fam, c in by.items())
            + "."
        )
        L.append("")
    return L


def render_fleet(spec: FleetSpec, s: dict, timing: dict | None, plots: list[str], skipped: str | None) -> str:
    fl, lrn, ld, a = s["fleet"], s["learning"], s["load"], s["road_a"]
    L: list[str] = [f"# Fleet report: {fl['name']}", ""]
    L.append(
        f"- Fleet **{fl['name']}**"
        + (f": {fl['description']}" if fl["description"] else "")
        + (f" (spec `{fl['spec']}`)" if fl["spec"] else "")
    )
    L.append(
        f"- Cars: {lrn['learned']} learned / {lrn['not_learned']} not learned / {lrn['failed']} failed of "
        f"{lrn['cars']} run ({fl['cars']} in the spec); learning: {fl['learn_method']}, "
        f"{fl['learn_duration_s']:g} s drive each"
    )
    L.append(
        f"- Trips: {fl['ok_trips']} ok of {fl['trips']} executed ({fl['planned_trips']} in the spec): "
        f"{fl['faulty_trips']} faulty, {fl['healthy_trips']} healthy; {fl['driving_h']:.2f} h of driving, "
        f"{s['false_alarms_all_roads']['hours']:.2f} h of it healthy"
    )
    L.append(f"- Spec seed: {fl['seed']}")
    missing = [FEATURE_TEXT[k] for k, v in fl["plant_features"].items() if not v and k in FEATURE_TEXT]
    not_applied = [k for k, v in fl["tolerance_applied"].items() if not v]
    if missing or not_applied:
        L.append(
            "- **Degraded plant**: the installed plant lacks "
            + "; ".join(missing + [f"per-corner {k} (its tolerance not applied)" for k in not_applied])
            + ". These figures do not yet describe the fleet the spec asks for."
        )
    L.append("")

    L += ["## Targets", ""]
    L += _table(
        ["figure", "target", "value", "", "note"],
        [[t["figure"], t["target"], t["value"], _met(t), t["note"]] for t in s["targets"]],
    )
    L += [
        "",
        "Roads B-D for the springs and the estimate; false alarms over the healthy driving of every trip, "
        "road A included. |change| is relative to the car as built. Met on the measured value; the note "
        "says whether the 95 % Wilson lower bound clears the target too. No data is not met.",
        "",
    ]

    if "limit" in s:
        L += limit_lines(s["limit"])
    L += sensor_markdown(s.get("sensor_faults"))  # sensor_score.py

    L += ["## Learned baseline per car", ""]
    comps = ("Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4")
    rows = []
    for c in lrn["per_car"][:CAR_ROWS_SHOWN]:
        err = c["error_pct"]
        rows.append([str(c["car"]), c["status"], *(_f(err.get(k)) for k in comps), c["message"] or ""])
    L += _table(["car", "status", *(f"{k} %" for k in comps), "learning says"], rows)
    if len(lrn["per_car"]) > CAR_ROWS_SHOWN:
        L += ["", f"... and {len(lrn['per_car']) - CAR_ROWS_SHOWN} more cars (summary.json has all)."]
    ks, bs = lrn["Ks_abs_error_pct"], lrn["Bs_abs_error_pct"]
    L += [
        "",
        f"Relative error learned / true - 1, in %. Over the learned cars: springs |error| median "
        f"{_f(ks['median'], '.2f')} %, p95 {_f(ks['p95'], '.2f')} %, max {_f(ks['max'], '.2f')} %; dampers "
        f"median {_f(bs['median'], '.2f')} %, p95 {_f(bs['p95'], '.2f')} %, max {_f(bs['max'], '.2f')} %; "
        f"within ±2 %: {_pct(lrn['Bs_within_2pct'])} of the dampers.",
        "",
    ]
    kz, bz = lrn["Ks_abs_z"], lrn["Bs_abs_z"]
    if kz["n"] or bz["n"]:
        L += [
            f"Error over the learning's own 1-sigma (|error| / sigma; about 1 median and 2 p95 when it knows its "
            f"accuracy, which the ECU's tests rely on): springs median {_f(kz['median'], '.1f')}, p95 "
            f"{_f(kz['p95'], '.1f')}, max {_f(kz['max'], '.1f')}; dampers median {_f(bz['median'], '.1f')}, p95 "
            f"{_f(bz['p95'], '.1f')}, max {_f(bz['max'], '.1f')}.",
            "",
        ]

    L += ["## Load estimate per trip", ""]
    mq, xq, yq = ld["mass_abs_error_pct"], ld["cog_x_abs_error_cm"], ld["cog_y_abs_error_cm"]
    L += _table(
        ["|error|", "median", "p95", "max"],
        [
            ["mass (%)", _f(mq["median"], ".2f"), _f(mq["p95"], ".2f"), _f(mq["max"], ".2f")],
            ["CoG x (cm)", _f(xq["median"], ".2f"), _f(xq["p95"], ".2f"), _f(xq["max"], ".2f")],
            ["CoG y (cm)", _f(yq["median"], ".2f"), _f(yq["p95"], ".2f"), _f(yq["max"], ".2f")],
        ],
    )
    tq = ld["time_to_estimate_s"]
    L += [
        "",
        f"{ld['estimated']} of {ld['trips']} ok trips with an estimate (the ECU's last FDI_Load with LoadState "
        f"ESTIMATED); first estimate after {_f(tq['median'], '.1f')} s median, {_f(tq['p95'], '.1f')} s p95. "
        "Mass error in % of the true loaded sprung mass; CoG: the shift from the empty car's CoG, error in cm.",
        "",
    ]
    rows = [
        [
            str(x["index"]),
            str(x["car"]),
            _f(x["payload_kg"], ".0f"),
            _f(x["mass_error_pct"]),
            _f(x["cog_x_error_cm"]),
            _f(x["cog_y_error_cm"]),
        ]
        for x in ld["per_trip"][:LOAD_ROWS_SHOWN]
    ]
    L += _table(["trip", "car", "payload kg", "mass error %", "CoG x error cm", "CoG y error cm"], rows)
    if len(ld["per_trip"]) > LOAD_ROWS_SHOWN:
        L += ["", f"... and {len(ld['per_trip']) - LOAD_ROWS_SHOWN} more trips (summary.json has all)."]
    L.append("")

    L += ["## Road class A (reported apart)", ""]
    v = a["verdicts"]
    L += _table(
        ["trips", "faulty", "correct", "no verdict", "imprecise", "wrong", "false alarms", "healthy h"],
        [
            [
                str(a["trips"]),
                str(a["faulty"]),
                str(v["correct"]),
                str(v["no_verdict"]),
                str(v["imprecise"]),
                str(v["wrong"]),
                str(a["false_alarms"]["events"]),
                f"{a['exposure_h']:.3g}",
            ]
        ],
    )
    L += [
        "",
        f"On a very good road the tests may not complete (no verdict is allowed); a wrong verdict is not: "
        f"**{a['wrong_verdicts']} wrong verdicts** (another part named alone, a candidate set without the "
        "faulty part, or a false alarm)" + (f", trips {a['wrong_trips']}" if a["wrong_trips"] else "") + ".",
        "",
    ]

    L += ["## Isolation by size, roads B-D", ""]
    rows = []
    for fam, bins in s["size_bins"].items():
        for b in bins:
            d = b["isolation_delay_s"]
            rows.append(
                [
                    fam,
                    f"{100 * b['lo']:g}–{100 * b['hi']:g} %",
                    str(b["isolation"]["n"]),
                    _rate_cell(b["detection"]),
                    _rate_cell(b["isolation"]),
                    _s(d["median"]),
                    _s(d["p95"]),
                ]
            )
    L += _table(
        ["family", "|change|", "n", "detection", "correct isolation", "isolation delay p50 (s)", "p95 (s)"], rows
    )
    L += ["", "|change| relative to the car as built; brackets: 95 % Wilson interval.", ""]

    for key, label in (("by_road", "road class (A-D)"), ("by_manoeuvre", "manoeuvre")):
        L += [f"## Per {label}", ""]
        L += _table(
            [label, "faulty n", "detection", "isolation", "false alarms", "healthy h", "FA per hour (95 % upper)"],
            [
                [
                    g["group"],
                    str(g["detection"]["n"]),
                    _pct(g["detection"]["rate"]),
                    _pct(g["isolation"]["rate"]),
                    str(g["false_alarms"]),
                    f"{g['exposure_h']:.3g}",
                    _fa_cell(g),
                ]
                for g in s[key]
            ],
        )
        L.append("")
    L += ["A trip counts under every manoeuvre its drive has (cruise: none).", ""]

    if s["failed_cars"]:
        L += ["## Cars not learned", ""]
        L += _table(["car", "status", "why"], [[str(c["car"]), c["status"], c["error"]] for c in s["failed_cars"]])
        L += ["", "Their trips are failed runs (below): no trip is diagnosed without its car's baseline.", ""]

    L += ["# Every campaign figure, roads B-D", ""]
    L += body_lines(spec, s["body"], timing, plots, skipped)
    return "\n".join(L) + "\n"


def _fa_cell(g: dict) -> str:
    from plant_sim.bench.campaign.summary import poisson_upper

    h = g["exposure_h"]
    if h <= 0:
        return "—"
    return f"{_per_h(g['false_alarms'] / h)} (≤ {_per_h(poisson_upper(g['false_alarms'], h))})"
