"""The pure fixed-step core of the diagnoser (``docs/architecture.md#pure-core``).

``DiagnoserCore.step(TickInput) -> TickOutput`` is one tick at the calibration's fixed
rate (default 200 Hz). It does no I/O, reads no clock and starts no thread; live
operation, offline replay and the tests all drive this same object.

One tick, in order::

    TickInput (latest valid samples, fresh/valid masks, node status)
      -> ResidualGenerator   matched-delay Kalman derivatives, Res1..Res7, sensitivities S
      -> Diagnostics         evaluation (adaptive thresholds, evidence over time),
                             isolation (signature matrix + identification), Dem (debounce,
                             UDS status bits), comm-loss and overrun monitors
      -> Transmitter         FDI_Status / FDI_DTC / FDI_Residual / FDI_BusStats frames,
                             counter and CRC
      -> TickOutput

Besides, per tick (``docs/method.md#load-of-each-trip``, ``#baseline-learning``):

* with ``[load].enabled``, a :class:`~ecu_fdi.core.load.LoadEstimator` from each start
  (power cycle). Until it is ready the residuals use the base vehicle and every test is
  held not completed (the damper residuals need the body, the spring residuals the corner
  positions about its CoG); once ready, the residuals switch to the
  loaded body (``set_vehicle``) and the evaluation's parameter bounds to what is still
  uncertain (``set_uncertainty``: ``[uncertainty]`` and the load estimate's 1-sigma);
* while learning (:meth:`DiagnoserCore.start_learning`), a
  :class:`~ecu_fdi.core.learning.BaselineLearner` fed with every residual sample. The
  residuals keep the calibration's vehicle while it learns (a load estimate is applied
  when learning stops);
* the commands of the tick (``TickInput.commands``: ``FDI_LearnRequest``) go to the
  :class:`~ecu_fdi.core.learnctl.BaselineControl` first, which starts, stops, aborts or
  clears the learning and adopts a learned baseline (:meth:`DiagnoserCore.adopt`); its
  state goes out in ``FDI_LearnStatus``, the load in ``FDI_Load``/``FDI_LoadInertia``, and
  a baseline adopted (to store) or cleared (to erase) in the ``TickOutput``.

At a tick where the Dem qualified a DTC failed (``Dem.new_failures``, only ever at a tick
with DTC events), the core captures its freeze frame (:meth:`DiagnoserCore._capture`,
``docs/method.md#what-a-dtc-keeps``); the other ticks pay nothing for it.
"""

from __future__ import annotations

import math

import numpy as np
from cantools.database.can import Database

from ecu_fdi.contract.names import CHANNEL_INDEX, CHANNELS, COMPONENTS
from ecu_fdi.core.calibration import Calibration
from ecu_fdi.core.dem import Snapshot
from ecu_fdi.core.diagnostics import Diagnostics, DiagResult
from ecu_fdi.core.dtc import component_dtc
from ecu_fdi.core.learnctl import COMMAND_MESSAGE, COMMAND_SIGNAL, BaselineControl
from ecu_fdi.core.learning import BaselineLearner, LearnResult
from ecu_fdi.core.load import LoadEstimate, LoadEstimator
from ecu_fdi.core.residuals import ResidualGenerator, ResidualSample
from ecu_fdi.core.tick import TickInput, TickOutput
from ecu_fdi.core.tx import EvidenceView, LoadView, Transmitter


def channel_lsb(db: Database) -> np.ndarray:
    """(20,) the DBC scale (one LSB) of each channel the core reads, in CHANNELS order."""
    scale = {s.name: float(s.scale) for m in db.messages for s in m.signals if s.name in CHANNEL_INDEX}
    missing = [ch for ch in CHANNELS if ch not in scale]
    if missing:
        raise ValueError(f"DBC: expected a signal for every channel, missing {', '.join(missing)}")
    return np.array([abs(scale[ch]) for ch in CHANNELS])


class DiagnoserCore:
    """Residuals, evaluation, DTC handling and output frames, one tick at a time."""

    def __init__(self, cal: Calibration, db: Database, control: BaselineControl | None = None) -> None:
        """``control``: the baseline's start-up state (``ecu_fdi.shell.startup``); default: the
        calibration's values, nothing stored."""
        self.cal = cal
        self.residuals = ResidualGenerator(cal)
        self.diagnostics = Diagnostics(cal)
        self.diagnostics.enable_sensor_monitors(channel_lsb(db))  # docs/method.md#sensor-faults
        self.tx = Transmitter(db, cal.ecu.dt)
        self.states = self.tx.states  # EcuState values, from the DBC's value table
        self.tick = 0
        self.overruns = 0
        self._overrun_unreported = False
        self._pending: tuple = ()  # DTC events of a power cycle, sent with the next tick
        self.evaluator = self.diagnostics.evaluator
        self.load = LoadEstimator(cal, cal.vehicle) if cal.load.enabled else None
        self.learner: BaselineLearner | None = None
        self._load_applied = False
        # while the load is not known every test is held not completed: the damper residuals need the
        # body's mass and inertias, and the spring residuals the corner positions about the (loaded)
        # CoG, at which the body signals are taken (a 35 cm CoG shift fakes a 4 % spring change)
        self._hold = np.zeros(7, dtype=bool)
        self._feed_z = False
        self._base_uncertainty()
        tx = self.tx
        self.control = control or BaselineControl(cal, db)
        self._load_states = tx.load_states
        # freeze frames: the component of each component DTC's slot, the body's longitudinal speed channel
        dem = self.diagnostics.dem
        self._slot_component = {dem.slot(component_dtc(c).dtc): k for k, c in enumerate(COMPONENTS)}
        self._speed_channel = CHANNEL_INDEX["BodyVx"]

    # -- parameter uncertainty and the load -------------------------------------------------

    def _base_uncertainty(self) -> None:
        """The calibration's bounds ([uncertainty], z sigma); nothing when all are 0 (the default)."""
        u = self.cal.uncertainty
        dc, db = u.z * np.array(u.components), u.z * np.array(u.body)
        if dc.any() or db.any() or self.evaluator._unc_comp or self.evaluator._unc_body:
            self.evaluator.set_uncertainty(dc, db, z=u.z)
        self._feed_z = bool(db.any())

    def _apply_load(self, est: LoadEstimate) -> None:
        """The trip's body into the residuals, and what is still uncertain about it into the tests."""
        self.residuals.set_vehicle(self.load.vehicle())
        u, base = self.cal.uncertainty, self.cal.vehicle
        # the mass is measured (its own sigma); the inertias: the base's sigma and the payload model's
        rel = np.array(
            [
                est.m_sigma / est.m,
                np.hypot(u.Ixx * base.Ixx, est.Ixx_sigma) / est.Ixx,
                np.hypot(u.Iyy * base.Iyy, est.Iyy_sigma) / est.Iyy,
            ]
        )
        self.evaluator.set_uncertainty(u.z * np.array(u.components), u.z * rel, z=u.z)
        self._feed_z = True
        self._load_applied = True

    # -- baseline learning -------------------------------------------------------------------

    def start_learning(self) -> None:
        """Start learning this car's baseline from the next tick (healthy driving; forgets an
        earlier learning). The residuals use the calibration's vehicle meanwhile."""
        if self._load_applied:
            self.residuals.set_vehicle(self.cal.vehicle)
            self._load_applied = False
            self._base_uncertainty()
        self.learner = BaselineLearner(self.cal)

    def stop_learning(self) -> LearnResult:
        """Stop learning and return what was learned (``LearnResult``)."""
        if self.learner is None:
            raise RuntimeError("stop_learning: not learning (call start_learning first)")
        result = self.learner.result()
        self.learner = None
        if self.load is not None and self.load.ready:
            self._apply_load(self.load.estimate)
        return result

    def abort_learning(self) -> None:
        """Drop a learning in progress (nothing adopted)."""
        self.learner = None
        if self.load is not None and self.load.ready:
            self._apply_load(self.load.estimate)

    def adopt(self, cal: Calibration) -> None:
        """Diagnose with ``cal`` from the next tick (a learned baseline adopted, or cleared):
        the residuals and the evaluation restart on its vehicle and uncertainty (tests not
        completed while they settle), the trip's load is estimated afresh on the new base;
        the Dem keeps its memory and the operation cycle goes on."""
        self.cal = cal
        self.learner = None
        self.residuals.set_vehicle(cal.vehicle)
        self.diagnostics.set_calibration(cal)
        self.evaluator = self.diagnostics.evaluator
        self.load = LoadEstimator(cal, cal.vehicle) if cal.load.enabled else None
        self._load_applied = False
        self._base_uncertainty()

    def set_tolerance(self, theta: tuple[float, ...]) -> None:
        """The operator's tolerance per component (UDS 0xFD20): the evaluation restarts on it,
        with the parameter bounds it had (the calibration's, or the trip's load)."""
        self.diagnostics.set_tolerance(theta)
        self.evaluator = self.diagnostics.evaluator
        if self._load_applied:
            self._apply_load(self.load.estimate)
        else:
            self._base_uncertainty()

    def learning_progress(self) -> np.ndarray | None:
        """(11,) progress per learned parameter (``ecu_fdi.core.learning.PARAMS``), None if not learning."""
        return None if self.learner is None else self.learner.progress()

    def power_cycle(self) -> None:
        """Power off and on (a gap in the trace): the operation cycle ends and the next
        starts, the filters and the evaluation restart; the Dem keeps its memory, and the
        sequential tests their evidence (as the DTC memory block would carry it). A new
        trip: the load is estimated afresh (a learning in progress goes on)."""
        if self._load_applied:
            self.residuals.set_vehicle(self.cal.vehicle)
            self._load_applied = False
            self._base_uncertainty()
        evidence = self.evidence_record()
        self.residuals.reset()
        self.diagnostics.reset()
        if evidence is not None:
            self.restore_evidence(evidence)
        if self.load is not None:
            self.load.reset()
        self._pending += self.diagnostics.dem.restart_operation_cycle()
        self.tick = 0

    def evidence_record(self) -> dict | None:
        """The sequential tests' evidence, to outlive the operation cycle (None: they are off)."""
        seq = self.evaluator.seq
        return None if seq is None else seq.to_record()

    def clear_evidence(self) -> None:
        """Forget the sequential tests' evidence (a ClearDiagnosticInformation: the part was repaired)."""
        seq = self.evaluator.seq
        if seq is not None:
            seq.reset()

    def restore_evidence(self, record: dict) -> bool:
        """Carry an earlier cycle's evidence into this one (``SequentialTests.restore``);
        False when the record does not fit (another calibration): the evidence starts afresh."""
        seq = self.evaluator.seq
        if seq is None:
            return False
        try:
            seq.restore(record)
        except ValueError:
            return False
        return True

    def queue_events(self, events: tuple) -> None:
        """DTC status changes made outside a tick (a clear or an operation cycle ended by a
        diagnostic request): they go out with the next tick's frames, before its own events,
        as those of a power cycle do."""
        if events:
            self._pending = self._pending + tuple(events)

    def step(self, inp: TickInput) -> TickOutput:
        if inp.overrun:
            # Ticks were skipped: the running integrals and the filters assume one dt since
            # the previous tick, so their state no longer matches the signals. Restart them;
            # every residual is then unusable (its tests not completed) for [kalman].settle_s.
            self.residuals.reset()
        control = self.control
        control.to_store, control.to_erase = None, False
        for name, signals in inp.commands:
            if name == COMMAND_MESSAGE:
                control.command(self, signals[COMMAND_SIGNAL])
        self.diagnostics.set_baseline_results(control.implausible_result, control.discarded_result)
        rs = self.residuals.step(inp.values, inp.fresh, inp.valid)
        usable = rs.usable
        load = self.load
        if load is not None and not load.ready and self.learner is None:
            usable = usable & self._hold  # the tests wait for the trip's body
        if self._feed_z:
            self.evaluator.feed_body(rs.Z)
        self.diagnostics.observe_signals(inp.values, inp.fresh, inp.valid)
        d = self.diagnostics.step(rs.r, rs.S, usable, rs.scale, inp.node_status, inp.overrun, rs.H, rs.Z)
        if d.events and self.diagnostics.dem.new_failures:  # a new failure is a status change: an event
            self._capture(inp, rs, d)
        learning = None
        if self.learner is not None:
            self.learner.step(rs)
            learning = self.learner.progress()
        events = d.events
        if self._pending:
            events, self._pending = self._pending + events, ()
        if inp.overrun:
            self.overruns += 1
            self._overrun_unreported = True  # shown in the next status frame, whichever tick it is
        states = self.states
        if self._overrun_unreported:
            state = states.OVERRUN
        elif not rs.usable.any():
            state = states.INIT if self.tick * self.cal.ecu.dt < self.cal.kalman.settle_s else states.DEGRADED
        elif not rs.usable.all():
            state = states.DEGRADED
        else:
            state = states.RUN
        active = self.diagnostics.active()
        frames = self.tx.step(
            self.tick,
            inp.t,
            residuals=rs.r,
            thresholds=d.thresholds,
            alarms=d.alarms,
            completed=d.completed,
            stats=d.stat,
            component_flags=self.diagnostics.component_flags(active),
            node_status=inp.node_status,
            ecu_state=state,
            overrun_count=self.overruns,
            events=events,
            active=active,
            rx_counts=inp.rx_counts,
            tx_failed=inp.tx_failed,
            # the views are built only at the ticks their frames go out (every 100 ms)
            learn=control.view(learning) if self.tx.learn_due(self.tick) else None,
            load=self._load_view() if self.tx.load_due(self.tick) else None,
            evidence=self._evidence_view(d) if self.tx.evidence_due(self.tick) else None,
        )
        out = TickOutput(
            tick=self.tick,
            t=inp.t,
            residuals=np.array(rs.r),
            thresholds=np.array(d.thresholds),
            alarms=np.array(d.alarms),
            completed=np.array(d.completed),
            estimates=np.array(d.estimates),
            stat=np.array(d.stat),
            events=events,
            frames=tuple(frames),
            load=load.estimate if load is not None else None,
            learning=learning,
            store_baseline=control.to_store,
            erase_baseline=control.to_erase,
        )
        if load is not None and not load.ready:
            load.step(inp.values, inp.valid)
            if load.ready and self.learner is None:
                self._apply_load(load.estimate)
        if self.tx.status_due(self.tick):
            self._overrun_unreported = False
        self.tick += 1
        return out

    def _capture(self, inp: TickInput, rs: ResidualSample, d: DiagResult) -> None:
        """The freeze frame of every DTC the Dem qualified failed at this tick (``Dem.capture``).

        ``residual``: for a component DTC, the residual of its signature-matrix column with
        the largest |normalised statistic| at this tick; for another DTC, the largest of all
        residuals; 0 (value and threshold NaN) when none of them completed. ``estimate``:
        the component's identified change as its DTC carries it at this tick (``Dem.est``,
        what FDI_DTC sends: NaN while the identification still runs, and for the other DTCs).
        """
        dem = self.diagnostics.dem
        k = self._speed_channel
        speed = float(inp.values[k]) if inp.valid[k] else math.nan  # a stale sample is not the speed now
        load = self.load
        # the trip's estimated sprung mass once the load estimator is ready; until then (and
        # without [load]) the calibration's vehicle mass, the one the residuals use meanwhile
        mass = float(load.estimate.m) if load is not None and load.ready else float(self.cal.vehicle.m)
        size = np.abs(d.stat)  # NaN where not completed
        for slot in dem.new_failures:
            comp = self._slot_component.get(slot)
            if comp is None:
                candidates, estimate = size, math.nan
            else:
                # the estimate the DTC carries at this tick (FDI_DTC): NaN while the identification
                # still runs; the raw estimate of the failing tick may be the onset transient's
                candidates, estimate = np.where(self.evaluator.comp_rows[comp], size, np.nan), float(dem.est[slot])
            if np.isnan(candidates).all():
                residual, value, threshold, stat = 0, math.nan, math.nan, math.nan
            else:
                j = int(np.nanargmax(candidates))
                residual, value, threshold, stat = j + 1, float(rs.r[j]), float(d.thresholds[j]), float(d.stat[j])
            snap = Snapshot(float(inp.t), dem.operation_cycle, speed, mass, residual, value, threshold, estimate, stat)
            dem.capture(slot, snap)

    def _evidence_view(self, d: DiagResult) -> EvidenceView:
        """FDI_Evidence of this tick: which test names each part, the sequential tests' progress."""
        iso = d.isolation
        named = iso.component if iso.decided else None
        window = tuple(c == named for c in COMPONENTS)
        seq = self.evaluator.seq
        if seq is None:
            return EvidenceView(window, (False,) * len(COMPONENTS), (math.nan,) * len(COMPONENTS))
        return EvidenceView(window, tuple(bool(x) for x in seq.failed), tuple(float(p) for p in seq.progress))

    def _load_view(self) -> LoadView:
        """FDI_Load / FDI_LoadInertia of this tick."""
        states = self._load_states
        load = self.load
        if load is None:
            return LoadView(states["OFF"], *(float("nan"),) * 7)
        if not load.ready:
            return LoadView(states["ESTIMATING"], *(float("nan"),) * 7)
        e = load.estimate
        return LoadView(states["ESTIMATED"], e.m, e.x_cg, e.y_cg, e.m_sigma, e.Ixx, e.Iyy, e.Izz)
