"""The whole diagnoser for one bus: receive path + fixed-step core, driven by a caller's clock.

:class:`Ecu` owns no bus and reads no clock. Its callers are

* offline replay (``ecu_fdi/replay.py``): tick times from the trace's timestamps;
* the in-process HIL runner (``ecu_fdi/hil.py``): tick times from simulated time;
* the live shell (``ecu_fdi/live.py``): tick times from a monotonic clock;
* the tests.

:class:`FrameClock` is the one rule for frame-timed operation, shared by replay and the
in-process HIL so that both give the same ticks for the same frames: ticks fall at
``t_first + (k + 1/2) dt`` (half a step after the first frame, so a burst of frames sampled
at the same instant never straddles a tick), and a tick at time T sees exactly the frames
with timestamp < T.
"""

from __future__ import annotations

from collections.abc import Iterator

from cantools.database.can import Database

from ecu_fdi.calibration import Calibration, load_calibration
from ecu_fdi.core import DiagnoserCore
from ecu_fdi.dbc import default_database
from ecu_fdi.rx import Receiver
from ecu_fdi.tick import TickOutput


class Ecu:
    """Receiver and core together; ``on_frame`` for every bus frame, ``tick`` at the fixed rate."""

    def __init__(self, cal: Calibration | None = None, db: Database | None = None) -> None:
        self.cal = cal if cal is not None else load_calibration()
        self.db = db if db is not None else default_database()
        self.receiver = Receiver(self.db, self.cal.rx)
        self.core = DiagnoserCore(self.cal, self.db)
        self.dt = self.cal.ecu.dt
        self.on_frame = self.receiver.on_frame

    def tick(self, t: float, overrun: bool = False, tx_failed: int = 0) -> TickOutput:
        """One core step at ``t``; the live shell passes its overrun flag and the number of
        frames it failed to send so far (both reported on the bus)."""
        return self.core.step(self.receiver.tick_input(t, overrun, tx_failed))


class FrameClock:
    """Tick times for frame-timed operation (see the module docstring)."""

    __slots__ = ("dt", "anchor", "k")

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.anchor: float | None = None
        self.k = 0

    def next_time(self) -> float:
        assert self.anchor is not None
        return self.anchor + (self.k + 0.5) * self.dt

    def due(self, t: float) -> Iterator[float]:
        """Tick times that must run before a frame stamped ``t`` is delivered."""
        if self.anchor is None:
            self.anchor = t
        while self.next_time() <= t:
            yield self.next_time()
            self.k += 1
