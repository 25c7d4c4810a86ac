"""Sensor faults in the fleet campaign: the draw, a trip's score, the summary and its report.

The fleet's ``[sensor_fault]`` table (:class:`SensorFaultDraw`) gives a share of the
*component-healthy* trips one sensor fault (``plant_sim.sensors``: offset, drift, gain,
stuck, dropout of one of the 20 signals the ECU reads), drawn from its own stream
``SeedSequence([seed, 2, car, trip])`` so that every other draw of the fleet stays as it was.
Its size is the channel's reference size times a log-uniform factor (``size_factor``, from
below 1): the reference is the documented detectable size (:data:`DETECTABLE`,
docs/method.md#sensor-faults) where there is one. Stuck and dropout have no size: they are
detectable whatever the value held (0 in the table); ``None`` means no detectable size is
documented (the fault is drawn for the blame figure, not judged for detection).

**Scoring** of a trip (:func:`score_trip`, after ``run.score``), times from the trip start:

* ``detected``: a confirmed DTC that names the faulty channel opens at or after the onset:
  one of its own C1Bxx DTCs (stuck 2A, bias 28, implausible 64), or, for a dropout, the
  lost-communication / invalid-data DTC of its node (the receive path rejects the frames);
  ``delay_s`` from the onset;
* ``blamed_alone``: suspension episodes opening at or after the onset that name a component
  alone (C1A1x, C1A2x; the trip has no component fault). A candidate set (C1A30-92) is not
  blame, it lists the sensor's DTCs beside it;
* the trip's healthy driving ends at the sensor fault's onset: ``outcome["exposure_s"]`` is
  cut there, and the suspension episodes and the node's U codes opening after it are moved
  out of ``false_alarms`` and ``other_dtcs`` into ``outcome["sensor"]``;
* ``sensor_false_alarms``: sensor DTC episodes (C1Bxx) opening in healthy driving (before a
  sensor fault's onset, before a component fault's onset, or the whole of a trip with none).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.config import require
from ecu_fdi.contract.names import CHANNELS, CORNERS
from ecu_fdi.core.dtc import NOT_ISOLABLE, SENSOR_BASE, is_sensor_dtc, node_dtc, str_to_dtc

KINDS = ("offset", "drift", "gain", "stuck", "dropout")

# The documented detectable sizes (docs/method.md#sensor-faults): the bias monitor's thresholds
# (100 N on the damper residuals, 8 mm/s on the spring residuals) times 1.5, through how the
# channel enters the residuals; a drift reaches that within 25 s; stuck and dropout any (0).
_F_DET, _V_DET, _W_DET = 150.0, 0.012, 0.016
DETECTABLE: dict[tuple[str, str], float | None] = {}
REFERENCE: dict[tuple[str, str], float] = {}
for _c in CORNERS:
    DETECTABLE |= {
        (f"SpringForce_{_c}", "offset"): _F_DET,
        (f"SpringForce_{_c}", "gain"): 0.05,  # its static part g Fs, Fs >= 3.1 kN
        (f"SpringForce_{_c}", "drift"): 10.0,  # N/s
        (f"WheelSpeedZ_{_c}", "offset"): _V_DET,
        (f"WheelSpeedZ_{_c}", "drift"): 0.001,  # m/s per s
        (f"WheelSpeedZ_{_c}", "gain"): None,
        (f"MotorTorque_{_c}", "offset"): None,
        (f"MotorTorque_{_c}", "drift"): None,
        (f"MotorTorque_{_c}", "gain"): None,
        (f"MotorTorque_{_c}", "stuck"): None,  # not watched: a coasting wheel's torque holds still
    }
    REFERENCE |= {(f"WheelSpeedZ_{_c}", "gain"): 0.1, (f"MotorTorque_{_c}", "offset"): 100.0}
    REFERENCE |= {(f"MotorTorque_{_c}", "drift"): 4.0, (f"MotorTorque_{_c}", "gain"): 0.1}
DETECTABLE |= {
    ("BodyVz", "offset"): _V_DET,
    ("BodyVz", "drift"): 0.001,
    ("BodyVz", "gain"): None,
    ("BodyRateX", "offset"): _W_DET,  # through y_i wx, |y_i| = 0.75 m
    ("BodyRateX", "drift"): 0.001,
    ("BodyRateX", "gain"): None,
    ("BodyRateY", "offset"): _W_DET,  # through x_i wy, |x_i| >= 1.14 m
    ("BodyRateY", "drift"): 0.001,
    ("BodyRateY", "gain"): None,
}
for _ch, _off in (("BodyVx", 0.5), ("BodyVy", 0.3), ("BodyRateZ", 0.02), ("BodyRoll", 0.02), ("BodyPitch", 0.02)):
    DETECTABLE |= {(_ch, "offset"): None, (_ch, "drift"): None, (_ch, "gain"): None}
    REFERENCE |= {(_ch, "offset"): _off, (_ch, "drift"): _off / 25.0, (_ch, "gain"): 0.1}
for _ch in ("BodyVz", "BodyRateX", "BodyRateY"):
    REFERENCE[(_ch, "gain")] = 0.1
for _ch in CHANNELS:
    DETECTABLE.setdefault((_ch, "stuck"), 0.0)
    DETECTABLE[(_ch, "dropout")] = 0.0  # the node's invalid-data DTC
for _key, _v in DETECTABLE.items():
    REFERENCE.setdefault(_key, _v if _v else 1.0)


def node_of(channel: str) -> str:
    """The sensor node that sends ``channel``."""
    if channel.startswith(("SpringForce_", "WheelSpeedZ_")):
        return f"CORNER_{channel[-2:]}"
    return "PTS" if channel.startswith("MotorTorque_") else "BMU"


@dataclass(frozen=True, slots=True)
class SensorFaultDraw:
    """The fleet's ``[sensor_fault]`` table: which trips get a sensor fault, and which."""

    fraction: float = 0.0  # of the component-healthy trips (0: none, the fleet as before)
    kinds: tuple[str, ...] = KINDS
    channels: tuple[str, ...] = CHANNELS
    size_factor: tuple[float, float] = (0.2, 5.0)  # log-uniform, times the reference size
    onset_s: tuple[float, float] = (20.0, 50.0)
    min_duration_s: float = 30.0

    def validate(self, where: str) -> None:
        require(0.0 <= self.fraction <= 1.0, f"{where}.fraction", f"expected 0..1, got {self.fraction}")
        for k in self.kinds:
            require(k in KINDS, f"{where}.kinds", f"expected kinds among {', '.join(KINDS)}, got {k!r}")
        for ch in self.channels:
            require(ch in CHANNELS, f"{where}.channels", f"expected channels among {', '.join(CHANNELS)}, got {ch!r}")
        require(bool(self.kinds) and bool(self.channels), where, "expected at least one kind and one channel")
        lo, hi = self.size_factor
        require(0.0 < lo <= hi, f"{where}.size_factor", f"expected 0 < low <= high, got {list(self.size_factor)}")
        require(
            0.0 <= self.onset_s[0] <= self.onset_s[1],
            f"{where}.onset_s",
            f"expected 0 <= low <= high, got {self.onset_s}",
        )
        require(self.min_duration_s >= 1.0, f"{where}.min_duration_s", f"expected >= 1 s, got {self.min_duration_s}")


def draw_sensor_fault(
    cfg: SensorFaultDraw, seed: int, car: int, trip: int, duration_s: float, healthy: bool
) -> dict | None:
    """The sensor fault of trip (car, trip), or None; deterministic, its own random stream."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2, car, trip]))
    u = float(rng.uniform())
    channel = cfg.channels[int(rng.integers(len(cfg.channels)))]
    kind = cfg.kinds[int(rng.integers(len(cfg.kinds)))]
    lo, hi = (math.log(x) for x in cfg.size_factor)
    factor = math.exp(float(rng.uniform(lo, hi)))
    sign = 1.0 if float(rng.uniform()) < 0.5 else -1.0
    onset = float(rng.uniform(*cfg.onset_s))
    if not healthy or u >= cfg.fraction:
        return None
    onset = round(max(0.0, min(onset, duration_s - cfg.min_duration_s)), 3)
    ref = REFERENCE[(channel, kind)]
    size = 0.0 if kind in ("stuck", "dropout") else round(sign * ref * factor, 6)
    det = DETECTABLE[(channel, kind)]
    above = None if det is None else abs(size) >= det
    return {
        "signal": channel,
        "kind": kind,
        "size": size,
        "onset_s": onset,
        "end_s": None,
        "detectable_size": det,
        "size_factor": factor if kind not in ("stuck", "dropout") else None,
        "above_detectable": above,
    }


def scenario_fault(draw: dict) -> dict:
    """The scenario's ``[[sensor_faults]]`` entry of a drawn fault."""
    return {k: draw[k] for k in ("signal", "kind", "size", "onset_s")}


def _names_channel(code: str, channel: str, kind: str) -> bool:
    dtc = str_to_dtc(code)
    if is_sensor_dtc(dtc):
        return code[1:5] == SENSOR_BASE[channel]
    if kind == "dropout":
        node = node_of(channel)
        return dtc in (node_dtc(node, "invalid").dtc, node_dtc(node, "missing").dtc)
    return False


def score_trip(outcome: dict, params: dict) -> dict:
    """Add ``outcome["sensor"]`` and cut the healthy driving at a sensor fault's onset (module docstring)."""
    sf = params.get("sensor_fault")
    onset = sf["onset_s"] if sf else None
    if onset is not None:
        outcome["exposure_s"] = min(outcome["exposure_s"], onset)
    end_healthy = outcome["exposure_s"]
    sensor_dtcs, others = [], []
    for d in outcome["other_dtcs"]:
        code = d["dtc"]
        if is_sensor_dtc(str_to_dtc(code)) or (
            sf and d["detected_s"] >= onset and _names_channel(code, sf["signal"], sf["kind"])
        ):
            sensor_dtcs.append(d)
        else:
            others.append(d)
    outcome["other_dtcs"] = others
    out: dict = {
        "fault": sf,
        "dtcs": sensor_dtcs,
        "false_alarms": [
            d for d in sensor_dtcs if d["detected_s"] < end_healthy and is_sensor_dtc(str_to_dtc(d["dtc"]))
        ],
    }
    if sf:
        moved = [a for a in outcome["false_alarms"] if a["t"] >= onset]
        outcome["false_alarms"] = [a for a in outcome["false_alarms"] if a["t"] < onset]
        naming = [
            d for d in sensor_dtcs if d["detected_s"] >= onset and _names_channel(d["dtc"], sf["signal"], sf["kind"])
        ]
        # every decision counts, confirmed or pending (a part the sequential tests name alone is
        # pending in its trip): the failed episodes when the outcome has them
        decisions = outcome.get("failed_detections", outcome["detections"])
        after = [d for d in decisions if d["t"] >= onset]
        # a component's own DTC; C1A30-92 with one candidate is a candidate set (the sensor DTCs beside it)
        alone = [d for d in after if d["component"] is not None and d["dtc"] != NOT_ISOLABLE.code]
        out.update(
            detected=bool(naming),
            delay_s=(naming[0]["detected_s"] - onset) if naming else None,
            suspension_after_onset=moved,
            blamed_alone=[{"t": d["t"], "dtc": d["dtc"], "component": d["component"]} for d in alone],
            candidate_sets=sum(d["dtc"] == NOT_ISOLABLE.code for d in after),
        )
    outcome["sensor"] = out
    return out


def _group(sf: dict) -> str:
    ch = sf["signal"]
    return (ch[:-3] + "_*" if ch.endswith(tuple(f"_{c}" for c in CORNERS)) else ch) + " " + sf["kind"]


def summarise_sensor(ok: Sequence[dict]) -> dict:
    """The sensor-fault figures of the ok trips (module docstring)."""
    from plant_sim.bench.campaign.summary import _fa_rate, _quantiles, _rate

    faulty = [r for r in ok if (r["outcome"].get("sensor") or {}).get("fault")]
    above = [r for r in faulty if r["outcome"]["sensor"]["fault"]["above_detectable"] is True]
    below = [r for r in faulty if r["outcome"]["sensor"]["fault"]["above_detectable"] is False]
    undocumented = [r for r in faulty if r["outcome"]["sensor"]["fault"]["above_detectable"] is None]

    def det(rs):
        return _rate(sum(r["outcome"]["sensor"]["detected"] for r in rs), len(rs))

    blamed = [(r["index"], b) for r in faulty for b in r["outcome"]["sensor"]["blamed_alone"]]
    hours = sum(float(r["outcome"]["exposure_s"]) for r in ok) / 3600.0
    fas = [(r["index"], a) for r in ok for a in (r["outcome"].get("sensor") or {}).get("false_alarms", [])]
    groups: dict[str, dict] = {}
    for r in faulty:
        s = r["outcome"]["sensor"]
        g = groups.setdefault(
            _group(s["fault"]), {"trips": 0, "above": 0, "above_detected": 0, "detected": 0, "blamed": 0}
        )
        g["trips"] += 1
        g["detected"] += bool(s["detected"])
        g["blamed"] += bool(s["blamed_alone"])
        if s["fault"]["above_detectable"]:
            g["above"] += 1
            g["above_detected"] += bool(s["detected"])
    return {
        "trips": len(faulty),
        "above_detectable": det(above),
        "below_detectable": det(below),
        "not_documented": det(undocumented),
        "delay_above": _quantiles(
            [r["outcome"]["sensor"]["delay_s"] for r in above if r["outcome"]["sensor"]["detected"]]
        ),
        "blamed_alone": {"trips": len({i for i, _ in blamed}), "episodes": [{"trip": i, **b} for i, b in blamed]},
        "candidate_set_trips": sum(bool(r["outcome"]["sensor"]["candidate_sets"]) for r in faulty),
        "sensor_false_alarms": {
            **_fa_rate(len(fas), hours),
            "hours": hours,
            "episodes": [{"trip": i, "dtc": a["dtc"], "t": a["detected_s"]} for i, a in fas],
        },
        "missed_above": [
            {
                "trip": r["index"],
                **{k: r["outcome"]["sensor"]["fault"][k] for k in ("signal", "kind", "size", "onset_s")},
            }
            for r in above
            if not r["outcome"]["sensor"]["detected"]
        ],
        "groups": dict(sorted(groups.items())),
    }


def sensor_targets(sensor: dict, suspension_fa: dict) -> list[dict]:
    """The three sensor-fault rows of the targets table (same keys as ``fleet_summary.targets``)."""
    a = sensor["above_detectable"]
    value = "no trips" if not a["n"] else f"{a['k']}/{a['n']} = {100 * a['rate']:.1f} %"
    if a["n"]:
        value += f" [{100 * a['ci95'][0]:.1f}, {100 * a['ci95'][1]:.1f}]"
    blamed = sensor["blamed_alone"]["trips"]
    fa_s = sensor["sensor_false_alarms"]["events"]
    fa_c = suspension_fa["all"]["events"]
    hours = suspension_fa["hours"]
    return [
        {
            "key": "sensor_detected",
            "figure": "sensor faults above their detectable size",
            "target": ">= 95 % detected (their own DTC)",
            "value": value,
            "met": bool(a["n"] and a["rate"] >= 0.95),
            "note": f"{sensor['trips']} trips with a sensor fault; below the size: "
            f"{sensor['below_detectable']['k']}/{sensor['below_detectable']['n']} detected",
        },
        {
            "key": "sensor_blamed",
            "figure": "sensor faults blamed on a spring or damper alone",
            "target": "0 (any size)",
            "value": f"{blamed} of {sensor['trips']} trips",
            "met": bool(sensor["trips"] and blamed == 0),
            "note": f"{sensor['candidate_set_trips']} trips with a candidate set (C1A30-92) beside the sensor DTCs",
        },
        {
            "key": "sensor_false_alarms",
            "figure": "false alarms, healthy driving, sensor faults drawn",
            "target": "0 (suspension and sensor DTCs)",
            "value": f"{fa_c} suspension + {fa_s} sensor in {hours:.2f} h",
            "met": bool(fa_c == 0 and fa_s == 0 and hours > 0),
            "note": "healthy driving ends at a sensor fault's onset as at a component fault's",
        },
    ]


def sensor_markdown(sensor: dict | None) -> list[str]:
    """The report's section on sensor faults (empty without any drawn)."""
    if not sensor or not sensor["trips"]:
        return []
    L = ["## Sensor faults", ""]
    a, b, u = sensor["above_detectable"], sensor["below_detectable"], sensor["not_documented"]
    L.append(
        f"{sensor['trips']} trips with a sensor fault: above the detectable size {a['k']}/{a['n']} detected, below it "
        f"{b['k']}/{b['n']}, no documented size {u['k']}/{u['n']}; blamed on a component alone in "
        f"{sensor['blamed_alone']['trips']} trips; sensor DTCs in healthy driving: "
        f"{sensor['sensor_false_alarms']['events']}. Detection delay above the size: median "
        f"{_s(sensor['delay_above']['median'])}, p95 {_s(sensor['delay_above']['p95'])}."
    )
    L += [
        "",
        "| channel, kind | trips | detected | above size | detected above | blamed alone |",
        "|---|---|---|---|---|---|",
    ]
    for name, g in sensor["groups"].items():
        L.append(f"| {name} | {g['trips']} | {g['detected']} | {g['above']} | {g['above_detected']} | {g['blamed']} |")
    if sensor["missed_above"]:
        L += ["", "Missed above the detectable size:", ""]
        L += [
            f"- trip {m['trip']}: {m['signal']} {m['kind']} {m['size']:g} from {m['onset_s']:g} s"
            for m in sensor["missed_above"]
        ]
    L.append("")
    return L


def _s(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f} s"
