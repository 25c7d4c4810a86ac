"""What a test bench sees: the diagnoser's DTC frames decoded off the bus, and the verdict.

The HIL runner and offline replay both build their reports here, from ``FDI_DTC`` frames
only (never from the ECU's internal state), exactly as a bench on the bus would.

An *episode* of a DTC opens when its status has testFailed and confirmedDTC set
(``detected_s`` = that frame's time, i.e. when the DTC became confirmed, or when
testFailed rose again on an already confirmed DTC) and closes when testFailed falls
(``cleared_s``). ``estimated_change`` is the last estimate carried while open.
*Failed episodes* (``detections(failed=True)``) open at testFailed whether the DTC is
confirmed or not: a test's decision, as the sequential tests' first-cycle failure, which is
pending until the next cycle confirms it (``confirmed_s`` when it is seen confirmed).
``decided_by`` (both kinds): which test named the episode's part, from the first
``FDI_Evidence`` frame at or after its opening: ``"windows"``, ``"sequential"`` or ``"both"``.
``component`` is the single candidate of the frame's DTC_Candidates mask, or None when
the mask lists several (an ambiguous detection); communication and ECU DTCs (U codes)
and the baseline's own DTCs (C1A40-64 learning refused, C1A41-56 stored baseline
discarded: C codes that name no suspension part) go to ``other_dtcs``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from cantools.database.can import Database

from ecu_fdi.contract.e2e import E2EStatus, check, e2e_spec
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.contract.uds import CONFIRMED_DTC, PENDING_DTC, TEST_FAILED, status_text
from ecu_fdi.core.dtc import DTC_TABLE, Kind, dtc_to_str, is_sensor_dtc
from ecu_fdi.core.tx import est_not_available, mask_candidates

_MAIN_BITS = TEST_FAILED | PENDING_DTC | CONFIRMED_DTC
EVIDENCE_MESSAGE = "FDI_Evidence"
#: C codes of the table that are not a suspension fault (the baseline's own DTCs, the sensor signals')
_NOT_SUSPENSION = frozenset(d.dtc for d in DTC_TABLE if d.kind is Kind.BASELINE or is_sensor_dtc(d.dtc))


def is_suspension_fault(dtc: int) -> bool:
    """A DTC that reports a suspension fault: a C code, but not one of the baseline's own."""
    return dtc_to_str(dtc)[0] == "C" and dtc not in _NOT_SUSPENSION


@dataclass(slots=True)
class DtcRecord:
    """One decoded FDI_DTC frame."""

    t: float
    dtc: int
    status: int
    est_change: float | None  # None: the ECU had no estimate yet ("not available")
    candidates: tuple[str, ...]


@dataclass(slots=True)
class Episode:
    dtc: int
    detected_s: float
    candidates: set[str] = field(default_factory=set)
    cleared_s: float | None = None
    estimated_change: float | None = None
    confirmed_s: float | None = None  # failed episodes only: when confirmedDTC was first seen set
    decided_by: str | None = None  # "windows", "sequential" or "both" (FDI_Evidence), None: not told


class DtcMonitor:
    """Consumes bus frames, keeps the FDI_DTC timeline and the DTC episodes."""

    def __init__(self, db: Database, t0: float = 0.0) -> None:
        self._msg = db.get_message_by_name("FDI_DTC")
        self._spec = e2e_spec(db, self._msg)
        try:
            self._evidence = db.get_message_by_name(EVIDENCE_MESSAGE)
            self._evidence_spec = e2e_spec(db, self._evidence)
        except KeyError:  # a DBC of before the sequential tests: no decided_by
            self._evidence = None
        self._est_na = est_not_available(db)
        self._last_counter: int | None = None
        self.t0 = t0  # subtracted from frame times (bus clock -> scenario time)
        self.timeline: list[DtcRecord] = []  # status changes only
        self.main_timeline: list[DtcRecord] = []  # changes of testFailed, pending or confirmed
        self.rejected = 0  # DTC frames failing E2E (CRC)
        self._status: dict[int, int] = {}
        self._open: dict[int, Episode] = {}
        self.episodes: list[Episode] = []
        # the same, opened at testFailed whether confirmed or not (a test's decision: a DTC
        # that is only pending, as one the sequential tests failed in its first cycle)
        self._open_failed: dict[int, Episode] = {}
        self.failed_episodes: list[Episode] = []

    def on_frame(self, frame: Frame) -> DtcRecord | None:
        if self._evidence is not None and frame.arbitration_id == self._evidence.frame_id:
            self._on_evidence(frame)
            return None
        if frame.arbitration_id != self._msg.frame_id or frame.is_extended_id:
            return None
        if len(frame.data) != self._msg.length or check(self._spec, frame.data, None) is E2EStatus.ERROR:
            self.rejected += 1
            return None
        sig = self._msg.decode(frame.data, decode_choices=False)
        est = float(sig["DTC_EstChange"])
        rec = DtcRecord(
            frame.timestamp - self.t0,
            int(sig["DTC"]),
            int(sig["DTC_Status"]),
            None if est <= self._est_na else est,
            mask_candidates(int(sig["DTC_Candidates"])),
        )
        self._apply(rec)
        return rec

    def _on_evidence(self, frame: Frame) -> None:
        """FDI_Evidence: which test names each part. It settles ``decided_by`` of the open
        episodes that name one part and do not have it yet (the frame is cyclic, 100 ms: the
        first one at or after the episode's opening tells)."""
        if len(frame.data) != self._evidence.length or check(self._evidence_spec, frame.data, None) is E2EStatus.ERROR:
            self.rejected += 1
            return
        waiting = [
            ep
            for ep in (*self._open.values(), *self._open_failed.values())
            if ep.decided_by is None and len(ep.candidates) == 1
        ]
        if not waiting:
            return
        sig = self._evidence.decode(frame.data, decode_choices=False)
        for ep in waiting:
            (c,) = ep.candidates
            w, q = bool(sig.get(f"Win_Named_{c}", 0)), bool(sig.get(f"Seq_Decided_{c}", 0))
            if w or q:
                ep.decided_by = "both" if w and q else ("windows" if w else "sequential")

    def _apply(self, rec: DtcRecord) -> None:
        prev = self._status.get(rec.dtc)
        if prev != rec.status:
            self.timeline.append(rec)
            self._status[rec.dtc] = rec.status
            if (prev or 0) & _MAIN_BITS != rec.status & _MAIN_BITS:
                self.main_timeline.append(rec)
        failed = bool(rec.status & TEST_FAILED)
        fe = self._open_failed.get(rec.dtc)
        if fe is None and failed:
            fe = Episode(rec.dtc, rec.t)
            self._open_failed[rec.dtc] = fe
            self.failed_episodes.append(fe)
        if fe is not None:
            if failed:
                fe.candidates.update(rec.candidates)
                if rec.est_change is not None:
                    fe.estimated_change = rec.est_change
                if fe.confirmed_s is None and rec.status & CONFIRMED_DTC:
                    fe.confirmed_s = rec.t
            else:
                fe.cleared_s = rec.t
                del self._open_failed[rec.dtc]
        ep = self._open.get(rec.dtc)
        if ep is None and failed and rec.status & CONFIRMED_DTC:
            ep = Episode(rec.dtc, rec.t)
            self._open[rec.dtc] = ep
            self.episodes.append(ep)
        if ep is None:
            return
        if failed:
            ep.candidates.update(rec.candidates)
            if rec.est_change is not None:
                ep.estimated_change = rec.est_change
        else:
            ep.cleared_s = rec.t
            del self._open[rec.dtc]

    def detections(self, failed: bool = False) -> list[dict]:
        """Suspension-fault episodes (C codes) in the report's JSON form. ``failed``: the
        episodes opened at testFailed, confirmed or not (with ``confirmed_s``), instead of
        those opened at confirmedDTC."""
        out = []
        for ep in self.failed_episodes if failed else self.episodes:
            if not is_suspension_fault(ep.dtc):
                continue
            text = dtc_to_str(ep.dtc)
            cands = sorted(ep.candidates, key=_component_order)
            out.append(
                {
                    "component": cands[0] if len(cands) == 1 else None,
                    "candidates": cands,
                    "dtc": text,
                    "detected_s": round(ep.detected_s, 6),
                    "cleared_s": None if ep.cleared_s is None else round(ep.cleared_s, 6),
                    "estimated_change": None if ep.estimated_change is None else round(ep.estimated_change, 6),
                    "decided_by": ep.decided_by,
                }
            )
            if failed:
                out[-1]["confirmed_s"] = None if ep.confirmed_s is None else round(ep.confirmed_s, 6)
        return out

    def other_dtcs(self) -> list[dict]:
        """Communication, ECU, baseline and sensor-signal episodes (U codes, C1A40-64, C1A41-56, C1Bxx)."""
        return [
            {
                "dtc": dtc_to_str(ep.dtc),
                "detected_s": round(ep.detected_s, 6),
                "cleared_s": None if ep.cleared_s is None else round(ep.cleared_s, 6),
            }
            for ep in self.episodes
            if not is_suspension_fault(ep.dtc)
        ]

    def timeline_lines(self, every_change: bool = False) -> list[str]:
        """Human-readable DTC timeline: one line per change of testFailed, pending or
        confirmed (``every_change``: per change of any status bit, e.g. the test-completed
        bits clearing at start-up)."""
        lines = []
        for rec in self.timeline if every_change else self.main_timeline:
            flags = _status_text(rec.status)
            extra = ""
            if rec.candidates:
                extra = f"  {'/'.join(rec.candidates)}"
                if is_suspension_fault(rec.dtc):
                    extra += "  est n/a" if rec.est_change is None else f"  est {rec.est_change * 100:+.1f} %"
            lines.append(f"{rec.t:9.3f} s  {dtc_to_str(rec.dtc)}  status 0x{rec.status:02X} {flags}{extra}")
        return lines


def _component_order(name: str) -> int:
    return COMPONENTS.index(name)


def _status_text(status: int) -> str:
    return f"[{status_text(status)}]"


class ResidualMonitor:
    """Collects the FDI_Residual monitor frames: per residual, time, value, threshold, flags."""

    def __init__(self, db: Database, t0: float = 0.0) -> None:
        self._msg = db.get_message_by_name("FDI_Residual")
        self.t0 = t0
        self.series: dict[int, list[tuple[float, float, float, bool, bool]]] = {j: [] for j in range(1, 8)}

    def on_frame(self, frame: Frame) -> None:
        if frame.arbitration_id != self._msg.frame_id or frame.is_extended_id or len(frame.data) != self._msg.length:
            return
        sig = self._msg.decode(frame.data, decode_choices=False)
        j = int(sig["ResIndex"])
        if j in self.series:
            self.series[j].append(
                (
                    frame.timestamp - self.t0,
                    float(sig[f"Res{j}_Value"]),
                    float(sig[f"Res{j}_Threshold"]),
                    bool(sig["Res_Alarm"]),
                    bool(sig["Res_NotCompleted"]),
                )
            )
