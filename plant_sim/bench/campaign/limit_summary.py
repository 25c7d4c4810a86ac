"""The figures of "to the limit": dampers over minutes, the decision's estimate, the efficiency.

From the trip records of a campaign (plain or fleet) whose outcomes carry ``decision`` (the
tests' decisions: failed episodes, confirmed or pending; :func:`~.run.score`) and ``bound``
(Lorden's bound from the run's information; :mod:`~.bound`). Definitions:

* **within 60 s** (dampers >= 20 %): the trip's decision names the faulty part alone (and
  no other part alone) at most 60 s after the onset. A damper found by the sequential tests
  alone is *pending* in that trip and confirmed in the next drive it fails again (a Dem's
  operation-cycle rule); the confirmations within the trip are counted apart;
* **within 5 min** (dampers >= 10 %): over the trip and its follow-up drives (``[fault]
  persist_s``, :func:`~.fleet_run.follow_up`: the ECU's DTC memory and evidence carried
  from drive to drive), the damper's DTC is confirmed, naming it alone, within 300 s of
  driving since the onset, and no other part was named alone meanwhile;
* **estimate error**: the decision's last estimate minus the change relative to the ECU's
  calibration, percentage points;
* **efficiency**: ECU detection delay (the decision's first suspension DTC after onset) over
  the run's bound; per component the median over the runs that have both. Runs whose bound
  is not reached before the end (the data never allowed a decision) have no efficiency,
  and are counted (``bound_not_reached``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ecu_fdi.contract.names import COMPONENTS
from plant_sim.bench.campaign.summary import _quantiles, _rate

#: rows of the targets table of "to the limit" that the ECU's decisions and the bound fill
LIMIT_ROWS = (
    ("dampers_20", "dampers, abs change >= 20 %, roads B-D", ">= 95 % correct isolation within 60 s"),
    (
        "dampers_10",
        "dampers, abs change >= 10 %, roads B-D",
        ">= 90 % correct isolation within 5 min of driving (consecutive trips)",
    ),
    ("damper_estimate", "damper estimate error", "<= 1.5 pp median"),
    ("efficiency", "efficiency (ECU delay / Lorden-optimal delay)", "<= 2 for springs and dampers, median"),
)


def _dampers(records: Sequence[dict], min_size: float) -> list[dict]:
    return [
        r
        for r in records
        if (r["params"]["component"] or "").startswith("Bs")
        and abs(r["params"].get("change_vs_calibration") or r["params"]["change"]) >= min_size - 1e-12
        and "decision" in r["outcome"]
    ]


def _within(r: dict, limit_s: float) -> bool:
    d = r["outcome"]["decision"]
    return bool(d["isolated"] and d["isolation_delay_s"] is not None and d["isolation_delay_s"] <= limit_s)


def _rate_text(k: int, runs: Sequence[dict], rate: dict) -> str:
    if not runs:
        return "no trips"
    return f"{k}/{len(runs)} = {100 * rate['rate']:.1f} % [{100 * rate['ci95'][0]:.1f}, {100 * rate['ci95'][1]:.1f}]"


def efficiency_table(records: Sequence[dict]) -> list[dict]:
    """Per component: runs, bound reached, detected, median / p95 efficiency, median delay and bound."""
    rows = []
    for c in COMPONENTS:
        runs = [r for r in records if r["params"]["component"] == c and "bound" in r["outcome"]]
        reached = [r for r in runs if r["outcome"]["bound"]["bound_s"] is not None]
        eff = [r["outcome"]["bound"]["efficiency"] for r in reached if r["outcome"]["bound"]["efficiency"] is not None]
        iso_eff = [
            r["outcome"]["bound"]["isolation_efficiency"]
            for r in reached
            if r["outcome"]["bound"].get("isolation_efficiency") is not None
        ]
        rows.append(
            {
                "component": c,
                "runs": len(runs),
                "bound_reached": len(reached),
                "bound_not_reached": len(runs) - len(reached),
                "with_efficiency": len(eff),
                "efficiency": _quantiles(eff),
                "isolation_efficiency": _quantiles(iso_eff),
                "bound_s": _quantiles([r["outcome"]["bound"]["bound_s"] for r in reached]),
                "delay_s": _quantiles(
                    [r["outcome"]["decision"]["delay_s"] for r in reached if r["outcome"]["decision"]["delay_s"]]
                ),
            }
        )
    return rows


def decided_by(records: Sequence[dict]) -> dict:
    """Per family, which test named the part first in the correctly isolated trips (FDI_Evidence)."""
    out = {}
    for fam, prefix in (("spring", "Ks"), ("damper", "Bs")):
        counts = {"windows": 0, "sequential": 0, "both": 0, "not told": 0}
        for r in records:
            d = r["outcome"].get("decision")
            if d and d["isolated"] and (r["params"]["component"] or "").startswith(prefix):
                counts[d.get("decided_by") or "not told"] += 1
        out[fam] = counts
    return out


def limit_summary(ok_bd: Sequence[dict]) -> dict:
    """The figures above over the ok trips on roads B-D, and the rows of the targets table."""
    out: dict = {"efficiency": efficiency_table(ok_bd), "decided_by": decided_by(ok_bd)}
    rows: dict[str, dict] = {}
    # >= 20 %: the trip's decision (pending or confirmed) names the damper alone within 60 s of onset
    runs = _dampers(ok_bd, 0.20)
    good = [r for r in runs if _within(r, 60.0)]
    confirmed = [r for r in good if r["outcome"]["decision"].get("confirmed_s") is not None]
    rate = _rate(len(good), len(runs))
    rows["dampers_20"] = {
        "value": _rate_text(len(good), runs, rate) + f"; confirmed in the same trip {len(confirmed)}",
        "met": bool(rate["rate"] is not None and rate["rate"] >= 0.95),
        "note": "the trip's decision; a damper the sequential tests found alone is confirmed the next trip",
        "rate": rate,
        "isolation_delay_s": _quantiles([r["outcome"]["decision"]["isolation_delay_s"] for r in good]),
    }
    # >= 10 %: confirmed, naming the damper alone, within 300 s of driving since onset over the car's
    # drives (the trip and its follow-ups: [fault] persist_s), no other part named alone meanwhile
    runs = _dampers(ok_bd, 0.10)
    with_ep = [r for r in runs if r["outcome"].get("episode")]
    good = [
        r
        for r in with_ep
        if r["outcome"]["episode"]["confirmed_s"] is not None
        and r["outcome"]["episode"]["confirmed_s"] <= 300.0
        and not r["outcome"]["episode"]["wrong"]
    ]
    decided = [r for r in with_ep if (r["outcome"]["episode"]["decided_s"] or math.inf) <= 300.0]
    rate = _rate(len(good), len(with_ep))
    rows["dampers_10"] = {
        "value": (
            "no trips with follow-ups ([fault] persist_s = 0)"
            if not with_ep
            else _rate_text(len(good), with_ep, rate) + f"; decided (pending) within 5 min {len(decided)}"
        ),
        "met": bool(rate["rate"] is not None and rate["rate"] >= 0.90),
        "note": "confirmed within 300 s of driving since onset, over the trip and its follow-up drives",
        "rate": rate,
        "confirmed_s": _quantiles([r["outcome"]["episode"]["confirmed_s"] for r in good]),
        "drives": _quantiles([float(r["outcome"]["episode"]["drives"]) for r in with_ep]),
    }
    errs = [
        100.0 * r["outcome"]["decision"]["est_error"]
        for r in _dampers(ok_bd, 0.0)
        if r["outcome"]["decision"].get("est_error") is not None
    ]
    med = float(np.median(np.abs(errs))) if errs else None
    rows["damper_estimate"] = {
        "value": "no estimates" if med is None else f"median |error| {med:.2f} pp over {len(errs)} trips",
        "met": med is not None and med <= 1.5,
        "note": "the decision's last estimate vs the change relative to the car's calibration",
    }
    eff = {e["component"]: e["efficiency"]["median"] for e in out["efficiency"]}
    have = {c: v for c, v in eff.items() if v is not None}
    worst = max(have.values()) if have else None
    rows["efficiency"] = {
        "value": "no runs with a bound"
        if not have
        else ", ".join(f"{c} {v:.2f}" for c, v in have.items()) + f" (worst {worst:.2f})",
        "met": bool(have and len(have) == len(COMPONENTS) and worst <= 2.0),
        "note": "" if len(have) == len(COMPONENTS) else f"{len(COMPONENTS) - len(have)} components without data",
    }
    out["targets"] = [{"key": k, "figure": f, "target": t, **rows[k]} for k, f, t in LIMIT_ROWS]
    return out
