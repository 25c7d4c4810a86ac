"""``fdi-tester``: the workshop's UDS client of the ECU's diagnostic server (``docs/uds.md``).

It is built on udsoncan and knows the server from the contract alone
(``ecu_fdi.contract.uds``: addresses, DIDs and their fields, snapshot and extended data
records, routines, NRC names, the security key); it imports nothing of the core, so it
reads a real ECU exactly as it reads ``ecu-fdi run``.

Transport: the kernel's ISO-TP socket on socketcan (udsoncan ``IsoTPSocketConnection``),
else, or with ``--python-isotp``, can-isotp's pure-Python stack on a python-can bus of any
interface (``PythonIsoTpConnection`` over ``isotp.CanStack``). The client is configured
strictly: every negative, invalid or unexpected answer raises, ISO 14229-1:2013, no
tolerated zero padding, no skipped all-zero DTCs, and a codec for every DID of the
contract (the raw bytes of its length, decoded by ``Did.decode``). Without ``--timeout``
the client waits P2 = 1 s for the first answer and then the P2 and P2* the ECU announces
in its 0x10 answer; with ``--timeout S`` it waits S for every answer (P2* = max(S, the
contract's P2*) after a 0x78), whatever the ECU announces.

Services that the server offers in the extended session only (0x27, 0x2E, 0x31) are
preceded by 0x10 03, and by 0x27 when they need security; the tester returns the ECU to
the default session when done (a learning started keeps running).

Exit codes: 0 done, 1 the ECU refused (an NRC) or answered something invalid, 2 bad
input or a bus that cannot be opened, 3 no answer, 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import re
import struct
import sys
from dataclasses import dataclass, field

from ecu_fdi.contract.bus import open_bus
from ecu_fdi.contract.cli import EXIT_ERROR, EXIT_FAILED, EXIT_OK, add_version, guarded
from ecu_fdi.contract.errors import BusError, DtcError, FdiError
from ecu_fdi.contract.uds import (
    ALL_DTCS,
    BASELINE_SOURCES,
    DEFAULT_SESSION,
    DID_BY_NAME,
    DID_BY_NUMBER,
    DIDS,
    EXTENDED_RECORDS,
    EXTENDED_SESSION,
    LEARN_STATES,
    LOAD_STATES,
    P2_STAR_S,
    PADDING,
    PHYSICAL_REQUEST_ID,
    RESPONSE_ID,
    ROUTINE_BY_RID,
    ROUTINES,
    S3_S,
    SERVICE_BY_SID,
    SESSION_NAMES,
    SNAPSHOT_DID_BY_NUMBER,
    SNAPSHOT_DIDS,
    SNAPSHOT_FIRST,
    SNAPSHOT_LATEST,
    TOLERANCE_RANGE,
    Did,
    Field,
    dtc_to_str,
    nrc_name,
    security_key,
    status_text,
    str_to_dtc,
)

PROG = "fdi-tester"
EXIT_NO_ANSWER = 3

#: Default ReadDTCInformation mask: a DTC is listed when it failed at some time since the
#: last clear (testFailed, ...ThisOperationCycle, pending, confirmed, ...SinceLastClear) or
#: requests the warning lamp; the "test not completed" bits alone (0x10, 0x40) do not list it.
DEFAULT_MASK = 0xAF
#: P2 client before the ECU has announced its timing, without --timeout (seconds).
DEFAULT_P2_S = 1.0
#: The whole exchange of one request, 0x78s included, is given up after this (seconds).
OVERALL_TIMEOUT_S = 30.0

ROUTINE_LEARN, ROUTINE_CLEAR_BASELINE, ROUTINE_CYCLE = 0x0201, 0x0202, 0x0203
SECURITY_LEVEL = 0x01
TOLERANCE_DID = 0xFD20

_LOGGERS = ("UdsClient[fdi-tester]", "Connection[fdi-tester]", "isotp.fdi-tester")
_SNAPSHOT_NAMES = {SNAPSHOT_FIRST: "first failure since the last clear", SNAPSHOT_LATEST: "most recent failure"}
#: Extended data records (docs/uds.md "Extended data records"): 0x03 is signed; 0x04 = 0xFF: never failed.
_EXT_SIGNED = frozenset({0x03})
_EXT_NEVER = {0x04: (0xFF, "never failed")}
#: Coded fields: (DID, field) -> value names.
_CODED: dict[tuple[int, str], tuple[str, ...] | dict[int, str]] = {
    (0xF186, "session"): SESSION_NAMES,
    (0xFD01, "source"): BASELINE_SOURCES,
    (0xFD02, "state"): LOAD_STATES,
    (0xFD03, "state"): LEARN_STATES,
}
_FLAG_BITS = ("completed", "alarm")  # FD10 ResN_flags, bit 0 first


# -- errors ------------------------------------------------------------------------------------


class UsageError(FdiError):
    """Bad input on the command line (a DTC text, a DID name, a value): exit 2."""


class EcuError(FdiError):
    """The ECU refused (``nrc``: its code) or answered something the contract does not allow: exit 1."""

    code = EXIT_FAILED

    def __init__(self, message: str, nrc: int | None = None) -> None:
        super().__init__(message)
        self.nrc = nrc


class NoAnswer(FdiError):
    """No answer within the timeout: exit 3."""

    code = EXIT_NO_ANSWER


# -- DTC text (SAE J2012, docs/contract.md "DTC code layout") ------------------------------------

_DTC_HEX = re.compile(r"^(0X)?([0-9A-F]{1,6})$")

#: ``0x5A2192 -> "C1A21-92"`` (the contract's J2012 layout)
dtc_text = dtc_to_str


def parse_dtc(text: str) -> int:
    """A DTC from its J2012 text (``C1A21-92``) or its 3-byte number in hex (``0x5A2192``)."""
    t = text.strip().upper()
    if "-" in t:
        try:
            return str_to_dtc(t)
        except DtcError:
            pass  # the message below names both forms
    m = _DTC_HEX.match(t)
    if m and (m.group(1) or len(m.group(2)) == 6):
        return int(m.group(2), 16)
    raise UsageError(
        f"DTC: expected the J2012 text (a letter P C B U, a digit 0-3, three hex digits, '-', the failure "
        f"type byte: e.g. C1A21-92) or the 3-byte number in hex (e.g. 0x5A2192), got {text!r}"
    )


# -- DIDs: parsing, the udsoncan codecs, formatting ------------------------------------------------


def parse_did(text: str) -> Did:
    """A DID of the contract by number (``0xFD01``, ``FD01``) or by name (``learnedBaseline``)."""
    t = text.strip()
    by_name = {name.lower(): d for name, d in DID_BY_NAME.items()}
    if t.lower() in by_name:
        return by_name[t.lower()]
    try:
        number = int(t, 16)
    except ValueError:
        number = None
    if number is not None and number in DID_BY_NUMBER:
        return DID_BY_NUMBER[number]
    known = ", ".join(f"0x{d.did:04X} {d.name}" for d in DIDS)
    raise UsageError(f"DID: expected a number or a name of the ECU's DIDs ({known}), got {text!r}")


def _codec_class():
    from udsoncan import DidCodec

    class RawCodec(DidCodec):
        """The raw bytes of one DID of the contract: its exact length both ways."""

        def __init__(self, did: Did) -> None:
            super().__init__()
            self.did = did

        def encode(self, value: bytes) -> bytes:  # type: ignore[override]
            if len(value) != self.did.length:
                raise ValueError(f"DID 0x{self.did.did:04X}: expected {self.did.length} bytes, got {len(value)}")
            return bytes(value)

        def decode(self, payload: bytes) -> bytes:
            return bytes(payload)

        def __len__(self) -> int:
            return self.did.length

    return RawCodec


def client_config(timeout: float | None) -> dict:
    """The udsoncan client configuration (module docstring)."""
    import udsoncan.configs

    raw = _codec_class()
    lengths = {n for _, n in EXTENDED_RECORDS.values()}
    if len(lengths) != 1:  # udsoncan takes one size for every record of a DTC
        raise FdiError(f"extended data records of several lengths {sorted(lengths)}: udsoncan cannot split them")
    config = dict(udsoncan.configs.default_client_config)
    config.update(
        exception_on_negative_response=True,
        exception_on_invalid_response=True,
        exception_on_unexpected_response=True,
        standard_version=2013,
        tolerate_zero_padding=False,
        ignore_all_zero_dtc=False,
        dtc_snapshot_did_size=2,
        data_identifiers={d.did: raw(d) for d in (*DIDS, *SNAPSHOT_DIDS)},
        extended_data_size=lengths.pop(),
        security_algo=lambda level, seed, params: security_key(bytes(seed)),
        security_algo_params=None,
        logger_name=PROG,
    )
    if timeout is None:
        config.update(p2_timeout=DEFAULT_P2_S, p2_star_timeout=P2_STAR_S, use_server_timing=True)
    else:
        config.update(p2_timeout=timeout, p2_star_timeout=max(timeout, P2_STAR_S), use_server_timing=False)
    config["request_timeout"] = config["p2_timeout"] + OVERALL_TIMEOUT_S
    return config


def _decimals(scale: float) -> int:
    return max(0, round(-math.log10(scale))) if scale < 1 else 0


def field_value(did: Did, f: Field, value):
    """A decoded field for JSON: coded fields by name, flags by bit names, numbers as they are."""
    if value is None:
        return None
    names = _CODED.get((did.did, f.name))
    if names is not None:
        try:
            return names[value]
        except (IndexError, KeyError):
            return f"unknown {value}"
    if f.name.endswith("_flags"):
        return [n for b, n in enumerate(_FLAG_BITS) if value >> b & 1]
    return value


def field_text(did: Did, f: Field, value) -> str:
    """One decoded field as a workshop reads it: ``30000.00 N/m``, ``2.000 %``, ``n/a``, ``LEARNING``."""
    if value is None:
        return "n/a"
    shown = field_value(did, f, value)
    if isinstance(shown, str):
        return shown
    if isinstance(shown, list):
        return " ".join(shown) or "-"
    if f.name == "residual":
        return f"Res{value}" if value else "none"
    if f.code == "f":
        return f"{value:.6g}{' ' + f.unit if f.unit else ''}"
    if f.unit == "1":  # a relative value: in percent
        sign = "+" if f.code in "hi" else ""
        return f"{value * 100:{sign}.{_decimals(f.scale * 100)}f} %"
    text = f"{value:.{_decimals(f.scale)}f}" if f.scale != 1.0 else str(value)
    return f"{text} {f.unit}" if f.unit else text


def decode_did(did: Did, raw: bytes) -> str | dict:
    """``Did.decode`` of the raw bytes, as an :class:`EcuError` when they do not fit."""
    try:
        return did.decode(raw)
    except ValueError as exc:
        raise EcuError(f"ECU's data of {did.name}: {exc}") from None


def did_lines(did: Did, value: str | dict, indent: str = "  ") -> list[str]:
    if isinstance(value, str):
        return [f"0x{did.did:04X} {did.name}: {value}"]
    width = max(len(f.name) for f in did.fields)
    return [f"0x{did.did:04X} {did.name}"] + [
        f"{indent}{f.name:<{width}}  {field_text(did, f, value[f.name])}" for f in did.fields
    ]


def did_json(did: Did, value: str | dict) -> dict:
    out = {"did": f"0x{did.did:04X}", "name": did.name}
    if isinstance(value, str):
        out["value"] = value
    else:
        out["value"] = {f.name: field_value(did, f, value[f.name]) for f in did.fields}
        out["units"] = {f.name: f.unit for f in did.fields if f.unit}
    return out


def encode_values(did: Did, texts: list[str]) -> bytes:
    """The raw record of a writable DID from physical values (``5%`` or ``0.05`` for a relative
    field); one value is given to every field."""
    if not did.writable:
        writable = ", ".join(f"0x{d.did:04X} {d.name}" for d in DIDS if d.writable)
        raise UsageError(f"DID 0x{did.did:04X} {did.name} is not writable; writable: {writable}")
    fields = did.fields
    if len(texts) == 1:
        texts = texts * len(fields)
    if len(texts) != len(fields):
        names = " ".join(f.name for f in fields)
        raise UsageError(f"{did.name}: expected 1 or {len(fields)} values ({names}), got {len(texts)}")
    raw = []
    for f, text in zip(fields, texts, strict=True):
        t = text.strip()
        try:
            value = float(t[:-1]) / 100 if t.endswith("%") else float(t)
        except ValueError:
            raise UsageError(
                f"{did.name} {f.name}: expected a number (or a percentage like 5%), got {text!r}"
            ) from None
        if not math.isfinite(value):
            raise UsageError(f"{did.name} {f.name}: expected a finite number, got {text!r}")
        if did.did == TOLERANCE_DID:
            lo, hi = TOLERANCE_RANGE
            if not lo - 1e-12 <= value <= hi + 1e-12:
                raise UsageError(
                    f"{did.name} {f.name}: expected {lo * 100:.2f} % .. {hi * 100:.2f} %, got {value * 100:g} %"
                )
        raw.append(round(value / f.scale))
    try:
        return struct.pack(did.format, *raw)
    except struct.error as exc:
        raise UsageError(f"{did.name}: a value does not fit its field ({exc})") from None


# -- the session with the ECU ------------------------------------------------------------------


@dataclass
class Link:
    """What the messages name: the bus and the timeout of the first answer."""

    interface: str
    channel: str
    timeout: float
    kind: str = ""


@dataclass
class Tester:
    """A udsoncan client on one connection; every request through :meth:`call`."""

    client: object
    link: Link
    session: int = DEFAULT_SESSION
    entered: list[int] = field(default_factory=list)

    def call(self, sid: int, fn, *args, hints: dict[int, str] | None = None):
        from udsoncan.exceptions import (
            ConfigError,
            InvalidResponseException,
            NegativeResponseException,
            TimeoutException,
            UnexpectedResponseException,
        )

        service = SERVICE_BY_SID[sid].name
        try:
            return fn(*args)
        except NegativeResponseException as exc:
            code = exc.response.code
            hint = (hints or {}).get(code)
            raise EcuError(
                f"ECU refused {service}: {nrc_name(code)} (0x{code:02X}){': ' + hint if hint else ''}", code
            ) from None
        except TimeoutException:
            raise self._no_answer(service) from None
        except (InvalidResponseException, UnexpectedResponseException, ConfigError) as exc:
            last = getattr(self.client, "last_response", None)
            payload = last.get_payload().hex(" ") if last is not None else "none"
            raise EcuError(
                f"ECU's answer to {service} is not what docs/uds.md says: {exc} (answer: {payload})"
            ) from None

    def _no_answer(self, service: str) -> NoAnswer:
        where = f"0x{PHYSICAL_REQUEST_ID:03X}/0x{RESPONSE_ID:03X} on {self.link.interface}:{self.link.channel}"
        last = getattr(self.client, "last_response", None)
        if last is None:
            return NoAnswer(
                f"no answer from {where} within {self.link.timeout:g} s: is `ecu-fdi run` running on that bus "
                "(with its UDS server)?"
            )
        timing = self.client.get_session_timing()
        if not last.positive and last.code == 0x78:
            p2s = timing.p2_star_server_max or self.client.config["p2_star_timeout"]
            return NoAnswer(f"the ECU answered 0x78 (response pending) to {service}, then nothing within {p2s:g} s")
        p2 = timing.p2_server_max or self.client.config["p2_timeout"]
        return NoAnswer(
            f"the ECU ({where}) answered before, but not to {service} within {p2 * 1000:g} ms"
            f"{' (the P2 it announced); give more time with --timeout S' if timing.p2_server_max else ''}"
        )

    # -- sessions and security ------------------------------------------------------------

    def change_session(self, session: int) -> object:
        resp = self.call(0x10, self.client.change_session, session)
        self.session = session
        return resp

    def extended(self, secured: bool = False) -> None:
        """Enter the extended session (and unlock security) unless already there."""
        if self.session != EXTENDED_SESSION:
            self.change_session(EXTENDED_SESSION)
            self.entered.append(EXTENDED_SESSION)
        if secured:
            self.call(
                0x27,
                self.client.unlock_security_access,
                SECURITY_LEVEL,
                hints={0x37: "wait 10 s after three wrong keys", 0x36: "the key did not match three times"},
            )

    def leave(self) -> None:
        """Back to the default session if this tester left it (a learning keeps running)."""
        if self.entered and self.session != DEFAULT_SESSION:
            self.change_session(DEFAULT_SESSION)
        self.entered.clear()

    # -- services ----------------------------------------------------------------------------

    def read(self, dids: list[Did]) -> list[tuple[Did, str | dict]]:
        from ecu_fdi.contract.uds import MAX_DIDS_PER_READ

        out = []
        for i in range(0, len(dids), MAX_DIDS_PER_READ):
            chunk = dids[i : i + MAX_DIDS_PER_READ]
            resp = self.call(0x22, self.client.read_data_by_identifier, [d.did for d in chunk])
            values = resp.service_data.values
            out += [(d, decode_did(d, values[d.did])) for d in chunk]
        return out

    def routine(self, rid: int, control: int, hints: dict[int, str] | None = None) -> bytes:
        """RoutineControl in the extended session, unlocked first if the contract says so."""
        self.extended(secured=control in ROUTINE_BY_RID[rid].secured)
        fn = {1: self.client.start_routine, 2: self.client.stop_routine, 3: self.client.get_routine_result}[control]
        resp = self.call(0x31, fn, rid, hints=hints)
        record = bytes(resp.service_data.routine_status_record)
        want = {1: 1, 2: 1, 3: 2}[control] if rid == ROUTINE_LEARN else 1
        if len(record) != want:  # docs/uds.md "Routines": the status record after 71 TT RID
            raise EcuError(
                f"ECU's answer to RoutineControl 0x{rid:04X}: expected a status record of {want} byte(s), "
                f"got {record.hex(' ') or 'none'}"
            )
        return record


# -- the connection --------------------------------------------------------------------------------


def _quiet_logs(debug: bool) -> None:
    """udsoncan and can-isotp log every timeout and NRC; the tester says it once, itself."""
    for name in _LOGGERS:
        log = logging.getLogger(name)
        log.handlers.clear()
        if debug:
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
            log.addHandler(handler)
            log.setLevel(logging.DEBUG)
        else:
            log.addHandler(logging.NullHandler())
            log.setLevel(logging.CRITICAL)
        log.propagate = False


def _kernel_connection(channel: str):
    import isotp
    from udsoncan.connections import IsoTPSocketConnection

    address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=PHYSICAL_REQUEST_ID, rxid=RESPONSE_ID)
    try:
        sock = isotp.socket(timeout=0.1)
        sock.set_opts(txpad=PADDING)
        sock.set_fc_opts(bs=0, stmin=0)
        conn = IsoTPSocketConnection(channel, address, name=PROG, tpsock=sock)
        conn.open()
    except (OSError, AttributeError, NotImplementedError) as exc:
        raise BusError(
            f"kernel ISO-TP on {channel}: cannot open a CAN_ISOTP socket ({exc}); load the module with "
            "'modprobe can-isotp' (Linux 5.10 or later), or use --python-isotp"
        ) from None
    return conn, None


def _python_connection(interface: str, channel: str):
    import isotp
    from udsoncan.connections import PythonIsoTpConnection

    bus = open_bus(interface, channel, can_filters=[{"can_id": RESPONSE_ID, "can_mask": 0x7FF, "extended": False}])
    params = {
        "tx_padding": PADDING,
        "tx_data_min_length": 8,
        "stmin": 0,
        "blocksize": 0,
        "max_frame_size": 4095,
        "logger_name": "isotp.fdi-tester",
    }
    address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=PHYSICAL_REQUEST_ID, rxid=RESPONSE_ID)
    try:
        conn = PythonIsoTpConnection(isotp.CanStack(bus, address=address, params=params), name=PROG)
        conn.open()
    except Exception:
        bus.shutdown()
        raise
    return conn, bus


def open_connection(args: argparse.Namespace):
    """``(connection, bus or None, kind)`` for the options (module docstring)."""
    if args.isotp == "kernel":
        if args.interface != "socketcan":
            raise UsageError(f"--kernel-isotp needs --interface socketcan, got --interface {args.interface}")
        return (*_kernel_connection(args.channel), "kernel-isotp")
    if args.isotp == "auto" and args.interface == "socketcan":
        try:
            return (*_kernel_connection(args.channel), "kernel-isotp")
        except BusError:
            pass  # no CAN_ISOTP in this kernel: the pure stack on a raw socket
    return (*_python_connection(args.interface, args.channel), "python-isotp")


# -- the commands ----------------------------------------------------------------------------------


@dataclass
class Result:
    """What a command prints: lines for a person, an object for --json."""

    lines: list[str]
    data: object


def _snapshot_records(t: Tester, dtc: int) -> tuple[int, list[dict], list[str]]:
    resp = t.call(
        0x19,
        t.client.get_dtc_snapshot_by_dtc_number,
        dtc,
        0xFF,
        hints={0x31: f"{dtc_text(dtc)} is not a DTC of the ECU's table"},
    )
    got = resp.service_data.dtcs[0]
    by_record: dict[int, dict[int, bytes]] = {}
    for s in got.snapshots:
        by_record.setdefault(s.record_number, {})[s.did] = bytes(s.data)
    records, lines = [], []
    for number in sorted(by_record):
        name = _SNAPSHOT_NAMES.get(number, "record")
        lines.append(f"  snapshot 0x{number:02X} ({name})")
        rec = {"record": number, "dids": []}
        for n, raw in by_record[number].items():
            did = SNAPSHOT_DID_BY_NUMBER.get(n) or DID_BY_NUMBER[n]  # udsoncan knows no other
            value = decode_did(did, raw)
            rec["dids"].append(did_json(did, value))
            parts = ", ".join(f"{f.name} {field_text(did, f, value[f.name])}" for f in did.fields)
            lines.append(f"    {did.name:<17} {parts}")
        records.append(rec)
    if not records:
        lines.append("  no snapshot stored")
    return got.status.get_byte_as_int(), records, lines


def _extended_records(t: Tester, dtc: int) -> tuple[list[dict], list[str]]:
    resp = t.call(
        0x19,
        t.client.get_dtc_extended_data_by_dtc_number,
        dtc,
        0xFF,
        hints={0x31: f"{dtc_text(dtc)} is not a DTC of the ECU's table"},
    )
    records, lines = [], ["  extended data"]
    for ext in resp.service_data.dtcs[0].extended_data:
        n = ext.record_number
        name, length = EXTENDED_RECORDS.get(n, (f"record{n:02X}", len(ext.raw_data)))
        value = int.from_bytes(ext.raw_data, "big", signed=n in _EXT_SIGNED)
        never = _EXT_NEVER.get(n)
        text = never[1] if never and value == never[0] else str(value)
        records.append({"record": n, "name": name, "value": None if never and value == never[0] else value})
        lines.append(f"    0x{n:02X} {name:<25} {text}")
    return records, lines


def _bits(status: int) -> list[str]:
    return [] if status == 0 else status_text(status).split()


def _dtc_line(dtc: int, status: int) -> str:
    return f"{dtc_text(dtc)}  0x{status:02X}  {status_text(status)}"


def cmd_dtcs(t: Tester, args) -> Result:
    mask = args.mask
    resp = t.call(0x19, t.client.get_dtc_by_status_mask, mask)
    dtcs = [(d.id, d.status.get_byte_as_int()) for d in resp.service_data.dtcs]
    lines = [f"{'DTC':<9} status  bits (mask 0x{mask:02X})"]
    data = []
    for dtc, status in dtcs:
        lines.append(_dtc_line(dtc, status))
        entry = {"dtc": dtc_text(dtc), "number": f"0x{dtc:06X}", "status": status, "bits": _bits(status)}
        if args.snapshots:
            _, snaps, snap_lines = _snapshot_records(t, dtc)
            ext, ext_lines = _extended_records(t, dtc)
            lines += snap_lines + ext_lines
            entry.update(snapshots=snaps, extended=ext)
        data.append(entry)
    if not dtcs:
        lines = [f"no DTC with a status bit of mask 0x{mask:02X} set"]
    return Result(lines, {"mask": mask, "dtcs": data})


def cmd_snapshot(t: Tester, args) -> Result:
    dtc = args.dtc_number
    status, snaps, snap_lines = _snapshot_records(t, dtc)
    ext, ext_lines = _extended_records(t, dtc)
    data = {"dtc": dtc_text(dtc), "number": f"0x{dtc:06X}", "status": status, "bits": _bits(status)}
    data.update(snapshots=snaps, extended=ext)
    return Result([_dtc_line(dtc, status), *snap_lines, *ext_lines], data)


def cmd_clear(t: Tester, args) -> Result:
    group = args.dtc_number
    what = "all DTCs" if group == ALL_DTCS else dtc_text(group)
    t.call(
        0x14,
        t.client.clear_dtc,
        group,
        hints={0x31: f"{what} is not a DTC of the ECU's table", 0x72: "the ECU could not write its memory"},
    )
    return Result([f"cleared {what}"], {"cleared": "all" if group == ALL_DTCS else dtc_text(group)})


def cmd_read(t: Tester, args) -> Result:
    got = t.read(args.did_list)
    lines = [line for did, value in got for line in did_lines(did, value)]
    return Result(lines, [did_json(did, value) for did, value in got])


def cmd_write(t: Tester, args) -> Result:
    did, record = args.did_record
    t.extended(secured=True)
    t.call(
        0x2E,
        t.client.write_data_by_identifier,
        did.did,
        record,
        hints={0x31: "a value out of range", 0x72: "the ECU could not write its memory"},
    )
    [(did, value)] = t.read([did])
    return Result(["wrote " + did_lines(did, value)[0], *did_lines(did, value)[1:]], did_json(did, value))


def _state(code: int) -> str:
    return LEARN_STATES[code] if 0 <= code < len(LEARN_STATES) else f"unknown {code}"


def cmd_learn(t: Tester, args) -> Result:
    action = args.action
    if action == "start":
        t.routine(ROUTINE_LEARN, 1, hints={0x22: "a learning is already running"})
        return Result(["baseline learning started (LEARNING)"], {"learning": "started", "state": "LEARNING"})
    if action == "stop":
        rec = t.routine(ROUTINE_LEARN, 2, hints={0x24: "no learning was started", 0x72: "the baseline was not stored"})
        state = _state(rec[0])
        return Result([f"baseline learning stopped: {state}"], {"learning": "stopped", "state": state})
    if action == "clear":
        t.routine(ROUTINE_CLEAR_BASELINE, 1, hints={0x72: "the ECU could not erase its stored baseline"})
        return Result(["learned baseline cleared: the calibration's values are back"], {"baseline": "cleared"})
    # status: the routine's results, and the progress of each parameter (0xFD03)
    try:
        rec = t.routine(ROUTINE_LEARN, 3)
        state, overall = _state(rec[0]), rec[1]
    except EcuError as exc:
        if exc.nrc != 0x24:  # 0x24: no learning started since power-up (docs/uds.md): the state is IDLE
            raise
        state, overall = "IDLE", 0
    [(did, progress)] = t.read([DID_BY_NUMBER[0xFD03]])
    lines = [f"baseline learning: {state}, {overall} %"] + did_lines(did, progress)[1:]
    return Result(lines, {"state": state, "overall": overall, "progress": did_json(did, progress)["value"]})


def cmd_session(t: Tester, args) -> Result:
    session = EXTENDED_SESSION if args.session == "extended" else DEFAULT_SESSION
    resp = t.change_session(session)
    sd = resp.service_data
    lines = [f"session {args.session} (P2 {sd.p2_server_max * 1000:g} ms, P2* {sd.p2_star_server_max * 1000:g} ms)"]
    if session == EXTENDED_SESSION:
        lines.append(f"the ECU falls back to the default session after {S3_S:g} s without a request")
    return Result(lines, {"session": args.session, "p2_s": sd.p2_server_max, "p2_star_s": sd.p2_star_server_max})


def cmd_reset(t: Tester, args) -> Result:
    t.call(0x11, t.client.ecu_reset, 0x01)
    t.session = DEFAULT_SESSION
    return Result(["ECU reset (hard reset): it restarts from its non-volatile memory"], {"reset": "hard"})


def cmd_cycle(t: Tester, args) -> Result:
    t.routine(ROUTINE_CYCLE, 1, hints={0x72: "the ECU could not write its memory"})
    return Result(["operation cycle ended, a new one started"], {"cycle": "restarted"})


COMMANDS = {
    "dtcs": cmd_dtcs,
    "snapshot": cmd_snapshot,
    "clear": cmd_clear,
    "read": cmd_read,
    "write": cmd_write,
    "write-tolerance": cmd_write,
    "learn": cmd_learn,
    "session": cmd_session,
    "reset": cmd_reset,
    "cycle": cmd_cycle,
}


# -- the command line ------------------------------------------------------------------------------


def _hex_byte(text: str) -> int:
    try:
        value = int(text, 16)
    except ValueError:
        value = -1
    if not 0 <= value <= 0xFF:
        raise argparse.ArgumentTypeError(f"expected a status mask byte in hex (00..FF, e.g. 0x08), got {text!r}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def _did_table() -> str:
    rows = [
        f"  0x{d.did:04X}  {d.name:<33} {d.length:>3} B  {'write (ext, sec)' if d.writable else ''}".rstrip()
        for d in DIDS
    ]
    return "data identifiers (read DID..., by number or name):\n" + "\n".join(rows)


def _routine_table() -> str:
    control = {1: "start", 2: "stop", 3: "results"}
    rows = []
    for r in ROUTINES:
        controls = "/".join(control[c] for c in r.controls)
        sec = "/".join(control[c] for c in r.secured) or "none"
        rows.append(f"  0x{r.rid:04X}  {r.name:<22} {controls:<18} security: {sec}")
    return "routines (RoutineControl, extended session):\n" + "\n".join(rows)


EPILOG = f"""\
examples:
  fdi-tester dtcs                          # DTCs that failed since the last clear, with their status bits
  fdi-tester dtcs --snapshots              # ... and each one's snapshot and extended data records
  fdi-tester snapshot C1A21-92             # one DTC (J2012 text or 0x5A2192)
  fdi-tester clear                         # every DTC (clear C1A21-92: one)
  fdi-tester read 0xF195 learnedBaseline   # DIDs by number or name, decoded with units
  fdi-tester write-tolerance 5%            # every component's tolerance (or eight values)
  fdi-tester learn start                   # then: learn status, learn stop, learn clear
  fdi-tester cycle                         # end the operation cycle (the settable ignition cycle)
  fdi-tester --interface virtual --channel test dtcs   # in-process only: a virtual bus does not cross processes

The ECU: requests to 0x{PHYSICAL_REQUEST_ID:03X}, answers from 0x{RESPONSE_ID:03X}, classic CAN (docs/uds.md).
Services of the extended session (write, learn, cycle) enter it, and unlock security where
needed (key of docs/uds.md), then return to the default session.

{_did_table()}

{_routine_table()}

exit codes: 0 done, 1 the ECU refused (NRC name and number) or answered out of contract,
2 bad input or a bus that cannot be opened, 3 no answer (timeout), 130 interrupted.
"""


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    g = common.add_argument_group("bus and transport (before or after the command)")
    s = argparse.SUPPRESS
    g.add_argument("--interface", default=s, help="python-can interface (default: socketcan)")
    g.add_argument("--channel", default=s, help="CAN channel (default: vcan0)")
    iso = g.add_mutually_exclusive_group()
    iso.add_argument(
        "--kernel-isotp",
        dest="isotp",
        action="store_const",
        const="kernel",
        default=s,
        help="the kernel's ISO-TP socket (socketcan only; the default there, falling back to --python-isotp)",
    )
    iso.add_argument(
        "--python-isotp",
        dest="isotp",
        action="store_const",
        const="python",
        default=s,
        help="can-isotp's pure-Python stack on a python-can bus (the default off socketcan)",
    )
    g.add_argument(
        "--timeout",
        type=_positive,
        metavar="S",
        default=s,
        help=f"wait S seconds for each answer, whatever the ECU announces "
        f"(default: {DEFAULT_P2_S:g} s, then the ECU's P2 50 ms and P2* {P2_STAR_S:g} s once it announced them)",
    )
    g.add_argument("--json", action="store_true", default=s, help="print JSON (for scripts)")
    g.add_argument("--debug", action="store_true", default=s, help="log the UDS and ISO-TP traffic, show tracebacks")

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="The workshop's UDS tester of the ECU (ISO 14229 over ISO-TP): DTCs with their\n"
        "snapshot and extended data, clearing, DIDs, the operator's tolerance, baseline learning,\n"
        "sessions, reset.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[common],
    )
    add_version(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, help: str, epilog: str | None = None, description: str | None = None):
        return sub.add_parser(
            name,
            help=help,
            description=description or help,
            epilog=epilog,
            parents=[common],
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )

    p = add(
        "dtcs",
        "list the DTCs whose status matches a mask (ReadDTCInformation 0x19 02)",
        epilog=f"""\
The default mask 0x{DEFAULT_MASK:02X} lists every DTC that failed since the last clear (testFailed,
testFailedThisOperationCycle, pending, confirmed, testFailedSinceLastClear) or asks for
the warning lamp; the 'test not completed' bits alone (0x10, 0x40) do not list a DTC.
--mask FF lists every DTC of the table (after a clear each has status 0x50).
Status bits, bit 0 first: TF TFTOC PDTC CDTC TNCSLC TFSLC TNCTOC WIR (ISO 14229-1 D.2).
With --snapshots: each DTC's snapshot records (0x19 04 FF: 0x01 the first failure since
the clear, 0x02 the most recent) and extended data records (0x19 06 FF).""",
    )
    p.add_argument(
        "--mask", type=_hex_byte, default=DEFAULT_MASK, metavar="HEX", help=f"status mask (default {DEFAULT_MASK:02X})"
    )
    p.add_argument("--snapshots", action="store_true", help="also each DTC's snapshot and extended data records")

    ext = "\n".join(f"  0x{n:02X}  {name}" for n, (name, _) in EXTENDED_RECORDS.items())
    snap = "\n".join(f"  0x{d.did:04X}  {d.name:<17} " + " ".join(f.name for f in d.fields) for d in SNAPSHOT_DIDS)
    p = add(
        "snapshot",
        "one DTC's snapshot and extended data records (0x19 04 and 0x19 06)",
        epilog=f"snapshot record DIDs:\n{snap}\n\nextended data records:\n{ext}",
    )
    p.add_argument("dtc", metavar="DTC", help="J2012 text (C1A21-92) or the 3-byte number in hex (0x5A2192)")

    p = add("clear", "clear the DTC memory (ClearDiagnosticInformation 0x14), all DTCs by default")
    p.add_argument("dtc", metavar="DTC", nargs="?", help="only this DTC (J2012 text or hex); default: all")

    p = add(
        "read",
        "read DIDs, decoded with their units (ReadDataByIdentifier 0x22)",
        epilog=_did_table() + "\n\nn/a: a value the ECU does not have (yet).",
    )
    p.add_argument("dids", metavar="DID", nargs="+", help="a DID's number (0xFD01) or name (learnedBaseline)")

    tol = DID_BY_NUMBER[TOLERANCE_DID]
    tol_epilog = (
        f"0x{tol.did:04X} {tol.name}: "
        + " ".join(f.name for f in tol.fields)
        + f", each {TOLERANCE_RANGE[0] * 100:.2f} % "
        f".. {TOLERANCE_RANGE[1] * 100:.2f} %, as a percentage (5%) or a fraction (0.05); one value sets all. "
        "The tester enters the extended session and unlocks security first, and reads the DID back."
    )
    p = add("write", "write a writable DID (WriteDataByIdentifier 0x2E)", epilog=tol_epilog)
    p.add_argument("did", metavar="DID", help="the DID (number or name)")
    p.add_argument("values", metavar="VALUE", nargs="+", help="its fields' values, in the DID's order")

    p = add("write-tolerance", "write the operator's tolerance of each component (DID 0xFD20)", epilog=tol_epilog)
    p.add_argument("values", metavar="VALUE", nargs="+", help="one value for all, or Ks1..Ks4 Bs1..Bs4")

    p = add(
        "learn",
        "baseline learning (routines 0x0201 and 0x0202)",
        epilog=f"""\
  start   start learning this car's baseline (0x0201 start; security)
  status  its state and progress (0x0201 results, and DID 0xFD03 per parameter);
          IDLE when no learning was started since power-up
  stop    end it: the baseline is adopted if plausible, and stored (0x0201 stop; security)
  clear   back to the calibration's values, the stored baseline erased (0x0202; security)
States: {" ".join(LEARN_STATES)}.

{_routine_table()}""",
    )
    p.add_argument("action", choices=("start", "status", "stop", "clear"))

    p = add(
        "session",
        "change the diagnostic session (DiagnosticSessionControl 0x10)",
        epilog=f"The extended session falls back to the default after {S3_S:g} s without requests (S3): "
        "the tester does not keep it alive once it exits.",
    )
    p.add_argument("session", choices=("default", "extended"))

    add("reset", "hard-reset the ECU (ECUReset 0x11 01): it restarts from its non-volatile memory")
    add(
        "cycle",
        "end the operation cycle and start the next (routine 0x0203, the settable ignition cycle)",
        epilog="It updates pendingDTC and the aging and healing counters, as the ECU's power cycle does.",
    )
    return parser


_DEFAULTS = {
    "interface": "socketcan",
    "channel": "vcan0",
    "isotp": "auto",
    "timeout": None,
    "json": False,
    "debug": False,
}


def _parse_input(args: argparse.Namespace) -> None:
    """The command's DTC, DIDs or values, checked before the bus is opened (exit 2)."""
    if args.command in ("snapshot", "clear"):
        args.dtc_number = ALL_DTCS if args.dtc is None else parse_dtc(args.dtc)
    elif args.command == "read":
        args.did_list = [parse_did(x) for x in args.dids]
    elif args.command == "write":
        did = parse_did(args.did)
        args.did_record = did, encode_values(did, args.values)
    elif args.command == "write-tolerance":
        did = DID_BY_NUMBER[TOLERANCE_DID]
        args.did_record = did, encode_values(did, args.values)


def _run(args: argparse.Namespace) -> int:
    from udsoncan.client import Client

    _parse_input(args)

    _quiet_logs(args.debug)
    config = client_config(args.timeout)
    conn, bus, kind = open_connection(args)
    link = Link(args.interface, args.channel, config["p2_timeout"], kind)
    client = Client(conn, config=config)
    try:
        tester = Tester(client, link)
        try:
            result = COMMANDS[args.command](tester, args)
            tester.leave()
        except (EcuError, NoAnswer) as exc:
            print(f"error: {exc}", file=sys.stderr)
            if isinstance(exc, EcuError):
                with contextlib.suppress(EcuError, NoAnswer):
                    tester.leave()  # not left in the extended session until S3 runs out
            return exc.code
    finally:
        try:
            conn.close()
        finally:
            if bus is not None:
                bus.shutdown()
    if args.json:
        print(json.dumps(result.data, indent=2))
    else:
        print("\n".join(result.lines))
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (2)
        return int(exc.code or 0) if isinstance(exc.code, int) else EXIT_ERROR
    for key, value in _DEFAULTS.items():
        if not hasattr(args, key):
            setattr(args, key, value)
    return guarded(_run, args, PROG)


if __name__ == "__main__":
    sys.exit(main())
