"""The report of a campaign: ``summary.md`` (read it first), ``summary.json`` and plots.

:func:`summarise` turns the run records (:func:`plant_sim.bench.campaign.run.execute`) into
numbers only, JSON-able and deterministic: the same spec gives the same ``summary.json``
wherever and however fast it ran (timing is shown in ``summary.md`` only).
:func:`write_report` writes the folder. matplotlib is optional (extra ``plot``): without
it the plots are skipped and ``summary.md`` says how to get them.

**Definitions** (a run's ``outcome`` is its outcome at threshold factor 1, see
:mod:`plant_sim.bench.campaign.run` for the scoring; runs with ``status = "error"`` count in
no rate and are listed with the command that reruns them):

* *detection rate* of a component: detected / ok faulty runs of that component;
  *correct-isolation rate*: isolated / the same runs. Each with ``n`` and a 95 % Wilson
  score interval ``(p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n)``, z = 1.96.
* *delays*: median and 95th percentile (linear interpolation) of ``delay_s`` over the
  detected runs, of ``isolation_delay_s`` over the isolated runs; ``None`` when none.
* *estimate error*: over isolated runs with ``est_error``: median of ``est_error``
  (bias) and median of ``|est_error|``, in percentage points of the nominal value.
* *false alarms*: every entry of ``outcome["false_alarms"]`` of the ok runs, over their
  ``exposure_s`` (healthy runs whole, faulty runs before onset). Rate = events / hours;
  95 % one-sided Poisson upper bound ``chi2.ppf(0.95, 2 (k + 1)) / 2 / hours`` (k = 0:
  2.996 / hours). Spring alarms: the candidates include a ``Ks``; damper alarms: a ``Bs``
  (an alarm naming both families counts in both).
* *smallest change detected in 95 % of runs*: ``|params["change"]|`` of a component's
  ok faulty runs binned into :data:`SIZE_BINS` log-spaced bins across ``spec.fault.size``;
  the figure is the lower edge of the lowest bin such that it and every larger bin (empty
  bins carry no evidence and are passed over) detect in >= 95 % of their runs; ``None``
  ("not reached") otherwise. ``indicative`` when a bin involved (all bins when not
  reached) has fewer than :data:`MIN_PER_BIN` runs. The same with correct isolation.
* *confusion matrix*: rows the injected component and ``healthy``, columns the reported
  component, ``ambiguous`` and ``none``. A faulty run counts once, under
  ``outcome["reported"]`` (``None``: ``none``); a healthy run counts each of its false
  alarms under its component (``ambiguous`` if it names none), and once under ``none``
  if it has no false alarm.
* *ROC* (``--sweep``): per threshold factor f and family (springs ``Ks*``, dampers
  ``Bs*``), from the outcomes at f: detection rate = detected / ok faulty runs of the
  family; false alarms per hour = false alarms whose candidates include a member of the
  family / the exposure hours.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

from ecu_fdi.contract.errors import FdiError
from ecu_fdi.contract.names import COMPONENTS
from plant_sim.bench.campaign.spec import CampaignSpec

#: two-sided 95 % normal quantile of the Wilson intervals
Z95 = float(stats.norm.ppf(0.975))
#: log-spaced bins of |change| for the smallest change detected in 95 % of runs
SIZE_BINS = 6
#: the detection rate the smallest-change figure asks of every bin from it upwards
RATE_TARGET = 0.95
#: fewer runs than this in a bin make the smallest-change figure indicative only
MIN_PER_BIN = 5
FAMILIES = {"spring": "Ks", "damper": "Bs"}
CONFUSION_COLUMNS = (*COMPONENTS, "ambiguous", "none")
PLOT_HINT = "pip install '.[plot]'"
#: labels of the false alarms listed in summary.md (the most frequent; summary.json has all)
NAMED_SHOWN = 12


class ReportError(FdiError):
    """The records cannot be reported on (a missing outcome, a folder that cannot be written)."""


# ---- statistics -------------------------------------------------------------------------------

def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """The Wilson score interval of k successes in n trials (``None`` for n = 0)."""
    if n == 0:
        return None
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def poisson_upper(k: int, hours: float, confidence: float = 0.95) -> float | None:
    """One-sided upper bound of a Poisson rate per hour from k events in ``hours``."""
    if hours <= 0.0:
        return None
    return float(stats.chi2.ppf(confidence, 2 * (k + 1))) / 2.0 / hours


def _rate(k: int, n: int) -> dict:
    ci = wilson(k, n)
    return {"n": n, "k": k, "rate": k / n if n else None, "ci95": None if ci is None else list(ci)}


def _quantiles(values: Sequence[float]) -> dict:
    if not values:
        return {"n": 0, "median": None, "p95": None}
    a = np.asarray(values, dtype=float)
    return {"n": len(values), "median": float(np.median(a)), "p95": float(np.percentile(a, 95))}


def _fa_rate(k: int, hours: float) -> dict:
    return {"events": k, "per_hour": k / hours if hours > 0 else None, "upper95_per_hour": poisson_upper(k, hours)}


# ---- from records to numbers ------------------------------------------------------------------

def _in_family(alarm: dict, prefix: str) -> bool:
    names = list(alarm.get("candidates") or [])
    if alarm.get("component"):
        names.append(alarm["component"])
    return any(c.startswith(prefix) for c in names)


def _alarm_label(alarm: dict) -> str:
    if alarm.get("component"):
        return alarm["component"]
    return "ambiguous: " + "/".join(alarm.get("candidates") or []) if alarm.get("candidates") else "ambiguous"


def _outcome_at(record: dict, factor: float) -> dict:
    for o in record.get("sweep") or [record["outcome"]]:
        if o["factor"] == factor:
            return o
    have = [o["factor"] for o in record.get("sweep") or [record["outcome"]]]
    raise ReportError(f"run {record['index']}: no outcome at threshold factor {factor:g} "
                      f"(expected one per factor of the sweep, got factors {have})")


def _size_bins(spec: CampaignSpec) -> np.ndarray:
    lo, hi = spec.fault.size
    return np.array([lo, hi]) if lo == hi else np.geomspace(lo, hi, SIZE_BINS + 1)


def _smallest(bins: list[dict], key: str) -> tuple[float | None, bool]:
    """(lower edge of the lowest bin from which every non-empty bin reaches the target, indicative)."""
    lowest = None
    for i in range(len(bins) - 1, -1, -1):
        b = bins[i]
        if b["n"] == 0:
            continue
        if b[key] < RATE_TARGET:
            break
        lowest = i
    involved = bins if lowest is None else bins[lowest:]
    indicative = any(b["n"] < MIN_PER_BIN for b in involved)
    return (None if lowest is None else float(bins[lowest]["lo"])), indicative


def _group_key_road(params: dict) -> str:
    road = params.get("road") or {}
    return "sine" if road.get("kind") == "sine" else str(road.get("class", "?"))


def _groups(ok: list[dict], key) -> list[dict]:
    rows: dict[str, dict] = {}
    for r in ok:
        g = rows.setdefault(key(r["params"]), {"faulty": 0, "detected": 0, "isolated": 0, "false_alarms": 0,
                                               "exposure_s": 0.0})
        o = r["outcome"]
        if r["params"]["component"] is not None:
            g["faulty"] += 1
            g["detected"] += bool(o["detected"])
            g["isolated"] += bool(o["isolated"])
        g["false_alarms"] += len(o["false_alarms"])
        g["exposure_s"] += float(o["exposure_s"])
    out = []
    for name in sorted(rows):
        g = rows[name]
        out.append({"group": name, "detection": _rate(g["detected"], g["faulty"]),
                    "isolation": _rate(g["isolated"], g["faulty"]), "false_alarms": g["false_alarms"],
                    "exposure_h": g["exposure_s"] / 3600.0})
    return out


def summarise(spec: CampaignSpec, records: Sequence[dict], factors: Sequence[float] | None = None) -> dict:
    """The campaign's figures (see the module docstring), JSON-able and free of timing."""
    ok = [r for r in records if r.get("status") == "ok"]
    failed = [r for r in records if r.get("status") != "ok"]
    for r in ok:
        if "outcome" not in r or not r.get("params"):
            raise ReportError(f"run {r.get('index')}: status ok but no outcome or params "
                              "(expected a record of run.execute)")
    faulty = [r for r in ok if r["params"]["component"] is not None]
    healthy = [r for r in ok if r["params"]["component"] is None]
    seen = {r["params"]["component"] for r in faulty}
    unknown = sorted(seen - set(COMPONENTS))
    if unknown:
        raise ReportError(f"run records: expected components among {', '.join(COMPONENTS)}, got {unknown[0]!r}")
    components = [c for c in COMPONENTS if c in spec.components or c in seen]

    per_comp: dict[str, dict] = {}
    for c in components:
        runs = [r["outcome"] for r in faulty if r["params"]["component"] == c]
        det = [o for o in runs if o["detected"]]
        iso = [o for o in runs if o["isolated"]]
        errs = [100.0 * o["est_error"] for o in iso if o.get("est_error") is not None]
        per_comp[c] = {
            "detection": _rate(len(det), len(runs)),
            "isolation": _rate(len(iso), len(runs)),
            "delay_s": _quantiles([o["delay_s"] for o in det]),
            "isolation_delay_s": _quantiles([o["isolation_delay_s"] for o in iso]),
            "est_error_pp": {"n": len(errs), "bias": float(np.median(errs)) if errs else None,
                             "median_abs": float(np.median(np.abs(errs))) if errs else None},
        }

    # false alarms over all healthy driving
    alarms = [a for r in ok for a in r["outcome"]["false_alarms"]]
    exposure_s = float(sum(float(r["outcome"]["exposure_s"]) for r in ok))
    hours = exposure_s / 3600.0
    named = Counter(_alarm_label(a) for a in alarms)
    false_alarms = {
        "exposure_s": exposure_s, "hours": hours, "all": _fa_rate(len(alarms), hours),
        **{fam: _fa_rate(sum(_in_family(a, p) for a in alarms), hours) for fam, p in FAMILIES.items()},
        "beyond_tolerance": _fa_rate(sum(bool(a.get("beyond_tolerance")) for a in alarms), hours),
        "named": [{"label": k, "count": n} for k, n in sorted(named.items(), key=lambda kv: (-kv[1], kv[0]))],
        "dtcs": dict(sorted(Counter(a["dtc"] for a in alarms).items())),
    }

    # smallest change detected (isolated) in 95 % of runs
    edges = _size_bins(spec)
    smallest: dict[str, dict] = {}
    for c in components:
        runs = [r for r in faulty if r["params"]["component"] == c]
        sizes = np.array([abs(float(r["params"]["change"])) for r in runs], dtype=float)
        idx = np.clip(np.searchsorted(edges, sizes, side="right") - 1, 0, len(edges) - 2) if len(runs) else []
        bins = []
        for b in range(len(edges) - 1):
            members = [r["outcome"] for r, i in zip(runs, idx) if i == b]
            n = len(members)
            nd = sum(bool(o["detected"]) for o in members)
            ni = sum(bool(o["isolated"]) for o in members)
            bins.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "n": n, "detected": nd, "isolated": ni,
                         "detection_rate": nd / n if n else None, "isolation_rate": ni / n if n else None})
        det95, det_ind = _smallest(bins, "detection_rate")
        iso95, iso_ind = _smallest(bins, "isolation_rate")
        smallest[c] = {"bins": bins, "detected_95": det95, "detected_95_indicative": det_ind,
                       "isolated_95": iso95, "isolated_95_indicative": iso_ind}

    # confusion matrix: injected (rows) x reported (columns)
    rows = [*components, "healthy"]
    counts = {row: dict.fromkeys(CONFUSION_COLUMNS, 0) for row in rows}
    for r in faulty:
        rep = r["outcome"]["reported"]
        col = "none" if rep is None else rep
        if col not in counts[r["params"]["component"]]:
            raise ReportError(f"run {r['index']}: expected reported among {', '.join(CONFUSION_COLUMNS[:-1])} "
                              f"or None, got {rep!r}")
        counts[r["params"]["component"]][col] += 1
    for r in healthy:
        fas = r["outcome"]["false_alarms"]
        if not fas:
            counts["healthy"]["none"] += 1
        for a in fas:
            counts["healthy"][a.get("component") or "ambiguous"] += 1
    confusion = {"rows": rows, "columns": list(CONFUSION_COLUMNS),
                 "counts": [[counts[row][col] for col in CONFUSION_COLUMNS] for row in rows]}

    roc = None
    if factors is not None:
        roc = []
        for f in factors:
            f = float(f)
            at = [(r, _outcome_at(r, f)) for r in ok]
            exp_h = sum(float(o["exposure_s"]) for _, o in at) / 3600.0
            point: dict = {"factor": f}
            for fam, p in FAMILIES.items():
                fam_runs = [o for r, o in at if (r["params"]["component"] or "").startswith(p)]
                k = sum(_in_family(a, p) for _, o in at for a in o["false_alarms"])
                point[fam] = {"detection": _rate(sum(bool(o["detected"]) for o in fam_runs), len(fam_runs)),
                              **_fa_rate(k, exp_h)}
            roc.append(point)

    return {
        "campaign": {"name": spec.name, "description": spec.description, "seed": spec.seed,
                     "spec": None if spec.source is None else str(spec.source), "duration_s": spec.duration_s,
                     "planned_runs": spec.n_runs},
        "runs": {"total": len(records), "ok": len(ok), "failed": len(failed), "faulty": len(faulty),
                 "healthy": len(healthy)},
        "components": per_comp,
        "false_alarms": false_alarms,
        "smallest_change": smallest,
        "confusion": confusion,
        "by_road": _groups(ok, _group_key_road),
        "by_steering": _groups(ok, lambda p: str((p.get("steering") or {}).get("kind", "?"))),
        "roc": roc,
        "other_dtcs": [{"index": r["index"], "dtcs": sorted({d["dtc"] for d in r["outcome"]["other_dtcs"]})}
                       for r in ok if r["outcome"].get("other_dtcs")],
        "failed": [{"index": r.get("index"), "seed": r.get("seed"), "error": r.get("error", "unknown error"),
                    "rerun": r.get("rerun")} for r in failed],
    }


# ---- summary.md -------------------------------------------------------------------------------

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


def _markdown(spec: CampaignSpec, s: dict, timing: dict | None, plots: list[str], skipped: str | None) -> str:
    camp, runs, fa = s["campaign"], s["runs"], s["false_alarms"]
    L: list[str] = [f"# Campaign report: {camp['name']}", ""]
    L.append(f"- Campaign **{camp['name']}**" + (f": {camp['description']}" if camp["description"] else "")
             + (f" (spec `{camp['spec']}`)" if camp["spec"] else ""))
    L.append(f"- Runs: {runs['ok']} ok / {runs['failed']} failed of {runs['total']} executed "
             f"({camp['planned_runs']} in the spec): {runs['faulty']} faulty, {runs['healthy']} healthy, "
             f"{camp['duration_s']:g} s each")
    L.append(f"- Healthy driving: {fa['hours']:.3f} h ({fa['exposure_s']:.1f} s)")
    L.append(f"- Spec seed: {camp['seed']}")
    L.append("")

    L += ["## Detection and isolation per component", ""]
    rows = []
    for c, v in s["components"].items():
        d, i = v["detection"], v["isolation"]
        rows.append([c, str(d["n"]), str(d["k"]), _rate_cell(d), str(i["k"]), _rate_cell(i)])
    L += _table(["component", "n", "detected", "detection rate [95 % CI]", "isolated",
                 "correct isolation [95 % CI]"], rows)
    L += ["", "n: ok faulty runs of the component. Detection: a C code opened in the fault window; correct "
          "isolation: an episode named the injected component alone and none named another alone. Brackets: "
          "95 % Wilson score interval, in %.", ""]

    L += ["## Delays and estimated change", ""]
    rows = []
    for c, v in s["components"].items():
        dl, il, e = v["delay_s"], v["isolation_delay_s"], v["est_error_pp"]
        rows.append([c, _s(dl["median"]), _s(dl["p95"]), _s(il["median"]), _s(il["p95"]), str(e["n"]),
                     _pp(e["bias"]), _pp(e["median_abs"], sign=False)])
    L += _table(["component", "delay median (s)", "delay p95 (s)", "isolation delay median (s)",
                 "isolation delay p95 (s)", "n est.", "est. error bias (pp)", "median abs error (pp)"], rows)
    L += ["", "Delays from the fault onset: detection over detected runs, isolation over isolated runs (95th "
          "percentile with linear interpolation). Estimate error: the ECU's last estimate minus the change "
          "relative to its calibration, over isolated runs with an estimate, in percentage points; bias is its "
          "median. —: no such run.", ""]

    L += ["## False alarms in healthy driving", ""]
    rows = [[name, str(fa[key]["events"]), _per_h(fa[key]["per_hour"]), _per_h(fa[key]["upper95_per_hour"])]
            for key, name in (("all", "all"), ("spring", "spring (Ks)"), ("damper", "damper (Bs)"),
                              ("beyond_tolerance", "naming a part beyond tolerance"))]
    L += _table(["alarms", "events", "per hour", "95 % upper bound per hour"], rows)
    shown, rest = fa["named"][:NAMED_SHOWN], fa["named"][NAMED_SHOWN:]
    named = ", ".join(f"{x['label']} ×{x['count']}" for x in shown) or "none"
    if rest:
        named += f", and {len(rest)} other candidate sets ×{sum(x['count'] for x in rest)} (all in summary.json)"
    L += ["", f"Exposure: {fa['hours']:.3f} h (healthy runs whole, faulty runs before onset). Events: C-code "
          "episodes opening there. Upper bound: one-sided 95 % Poisson, chi2.ppf(0.95, 2(k+1)) / 2 / hours "
          "(k = 0 gives 2.996 / hours). Spring / damper: the candidates include a Ks / Bs (an alarm naming "
          "both counts in both). Beyond tolerance: a candidate of the alarm really differs from the ECU's "
          "calibration by more than its tolerance theta_min in that run's plant (the spec's dispersion); the "
          "ECU reported a real deviation, of a car that was built so.", "",
          f"Components named by the false alarms: {named}.", ""]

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
        L += ["", f"|change| binned log-spaced over the spec's fault size: {edges}. The figure is the lower edge "
              "of the lowest bin such that it and every larger non-empty bin detect (isolate) in >= 95 % of their "
              "runs."]
        L += ["", "Detected / runs per bin:", ""]
        L += _table(["component", *(f"{_size(b['lo'])}–{_size(b['hi'])}" for b in first)],
                    [[c, *(f"{b['detected']}/{b['n']}" if b["n"] else "—" for b in v["bins"])]
                     for c, v in s["smallest_change"].items()])
    L.append("")

    L += ["## Confusion matrix (injected × reported)", ""]
    conf = s["confusion"]
    L += _table(["injected \\ reported", *conf["columns"]],
                [[row, *(str(n) for n in counts)] for row, counts in zip(conf["rows"], conf["counts"])])
    L += ["", "Faulty runs count once, under the component they were reported as (none: missed; ambiguous: only "
          "candidate sets). The healthy row counts each false alarm under its component, and a healthy run "
          "without any under none.", ""]

    if s["roc"] is not None:
        L += ["## ROC over the threshold factor", ""]
        rows = []
        for p in s["roc"]:
            rows.append([f"{p['factor']:g}", *(x for fam in FAMILIES for x in (
                _rate_cell(p[fam]["detection"]), f"{p[fam]['events']}",
                f"{_per_h(p[fam]['per_hour'])} (≤ {_per_h(p[fam]['upper95_per_hour'])})"))])
        L += _table(["factor", "spring detection", "spring FA", "spring FA/h (95 % upper)", "damper detection",
                     "damper FA", "damper FA/h (95 % upper)"], rows)
        L += ["", "At each threshold factor of the evaluator: detection rate over the ok faulty runs of the family "
              "(spring Ks*, damper Bs*, 95 % Wilson interval); false alarms whose candidates include a member of "
              "the family, per hour of healthy driving.", ""]

    notes = {"by_road": "Road: ISO 8608 class, or the paper's sine inputs.",
             "by_steering": "Steering: the manoeuvre kind."}
    for key, label in (("by_road", "road"), ("by_steering", "steering")):
        L += [f"## Per {label}", ""]
        L += _table([label, "faulty n", "detection", "isolation", "false alarms", "healthy h"],
                    [[g["group"], str(g["detection"]["n"]), _pct(g["detection"]["rate"]), _pct(g["isolation"]["rate"]),
                      str(g["false_alarms"]), f"{g['exposure_h']:.3g}"] for g in s[key]])
        L += ["", notes[key] + " Detection and isolation over the faulty runs there; false alarms and hours of "
              "healthy driving there.", ""]

    L += ["## Communication and ECU codes (U codes)", ""]
    if s["other_dtcs"]:
        L += ["In a campaign there is no bus: any U code is a defect of the product.", ""]
        L += _table(["run", "codes"], [[str(x["index"]), ", ".join(x["dtcs"])] for x in s["other_dtcs"]])
    else:
        L.append("None.")
    L.append("")

    L += ["## Failed runs", ""]
    if s["failed"]:
        L += _table(["index", "seed", "error", "rerun"],
                    [[str(f["index"]), str(f["seed"]), f["error"], f"`{_rerun(spec, f)}`"] for f in s["failed"]])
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
        where = f"Dask scheduler {timing['scheduler']}" if timing.get("scheduler") else (
            f"{timing.get('workers')} local worker(s)" if timing.get("workers") is not None else "unknown")
        wall = timing.get("wall_s")
        rpm = timing.get("runs_per_min")
        L.append(f"{where}; wall time {'—' if wall is None else f'{wall:.1f} s'}; "
                 f"{'—' if rpm is None else f'{rpm:.1f}'} runs/min"
                 + ("; interrupted (the report covers the runs finished)" if timing.get("interrupted") else "") + ".")
        L += ["", "Timing is the only part of the report that differs between executions of the same spec; "
              "summary.json leaves it out."]
    else:
        L.append("Not recorded.")
    L.append("")
    return "\n".join(L) + "\n"


# ---- plots ------------------------------------------------------------------------------------

def _pyplot():
    """matplotlib.pyplot on the Agg backend, or None when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _save(plt, fig, path: Path) -> None:
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise ReportError(f"{path}: cannot write plot: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def _plot_confusion(plt, s: dict, path: Path) -> None:
    conf = s["confusion"]
    m = np.array(conf["counts"], dtype=float)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(conf["columns"]), 1.2 + 0.6 * len(conf["rows"])))
    ax.imshow(m, cmap="Blues", aspect="auto", vmin=0, vmax=max(1.0, m.max()))
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            color = "white" if m[i, j] > 0.6 * max(1.0, m.max()) else "black"
            ax.text(j, i, f"{int(m[i, j])}", ha="center", va="center", fontsize=9, color=color)
    ax.set_xticks(range(len(conf["columns"])), conf["columns"], rotation=45, ha="right")
    ax.set_yticks(range(len(conf["rows"])), conf["rows"])
    ax.set_xlabel("reported")
    ax.set_ylabel("injected")
    ax.set_title(f"{s['campaign']['name']}: injected vs reported")
    fig.tight_layout()
    _save(plt, fig, path)


def _grid(plt, n: int, sharex: bool = True):
    ncols = min(4, max(1, n))
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.8 * nrows), squeeze=False, sharex=sharex)
    return fig, axes.ravel()


def _plot_detection_vs_size(plt, s: dict, faulty: list[dict], path: Path) -> None:
    comps = list(s["smallest_change"])
    fig, axes = _grid(plt, len(comps))
    for ax, c in zip(axes, comps):
        runs = [r for r in faulty if r["params"]["component"] == c]
        for sign, marker, label in ((1.0, "^", "+ change"), (-1.0, "v", "− change")):
            pts = [r for r in runs if math.copysign(1.0, r["params"]["change"]) == sign]
            if pts:
                # deterministic jitter from the run index, so that coincident points stay visible
                y = [float(r["outcome"]["detected"]) + 0.04 * (((r["index"] * 0.618034) % 1.0) - 0.5) for r in pts]
                ax.scatter([abs(r["params"]["change"]) for r in pts], y, marker=marker, s=18, alpha=0.7, label=label)
        bins = [b for b in s["smallest_change"][c]["bins"] if b["n"]]
        if bins:
            x = [math.sqrt(b["lo"] * b["hi"]) for b in bins]
            ax.plot(x, [b["detection_rate"] for b in bins], "-o", color="k", lw=1, ms=3, label="binned detection")
            ax.plot(x, [b["isolation_rate"] for b in bins], "--", color="0.5", lw=1, label="binned isolation")
        ax.axhline(RATE_TARGET, color="tab:red", lw=0.6, ls=":")
        ax.set_xscale("log")
        ax.set_ylim(-0.1, 1.1)
        ax.set_title(c, fontsize=10)
        ax.grid(True, lw=0.3)
    for ax in axes[len(comps):]:
        ax.set_visible(False)
    if comps and axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=6, loc="center right")
    fig.supxlabel("|relative change|")
    fig.supylabel("detected (0/1), rate")
    fig.tight_layout()
    _save(plt, fig, path)


def _plot_delays(plt, s: dict, faulty: list[dict], path: Path) -> None:
    comps = list(s["components"])
    delays = [[r["outcome"]["delay_s"] for r in faulty
               if r["params"]["component"] == c and r["outcome"]["detected"]] for c in comps]
    fig, ax = plt.subplots(figsize=(1.5 + 0.9 * max(1, len(comps)), 4))
    pos = [i + 1 for i, d in enumerate(delays) if d]
    if pos:
        ax.boxplot([d for d in delays if d], positions=pos, widths=0.5, showfliers=False)
        for p, d in zip(pos, [d for d in delays if d]):
            ax.scatter([p + 0.15 * (((k * 0.618034) % 1.0) - 0.5) for k in range(len(d))], d, s=10, alpha=0.6,
                       color="tab:blue")
    else:
        ax.text(0.5, 0.5, "no detections", transform=ax.transAxes, ha="center", va="center")
    ax.set_xticks(range(1, len(comps) + 1), comps)
    ax.set_xlim(0.5, len(comps) + 0.5)
    ax.set_ylabel("detection delay [s]")
    ax.set_title(f"{s['campaign']['name']}: delay from onset to detection")
    ax.grid(True, axis="y", lw=0.3)
    fig.tight_layout()
    _save(plt, fig, path)


def _plot_roc(plt, s: dict, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for fam, color, style in (("spring", "tab:blue", "-o"), ("damper", "tab:orange", "--s")):
        pts = [(p[fam]["per_hour"], p[fam]["detection"]["rate"], p["factor"]) for p in s["roc"]
               if p[fam]["per_hour"] is not None and p[fam]["detection"]["rate"] is not None]
        if not pts:
            continue
        pts.sort(key=lambda t: t[2])
        ax.plot([x for x, _, _ in pts], [y for _, y, _ in pts], style, color=color, ms=4, label=fam)
        for x, y, f in pts:
            ax.annotate(f"{f:g}", (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7, color=color)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("false alarms per hour of healthy driving")
    ax.set_ylabel("detection rate")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{s['campaign']['name']}: ROC over the threshold factor")
    ax.grid(True, lw=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(plt, fig, path)


# ---- the folder -------------------------------------------------------------------------------

def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"{path}: cannot write: {exc.strerror or exc}") from None


def write_report(out_dir: Path, spec: CampaignSpec, records: Sequence[dict], factors: Sequence[float] | None = None,
                 timing: dict | None = None) -> dict:
    """Write ``summary.md``, ``summary.json`` and the plots into ``out_dir``.

    Returns the :func:`summarise` dict with ``files`` (the paths written) and
    ``plots_skipped`` (why, or ``None``). ``timing`` ({"workers", "scheduler", "wall_s",
    "runs_per_min", ...}) goes into summary.md only.
    """
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out_dir}: cannot create the report folder: {exc.strerror or exc}") from None
    summary = summarise(spec, records, factors)
    faulty = [r for r in records if r.get("status") == "ok" and r["params"]["component"] is not None]
    plots: list[str] = []
    skipped = None
    plt = _pyplot()
    if plt is None:
        skipped = "matplotlib is not installed"
    else:
        _plot_confusion(plt, summary, out_dir / "confusion.png")
        _plot_detection_vs_size(plt, summary, faulty, out_dir / "detection_vs_size.png")
        _plot_delays(plt, summary, faulty, out_dir / "delay.png")
        plots = ["confusion.png", "detection_vs_size.png", "delay.png"]
        if factors is not None and len(factors) > 1:
            _plot_roc(plt, summary, out_dir / "roc.png")
            plots.append("roc.png")
    _write_text(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    _write_text(out_dir / "summary.md", _markdown(spec, summary, timing, plots, skipped))
    files = [str(out_dir / name) for name in ("summary.md", "summary.json", *plots)]
    return {**summary, "files": files, "plots_skipped": skipped}
