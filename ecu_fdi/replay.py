"""Offline replay: the same core, driven by a trace's timestamps, as fast as it goes.

``replay(frames, ecu)`` feeds every frame to the receive path and runs the core's ticks on
the :class:`~ecu_fdi.ecu.FrameClock` schedule. The ECU's output frames are what it would
have sent; with the same trace and calibration they are identical bit for bit (nothing
here reads a clock or a random source).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from ecu_fdi.ecu import Ecu, FrameClock
from ecu_fdi.frame import Frame
from ecu_fdi.tick import TickOutput
from ecu_fdi.verdict import DtcMonitor, ResidualMonitor


@dataclass
class ReplayResult:
    frames_in: int = 0
    ticks: int = 0
    t_first: float | None = None
    t_last: float | None = None
    out_frames: list[Frame] = field(default_factory=list)
    dtcs: DtcMonitor | None = None
    residuals: ResidualMonitor | None = None


def replay(
    frames: Iterable[Frame],
    ecu: Ecu,
    on_tick: Callable[[TickOutput], None] | None = None,
    keep_frames: bool = True,
    progress: Callable[[int], None] | None = None,
) -> ReplayResult:
    """Run ``ecu`` over ``frames`` (in file order). Returns the output frames and the bench view."""
    clock = FrameClock(ecu.dt)
    res = ReplayResult(dtcs=DtcMonitor(ecu.db), residuals=ResidualMonitor(ecu.db))
    on_frame = ecu.on_frame
    dtc_view, res_view = res.dtcs.on_frame, res.residuals.on_frame
    n = 0

    def run_tick(t: float) -> None:
        out = ecu.tick(t)
        res.ticks += 1
        for f in out.frames:
            dtc_view(f)
            res_view(f)
        if keep_frames:
            res.out_frames.extend(out.frames)
        if on_tick is not None:
            on_tick(out)

    for frame in frames:
        for t in clock.due(frame.timestamp):
            run_tick(t)
        on_frame(frame)
        n += 1
        if progress is not None and n % 4096 == 0:
            progress(4096)
    if n:
        # One last tick so that the final frames are seen.
        run_tick(clock.next_time())
        res.t_first = clock.anchor
        res.t_last = clock.next_time()
    if progress is not None:
        progress(n % 4096)
    res.frames_in = n
    return res
