"""The live ECU: a thin shell that owns the bus, the clock and the rate (``docs/architecture.md#thin-shells``).

It runs the same :class:`~ecu_fdi.core.ecu.Ecu` as replay, on a fixed-rate loop with absolute
deadlines on a monotonic clock, and maps frame stamps to ECU time and ticks by the same
:class:`~ecu_fdi.core.ecu.FrameClock` rule. A python-can Notifier thread only queues received
frames, with their arrival time on that clock; the loop thread owns the ECU, so no lock
is needed. The bus is injected (tests hand it a virtual bus).

Frame time (``stamps``): ``"bus"``, the bus's own receive stamp (on SocketCAN the
kernel's, the one ``candump -L`` records, so a record of the bus replays into the same
inputs and frames), or ``"arrival"``, the time the Notifier took the frame, on the loop's
clock. A tick more than a period late is an overrun (reported; the core restarts its
filters; missed ticks are skipped), except that with bus stamps a stall of up to
``catch_up_ticks`` is caught up. The objects alive at the start are frozen out of the
garbage collector. SIGINT/SIGTERM end the loop; the bus belongs to the caller. The rules
and the reasons: ``docs/architecture.md#the-live-shell``.
"""

from __future__ import annotations

import collections
import gc
import signal
import threading
import time
from collections.abc import Callable, Sequence
from typing import Literal

import can

from ecu_fdi.contract.frame import Frame, to_message
from ecu_fdi.core.ecu import Ecu, FrameClock
from ecu_fdi.core.tick import TickOutput


class _Inbox(can.Listener):
    """Notifier-side listener: stamps and queues frames, nothing else."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.queue: collections.deque[tuple[float, can.Message]] = collections.deque()
        self.clock = clock
        self.error: Exception | None = None

    def on_message_received(self, msg: can.Message) -> None:
        self.queue.append((self.clock(), msg))

    def on_error(self, exc: Exception) -> None:  # a broken bus ends the run in the loop thread
        self.error = exc


class LiveEcu:
    """The fixed-rate loop around an :class:`Ecu` on a bus (see the module docstring).

    ``clock``/``sleep`` are the loop's monotonic clock, ``epoch`` the clock the bus stamps
    frames with (the kernel's: the system clock); all three are injected for the tests.
    """

    def __init__(
        self,
        bus: can.BusABC,
        ecu: Ecu,
        time_scale: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        stamps: Literal["arrival", "bus"] = "arrival",
        catch_up_ticks: int = 10,
        epoch: Callable[[], float] = time.time,
        services: Sequence[object] = (),
    ) -> None:
        """``services``: objects with ``start(live, notifier)``, ``after_tick(live, out)`` and
        ``stop()``, run in the loop thread (the NvM keeper and the UDS server,
        ``ecu_fdi.shell.uds.LiveServices``): ``after_tick`` runs after each tick's frames
        are sent, so nothing it does delays them."""
        if stamps not in ("arrival", "bus"):
            raise ValueError(f"stamps: expected 'arrival' or 'bus', got {stamps!r}")
        self.bus, self.ecu = bus, ecu
        self.stamps = stamps
        self.catch_up_ticks = catch_up_ticks
        self.stamp0: float | None = None
        self.time_scale = time_scale
        self.clock, self.sleep, self.epoch = clock, sleep, epoch
        self._stop = threading.Event()
        self.ticks = 0
        self.overruns = 0
        self.late_ticks = 0  # ticks run more than a period late but caught up (bus stamps)
        self.max_late_s = 0.0  # worst lateness of a tick start, in ECU seconds
        self.sent = 0
        self.send_errors = 0
        self.services = tuple(services)
        self.restarts = 0
        self._restarted = False  # the ECU was rebuilt (ECUReset): the next lateness is no overrun

    def stop(self, *_: object) -> None:
        self._stop.set()

    def replace(self, ecu: Ecu) -> None:
        """Serve ``ecu`` from the next tick (an ECUReset rebuilt it). The ticks missed while it
        was rebuilt are skipped, not reported as an overrun; frames queued meanwhile go to it."""
        self.ecu = ecu
        self.restarts += 1
        self._restarted = True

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

        Wall deadlines sit on the absolute grid ``origin + n * period`` (no drift); tick n
        is the :class:`FrameClock`'s tick n - 1, at ECU time ``(n - 1/2) dt``, and sees the
        frames whose ECU time is before that (so a tick runs half a period after its ECU
        time: the frames stamped just before it have had time to be read). A frame's ECU
        time is ``FrameClock.ecu_time`` of its stamp (``self.stamps``), with the origin's
        stamp as ECU time 0. With ``start_on_traffic`` the origin is the first frame,
        otherwise the start of the call.
        """
        # Everything allocated so far (modules, DBC, calibration, filters) lives for the
        # whole run: move it out of the collector's reach so that a full collection never
        # scans it mid-loop (~20 ms here, ~20x that under an emulator: whole missed ticks).
        # Before the Notifier starts, so that no frame waits through it (with traffic on the
        # bus, the first frame would be that old and the first tick late).
        gc.collect()
        gc.freeze()
        inbox = _Inbox(self.clock)
        notifier = can.Notifier(self.bus, [inbox], timeout=0.05)
        started = []
        try:
            for svc in self.services:
                svc.start(self, notifier)
                started.append(svc)
            origin, frame_clock = self._start(inbox, start_on_traffic)
            if origin is not None:
                self._loop(inbox, frame_clock, origin, duration_s, on_tick)
        finally:
            for svc in reversed(started):
                svc.stop()
            notifier.stop()

    def _start(self, inbox: _Inbox, start_on_traffic: bool) -> tuple[float | None, FrameClock]:
        """The origin of the wall grid (None if stopped before any traffic) and the frame clock."""
        bus_stamps = self.stamps == "bus"
        queue = inbox.queue
        if start_on_traffic:
            # Bench use: start the schedule with the first frame, so that an ECU started
            # before its sensors does not time them out while they boot.
            while not queue and not self._stop.is_set():
                self.sleep(0.001)
            if not queue:
                return None, FrameClock(self.ecu.dt, self.time_scale)
            origin, first = queue[0]
            stamp0 = first.timestamp if bus_stamps else origin
        else:
            origin = self.clock()
            stamp0 = self.epoch() if bus_stamps else origin
        self.stamp0 = stamp0
        return origin, FrameClock(self.ecu.dt, self.time_scale, origin=stamp0)

    def _loop(
        self,
        inbox: _Inbox,
        frame_clock: FrameClock,
        origin: float,
        duration_s: float | None,
        on_tick: Callable[[TickOutput], None] | None,
    ) -> None:
        period = self.ecu.dt * self.time_scale  # wall seconds per tick
        # with bus stamps a late tick still sees exactly its frames: catch up short stalls
        overrun_after = period * (1 + (self.catch_up_ticks if self.stamps == "bus" else 0))
        n = 1  # index of the next tick on the grid origin + n * period
        while not self._stop.is_set():
            deadline = origin + n * period
            now = self.clock()
            if now < deadline:
                self.sleep(deadline - now)
                now = self.clock()
            late = now - deadline
            overrun = late > overrun_after
            if self._restarted:  # the time an ECUReset took: skip it on the grid, it is no overrun
                self._restarted = False
                if late > period:
                    n += int(late // period)
                    deadline = origin + n * period
                    late = now - deadline
                overrun = False
            elif overrun:
                self.overruns += 1
                # Skip the missed ticks (stay on the grid) rather than burst to catch up.
                n += int(late // period)
                deadline = origin + n * period
            elif late > period:
                self.late_ticks += 1  # run late, back to back with the next ones: same inputs
            self.max_late_s = max(self.max_late_s, late / self.time_scale)
            frame_clock.k = n - 1
            t_ecu = frame_clock.next_time()  # ECU time of this tick, exact on the grid
            self._deliver(inbox, frame_clock, t_ecu, stale=deadline - 2.0 * period)
            out = self.ecu.tick(t_ecu, overrun=overrun, tx_failed=self.send_errors)
            self.ticks += 1
            self._send(out)
            for svc in self.services:
                svc.after_tick(self, out)
            if on_tick is not None:
                on_tick(out)
            if inbox.error is not None:
                raise inbox.error
            if duration_s is not None and n * self.ecu.dt >= duration_s - 0.5 * self.ecu.dt:
                break
            n += 1

    def _deliver(self, inbox: _Inbox, frame_clock: FrameClock, t_ecu: float, stale: float) -> None:
        """Hand the ECU the frames of ECU time before ``t_ecu``, in arrival order; a frame that
        arrived before ``stale`` goes in whatever its stamp says (a bus clock that runs fast
        must not hold frames back for ever)."""
        queue = inbox.queue
        bus_stamps = self.stamps == "bus"
        ecu_time = frame_clock.ecu_time
        on_frame = self.ecu.on_frame
        while queue:
            arrival, msg = queue[0]
            t_frame = ecu_time(msg.timestamp if bus_stamps else arrival)
            if t_frame >= t_ecu and arrival > stale:
                break
            queue.popleft()
            on_frame(
                Frame(
                    t_frame,
                    msg.arbitration_id,
                    bytes(msg.data),
                    msg.is_extended_id,
                    msg.is_remote_frame,
                    msg.is_error_frame,
                )
            )

    def _send(self, out: TickOutput) -> None:
        for f in out.frames:
            try:
                self.bus.send(to_message(f))
                self.sent += 1
            except can.CanError:
                # full TX queue (ENOBUFS): the frame is lost; counted, reported in
                # FDI_BusStats, and the next cycle's frames are tried again
                self.send_errors += 1
