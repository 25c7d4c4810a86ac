"""Dem-style event memory: counter debouncing and the UDS DTC status byte.

One slot per row of :data:`ecu_fdi.core.dtc.DTC_TABLE`. Every tick each monitor reports
FAILED, PASSED or NOT_COMPLETED for its DTC (:class:`Report`); :meth:`Dem.step` debounces
the reports with AUTOSAR's saturating counters (``c`` in ``[-P, +F]`` ticks of the DTC's
debounce class, jump-up and jump-down; NOT_COMPLETED changes nothing), keeps the ISO
14229-1 status byte (0x50 after a clear and at power-up) and returns a
:class:`~ecu_fdi.core.tick.DtcEvent` for every DTC whose status byte changed. The rules and
their reasons: ``docs/method.md#debouncing`` and
``docs/method.md#status-bits-and-operation-cycles``; the bits on the bus:
``docs/contract.md#uds-status-byte``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.uds import (
    CONFIRMED_DTC,
    PENDING_DTC,
    STATUS_AFTER_CLEAR,
    TEST_FAILED,
    TEST_FAILED_SINCE_LAST_CLEAR,
    TEST_FAILED_THIS_OPERATION_CYCLE,
    TEST_NOT_COMPLETED_SINCE_LAST_CLEAR,
    TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE,
    WARNING_INDICATOR_REQUESTED,
)
from ecu_fdi.core.calibration import DemConfig
from ecu_fdi.core.dtc import DTC_TABLE, DtcDef, DtcError, Kind, dtc_to_str
from ecu_fdi.core.tick import DtcEvent

_FAILED_SET = TEST_FAILED | TEST_FAILED_THIS_OPERATION_CYCLE | PENDING_DTC | TEST_FAILED_SINCE_LAST_CLEAR
_NOT_COMPLETED = TEST_NOT_COMPLETED_SINCE_LAST_CLEAR | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE


class TestResult(enum.IntEnum):
    """A monitor's verdict for one tick (AUTOSAR PREPASSED / PREFAILED, or no verdict)."""

    __test__ = False  # not a pytest test class

    NOT_COMPLETED = 0
    PASSED = 1
    FAILED = 2


_NC, _PASSED, _FAILED = int(TestResult.NOT_COMPLETED), int(TestResult.PASSED), int(TestResult.FAILED)


@dataclass(frozen=True, slots=True)
class Report:
    """One monitor's result for one DTC at one tick."""

    dtc: int
    result: TestResult
    est_change: float = math.nan  # NaN keeps the last estimate
    candidates: tuple[str, ...] | None = None  # None keeps the last candidates


def ticks(seconds: float, dt: float) -> int:
    """A debounce time as a tick count (``int(T / dt)``, at least one tick)."""
    # the 1e-9 guards int() against 0.05 / 0.005 = 9.999999999999998
    return max(1, int(seconds / dt + 1e-9))


@dataclass(frozen=True, slots=True)
class Debounce:
    """Counter thresholds of one debounce class, in ticks."""

    fail: int  # F: counter value at which the test is qualified failed
    pass_: int  # P: the test is qualified passed at -P


class Dem:
    """The event memory of every DTC in the table (pure: no clock, no I/O).

    Slots follow the table order. :meth:`process` takes one tick's results of every slot
    as an array and only walks the slots whose report can change something (a saturated
    counter with a settled status is a no-op); :meth:`step` takes :class:`Report` records.
    """

    def __init__(self, cfg: DemConfig, dt: float, table: tuple[DtcDef, ...] = DTC_TABLE) -> None:
        self.cfg = cfg
        self.dt = dt
        self.table = table
        self.index = {d.dtc: i for i, d in enumerate(table)}
        if len(self.index) != len(table):
            raise DtcError("DTC table: expected unique DTC numbers, got duplicates")
        classes = {
            Kind.COMPONENT: Debounce(ticks(cfg.suspension_fail_s, dt), ticks(cfg.suspension_pass_s, dt)),
            Kind.NOT_ISOLABLE: Debounce(ticks(cfg.suspension_fail_s, dt), ticks(cfg.suspension_pass_s, dt)),
            Kind.COMM: Debounce(ticks(cfg.comm_fail_s, dt), ticks(cfg.comm_pass_s, dt)),
            Kind.ECU: Debounce(ticks(cfg.ecu_fail_s, dt), ticks(cfg.ecu_pass_s, dt)),
            Kind.BASELINE: Debounce(ticks(cfg.ecu_fail_s, dt), ticks(cfg.ecu_pass_s, dt)),  # events: at once
        }
        n = self.n = len(table)
        self.fail_at = np.array([classes[d.kind].fail for d in table], dtype=np.int64)  # F
        self.pass_at = np.array([-classes[d.kind].pass_ for d in table], dtype=np.int64)  # -P
        self._wir = [d.warning_indicator for d in table]
        self._component = [d.kind is Kind.COMPONENT for d in table]
        self.counter = np.zeros(n, dtype=np.int64)
        self.settled = np.full(n, -1, dtype=np.int64)  # the result that is a no-op for a slot, -1 none
        self.idle = False  # the last process() found nothing to do (same results again: nothing to do again)
        self.status_bytes = np.full(n, STATUS_AFTER_CLEAR, dtype=np.int64)
        self.est = np.zeros(n)  # NaN while a failing component DTC has no estimate yet
        self._fresh_est: set[int] = set()  # slots given a new estimate by this process() call
        self.candidates: list[tuple[str, ...]] = [() for _ in table]
        self._failed_cycles = [0] * n  # operation cycles with a qualified failure (towards confirmation)
        self._aging = [0] * n  # consecutive completed-and-passed cycles while confirmed
        self._healing = [0] * n  # consecutive completed-and-passed cycles while the lamp is requested

    # -- queries ---------------------------------------------------------------------

    def slot(self, dtc: int) -> int:
        """The slot (table index) of ``dtc``."""
        try:
            return self.index[dtc]
        except KeyError:
            raise DtcError(
                f"Dem: expected a DTC of the table, got {dtc_to_str(dtc) if 0 <= dtc <= 0xFFFFFF else dtc}"
            ) from None

    def status(self, dtc: int) -> int:
        """The UDS status byte of ``dtc``."""
        return int(self.status_bytes[self.slot(dtc)])

    def active(self) -> list[tuple[int, int, float, tuple[str, ...]]]:
        """``(dtc, status, est_change, candidates)`` of every DTC with testFailed set, in table order."""
        return [
            (self.table[i].dtc, int(self.status_bytes[i]), float(self.est[i]), self.candidates[i])
            for i in np.flatnonzero(self.status_bytes & TEST_FAILED)
        ]

    def confirmed(self) -> list[int]:
        """DTCs with confirmedDTC set (what ReadDTCInformation 0x02 / mask 0x08 lists)."""
        return [self.table[i].dtc for i in np.flatnonzero(self.status_bytes & CONFIRMED_DTC)]

    # -- the tick ----------------------------------------------------------------------

    def step(self, reports: Iterable[Report] | Mapping[int, Report]) -> tuple[DtcEvent, ...]:
        """Debounce this tick's reports; return the status changes."""
        if isinstance(reports, Mapping):
            reports = reports.values()
        self._fresh_est = set()  # estimates come with the reports here
        events: list[DtcEvent] = []
        for rep in reports:
            ev = self.report(self.slot(rep.dtc), int(rep.result), rep.est_change, rep.candidates)
            if ev is not None:
                events.append(ev)
        return tuple(events)

    def process(
        self,
        results: np.ndarray,
        est: Mapping[int, float] | None = None,
        candidates: Mapping[int, tuple[str, ...]] | None = None,
    ) -> tuple[DtcEvent, ...]:
        """One tick for every slot: ``results`` (n,) TestResult values in table order.

        ``est`` and ``candidates`` map slots to this tick's estimate and candidate set.
        """
        self._fresh_est = set()
        if est:
            for i, v in est.items():
                if v == v and self._component[i]:
                    self.est[i] = v
                    self._fresh_est.add(i)
        if candidates:
            for i, c in candidates.items():
                self.candidates[i] = c
        # not completed, or the one result a slot is settled on (saturated counter, settled status): no-op
        work = (results != _NC) & (results != self.settled)
        self.idle = not work.any()
        if self.idle:
            return ()
        events = []
        for i in np.flatnonzero(work):
            ev = self.report(int(i), int(results[i]))
            if ev is not None:
                events.append(ev)
        return tuple(events)

    def report(
        self, i: int, result: int, est_change: float = math.nan, candidates: tuple[str, ...] | None = None
    ) -> DtcEvent | None:
        """One report for slot ``i``."""
        self.idle = False
        fresh = i in self._fresh_est
        if est_change == est_change and self._component[i]:  # not NaN: a new estimate
            self.est[i] = est_change
            fresh = True
        if candidates is not None:
            self.candidates[i] = candidates
        if result == _NC:
            return None
        c = int(self.counter[i])
        before = int(self.status_bytes[i])
        if result == _FAILED:
            if self.cfg.jump_up and c < 0:
                c = 0
            fail_at = int(self.fail_at[i])
            c = min(c + 1, fail_at)  # step up, clamped at F
            self.counter[i] = c
            self.settled[i] = -1
            if c < fail_at:
                return None
            self.settled[i] = _FAILED  # further failed reports change nothing (until the next cycle)
            if not before & TEST_FAILED and self._component[i] and not fresh:
                self.est[i] = math.nan  # a new failure: the last episode's estimate does not apply
            status = (before | _FAILED_SET) & ~_NOT_COMPLETED
            if not before & TEST_FAILED_THIS_OPERATION_CYCLE:  # first qualified failure of this cycle
                self._failed_cycles[i] += 1
            if self._failed_cycles[i] >= self.cfg.confirm_cycles:
                status |= CONFIRMED_DTC
                if self._wir[i]:
                    status |= WARNING_INDICATOR_REQUESTED
            self._aging[i] = 0
            self._healing[i] = 0
        else:  # PASSED
            if self.cfg.jump_down and c > 0:
                c = 0
            pass_at = int(self.pass_at[i])
            c = max(c - 1, pass_at)  # step down, clamped at -P
            self.counter[i] = c
            self.settled[i] = -1
            if c > pass_at:
                return None
            self.settled[i] = _PASSED
            status = before & ~(TEST_FAILED | _NOT_COMPLETED)
        return self._set(i, status, before)

    def _set(self, i: int, status: int, before: int) -> DtcEvent | None:
        if status == before:
            return None
        self.status_bytes[i] = status
        return DtcEvent(self.table[i].dtc, status, before, float(self.est[i]), self.candidates[i])

    # -- operation cycle and clear ------------------------------------------------------

    def end_operation_cycle(self) -> tuple[DtcEvent, ...]:
        """Close the operation cycle: pending, aging and healing of the tests that completed."""
        self.idle = False
        events = []
        for i in range(self.n):
            before = int(self.status_bytes[i])
            status = before
            tested = not before & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
            if tested and not before & TEST_FAILED_THIS_OPERATION_CYCLE:  # completed and never failed
                status &= ~PENDING_DTC
                self._failed_cycles[i] = 0
                if status & CONFIRMED_DTC:
                    self._aging[i] += 1
                    if self._aging[i] >= self.cfg.aging_cycles:  # aged out of the memory
                        status &= ~CONFIRMED_DTC
                        self._aging[i] = 0
                if status & WARNING_INDICATOR_REQUESTED:
                    self._healing[i] += 1
                    if self._healing[i] >= self.cfg.healing_cycles:
                        status &= ~WARNING_INDICATOR_REQUESTED
                        self._healing[i] = 0
            ev = self._set(i, status, before)
            if ev is not None:
                events.append(ev)
        return tuple(events)

    def start_operation_cycle(self) -> tuple[DtcEvent, ...]:
        """Open a new operation cycle: this-cycle bits restart, debounce counters restart from 0."""
        events = []
        self.idle = False
        self.counter[:] = 0
        self.settled[:] = -1
        for i in range(self.n):
            before = int(self.status_bytes[i])
            status = (before & ~TEST_FAILED_THIS_OPERATION_CYCLE) | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
            ev = self._set(i, status, before)
            if ev is not None:
                events.append(ev)
        return tuple(events)

    def restart_operation_cycle(self) -> tuple[DtcEvent, ...]:
        """End the current operation cycle and start the next one."""
        return self.end_operation_cycle() + self.start_operation_cycle()

    def clear(self, dtc: int | None = None) -> tuple[DtcEvent, ...]:
        """ClearDiagnosticInformation for one DTC or all: status 0x50, counters and memory reset."""
        slots = range(self.n) if dtc is None else (self.slot(dtc),)
        self.idle = False
        events = []
        for i in slots:
            self.counter[i] = 0
            self.settled[i] = -1
            self._failed_cycles[i] = self._aging[i] = self._healing[i] = 0
            self.est[i] = 0.0
            self.candidates[i] = ()
            ev = self._set(i, STATUS_AFTER_CLEAR, int(self.status_bytes[i]))
            if ev is not None:
                events.append(ev)
        return tuple(events)
