"""UDS: the DTC status byte, and the diagnostic server's contract (``docs/uds.md``).

The status byte (ISO 14229-1, annex D.2) is what ``FDI_DTC.DTC_Status`` carries: one
definition for the ECU's Dem, its transmit side and every reader of its frames;
``docs/contract.md`` gives the meaning of each bit as this ECU sets it. The rest are the
server's tables as data: addresses, services, DIDs, routines, snapshot and extended data
records, the security key.
"""

import re
import struct
from dataclasses import dataclass

from ecu_fdi.contract.errors import DtcError

TEST_FAILED = 0x01
TEST_FAILED_THIS_OPERATION_CYCLE = 0x02
PENDING_DTC = 0x04
CONFIRMED_DTC = 0x08
TEST_NOT_COMPLETED_SINCE_LAST_CLEAR = 0x10
TEST_FAILED_SINCE_LAST_CLEAR = 0x20
TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE = 0x40
WARNING_INDICATOR_REQUESTED = 0x80

#: Status byte after ClearDiagnosticInformation and at power-up.
STATUS_AFTER_CLEAR = TEST_NOT_COMPLETED_SINCE_LAST_CLEAR | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE  # 0x50

#: Short names of the bits, bit 0 first (``status_text``).
BIT_NAMES = ("TF", "TFTOC", "PDTC", "CDTC", "TNCSLC", "TFSLC", "TNCTOC", "WIR")


#: The DTC code layout (SAE J2012 / ISO 15031-6, ``docs/contract.md#dtc-code-layout``): bits 15-14
#: of the 2-byte base are the letter, bits 13-12 the first digit, bits 11-0 three hex digits;
#: the third byte is the failure-type byte.
_LETTERS = "PCBU"
_DTC_RE = re.compile(r"^([PCBU])([0-3])([0-9A-F]{3})-([0-9A-F]{2})$")


def dtc_to_str(dtc: int) -> str:
    """SAE J2012 text of a 3-byte DTC: ``0x5A1092 -> "C1A10-92"``."""
    if not isinstance(dtc, int) or not 0 <= dtc <= 0xFFFFFF:
        raise DtcError(f"DTC: expected an integer 0..0xFFFFFF, got {dtc!r}")
    base = dtc >> 8
    # letter from bits 15-14, first digit from bits 13-12, then three hex digits
    return f"{_LETTERS[base >> 14]}{(base >> 12) & 0x3}{base & 0xFFF:03X}-{dtc & 0xFF:02X}"


def str_to_dtc(text: str) -> int:
    """Inverse of :func:`dtc_to_str`: ``"C1A10-92" -> 0x5A1092`` (case-insensitive)."""
    m = _DTC_RE.match(text.strip().upper()) if isinstance(text, str) else None
    if m is None:
        raise DtcError(
            f"DTC text: expected a letter PCBU, a digit 0-3, three hex digits, '-' and the failure-type byte "
            f"(e.g. 'C1A10-92'), got {text!r}"
        )
    letter, first, rest, ftb = m.groups()
    base = (_LETTERS.index(letter) << 14) | (int(first) << 12) | int(rest, 16)
    return (base << 8) | int(ftb, 16)


def status_text(status: int) -> str:
    """Short names of the set status bits, e.g. ``"TF TFTOC PDTC CDTC TFSLC"``."""
    return " ".join(n for b, n in enumerate(BIT_NAMES) if status >> b & 1) or "-"


# -- the diagnostic server's contract (docs/uds.md): addresses, services, DIDs, routines --------
#
# One definition for the ECU's server (ecu_fdi.core.dcm), the workshop tester
# (ecu_fdi.shell.tester) and the conformance suite; tests/test_uds_contract.py checks that
# docs/uds.md and these tables say the same.

#: CAN ids of the diagnostic requests and responses (11-bit, classic CAN).
PHYSICAL_REQUEST_ID = 0x7E0
FUNCTIONAL_REQUEST_ID = 0x7DF
RESPONSE_ID = 0x7E8
#: ISO-TP padding byte of the ECU's frames.
PADDING = 0xCC

#: Sessions (DiagnosticSessionControl subfunctions).
DEFAULT_SESSION = 0x01
EXTENDED_SESSION = 0x03
_BOTH = (DEFAULT_SESSION, EXTENDED_SESSION)
SESSION_NAMES = {DEFAULT_SESSION: "default", EXTENDED_SESSION: "extended"}

#: Server timing, as announced in 0x10's answer and kept by the server (seconds).
P2_S = 0.050
P2_STAR_S = 5.0
S3_S = 5.0
#: NRC 0x78 is repeated this often while a durable write is under way (seconds).
PENDING_REPEAT_S = 2.0
#: Security access: wrong keys in a row before the delay, and the delay (seconds).
SECURITY_ATTEMPTS = 3
SECURITY_DELAY_S = 10.0

#: Negative response codes the server sends, with their ISO 14229-1 names.
NRC_NAMES: dict[int, str] = {
    0x10: "generalReject",
    0x11: "serviceNotSupported",
    0x12: "subFunctionNotSupported",
    0x13: "incorrectMessageLengthOrInvalidFormat",
    0x22: "conditionsNotCorrect",
    0x24: "requestSequenceError",
    0x31: "requestOutOfRange",
    0x33: "securityAccessDenied",
    0x35: "invalidKey",
    0x36: "exceededNumberOfAttempts",
    0x37: "requiredTimeDelayNotExpired",
    0x72: "generalProgrammingFailure",
    0x78: "requestCorrectlyReceivedResponsePending",
    0x7E: "subFunctionNotSupportedInActiveSession",
    0x7F: "serviceNotSupportedInActiveSession",
}
#: NRCs a functionally addressed request never gets.
FUNCTIONAL_SUPPRESSED_NRCS = frozenset({0x11, 0x12, 0x31, 0x7E, 0x7F})
#: The general checks, in the order they are made (docs/uds.md "Negative answers and their order").
GENERAL_CHECK_ORDER = (0x11, 0x7F, 0x13, 0x12, 0x7E, 0x33)


def nrc_name(code: int) -> str:
    """ISO 14229-1 name of an NRC (``0x31 -> "requestOutOfRange"``)."""
    return NRC_NAMES.get(code, f"NRC 0x{code:02X}")


@dataclass(frozen=True, slots=True)
class Service:
    """One row of the service table: which subfunctions, in which sessions, with security."""

    sid: int
    name: str
    subfunctions: tuple[int, ...]  # empty: the service has no subfunction byte
    sessions: tuple[int, ...]
    security: bool  # needs security access unlocked (the whole service)
    suppress_bit: bool  # the subfunction's bit 0x80 suppresses the positive answer


SERVICES: tuple[Service, ...] = (
    Service(0x10, "DiagnosticSessionControl", (0x01, 0x03), _BOTH, False, True),
    Service(0x11, "ECUReset", (0x01,), _BOTH, False, True),
    Service(0x14, "ClearDiagnosticInformation", (), _BOTH, False, False),
    Service(0x19, "ReadDTCInformation", (0x01, 0x02, 0x04, 0x06, 0x0A), _BOTH, False, False),
    Service(0x22, "ReadDataByIdentifier", (), _BOTH, False, False),
    Service(0x27, "SecurityAccess", (0x01, 0x02), (EXTENDED_SESSION,), False, True),
    Service(0x2E, "WriteDataByIdentifier", (), (EXTENDED_SESSION,), True, False),
    Service(0x31, "RoutineControl", (0x01, 0x02, 0x03), (EXTENDED_SESSION,), False, True),
    Service(0x3E, "TesterPresent", (0x00,), _BOTH, False, True),
    Service(0x85, "ControlDTCSetting", (0x01, 0x02), (EXTENDED_SESSION,), False, True),
)
SERVICE_BY_SID = {s.sid: s for s in SERVICES}

#: ReadDTCInformation: status availability mask, DTC format identifier (ISO 14229-1 DTC format).
STATUS_AVAILABILITY_MASK = 0xFF
DTC_FORMAT_ISO14229 = 0x01
#: ClearDiagnosticInformation: the group of all DTCs.
ALL_DTCS = 0xFFFFFF


@dataclass(frozen=True, slots=True)
class Field:
    """One number of a data record: struct code (big-endian), scale (physical = raw * scale),
    unit, and the raw value that means "not available" (None: every raw value is a value)."""

    name: str
    code: str  # struct format code: B H I h i f
    scale: float = 1.0
    unit: str = ""
    na: int | None = None


@dataclass(frozen=True, slots=True)
class Did:
    """A data identifier: its number, name, fields (or ASCII text of ``text`` bytes), writability."""

    did: int
    name: str
    fields: tuple[Field, ...] = ()
    text: int = 0  # > 0: space-padded ASCII of this many bytes instead of fields
    writable: bool = False

    @property
    def length(self) -> int:
        return self.text if self.text else struct.calcsize(">" + "".join(f.code for f in self.fields))

    @property
    def format(self) -> str:
        return ">" + "".join(f.code for f in self.fields)

    def decode(self, data: bytes) -> str | dict[str, float | int | None]:
        """The record as text, or as ``{field: physical value or None (n/a)}``."""
        if len(data) != self.length:
            raise ValueError(f"DID 0x{self.did:04X} ({self.name}): expected {self.length} bytes, got {len(data)}")
        if self.text:
            return data.decode("ascii", errors="replace").rstrip(" \x00")
        out: dict[str, float | int | None] = {}
        for f, raw in zip(self.fields, struct.unpack(self.format, data), strict=True):
            if (f.na is not None and raw == f.na) or raw != raw:  # sentinel, or a NaN float
                out[f.name] = None
            else:
                out[f.name] = raw * f.scale if f.scale != 1.0 else raw
        return out


_COMPONENTS = ("Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4")
_LEARN_PARAMS = (*_COMPONENTS, "m", "Ixx", "Iyy")


def _baseline_fields() -> tuple[Field, ...]:
    rows = [Field("source", "B")]
    for c in _COMPONENTS:
        unit = "N/m" if c.startswith("K") else "N*s/m"
        rows += [Field(c, "I", 0.01, unit), Field(f"{c}_sigma", "H", 1e-5, "1")]
    return tuple(rows)


def _residual_fields() -> tuple[Field, ...]:
    rows = []
    for i in range(1, 8):
        rows += [
            Field(f"Res{i}_value", "f"),
            Field(f"Res{i}_threshold", "f"),
            Field(f"Res{i}_stat", "f"),
            Field(f"Res{i}_flags", "B"),
        ]
    return tuple(rows)


DIDS: tuple[Did, ...] = (
    Did(0xF186, "activeDiagnosticSession", (Field("session", "B"),)),
    Did(0xF18C, "ECUSerialNumber", text=16),
    Did(0xF195, "SystemSupplierECUSoftwareVersion", text=16),
    Did(0xFD00, "calibrationId", text=24),
    Did(0xFD01, "learnedBaseline", _baseline_fields()),
    Did(
        0xFD02,
        "loadEstimate",
        (
            Field("state", "B"),
            Field("mass", "H", 0.1, "kg", 0xFFFF),
            Field("cog_x", "h", 0.001, "m", 0x7FFF),
            Field("cog_y", "h", 0.001, "m", 0x7FFF),
            Field("mass_sigma", "H", 0.01, "kg", 0xFFFF),
        ),
    ),
    Did(
        0xFD03,
        "learningProgress",
        (Field("state", "B"), Field("overall", "B", 1.0, "%"), *(Field(p, "B", 1.0, "%") for p in _LEARN_PARAMS)),
    ),
    Did(0xFD10, "residualStatistics", _residual_fields()),
    Did(0xFD11, "identifiedChanges", tuple(Field(c, "h", 1e-4, "1", 0x7FFF) for c in _COMPONENTS)),
    Did(0xFD20, "operatorTolerance", tuple(Field(c, "H", 1e-4, "1") for c in _COMPONENTS), writable=True),
)
DID_BY_NUMBER = {d.did: d for d in DIDS}
DID_BY_NAME = {d.name: d for d in DIDS}
#: The operator's tolerance: allowed range of each theta_min (relative), raw units of 0.01 %.
TOLERANCE_RANGE = (0.005, 0.5)

#: Value names of the coded fields.
BASELINE_SOURCES = ("CALIBRATION", "LEARNED", "DISCARDED")
LOAD_STATES = ("ESTIMATING", "ESTIMATED", "OFF")
LEARN_STATES = ("IDLE", "LEARNING", "DONE", "INSUFFICIENT", "IMPLAUSIBLE", "ABORTED")
MAX_DIDS_PER_READ = 8

#: The snapshot record's DIDs (ReadDTCInformation 0x04), in the order they are sent.
SNAPSHOT_DIDS: tuple[Did, ...] = (
    Did(0xFD80, "snapshotTime", (Field("t", "I", 0.001, "s"), Field("cycle", "H"))),
    Did(0xFD81, "snapshotSpeed", (Field("speed", "H", 0.01, "m/s", 0xFFFF),)),
    Did(0xFD82, "snapshotMass", (Field("mass", "H", 0.1, "kg", 0xFFFF),)),
    Did(
        0xFD83,
        "snapshotResidual",
        (Field("residual", "B"), Field("value", "f"), Field("threshold", "f"), Field("stat", "f")),
    ),
    Did(0xFD84, "snapshotEstimate", (Field("estimate", "h", 1e-4, "1", 0x7FFF),)),
)
SNAPSHOT_DID_BY_NUMBER = {d.did: d for d in SNAPSHOT_DIDS}
#: Snapshot record numbers: the first failure since the last clear, the most recent one.
SNAPSHOT_FIRST, SNAPSHOT_LATEST = 0x01, 0x02
SNAPSHOT_RECORDS = (SNAPSHOT_FIRST, SNAPSHOT_LATEST)

#: Extended data records (ReadDTCInformation 0x06): number -> (name, length).
EXTENDED_RECORDS: dict[int, tuple[str, int]] = {
    0x01: ("occurrenceCounter", 1),
    0x02: ("agingCounter", 1),
    0x03: ("maxFaultDetectionCounter", 1),
    0x04: ("cyclesSinceLastFailed", 1),
    0x05: ("failedOperationCycles", 1),
}


@dataclass(frozen=True, slots=True)
class Routine:
    """A routine of RoutineControl: which control types, and which need security."""

    rid: int
    name: str
    controls: tuple[int, ...]  # 0x01 start, 0x02 stop, 0x03 results
    secured: tuple[int, ...]  # control types that need security access


ROUTINES: tuple[Routine, ...] = (
    Routine(0x0201, "baselineLearning", (0x01, 0x02, 0x03), (0x01, 0x02)),
    Routine(0x0202, "clearLearnedBaseline", (0x01,), (0x01,)),
    Routine(0x0203, "restartOperationCycle", (0x01,), ()),
)
ROUTINE_BY_RID = {r.rid: r for r in ROUTINES}
ROUTINE_START, ROUTINE_STOP, ROUTINE_RESULTS = 0x01, 0x02, 0x03

_KEY_MASK = 0x46444931  # "FDI1"
_KEY_ADD = 0x0D1A6E5B


def security_key(seed: bytes) -> bytes:
    """The key of a seed (docs/uds.md "Sessions and security"): rotl32(s ^ "FDI1", 11) + 0x0D1A6E5B."""
    if len(seed) != 4:
        raise ValueError(f"security seed: expected 4 bytes, got {len(seed)}")
    s = int.from_bytes(seed, "big") ^ _KEY_MASK
    s = ((s << 11) | (s >> 21)) & 0xFFFFFFFF
    return ((s + _KEY_ADD) & 0xFFFFFFFF).to_bytes(4, "big")
