"""The numbers of a campaign report: from run records to rates, delays, errors and false alarms.

:func:`summarise` turns the run records (:func:`plant_sim.bench.campaign.run.execute`) into
numbers only, JSON-able and deterministic: the same spec gives the same ``summary.json``
wherever and however fast it ran (timing is shown in ``summary.md`` only).
:mod:`plant_sim.bench.campaign.report` writes them (``summary.md`` by
:mod:`~plant_sim.bench.campaign.markdown`, the figures by :mod:`~plant_sim.bench.campaign.plots`).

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

import math
from collections import Counter
from collections.abc import Sequence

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
    raise ReportError(
        f"run {record['index']}: no outcome at threshold factor {factor:g} "
        f"(expected one per factor of the sweep, got factors {have})"
    )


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
        g = rows.setdefault(
            key(r["params"]), {"faulty": 0, "detected": 0, "isolated": 0, "false_alarms": 0, "exposure_s": 0.0}
        )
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
        out.append(
            {
                "group": name,
                "detection": _rate(g["detected"], g["faulty"]),
                "isolation": _rate(g["isolated"], g["faulty"]),
                "false_alarms": g["false_alarms"],
                "exposure_h": g["exposure_s"] / 3600.0,
            }
        )
    return out


def summarise(spec: CampaignSpec, records: Sequence[dict], factors: Sequence[float] | None = None) -> dict:
    """The campaign's figures (see the module docstring), JSON-able and free of timing."""
    ok = [r for r in records if r.get("status") == "ok"]
    failed = [r for r in records if r.get("status") != "ok"]
    for r in ok:
        if "outcome" not in r or not r.get("params"):
            raise ReportError(
                f"run {r.get('index')}: status ok but no outcome or params (expected a record of run.execute)"
            )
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
            "est_error_pp": {
                "n": len(errs),
                "bias": float(np.median(errs)) if errs else None,
                "median_abs": float(np.median(np.abs(errs))) if errs else None,
            },
        }

    # false alarms over all healthy driving
    alarms = [a for r in ok for a in r["outcome"]["false_alarms"]]
    exposure_s = float(sum(float(r["outcome"]["exposure_s"]) for r in ok))
    hours = exposure_s / 3600.0
    named = Counter(_alarm_label(a) for a in alarms)
    false_alarms = {
        "exposure_s": exposure_s,
        "hours": hours,
        "all": _fa_rate(len(alarms), hours),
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
            bins.append(
                {
                    "lo": float(edges[b]),
                    "hi": float(edges[b + 1]),
                    "n": n,
                    "detected": nd,
                    "isolated": ni,
                    "detection_rate": nd / n if n else None,
                    "isolation_rate": ni / n if n else None,
                }
            )
        det95, det_ind = _smallest(bins, "detection_rate")
        iso95, iso_ind = _smallest(bins, "isolation_rate")
        smallest[c] = {
            "bins": bins,
            "detected_95": det95,
            "detected_95_indicative": det_ind,
            "isolated_95": iso95,
            "isolated_95_indicative": iso_ind,
        }

    # confusion matrix: injected (rows) x reported (columns)
    rows = [*components, "healthy"]
    counts = {row: dict.fromkeys(CONFUSION_COLUMNS, 0) for row in rows}
    for r in faulty:
        rep = r["outcome"]["reported"]
        col = "none" if rep is None else rep
        if col not in counts[r["params"]["component"]]:
            raise ReportError(
                f"run {r['index']}: expected reported among {', '.join(CONFUSION_COLUMNS[:-1])} or None, got {rep!r}"
            )
        counts[r["params"]["component"]][col] += 1
    for r in healthy:
        fas = r["outcome"]["false_alarms"]
        if not fas:
            counts["healthy"]["none"] += 1
        for a in fas:
            counts["healthy"][a.get("component") or "ambiguous"] += 1
    confusion = {
        "rows": rows,
        "columns": list(CONFUSION_COLUMNS),
        "counts": [[counts[row][col] for col in CONFUSION_COLUMNS] for row in rows],
    }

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
                point[fam] = {
                    "detection": _rate(sum(bool(o["detected"]) for o in fam_runs), len(fam_runs)),
                    **_fa_rate(k, exp_h),
                }
            roc.append(point)

    return {
        "campaign": {
            "name": spec.name,
            "description": spec.description,
            "seed": spec.seed,
            "spec": None if spec.source is None else str(spec.source),
            "duration_s": spec.duration_s,
            "planned_runs": spec.n_runs,
        },
        "runs": {
            "total": len(records),
            "ok": len(ok),
            "failed": len(failed),
            "faulty": len(faulty),
            "healthy": len(healthy),
        },
        "components": per_comp,
        "false_alarms": false_alarms,
        "smallest_change": smallest,
        "confusion": confusion,
        "by_road": _groups(ok, _group_key_road),
        "by_steering": _groups(ok, lambda p: str((p.get("steering") or {}).get("kind", "?"))),
        "roc": roc,
        "other_dtcs": [
            {"index": r["index"], "dtcs": sorted({d["dtc"] for d in r["outcome"]["other_dtcs"]})}
            for r in ok
            if r["outcome"].get("other_dtcs")
        ],
        "failed": [
            {
                "index": r.get("index"),
                "seed": r.get("seed"),
                "error": r.get("error", "unknown error"),
                "rerun": r.get("rerun"),
            }
            for r in failed
        ],
    }
