"""Offline replay: the same core, driven by a trace's timestamps, as fast as it goes.

``replay(frames, ecu)`` runs :class:`~ecu_fdi.core.ecu.FrameTicker` over the frames: the
ticks due before each frame, then the frame, on the rule every shell shares
(``ecu_fdi.core.ecu``). ECU time starts at 0 at the first frame, so every time in the
result is relative to the trace's start. The ECU's output frames are what it would have
sent; with the same trace and calibration they are identical bit for bit (nothing here
reads a clock or a random source).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from ecu_fdi.contract.frame import Frame
from ecu_fdi.core.ecu import MAX_GAP_S, Ecu, FrameTicker
from ecu_fdi.core.tick import TickOutput
from ecu_fdi.shell.verdict import DtcMonitor, ResidualMonitor


@dataclass
class ReplayResult:
    frames_in: int = 0
    ticks: int = 0
    t_first: float | None = None  # ECU time of the first tick's schedule (0: the first frame)
    t_last: float | None = None  # ECU time of the last tick
    out_frames: list[Frame] = field(default_factory=list)
    dtcs: DtcMonitor | None = None
    residuals: ResidualMonitor | None = None
    power_cycles: list[tuple[float, float]] = field(default_factory=list)  # gaps: (ECU time before, after)


def replay(
    frames: Iterable[Frame],
    ecu: Ecu,
    on_tick: Callable[[TickOutput], None] | None = None,
    keep_frames: bool = True,
    progress: Callable[[int], None] | None = None,
    time_scale: float | None = None,
    monitor_residuals: bool = True,
    max_gap_s: float = MAX_GAP_S,
) -> ReplayResult:
    """Run ``ecu`` over ``frames`` (in file order). Returns the output frames and the bench view.

    ``time_scale``: the trace was recorded on a bus running that many times slower than
    real time (``ecu-fdi run --time-scale X``, ``plant-sim run --time-scale X``); a stamp t
    becomes ECU time ``(t - t_first) / time_scale``, the live shell's mapping.

    ``monitor_residuals=False``: no :class:`ResidualMonitor` (``result.residuals`` is None),
    for callers that judge only the DTCs (campaigns); the ECU itself runs the same.

    Raises :class:`~ecu_fdi.core.ecu.TimeError` on a frame stamped before its predecessor.
    """
    if time_scale is not None and not time_scale > 0:
        raise ValueError(f"time_scale: expected a positive number, got {time_scale}")
    ticker = FrameTicker(ecu, 1.0 if time_scale is None else time_scale, max_gap_s)
    res = ReplayResult(dtcs=DtcMonitor(ecu.db), residuals=ResidualMonitor(ecu.db) if monitor_residuals else None)
    dtc_view = res.dtcs.on_frame
    res_view = res.residuals.on_frame if res.residuals is not None else None
    out_frames = res.out_frames

    def take(out: TickOutput) -> None:
        for f in out.frames:
            dtc_view(f)
            if res_view is not None:
                res_view(f)
        if keep_frames:
            out_frames.extend(out.frames)
        if on_tick is not None:
            on_tick(out)

    feed = ticker.feed
    n = 0
    for frame in frames:
        for out in feed(frame):
            take(out)
        n += 1
        if progress is not None and n % 4096 == 0:
            progress(4096)
    last = ticker.finish()  # one last tick so that the final frames are seen
    if last is not None:
        take(last)
        res.t_first = 0.0
        res.t_last = last.t
    if progress is not None:
        progress(n % 4096)
    res.frames_in = n
    res.ticks = ticker.ticks
    res.power_cycles = ticker.power_cycles
    return res
