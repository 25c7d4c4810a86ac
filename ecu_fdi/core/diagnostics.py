"""The monitor rules: one tick of Evaluator + Isolator + Dem, and which DTC test fails when.

The evaluator (``evaluation.py``) says which residual tests fail and by how much; the
isolator (``isolation.py``) names the component or a candidate set; this module turns
both, the receive path's node status and the shell's overrun flag into one report per
DTC of the table (``dtc.py``) for the Dem (``dem.py``). ``docs/method.md`` ("From
alarms to DTCs") gives the reasons.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS, SENSOR_NODES
from ecu_fdi.contract.uds import CONFIRMED_DTC
from ecu_fdi.core.body_test import EXONERATED, BodyTest
from ecu_fdi.core.calibration import Calibration
from ecu_fdi.core.dem import Dem, TestResult, ticks
from ecu_fdi.core.dtc import (
    BASELINE_DISCARDED,
    BASELINE_IMPLAUSIBLE,
    DTC_TABLE,
    MEMORY_LOST,
    NOT_ISOLABLE,
    OVERRUN,
    STUCK_CHANNELS,
    component_dtc,
    node_dtc,
    sensor_dtc,
)
from ecu_fdi.core.evaluation import N_COMP, Evaluator
from ecu_fdi.core.isolation import SENSOR_ANY, Isolation, Isolator, SensorIsolator
from ecu_fdi.core.sensor_monitor import BiasMonitor, SensorMonitor, SensorMonitorConfig
from ecu_fdi.core.signature import FSM
from ecu_fdi.core.tick import DtcEvent, NodeStatus


@dataclass(frozen=True, slots=True)
class DiagResult:
    """Everything the core needs from the diagnosis of one tick."""

    alarms: np.ndarray  # (7,) bool
    completed: np.ndarray  # (7,) bool
    thresholds: np.ndarray  # (7,) residual units
    stat: np.ndarray  # (7,) normalised test statistic (>1 significant), NaN if not completed
    estimates: np.ndarray  # (8,) identified relative change, NaN if none
    est_sigma: np.ndarray  # (8,)
    isolation: Isolation
    events: tuple[DtcEvent, ...]  # DTC status changes at this tick


_FAILED, _PASSED, _NC = int(TestResult.FAILED), int(TestResult.PASSED), int(TestResult.NOT_COMPLETED)


class Diagnostics:
    """Evaluator + Isolator + Dem for one tick, with the monitor rules of each DTC.

    * component DTC: fails while the isolation names the component, or while the sequential
      tests decide it (``ecu_fdi.core.sequential``; reported to the Dem as ``slow``: pending
      in that cycle, confirmed the next cycle it fails again) unless a sensor's column shares
      it (then the not-isolable DTC with it as candidate); passes while all its residual
      tests are completed (with it excited), none alarms, and its sequential test is
      completed without a decision; else not completed;
    * not-isolable DTC: fails while the isolation reports a (decided) candidate set;
      passes while it is decided otherwise and some test completed;
    * comm DTCs of a node: 0x87 fails while the node is MISSING, 0x81 while INVALID; both
      pass while it is OK (an enable condition holds them not completed until the node was
      OK once or ``comm_startup_s`` passed). A node that stops never makes a suspension DTC:
      its residuals become unusable, so their tests are not completed;
    * overrun DTC: fails on an overrun tick, passes otherwise;
    * baseline DTCs: the learning control's results (:meth:`set_baseline_results`);
    * DTC memory DTC (U3000-44): the shell's result of reading the DTC memory at start-up
      (:meth:`set_memory_result`), held until it reports another; not completed until then;
    * sensor DTCs (``docs/method.md#sensor-faults``, the block at the end of this class):
      C1Bxx-2A is the stuck monitor's result (:meth:`observe_signals`, once
      :meth:`enable_sensor_monitors` gave the channels' LSB); C1Bxx-64 fails while the
      isolation's decided verdict keeps the channel a candidate (``SensorIsolator``), and
      passes while it is decided otherwise and a completed residual reads the channel.
      A channel the stuck monitor convicts suspends the residuals that read it (their
      tests not completed) until ``[kalman].settle_s`` after it recovered.
    """

    def __init__(self, cal: Calibration, fsm: np.ndarray = FSM) -> None:
        self.cal = self._base_cal = cal
        self._tolerance: tuple[float, ...] | None = None  # the operator's theta_min (set_tolerance)
        self.evaluator = Evaluator(cal, fsm)
        self.isolator = Isolator(cal.evaluation, cal.ecu.dt, fsm)
        self.dem = Dem(cal.dem, cal.ecu.dt, DTC_TABLE)
        idx = self.dem.index
        self._comp_slot = np.array([idx[component_dtc(c).dtc] for c in COMPONENTS], dtype=np.intp)
        self._comp_single = [(c,) for c in COMPONENTS]
        self._not_isolable = idx[NOT_ISOLABLE.dtc]
        self._overrun = idx[OVERRUN.dtc]
        self._implausible = idx[BASELINE_IMPLAUSIBLE.dtc]
        self._discarded = idx[BASELINE_DISCARDED.dtc]
        self._memory = idx[MEMORY_LOST.dtc]
        self._memory_result = _NC  # until the shell says how its start-up read went
        self._outside_dirty = False  # a result set from outside (baseline, memory) changed since the last tick
        self._missing = np.array([idx[node_dtc(n, "missing").dtc] for n in SENSOR_NODES], dtype=np.intp)
        self._invalid = np.array([idx[node_dtc(n, "invalid").dtc] for n in SENSOR_NODES], dtype=np.intp)
        self._comp_rows = self.evaluator.comp_rows
        springs = [int(c) for c in self.evaluator.spring_comp]
        # identification group of each component: one per spring, one for the four dampers
        self._comp_group = [
            springs.index(k) if k in springs else self.evaluator.n_groups - 1 for k in range(len(COMPONENTS))
        ]  # (8, 7) residuals of each component
        self._startup = ticks(cal.dem.comm_startup_s, cal.ecu.dt) if cal.dem.comm_startup_s > 0 else 0
        self._init_sensor_block(cal, fsm)
        self.reset()

    def reset(self) -> None:
        """Forget the evaluation state; the Dem keeps its memory (use ``dem.clear()`` for that)."""
        self.evaluator.reset()
        self.isolator.reset()
        self.tick = 0
        self._seen_ok = np.zeros(len(SENSOR_NODES), dtype=bool)
        self._results = np.zeros(self.dem.n, dtype=np.int8)
        self._results[self._memory] = self._memory_result  # the start-up read is not repeated
        self._comm_key: tuple | None = None
        self._comp_key: tuple | None = None
        self._nis_cands: tuple[str, ...] | None = None
        self._seq_shared: tuple[str, ...] = ()  # parts the sequential tests decided that a sensor's column shares
        self._window_named: set[int] = set()  # parts the windows named alone this cycle (sensors weighed)
        self.dem.idle = False
        self._reset_sensor_block()

    def set_calibration(self, cal: Calibration) -> None:
        """Evaluate against ``cal`` from now on (an adopted baseline): a new evaluator and a
        fresh isolation; the Dem and the other monitors keep their state. An operator's
        tolerance (:meth:`set_tolerance`) stays in force over the new calibration."""
        self._base_cal = cal
        if self._tolerance is not None:
            cal = dataclasses.replace(cal, evaluation=dataclasses.replace(cal.evaluation, theta_min=self._tolerance))
        self.cal = cal
        self.evaluator = Evaluator(cal, self.evaluator.fsm)
        self.isolator = Isolator(cal.evaluation, cal.ecu.dt, self.evaluator.fsm)
        self._comp_key = None
        self._nis_cands = None
        self.sensor_isolator = SensorIsolator(
            cal.evaluation, cal.ecu.dt, self.evaluator.fsm, self._sensor_cfg.confirm_wait_s
        )

    def tolerance(self) -> tuple[float, ...]:
        """The relevance tolerance ``theta_min`` per component in force (Ks1..Bs4, relative)."""
        return tuple(float(x) for x in self.cal.evaluation.theta_min)

    def set_tolerance(self, theta: tuple[float, ...]) -> None:
        """The operator's tolerance (UDS DID 0xFD20): ``theta_min`` per component from now on,
        over this and every later calibration; the evaluation restarts on it."""
        theta = tuple(float(x) for x in theta)
        if len(theta) != N_COMP or not all(0.0 < x < 1.0 for x in theta):
            raise ValueError(f"tolerance: expected {N_COMP} relative changes in (0, 1), got {theta}")
        self._tolerance = theta
        self.set_calibration(self._base_cal)

    def set_baseline_results(self, implausible: int, discarded: int) -> None:
        """This tick's results of the baseline DTCs (C1A40-64, C1A41-56), from the learning control."""
        res = self._results
        if res[self._implausible] != implausible or res[self._discarded] != discarded:
            res[self._implausible] = implausible
            res[self._discarded] = discarded
            self._outside_dirty = True

    def set_memory_result(self, result: int) -> None:
        """The result of U3000-44 (DTC memory unreadable), from the shell at start-up.

        FAILED when the stored DTC memory could not be read (or was refused) and the Dem
        started from its defaults; PASSED when it was read and restored, or there was none
        to read (a first start). It holds from the next tick until the shell reports
        another result; a power cycle of a trace (``DiagnoserCore.power_cycle``) does not
        read the memory again, so it keeps it.
        """
        value = int(result)
        if value not in (_NC, _PASSED, _FAILED):
            raise ValueError(f"DTC memory result: expected a TestResult (0, 1 or 2), got {result!r}")
        self._memory_result = value
        if self._results[self._memory] != value:
            self._results[self._memory] = value
            self._outside_dirty = True

    def step(
        self,
        r: np.ndarray,
        S: np.ndarray,
        usable: np.ndarray,
        scale: np.ndarray | None,
        node_status: np.ndarray,
        overrun: bool = False,
        H: np.ndarray | None = None,
        Z: np.ndarray | None = None,
    ) -> DiagResult:
        """One tick. ``H``, ``Z`` (``ResidualSample``): the body-channel hypotheses' and the body
        parameters' regressors, for the test of Bs1 against the body channels (without them, Bs1
        is never named alone)."""
        usable = self._sensor_usable(r, usable)
        ev = self.evaluator.step(r, S, usable, scale)
        if H is not None and Z is not None:
            self.body_test.step(r, S, usable, H, Z, bool(ev.alarms[4:].any()))
        iso = self.isolator.step(
            ev.alarms,
            ev.completed,
            ev.estimates,
            ev.est_sigma,
            ev.id_ready,
            ev.component_completed,
            ev.sigma_reach,
            ev.version,
        )
        iso = self.sensor_isolator.step(
            iso,
            ev.alarms,
            ev.completed,
            self._convicted,
            self.bias.clear,
            self.bias.biased,
            *self._first_signs(),
            *self._body_masks(iso.component),
        )
        res = self._results
        dirty = self._outside_dirty  # did any monitor's result change since the last tick?
        self._outside_dirty = False
        est: dict[int, float] | None = None
        cands: dict[int, tuple[str, ...]] | None = None
        named = iso.component if iso.decided else None
        seq = ev.seq
        slow = None
        # component DTCs (recomputed only when the evaluation or the isolation changed)
        key = (ev.version, named)
        if key != self._comp_key:
            self._comp_key = key
            dirty = True
            passing = ev.component_completed & ~(self._comp_rows & ev.alarms).any(axis=1)
            if seq is not None:  # a part passes only once the drive could have shown a change of theta_min
                passing &= seq.completed & ~seq.failed
            res[self._comp_slot] = np.where(passing, _PASSED, _NC)
            est, cands = {}, {}
            if named is not None:
                k = COMPONENTS.index(named)
                self._window_named.add(k)  # the windows' isolation weighed the sensors: the part alone
                slot = int(self._comp_slot[k])
                res[slot] = _FAILED
                # The estimate goes out once its identification window is past the onset
                # transient (id_settle_s); before that the DTC carries "not available".
                g = self._comp_group[k]
                settled = self.evaluator.id_age[g] >= self.evaluator.id_settle
                est[slot] = iso.est_change if settled else math.nan
                cands[slot] = self._comp_single[k]
            self._seq_shared = ()
            if seq is not None:
                slow = []  # the sequential tests' decisions (docs/method.md#sequential-tests)
                for k in np.flatnonzero(seq.failed):
                    slot = int(self._comp_slot[k])
                    if res[slot] == _FAILED:
                        continue
                    # a sensor whose column is the part's explains the same evidence: a candidate
                    # set, never the part alone (as the windows' verdict, SensorIsolator), unless
                    # the windows named the part alone this cycle (their isolation weighed the sensors)
                    sure, _ = self.sensor_isolator.candidates(
                        self._comp_rows[k],
                        ev.completed,
                        self._convicted,
                        named=int(k),
                        offset_clear=self.bias.clear,
                        exonerated=self._body_masks(COMPONENTS[k])[0],
                    )
                    if sure.any() and int(k) not in self._window_named:
                        self._seq_shared += (COMPONENTS[k],)
                        continue
                    res[slot] = _FAILED
                    est[slot] = float(seq.est[k])
                    cands[slot] = self._comp_single[k]
                    slow.append(slot)
        # not isolable (the windows' candidate set, or a sequential decision a sensor shares)
        shared = self._seq_shared
        if iso.ambiguous or shared:
            value = _FAILED
            both = tuple(c for c in COMPONENTS if c in (iso.candidates if iso.ambiguous else ()) or c in shared)
            if both != self._nis_cands:
                self._nis_cands = both
                cands = {**(cands or {}), self._not_isolable: both}
                dirty = True
        else:
            value = _PASSED if iso.decided and ev.completed.any() else _NC
        if res[self._not_isolable] != value:
            res[self._not_isolable] = value
            dirty = True
        # communication: 0x87 fails while MISSING, 0x81 while INVALID, both pass while OK
        ns = np.asarray(node_status)
        enabled = self.tick >= self._startup
        key = (ns.tobytes(), enabled)
        if key != self._comm_key:
            self._comm_key = key
            dirty = True
            ok = ns == NodeStatus.OK
            self._seen_ok |= ok
            on = self._seen_ok | enabled
            res[self._missing] = np.where(on, np.where(ns == NodeStatus.MISSING, _FAILED, _PASSED), _NC)
            res[self._invalid] = np.where(
                on, np.where(ns == NodeStatus.INVALID, _FAILED, np.where(ok, _PASSED, _NC)), _NC
            )
        value = _FAILED if overrun else _PASSED
        if res[self._overrun] != value:
            res[self._overrun] = value
            dirty = True
        dirty |= self._sensor_results(iso, ev.completed)
        # the Dem only runs when a result changed or its counters are still moving
        events = self.dem.process(res, est, cands, slow) if dirty or not self.dem.idle else ()
        self.tick += 1
        return DiagResult(ev.alarms, ev.completed, ev.thresholds, ev.stat, ev.estimates, ev.est_sigma, iso, events)

    def active(self) -> list[tuple[int, int, float, tuple[str, ...]]]:
        """``(dtc, status, est_change, candidates)`` of the DTCs with testFailed set."""
        return self.dem.active()

    def component_flags(self, active: list[tuple[int, int, float, tuple[str, ...]]] | None = None) -> tuple[bool, ...]:
        """Per component: an active confirmed DTC names it or lists it as a candidate (FDI_Status).

        ``active``: the list :meth:`active` returned this tick, if the caller has it already.
        """
        flags = [False] * N_COMP
        for _dtc, status, _est, cands in self.dem.active() if active is None else active:
            if status & CONFIRMED_DTC:
                for c in cands:
                    flags[COMPONENTS.index(c)] = True
        return tuple(flags)

    # -- sensor faults (docs/method.md#sensor-faults) ----------------------------------------

    def _init_sensor_block(self, cal: Calibration, fsm: np.ndarray) -> None:
        idx = self.dem.index
        self._sensor_cfg = SensorMonitorConfig()
        self.sensor_isolator = SensorIsolator(cal.evaluation, cal.ecu.dt, fsm, self._sensor_cfg.confirm_wait_s)
        self.sensor_monitor: SensorMonitor | None = None  # enable_sensor_monitors
        self.bias = BiasMonitor(cal.ecu.dt, self._sensor_cfg)
        self.body_test = self._make_body_test()
        self._spring_force = np.array([CHANNELS.index(f"SpringForce_{c}") for c in CORNERS], dtype=np.intp)
        self._bias_slot = np.array([idx[sensor_dtc(f"SpringForce_{c}", "bias").dtc] for c in CORNERS], dtype=np.intp)
        self._stuck_channels = np.array([CHANNELS.index(ch) for ch in STUCK_CHANNELS], dtype=np.intp)
        self._stuck_slot = np.array([idx[sensor_dtc(ch, "stuck").dtc] for ch in STUCK_CHANNELS], dtype=np.intp)
        self._implausible_slot = np.array([idx[sensor_dtc(ch, "implausible").dtc] for ch in CHANNELS], dtype=np.intp)
        self._reads = SENSOR_ANY  # (7, 20): residual j reads channel k (with weight)
        self._hold_ticks = ticks(cal.kalman.settle_s, cal.ecu.dt)

    def _make_body_test(self) -> BodyTest:
        cfg, ev = self._sensor_cfg, self.cal.evaluation
        return BodyTest(
            self.cal.ecu.dt,
            float(np.mean(ev.corr_ticks[4:])),
            cfg.body_llr,
            cfg.body_memory_s,
            cfg.body_cov_tau_s,
            cfg.body_warmup_s,
            self.evaluator.B,
        )

    def _reset_sensor_block(self) -> None:
        self.sensor_isolator.reset()
        self.bias.reset()
        self.body_test.reset()
        if self.sensor_monitor is not None:
            self.sensor_monitor.reset()
        self._convicted = np.zeros(len(CHANNELS), dtype=bool)  # stuck or biased: a sure candidate
        self._stuck = np.zeros(len(CHANNELS), dtype=bool)
        self._suspend_left = np.zeros(len(CHANNELS), dtype=np.int64)  # ticks the channel's residuals stay suspended
        self._suspending = False  # any channel's residuals suspended at the last tick
        self._implausible_of: dict[tuple, np.ndarray] = {}  # (candidate sensors, completed) -> their results
        self._sensor_key: bytes | None = None

    def enable_sensor_monitors(self, lsb: np.ndarray, cfg: SensorMonitorConfig | None = None) -> None:
        """Run the signal-level monitors from now on; ``lsb``: (20,) DBC scale of each channel."""
        if cfg is not None:
            self._sensor_cfg = cfg
            self.bias = BiasMonitor(self.cal.ecu.dt, cfg)
            self.body_test = self._make_body_test()
            self.sensor_isolator = SensorIsolator(
                self.cal.evaluation, self.cal.ecu.dt, self.evaluator.fsm, cfg.confirm_wait_s
            )
        self.sensor_monitor = SensorMonitor(lsb, STUCK_CHANNELS, self.cal.ecu.dt, self._sensor_cfg)

    def observe_signals(self, values: np.ndarray, fresh: np.ndarray, valid: np.ndarray) -> None:
        """This tick's decoded inputs (``TickInput``), before :meth:`step`: the signal-level monitors."""
        mon = self.sensor_monitor
        if mon is None:
            return
        mon.step(values, fresh, valid)
        self._stuck = mon.stuck.copy()

    def _sensor_usable(self, r: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """The bias monitor on this tick's residuals; ``usable`` without the residuals that read
        a stuck channel (or one that recovered less than settle_s ago)."""
        left = self._suspend_left
        self._convicted = self._stuck.copy()
        if self._stuck.any() or self._suspending:  # else nothing is, nor was, suspended: all zero
            left[self._stuck] = self._hold_ticks
            suspended = left > 0
            left[suspended & ~self._stuck] -= 1
            self._suspending = bool(suspended.any())
            if self._suspending:
                usable = np.asarray(usable, dtype=bool) & ~self._reads[:, suspended].any(axis=1)
        self.bias.step(r, usable)
        self._convicted[self._spring_force] |= self.bias.convicted
        return usable

    def _body_masks(self, named: str | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(exonerated, weighing)`` for ``SensorIsolator``: the body channels, when the part named
        is Bs1 and the body test favours it, or has not decided yet (else None)."""
        if named != "Bs1":
            return None, None
        bt = self.body_test
        return (EXONERATED if bt.favours_bs1 else None), (EXONERATED if bt.open else None)

    def _first_signs(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The monitors' first signs for the isolation's wait (None without the signal monitors: wait always)."""
        if self.sensor_monitor is None:
            return None, None
        return self.bias.rising, self.sensor_monitor.still

    def _sensor_results(self, iso: Isolation, completed: np.ndarray) -> bool:
        """The sensor DTCs' results of this tick; True if any changed."""
        res = self._results
        mon = self.sensor_monitor
        if mon is not None:
            res[self._stuck_slot] = mon.result[self._stuck_channels]
        res[self._bias_slot] = self.bias.result
        if iso.decided:
            done = np.asarray(completed, dtype=bool)
            key = (iso.sensors, done.tobytes())
            value = self._implausible_of.get(key)
            if value is None:  # a handful of distinct keys in a drive: computed once each
                cand = np.isin(CHANNELS, iso.sensors)
                read = self._reads[done].any(axis=0)
                value = self._implausible_of[key] = np.where(cand, _FAILED, np.where(read, _PASSED, _NC))
            res[self._implausible_slot] = value
        else:
            res[self._implausible_slot] = _NC
        key = res.tobytes()
        changed = key != self._sensor_key
        self._sensor_key = key
        return changed
