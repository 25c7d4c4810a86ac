"""The live ECU: a thin shell that owns the bus, the clock and the rate (STYLE point 2).

It runs the same :class:`~ecu_fdi.ecu.Ecu` as replay, on a fixed-rate loop with absolute
deadlines on a monotonic clock. A python-can Notifier thread only queues received
frames, stamped with their arrival time on that clock; the loop thread owns the ECU, so
no lock is needed. The bus is injected (tests hand it a virtual bus).

Overruns: a tick that starts more than one period after its deadline counts as an
overrun, is reported to the core (status frame, overrun DTC) and the schedule is
re-anchored instead of bursting to catch up.

Garbage collection: the objects that exist when the loop starts are frozen
(``gc.freeze``), so the collector's passes during the run only look at what the loop
allocates. An overrun that happens anyway restarts the core's filters (``DiagnoserCore``).

Shutdown: SIGINT/SIGTERM (or ``stop()``) end the loop; the Notifier is stopped before the
bus is shut down.
"""

from __future__ import annotations

import collections
import gc
import signal
import threading
import time
from collections.abc import Callable

import can

from ecu_fdi.ecu import Ecu
from ecu_fdi.frame import Frame, to_message
from ecu_fdi.tick import TickOutput


class _Inbox(can.Listener):
    """Notifier-side listener: stamps and queues frames, nothing else."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.queue: collections.deque[tuple[float, can.Message]] = collections.deque()
        self.clock = clock

    def on_message_received(self, msg: can.Message) -> None:
        self.queue.append((self.clock(), msg))

    def on_error(self, exc: Exception) -> None:  # a broken bus ends the run in the loop thread
        self.error = exc


class LiveEcu:
    def __init__(
        self,
        bus: can.BusABC,
        ecu: Ecu,
        time_scale: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.bus, self.ecu = bus, ecu
        self.time_scale = time_scale
        self.clock, self.sleep = clock, sleep
        self._stop = threading.Event()
        self.ticks = 0
        self.overruns = 0
        self.sent = 0
        self.send_errors = 0

    def stop(self, *_: object) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGINT, self.stop)
        signal.signal(signal.SIGTERM, self.stop)

    def run(
        self,
        duration_s: float | None = None,
        on_tick: Callable[[TickOutput], None] | None = None,
        start_on_traffic: bool = False,
    ) -> None:
        """Run until stopped or until ``duration_s`` of ECU time has passed.

        Deadlines sit on the absolute grid ``origin + n * period`` (no drift). ECU time is
        ``(wall - origin) / time_scale``, for ticks and frame arrivals alike. With
        ``start_on_traffic`` the origin is the arrival of the first frame.
        """
        inbox = _Inbox(self.clock)
        notifier = can.Notifier(self.bus, [inbox], timeout=0.05)
        period = self.ecu.dt * self.time_scale  # wall seconds per tick
        scale = self.time_scale
        try:
            if start_on_traffic:
                # Bench use: start the schedule with the first frame, so that an ECU started
                # before its sensors does not time them out while they boot.
                while not inbox.queue and not self._stop.is_set():
                    self.sleep(0.001)
            # Everything allocated so far (modules, DBC, calibration, filters) lives for the
            # whole run: move it out of the collector's reach so that a full collection never
            # scans it mid-loop (~20 ms here, ~20x that under an emulator: whole missed ticks).
            gc.collect()
            gc.freeze()
            origin = self.clock()
            n = 1  # index of the next tick on the grid origin + n * period
            while not self._stop.is_set():
                deadline = origin + n * period
                now = self.clock()
                if now < deadline:
                    self.sleep(deadline - now)
                    now = self.clock()
                overrun = now - deadline > period
                if overrun:
                    self.overruns += 1
                    # Skip the missed ticks (stay on the grid) rather than burst to catch up.
                    n += int((now - deadline) // period)
                t_ecu = n * self.ecu.dt  # ECU time of this tick, exact on the grid
                while inbox.queue:
                    arrival, msg = inbox.queue.popleft()
                    self.ecu.on_frame(
                        Frame((arrival - origin) / scale, msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame)
                    )
                out = self.ecu.tick(t_ecu, overrun=overrun)
                self.ticks += 1
                for f in out.frames:
                    try:
                        self.bus.send(to_message(f))
                        self.sent += 1
                    except can.CanError:
                        self.send_errors += 1  # full TX queue: the frame is lost, the ECU goes on
                if on_tick is not None:
                    on_tick(out)
                if getattr(inbox, "error", None) is not None:
                    raise inbox.error
                if duration_s is not None and t_ecu >= duration_s - 0.5 * self.ecu.dt:
                    break
                n += 1
        finally:
            notifier.stop()
            self.bus.shutdown()
