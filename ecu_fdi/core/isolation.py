"""Fault isolation: from the residual alarm signature and the identification to a component.

Per tick, from :class:`ecu_fdi.core.evaluation.Evaluator`: the 7 alarm and completed bits,
and per component the identified relative change, its standard deviation and whether its
identification has enough data. The fault signature matrix is data
(:data:`ecu_fdi.core.signature.FSM`). A residual whose test is not completed is unknown,
not passed. A component is named only when the evidence singles it out (for a damper, the
joint damper estimate must agree); otherwise the verdict is a candidate set, or
*undecided* (which the DTC monitors treat as not completed) for at most
``isolation_timeout_s``. Never a guessed component. The rules and their reasons:
``docs/method.md#isolation``.

:class:`SensorIsolator` then checks the verdict against the sensor columns of the
extended signature matrix (``ecu_fdi.core.structure``): a component is not blamed alone
while a sensor fault explains the alarms as well (``docs/method.md#sensor-faults``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.names import CHANNELS, COMPONENTS
from ecu_fdi.core.calibration import EvalConfig
from ecu_fdi.core.signature import FSM
from ecu_fdi.core.structure import FAULTS, ISOLATION_FSM, ISOLATION_OFFSET_FSM, SENSORS


@dataclass(frozen=True, slots=True)
class Isolation:
    """The isolation verdict of one tick."""

    component: str | None  # the isolated component, or None
    candidates: tuple[str, ...]  # (component,) when isolated; the suspects otherwise; () when healthy
    est_change: float  # identified relative change of the isolated component, NaN otherwise
    decided: bool = True  # False while the evidence still builds up or conflicts
    sensors: tuple[str, ...] = ()  # sensor channels a fault of which explains the alarms as well (candidates)

    @property
    def healthy(self) -> bool:
        return self.decided and not self.candidates

    @property
    def ambiguous(self) -> bool:
        """A decided candidate set: the not-isolable DTC fails."""
        return self.decided and self.component is None and bool(self.candidates)


HEALTHY = Isolation(None, (), math.nan, True)


def consistent_columns(
    alarms: np.ndarray, completed: np.ndarray, fsm: np.ndarray = FSM
) -> tuple[np.ndarray, np.ndarray]:
    """``(match, explains)`` per column (bool, one per component).

    ``match[k]``: column k equals the alarms on every completed residual and covers all
    alarms. ``explains[k]``: column k fires at least one alarm and each of its residuals
    is alarmed or unknown (not completed).
    """
    a = np.asarray(alarms, dtype=bool)[:, None]
    known = np.asarray(completed, dtype=bool)[:, None] | a  # an alarm is a completed test
    agree = ~known | (fsm == a)
    match = agree.all(axis=0) & (fsm | ~a).all(axis=0) & (fsm & a).any(axis=0)
    explains = (fsm & a).any(axis=0) & (~fsm | a | ~known).all(axis=0)
    return match, explains


class Isolator:
    """Per-tick isolation with the undecided timer (``docs/method.md#isolation``)."""

    def __init__(self, cfg: EvalConfig, dt: float, fsm: np.ndarray = FSM) -> None:
        self.fsm = np.asarray(fsm, dtype=bool)
        n_res, n_comp = self.fsm.shape
        self.theta_min = np.asarray(cfg.theta_min, dtype=float)
        self.z = float(cfg.id_z)
        self.exclude_z = float(cfg.exclude_z)
        self.exclude_sigma = cfg.exclude_sigma_ratio * self.theta_min  # an estimate this uncertain shows nothing
        self.resolve = (
            cfg.resolve_ratio * self.theta_min
        )  # the identification resolves a damper that reaches this sigma
        self.partial = bool(cfg.isolate_partial)
        self.timeout_ticks = int(cfg.isolation_timeout_s / dt + 1e-9)
        # dampers: the components whose residuals hold more than one component (identified jointly)
        shared = self.fsm[self.fsm.sum(axis=1) > 1].any(axis=0)
        self.damper = shared
        self.damper_rows = (self.fsm & shared).any(axis=1)
        self.spring = ~shared
        self.undecided_ticks = 0
        self.held: int | None = None  # the component isolated last, while the evidence stays consistent
        self._version: int | None = None
        self._raw = None

    def reset(self) -> None:
        self.undecided_ticks = 0
        self.held = None
        self._version = None
        self._raw = None

    def significant(self, estimates: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Components whose identified change is beyond the tolerance and beyond id_z sigma (NaN: not)."""
        mag = np.abs(estimates)
        return (mag > self.theta_min) & (mag > self.z * sigma)

    def beyond_tolerance(self, estimates: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Components changed beyond the tolerance with confidence: ``|theta| - id_z sigma > theta_min``."""
        return np.abs(estimates) - self.z * sigma > self.theta_min

    def unresolved(
        self, estimates: np.ndarray, sigma: np.ndarray, sig: np.ndarray, excited: np.ndarray, reach: np.ndarray
    ) -> np.ndarray:
        """Dampers that block isolating another one: the identification resolves them at the
        tolerance within its window (excited, ``sigma_reach <= resolve_ratio theta_min``: a
        change of theirs would show) and not shown unchanged: ``|theta| + exclude_z sigma < theta_min`` with
        ``sigma <= exclude_sigma_ratio theta_min`` (an estimate more uncertain than that shows nothing).
        A damper whose corner barely moves cannot be what the residuals show: it never blocks."""
        mag = np.abs(estimates)
        shown_unchanged = (mag + self.exclude_z * sigma < self.theta_min) & (sigma <= self.exclude_sigma)
        return self.damper & ~sig & excited & (reach <= self.resolve) & ~shown_unchanged

    def step(
        self,
        alarms: np.ndarray,
        completed: np.ndarray,
        estimates: np.ndarray,
        est_sigma: np.ndarray,
        id_ready: np.ndarray,
        excited: np.ndarray | None = None,
        sigma_reach: np.ndarray | None = None,
        version: int | None = None,
    ) -> Isolation:
        """This tick's verdict. ``excited`` (8,): the component's corner moves enough for its
        tests; ``sigma_reach`` (8,): the sigma its identification reaches over the capped window
        (defaults: all excited, reach = est_sigma). ``version`` (EvalResult.version): equal to
        the last call's, the inputs are unchanged and only the undecided timer runs."""
        if version is not None and version == self._version:
            raw = self._raw
        else:
            excited = np.ones(len(COMPONENTS), dtype=bool) if excited is None else np.asarray(excited, dtype=bool)
            reach = est_sigma if sigma_reach is None else sigma_reach
            raw = self._decide(
                np.asarray(alarms, dtype=bool), completed, estimates, est_sigma, id_ready, excited, reach
            )
            self._version, self._raw = version, raw
        if raw is None:
            self.undecided_ticks = 0
            self.held = None
            return HEALTHY
        decided, component, suspects, est = raw
        if not decided:
            self.undecided_ticks += 1
            if self.undecided_ticks <= self.timeout_ticks:
                return Isolation(None, suspects, math.nan, False)
            # conflicting for too long: the suspects, and every component of the alarmed residuals
            self.held = None
            return Isolation(None, self._timeout_suspects(alarms, suspects), math.nan, True)
        self.undecided_ticks = 0
        if component is not None:
            self.held = COMPONENTS.index(component)
            return Isolation(component, (component,), est, True)
        self.held = None
        return Isolation(None, suspects, math.nan, True)

    def _timeout_suspects(self, alarms, suspects: tuple[str, ...]) -> tuple[str, ...]:
        mask = self.fsm[np.asarray(alarms, dtype=bool)].any(axis=0)
        return _names(mask | np.isin(COMPONENTS, suspects))

    def _decide(self, alarms, completed, estimates, est_sigma, id_ready, excited, reach):
        """``None`` (no alarm) or ``(decided, component, suspects, est_change)``."""
        if not alarms.any():
            return None
        match, explains = consistent_columns(alarms, completed, self.fsm)
        n_match = int(match.sum())
        decided, component, suspects = True, None, match | explains
        if alarms[self.damper_rows].any():
            if not id_ready[self.damper].all():
                decided = False
            else:
                sig = self.significant(estimates, est_sigma) & self.damper
                strong = self.beyond_tolerance(estimates, est_sigma) & self.damper
                suspects = suspects | sig
                # alarmed springs and significant dampers that together fire exactly the alarms
                together = (self.fsm[:, (alarms[:, None] & self.fsm & self.spring).any(axis=0) | sig]).any(axis=1)
                known = np.asarray(completed, dtype=bool) | alarms
                explained = bool(np.array_equal(together[known], alarms[known]))
                held = self.held if self.held is not None and self.damper[self.held] else None
                # dampers beyond tolerance whose columns together fire exactly the alarms
                strong_fit = bool(np.array_equal(self.fsm[:, strong].any(axis=1)[known], alarms[known]))
                if (strong.sum() >= 2 and strong_fit) or n_match >= 2:
                    pass  # a double damper fault, or a signature several columns match: candidate set
                elif (
                    held is not None
                    and sig[held]
                    and strong.sum() <= int(strong[held])
                    and not (alarms & ~self.fsm[:, held]).any()
                ):
                    # the isolated damper, while the evidence stays consistent (a fading signature,
                    # another damper's estimate wandering near the tolerance): only a second damper
                    # beyond tolerance or an alarm outside its column revokes it
                    component = COMPONENTS[held]
                elif n_match == 1 and (match & sig).any() and not (strong & ~match).any():
                    blockers = self.unresolved(estimates, est_sigma, match, excited, reach)
                    if blockers.any():
                        decided, suspects = False, suspects | blockers  # another damper may be changed too: wait
                    else:
                        component = COMPONENTS[int(np.flatnonzero(match)[0])]
                elif (
                    self.partial
                    and sig.sum() == 1
                    and not (strong & ~sig).any()
                    and not (alarms & ~self.fsm[:, sig].any(axis=1)).any()
                    and not self.unresolved(estimates, est_sigma, sig, excited, reach).any()
                ):
                    # the joint estimate names one damper and the alarms lie within its column: the
                    # rest of its tests are just slower (Bs1 shows in three residuals, each weaker than
                    # the joint estimate that pools them)
                    component = COMPONENTS[int(np.flatnonzero(sig)[0])]
                elif n_match == 0 and explained and sig.any():
                    pass  # alarmed springs plus significant dampers explain it: a multiple fault, candidate set
                else:
                    decided = False
        else:
            springs = alarms[:, None] & self.fsm & self.spring
            if not id_ready[springs.any(axis=0)].all():
                decided = False
            elif n_match == 1:
                component = COMPONENTS[int(np.flatnonzero(match)[0])]
        est = float(estimates[COMPONENTS.index(component)]) if component is not None else math.nan
        return decided, component, _names(suspects), est


def _names(mask: np.ndarray) -> tuple[str, ...]:
    return tuple(c for c, m in zip(COMPONENTS, mask, strict=True) if m)


#: Sensor columns of the isolator's matrices, in CHANNELS order (a channel no residual reads: an empty column).
_SENSOR_COLS = np.array([FAULTS.index(ch) if ch in SENSORS else -1 for ch in CHANNELS])


def _sensor_columns(fsm: np.ndarray) -> np.ndarray:
    out = np.zeros((fsm.shape[0], len(CHANNELS)), dtype=bool)
    have = _SENSOR_COLS >= 0
    out[:, have] = fsm[:, _SENSOR_COLS[have]]
    return out


SENSOR_ANY: np.ndarray = _sensor_columns(ISOLATION_FSM)  # 7 x 20: offset, gain, drift or stuck
SENSOR_OFFSET: np.ndarray = _sensor_columns(ISOLATION_OFFSET_FSM)  # 7 x 20: a constant offset


def _strict_supersets(fsm: np.ndarray, sensors: np.ndarray) -> np.ndarray:
    """(components, channels): the channel's column strictly contains the component's."""
    col = fsm[:, :, None]
    sens = sensors[:, None, :]
    return (col <= sens).all(axis=0) & (col != sens).any(axis=0)


class SensorIsolator:
    """The isolation verdict against the sensor faults (``docs/method.md#sensor-faults``).

    Per tick, after :meth:`Isolator.step`: a sensor channel is a candidate when its column
    (any fault, or a constant offset) matches the alarms as a single fault's
    (``consistent_columns``' ``match``: it covers every alarm and equals them on the
    completed residuals), or when its column is the named component's (the isolator may
    name a component from part of its column and the joint identification: the same
    evidence fits the sensor).

    * A candidate is *sure* when every residual of its column is completed, when its
      column is the named component's, or when a signal-level monitor convicted it; it is
      *pending* when some residual of its column is not completed yet.
    * The spring-force offsets are exonerated while the bias monitor is clear
      (``sensor_monitor.BiasMonitor``: no residual has a mean, which a component fault
      never makes and an offset always does).
    * A residual with a mean (``biased``) is a sensor fault's: no component is named
      alone, and the candidates are the convicted channels, else the sensors whose column
      covers the biased and alarmed residuals (else those whose column meets the biased
      ones), even without an alarm.
    * A named component is not blamed alone while a sure candidate remains: the verdict is
      the candidate set (component,) with the sensors (the not-isolable DTC). With only
      pending ones, or while a sensor whose column strictly contains the component's shows a
      first sign (still for 50 ms, or a mean rising in a residual of its column that the
      component does not enter; the first 50 ms of the alarms in any case), for at most
      ``confirm_wait_s`` since the alarms began (its monitors convict it within that), it is
      undecided (the DTCs not completed); then the candidate set, or the component.
    * Bs1's column is also five body channels' (``BODY_HYPOTHESES``): the caller's body test
      (``body_test.BodyTest``) weighs them (pending, for at most ``confirm_wait_s`` from the
      alarms' start) and exonerates them once a Bs1 change fits better than their faults;
      until then they are sure candidates, as before.
    * A candidate set gets the sensor candidates too; an undecided verdict stays as it is.
    """

    def __init__(self, cfg: EvalConfig, dt: float, fsm: np.ndarray = FSM, confirm_wait_s: float = 1.0) -> None:
        fsm = self.fsm = np.asarray(fsm, dtype=bool)
        self.damper = fsm[fsm.sum(axis=1) > 1].any(axis=0)  # as the Isolator's
        self.timeout_ticks = int(cfg.isolation_timeout_s / dt + 1e-9)
        self.wait_ticks = int(confirm_wait_s / dt + 1e-9)
        self.min_wait_ticks = int(0.03 / dt + 1e-9)  # the monitors' first signs need 30 ms
        # per component: the sensors whose column strictly contains its own (any fault or offset)
        self.superset_any = _strict_supersets(fsm, SENSOR_ANY)  # (8, 20)
        self.superset_offset = _strict_supersets(fsm, SENSOR_OFFSET)
        self.reset()

    def reset(self) -> None:
        self.undecided_ticks = 0
        self.alarm_ticks = 0  # consecutive ticks with an alarm
        self.locked: str | None = None  # the component named alone in this alarm episode

    def candidates(
        self,
        alarms: np.ndarray,
        completed: np.ndarray,
        convicted: np.ndarray,
        named: int | None = None,
        offset_clear: bool = False,
        exonerated: np.ndarray | None = None,
        weighing: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(sure, pending)`` per channel (bool, CHANNELS order); ``named``: the component the
        isolation named; ``offset_clear``: the bias monitor exonerates the spring-force offsets;
        ``exonerated`` (20,): channels a test between the named component and their faults
        clears (``body_test.BodyTest``: Bs1 against the body channels); ``weighing`` (20,):
        channels that test is still weighing (pending, not sure). A convicted channel stays a
        candidate either way."""
        a = np.asarray(alarms, dtype=bool)
        known = np.asarray(completed, dtype=bool) | a
        # a single sensor fault: its column covers every alarm and agrees on the completed residuals
        as_any, _ = consistent_columns(a, completed, SENSOR_ANY)
        as_offset, _ = consistent_columns(a, completed, SENSOR_OFFSET)
        same = np.zeros(len(CHANNELS), dtype=bool)
        if named is not None:
            col = self.fsm[:, named][:, None]
            same_any = (SENSOR_ANY == col).all(axis=0)
            same_off = (SENSOR_OFFSET == col).all(axis=0)
            as_any |= same_any
            as_offset |= same_off
            same = same_any | same_off
        if offset_clear:
            as_offset[:] = False  # no mean in the damper residuals: no spring-force offset
            same &= as_any
        conv = np.asarray(convicted, dtype=bool)
        if exonerated is not None and named is not None:
            clear = np.asarray(exonerated, dtype=bool) & ~conv
            as_any &= ~clear
            as_offset &= ~clear
            same &= ~clear
        consistent = as_any | as_offset
        column = np.where(as_any[None, :], SENSOR_ANY, SENSOR_OFFSET)
        complete = (column <= known[:, None]).all(axis=0)
        sure = consistent & (complete | conv | same)
        if weighing is not None and named is not None:
            sure &= ~(np.asarray(weighing, dtype=bool) & ~conv)
        return sure, consistent & ~sure

    def biased_candidates(self, alarms: np.ndarray, biased: np.ndarray, convicted: np.ndarray) -> np.ndarray:
        """The sensors a residual mean points to (see the class docstring)."""
        conv = np.asarray(convicted, dtype=bool)
        b = np.asarray(biased, dtype=bool)
        need = (b | np.asarray(alarms, dtype=bool))[:, None]
        cover = ((SENSOR_ANY >= need).all(axis=0) | (SENSOR_OFFSET >= need).all(axis=0)) & conv
        if cover.any():
            return cover
        cover = (SENSOR_ANY >= need).all(axis=0) | (SENSOR_OFFSET >= need).all(axis=0)
        if cover.any():
            return cover
        return (SENSOR_ANY & b[:, None]).any(axis=0)

    def step(
        self,
        iso: Isolation,
        alarms: np.ndarray,
        completed: np.ndarray,
        convicted: np.ndarray,
        offset_clear: bool = False,
        biased: np.ndarray | None = None,
        rising: np.ndarray | None = None,
        still: np.ndarray | None = None,
        exonerated: np.ndarray | None = None,
        weighing: np.ndarray | None = None,
    ) -> Isolation:
        """This tick's verdict. ``rising`` (7,): a residual's mean starts to move; ``still`` (20,):
        a channel has not moved for a few samples (the monitors' first signs; None: suspect always);
        ``exonerated``, ``weighing`` (20,): channels cleared, or still weighed, for a named Bs1
        (see :meth:`candidates`): while they are weighed the verdict is undecided, for at most
        ``confirm_wait_s`` from the alarms' start, then the candidate set until they are cleared."""
        alarms = np.asarray(alarms, dtype=bool)
        if not alarms.any():
            self.locked = None
        elif (
            self.locked is not None
            and iso.decided
            and iso.component == self.locked
            and not np.asarray(convicted, dtype=bool).any()
        ):
            # named alone once, with the sensors weighed: it stays so while its alarms last,
            # unless a monitor convicts a sensor (no flip to a candidate set on later evidence
            # the component's own fault makes, as a spring's onset transient in the residual means)
            self.alarm_ticks += 1
            return iso
        out = self._step(iso, alarms, completed, convicted, offset_clear, biased, rising, still, exonerated, weighing)
        if out.decided and out.component is not None and alarms.any():
            self.locked = out.component
        return out

    def _step(
        self, iso, alarms, completed, convicted, offset_clear, biased, rising, still, exonerated, weighing
    ) -> Isolation:
        if biased is not None and np.asarray(biased, dtype=bool).any():
            if not alarms.any():
                self.undecided_ticks = self.alarm_ticks = 0
            else:
                self.alarm_ticks += 1
            if not iso.decided:
                return iso
            cand = self.biased_candidates(alarms, biased, convicted)
            sensors = tuple(ch for ch, s in zip(CHANNELS, cand, strict=True) if s)
            self.undecided_ticks = 0
            comps = (iso.component,) if iso.component is not None else iso.candidates
            return Isolation(None, comps, math.nan, True, sensors)
        if not alarms.any():
            self.undecided_ticks = self.alarm_ticks = 0
            return iso
        self.alarm_ticks += 1
        if not iso.decided:
            self.undecided_ticks = 0
            return iso
        named = iso.component
        k = None if named is None else COMPONENTS.index(named)
        # the body test weighs for at most confirm_wait_s from the alarms' start; then its channels are sure
        weighed = weighing if self.alarm_ticks <= self.wait_ticks else None
        sure, pending = self.candidates(alarms, completed, convicted, k, offset_clear, exonerated, weighed)
        conv = np.asarray(convicted, dtype=bool)
        sure |= conv & (SENSOR_ANY >= alarms[:, None]).all(axis=0)  # a convicted sensor that covers the alarms
        pending &= ~sure
        sensors = tuple(ch for ch, s in zip(CHANNELS, sure | pending, strict=True) if s)
        if named is None:  # already a candidate set: the sensors join it
            self.undecided_ticks = 0
            return Isolation(None, iso.candidates, math.nan, True, sensors) if sensors else iso
        if sure.any():
            self.undecided_ticks = 0
            return Isolation(None, (named,), math.nan, True, sensors)
        waiting = self.superset_any[k] | (self.superset_offset[k] & ~offset_clear)
        if rising is not None and still is not None:
            # wait only on a superset sensor that shows a first sign: still, or a mean rising in a
            # residual of its column that the component's fault does not enter
            extra = (SENSOR_ANY | SENSOR_OFFSET) & ~self.fsm[:, k][:, None]
            sign = np.asarray(still, dtype=bool) | (extra & np.asarray(rising, dtype=bool)[:, None]).any(axis=0)
            waiting = waiting & (sign | (self.alarm_ticks <= self.min_wait_ticks))
        if pending.any() or (waiting.any() and self.alarm_ticks <= self.wait_ticks):
            self.undecided_ticks += 1
            if self.undecided_ticks <= self.timeout_ticks:
                return Isolation(None, iso.candidates, math.nan, False, sensors)
            if pending.any():
                return Isolation(None, (named,), math.nan, True, sensors)
        self.undecided_ticks = 0
        return iso
