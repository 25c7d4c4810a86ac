"""The diagnoser's transmit side: the frames the ECU sends, built from one tick's results.

Everything about them comes from the DBC (ids, layouts, ranges, cycle times): only the
meaning of the signals is code.

* ``FDI_Status`` every DBC cycle (20 ms): component fault flags, residual alarm and
  not-completed flags, comm-lost flags per sensor node, ECU state, overrun count,
  active DTC count.
* ``FDI_DTC`` on every DTC status change, immediately, plus every DBC cycle (100 ms)
  one DTC whose testFailed bit is set, round-robin (the cyclic repeat of active DTCs).
* ``FDI_Residual`` every tick, one residual per frame, round-robin Res1..Res7.
* ``FDI_BusStats`` every DBC cycle (100 ms): frames received with unknown ids, with DBC
  ids the ECU does not consume, consumed frames rejected, frames the shell failed to
  send; counts since power-up, saturating.
* ``FDI_Evidence`` every DBC cycle (100 ms): per component, whether the windows name it,
  whether the sequential tests decide it, and the sequential test's progress (which test
  decided a DTC, and how much the drive has shown so far).

Values outside a signal's DBC range are saturated to the range (a monitor value, not a
measurement), so encoding never fails at run time. A signal whose value table declares a
"not available" raw value (``n/a``, at one end of its range) keeps that raw value for
"not available": a real value saturates one LSB inside it.

The EcuState values (INIT, RUN, DEGRADED, OVERRUN) are the DBC's value table of
``FDI_Status.EcuState``, read by choice name (:func:`ecu_states`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from cantools.database.can import Database, Signal

from ecu_fdi.contract.dbc import cycle_time_s
from ecu_fdi.contract.e2e import COUNTER_SIGNAL, CRC_SIGNAL, Protector
from ecu_fdi.contract.errors import ContractError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import COMPONENTS, RESIDUALS, SENSOR_NODES
from ecu_fdi.core.tick import DtcEvent, NodeStatus

#: The value-table name of a signal's "not available" raw value.
NOT_AVAILABLE = "n/a"


class LearnView(NamedTuple):
    """What FDI_LearnStatus says: raw LS_State and LS_Baseline, progress 0..1 per component and body."""

    state: int
    baseline: int
    progress: tuple[float, ...]  # Ks1..Ks4, Bs1..Bs4
    body_progress: float


class EvidenceView(NamedTuple):
    """What FDI_Evidence says, per component Ks1..Bs4: the windows name it, the sequential
    tests decide it, and the sequential test's progress (information over what it needs, >= 0)."""

    window: tuple[bool, ...]
    sequential: tuple[bool, ...]
    progress: tuple[float, ...]


class LoadView(NamedTuple):
    """What FDI_Load and FDI_LoadInertia say (raw LoadState; NaN values while estimating)."""

    state: int
    m: float
    x_cg: float
    y_cg: float
    m_sigma: float
    Ixx: float
    Iyy: float
    Izz: float


def value_table(db: Database, message: str, signal: str) -> dict[str, int]:
    """A signal's value table by choice name: ``{"IDLE": 0, ...}``."""
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    return {str(name): int(raw) for raw, name in (sig.choices or {}).items()}


class EcuStates(NamedTuple):
    """The raw EcuState values of FDI_Status, by the DBC's choice names."""

    INIT: int
    RUN: int
    DEGRADED: int
    OVERRUN: int


def ecu_states(db: Database) -> EcuStates:
    """EcuState's values from the DBC's value table (``VAL_ ... EcuState``), by choice name."""
    sig = db.get_message_by_name("FDI_Status").get_signal_by_name("EcuState")
    by_name = {str(name): int(raw) for raw, name in (sig.choices or {}).items()}
    missing = [name for name in EcuStates._fields if name not in by_name]
    if missing:
        raise ContractError(
            f"DBC signal FDI_Status.EcuState: expected value-table entries "
            f"{', '.join(EcuStates._fields)}, missing {', '.join(missing)}"
        )
    return EcuStates(**{name: by_name[name] for name in EcuStates._fields})


def candidate_mask(candidates: tuple[str, ...]) -> int:
    """DTC_Candidates bit mask: bit0 Ks1 .. bit7 Bs4."""
    mask = 0
    for name in candidates:
        mask |= 1 << COMPONENTS.index(name)
    return mask


def mask_candidates(mask: int) -> tuple[str, ...]:
    """Inverse of :func:`candidate_mask`."""
    return tuple(name for i, name in enumerate(COMPONENTS) if mask >> i & 1)


def not_available_raw(sig: Signal) -> int | None:
    """The raw value the signal's value table names ``n/a``, or None if it declares none."""
    raws = [raw for raw, name in (sig.choices or {}).items() if str(name) == NOT_AVAILABLE]
    if len(raws) > 1:
        raise ContractError(f"DBC signal {sig.name}: value table names {NOT_AVAILABLE!r} more than once")
    return int(raws[0]) if raws else None


def est_not_available(db: Database) -> float:
    """DTC_EstChange's "not available" value (physical): its value table's ``n/a`` entry."""
    sig = db.get_message_by_name("FDI_DTC").get_signal_by_name("DTC_EstChange")
    raw = not_available_raw(sig)
    if raw is None:
        raise ContractError(f"DBC signal FDI_DTC.DTC_EstChange: expected a value-table entry {NOT_AVAILABLE!r}")
    return raw * sig.scale + sig.offset


def real_limits(sig: Signal) -> tuple[float, float]:
    """The range a real value of ``sig`` is saturated to: its DBC range, less its ``n/a``
    raw value if the value table declares one (it must lie at an end of the range)."""
    lo, hi = sig.minimum, sig.maximum
    raw = not_available_raw(sig)
    if raw is None:
        return lo, hi
    na, lsb = raw * sig.scale + sig.offset, abs(sig.scale)
    if abs(na - lo) < lsb / 2:
        return na + lsb, hi  # one LSB above "not available"
    if abs(na - hi) < lsb / 2:
        return lo, na - lsb
    raise ContractError(
        f"DBC signal {sig.name}: its {NOT_AVAILABLE!r} value {na} must be the minimum or the "
        f"maximum of its range [{lo}, {hi}], so that no real value saturates onto it"
    )


class _Saturator:
    """Clips physical values into a message's DBC signal ranges before encoding (a NaN, not
    available, becomes 0), and packs them: per signal set one generated function of the values
    in the set's order, then the protector's packer (:meth:`Protector.packer`)."""

    def __init__(self, protector: Protector) -> None:
        self.protector = protector
        self.limits = {
            s.name: real_limits(s) for s in protector.message.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)
        }
        self._clippers: dict[tuple[str, ...], object] = {}

    def clipper(self, names: tuple[str, ...]):
        """``clip(*values) -> tuple``: what ``__call__`` does to those signals, in ``names`` order
        (min(max(value, lo), hi), a NaN 0), generated once per signal set."""
        fn = self._clippers.get(names)
        if fn is None:
            ns: dict[str, object] = {}
            body = []
            for k, name in enumerate(names):
                ns[f"lo{k}"], ns[f"hi{k}"] = self.limits[name]
                body.append(f"    if v{k} != v{k}:\n        v{k} = 0.0")
                # min(max(v, lo), hi) as Python evaluates it: max keeps v unless lo > v, min keeps it unless hi < it
                body.append(f"    v{k} = lo{k} if lo{k} > v{k} else v{k}\n    v{k} = hi{k} if hi{k} < v{k} else v{k}")
            args = ", ".join(f"v{k}" for k in range(len(names)))
            src = f"def clip({args}):\n" + "\n".join(body) + f"\n    return ({args}{',' if names else ''})"
            exec(src, ns)  # noqa: S102 - code built above from the DBC's signal names and limits only
            fn = self._clippers[names] = ns["clip"]
        return fn


_DTC_NAMES = ("DTC", "DTC_Status", "DTC_EstChange", "DTC_Candidates")
_STATS_NAMES = ("RxUnknown", "RxNotConsumed", "RxRejected", "TxFailed")
_LOAD_NAMES = ("LoadState", "LoadMass", "LoadCogX", "LoadCogY", "LoadMassSigma")
_INERTIA_NAMES = ("LoadIxx", "LoadIyy", "LoadIzz")


class Transmitter:
    """Builds the ECU's output frames tick by tick (pure: no I/O, no clock)."""

    def __init__(self, db: Database, dt: float) -> None:
        self.dt = dt
        self._status = Protector(db, "FDI_Status")
        self._dtc = Protector(db, "FDI_DTC")
        self._res = Protector(db, "FDI_Residual")
        self._stats = Protector(db, "FDI_BusStats")
        self._clip_stats = _Saturator(self._stats)
        self._clip_status = _Saturator(self._status)
        self._clip_dtc = _Saturator(self._dtc)
        self._clip_res = _Saturator(self._res)
        self._learn = Protector(db, "FDI_LearnStatus")
        self._load = Protector(db, "FDI_Load")
        self._inertia = Protector(db, "FDI_LoadInertia")
        self._clip_learn = _Saturator(self._learn)
        self._clip_load = _Saturator(self._load)
        self._clip_inertia = _Saturator(self._inertia)
        self._evidence = Protector(db, "FDI_Evidence")
        self._clip_evidence = _Saturator(self._evidence)
        self._ids = {
            p: p.message.frame_id
            for p in (
                self._status,
                self._dtc,
                self._res,
                self._stats,
                self._learn,
                self._load,
                self._inertia,
                self._evidence,
            )
        }
        self.est_not_available = est_not_available(db)
        #: EcuState values (the DBC's value table) for ``step(ecu_state=...)``
        self.states = ecu_states(db)
        # Timers count ticks, not seconds (openpilot style).
        self._status_every = self._ticks(db.get_message_by_name("FDI_Status"))
        self._dtc_every = self._ticks(db.get_message_by_name("FDI_DTC"))
        self._res_every = self._ticks(db.get_message_by_name("FDI_Residual"))
        self._stats_every = self._ticks(db.get_message_by_name("FDI_BusStats"))
        self._learn_every = self._ticks(db.get_message_by_name("FDI_LearnStatus"))
        self._load_every = self._ticks(db.get_message_by_name("FDI_Load"))
        self._inertia_every = self._ticks(db.get_message_by_name("FDI_LoadInertia"))
        self._evidence_every = self._ticks(db.get_message_by_name("FDI_Evidence"))
        #: LS_State, LS_Baseline and LoadState values by name (the DBC's value tables)
        self.learn_states = value_table(db, "FDI_LearnStatus", "LS_State")
        self.baseline_sources = value_table(db, "FDI_LearnStatus", "LS_Baseline")
        self.load_states = value_table(db, "FDI_Load", "LoadState")
        self._rr_dtc = 0
        self._rr_res = 0
        # signal names, spelled once (the frames of every tick look them up)
        self._fault_names = tuple(f"Fault_{name}" for name in COMPONENTS)
        self._alarm_names = tuple((f"ResAlarm_{j + 1}", f"ResNotCompleted_{j + 1}") for j in range(len(RESIDUALS)))
        self._comm_names = tuple(f"CommLost_{node}" for node in SENSOR_NODES)
        self._res_names = tuple((f"Res{j + 1}_Value", f"Res{j + 1}_Threshold") for j in range(len(RESIDUALS)))
        # the signal sets of the cyclic frames, in the order their values are given
        self._status_names = (
            "EcuState",
            "OverrunCount",
            "ActiveDtcCount",
            *self._fault_names,
            *(n for pair in self._alarm_names for n in pair),
            *self._comm_names,
        )
        self._learn_names = ("LS_State", "LS_Baseline", *(f"LS_Progress_{n}" for n in COMPONENTS), "LS_Progress_Body")
        self._evidence_names = tuple(
            f"{kind}_{n}" for n in COMPONENTS for kind in ("Win_Named", "Seq_Decided", "Seq_Progress")
        )
        self._res_frame_names = tuple(
            ("ResIndex", value, threshold, "Res_TestStat", "Res_Alarm", "Res_NotCompleted")
            for value, threshold in self._res_names
        )

    def status_due(self, tick: int) -> bool:
        """True if the FDI_Status frame goes out at ``tick``."""
        return tick % self._status_every == 0

    def learn_due(self, tick: int) -> bool:
        """True if FDI_LearnStatus goes out at ``tick`` (the caller builds its view only then)."""
        return tick % self._learn_every == 0

    def evidence_due(self, tick: int) -> bool:
        """True if FDI_Evidence goes out at ``tick``."""
        return tick % self._evidence_every == 0

    def load_due(self, tick: int) -> bool:
        """True if FDI_Load or FDI_LoadInertia goes out at ``tick``."""
        return tick % self._load_every == 0 or tick % self._inertia_every == 0

    def _ticks(self, message) -> int:
        period = cycle_time_s(message)
        return max(1, int(round(period / self.dt))) if period else 1

    def _packed(self, sat: _Saturator, t: float, names: tuple[str, ...], values: Sequence[float]) -> Frame:
        """The frame of ``values`` (physical, in ``names`` order, one per name): saturated, then
        packed, both through functions generated once per signal set (the bytes of
        ``Protector.encode(..., strict=False)`` of the saturated values)."""
        p = sat.protector
        v = sat.clipper(names)(*values)
        return Frame(t, self._ids[p], p.packer(names, v)(*v))

    def dtc_frame(self, t: float, dtc: int, status: int, est_change: float, candidates: tuple[str, ...]) -> Frame:
        sat = self._clip_dtc
        names = _DTC_NAMES
        v = sat.clipper(names)(float(dtc), float(status), est_change, float(candidate_mask(candidates)))
        if est_change != est_change:  # NaN: no estimate yet -> the DBC's "not available" value
            v = (v[0], v[1], self.est_not_available, v[3])
        return Frame(t, self._ids[sat.protector], sat.protector.packer(names, v)(*v))

    def step(
        self,
        tick: int,
        t: float,
        *,
        residuals: np.ndarray,
        thresholds: np.ndarray,
        alarms: np.ndarray,
        completed: np.ndarray,
        stats: np.ndarray,
        component_flags: tuple[bool, ...],
        node_status: np.ndarray,
        ecu_state: int,
        overrun_count: int,
        events: tuple[DtcEvent, ...],
        active: list[tuple[int, int, float, tuple[str, ...]]],
        rx_counts: tuple[int, int, int] = (0, 0, 0),
        tx_failed: int = 0,
        learn: LearnView | None = None,
        load: LoadView | None = None,
        evidence: EvidenceView | None = None,
    ) -> list[Frame]:
        """The frames of this tick. ``active`` lists (dtc, status, est_change, candidates) with testFailed set."""
        frames: list[Frame] = []
        # Event-driven DTC frames first: a status change goes out at the tick it happens.
        for ev in events:
            frames.append(self.dtc_frame(t, ev.dtc, ev.status, ev.est_change, ev.candidates))
        if tick % self._dtc_every == 0 and active:
            self._rr_dtc %= len(active)
            dtc, status, est, cands = active[self._rr_dtc]
            self._rr_dtc += 1
            frames.append(self.dtc_frame(t, dtc, status, est, cands))
        if tick % self._status_every == 0:
            values = [float(ecu_state), float(min(overrun_count, 255)), float(len(active))]
            values += [float(flag) for flag in component_flags]
            for j in range(len(RESIDUALS)):
                values.append(float(bool(alarms[j])))
                values.append(float(not completed[j]))
            values += [float(node_status[k] != NodeStatus.OK) for k in range(len(self._comm_names))]
            frames.append(self._packed(self._clip_status, t, self._status_names, values))
        if tick % self._res_every == 0:
            j = self._rr_res
            self._rr_res = (j + 1) % len(RESIDUALS)
            st = float(stats[j])
            values = (
                float(j + 1),
                float(residuals[j]),
                float(thresholds[j]),
                st if math.isfinite(st) else 0.0,
                float(bool(alarms[j])),
                float(not completed[j]),
            )
            frames.append(self._packed(self._clip_res, t, self._res_frame_names[j], values))
        if tick % self._stats_every == 0:
            unknown, not_consumed, rejected = rx_counts
            values = (float(unknown), float(not_consumed), float(rejected), float(tx_failed))
            frames.append(self._packed(self._clip_stats, t, _STATS_NAMES, values))
        if learn is not None and tick % self._learn_every == 0:
            values = [float(learn.state), float(learn.baseline)]
            values += [_percent(p) for p in learn.progress]
            values.append(_percent(learn.body_progress))
            frames.append(self._packed(self._clip_learn, t, self._learn_names, values))
        if load is not None and tick % self._load_every == 0:
            values = (float(load.state), load.m, load.x_cg, load.y_cg, load.m_sigma)
            frames.append(self._packed(self._clip_load, t, _LOAD_NAMES, values))
        if load is not None and tick % self._inertia_every == 0:
            frames.append(self._packed(self._clip_inertia, t, _INERTIA_NAMES, (load.Ixx, load.Iyy, load.Izz)))
        if evidence is not None and tick % self._evidence_every == 0:
            values = []
            for w, q, p in zip(evidence.window, evidence.sequential, evidence.progress, strict=True):
                values.append(float(bool(w)))
                values.append(float(bool(q)))
                # 10 % steps, rounded down (never shows "completed" early), saturating at 150 %
                values.append(0.0 if p != p else 10.0 * math.floor(min(max(p, 0.0), 1.5) * 10.0 + 1e-9))
            frames.append(self._packed(self._clip_evidence, t, self._evidence_names, values))
        return frames


def _percent(fraction: float) -> float:
    """Progress 0..1 as the signal's percent, rounded down to its 4 % steps (never shows 100 % early)."""
    if fraction != fraction:
        return 0.0
    return 4.0 * math.floor(min(max(fraction, 0.0), 1.0) * 25.0 + 1e-9)
