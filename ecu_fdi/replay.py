"""Offline replay: the same core, driven by a trace's timestamps, as fast as it goes.

``replay(frames, ecu)`` feeds every frame to the receive path and runs the core's ticks on
the :class:`~ecu_fdi.ecu.FrameClock` schedule. The ECU's output frames are what it would
have sent; with the same trace and calibration they are identical bit for bit (nothing
here reads a clock or a random source).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace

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
    time_scale: float | None = None,
    monitor_residuals: bool = True,
) -> ReplayResult:
    """Run ``ecu`` over ``frames`` (in file order). Returns the output frames and the bench view.

    ``time_scale``: the trace was recorded on a bus running that many times slower than
    real time (``ecu-fdi run --time-scale X``, ``plant-sim run --time-scale X``); each
    timestamp t becomes ECU time ``(t - t_first) / time_scale``, the live shell's mapping
    (``ecu_fdi.live``), so the replay's times start at 0.

    ``monitor_residuals=False``: no :class:`ResidualMonitor` (``result.residuals`` is None),
    for callers that judge only the DTCs (campaigns); the ECU itself runs the same.
    """
    if time_scale is not None:
        if not time_scale > 0:
            raise ValueError(f"time_scale: expected a positive number, got {time_scale}")
        frames = _rescaled(frames, time_scale)
    clock = FrameClock(ecu.dt)
    res = ReplayResult(dtcs=DtcMonitor(ecu.db), residuals=ResidualMonitor(ecu.db) if monitor_residuals else None)
    on_frame = ecu.on_frame
    dtc_view = res.dtcs.on_frame
    res_view = res.residuals.on_frame if res.residuals is not None else None
    n = 0

    def run_tick(t: float) -> None:
        out = ecu.tick(t)
        res.ticks += 1
        for f in out.frames:
            dtc_view(f)
            if res_view is not None:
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


def _rescaled(frames: Iterable[Frame], scale: float) -> Iterator[Frame]:
    t0 = None
    for f in frames:
        if t0 is None:
            t0 = f.timestamp
        # the live shell's expression, so that the same stamps give the same floats
        yield replace(f, timestamp=(f.timestamp - t0) / scale)
