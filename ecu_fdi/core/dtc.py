"""The DTC table: every condition the diagnoser reports, as data (``docs/architecture.md#tables-as-data``).

One row per DTC maps the condition (component, sensor node or ECU) to its 3-byte DTC,
its severity and its text, with a comment on the cause. Everything else (the Dem, the
glue that decides which test fails, ``ecu-fdi dtcs``) reads this table.

Code layout (SAE J2012 / ISO 15031-6, as carried by UDS ReadDTCInformation): the first
two bytes are the base code, the third the failure-type byte (FTB, J2012-DA):

* bits 15-14 of the base: system letter ``P`` 00, ``C`` 01, ``B`` 10, ``U`` 11;
* bits 13-12: first digit (0 SAE, 1 manufacturer, 2/3 SAE or manufacturer ranges);
* bits 11-0: three hex digits. ``0x5A1092`` is ``C1A10-92``.

Why these codes, failure-type bytes and severities (manufacturer chassis codes for the
parts, U codes per sensor node, U3000-48 for a missed deadline, U3000-44 for a DTC memory
that could not be read; "check at next halt" with the lamp for a suspension fault):
``docs/contract.md#dtc-code-layout`` and ``docs/contract.md#the-dtc-table``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

# the code layout (dtc_to_str, str_to_dtc) and DtcError are the bus contract's, for a tester reads
# them too; they are imported here for the table and for the modules that import them from here
from ecu_fdi.contract.errors import DtcError
from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS, SENSOR_NODES
from ecu_fdi.contract.uds import dtc_to_str, str_to_dtc

FTB_PERFORMANCE = 0x92  # performance or incorrect operation
FTB_MISSING_MESSAGE = 0x87  # missing message (timeout)
FTB_INVALID_DATA = 0x81  # invalid serial data received
FTB_SUPERVISION_SW = 0x48  # supervision software failure
FTB_PLAUSIBILITY = 0x64  # signal plausibility failure
FTB_INCOMPATIBLE_CONFIG = 0x56  # invalid / incompatible configuration
FTB_DATA_MEMORY = 0x44  # data memory failure
FTB_STUCK_IN_RANGE = 0x2A  # signal stuck in range
FTB_BIAS = 0x28  # signal bias level out of range / zero adjustment failure


class Severity(enum.IntEnum):
    """UDS DTCSeverityMask classes (ISO 14229-1 D.3): the value is the mask bit."""

    MAINTENANCE_ONLY = 0x20
    CHECK_AT_NEXT_HALT = 0x40
    CHECK_IMMEDIATELY = 0x80

    @property
    def text(self) -> str:
        return self.name.lower().replace("_", " ")


class Kind(enum.Enum):
    """What a DTC's test monitors; also its Dem debounce class."""

    COMPONENT = "component"  # one spring or damper out of tolerance
    NOT_ISOLABLE = "not_isolable"  # a suspension fault with a candidate set
    COMM = "comm"  # a sensor node's messages missing or invalid
    ECU = "ecu"  # the diagnoser's own supervision
    BASELINE = "baseline"  # the learned baseline of the car (refused, or discarded at start-up)


@dataclass(frozen=True, slots=True)
class DtcDef:
    """One row of the DTC table."""

    dtc: int  # 24-bit DTC: 2-byte base + failure-type byte
    kind: Kind
    subject: str  # component (COMPONENTS), sensor node (SENSOR_NODES) or "ECU"
    severity: Severity
    warning_indicator: bool  # sets UDS bit 7 (warningIndicatorRequested) once confirmed
    text: str  # what the workshop reads
    cause: str  # why the test fails

    @property
    def code(self) -> str:
        return dtc_to_str(self.dtc)


def make_dtc(letter: str, digits: str, ftb: int) -> int:
    """Compose a DTC from its J2012 parts: ``make_dtc("C", "1A10", 0x92) == 0x5A1092``."""
    return str_to_dtc(f"{letter}{digits}-{ftb:02X}")


_CORNER_TEXT = {"FL": "front left", "FR": "front right", "RL": "rear left", "RR": "rear right"}

#: Base code (after the letter C) and the workshop's name of each sensor channel the ECU reads.
SENSOR_BASE: dict[str, str] = {
    **{f"SpringForce_{c}": f"1B0{i}" for i, c in enumerate(CORNERS)},
    **{f"WheelSpeedZ_{c}": f"1B1{i}" for i, c in enumerate(CORNERS)},
    **{ch: f"1B2{i}" for i, ch in enumerate(CHANNELS[8:16])},
    **{f"MotorTorque_{c}": f"1B3{i}" for i, c in enumerate(CORNERS)},
}
_SENSOR_TEXT: dict[str, str] = {
    **{f"SpringForce_{c}": f"Spring force sensor {c}" for c in CORNERS},
    **{f"WheelSpeedZ_{c}": f"Wheel vertical speed sensor {c}" for c in CORNERS},
    "BodyVx": "Body motion unit: longitudinal speed",
    "BodyVy": "Body motion unit: lateral speed",
    "BodyVz": "Body motion unit: vertical speed",
    "BodyRateX": "Body motion unit: roll rate",
    "BodyRateY": "Body motion unit: pitch rate",
    "BodyRateZ": "Body motion unit: yaw rate",
    "BodyRoll": "Body motion unit: roll angle",
    "BodyPitch": "Body motion unit: pitch angle",
    **{f"MotorTorque_{c}": f"Motor torque signal {c}" for c in CORNERS},
}
#: Channels the stuck monitor watches (a wheel's drive torque may hold still for as long as it coasts).
STUCK_CHANNELS: tuple[str, ...] = tuple(ch for ch in CHANNELS if not ch.startswith("MotorTorque_"))


def _table() -> tuple[DtcDef, ...]:
    rows: list[DtcDef] = []
    for i, corner in enumerate(CORNERS):
        rows.append(
            DtcDef(
                make_dtc("C", f"1A1{i}", FTB_PERFORMANCE),
                Kind.COMPONENT,
                f"Ks{i + 1}",
                Severity.CHECK_AT_NEXT_HALT,
                True,
                f"Suspension spring {corner} ({_CORNER_TEXT[corner]}): stiffness out of tolerance",
                f"Res{i + 1} (spring force rate vs compression speed) shows a stiffness change beyond the "
                "nominal tolerance: broken coil, sagged or wrong spring",
            )
        )
    for i, corner in enumerate(CORNERS):
        rows.append(
            DtcDef(
                make_dtc("C", f"1A2{i}", FTB_PERFORMANCE),
                Kind.COMPONENT,
                f"Bs{i + 1}",
                Severity.CHECK_AT_NEXT_HALT,
                True,
                f"Suspension damper {corner} ({_CORNER_TEXT[corner]}): damping rate out of tolerance",
                "the damper residuals (body forces vs suspension forces) show a damping change beyond the "
                "nominal tolerance: oil loss, worn valve, seized or wrong damper",
            )
        )
    rows.append(
        DtcDef(
            make_dtc("C", "1A30", FTB_PERFORMANCE),
            Kind.NOT_ISOLABLE,
            "SUSPENSION",
            Severity.CHECK_AT_NEXT_HALT,
            True,
            "Suspension fault not isolable (see candidates)",
            "residuals fire in a pattern no single component explains (several faults, e.g. two dampers "
            "with the signature of one, or a partial signature); the candidate mask lists the suspects",
        )
    )
    comm_base = {
        "CORNER_FL": "1A10",
        "CORNER_FR": "1A11",
        "CORNER_RL": "1A12",
        "CORNER_RR": "1A13",
        "BMU": "0125",
        "PTS": "1A14",
    }
    comm_name = {
        "CORNER_FL": "corner sensor module FL",
        "CORNER_FR": "corner sensor module FR",
        "CORNER_RL": "corner sensor module RL",
        "CORNER_RR": "corner sensor module RR",
        "BMU": "body motion unit (multi-axis acceleration sensor module)",
        "PTS": "powertrain and steering node",
    }
    for node in SENSOR_NODES:
        rows.append(
            DtcDef(
                make_dtc("U", comm_base[node], FTB_MISSING_MESSAGE),
                Kind.COMM,
                node,
                Severity.MAINTENANCE_ONLY,
                False,
                f"Lost communication with {comm_name[node]}: missing message",
                "a message of the node timed out or never arrived (deadline monitoring); the residuals that "
                "use its signals are suspended",
            )
        )
        rows.append(
            DtcDef(
                make_dtc("U", comm_base[node], FTB_INVALID_DATA),
                Kind.COMM,
                node,
                Severity.MAINTENANCE_ONLY,
                False,
                f"Invalid data received from {comm_name[node]}",
                "frames of the node arrive but fail the end-to-end checks (CRC, alive counter), so its E2E "
                "state is INVALID; the residuals that use its signals are suspended",
            )
        )
    rows.append(
        DtcDef(
            make_dtc("U", "3000", FTB_SUPERVISION_SW),
            Kind.ECU,
            "ECU",
            Severity.MAINTENANCE_ONLY,
            False,
            "Control module: cycle deadline overrun",
            "the live shell's deadline supervision saw a cycle finish after its deadline (CPU overload); "
            "that cycle's verdicts may be late",
        )
    )
    rows.append(
        DtcDef(
            make_dtc("C", "1A40", FTB_PLAUSIBILITY),
            Kind.BASELINE,
            "BASELINE",
            Severity.MAINTENANCE_ONLY,  # the worn part itself fails its own test against the old values
            False,
            "Suspension baseline implausible: learning refused",
            "a baseline learning finished with a learned spring, damper or body value beyond the production "
            "tolerance of the nominal one (docs/calibration.md#production-tolerance): the car is worn or "
            "wrongly built, and is not adopted as its own reference; the previous values stay in use",
        )
    )
    rows.append(
        DtcDef(
            make_dtc("C", "1A41", FTB_INCOMPATIBLE_CONFIG),
            Kind.BASELINE,
            "BASELINE",
            Severity.MAINTENANCE_ONLY,
            False,
            "Stored suspension baseline discarded: learned with another calibration or software",
            "the baseline in non-volatile memory carries a calibration id or software version other than "
            "the running ones, or cannot be read: it was discarded and the calibration's values are used "
            "until the car is learned again",
        )
    )
    # last, so that the slots of the rows above stay where they were
    rows.append(
        DtcDef(
            make_dtc("U", "3000", FTB_DATA_MEMORY),
            Kind.ECU,
            "ECU",
            Severity.MAINTENANCE_ONLY,
            False,
            "Control module: DTC memory unreadable, defaults used",
            "at start-up the DTC memory in non-volatile memory could not be read (corrupt, truncated, or of "
            "another DTC table): every DTC starts from its default (status 0x50, no counters, no snapshots), "
            "so the DTCs of earlier trips are lost",
        )
    )
    # the sensor signals' own DTCs (docs/method.md#sensor-faults), appended after every older row
    for ch in STUCK_CHANNELS:
        rows.append(
            DtcDef(
                make_dtc("C", SENSOR_BASE[ch], FTB_STUCK_IN_RANGE),
                Kind.COMM,  # a signal-level test, debounced as the receive path's
                ch,
                Severity.MAINTENANCE_ONLY,
                False,
                f"{_SENSOR_TEXT[ch]}: signal stuck in range",
                f"{ch} held within one LSB for 0.45 s (sensor_monitor.SensorMonitorConfig.stuck_window_s) "
                "while the car moved (a live sensor's noise moves it every sample); the residuals that read it "
                "are suspended",
            )
        )
    for ch in CHANNELS:
        rows.append(
            DtcDef(
                make_dtc("C", SENSOR_BASE[ch], FTB_PLAUSIBILITY),
                Kind.COMM,
                ch,
                Severity.MAINTENANCE_ONLY,
                False,
                f"{_SENSOR_TEXT[ch]}: signal implausible (suspect, see C1A30-92)",
                f"the residuals fire in a pattern a fault of {ch} (offset, drift, gain or stuck) explains as well "
                "as the suspension fault they might show: the sensor stays a candidate next to the not-isolable "
                "DTC C1A30-92, whose candidate mask lists the components",
            )
        )
    for corner in CORNERS:
        ch = f"SpringForce_{corner}"
        rows.append(
            DtcDef(
                make_dtc("C", SENSOR_BASE[ch], FTB_BIAS),
                Kind.COMM,
                ch,
                Severity.MAINTENANCE_ONLY,
                False,
                f"{_SENSOR_TEXT[ch]}: signal bias level out of range (zero adjustment)",
                "the damper residuals carry a mean that an offset of this sensor explains (a damper fault has "
                "none; above 100 N, sensor_monitor.SensorMonitorConfig.bias_threshold_n): the sensor's zero "
                "shifted during the trip, or its gain "
                "changed (its static load moves with it); an offset present since the start is taken for payload",
            )
        )
    return tuple(rows)


#: The DTC table, in a fixed order (Dem slots follow it).
DTC_TABLE: tuple[DtcDef, ...] = _table()

_BY_CODE = {d.dtc: d for d in DTC_TABLE}
_BY_COMPONENT = {d.subject: d for d in DTC_TABLE if d.kind is Kind.COMPONENT}
_BY_NODE = {(d.subject, d.dtc & 0xFF): d for d in DTC_TABLE if d.kind is Kind.COMM}

#: The not-isolable suspension DTC, the ECU overrun DTC and the ECU's unreadable DTC memory.
NOT_ISOLABLE: DtcDef = next(d for d in DTC_TABLE if d.kind is Kind.NOT_ISOLABLE)
OVERRUN: DtcDef = next(d for d in DTC_TABLE if d.code == "U3000-48")
MEMORY_LOST: DtcDef = next(d for d in DTC_TABLE if d.code == "U3000-44")
#: The baseline DTCs: learning refused (implausible values), stored baseline discarded.
BASELINE_IMPLAUSIBLE: DtcDef = next(d for d in DTC_TABLE if d.code == "C1A40-64")
BASELINE_DISCARDED: DtcDef = next(d for d in DTC_TABLE if d.code == "C1A41-56")


def by_code(dtc: int | str) -> DtcDef:
    """The table row of a DTC, given as its number or its text."""
    code = str_to_dtc(dtc) if isinstance(dtc, str) else dtc
    try:
        return _BY_CODE[code]
    except KeyError:
        shown = dtc_to_str(code) if isinstance(code, int) and 0 <= code <= 0xFFFFFF else repr(code)
        raise DtcError(f"DTC: expected one of the DTC table, got {shown}") from None


def component_dtc(component: str) -> DtcDef:
    """The DTC of a spring or damper (``Ks1`` .. ``Bs4``)."""
    try:
        return _BY_COMPONENT[component]
    except KeyError:
        raise DtcError(f"component: expected one of {', '.join(COMPONENTS)}, got {component!r}") from None


def node_dtc(node: str, failure: str) -> DtcDef:
    """The communication DTC of a sensor node; ``failure`` is ``"missing"`` (0x87) or ``"invalid"`` (0x81)."""
    ftb = {"missing": FTB_MISSING_MESSAGE, "invalid": FTB_INVALID_DATA}.get(failure)
    if ftb is None:
        raise DtcError(f"failure: expected 'missing' or 'invalid', got {failure!r}")
    try:
        return _BY_NODE[(node, ftb)]
    except KeyError:
        raise DtcError(f"sensor node: expected one of {', '.join(SENSOR_NODES)}, got {node!r}") from None


def sensor_dtc(channel: str, failure: str) -> DtcDef:
    """A sensor channel's own DTC; ``failure`` is ``"stuck"`` (0x2A), ``"implausible"`` (0x64) or
    ``"bias"`` (0x28, the spring-force sensors)."""
    ftb = {"stuck": FTB_STUCK_IN_RANGE, "implausible": FTB_PLAUSIBILITY, "bias": FTB_BIAS}.get(failure)
    if ftb is None:
        raise DtcError(f"failure: expected 'stuck', 'implausible' or 'bias', got {failure!r}")
    if channel not in SENSOR_BASE:
        raise DtcError(f"sensor channel: expected one of {', '.join(CHANNELS)}, got {channel!r}")
    code = make_dtc("C", SENSOR_BASE[channel], ftb)
    if code not in _BY_CODE:
        raise DtcError(f"sensor channel {channel}: no {failure} DTC")
    return _BY_CODE[code]


def is_sensor_dtc(dtc: int) -> bool:
    """A sensor signal's own DTC (stuck or implausible): not a suspension fault."""
    d = _BY_CODE.get(dtc)
    return d is not None and d.subject in SENSOR_BASE


def format_table() -> str:
    """The DTC table as text (what ``ecu-fdi dtcs`` prints)."""
    head = ("DTC", "hex", "subject", "severity", "lamp", "text")
    rows = [
        (d.code, f"0x{d.dtc:06X}", d.subject, d.severity.text, "yes" if d.warning_indicator else "no", d.text)
        for d in DTC_TABLE
    ]
    widths = [max(len(r[i]) for r in (head, *rows)) for i in range(len(head) - 1)]
    lines = []
    for r, d in zip((head, *rows), (None, *DTC_TABLE), strict=True):
        lines.append("  ".join(c.ljust(w) for c, w in zip(r[:-1], widths, strict=True)) + "  " + r[-1])
        if d is not None:
            lines.append(" " * (sum(widths) + 2 * len(widths)) + "cause: " + d.cause)
    return "\n".join(lines)
