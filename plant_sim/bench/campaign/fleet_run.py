"""A fleet's two phases: each car learned once (phase 1), then its trips diagnosed (phase 2).

**Phase 1**, :func:`learn_car` ``(spec, car)``: the car as built (:func:`~.fleet.draw_car`:
production tolerance, empty, no fault) drives its learning drive; its frames go to the ECU's
baseline learning (``ecu_fdi.shell.learn.learn_frames``) with the shipped calibration. The
result is the car's record for cars.jsonl (true and learned Ks, Bs, their relative error
``learned / true - 1`` and the learning's own 1-sigma) and the learned
:class:`~ecu_fdi.core.calibration.Calibration`, which the campaign keeps and hands (pickled)
to every trip of the car. ``[learn] method = "truth"`` puts the true Ks, Bs into the
calibration instead (perfect learning, a reference), ``"nominal"`` keeps the shipped one.
A car whose learning fails (``LearnOutcome.ok`` false: ``status = "not_learned"``) or raises
(``"error"``) has its trips reported as failed runs, never diagnosed with a made-up baseline.

**Phase 2**, :func:`execute_trip` ``(spec, index, cal, factors)``: the trip's loaded car
(:func:`~.fleet.draw_trip`) feeds its frames straight into an ECU with the car's learned
calibration (the path of ``ecu-fdi replay``), judged from its FDI_DTC frames by
:func:`plant_sim.bench.campaign.run.score` exactly as a campaign run: the fault's change
relative to the learned calibration (``change_vs_calibration``) and each part's deviation
from it (``deviation_vs_calibration``) are what the ECU can see. The trip's record is a
campaign run's record plus ``outcome["load"]``: the ECU's last load estimate
(:class:`LoadProbe`: the ``FDI_Load`` frames it sent, LoadState ESTIMATED; else the
``load`` view of its tick output) against the payload's truth (:func:`load_error`).

Both are pure functions of the spec and their arguments: a rerun (``--only``) learns the
trip's car again and gets the same calibration, so the same record.
"""

from __future__ import annotations

import dataclasses
import traceback
from collections.abc import Sequence

from threadpoolctl import threadpool_limits

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.core.calibration import Calibration
from ecu_fdi.core.dtc import NOT_ISOLABLE
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.core.tick import TickOutput
from ecu_fdi.shell.replay import replay
from plant_sim.bench.campaign.fleet import CarDraw, FleetSpec, TripRun, draw_car, draw_follow_up, draw_trip
from plant_sim.bench.campaign.run import _frames, calibration_with_factor, info_probe, judge, score
from plant_sim.bench.campaign.sensor_score import score_trip as score_sensor_trip
from plant_sim.bench.plant import Plant
from plant_sim.runner import PlantSession

LOAD_MESSAGE = "FDI_Load"
LOAD_INERTIA_MESSAGE = "FDI_LoadInertia"
LOAD_ESTIMATED = 1  # FDI_Load.LoadState: 0 ESTIMATING, 1 ESTIMATED, 2 OFF


def _both(first, second):
    """One ``on_tick`` hook calling two."""

    def on_tick(out: TickOutput) -> None:
        first(out)
        second(out)

    return on_tick


def make_plant(draw: CarDraw | TripRun, db) -> Plant:
    """The plant of a learning drive or a trip (where another simulator would plug in)."""
    return PlantSession(draw.scenario, db=db, vehicle=draw.vehicle)


def calibration_with_vehicle(cal: Calibration, Ks, Bs) -> Calibration:
    """``cal`` with these springs and dampers in its [vehicle] table."""
    vehicle = dataclasses.replace(cal.vehicle, Ks=tuple(float(k) for k in Ks), Bs=tuple(float(b) for b in Bs))
    vehicle.validate("vehicle")
    return dataclasses.replace(cal, vehicle=vehicle)


def _learn_with_ecu(spec: FleetSpec, draw: CarDraw, db) -> tuple[Calibration | None, dict]:
    try:
        from ecu_fdi.shell.learn import learn_frames
    except ImportError as exc:
        raise RuntimeError(f"baseline learning is not available (ecu_fdi.shell.learn): {exc}") from None
    outcome = learn_frames(_frames(make_plant(draw, db)), spec.cal, db)
    result = outcome.result
    info = {
        "ok": bool(outcome.ok),
        "state": str(getattr(outcome, "state", "")),
        "message": str(outcome.message),
        "values": {str(k): float(v) for k, v in outcome.values.items()},  # Ks1..Bs4, m, Ixx, Iyy
        "sigma": {str(k): float(v) for k, v in outcome.sigma.items()},  # relative 1-sigma
        "identified": None
        if result is None
        else {str(n): bool(i) for n, i in zip(result.names, result.identified, strict=True)},
    }
    return (outcome.calibration if outcome.ok else None), info


def learn_car(spec: FleetSpec, car: int) -> tuple[dict, Calibration | None]:
    """Phase 1 for one car: (its record for cars.jsonl, its learned calibration or None); never raises."""
    record: dict = {"car": car, "seed": None, "status": "ok", "params": None}
    cal: Calibration | None = None
    with threadpool_limits(limits=1, user_api="blas"):
        try:
            draw = draw_car(spec, car)
            record.update(seed=draw.seed, params=draw.params)
            true = (*draw.vehicle.Ks, *draw.vehicle.Bs)
            method = spec.learn.method
            if method == "nominal":
                cal, info = spec.cal, {"ok": True, "message": "no learning: the shipped calibration"}
            elif method == "truth":
                cal = calibration_with_vehicle(spec.cal, draw.vehicle.Ks, draw.vehicle.Bs)
                info = {"ok": True, "message": "reference: the car's true springs and dampers"}
            else:
                cal, info = _learn_with_ecu(spec, draw, default_database())
            record["learn"] = {"method": method, **info}
            if cal is None:
                record["status"] = "not_learned"
                record["error"] = f"learning did not adopt a baseline: {info.get('message') or 'no message'}"
            else:
                learned = (*cal.vehicle.Ks, *cal.vehicle.Bs)
                record["learned"] = {c: float(v) for c, v in zip(COMPONENTS, learned, strict=True)}
                record["learned_error"] = {
                    c: float(v / t - 1.0) for c, v, t in zip(COMPONENTS, learned, true, strict=True)
                }
                unc = getattr(cal, "uncertainty", None)
                if unc is not None and hasattr(unc, "components"):
                    record["learned_sigma"] = {c: float(s) for c, s in zip(COMPONENTS, unc.components, strict=True)}
        except Exception as exc:  # reported, never aborts the campaign
            record["status"] = "error"
            record["error"] = f"{type(exc).__name__}: {exc}"
            record["traceback"] = traceback.format_exc(limit=8)
            cal = None
    return record, cal


# ---- phase 2 ----------------------------------------------------------------------------------


class LoadProbe:
    """The ECU's load estimate over a trip, from its ``FDI_Load`` / ``FDI_LoadInertia`` frames
    (the bus view), or else from the ``load`` view of its tick output (``.m``, ``.x_cg``,
    ``.y_cg``). Pass :meth:`on_tick` as ``replay(..., on_tick=)``."""

    def __init__(self, db) -> None:
        self._load = self._inertia = None
        try:
            self._load = db.get_message_by_name(LOAD_MESSAGE)
            self._inertia = db.get_message_by_name(LOAD_INERTIA_MESSAGE)
        except KeyError:
            pass
        self.first_estimated_s: float | None = None
        self.last: dict | None = None  # last estimate with LoadState ESTIMATED
        self.state: int | None = None
        self.inertia: dict | None = None
        self.source: str | None = None

    def on_tick(self, out: TickOutput) -> None:
        seen = False
        if self._load is not None:
            for f in out.frames:
                if f.arbitration_id == self._load.frame_id:
                    seen = True
                    sig = self._load.decode(f.data, decode_choices=False)
                    self.state = int(sig["LoadState"])
                    if self.state == LOAD_ESTIMATED:
                        self._take(out.t, float(sig["LoadMass"]), float(sig["LoadCogX"]), float(sig["LoadCogY"]), "bus")
                        sigma = float(sig.get("LoadMassSigma", float("nan")))
                        self.last["mass_sigma_kg"] = sigma
                elif (
                    self._inertia is not None
                    and f.arbitration_id == self._inertia.frame_id
                    and self.state == LOAD_ESTIMATED
                ):
                    sig = self._inertia.decode(f.data, decode_choices=False)
                    self.inertia = {k: float(sig[f"Load{k}"]) for k in ("Ixx", "Iyy", "Izz")}
        if not seen and self.source != "bus":
            load = getattr(out, "load", None)
            if load is not None and getattr(load, "m", None) is not None:
                self._take(out.t, float(load.m), float(load.x_cg), float(load.y_cg), "core")

    def _take(self, t: float, m: float, x: float, y: float, source: str) -> None:
        if self.first_estimated_s is None:
            self.first_estimated_s = t
        self.last = {"t": t, "m": m, "x_cg": x, "y_cg": y}
        self.source = source


def load_error(probe: LoadProbe, truth: dict) -> dict:
    """The trip's load estimate against the truth of :func:`~.fleet.payload_truth`: mass error
    in % of the true loaded sprung mass, CoG shift errors in cm (``None`` without an estimate)."""
    out: dict = {
        "truth": {k: truth[k] for k in ("m", "x_cg", "y_cg", "payload_kg")},
        "estimate": probe.last,
        "source": probe.source,
        "state": probe.state,
        "estimated_s": probe.first_estimated_s,
        "mass_error_pct": None,
        "cog_x_error_cm": None,
        "cog_y_error_cm": None,
    }
    if probe.last is not None:
        est = probe.last
        out["mass_error_pct"] = 100.0 * (est["m"] / truth["m"] - 1.0)
        out["cog_x_error_cm"] = 100.0 * (est["x_cg"] - truth["x_cg"])
        out["cog_y_error_cm"] = 100.0 * (est["y_cg"] - truth["y_cg"])
    if probe.inertia is not None:
        out["inertia_error_pct"] = {k: 100.0 * (v / truth[k] - 1.0) for k, v in probe.inertia.items()}
    return out


def _vs(cal: Calibration, built: Sequence[float], component: str, change: float) -> float:
    i = COMPONENTS.index(component)
    return built[i] * (1.0 + change) / (cal.vehicle.Ks + cal.vehicle.Bs)[i] - 1.0


def trip_params(draw: TripRun, cal: Calibration) -> dict:
    """The trip's params with what its ECU can see: the fault and each part relative to the
    car's learned calibration."""
    built = (*draw.vehicle.Ks, *draw.vehicle.Bs)
    p = dict(draw.params)
    c = p["component"]
    p["change_vs_calibration"] = _vs(cal, built, c, p["change"]) if c else None
    p["deviation_vs_calibration"] = {k: _vs(cal, built, k, 0.0) for k in COMPONENTS}
    return p


def execute_trip(spec: FleetSpec, index: int, cal: Calibration | None, factors: Sequence[float] = (1.0,)) -> dict:
    """Phase 2 for trip ``index`` with its car's learned calibration; never raises. The record
    is a campaign run's (``plant_sim.bench.campaign.run.execute``) plus ``car``, ``trip`` and
    ``outcome["load"]``."""
    car, trip = spec.car_of(index)
    record: dict = {"index": index, "car": car, "trip": trip, "seed": None, "kind": None, "params": None}
    record["status"] = "ok"
    with threadpool_limits(limits=1, user_api="blas"):
        try:
            if cal is None:
                raise RuntimeError(f"car {car} has no learned calibration (see its learning in cars.jsonl)")
            draw = draw_trip(spec, index)
            params = trip_params(draw, cal)
            record.update(seed=draw.seed, kind="healthy" if params["component"] is None else "fault", params=params)
            db = default_database()
            frames = _frames(make_plant(draw, db))
            frames = frames if len(factors) == 1 else list(frames)
            outcomes = []
            ecus = {}
            for factor in factors:
                ecu = Ecu(calibration_with_factor(cal, factor), db)
                ecus[float(factor)] = ecu
                probe = LoadProbe(db)
                info = info_probe(ecu, params)
                on_tick = probe.on_tick if info is None else _both(probe.on_tick, info.on_tick)
                res = replay(frames, ecu, on_tick=on_tick, keep_frames=False, monitor_residuals=False)
                outcome = judge(res, ecu, params, params["duration_s"], info)
                outcome["ticks"] = res.ticks
                outcome["frames_in"] = res.frames_in
                outcome["load"] = load_error(probe, params["load_truth"])
                score_sensor_trip(outcome, params)  # sensor_score.py: cuts healthy driving at a sensor fault
                outcomes.append({"factor": float(factor), **outcome})
            record["outcome"] = next((o for o in outcomes if o["factor"] == 1.0), outcomes[0])
            if len(factors) > 1:
                record["sweep"] = outcomes
            if params["component"] is not None and spec.fault.persist_s > 0.0:
                main = ecus.get(1.0, next(iter(ecus.values())))
                record["outcome"]["episode"] = follow_up(spec, index, cal, params, record["outcome"], main, db)
        except Exception as exc:
            record["status"] = "error"
            record["error"] = f"{type(exc).__name__}: {exc}"
            record["traceback"] = traceback.format_exc(limit=8)
    return record


def _own(failed: list[dict], component: str, since: float = 0.0) -> tuple[float | None, float | None, bool]:
    """(first decision naming ``component`` alone, its first confirmation, another part named
    alone) among the failed episodes opening at or after ``since``."""
    # a part named alone: its own DTC (C1A30-92 with one candidate is a candidate set: the part or a sensor)
    alone = [d for d in failed if d["detected_s"] >= since and d.get("dtc") != NOT_ISOLABLE.code]
    mine = [d for d in alone if d["component"] == component]
    wrong = any(d["component"] not in (None, component) for d in alone)
    decided = mine[0]["detected_s"] if mine else None
    confirmed = min((d["confirmed_s"] for d in mine if d["confirmed_s"] is not None), default=None)
    return decided, confirmed, wrong


def follow_up(spec: FleetSpec, index: int, cal: Calibration, params: dict, outcome: dict, ecu: Ecu, db) -> dict:
    """The trip's fault over the car's next drives (``[fault] persist_s``), until its DTC is
    confirmed or ``persist_s`` of driving has passed since the onset.

    Between two drives the ECU powers down as a car's does: the operation cycle ends, the DTC
    memory and the sequential tests' evidence are what it keeps (the NvM blocks ``dem`` and
    ``evidence``), and the next drive's ECU starts from them. Times are driving seconds since
    the onset, summed over the drives: ``decided_s`` (the first decision naming the part
    alone), ``confirmed_s`` (its DTC confirmed), ``wrong`` (another part named alone)."""
    component, onset = params["component"], params["onset_s"]
    decided, confirmed, wrong = _own(_failed_of(outcome), component, onset)
    driven = params["duration_s"] - onset
    rel = lambda t: None if t is None else t - onset  # noqa: E731
    ep = {"drives": 1, "decided_s": rel(decided), "confirmed_s": rel(confirmed), "wrong": wrong, "follow_ups": []}
    fault = {"component": component, "change": params["change"]}
    k = 0
    while ep["confirmed_s"] is None and driven < spec.fault.persist_s - 1e-9:
        k += 1
        dem = ecu.core.diagnostics.dem
        dem.end_operation_cycle()
        memory, evidence = dem.to_record(), ecu.core.evidence_record()
        draw = draw_follow_up(spec, index, k, fault, spec.fault.persist_s - driven)
        nxt = Ecu(ecu.cal, db)
        nxt.core.diagnostics.dem.restore(memory)
        carried = evidence is not None and nxt.core.restore_evidence(evidence)
        res = replay(_frames(make_plant(draw, db)), nxt, keep_frames=False, monitor_residuals=False)
        d, c, w = _own(res.dtcs.detections(failed=True), component)
        ep["follow_ups"].append(
            {
                "k": k,
                "duration_s": draw.params["duration_s"],
                "road": draw.params["road"]["class"],
                "evidence_carried": bool(carried),
                "decided_s": d,
                "confirmed_s": c,
                "wrong": w,
            }
        )
        if ep["decided_s"] is None and d is not None:
            ep["decided_s"] = driven + d
        if c is not None:
            ep["confirmed_s"] = driven + c
        ep["wrong"] = ep["wrong"] or w
        driven += draw.params["duration_s"]
        ep["drives"] += 1
        ecu = nxt
    ep["driving_s"] = driven
    return ep


def _failed_of(outcome: dict) -> list[dict]:
    """The failed episodes of a scored outcome, in :func:`_own`'s form."""
    return [
        {"detected_s": d["t"], "dtc": d["dtc"], "component": d["component"], "confirmed_s": d.get("confirmed_s")}
        for d in outcome.get("failed_detections", [])
    ]


def plot_trip(spec: FleetSpec, index: int, cal: Calibration, path, factor: float = 1.0) -> dict:
    """Trip ``index`` again with the residual monitor on, plotted like ``fdi-hil --plot``."""
    from ecu_fdi.shell.plot import plot_residuals

    draw = draw_trip(spec, index)
    params = trip_params(draw, cal)
    db = default_database()
    with threadpool_limits(limits=1, user_api="blas"):
        ecu = Ecu(calibration_with_factor(cal, factor), db)
        res = replay(_frames(make_plant(draw, db)), ecu, keep_frames=False, monitor_residuals=True)
    outcome = score(res.dtcs.detections(), res.dtcs.other_dtcs(), params, params["duration_s"])
    injected = (
        []
        if params["component"] is None
        else [
            {
                "component": params["component"],
                "change": params["change"],
                "start_s": params["onset_s"],
                "end_s": params["end_s"],
            }
        ]
    )
    title = (
        f"{spec.name} trip {index} (car {draw.car}, trip {draw.trip}): road {params['road']['class']}, "
        f"{params['speed_mps']:.1f} m/s mean, payload {params['load_truth']['payload_kg']:.0f} kg"
    )
    plot_residuals(path, res.residuals, res.dtcs, injected, title=title)
    return outcome
