"""The diagnostic server's shell: ISO-TP transports, 0x78 while the NvM writes, ECUReset.

The server itself is pure (``ecu_fdi.core.dcm``); this module moves its bytes
(``docs/uds.md``, "Addresses and transport", "Timing and the fixed-step core"):

* :class:`KernelIsoTp`: the kernel's ISO-TP sockets on SocketCAN. There is one for
  physical requests (rx 0x7E0, tx 0x7E8) and one for functional requests (rx 0x7DF).
  The kernel segments, sends flow control and keeps the ISO-TP timers. A sender thread
  does the blocking sends, so a long answer never holds the tick thread;
* :class:`PythonIsoTp`: can-isotp's pure-Python stacks, on the ECU's own python-can bus and
  Notifier (a virtual bus, a USB adapter). The stacks run in their own threads.

:class:`UdsServer` runs in the tick thread, after the tick's frames are out
(``LiveEcu``'s ``after_tick``). It takes the requests that arrived, lets the
:class:`~ecu_fdi.core.dcm.Dcm` answer them, and hands the answers to the transport.
An answer whose writes must be durable first goes like this when there is an NvM: 0x78 at
once, the writes to the :class:`~ecu_fdi.shell.memory.MemoryKeeper`'s writer thread, and
the final answer from that thread once they are on disk (0x72 if they failed). The 0x78
is repeated every 2 s while a write lasts. ECUReset: the answer first, then the shell
rebuilds the ECU from its calibration and NvM (``LiveEcu.replace``).
"""

from __future__ import annotations

import collections
import os
import queue
import socket
import sys
import threading
import time
from collections.abc import Callable

import can

from ecu_fdi.contract.errors import FdiError
from ecu_fdi.contract.uds import (
    FUNCTIONAL_REQUEST_ID,
    PADDING,
    PENDING_REPEAT_S,
    PHYSICAL_REQUEST_ID,
    RESPONSE_ID,
)
from ecu_fdi.core.dcm import Answer, Dcm


class UdsError(FdiError):
    """The diagnostic server cannot start on this bus (no ISO-TP, a bad address)."""


class PythonIsoTp:
    """can-isotp's pure-Python stacks on a python-can bus (module docstring)."""

    kind = "python-isotp"

    def __init__(self, bus: can.BusABC, notifier: can.Notifier) -> None:
        import isotp

        params = {
            "tx_padding": PADDING,
            "tx_data_min_length": 8,
            "stmin": 0,
            "blocksize": 0,
            "blocking_send": False,
            "max_frame_size": 4095,
        }

        class _Stack(isotp.NotifierBasedCanStack):
            """The stack, fed only its own request id: the sensors' 1,600 frames/s never reach its thread."""

            def __init__(self, rxid: int) -> None:
                self._rxid = rxid
                address = isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=rxid, txid=RESPONSE_ID)
                super().__init__(bus, notifier, address=address, params=params)

            def _on_message_received(self, msg: can.Message) -> None:
                if msg.arbitration_id == self._rxid and not msg.is_extended_id:
                    super()._on_message_received(msg)

        self._physical = _Stack(PHYSICAL_REQUEST_ID)
        self._functional = _Stack(FUNCTIONAL_REQUEST_ID)
        self._physical.start()
        self._functional.start()
        self._lock = threading.Lock()  # the writer thread sends final answers too

    def poll(self) -> list[tuple[bool, bytes]]:
        """The requests received since the last call: ``(functional, payload)``."""
        out = []
        for functional, stack in ((False, self._physical), (True, self._functional)):
            while stack.available():
                data = stack.recv()
                if data is not None:
                    out.append((functional, bytes(data)))
        return out

    def send(self, payload: bytes) -> None:
        with self._lock:
            self._physical.send(payload)

    def flush(self, timeout: float = 1.0) -> None:
        """Return once the answers handed over so far are out (or after ``timeout``)."""
        deadline = time.monotonic() + timeout
        while self._physical.transmitting() and time.monotonic() < deadline:
            time.sleep(0.001)

    def close(self) -> None:
        self._physical.stop()
        self._functional.stop()


class KernelIsoTp:
    """The kernel's ISO-TP sockets on a SocketCAN channel (module docstring)."""

    kind = "kernel-isotp"

    def __init__(self, channel: str) -> None:
        try:
            import isotp

            self._physical = self._open(isotp, channel, PHYSICAL_REQUEST_ID)
            self._functional = self._open(isotp, channel, FUNCTIONAL_REQUEST_ID)
        except (OSError, AttributeError) as exc:
            raise UdsError(
                f"kernel ISO-TP on {channel}: cannot open a CAN_ISOTP socket ({exc}); load the module with "
                "'modprobe can-isotp' (Linux 5.10 or later), or run with --uds python for the user-space stack"
            ) from None
        self._out: queue.Queue[bytes | None] = queue.Queue()
        self.send_errors = 0
        self._sender = threading.Thread(target=self._send_loop, name="uds-isotp-tx", daemon=True)
        self._sender.start()

    @staticmethod
    def _open(isotp, channel: str, rxid: int):
        s = isotp.socket()
        s.set_opts(txpad=PADDING)
        s.set_fc_opts(bs=0, stmin=0)
        s.bind(channel, isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=rxid, txid=RESPONSE_ID))
        s.settimeout(0)  # polled from the tick thread: never blocks it
        return s

    def poll(self) -> list[tuple[bool, bytes]]:
        out = []
        for functional, s in ((False, self._physical), (True, self._functional)):
            while True:
                try:
                    data = s.recv()
                except (BlockingIOError, socket.timeout):
                    break
                except OSError:  # a reception the kernel gave up on (a timed-out consecutive frame)
                    break
                if data:
                    out.append((functional, bytes(data)))
        return out

    def send(self, payload: bytes) -> None:
        self._out.put(payload)

    def _send_loop(self) -> None:
        # non-blocking sends: EAGAIN while the previous answer is still going out, then retried
        s = self._physical
        while True:
            payload = self._out.get()
            if payload is None:
                self._out.task_done()
                return
            deadline = time.monotonic() + 1.0
            while True:
                try:
                    s.send(payload)
                    break
                except (BlockingIOError, socket.timeout):  # the previous answer is still going out
                    if time.monotonic() > deadline:
                        self.send_errors += 1
                        break
                    time.sleep(0.001)
                except OSError:
                    self.send_errors += 1
                    break
            self._out.task_done()

    def flush(self) -> None:
        """Return once every answer handed over so far is out (each send gives up after 1 s)."""
        self._out.join()

    def close(self) -> None:
        self._out.put(None)
        self._sender.join(timeout=2.0)
        self._physical.close()
        self._functional.close()


def open_transport(mode: str, interface: str, channel: str, bus: can.BusABC, notifier: can.Notifier):
    """The transport for ``--uds MODE``: ``auto`` is the kernel's on socketcan, else the Python stack."""
    if mode == "kernel" or (mode == "auto" and interface == "socketcan"):
        try:
            return KernelIsoTp(channel)
        except UdsError as exc:
            if mode == "kernel":
                raise
            print(f"ecu-fdi: UDS: {exc}; using can-isotp's user-space stack instead", file=sys.stderr)
    if mode in ("auto", "python"):
        return PythonIsoTp(bus, notifier)
    raise UdsError(f"--uds: expected auto, kernel, python or off, got {mode!r}")


class UdsServer:
    """The per-tick glue between a transport, the :class:`Dcm` and the memory (module docstring).

    ``latencies`` keeps, per answered request, the wall time from its pickup to its answer
    being handed to the transport (what ``tools/bench_uds.py`` reports against P2).
    """

    def __init__(self, dcm: Dcm, transport, keeper=None, clock: Callable[[], float] = time.monotonic) -> None:
        self.dcm = dcm
        self.transport = transport
        self.keeper = keeper
        self.clock = clock
        self.reset_requested = False
        self.answered = 0
        self.internal_errors = 0  # requests a handler failed on (answered generalReject 0x10)
        self.latencies: collections.deque[float] = collections.deque(maxlen=10_000)
        self._pending: dict[int, tuple[int, float]] = {}  # job id -> (SID, last 0x78 time)
        self._job = 0
        self._lock = threading.Lock()
        self._backlog: list[tuple[bool, bytes]] = []  # requests that came behind an ECUReset

    def after_tick(self, out) -> None:
        """Answer the requests that arrived before this tick (in the tick thread)."""
        dcm = self.dcm
        dcm.after_tick(out)
        if self._pending:
            self._repeat_pending()
        requests = self._backlog + self.transport.poll()
        self._backlog = []
        for k, (functional, payload) in enumerate(requests):
            t0 = self.clock()
            try:
                answer = dcm.handle(payload, functional, out.t)
            except Exception as exc:  # a defect of a handler: refused, counted, the ECU ticks on
                self.internal_errors += 1
                if self.internal_errors == 1:
                    print(f"ecu-fdi: UDS: internal error on {payload.hex(' ')}: {exc!r} (0x10)", file=sys.stderr)
                answer = Answer(bytes((0x7F, payload[0], 0x10)))
            self._dispatch(payload[0] if payload else 0, answer)
            self.latencies.append(self.clock() - t0)
            if answer.reset:
                self.reset_requested = True
                self._backlog = requests[k + 1 :]  # the rest is for the restarted ECU, at its first tick
                break

    def _dispatch(self, sid: int, answer: Answer) -> None:
        if answer.response is None:
            return
        self.answered += 1
        if answer.writes and self.keeper is not None and not answer.negative:
            self.transport.send(bytes((0x7F, sid, 0x78)))
            with self._lock:
                self._job += 1
                job = self._job
                self._pending[job] = (sid, self.clock())
            final = answer.response

            def done(ok: bool, problem: str | None, job=job) -> None:
                with self._lock:
                    self._pending.pop(job, None)
                self.transport.send(final if ok else bytes((0x7F, sid, 0x72)))

            self.keeper.submit(answer.writes, done)
            return
        if not answer.suppress:
            self.transport.send(answer.response)

    def _repeat_pending(self) -> None:
        now = self.clock()
        with self._lock:
            for job, (sid, last) in list(self._pending.items()):
                if now - last >= PENDING_REPEAT_S:
                    self.transport.send(bytes((0x7F, sid, 0x78)))
                    self._pending[job] = (sid, now)

    def close(self) -> None:
        self.transport.close()


def random_seed() -> bytes:
    """Seeds for SecurityAccess: 4 bytes from the OS's generator."""
    return os.urandom(4)


class LiveServices:
    """What ``ecu-fdi run`` adds to the live loop: the NvM keeper and the UDS server.

    ``rebuild()`` builds the ECU afresh from the calibration and the NvM (an ECUReset);
    ``uds`` is ``auto``, ``kernel``, ``python`` or ``off``. Both parts are optional: without
    an NvM the ECU remembers nothing across runs; with ``uds="off"`` it answers nothing.
    """

    def __init__(
        self,
        rebuild: Callable[[], object],
        nvm=None,
        uds: str = "auto",
        interface: str = "virtual",
        channel: str = "vcan0",
        identity=None,
        seed: Callable[[], bytes] = random_seed,
    ) -> None:
        from ecu_fdi.core.dcm import Identity

        self.rebuild = rebuild
        self.nvm = nvm
        self.uds = uds
        self.interface, self.channel = interface, channel
        self.identity = identity or Identity()
        self.seed = seed
        self.keeper = None
        self.server: UdsServer | None = None

    @property
    def transport_kind(self) -> str:
        return self.server.transport.kind if self.server is not None else "off"

    def start(self, live, notifier: can.Notifier) -> None:
        from ecu_fdi.shell.memory import MemoryKeeper

        self._live = live
        if self.nvm is not None:
            self.keeper = MemoryKeeper(live.ecu, self.nvm)
        if self.uds != "off":
            transport = open_transport(self.uds, self.interface, self.channel, live.bus, notifier)
            self.server = UdsServer(Dcm(live.ecu, self.identity, self.seed), transport, self.keeper)

    def after_tick(self, live, out) -> None:
        if self.keeper is not None:
            self.keeper.after_tick(out)
        server = self.server
        if server is None:
            return
        server.after_tick(out)
        if server.reset_requested:
            server.reset_requested = False
            self._reset(live)

    def _reset(self, live) -> None:
        """ECUReset: let the answer leave, make the memory durable, rebuild, serve the new ECU."""
        self.server.transport.flush()  # the answer (51 01) leaves before the restart
        if self.keeper is not None:
            self.keeper.close()
        ecu = self.rebuild()
        if self.keeper is not None:
            from ecu_fdi.shell.memory import MemoryKeeper

            self.keeper = MemoryKeeper(ecu, self.nvm)
            self.server.keeper = self.keeper
        self.server.dcm.reset(ecu)
        live.replace(ecu)

    def stop(self) -> None:
        """A clean stop is the end of the operation cycle (pending, aging and healing move on),
        written with the rest; a SIGKILL or a pulled fuse leaves the cycle open, which ages
        nothing: the next start opens a new one either way."""
        if self.server is not None:
            self.server.close()
        if self.keeper is not None:
            self._live.ecu.core.diagnostics.dem.end_operation_cycle()
            self.keeper.close(end_of_cycle=True)
