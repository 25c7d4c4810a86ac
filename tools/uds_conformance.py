#!/usr/bin/env python3
"""Conformance of the ECU's UDS server, checked by a client nobody here wrote: udsoncan.

Every service and subfunction of ``docs/uds.md``, and every NRC in its check order,
requested by udsoncan in strict mode. Strict mode means: exceptions on negative, invalid
and unexpected answers, no zero-padding tolerance, standard 2013, and fixed-length codecs
for every DID. The requests go to a live ECU (``LiveEcu`` with ``LiveServices``) over a
real ISO-TP transport:

``--transport python``
    a python-can virtual bus in this process, with can-isotp's user-space stack on both
    sides (the host tests);
``--transport kernel``
    SocketCAN ``vcan0`` with the kernel's ISO-TP sockets on both sides (needs vcan0 and
    the ``can-isotp`` module: natively, or in the emulated kernel via ``tools/with-vcan``).

The ECU has first diagnosed a real fault: the first 5 s of the stored input trace of a
damper fault (Bs2, ``tests/golden/inputs/bs2.log.gz``) are replayed through it, so its
memory holds a confirmed C1A21-92 with snapshots. Its NvM is a temporary folder, so clears and written
DIDs go the durable way (0x78 first). The matrix printed at the end lists each request,
the answer the standard expects and the answer that came. The exit status is 0 only when
all of them match. ``tests/test_uds_conformance.py`` runs it on both transports.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import threading
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

BS2_INPUT = ROOT / "tests" / "golden" / "inputs" / "bs2.log.gz"
BS2_DTC = 0x5A2192  # C1A21-92
REPLAY_S = 5.0  # of the trace's 12 s: the fault starts at 3 s and C1A21-92 is confirmed at 3.8 s


@dataclass
class Row:
    """One line of the matrix."""

    service: str
    request: str
    session: str
    security: str
    expected: str
    got: str = ""

    @property
    def ok(self) -> bool:
        return self.expected == self.got


def faulty_ecu():
    """An ECU that has diagnosed the stored Bs2 fault, then power-cycled (memory kept)."""
    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.core.ecu import Ecu, FrameTicker

    ecu = Ecu()
    ticker = FrameTicker(ecu)
    for frame in read_trace(BS2_INPUT):  # read_trace reads the .gz itself
        ticker.feed(frame)
        if ticker.t_last_frame is not None and ticker.t_last_frame >= REPLAY_S:
            break  # confirmed at 3.8 s: the rest of the drive adds nothing here (and costs minutes on a slow guest)
    ticker.finish()
    ecu.power_cycle()
    return ecu


def client_config(timeout: float):
    """udsoncan's configuration: strict, a fixed-length codec per DID of the contract (the one
    ``fdi-tester`` uses), with the client's own P2 instead of the server's announced timing."""
    from ecu_fdi.shell.tester import client_config as tester_config

    cfg = tester_config(timeout)
    cfg["request_timeout"] = max(cfg["request_timeout"], 20.0)
    return cfg


@contextlib.contextmanager
def live_ecu(transport: str, workdir: Path, channel: str | None = None) -> Iterator[tuple[object, str]]:
    """A running ECU (its own thread) with the UDS server and an NvM; yields (live, channel)."""
    import can

    from ecu_fdi.core.calibration import load_calibration
    from ecu_fdi.core.dcm import Identity
    from ecu_fdi.shell.live import LiveEcu
    from ecu_fdi.shell.nvm import Nvm
    from ecu_fdi.shell.startup import make_ecu
    from ecu_fdi.shell.uds import LiveServices

    ecu = faulty_ecu()
    nvm = Nvm(workdir / "nvm")
    if transport == "kernel":
        channel = channel or "vcan0"
        bus = can.Bus(interface="socketcan", channel=channel)
        interface, mode = "socketcan", "kernel"
    else:
        channel = channel or f"uds-{uuid.uuid4().hex[:8]}"
        bus = can.Bus(interface="virtual", channel=channel)
        interface, mode = "virtual", "python"

    def rebuild():
        return make_ecu(load_calibration(), ecu.db, nvm.dir)[0]

    services = LiveServices(
        rebuild, nvm=nvm, uds=mode, interface=interface, channel=channel, identity=Identity(serial="CONFORMANCE-0001")
    )
    live = LiveEcu(bus, ecu, services=[services])
    errors: list[BaseException] = []

    def run() -> None:
        try:
            live.run()
        except BaseException as exc:  # reported by the caller
            errors.append(exc)

    thread = threading.Thread(target=run, name="ecu", daemon=True)
    thread.start()
    try:
        import time

        deadline = time.monotonic() + 60.0  # the server listens once the loop ticks (a slow guest: seconds)
        while live.ticks == 0 and thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        if errors:
            raise errors[0]
        yield live, channel
    finally:
        live.stop()
        thread.join(timeout=30)
        bus.shutdown()
        if errors:
            raise errors[0]


@contextlib.contextmanager
def uds_client(transport: str, channel: str, timeout: float, functional: bool = False):
    """A udsoncan client on ``channel`` (physical 0x7E0, or functional 0x7DF; answers on 0x7E8)."""
    import can
    import isotp
    from udsoncan.client import Client
    from udsoncan.connections import IsoTPSocketConnection, PythonIsoTpConnection

    from ecu_fdi.contract.uds import FUNCTIONAL_REQUEST_ID, PHYSICAL_REQUEST_ID, RESPONSE_ID

    mode = isotp.AddressingMode.Normal_11bits
    txid = FUNCTIONAL_REQUEST_ID if functional else PHYSICAL_REQUEST_ID
    if functional:
        address = isotp.AsymmetricAddress(
            tx_addr=isotp.Address(mode, txid=txid, tx_only=True),
            rx_addr=isotp.Address(mode, rxid=RESPONSE_ID, rx_only=True),
        )
    else:
        address = isotp.Address(mode, txid=txid, rxid=RESPONSE_ID)
    bus = notifier = stack = None
    if transport == "kernel":
        conn = IsoTPSocketConnection(channel, address)
    else:
        bus = can.Bus(interface="virtual", channel=channel)
        notifier = can.Notifier(bus, [], timeout=0.05)
        stack = isotp.NotifierBasedCanStack(bus, notifier, address=address, params={"tx_padding": 0xCC})
        conn = PythonIsoTpConnection(stack)
    client = Client(conn, config=client_config(timeout))
    try:
        with client:
            yield client
    finally:
        if notifier is not None:
            notifier.stop()
        if bus is not None:
            bus.shutdown()


def _nrc_text(code: int) -> str:
    from ecu_fdi.contract.uds import nrc_name

    return f"NRC 0x{code:02X} {nrc_name(code)}"


def _call(fn: Callable[[], object], ok: Callable[[object], bool] | None = None) -> str:
    """Run one client call; its outcome as the matrix writes it (``ok``: what a positive
    answer must also hold)."""
    from udsoncan.exceptions import NegativeResponseException, TimeoutException

    try:
        r = fn()
    except NegativeResponseException as exc:
        return _nrc_text(exc.response.code)
    except TimeoutException:
        return "no answer"
    if r is None:
        return "no answer"  # a suppressed positive answer
    if ok is not None and not ok(r):
        return "positive, wrong content"
    return "positive"


def matrix(transport: str, channel: str, timeout: float) -> list[Row]:
    """Every request of the matrix, in order (the ECU's state carries from one to the next)."""

    from ecu_fdi.contract.uds import DIDS, ROUTINES, security_key

    rows: list[Row] = []

    def raw(client, payload: str) -> Callable[[], object]:
        """A request udsoncan's service classes cannot build (a wrong length, an unknown SID):
        sent on the client's own connection; the answer must be ``7F SID NRC`` (0x78 waited
        out) or a positive answer that udsoncan's Response parser accepts."""
        from udsoncan import Response
        from udsoncan.exceptions import InvalidResponseException, NegativeResponseException, TimeoutException

        data = bytes.fromhex(payload.replace(" ", ""))

        def go():
            conn = client.conn
            conn.empty_rxqueue()
            conn.send(data)
            while True:
                answer = conn.wait_frame(timeout=timeout, exception=False)
                if answer is None:
                    raise TimeoutException("no answer")
                if answer[0] == 0x7F:
                    if len(answer) != 3 or answer[1] != data[0]:
                        raise InvalidResponseException(Response.from_payload(answer))
                    if answer[2] == 0x78:
                        continue
                    resp = Response.from_payload(answer)
                    resp.code = answer[2]
                    raise NegativeResponseException(resp)
                if answer[0] != (data[0] + 0x40) & 0xFF:
                    raise InvalidResponseException(Response.from_payload(answer))
                return Response.from_payload(answer)

        return go

    with uds_client(transport, channel, timeout) as c:

        def row(service, request, session, security, expected, fn, ok=None):
            rows.append(Row(service, request, session, security, expected, _call(fn, ok)))

        # -- default session ----------------------------------------------------------------
        row("0x10 DiagnosticSessionControl", "10 01", "def", "-", "positive", lambda: c.change_session(1))
        row(
            "0x10 P2/P2* announced",
            "10 01",
            "def",
            "-",
            "positive",
            lambda: c.change_session(1),
            ok=lambda r: r.service_data.p2_server_max == 0.05 and r.service_data.p2_star_server_max == 5.0,
        )
        row("0x3E TesterPresent", "3E 00", "def", "-", "positive", lambda: c.tester_present())

        def suppressed():
            with c.suppress_positive_response:
                return c.tester_present()

        row("0x3E suppressed", "3E 80", "def", "-", "no answer", suppressed)
        for d in DIDS:
            row(
                f"0x22 {d.name}",
                f"22 {d.did:04X}",
                "def",
                "-",
                "positive",
                lambda d=d: c.read_data_by_identifier([d.did]),
            )
        row(
            "0x22 several DIDs",
            "22 F1 95 FD 00 FD 02",
            "def",
            "-",
            "positive",
            lambda: c.read_data_by_identifier([0xF195, 0xFD00, 0xFD02]),
        )
        row(
            "0x19 01 count by mask",
            "19 01 08",
            "def",
            "-",
            "positive",
            lambda: c.get_number_of_dtc_by_status_mask(0x08),
            ok=lambda r: r.service_data.dtc_count >= 1,
        )
        row(
            "0x19 02 DTCs by mask",
            "19 02 08",
            "def",
            "-",
            "positive",
            lambda: c.get_dtc_by_status_mask(0x08),
            ok=lambda r: BS2_DTC in [d.id for d in r.service_data.dtcs],
        )
        row(
            "0x19 04 snapshots",
            "19 04 5A 21 92 FF",
            "def",
            "-",
            "positive",
            lambda: c.get_dtc_snapshot_by_dtc_number(BS2_DTC, record_number=0xFF),
            ok=lambda r: len(r.service_data.dtcs[0].snapshots) == 2 * 5,
        )
        row(
            "0x19 04 one record",
            "19 04 5A 21 92 01",
            "def",
            "-",
            "positive",
            lambda: c.get_dtc_snapshot_by_dtc_number(BS2_DTC, record_number=0x01),
        )
        row(
            "0x19 06 extended data",
            "19 06 5A 21 92 FF",
            "def",
            "-",
            "positive",
            lambda: c.get_dtc_extended_data_by_dtc_number(BS2_DTC, 0xFF, data_size=1),
            ok=lambda r: len(r.service_data.dtcs[0].extended_data) == 5,
        )
        row(
            "0x19 06 one record",
            "19 06 5A 21 92 01",
            "def",
            "-",
            "positive",
            lambda: c.get_dtc_extended_data_by_dtc_number(BS2_DTC, 0x01, data_size=1),
        )
        row("0x19 0A supported DTCs", "19 0A", "def", "-", "positive", lambda: c.get_supported_dtc())

        # the NRCs of the general checks, in order, each where the one before it does not apply
        for req, nrc, what in (
            ("83", 0x11, "SID not offered"),
            ("27 01", 0x7F, "service not in the default session"),
            ("2E FD 20 00", 0x7F, "session before length and security"),
            ("31 01 02 01", 0x7F, "RoutineControl not in the default session"),
            ("85 02", 0x7F, "ControlDTCSetting not in the default session"),
            ("10", 0x13, "no subfunction byte"),
            ("10 02", 0x12, "subfunction not offered"),
            ("19 82 FF", 0x12, "0x19 has no suppress bit"),
            ("11 03", 0x12, "soft reset not offered"),
            ("10 01 00", 0x13, "length"),
            ("14 FF FF", 0x13, "clear: length"),
            ("14 12 34 56", 0x31, "clear: not a DTC of the table"),
            ("19 02", 0x13, "0x19 02: length"),
            ("19 04 12 34 56 01", 0x31, "snapshot of an unknown DTC"),
            ("19 04 5A 21 92 03", 0x31, "snapshot record not offered"),
            ("19 06 5A 21 92 07", 0x31, "extended record not offered"),
            ("22 F1", 0x13, "0x22: odd length"),
            ("22 12 34", 0x31, "unknown DID"),
            ("22 F1 95 12 34", 0x31, "one unknown DID among known ones"),
            ("3E 00 00", 0x13, "0x3E: length"),
        ):
            row(f"NRC {what}", req, "def", "-", _nrc_text(nrc), raw(c, req))

        # -- extended session, locked -----------------------------------------------------
        row("0x10 extended", "10 03", "ext", "-", "positive", lambda: c.change_session(3))
        for req, nrc, what in (
            ("2E FD 20" + "00 C8" * 8, 0x33, "write while locked"),
            ("31 01 02 01", 0x33, "learning start while locked"),
            ("31 01 02 02", 0x33, "clear baseline while locked"),
            ("27 02 00 00 00 00", 0x24, "key without a seed"),
            ("27 01 00", 0x13, "0x27 01: length"),
            ("31 01 12 34", 0x31, "unknown routine"),
            ("31 02 02 02", 0x12, "routine without stop"),
            ("31 03 02 01", 0x24, "results before any learning"),
            ("85 01 FF FF", 0x13, "0x85: length"),
            ("85 01 00 00 01", 0x31, "0x85: option record"),
        ):
            row(f"NRC {what}", req, "ext", "locked", _nrc_text(nrc), raw(c, req))
        row("0x85 DTC setting off", "85 02", "ext", "locked", "positive", lambda: c.control_dtc_setting(2))
        row("0x85 DTC setting on", "85 01", "ext", "locked", "positive", lambda: c.control_dtc_setting(1))
        row(
            "0x31 restartOperationCycle",
            "31 01 02 03",
            "ext",
            "locked",
            "positive",
            lambda: c.start_routine(0x0203),
        )

        # wrong keys: 0x35, 0x35, then 0x36 (the delay then runs 10 s: the rows after it wait it out)
        def wrong_key():
            seed = c.request_seed(1).service_data.seed
            return c.send_key(2, bytes(b ^ 0xFF for b in security_key(bytes(seed))))

        row("NRC invalid key", "27 02 <wrong>", "ext", "locked", _nrc_text(0x35), wrong_key)
        row("NRC invalid key (2nd)", "27 02 <wrong>", "ext", "locked", _nrc_text(0x35), wrong_key)
        row("NRC attempts exceeded", "27 02 <wrong>", "ext", "locked", _nrc_text(0x36), wrong_key)
        row("NRC delay not expired", "27 01", "ext", "locked", _nrc_text(0x37), lambda: c.request_seed(1))

        # -- unlocked ------------------------------------------------------------------------
        def unlock_after_delay():
            import time

            deadline = time.monotonic() + 30.0
            while True:  # the 10 s delay of docs/uds.md: tester present keeps the session meanwhile
                out = _call(lambda: c.unlock_security_access(1))
                if out != _nrc_text(0x37) or time.monotonic() > deadline:
                    return out
                c.tester_present()
                time.sleep(1.0)

        rows.append(Row("0x27 seed and key", "27 01 / 27 02", "ext", "unlocked", "positive", unlock_after_delay()))
        for req, nrc, what in (
            ("2E FD 20 00", 0x13, "0x2E: length"),
            ("2E F1 95" + "20" * 16, 0x31, "DID not writable"),
            ("2E FD 20" + "00 C8" * 7, 0x13, "0x2E: data length"),
            ("2E FD 20" + "00 01" * 8, 0x31, "tolerance out of range"),
            ("31 02 02 01", 0x24, "stop without a learning"),
        ):
            row(f"NRC {what}", req, "ext", "unlocked", _nrc_text(nrc), raw(c, req))
        row(
            "0x2E operatorTolerance (0x78 first)",
            "2E FD 20 ...",
            "ext",
            "unlocked",
            "positive",
            lambda: c.write_data_by_identifier(0xFD20, bytes.fromhex("01F4" * 8)),
        )
        row("0x31 learning start", "31 01 02 01", "ext", "unlocked", "positive", lambda: c.start_routine(0x0201))
        row("NRC start while learning", "31 01 02 01", "ext", "unlocked", _nrc_text(0x22), raw(c, "31 01 02 01"))
        row("0x31 learning results", "31 03 02 01", "ext", "unlocked", "positive", lambda: c.get_routine_result(0x0201))
        row("0x31 learning stop", "31 02 02 01", "ext", "unlocked", "positive", lambda: c.stop_routine(0x0201))
        row(
            "0x31 clearLearnedBaseline (0x78 first)",
            "31 01 02 02",
            "ext",
            "unlocked",
            "positive",
            lambda: c.start_routine(0x0202),
        )
        assert {r.rid for r in ROUTINES} == {0x0201, 0x0202, 0x0203}
        row("0x14 clear all (0x78 first)", "14 FF FF FF", "ext", "unlocked", "positive", lambda: c.clear_dtc(0xFFFFFF))
        row(
            "0x19 02 after the clear",
            "19 02 08",
            "ext",
            "unlocked",
            "positive",
            # C1A21-92 is gone; the communication DTCs come back at once (the ECU hears no sensor here)
            lambda: c.get_dtc_by_status_mask(0x08),
            ok=lambda r: BS2_DTC not in [d.id for d in r.service_data.dtcs],
        )
        row("0x11 hard reset", "11 01", "ext", "unlocked", "positive", lambda: c.ecu_reset(1))
        row(
            "0x22 after the reset: default session",
            "22 F1 86",
            "def",
            "-",
            "positive",
            lambda: c.read_data_by_identifier([0xF186]),
            ok=lambda r: r.service_data.values[0xF186] == b"\x01",
        )
        row(
            "0x22 after the reset: the tolerance survived",
            "22 FD 20",
            "def",
            "-",
            "positive",
            lambda: c.read_data_by_identifier([0xFD20]),
            ok=lambda r: r.service_data.values[0xFD20] == bytes.fromhex("01F4" * 8),
        )

    # -- functional addressing -------------------------------------------------------------
    with uds_client(transport, channel, timeout, functional=True) as f:

        def frow(service, request, expected, fn):
            rows.append(Row(service, request, "def", "-", expected, _call(fn)))

        frow("functional 0x3E", "3E 00 @7DF", "positive", lambda: f.tester_present())
        # single-frame answers: a multi-frame answer to a functional request needs the tester's
        # flow control on the physical id 0x7E0 (ISO 15765-4), which a functional client does not send
        frow("functional 0x22", "22 F1 86 @7DF", "positive", lambda: f.read_data_by_identifier([0xF186]))
        frow("functional 0x19 01", "19 01 08 @7DF", "positive", lambda: f.get_number_of_dtc_by_status_mask(0x08))
        for req, what in (
            ("83", "0x11 suppressed"),
            ("10 02", "0x12 suppressed"),
            ("22 12 34", "0x31 suppressed"),
            ("27 01", "0x7F suppressed"),
        ):
            frow(f"functional NRC {what}", f"{req} @7DF", "no answer", raw(f, req))
        frow("functional NRC 0x13 not suppressed", "10 @7DF", _nrc_text(0x13), raw(f, "10"))
    return rows


def run(transport: str, timeout: float, channel: str | None = None) -> list[Row]:
    """Start the ECU, run the matrix, stop the ECU."""
    import logging

    for name in ("UdsClient", "UdsClient[fdi-tester]", "isotp"):  # the matrix says it all (timeouts are rows)
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    with tempfile.TemporaryDirectory() as tmp:
        with live_ecu(transport, Path(tmp), channel) as (_live, ch):
            return matrix(transport, ch, timeout)


def format_matrix(rows: list[Row], transport: str) -> str:
    head = ("service", "request", "session", "security", "expected", "got", "")
    body = [(r.service, r.request, r.session, r.security, r.expected, r.got, "ok" if r.ok else "FAIL") for r in rows]
    widths = [max(len(x[i]) for x in (head, *body)) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)).rstrip() for x in (head, *body)]
    ok = sum(r.ok for r in rows)
    lines.append(
        f"{transport}: {ok}/{len(rows)} requests answered as the standard expects ({100 * ok / len(rows):.0f} %)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--transport", choices=("python", "kernel"), default="python", help="default: %(default)s")
    p.add_argument("--channel", help="the bus channel (default: a fresh virtual channel, or vcan0 for kernel)")
    p.add_argument("--timeout", type=float, default=2.0, help="P2 of the client, seconds (default: %(default)s)")
    args = p.parse_args(argv)
    rows = run(args.transport, args.timeout, args.channel)
    print(format_matrix(rows, args.transport))
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
