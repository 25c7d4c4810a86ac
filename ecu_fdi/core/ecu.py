"""The whole diagnoser for one bus: receive path + fixed-step core, and the one tick rule.

:class:`Ecu` owns no bus and reads no clock: ``on_frame`` for every bus frame, ``tick`` at
the fixed rate. :class:`FrameClock` is the rule that maps frame stamps to ECU time and
ECU time to ticks, the same for every shell:

* a frame stamped ``s`` has ECU time ``(s - s0) / scale``, with ``s0`` the first frame's
  stamp (or the shell's origin) and ``scale`` the slow-down of a recording;
* ticks fall at ``anchor + (k + 1/2) dt`` (half a step after the first frame, so that a
  burst of frames sampled at one instant never straddles a tick), and the tick at ECU time
  T sees exactly the frames with ECU time < T.

:class:`FrameTicker` is that rule driving an :class:`Ecu` from frames alone: offline
replay (``ecu_fdi.shell.replay``), the in-process bench (``plant_sim.bench``) and the tests
run it; the live shell (``ecu_fdi.shell.live``) runs the same rule from a monotonic clock.

Time that jumps (``docs/architecture.md``, "Time"): a frame more than ``max_gap_s``
after the next tick is not ticked towards. The ECU treats the gap as power off and on:
its operation cycle ends, its receive path restarts (communication lost, then regained
frame by frame), its filters restart, and ticks resume half a step after that frame.
Replay time is so bounded by the trace's content, not by its stamps. A frame stamped more
than ``MAX_BACKSTEP_S`` before the latest one is a :class:`TimeError`; a smaller step back
is the reordering of a capture taken on several CPUs (candump on vcan0 in the emulated
kernel: up to 4 ms of bus time) and the frame is delivered in file order with its own
stamp, as the live ECU takes a frame that arrives behind a later-stamped one.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

from cantools.database.can import Database

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.errors import TraceError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.core.calibration import Calibration, load_calibration
from ecu_fdi.core.diagnoser import DiagnoserCore
from ecu_fdi.core.learnctl import BaselineControl
from ecu_fdi.core.rx import Receiver
from ecu_fdi.core.tick import TickOutput

#: A silence longer than this (ECU seconds) is a power cycle, not ticked through. Longer than
#: any stall a bus or a logger shows (the live ECU catches up 50 ms), shorter than a restart.
MAX_GAP_S = 5.0
#: A frame may be stamped this much (ECU seconds) before the latest one: capture reordering.
MAX_BACKSTEP_S = 0.02


class TimeError(TraceError):
    """A frame stamped before the frame that came before it."""


class Ecu:
    """Receiver and core together; ``on_frame`` for every bus frame, ``tick`` at the fixed rate."""

    def __init__(
        self, cal: Calibration | None = None, db: Database | None = None, control: BaselineControl | None = None
    ) -> None:
        """``control``: the learned baseline's start-up state, as the shell resolved it from
        non-volatile memory (``ecu_fdi.shell.startup``); default: the calibration's values."""
        self.cal = cal if cal is not None else load_calibration()
        self.db = db if db is not None else default_database()
        self.receiver = Receiver(self.db, self.cal.rx, sensor_sigma=self.cal.sensors.sigma)
        self.core = DiagnoserCore(self.cal, self.db, control)
        self.dt = self.cal.ecu.dt
        self.on_frame = self.receiver.on_frame

    def tick(self, t: float, overrun: bool = False, tx_failed: int = 0) -> TickOutput:
        """One core step at ``t``; the live shell passes its overrun flag and the number of
        frames it failed to send so far (both reported on the bus)."""
        return self.core.step(self.receiver.tick_input(t, overrun, tx_failed))

    def power_cycle(self) -> None:
        """Power off and on: the operation cycle ends, receive path and filters restart.

        The Dem keeps its memory (the status changes of the cycle's end and start go out
        with the next tick); frame counts keep counting.
        """
        self.receiver.power_cycle()
        self.core.power_cycle()


class FrameClock:
    """Frame stamps to ECU time, and the tick times between frames (see the module docstring)."""

    __slots__ = ("dt", "scale", "origin", "anchor", "k")

    def __init__(self, dt: float, scale: float = 1.0, origin: float | None = None) -> None:
        if not scale > 0:
            raise ValueError(f"time scale: expected a positive number, got {scale}")
        self.dt = dt
        self.scale = scale
        self.origin = origin  # stamp of ECU time 0 (None: the first frame's)
        self.anchor = 0.0  # ECU time of the schedule's start (moves at a power cycle)
        self.k = 0

    def ecu_time(self, stamp: float) -> float:
        """ECU time of a frame stamped ``stamp`` (the first one stamped sets the origin)."""
        if self.origin is None:
            self.origin = stamp
        # the one expression for every shell, so that the same stamps give the same floats
        return (stamp - self.origin) / self.scale

    def next_time(self) -> float:
        return self.anchor + (self.k + 0.5) * self.dt

    def due(self, t: float) -> Iterator[float]:
        """Tick times that must run before a frame of ECU time ``t`` is delivered."""
        while self.next_time() <= t:
            yield self.next_time()
            self.k += 1

    def restart(self, t: float) -> None:
        """Start the schedule afresh at ECU time ``t`` (first tick half a step later)."""
        self.anchor = t
        self.k = 0


class FrameTicker:
    """An :class:`Ecu` driven by frames alone, on the :class:`FrameClock` rule.

    ``feed(frame)`` returns the outputs of the ticks due before the frame, then hands the
    frame (stamped in ECU time) to the receive path; ``finish()`` runs one last tick so
    that the final frames are seen. ``power_cycles`` lists the gaps treated as power
    cycles, as (ECU time before, ECU time after).
    """

    def __init__(self, ecu: Ecu, time_scale: float = 1.0, max_gap_s: float = MAX_GAP_S) -> None:
        self.ecu = ecu
        self.clock = FrameClock(ecu.dt, time_scale)
        self.max_gap_s = max_gap_s
        self.frames_in = 0
        self.ticks = 0
        self.t_last_frame: float | None = None
        self.power_cycles: list[tuple[float, float]] = []

    def feed(self, frame: Frame) -> list[TickOutput]:
        clock = self.clock
        t = clock.ecu_time(frame.timestamp)
        last = self.t_last_frame
        if last is not None and t < last:
            if last - t <= MAX_BACKSTEP_S:  # reordered in the capture: deliver it now, no tick
                self.frames_in += 1
                self.ecu.on_frame(frame if frame.timestamp == t else replace(frame, timestamp=t))
                return []
            raise TimeError(
                f"time runs backwards: a frame stamped {frame.timestamp:.6f} after one at "
                f"{last * clock.scale + clock.origin:.6f}"
            )
        outs: list[TickOutput] = []
        if t - clock.next_time() > self.max_gap_s:
            # the tick before the gap, so that the frames before it are seen, then power off and on
            outs.append(self._tick(clock.next_time()))
            self.power_cycles.append((last if last is not None else 0.0, t))
            self.ecu.power_cycle()
            clock.restart(t)
        for tt in clock.due(t):
            outs.append(self._tick(tt))
        self.t_last_frame = t
        self.frames_in += 1
        self.ecu.on_frame(frame if frame.timestamp == t else replace(frame, timestamp=t))
        return outs

    def finish(self) -> TickOutput | None:
        """One last tick after the last frame (None if no frame came)."""
        if self.frames_in == 0:
            return None
        out = self._tick(self.clock.next_time())
        self.clock.k += 1
        return out

    def _tick(self, t: float) -> TickOutput:
        self.ticks += 1
        return self.ecu.tick(t)
