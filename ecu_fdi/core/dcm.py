"""The diagnostic server (AUTOSAR's Dcm): UDS requests in, answers out (``docs/uds.md``).

:meth:`Dcm.handle` takes one whole request (the ISO-TP payload), whether it came
physically or functionally addressed, and the ECU time of the tick it is handled at,
and returns an :class:`Answer`. It does no I/O and reads no clock: the shell hands it the
requests between two ticks, in the tick thread, and sends its answers
(``ecu_fdi.shell.uds``). So a request changes the diagnoser's state between ticks, never
inside one, and the same requests at the same ticks give the same answers.

The checks run in the order of ``docs/uds.md`` ("Negative answers and their order"): the
general ones of ISO 14229-1 (SID, session, length, subfunction, subfunction in session,
security), then each service's own. A service handler raises :class:`Nrc` to answer
negatively; :meth:`Dcm.handle` applies the suppress-positive-response bit and the
functional-addressing suppression of NRCs 0x11, 0x12, 0x31, 0x7E and 0x7F.

A request whose change must survive a power loss (a clear, a written DID, a stored or
erased baseline, an ended operation cycle) returns its final answer together with the
:class:`Write` records that must be durable before it is sent; the shell answers 0x78
(response pending) meanwhile, when it has a non-volatile memory to write.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.contract.uds import (
    ALL_DTCS,
    BASELINE_SOURCES,
    DEFAULT_SESSION,
    DID_BY_NUMBER,
    DTC_FORMAT_ISO14229,
    EXTENDED_RECORDS,
    EXTENDED_SESSION,
    LEARN_STATES,
    MAX_DIDS_PER_READ,
    P2_S,
    P2_STAR_S,
    ROUTINE_BY_RID,
    ROUTINE_START,
    ROUTINE_STOP,
    S3_S,
    SECURITY_ATTEMPTS,
    SECURITY_DELAY_S,
    SERVICE_BY_SID,
    SNAPSHOT_DIDS,
    SNAPSHOT_RECORDS,
    STATUS_AVAILABILITY_MASK,
    TOLERANCE_RANGE,
    Did,
    security_key,
)
from ecu_fdi.core.baseline import calibration_id
from ecu_fdi.core.dtc import component_dtc

#: NRCs a functionally addressed request never gets (ISO 14229-1, 7.5)
_FUNCTIONAL_QUIET = frozenset({0x11, 0x12, 0x31, 0x7E, 0x7F})
#: the NvM blocks (``docs/uds.md#non-volatile-memory``)
DEM_BLOCK, BASELINE_BLOCK, SETTINGS_BLOCK = "dem", "baseline", "settings"
#: the sequential tests' evidence, written at the end of an operation cycle (ecu_fdi.core.sequential)
EVIDENCE_BLOCK = "evidence"

# FDI_LearnRequest command values (the DBC's LR_Command value table), which the routine reuses
_LEARN_START, _LEARN_STOP, _LEARN_CLEAR = 1, 2, 4


class Nrc(Exception):
    """A negative answer: raised by a check, turned into ``7F SID NRC`` by :meth:`Dcm.handle`."""

    def __init__(self, code: int) -> None:
        super().__init__(f"NRC 0x{code:02X}")
        self.code = code


@dataclass(frozen=True, slots=True)
class Write:
    """A block that must be durable before the answer goes out (``record`` None: erase it)."""

    block: str
    record: dict | None


@dataclass(frozen=True, slots=True)
class Answer:
    """What to send for one request.

    ``response`` is the final answer (None: nothing at all). ``suppress``: a positive
    answer the tester asked not to get (sent anyway if a 0x78 went before it). ``writes``
    must be durable first. ``reset``: restart the ECU once the answer is out (0x11).
    """

    response: bytes | None
    suppress: bool = False
    writes: tuple[Write, ...] = ()
    reset: bool = False

    @property
    def negative(self) -> bool:
        return self.response is not None and self.response[0] == 0x7F


@dataclass(frozen=True, slots=True)
class Identity:
    """The ECU's identification DIDs (0xF18C, 0xF195)."""

    serial: str = "FDI-000000000001"
    software_version: str = ""


def _ascii(text: str, n: int) -> bytes:
    return text.encode("ascii", errors="replace")[:n].ljust(n, b" ")


def _u(x: float, scale: float, hi: int, na: int | None = None) -> int:
    """A physical value as a raw unsigned integer of ``scale`` per bit, clamped to 0..hi."""
    if x is None or not math.isfinite(x):
        return na if na is not None else 0
    return int(min(max(round(x / scale), 0), hi))


def _s(x: float, scale: float, na: int = 0x7FFF) -> int:
    """A physical value as a raw int16 of ``scale`` per bit (clamped; ``na`` if not finite)."""
    if x is None or not math.isfinite(x):
        return na
    return int(min(max(round(x / scale), -0x7FFF), 0x7FFE))


def _f32(x: float) -> float:
    return float(x) if x is not None else math.nan


class Dcm:
    """The UDS server of one :class:`~ecu_fdi.core.ecu.Ecu` (see the module docstring).

    ``seed`` gives 4 random bytes per requestSeed (the shell: ``os.urandom``; tests: a
    seeded generator).
    """

    def __init__(self, ecu, identity: Identity, seed: Callable[[], bytes]) -> None:
        self.ecu = ecu
        self.identity = identity
        self._seed_source = seed
        self.last = None  # the last TickOutput (residual statistics)
        self._power_up()

    def _power_up(self) -> None:
        self.session = DEFAULT_SESSION
        self.unlocked = False
        self._seed: bytes | None = None  # the seed a sendKey must answer
        self._attempts = 0
        self._delay_until = -math.inf
        self._last_request_t = 0.0

    # -- the shell's side ----------------------------------------------------------------

    def reset(self, ecu) -> None:
        """After an ECUReset: serve ``ecu`` (the restarted one) from the default session."""
        self.ecu = ecu
        self.last = None
        self._power_up()

    def after_tick(self, out) -> None:
        """Every tick: keep its output for the residual statistics, and time out the
        non-default session after S3 without a request."""
        self.last = out
        if self.session != DEFAULT_SESSION and out.t - self._last_request_t > S3_S:
            self._leave_extended()

    @property
    def core(self):
        return self.ecu.core

    @property
    def dem(self):
        return self.ecu.core.diagnostics.dem

    # -- a request -----------------------------------------------------------------------

    def handle(self, request: bytes, functional: bool, t: float) -> Answer:
        """Answer one request (the checks and the suppression of the module docstring)."""
        self._last_request_t = t
        if not request:
            return Answer(None)  # an empty ISO-TP message carries no SID: nothing to answer
        sid = request[0]
        suppress = False
        try:
            svc = SERVICE_BY_SID.get(sid)
            if svc is None:
                raise Nrc(0x11)
            if self.session not in svc.sessions:
                raise Nrc(0x7F)
            if svc.subfunctions:
                if len(request) < 2:
                    raise Nrc(0x13)
                sub = request[1] & 0x7F if svc.suppress_bit else request[1]
                if sub not in svc.subfunctions:
                    raise Nrc(0x12)
                suppress = svc.suppress_bit and bool(request[1] & 0x80)
            if svc.security and not self.unlocked:
                raise Nrc(0x33)
            answer = self._SERVICES[sid](self, request, t)
        except Nrc as nrc:
            if functional and nrc.code in _FUNCTIONAL_QUIET:
                return Answer(None)
            return Answer(bytes((0x7F, sid, nrc.code)))
        if suppress:
            return Answer(answer.response, True, answer.writes, answer.reset)
        return answer

    # -- 0x10 DiagnosticSessionControl -----------------------------------------------------

    def _session(self, req: bytes, t: float) -> Answer:
        if len(req) != 2:
            raise Nrc(0x13)
        session = req[1] & 0x7F
        if session == DEFAULT_SESSION:
            self._leave_extended()
        else:
            self.session = EXTENDED_SESSION
            self.unlocked, self._seed = False, None  # a session start locks security again
        p2 = round(P2_S * 1000)
        p2_star = round(P2_STAR_S * 100)
        return Answer(bytes((0x50, session)) + struct.pack(">HH", p2, p2_star))

    def _leave_extended(self) -> None:
        self.session = DEFAULT_SESSION
        self.unlocked, self._seed = False, None
        self.dem.set_recording(True)

    # -- 0x11 ECUReset ---------------------------------------------------------------------

    def _reset(self, req: bytes, t: float) -> Answer:
        if len(req) != 2:
            raise Nrc(0x13)
        return Answer(bytes((0x51, req[1] & 0x7F)), reset=True)

    # -- 0x14 ClearDiagnosticInformation ------------------------------------------------------

    def _clear(self, req: bytes, t: float) -> Answer:
        if len(req) != 4:
            raise Nrc(0x13)
        group = int.from_bytes(req[1:4], "big")
        dem = self.dem
        if group != ALL_DTCS and group not in dem.index:
            raise Nrc(0x31)
        events = dem.clear(None if group == ALL_DTCS else group)
        self.core.queue_events(events)
        # a repaired car starts its evidence afresh: what the old part showed must not blame the new one
        self.core.clear_evidence()
        return Answer(b"\x54", writes=(Write(DEM_BLOCK, dem.to_record()), Write(EVIDENCE_BLOCK, None)))

    # -- 0x19 ReadDTCInformation ---------------------------------------------------------------

    def _read_dtc(self, req: bytes, t: float) -> Answer:
        sub = req[1]
        want = {0x01: 3, 0x02: 3, 0x04: 6, 0x06: 6, 0x0A: 2}[sub]
        if len(req) != want:
            raise Nrc(0x13)
        dem = self.dem
        table, status = dem.table, dem.status_bytes
        if sub in (0x01, 0x02):
            mask = req[2]
            hits = [i for i in range(dem.n) if int(status[i]) & mask]
            if sub == 0x01:
                return Answer(
                    bytes((0x59, 0x01, STATUS_AVAILABILITY_MASK, DTC_FORMAT_ISO14229)) + struct.pack(">H", len(hits))
                )
            body = b"".join(table[i].dtc.to_bytes(3, "big") + bytes((int(status[i]),)) for i in hits)
            return Answer(bytes((0x59, 0x02, STATUS_AVAILABILITY_MASK)) + body)
        if sub == 0x0A:
            body = b"".join(d.dtc.to_bytes(3, "big") + bytes((int(status[i]),)) for i, d in enumerate(table))
            return Answer(bytes((0x59, 0x0A, STATUS_AVAILABILITY_MASK)) + body)
        dtc = int.from_bytes(req[2:5], "big")
        record = req[5]
        slot = dem.index.get(dtc)
        if slot is None:
            raise Nrc(0x31)
        head = bytes((0x59, sub)) + req[2:5] + bytes((int(status[slot]),))
        if sub == 0x04:
            if record != 0xFF and record not in SNAPSHOT_RECORDS:
                raise Nrc(0x31)
            stored = dem.snapshots[slot]
            records = SNAPSHOT_RECORDS if record == 0xFF else (record,)
            body = b"".join(
                bytes((r, len(SNAPSHOT_DIDS))) + self._snapshot_data(stored[r]) for r in records if r in stored
            )
            return Answer(head + body)
        if record != 0xFF and record not in EXTENDED_RECORDS:
            raise Nrc(0x31)
        records = tuple(EXTENDED_RECORDS) if record == 0xFF else (record,)
        return Answer(head + b"".join(bytes((r,)) + self._extended(slot, r) for r in records))

    @staticmethod
    def _snapshot_data(s) -> bytes:
        values = (
            (_u(s.t, 0.001, 0xFFFFFFFF), min(int(s.cycle), 0xFFFF)),
            (_u(s.speed, 0.01, 0xFFFE, 0xFFFF),),
            (_u(s.mass, 0.1, 0xFFFE, 0xFFFF),),
            (int(s.residual), _f32(s.value), _f32(s.threshold), _f32(s.stat)),
            (_s(s.estimate, 1e-4),),
        )
        return b"".join(
            d.did.to_bytes(2, "big") + struct.pack(d.format, *v) for d, v in zip(SNAPSHOT_DIDS, values, strict=True)
        )

    def _extended(self, slot: int, record: int) -> bytes:
        dem = self.dem
        if record == 0x01:
            return bytes((min(int(dem.occurrence[slot]), 255),))
        if record == 0x02:
            return bytes((min(int(dem.aging[slot]), 255),))
        if record == 0x03:
            return struct.pack(">b", max(-128, min(127, int(dem.max_fdc[slot]))))
        if record == 0x04:
            c = dem.cycles_since_failed[slot]
            return bytes((0xFF if c is None else min(int(c), 0xFE),))
        return bytes((min(int(dem.failed_cycles[slot]), 255),))

    # -- 0x22 ReadDataByIdentifier ---------------------------------------------------------------

    def _read_did(self, req: bytes, t: float) -> Answer:
        n = len(req) - 1
        if n < 2 or n % 2 or n // 2 > MAX_DIDS_PER_READ:
            raise Nrc(0x13)
        dids = [int.from_bytes(req[i : i + 2], "big") for i in range(1, len(req), 2)]
        if any(d not in DID_BY_NUMBER for d in dids):
            raise Nrc(0x31)
        out = bytearray(b"\x62")
        for d in dids:
            out += d.to_bytes(2, "big") + self.did_data(DID_BY_NUMBER[d])
        return Answer(bytes(out))

    def did_data(self, did: Did) -> bytes:
        """The current value of a DID, encoded as ``docs/uds.md`` says."""
        core = self.core
        control = core.control
        n = did.did
        if n == 0xF186:
            return bytes((self.session,))
        if n == 0xF18C:
            return _ascii(self.identity.serial, did.length)
        if n == 0xF195:
            return _ascii(self.identity.software_version or control.version, did.length)
        if n == 0xFD00:
            return _ascii(calibration_id(control.nominal), did.length)
        if n == 0xFD01:
            cal = control.cal
            v = cal.vehicle
            values = (*v.Ks, *v.Bs)
            u = cal.uncertainty  # a learned baseline's sigmas, or the calibration's production spread
            sig = (*u.Ks, *u.Bs)
            raw = [BASELINE_SOURCES.index(control.source)]
            for x, s in zip(values, sig, strict=True):
                raw += [_u(x, 0.01, 0xFFFFFFFF), _u(s, 1e-5, 0xFFFF)]
            return struct.pack(did.format, *raw)
        if n == 0xFD02:
            load = core.load
            if load is None:
                return struct.pack(did.format, 2, 0xFFFF, 0x7FFF, 0x7FFF, 0xFFFF)
            if not load.ready:
                return struct.pack(did.format, 0, 0xFFFF, 0x7FFF, 0x7FFF, 0xFFFF)
            e = load.estimate
            return struct.pack(
                did.format,
                1,
                _u(e.m, 0.1, 0xFFFE, 0xFFFF),
                _s(e.x_cg, 0.001),
                _s(e.y_cg, 0.001),
                _u(e.m_sigma, 0.01, 0xFFFE, 0xFFFF),
            )
        if n == 0xFD03:
            p = self._progress()
            percent = (round(100 * x) for x in p)
            return struct.pack(did.format, LEARN_STATES.index(control.state), round(100 * float(np.min(p))), *percent)
        if n == 0xFD10:
            out = self.last
            raw = []
            for i in range(7):
                if out is None:
                    raw += [math.nan, math.nan, math.nan, 0]
                    continue
                stat = out.stat[i] if out.stat is not None else math.nan
                flags = (1 if out.completed[i] else 0) | (2 if out.alarms[i] else 0)
                raw += [float(out.residuals[i]), float(out.thresholds[i]), float(stat), flags]
            return struct.pack(did.format, *raw)
        if n == 0xFD11:
            dem = self.dem
            raw = []
            for c in COMPONENTS:
                i = dem.index[component_dtc(c).dtc]
                known = dem.occurrence[i] > 0 and dem.est[i] == dem.est[i]  # identified since the last clear
                raw.append(_s(float(dem.est[i]), 1e-4) if known else 0x7FFF)
            return struct.pack(did.format, *raw)
        if n == 0xFD20:
            theta = core.diagnostics.tolerance()
            return struct.pack(did.format, *(_u(x, 1e-4, 0xFFFF) for x in theta))
        raise Nrc(0x31)  # a DID of the table without an encoder: a defect, answered as not offered

    def _progress(self) -> np.ndarray:
        """(11,) learning progress in 0..1: the learner's while learning, else the last learning's."""
        p = self.core.learning_progress()
        p = self.core.control.progress if p is None else p
        return np.clip(np.nan_to_num(np.asarray(p, dtype=float)), 0.0, 1.0)

    # -- 0x27 SecurityAccess ------------------------------------------------------------------

    def _security(self, req: bytes, t: float) -> Answer:
        sub = req[1] & 0x7F
        if sub == 0x01:
            if len(req) != 2:
                raise Nrc(0x13)
            if t < self._delay_until:
                raise Nrc(0x37)
            if self.unlocked:
                return Answer(b"\x67\x01\x00\x00\x00\x00")
            seed = self._seed_source()
            while seed == b"\x00\x00\x00\x00":
                seed = self._seed_source()
            self._seed = seed
            return Answer(b"\x67\x01" + seed)
        if len(req) != 6:
            raise Nrc(0x13)
        if self._seed is None:
            raise Nrc(0x24)
        if t < self._delay_until:
            raise Nrc(0x37)
        seed, self._seed = self._seed, None  # a seed answers one key
        if req[2:6] != security_key(seed):
            self._attempts += 1
            if self._attempts >= SECURITY_ATTEMPTS:
                self._attempts = 0
                self._delay_until = t + SECURITY_DELAY_S
                raise Nrc(0x36)
            raise Nrc(0x35)
        self._attempts = 0
        self.unlocked = True
        return Answer(b"\x67\x02")

    # -- 0x2E WriteDataByIdentifier ------------------------------------------------------------

    def _write_did(self, req: bytes, t: float) -> Answer:
        # the service's security (step 6) is checked before: docs/uds.md lists it in this order too
        if len(req) < 3:
            raise Nrc(0x13)
        n = int.from_bytes(req[1:3], "big")
        did = DID_BY_NUMBER.get(n)
        if did is None or not did.writable:
            raise Nrc(0x31)
        data = req[3:]
        if len(data) != did.length:
            raise Nrc(0x13)
        # the only writable DID: the operator's tolerance (0xFD20)
        theta = [raw * 1e-4 for raw in struct.unpack(did.format, data)]
        lo, hi = TOLERANCE_RANGE
        if any(not lo - 1e-12 <= x <= hi + 1e-12 for x in theta):
            raise Nrc(0x31)
        self.core.set_tolerance(tuple(theta))
        return Answer(b"\x6e" + req[1:3], writes=(Write(SETTINGS_BLOCK, {"theta_min": theta}),))

    # -- 0x31 RoutineControl -------------------------------------------------------------------

    def _routine(self, req: bytes, t: float) -> Answer:
        if len(req) < 4:
            raise Nrc(0x13)
        control_type = req[1] & 0x7F
        rid = int.from_bytes(req[2:4], "big")
        routine = ROUTINE_BY_RID.get(rid)
        if routine is None:
            raise Nrc(0x31)
        if control_type not in routine.controls:
            raise Nrc(0x12)
        if control_type in routine.secured and not self.unlocked:
            raise Nrc(0x33)
        if len(req) != 4:
            raise Nrc(0x13)
        head = bytes((0x71, control_type)) + req[2:4]
        core = self.core
        control = core.control
        if rid == 0x0201:
            if control_type == ROUTINE_START:
                if core.learner is not None:
                    raise Nrc(0x22)
                control.command(core, _LEARN_START)
                return Answer(head + b"\x01")
            if control_type == ROUTINE_STOP:
                if core.learner is None:
                    raise Nrc(0x24)
                control.to_store = None
                control.command(core, _LEARN_STOP)
                writes = ()
                if control.to_store is not None:
                    writes = (Write(BASELINE_BLOCK, control.to_store.to_record()),)
                    control.to_store = None
                return Answer(head + bytes((LEARN_STATES.index(control.state),)), writes=writes)
            # results
            if control.state == "IDLE" and core.learner is None and control.result is None:
                raise Nrc(0x24)
            overall = round(100 * float(np.min(self._progress())))
            return Answer(head + bytes((LEARN_STATES.index(control.state), overall)))
        if rid == 0x0202:
            control.command(core, _LEARN_CLEAR)
            control.to_erase = False  # erased through this answer's write, not by the next tick's output
            return Answer(head + b"\x00", writes=(Write(BASELINE_BLOCK, None),))
        # 0x0203: the settable ignition cycle
        events = self.dem.restart_operation_cycle()
        self.core.queue_events(events)
        return Answer(head + b"\x00", writes=(Write(DEM_BLOCK, self.dem.to_record()),))

    # -- 0x3E TesterPresent, 0x85 ControlDTCSetting ------------------------------------------------

    def _tester_present(self, req: bytes, t: float) -> Answer:
        if len(req) != 2:
            raise Nrc(0x13)
        return Answer(b"\x7e\x00")

    def _dtc_setting(self, req: bytes, t: float) -> Answer:
        if len(req) not in (2, 5):
            raise Nrc(0x13)
        if len(req) == 5 and req[2:5] != b"\xff\xff\xff":
            raise Nrc(0x31)
        on = (req[1] & 0x7F) == 0x01
        self.dem.set_recording(on)
        return Answer(bytes((0xC5, req[1] & 0x7F)))

    _SERVICES = {
        0x10: _session,
        0x11: _reset,
        0x14: _clear,
        0x19: _read_dtc,
        0x22: _read_did,
        0x27: _security,
        0x2E: _write_did,
        0x31: _routine,
        0x3E: _tester_present,
        0x85: _dtc_setting,
    }
