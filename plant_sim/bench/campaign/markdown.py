"""``summary.md`` of a campaign: the numbers of :mod:`~plant_sim.bench.campaign.summary` as tables."""

from __future__ import annotations

from collections.abc import Sequence

from plant_sim.bench.campaign.spec import CampaignSpec
from plant_sim.bench.campaign.summary import FAMILIES, MIN_PER_BIN, NAMED_SHOWN, PLOT_HINT


def _pct(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{100.0 * x:.{digits}f} %"


def _rate_cell(rate: dict) -> str:
    if rate["n"] == 0:
        return "—"
    lo, hi = rate["ci95"]
    return f"{_pct(rate['rate'])} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _s(x: float | None) -> str:
    return "—" if x is None else f"{x:.3f}"


def _pp(x: float | None, sign: bool = True) -> str:
    return "—" if x is None else (f"{x:+.1f}" if sign else f"{x:.1f}")


def _per_h(x: float | None) -> str:
    return "—" if x is None else f"{x:.3g}"


def _size(x: float) -> str:
    return f"{100 * x:.3g} %"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines


def _rerun(spec: CampaignSpec, failure: dict) -> str:
    if failure.get("rerun"):
        return failure["rerun"]
    spec_path = str(spec.source) if spec.source is not None else "SPEC.toml"
    return f"fdi-campaign {spec_path} --only {failure['index']} --out rerun-{failure['index']}"


def render(spec: CampaignSpec, s: dict, timing: dict | None, plots: list[str], skipped: str | None) -> str:
    camp, runs, fa = s["campaign"], s["runs"], s["false_alarms"]
    L: list[str] = [f"# Campaign report: {camp['name']}", ""]
    L.append(
        f"- Campaign **{camp['name']}**"
        + (f": {camp['description']}" if camp["description"] else "")
        + (f" (spec `{camp['spec']}`)" if camp["spec"] else "")
    )
    L.append(
        f"- Runs: {runs['ok']} ok / {runs['failed']} failed of {runs['total']} executed "
        f"({camp['planned_runs']} in the spec): {runs['faulty']} faulty, {runs['healthy']} healthy, "
        f"{camp['duration_s']:g} s each"
    )
    L.append(f"- Healthy driving: {fa['hours']:.3f} h ({fa['exposure_s']:.1f} s)")
    L.append(f"- Spec seed: {camp['seed']}")
    L.append("")
    L += body_lines(spec, s, timing, plots, skipped)
    return "\n".join(L) + "\n"


def body_lines(spec, s: dict, timing: dict | None, plots: list[str], skipped: str | None) -> list[str]:
    """Every section of ``summary.md`` after its overview (the fleet report has them too)."""
    fa = s["false_alarms"]
    L: list[str] = ["## Detection and isolation per component", ""]
    rows = []
    for c, v in s["components"].items():
        d, i = v["detection"], v["isolation"]
        rows.append([c, str(d["n"]), str(d["k"]), _rate_cell(d), str(i["k"]), _rate_cell(i)])
    L += _table(
        ["component", "n", "detected", "detection rate [95 % CI]", "isolated", "correct isolation [95 % CI]"], rows
    )
    L += [
        "",
        "n: ok faulty runs of the component. Detection: a C code opened in the fault window; correct "
        "isolation: an episode named the injected component alone and none named another alone. Brackets: "
        "95 % Wilson score interval, in %.",
        "",
    ]

    L += ["## Delays and estimated change", ""]
    rows = []
    for c, v in s["components"].items():
        dl, il, e = v["delay_s"], v["isolation_delay_s"], v["est_error_pp"]
        rows.append(
            [
                c,
                _s(dl["median"]),
                _s(dl["p95"]),
                _s(il["median"]),
                _s(il["p95"]),
                str(e["n"]),
                _pp(e["bias"]),
                _pp(e["median_abs"], sign=False),
            ]
        )
    L += _table(
        [
            "component",
            "delay median (s)",
            "delay p95 (s)",
            "isolation delay median (s)",
            "isolation delay p95 (s)",
            "n est.",
            "est. error bias (pp)",
            "median abs error (pp)",
        ],
        rows,
    )
    L += [
        "",
        "Delays from the fault onset: detection over detected runs, isolation over isolated runs (95th "
        "percentile with linear interpolation). Estimate error: the ECU's last estimate minus the change "
        "relative to its calibration, over isolated runs with an estimate, in percentage points; bias is its "
        "median. —: no such run.",
        "",
    ]

    L += ["## False alarms in healthy driving", ""]
    rows = [
        [name, str(fa[key]["events"]), _per_h(fa[key]["per_hour"]), _per_h(fa[key]["upper95_per_hour"])]
        for key, name in (
            ("all", "all"),
            ("spring", "spring (Ks)"),
            ("damper", "damper (Bs)"),
            ("beyond_tolerance", "naming a part beyond tolerance"),
        )
    ]
    L += _table(["alarms", "events", "per hour", "95 % upper bound per hour"], rows)
    shown, rest = fa["named"][:NAMED_SHOWN], fa["named"][NAMED_SHOWN:]
    named = ", ".join(f"{x['label']} ×{x['count']}" for x in shown) or "none"
    if rest:
        named += f", and {len(rest)} other candidate sets ×{sum(x['count'] for x in rest)} (all in summary.json)"
    L += [
        "",
        f"Exposure: {fa['hours']:.3f} h (healthy runs whole, faulty runs before onset). Events: C-code "
        "episodes opening there. Upper bound: one-sided 95 % Poisson, chi2.ppf(0.95, 2(k+1)) / 2 / hours "
        "(k = 0 gives 2.996 / hours). Spring / damper: the candidates include a Ks / Bs (an alarm naming "
        "both counts in both). Beyond tolerance: a candidate of the alarm really differs from the ECU's "
        "calibration by more than its tolerance theta_min in that run's plant (the spec's dispersion); the "
        "ECU reported a real deviation, of a car that was built so.",
        "",
        f"Components named by the false alarms: {named}.",
        "",
    ]

    L += ["## Smallest change detected in 95 % of runs", ""]
    rows = []
    for c, v in s["smallest_change"].items():
        det = "not reached" if v["detected_95"] is None else _size(v["detected_95"])
        iso = "not reached" if v["isolated_95"] is None else _size(v["isolated_95"])
        notes = []
        if v["detected_95_indicative"] or v["isolated_95_indicative"]:
            notes.append(f"n < {MIN_PER_BIN} per bin: indicative only")
        rows.append([c, det, iso, " / ".join(str(b["n"]) for b in v["bins"]), "; ".join(notes)])
    L += _table(["component", "detected in 95 %", "isolated in 95 %", "runs per bin", "note"], rows)
    if s["smallest_change"]:
        first = next(iter(s["smallest_change"].values()))["bins"]
        edges = ", ".join(f"{_size(b['lo'])}–{_size(b['hi'])}" for b in first)
        L += [
            "",
            f"|change| binned log-spaced over the spec's fault size: {edges}. The figure is the lower edge "
            "of the lowest bin such that it and every larger non-empty bin detect (isolate) in >= 95 % of their "
            "runs.",
        ]
        L += ["", "Detected / runs per bin:", ""]
        L += _table(
            ["component", *(f"{_size(b['lo'])}–{_size(b['hi'])}" for b in first)],
            [
                [c, *(f"{b['detected']}/{b['n']}" if b["n"] else "—" for b in v["bins"])]
                for c, v in s["smallest_change"].items()
            ],
        )
    L.append("")

    L += ["## Confusion matrix (injected × reported)", ""]
    conf = s["confusion"]
    L += _table(
        ["injected \\ reported", *conf["columns"]],
        [[row, *(str(n) for n in counts)] for row, counts in zip(conf["rows"], conf["counts"])],
    )
    L += [
        "",
        "Faulty runs count once, under the component they were reported as (none: missed; ambiguous: only "
        "candidate sets). The healthy row counts each false alarm under its component, and a healthy run "
        "without any under none.",
        "",
    ]

    if s["roc"] is not None:
        L += ["## ROC over the threshold factor", ""]
        rows = []
        for p in s["roc"]:
            rows.append(
                [
                    f"{p['factor']:g}",
                    *(
                        x
                        for fam in FAMILIES
                        for x in (
                            _rate_cell(p[fam]["detection"]),
                            f"{p[fam]['events']}",
                            f"{_per_h(p[fam]['per_hour'])} (≤ {_per_h(p[fam]['upper95_per_hour'])})",
                        )
                    ),
                ]
            )
        L += _table(
            [
                "factor",
                "spring detection",
                "spring FA",
                "spring FA/h (95 % upper)",
                "damper detection",
                "damper FA",
                "damper FA/h (95 % upper)",
            ],
            rows,
        )
        L += [
            "",
            "At each threshold factor of the evaluator: detection rate over the ok faulty runs of the family "
            "(spring Ks*, damper Bs*, 95 % Wilson interval); false alarms whose candidates include a member of "
            "the family, per hour of healthy driving.",
            "",
        ]

    notes = {
        "by_road": "Road: ISO 8608 class, or the paper's sine inputs.",
        "by_steering": "Steering: the manoeuvre kind.",
    }
    for key, label in (("by_road", "road"), ("by_steering", "steering")):
        L += [f"## Per {label}", ""]
        L += _table(
            [label, "faulty n", "detection", "isolation", "false alarms", "healthy h"],
            [
                [
                    g["group"],
                    str(g["detection"]["n"]),
                    _pct(g["detection"]["rate"]),
                    _pct(g["isolation"]["rate"]),
                    str(g["false_alarms"]),
                    f"{g['exposure_h']:.3g}",
                ]
                for g in s[key]
            ],
        )
        L += [
            "",
            notes[key] + " Detection and isolation over the faulty runs there; false alarms and hours of "
            "healthy driving there.",
            "",
        ]

    L += ["## Communication and ECU codes (U codes)", ""]
    if s["other_dtcs"]:
        L += ["In a campaign there is no bus: any U code is a defect of the product.", ""]
        L += _table(["run", "codes"], [[str(x["index"]), ", ".join(x["dtcs"])] for x in s["other_dtcs"]])
    else:
        L.append("None.")
    L.append("")

    L += ["## Failed runs", ""]
    if s["failed"]:
        L += _table(
            ["index", "seed", "error", "rerun"],
            [[str(f["index"]), str(f["seed"]), f["error"], f"`{_rerun(spec, f)}`"] for f in s["failed"]],
        )
        L += ["", "Failed runs count in no rate; their traceback is in runs.jsonl."]
    else:
        L.append("None.")
    L.append("")

    L += ["## Plots", ""]
    if skipped:
        L.append(f"Plots skipped: {skipped}. To enable them: `{PLOT_HINT}`.")
    else:
        for name in plots:
            L += [f"![{name}]({name})", ""]
    L.append("")

    L += ["## Execution", ""]
    if timing:
        where = (
            f"Dask scheduler {timing['scheduler']}"
            if timing.get("scheduler")
            else (f"{timing.get('workers')} local worker(s)" if timing.get("workers") is not None else "unknown")
        )
        wall = timing.get("wall_s")
        rpm = timing.get("runs_per_min")
        sim = timing.get("simulated_s")
        rate = (
            f"; {sim / 3600.0:.3f} h of simulated driving, {sim / wall:.1f} sim-h per wall-h"
            if sim is not None and wall
            else ""
        )
        L.append(
            f"{where}; wall time {'—' if wall is None else f'{wall:.1f} s'}; "
            f"{'—' if rpm is None else f'{rpm:.1f}'} runs/min{rate}"
            + (f" (of which the cars' learning {timing['learn_s']:.1f} s)" if timing.get("learn_s") is not None else "")
            + ("; interrupted (the report covers the runs finished)" if timing.get("interrupted") else "")
            + "."
        )
        L += [
            "",
            "Timing is the only part of the report that differs between executions of the same spec; "
            "summary.json leaves it out.",
        ]
    else:
        L.append("Not recorded.")
    L.append("")
    return L
