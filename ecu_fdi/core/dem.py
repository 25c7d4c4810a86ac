"""Dem-style event memory: counter debouncing, the UDS DTC status byte, and what a DTC keeps.

One slot per row of :data:`ecu_fdi.core.dtc.DTC_TABLE`. Every tick each monitor reports
FAILED, PASSED or NOT_COMPLETED for its DTC (:class:`Report`); :meth:`Dem.step` debounces
the reports with AUTOSAR's saturating counters (``c`` in ``[-P, +F]`` ticks of the DTC's
debounce class, jump-up and jump-down; NOT_COMPLETED changes nothing), keeps the ISO
14229-1 status byte (0x50 after a clear and at the first power-up) and returns a
:class:`~ecu_fdi.core.tick.DtcEvent` for every DTC whose status byte changed.

Besides the status byte, each slot keeps, from its last clear on (``clear()`` resets them):

* ``occurrence``: qualified failures (testFailed 0 -> 1), saturating at 255;
* ``max_fdc``: the largest fault detection counter (:meth:`Dem.fdc`, -128..127) seen, 0 at
  the clear;
* ``cycles_since_failed``: operation cycles ended since the last cycle with a qualified
  failure (0 during and at the end of a failing cycle, saturating at 255); ``None`` while
  the DTC never failed (UDS encodes it as 0xFF);
* ``failed_cycles`` (towards confirmation), ``aging`` and ``healing`` (passed cycles while
  confirmed, and while the lamp is requested);
* ``snapshots``: the freeze frames (:class:`Snapshot`) of record 1, the first failure, and
  record 2, the latest one. The Dem lists the slots of a new qualified failure in
  ``new_failures`` and the caller (``DiagnoserCore``) hands the frame to :meth:`Dem.capture`.

``recording`` is ControlDTCSetting (AUTOSAR ``Dem_DisableDTCSetting``): while it is off,
reports change nothing. ``revision`` counts the changes of what must survive a power loss;
:meth:`Dem.to_record` and :meth:`Dem.restore` carry that across one. The rules and their
reasons: ``docs/method.md#debouncing``, ``docs/method.md#status-bits-and-operation-cycles``
and ``docs/method.md#what-a-dtc-keeps``; the bits on the bus:
``docs/contract.md#uds-status-byte``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields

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
#: The status bits a power-up keeps from the stored record (the others belong to the cycle that ended).
POWER_UP_KEEPS = (
    PENDING_DTC
    | CONFIRMED_DTC
    | TEST_FAILED_SINCE_LAST_CLEAR
    | TEST_NOT_COMPLETED_SINCE_LAST_CLEAR
    | WARNING_INDICATOR_REQUESTED
)

#: Saturation of the one-byte counters (occurrence, cycles since failed, confirmation, aging, healing).
COUNTER_MAX = 255
#: ``Dem.to_record()["format"]``: the layout of the record (a change of layout changes it).
RECORD_FORMAT = "ecu_fdi.dem/1"
#: Snapshot record numbers (UDS DTCSnapshotRecordNumber): the first failure since the last clear, the latest.
FIRST, LATEST = 1, 2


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


@dataclass(frozen=True, slots=True)
class Snapshot:
    """A freeze frame: the conditions at the tick a DTC was qualified failed.

    ``residual`` is 1..7 (Res1..Res7) or 0 when no residual applies; ``value`` and
    ``threshold`` are that residual's value and threshold at the tick (NaN with 0), and
    ``stat`` its normalised test statistic (what crossed 1: the windowed test, not the value).
    ``speed`` is the body's longitudinal speed (m/s), ``mass`` the sprung mass the
    diagnosis assumed (kg), ``estimate`` the identified relative change of a component;
    NaN where unknown.
    """

    t: float  # ECU time, s
    cycle: int  # operation cycle number (Dem.operation_cycle)
    speed: float  # m/s, NaN if unknown
    mass: float  # kg, NaN if unknown
    residual: int  # 1..7, 0 if none
    value: float  # residual units
    threshold: float  # residual units
    estimate: float  # relative change, NaN if none
    stat: float = math.nan  # that residual's normalised test statistic (> 1 significant), NaN if none

    def to_dict(self) -> dict[str, float | int | None]:
        """JSON-ready fields (NaN as None: JSON has no NaN)."""
        out: dict[str, float | int | None] = {}
        for name in _SNAPSHOT_FIELDS:
            v = getattr(self, name)
            out[name] = int(v) if name in _SNAPSHOT_INTS else (None if v != v else float(v))
        return out

    @classmethod
    def from_dict(cls, data: object, where: str = "snapshot") -> Snapshot:
        """Inverse of :meth:`to_dict`; :class:`DtcError` naming ``where`` if malformed."""
        if not isinstance(data, dict) or set(data) != set(_SNAPSHOT_FIELDS):
            got = ", ".join(map(str, data)) if isinstance(data, dict) else type(data).__name__
            raise DtcError(f"{where}: expected an object with the fields {', '.join(_SNAPSHOT_FIELDS)}, got {got}")
        values: dict[str, float | int] = {}
        for name in _SNAPSHOT_FIELDS:
            v = data[name]
            if name in _SNAPSHOT_INTS:
                values[name] = _checked_int(v, f"{where}.{name}", 0, 7 if name == "residual" else None)
            elif v is None and name != "t":
                values[name] = math.nan
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                values[name] = float(v)
            else:
                what = "a finite number" if name == "t" else "a finite number or null"
                raise DtcError(f"{where}.{name}: expected {what}, got {v!r}")
        return cls(**values)


_SNAPSHOT_FIELDS = tuple(f.name for f in fields(Snapshot))
_SNAPSHOT_INTS = frozenset(("cycle", "residual"))  # the others are floats, NaN (null) where unknown


def _checked_int(v: object, where: str, lo: int, hi: int | None) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise DtcError(f"{where}: expected an integer {rng}, got {v!r}")
    return v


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

    Per slot, kept since the last clear (lists indexed by slot): ``occurrence``,
    ``max_fdc``, ``cycles_since_failed`` (``None``: never failed), ``failed_cycles``,
    ``aging``, ``healing`` and ``snapshots`` (``{FIRST: Snapshot, LATEST: Snapshot}``,
    empty until the first failure). ``operation_cycle`` counts the cycles started (0 at
    construction). ``new_failures`` lists the slots qualified failed (testFailed 0 -> 1)
    by the latest :meth:`process` / :meth:`step` call; their snapshots are the caller's to
    :meth:`capture`.

    ``confirm_cycles`` maps a kind to its own confirmation threshold (failed operation
    cycles before confirmedDTC); the kinds it does not name use ``cfg.confirm_cycles``.
    """

    def __init__(
        self,
        cfg: DemConfig,
        dt: float,
        table: tuple[DtcDef, ...] = DTC_TABLE,
        confirm_cycles: Mapping[Kind, int] | None = None,
    ) -> None:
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
        confirm = dict(confirm_cycles or {})
        for kind, n_cycles in confirm.items():
            if not isinstance(kind, Kind) or not isinstance(n_cycles, int) or not 1 <= n_cycles <= COUNTER_MAX:
                raise DtcError(
                    f"confirm_cycles: expected a Kind mapped to an integer 1..{COUNTER_MAX}, got {kind!r}: {n_cycles!r}"
                )
        n = self.n = len(table)
        self.fail_at = np.array([classes[d.kind].fail for d in table], dtype=np.int64)  # F
        self.pass_at = np.array([-classes[d.kind].pass_ for d in table], dtype=np.int64)  # -P
        self.confirm_at = [confirm.get(d.kind, cfg.confirm_cycles) for d in table]
        # a component failed by the sequential tests alone confirms by its own cycle count
        self.slow_confirm_at = [max(c, cfg.sequential_confirm_cycles) for c in self.confirm_at]
        self.slow_only = [False] * len(table)  # the slot's failure is the sequential tests' alone
        self._wir = [d.warning_indicator for d in table]
        self._component = [d.kind is Kind.COMPONENT for d in table]
        self.counter = np.zeros(n, dtype=np.int64)
        self.settled = np.full(n, -1, dtype=np.int64)  # the result that is a no-op for a slot, -1 none
        self.idle = False  # the last process() found nothing to do (same results again: nothing to do again)
        self.status_bytes = np.full(n, STATUS_AFTER_CLEAR, dtype=np.int64)
        self.est = np.zeros(n)  # NaN while a failing component DTC has no estimate yet
        self._fresh_est: set[int] = set()  # slots given a new estimate by this process() call
        self.candidates: list[tuple[str, ...]] = [() for _ in table]
        self.occurrence = [0] * n  # qualified failures (testFailed 0 -> 1) since the last clear
        self.max_fdc = [0] * n  # largest fault detection counter since the last clear
        self.cycles_since_failed: list[int | None] = [None] * n  # None: never failed since the last clear
        self.failed_cycles = [0] * n  # operation cycles with a qualified failure (towards confirmation)
        self.aging = [0] * n  # consecutive completed-and-passed cycles while confirmed
        self.healing = [0] * n  # consecutive completed-and-passed cycles while the lamp is requested
        self.snapshots: list[dict[int, Snapshot]] = [{} for _ in table]
        self._awaiting_est: set[int] = set()  # slots whose latest snapshot waits for its first estimate
        self.new_failures: list[int] = []  # slots qualified failed by the latest process() / step()
        self.operation_cycle = 0  # operation cycles started (0: the one of the construction)
        self.recording = True  # ControlDTCSetting: False ignores every report
        self.revision = 0  # changes of what must survive a power loss (to_record's content)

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

    def fdc(self, i: int) -> int:
        """AUTOSAR's fault detection counter of slot ``i``: the debounce counter scaled to -128..127.

        ``round(127 c / F)`` for c >= 0 and ``round(128 c / P)`` for c < 0 (Python's round,
        half to even): 127 at the qualified failure (c = F), -128 at the qualified pass
        (c = -P), 0 after a clear or at the start of an operation cycle.
        """
        c = int(self.counter[i])
        if c >= 0:
            return round(127 * c / int(self.fail_at[i]))
        return round(-128 * c / int(self.pass_at[i]))  # pass_at is -P

    # -- the tick ----------------------------------------------------------------------

    def step(self, reports: Iterable[Report] | Mapping[int, Report]) -> tuple[DtcEvent, ...]:
        """Debounce this tick's reports; return the status changes."""
        if isinstance(reports, Mapping):
            reports = reports.values()
        self._fresh_est = set()  # estimates come with the reports here
        if self.new_failures:
            self.new_failures = []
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
        slow: Iterable[int] | None = None,
    ) -> tuple[DtcEvent, ...]:
        """One tick for every slot: ``results`` (n,) TestResult values in table order.

        ``est`` and ``candidates`` map slots to this tick's estimate and candidate set.
        ``slow``: the slots failed by the sequential tests alone this tick (None: no change
        to what the last call said); such a failure confirms after
        ``cfg.sequential_confirm_cycles`` failed operation cycles instead of ``confirm_cycles``.
        With ``recording`` off the call changes nothing (estimates and candidates included).
        """
        self._fresh_est = set()
        if self.new_failures:
            self.new_failures = []
        if not self.recording:
            self.idle = True  # set_recording(True) wakes the Dem up again
            return ()
        if slow is not None:
            self._set_slow(set(slow))
        if est:
            for i, v in est.items():
                if v == v and self._component[i]:
                    self.est[i] = v
                    self._fresh_est.add(i)
                    if i in self._awaiting_est:
                        self._fill_estimate(i, v)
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

    def _set_slow(self, slow: set[int]) -> None:
        for i in range(self.n):
            flag = i in slow
            if flag != self.slow_only[i]:
                self.slow_only[i] = flag
                self.settled[i] = -1  # the confirmation threshold changed: the next failed report counts again

    def report(
        self, i: int, result: int, est_change: float = math.nan, candidates: tuple[str, ...] | None = None
    ) -> DtcEvent | None:
        """One report for slot ``i`` (ignored while ``recording`` is off)."""
        if not self.recording:
            return None
        self.idle = False
        fresh = i in self._fresh_est
        if est_change == est_change and self._component[i]:  # not NaN: a new estimate
            self.est[i] = est_change
            fresh = True
            if i in self._awaiting_est:
                self._fill_estimate(i, est_change)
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
            if c > 0:
                fdc = round(127 * c / fail_at)  # self.fdc(i), inline: this is the tick's path
                if fdc > self.max_fdc[i]:
                    self.max_fdc[i] = fdc
                    self.revision += 1
            if c < fail_at:
                return None
            self.settled[i] = _FAILED  # further failed reports change nothing (until the next cycle)
            if not before & TEST_FAILED:  # a new qualified failure
                if self._component[i] and not fresh:
                    self.est[i] = math.nan  # the last episode's estimate does not apply
                self.occurrence[i] = min(self.occurrence[i] + 1, COUNTER_MAX)
                self.new_failures.append(i)
            status = (before | _FAILED_SET) & ~_NOT_COMPLETED
            if not before & TEST_FAILED_THIS_OPERATION_CYCLE:  # first qualified failure of this cycle
                self.failed_cycles[i] = min(self.failed_cycles[i] + 1, COUNTER_MAX)
            if self.failed_cycles[i] >= (self.slow_confirm_at[i] if self.slow_only[i] else self.confirm_at[i]):
                status |= CONFIRMED_DTC
                if self._wir[i]:
                    status |= WARNING_INDICATOR_REQUESTED
            if self.cycles_since_failed[i] != 0 or self.aging[i] or self.healing[i]:
                self.cycles_since_failed[i] = 0
                self.aging[i] = self.healing[i] = 0
                self.revision += 1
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
        self.revision += 1
        return DtcEvent(self.table[i].dtc, status, before, float(self.est[i]), self.candidates[i])

    def capture(self, i: int, snapshot: Snapshot) -> None:
        """Store the freeze frame of slot ``i``'s new failure: record 2 always (the latest
        failure), record 1 only if it is empty (the first failure since the last clear; at
        that first failure both records hold the same frame)."""
        if not isinstance(snapshot, Snapshot):
            raise DtcError(f"Dem.capture: expected a Snapshot, got {type(snapshot).__name__}")
        records = self.snapshots[i]
        records.setdefault(FIRST, snapshot)
        records[LATEST] = snapshot
        if snapshot.estimate != snapshot.estimate and self._component[i]:
            self._awaiting_est.add(i)  # the identification is still running: its first estimate completes it
        self.revision += 1

    def _fill_estimate(self, i: int, v: float) -> None:
        """The first identified change of a failure goes into the snapshots captured at it
        (they were frozen with the estimate n/a: a freeze frame names the size once known)."""
        self._awaiting_est.discard(i)
        records = self.snapshots[i]
        latest = records.get(LATEST)
        if latest is None:
            return
        for r, snap in records.items():
            if snap is latest:
                records[r] = dataclasses.replace(snap, estimate=float(v))
        self.revision += 1

    # -- ControlDTCSetting -------------------------------------------------------------

    def set_recording(self, on: bool) -> None:
        """ControlDTCSetting on / off (AUTOSAR ``Dem_EnableDTCSetting`` / ``Dem_DisableDTCSetting``).

        While off, reports change nothing: no status bit, no debounce counter, no counter
        of the memory, no estimate. Operation cycles and clears still apply. A power-up
        (:meth:`restore`) turns it on; it is not part of the record.
        """
        on = bool(on)
        if on and not self.recording:
            self.idle = False  # results that changed while off are taken at the next process()
        self.recording = on

    # -- operation cycle and clear ------------------------------------------------------

    def end_operation_cycle(self) -> tuple[DtcEvent, ...]:
        """Close the operation cycle: pending, aging and healing of the tests that completed;
        one more cycle since the last failure of the DTCs that did not fail in it."""
        self.idle = False
        events = []
        for i in range(self.n):
            before = int(self.status_bytes[i])
            status = before
            failed = before & TEST_FAILED_THIS_OPERATION_CYCLE
            since = self.cycles_since_failed[i]
            if not failed and since is not None and since < COUNTER_MAX:
                self.cycles_since_failed[i] = since + 1
                self.revision += 1
            tested = not before & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
            if tested and not failed:  # completed and never failed
                status &= ~PENDING_DTC
                if self.failed_cycles[i]:
                    self.failed_cycles[i] = 0
                    self.revision += 1
                if status & CONFIRMED_DTC:
                    self.aging[i] += 1
                    self.revision += 1
                    if self.aging[i] >= self.cfg.aging_cycles:  # aged out of the memory
                        status &= ~CONFIRMED_DTC
                        self.aging[i] = 0
                if status & WARNING_INDICATOR_REQUESTED:
                    self.healing[i] += 1
                    self.revision += 1
                    if self.healing[i] >= self.cfg.healing_cycles:
                        status &= ~WARNING_INDICATOR_REQUESTED
                        self.healing[i] = 0
            ev = self._set(i, status, before)
            if ev is not None:
                events.append(ev)
        return tuple(events)

    def start_operation_cycle(self) -> tuple[DtcEvent, ...]:
        """Open a new operation cycle: ``operation_cycle`` + 1, this-cycle bits restart,
        debounce counters restart from 0."""
        events = []
        self.idle = False
        self.operation_cycle += 1
        self.revision += 1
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
        """ClearDiagnosticInformation for one DTC or all: status 0x50, debounce counter,
        occurrence, max FDC, cycles since failed (None), confirmation, aging and healing
        counters, estimate, candidates and snapshots reset. Always a new ``revision``
        (the clear must reach the non-volatile memory even if nothing was stored)."""
        slots = range(self.n) if dtc is None else (self.slot(dtc),)
        self.idle = False
        self.revision += 1
        events = []
        for i in slots:
            self.counter[i] = 0
            self.settled[i] = -1
            self.failed_cycles[i] = self.aging[i] = self.healing[i] = 0
            self.occurrence[i] = self.max_fdc[i] = 0
            self.cycles_since_failed[i] = None
            self.snapshots[i] = {}
            self.est[i] = 0.0
            self.candidates[i] = ()
            ev = self._set(i, STATUS_AFTER_CLEAR, int(self.status_bytes[i]))
            if ev is not None:
                events.append(ev)
        self.new_failures = [i for i in self.new_failures if i not in slots]
        self._awaiting_est.difference_update(slots)
        return tuple(events)

    # -- persistence -------------------------------------------------------------------

    def to_record(self) -> dict:
        """What must survive a power loss, as a JSON-ready dict (same state, same dict).

        ``format`` (:data:`RECORD_FORMAT`), ``dtcs`` (the table's DTC numbers, in slot
        order: a record is only restored into the same table), ``revision``,
        ``operation_cycle``, and per slot ``status``, ``occurrence``, ``max_fdc``,
        ``cycles_since_failed`` (null: never failed), ``failed_cycles``, ``aging``,
        ``healing`` and ``snapshots`` (``{"1": {...}, "2": {...}}``, NaN fields as null).
        Not stored: the debounce counters (AUTOSAR's default: they restart at power-up),
        the estimate and candidates of an active DTC (a power-up clears testFailed, and the
        next failure brings its own), and ``recording``.
        """
        return {
            "format": RECORD_FORMAT,
            "dtcs": [d.dtc for d in self.table],
            "revision": self.revision,
            "operation_cycle": self.operation_cycle,
            "status": [int(s) for s in self.status_bytes],
            "occurrence": list(self.occurrence),
            "max_fdc": list(self.max_fdc),
            "cycles_since_failed": list(self.cycles_since_failed),
            "failed_cycles": list(self.failed_cycles),
            "aging": list(self.aging),
            "healing": list(self.healing),
            "snapshots": [{str(k): s.to_dict() for k, s in sorted(rec.items())} for rec in self.snapshots],
        }

    def restore(self, record: dict) -> None:
        """Power-up with the memory of :meth:`to_record`; :class:`DtcError` if the record is
        malformed or of another DTC table (then nothing changes).

        The power-up rule: a new operation cycle starts (``operation_cycle`` = the stored
        one + 1). Each status keeps pendingDTC, confirmedDTC, testFailedSinceLastClear,
        testNotCompletedSinceLastClear and warningIndicatorRequested (:data:`POWER_UP_KEEPS`);
        testFailed and testFailedThisOperationCycle are cleared (the tests have not run yet
        in this cycle: a fault still present fails again after its debounce time) and
        testNotCompletedThisOperationCycle is set. The debounce counters start at 0, the
        memory's counters and snapshots are the stored ones, ``recording`` is on and
        ``revision`` is the stored one (what is in memory now follows from the record by
        this rule, so there is nothing new to write).
        """
        if not isinstance(record, dict):
            raise DtcError(f"DTC memory record: expected a dict (to_record), got {type(record).__name__}")
        keys = (
            "format",
            "dtcs",
            "revision",
            "operation_cycle",
            "status",
            "occurrence",
            "max_fdc",
            "cycles_since_failed",
            "failed_cycles",
            "aging",
            "healing",
            "snapshots",
        )
        if set(record) != set(keys):
            raise DtcError(f"DTC memory record: expected the keys {', '.join(keys)}, got {', '.join(map(str, record))}")
        if record["format"] != RECORD_FORMAT:
            raise DtcError(f"DTC memory record: expected format {RECORD_FORMAT!r}, got {record['format']!r}")
        ours = [d.dtc for d in self.table]
        theirs = record["dtcs"]
        if theirs != ours:
            if isinstance(theirs, list) and all(isinstance(x, int) and 0 <= x <= 0xFFFFFF for x in theirs):
                missing = [dtc_to_str(x) for x in ours if x not in theirs]
                extra = [dtc_to_str(x) for x in theirs if x not in ours]
                got = (
                    f"{len(theirs)} DTCs (not in it: {', '.join(extra) or '-'}; "
                    f"without: {', '.join(missing) or '-'}; order differs if both are '-')"
                )
            else:
                got = repr(theirs)
            raise DtcError(
                f"DTC memory record: expected the {len(ours)} DTCs of this table in slot order, got {got}: "
                "a record of another DTC table is not restored"
            )
        revision = _checked_int(record["revision"], "DTC memory record: revision", 0, None)
        cycle = _checked_int(record["operation_cycle"], "DTC memory record: operation_cycle", 0, None)
        n = self.n

        def column(key: str, lo: int, hi: int, none_ok: bool = False) -> list:
            v = record[key]
            if not isinstance(v, list) or len(v) != n:
                raise DtcError(f"DTC memory record: {key}: expected a list of {n} values, got {v!r}")
            return [
                None if x is None and none_ok else _checked_int(x, f"DTC memory record: {key}[{i}]", lo, hi)
                for i, x in enumerate(v)
            ]

        status = column("status", 0, 0xFF)
        occurrence = column("occurrence", 0, COUNTER_MAX)
        max_fdc = column("max_fdc", -128, 127)
        since = column("cycles_since_failed", 0, COUNTER_MAX, none_ok=True)
        failed_cycles = column("failed_cycles", 0, COUNTER_MAX)
        aging = column("aging", 0, COUNTER_MAX)
        healing = column("healing", 0, COUNTER_MAX)
        raw = record["snapshots"]
        if not isinstance(raw, list) or len(raw) != n:
            raise DtcError(f"DTC memory record: snapshots: expected a list of {n} objects, got {raw!r}")
        snapshots: list[dict[int, Snapshot]] = []
        for i, rec in enumerate(raw):
            where = f"DTC memory record: snapshots[{i}]"
            if not isinstance(rec, dict) or not set(rec) <= {str(FIRST), str(LATEST)}:
                raise DtcError(f"{where}: expected an object with the records '1' and/or '2', got {rec!r}")
            snapshots.append({int(k): Snapshot.from_dict(rec[k], f"{where}['{k}']") for k in sorted(rec)})
        # all checked: the power-up
        self.revision = revision
        self.operation_cycle = cycle + 1
        self.status_bytes[:] = [(s & POWER_UP_KEEPS) | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE for s in status]
        # in place: a reader holding one of the lists (the UDS server) sees the restored values
        self.occurrence[:], self.max_fdc[:], self.cycles_since_failed[:] = occurrence, max_fdc, since
        self.failed_cycles[:], self.aging[:], self.healing[:] = failed_cycles, aging, healing
        self.snapshots[:] = snapshots
        self.counter[:] = 0
        self.settled[:] = -1
        self.est[:] = 0.0
        self.candidates[:] = [() for _ in self.table]
        self._fresh_est = set()
        self.new_failures = []
        self._awaiting_est = set()
        self.recording = True
        self.idle = False
