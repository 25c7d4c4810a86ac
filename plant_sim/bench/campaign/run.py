"""One campaign run: the plant as fast as it goes, its frames straight into the ECU.

The frames of :class:`~plant_sim.runner.PlantSession` go to :func:`ecu_fdi.shell.replay.replay`,
the path of ``ecu-fdi replay``, with no bus, no pacing and no log on disk; the outcome
is judged from the ECU's FDI_DTC frames only (:class:`~ecu_fdi.shell.verdict.DtcMonitor`), as
a bench on the bus would. With several threshold factors (``--sweep``) the plant runs
once and its frames are replayed into one ECU per factor.

**Scoring** (``outcome`` of a run; times in s of the run):

* a faulty run's *window* is ``[onset_s, end_s]``; its C-code episodes opening there
  are its detections. ``detected``: at least one; ``delay_s``: the first one's time after
  onset. ``isolated``: an episode names the injected component alone and none names
  another component alone; ``isolation_delay_s`` is when it first did. ``reported`` is
  the component the run is counted under in the confusion matrix: the injected one if
  isolated, else the first single component named, else ``"ambiguous"`` (only candidate
  sets), else ``None`` (missed). ``estimated_change`` and ``est_error`` (estimate minus
  the change relative to the ECU's calibration, dispersion included) come from the
  last episode in the window that names it (the estimate matures while the fault lasts);
* *healthy driving* is the whole of a healthy run and a faulty run before its onset
  (``exposure_s``); every C-code episode opening there is a *false alarm*. Each carries
  ``deviation``, the largest relative deviation of its candidates from the ECU's
  calibration in the plant (the campaign's dispersion), and ``beyond_tolerance``: one of
  them deviates by more than the ECU's tolerance ``theta_min``. Such an alarm reports a
  part that really differs from the calibration by more than the ECU was told to accept;
  it is still a false alarm for a car that left the factory so;
* U codes (communication, ECU) are listed in ``other_dtcs``: in a campaign, with no bus,
  any of them is a defect of the product.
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
from ecu_fdi.shell.replay import replay
from plant_sim.bench.campaign.bound import InfoProbe
from plant_sim.bench.campaign.spec import CampaignSpec, RunDraw, draw_run
from plant_sim.bench.plant import Plant
from plant_sim.runner import PlantSession


def calibration_with_factor(cal: Calibration, factor: float) -> Calibration:
    """``cal`` with the evaluator's threshold factor set to ``factor``."""
    if factor == cal.evaluation.threshold_factor:
        return cal
    evaluation = dataclasses.replace(cal.evaluation, threshold_factor=float(factor))
    evaluation.validate("evaluation")
    return dataclasses.replace(cal, evaluation=evaluation)


_EMPTY = {
    "detected": False,
    "delay_s": None,
    "isolated": False,
    "isolation_delay_s": None,
    "reported": None,
    "estimated_change": None,
    "est_error": None,
}


def _judge(out: dict, detections: list[dict], params: dict) -> None:
    """Detection, isolation and estimate of a faulty run from its episodes in the fault's window."""
    component, onset, end = params["component"], params["onset_s"], params["end_s"]
    window = [d for d in detections if onset <= d["detected_s"] <= end]
    if not window:
        return
    out["detected"] = True
    out["delay_s"] = window[0]["detected_s"] - onset
    # a part named alone: its own DTC (C1A30-92 with one candidate is a candidate set: the part or a sensor)
    named = [d for d in window if d["component"] is not None and d["dtc"] != NOT_ISOLABLE.code]
    right = [d for d in named if d["component"] == component]
    wrong = [d for d in named if d["component"] != component]
    if right and not wrong:
        out["isolated"] = True
        out["isolation_delay_s"] = right[0]["detected_s"] - onset
        out["reported"] = component
        last = right[-1]  # the ECU's latest word on this fault
        out["estimated_change"] = last["estimated_change"]
        if last["estimated_change"] is not None:
            out["est_error"] = last["estimated_change"] - params["change_vs_calibration"]
    elif named:
        out["reported"] = (wrong or right)[0]["component"]
    else:
        out["reported"] = "ambiguous"


def score(
    detections: list[dict],
    other_dtcs: list[dict],
    params: dict,
    duration_s: float,
    theta_min: Sequence[float] | None = None,
    failed: list[dict] | None = None,
) -> dict:
    """The outcome of one ECU pass over a run (see the module docstring). ``theta_min``: the
    ECU's tolerance per component (Ks1..Bs4), for the false alarms' ``beyond_tolerance``.
    ``failed``: the failed episodes (``DtcMonitor.detections(failed=True)``), judged the same
    way into ``outcome["decision"]`` (the tests' decisions, confirmed or pending)."""
    component = params["component"]
    out: dict = dict(_EMPTY)
    if component is None:
        exposure_end = duration_s
    else:
        exposure_end = params["onset_s"]
        _judge(out, detections, params)
    out["exposure_s"] = exposure_end
    if failed is not None:
        # the tests' decisions (testFailed, confirmed or not): a DTC the sequential tests failed
        # is pending in its first cycle and confirmed only in the next one it fails again
        decision = dict(_EMPTY)
        if component is not None:
            _judge(decision, failed, params)
            right = [d for d in failed if d["component"] == component and d["detected_s"] >= params["onset_s"]]
            decision["confirmed_s"] = next((d["confirmed_s"] for d in right if d["confirmed_s"] is not None), None)
            decision["decided_by"] = right[0].get("decided_by") if right else None  # which test named it first
        decision["false_alarms"] = [
            {"t": d["detected_s"], "dtc": d["dtc"], "candidates": d["candidates"]}
            for d in failed
            if d["detected_s"] < exposure_end
        ]
        out["decision"] = decision
        out["failed_detections"] = [
            {
                "t": d["detected_s"],
                "dtc": d["dtc"],
                "component": d["component"],
                "candidates": d["candidates"],
                "cleared_s": d["cleared_s"],
                "confirmed_s": d["confirmed_s"],
                "estimated_change": d["estimated_change"],
                "decided_by": d.get("decided_by"),
            }
            for d in failed
        ]
    deviation = params.get("deviation_vs_calibration") or {}
    tolerance = dict(zip(COMPONENTS, theta_min, strict=True)) if theta_min is not None else {}
    out["false_alarms"] = []
    for d in detections:
        if d["detected_s"] >= exposure_end:
            continue
        devs = [deviation[c] for c in d["candidates"] if c in deviation]
        beyond = any(abs(deviation[c]) > tolerance[c] for c in d["candidates"] if c in deviation and c in tolerance)
        out["false_alarms"].append(
            {
                "t": d["detected_s"],
                "dtc": d["dtc"],
                "component": d["component"],
                "candidates": d["candidates"],
                "deviation": max(devs, key=abs) if devs else None,
                "beyond_tolerance": beyond,
            }
        )
    out["detections"] = [
        {
            "t": d["detected_s"],
            "dtc": d["dtc"],
            "component": d["component"],
            "candidates": d["candidates"],
            "cleared_s": d["cleared_s"],
            "estimated_change": d["estimated_change"],
        }
        for d in detections
    ]
    out["other_dtcs"] = other_dtcs
    return out


def execute(spec: CampaignSpec, index: int, factors: Sequence[float] = (1.0,)) -> dict:
    """Run ``index`` of ``spec`` with each threshold factor; never raises.

    Returns the run's record for runs.jsonl: ``index``, ``seed``, ``kind``, ``params``,
    ``status`` (``"ok"`` or ``"error"``), ``outcome`` (factor 1, or the first factor) and,
    with several factors, ``sweep`` (one outcome per factor). A run that raises gives
    ``status = "error"`` with ``error`` (the exception) and ``traceback``.
    """
    record: dict = {"index": index, "seed": None, "kind": None, "params": None, "status": "ok"}
    # One BLAS thread: the runs are the parallelism. OpenBLAS's own threads gain nothing on
    # the ECU's small matrices but spin on the other cores (6 runs: 4.4 s of CPU in 3.8 s of
    # wall time without the limit, 3.8 in 3.8 with it), which halves a second worker's gain.
    with threadpool_limits(limits=1, user_api="blas"):
        _execute(spec, index, tuple(factors), record)
    return record


def _execute(spec: CampaignSpec, index: int, factors: tuple[float, ...], record: dict) -> None:
    try:
        draw: RunDraw = draw_run(spec, index)
        record.update(
            seed=draw.seed, kind="healthy" if draw.params["component"] is None else "fault", params=draw.params
        )
        db = default_database()
        plant = make_plant(draw, db)
        frames = _frames(plant) if len(factors) == 1 else list(_frames(plant))
        outcomes = []
        for factor in factors:
            res, outcome = _ecu_pass(spec, draw, frames, factor, db, monitor_residuals=False)
            outcome["ticks"] = res.ticks
            outcome["frames_in"] = res.frames_in
            outcomes.append({"factor": float(factor), **outcome})
        main = next((o for o in outcomes if o["factor"] == 1.0), outcomes[0])
        record["outcome"] = main
        if len(factors) > 1:
            record["sweep"] = outcomes
    except Exception as exc:  # a failing run is reported, never aborts the campaign
        record["status"] = "error"
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=8)


def _ecu_pass(spec: CampaignSpec, draw: RunDraw, frames, factor: float, db, monitor_residuals: bool):
    """One ECU, at threshold factor ``factor``, over the run's frames: (replay result, outcome)."""
    ecu = Ecu(calibration_with_factor(spec.cal, factor), db)
    probe = info_probe(ecu, draw.params)
    res = replay(
        frames,
        ecu,
        on_tick=None if probe is None else probe.on_tick,
        keep_frames=False,
        monitor_residuals=monitor_residuals,
    )
    outcome = judge(res, ecu, draw.params, spec.duration_s, probe)
    return res, outcome


def info_probe(ecu: Ecu, params: dict) -> InfoProbe | None:
    """The bound's probe of a faulty run (None for a healthy one)."""
    if params["component"] is None:
        return None
    return InfoProbe(ecu, params["component"], params["change_vs_calibration"], params["onset_s"])


def judge(res, ecu: Ecu, params: dict, duration_s: float, probe: InfoProbe | None) -> dict:
    """The outcome of one ECU pass (:func:`score`), with the tests' decisions and the bound."""
    outcome = score(
        res.dtcs.detections(),
        res.dtcs.other_dtcs(),
        params,
        duration_s,
        ecu.cal.evaluation.theta_min,
        failed=res.dtcs.detections(failed=True),
    )
    if probe is not None:
        decision = outcome["decision"]
        outcome["bound"] = probe.result(decision["delay_s"])
        iso = decision["isolation_delay_s"]
        b = outcome["bound"]["bound_s"]
        outcome["bound"]["isolation_efficiency"] = iso / b if iso is not None and b else None
    return outcome


def make_plant(draw: RunDraw, db) -> Plant:
    """The plant of one drawn run: the simulator with the run's scenario and dispersed vehicle.
    (The campaign judges any :class:`~plant_sim.bench.plant.Plant`; this is where another
    simulator would plug in.)"""
    return PlantSession(draw.scenario, db=db, vehicle=draw.vehicle)


def _frames(plant: Plant):
    while not plant.done:
        yield from plant.advance()


def plot_run(spec: CampaignSpec, index: int, path, factor: float = 1.0) -> dict:
    """Run ``index`` again with the residual monitor on and plot it like ``fdi-hil --plot``
    (each residual, its adaptive threshold, the fault window, the detections); returns the
    run's outcome, which equals the one in runs.jsonl (same draw, same path)."""
    from ecu_fdi.shell.plot import plot_residuals

    draw = draw_run(spec, index)
    db = default_database()
    with threadpool_limits(limits=1, user_api="blas"):
        plant = make_plant(draw, db)
        res, outcome = _ecu_pass(spec, draw, _frames(plant), factor, db, monitor_residuals=True)
    p = draw.params
    injected = (
        []
        if p["component"] is None
        else [{"component": p["component"], "change": p["change"], "start_s": p["onset_s"], "end_s": p["end_s"]}]
    )
    road = p["road"].get("class", "sine")
    title = (
        f"{spec.name} run {index}: road {road}, {p['speed_mps']:.1f} m/s, {p['steering']['kind']}, "
        f"noise seed {p['noise_seed']}" + (f", threshold factor {factor:g}" if factor != 1.0 else "")
    )
    plot_residuals(path, res.residuals, res.dtcs, injected, title=title)
    return outcome
