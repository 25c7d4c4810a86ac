"""The live ECU shell (``ecu_fdi.shell.live.LiveEcu``) on python-can virtual buses, on a fake clock.

The shell's clock and sleep are injected: :class:`FakeClock` is a monotonic clock that
only moves when the shell sleeps or when a test says a tick took time, so every
assertion is about the schedule the shell computes, never about wall-clock timing. The
python-can Notifier thread is real (it is what the shell owns and must stop); where a
test needs frames delivered before a deadline, the fake sleep waits until the Notifier
has handed them over (:class:`WatchedBus`), with a generous real timeout that only
guards against a hang.

The last tests run ``ecu-fdi run`` as a subprocess and stop it with SIGTERM/SIGINT or
``--duration``: it must exit 0, cleanly, with its summary and no traceback.
"""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import bus_faults as bf
import can
import pytest
from can.interfaces.virtual import VirtualBus

from ecu_fdi.contract.dbc import ECU_NODE, default_database, is_diagnostic
from ecu_fdi.contract.frame import Frame, from_message, to_message
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dtc import OVERRUN
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.shell.live import LiveEcu
from ecu_fdi.shell.verdict import DtcMonitor

BIN = Path(sys.executable).parent
ECU_FDI = BIN / "ecu-fdi"
DB = default_database()
CAL = load_calibration()
DT = CAL.ecu.dt
STATUS = DB.get_message_by_name("FDI_Status")
CONSUMED = frozenset(
    m.frame_id
    for m in DB.messages
    if any(ECU_NODE in s.receivers for s in m.signals) and ECU_NODE not in m.senders and not is_diagnostic(DB, m)
)
_channels = itertools.count()


@pytest.fixture(scope="module", autouse=True)
def _kalman_design_once():
    with bf.kalman_design_cached():
        yield


def channel() -> str:
    """A virtual channel of its own per test (virtual buses of one name share frames)."""
    return f"rb-live-{next(_channels)}"


def vbus(ch: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=ch, ignore_config=True, preserve_timestamps=True)


class FakeClock:
    """A monotonic clock that advances only through :meth:`sleep` and :meth:`work`."""

    def __init__(self, t0: float = 12345.678) -> None:
        self.t0 = self.t = t0
        self.sleeps: list[tuple[float, float]] = []  # (time at call, requested duration)
        self.before_sleep = None  # hook(now, duration) run before the time moves

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        assert seconds > 0.0, f"the shell asked to sleep {seconds} s"
        self.sleeps.append((self.t, seconds))
        if self.before_sleep is not None:
            self.before_sleep(self.t, seconds)
        self.t += seconds

    def work(self, seconds: float) -> None:
        self.t += seconds


class WatchedBus(VirtualBus):
    """A virtual bus that records how the shell treats it.

    ``dispatched``: messages the Notifier has handed to its listeners (a message returned
    by ``recv`` has been dispatched once the Notifier thread calls ``recv`` again).
    ``notifier_threads_at_shutdown``: Notifier threads still alive when ``shutdown`` ran.
    """

    def __init__(self, ch: str) -> None:
        super().__init__(channel=ch, preserve_timestamps=True)
        self.returned = 0
        self.dispatched = 0
        self.cond = threading.Condition()
        self.notifier_threads_at_shutdown: list[str] | None = None
        self.shutdown_calls = 0

    def recv(self, timeout: float | None = None):
        with self.cond:
            self.dispatched = self.returned
            self.cond.notify_all()
        msg = super().recv(timeout)
        if msg is not None:
            with self.cond:
                self.returned += 1
        return msg

    def wait_dispatched(self, n: int, guard_s: float = 10.0) -> None:
        with self.cond:
            ok = self.cond.wait_for(lambda: self.dispatched >= n, timeout=guard_s)
        assert ok, f"the Notifier handed over {self.dispatched} of {n} frames (hang guard)"

    def shutdown(self) -> None:
        if self.notifier_threads_at_shutdown is None:
            self.notifier_threads_at_shutdown = [
                t.name for t in threading.enumerate() if t.name.startswith("Notifier") and t.is_alive()
            ]
        self.shutdown_calls += 1
        super().shutdown()


def drain(bus: can.BusABC) -> list[Frame]:
    out = []
    while (msg := bus.recv(0)) is not None:
        out.append(from_message(msg))
    return out


def make_live(ch: str, time_scale: float = 1.0) -> tuple[LiveEcu, WatchedBus, FakeClock]:
    clock = FakeClock()
    bus = WatchedBus(ch)
    return LiveEcu(bus, Ecu(), time_scale=time_scale, clock=clock, sleep=clock.sleep), bus, clock


# ------------------------------------------------------------------------------ the schedule
@pytest.mark.parametrize("time_scale", [1.0, 2.5])
def test_ticks_run_at_the_fixed_rate_on_absolute_deadlines(time_scale):
    """Each tick takes 0..2.2 ms of (fake) time; the next one still starts on the grid
    origin + k * period: the shell sleeps to absolute deadlines, so work never drifts it."""
    live, bus, clock = make_live(channel(), time_scale)
    period = DT * time_scale
    starts, ecu_t = [], []

    def on_tick(out):
        starts.append(clock.t - clock.t0)
        ecu_t.append(out.t)
        clock.work(1.1e-3 * (len(starts) % 3) * time_scale)  # this tick's computing time

    live.run(duration_s=0.5, on_tick=on_tick)
    n = round(0.5 / DT)
    assert live.ticks == len(ecu_t) == n, (
        f"run(duration_s=0.5) at {1 / DT:g} Hz ran {live.ticks} ticks, the last at ECU time {ecu_t[-1]!r}"
    )
    assert live.overruns == 0
    # ECU time on the 5 ms grid, half a step behind the wall deadline (FrameClock's phase)
    assert ecu_t == pytest.approx([(k - 0.5) * DT for k in range(1, n + 1)], abs=1e-9)
    assert starts == pytest.approx([k * period for k in range(1, n + 1)], abs=1e-9)  # wall time on its grid
    # each sleep is what is left of the period after the previous tick's work
    assert len(clock.sleeps) == n
    for k, (_, slept) in enumerate(clock.sleeps[1:], start=1):
        assert slept == pytest.approx(period - 1.1e-3 * (k % 3) * time_scale, abs=1e-9)
    assert bus.shutdown_calls == 0  # the caller's bus, left open


def test_a_stalled_tick_counts_one_overrun_reported_on_the_bus():
    """Tick 20 stalls for 3.5 periods: one overrun, no burst of catch-up ticks, the grid
    kept; FDI_Status counts it and the overrun DTC (U3000-48) fails, then heals after the
    calibrated pass time."""
    ch = channel()
    observer = vbus(ch)
    try:
        live, bus, clock = make_live(ch)
        starts, ecu_t = [], []

        def on_tick(out):
            starts.append(clock.t - clock.t0)
            ecu_t.append(out.t)
            if len(starts) == 20:
                clock.work(3.5 * DT)  # the stall

        duration = 1.5
        live.run(duration_s=duration, on_tick=on_tick)
        frames = drain(observer)
    finally:
        observer.shutdown()
    assert live.overruns == 1
    # ECU times on the grid, strictly increasing, the missed deadlines skipped (no burst)
    grid = [round(t / DT + 0.5) for t in ecu_t]
    assert ecu_t == pytest.approx([(k - 0.5) * DT for k in grid], abs=1e-9)
    assert all(b > a for a, b in zip(grid, grid[1:]))
    assert grid[:20] == list(range(1, 21))
    assert len(starts) == len(set(starts))  # never two ticks at the same instant
    eps = 1e-9  # float rounding of the clock arithmetic
    after = [s for s in starts if s > 20 * DT + eps]
    assert sum(1 for s in after if s < 24 * DT - eps) == 1  # one late tick, then back on the grid
    on_grid = [s for s in after if s >= 24 * DT - eps]
    assert on_grid == pytest.approx([k * DT for k in range(24, 24 + len(on_grid))], abs=eps)

    status = [(f.timestamp, STATUS.decode(f.data)) for f in frames if f.arbitration_id == STATUS.frame_id]
    stall_t = 20 * DT
    assert status and all(sig["OverrunCount"] == 0 for t, sig in status if t <= stall_t)
    later = [sig["OverrunCount"] for t, sig in status if t > stall_t + 0.03]
    assert later and all(c == 1 for c in later)

    mon = DtcMonitor(DB)
    for f in frames:
        mon.on_frame(f)
    ovr = [e for e in mon.other_dtcs() if e["dtc"] == OVERRUN.code]
    assert len(ovr) == 1, mon.other_dtcs()
    assert stall_t < ovr[0]["detected_s"] <= stall_t + 5 * DT
    assert ovr[0]["cleared_s"] is not None
    assert ovr[0]["cleared_s"] - ovr[0]["detected_s"] == pytest.approx(CAL.dem.ecu_pass_s, abs=2 * DT)


def test_a_full_tx_queue_loses_frames_but_not_ticks_and_the_count_reaches_the_bus():
    """ENOBUFS: on SocketCAN a full TX queue makes send() raise CanOperationError at once
    (python-can 4.6). While it lasts (ticks 40..99 here) every frame is lost; the loop keeps
    its rate, counts each failure and sends afresh on the next cycle. FDI_BusStats carries
    the count once frames get through again."""
    errno_enobufs = 105

    class FullTxBus(WatchedBus):
        def __init__(self, ch: str) -> None:
            super().__init__(ch)
            self.full = False
            self.refused = 0

        def send(self, msg, timeout=None):
            if self.full:
                self.refused += 1
                raise can.CanOperationError("Failed to transmit: No buffer space available", error_code=errno_enobufs)
            super().send(msg, timeout)

    ch = channel()
    observer = vbus(ch)
    clock = FakeClock()
    bus = FullTxBus(ch)
    live = LiveEcu(bus, Ecu(), clock=clock, sleep=clock.sleep)
    seen_ticks = []

    def on_tick(out):
        seen_ticks.append(out.t)
        bus.full = 40 <= len(seen_ticks) < 100  # the queue is full for the sends of these ticks

    try:
        live.run(duration_s=1.0, on_tick=on_tick)
        frames = drain(observer)
    finally:
        observer.shutdown()
    assert live.ticks == len(seen_ticks) == round(1.0 / DT) and live.overruns == 0
    assert live.send_errors == bus.refused > 60  # at least one frame per tick (FDI_Residual)
    stats_msg = DB.get_message_by_name("FDI_BusStats")
    stats = [(f.timestamp, stats_msg.decode(f.data)) for f in frames if f.arbitration_id == stats_msg.frame_id]
    before = [sig["TxFailed"] for t, sig in stats if t < 40 * DT]
    after = [sig["TxFailed"] for t, sig in stats if t > 101 * DT]
    assert before and all(v == 0 for v in before)
    assert after and all(v == min(bus.refused, 255) for v in after)
    # nothing was sent in the full window, and the protection counters simply go on
    assert not [f for f in frames if 40.5 * DT < f.timestamp < 99.5 * DT]


# ------------------------------------------------------------------------------ stopping
def test_stop_from_on_tick_ends_the_loop_after_that_tick():
    live, bus, clock = make_live(channel())

    def on_tick(out):
        if live.ticks == 10:
            live.stop(signal.SIGTERM, None)  # the signal handler's signature

    live.run(on_tick=on_tick)  # no duration: only stop() ends it
    assert live.ticks == 10
    assert bus.shutdown_calls == 0  # the caller's bus, left open


def test_stop_from_another_thread_ends_an_endless_run():
    live, bus, clock = make_live(channel())
    running = threading.Event()

    def on_tick(out):
        if live.ticks == 50:
            running.set()

    def stopper():
        running.wait(30)
        live.stop()

    th = threading.Thread(target=stopper)
    th.start()
    live.run(on_tick=on_tick)
    th.join(30)
    assert not th.is_alive()
    assert live.ticks >= 50


def test_the_notifier_stops_with_the_loop_and_the_callers_bus_stays_open():
    before = set(threading.enumerate())
    live, bus, clock = make_live(channel())
    live.run(duration_s=0.1)
    assert bus.shutdown_calls == 0  # the bus is the caller's: LiveEcu leaves it open
    assert can.Notifier.find_instances(bus) == ()
    bus.send(can.Message(arbitration_id=0x123, data=b"", is_extended_id=False))  # still usable
    bus.shutdown()
    assert bus.notifier_threads_at_shutdown == []  # the Notifier thread had ended before the owner's shutdown()
    assert set(threading.enumerate()) == before


def test_an_exception_in_the_loop_still_stops_the_notifier_then_the_bus():
    before = set(threading.enumerate())
    live, bus, clock = make_live(channel())

    def on_tick(out):
        if live.ticks == 5:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        live.run(on_tick=on_tick)
    assert bus.shutdown_calls == 0 and can.Notifier.find_instances(bus) == ()  # the caller's bus, left open
    assert set(threading.enumerate()) == before


# ------------------------------------------------------------------------------ frames in, frames out
def test_live_ecu_receives_a_plant_stream_and_stays_quiet():
    """2 s of the healthy plant fed to the live shell as time passes: every sensor frame is
    received (stamped on the shell's clock), no DTC, and the ECU's frames reach the bus."""
    ch = channel()
    plant = [
        f for f in bf.plant_stream(bf.FILES / "rb_nominal.toml") if f.timestamp < 2.0
    ]  # the tick at 2.0 s is the last
    sender, observer = vbus(ch), vbus(ch)
    try:
        live, bus, clock = make_live(ch)
        pending = list(plant)
        sent = [0]

        def before_sleep(now: float, seconds: float) -> None:
            # the plant's frames due up to the end of this sleep go out now, and are handed to
            # the shell before its clock moves on (so they arrive on time, deterministically)
            t_end = now + seconds - clock.t0
            while pending and pending[0].timestamp < t_end:
                sender.send(to_message(pending.pop(0)))
                sent[0] += 1
            bus.wait_dispatched(sent[0])

        clock.before_sleep = before_sleep
        live.run(duration_s=2.0)
        seen = drain(observer)
    finally:
        sender.shutdown()
        observer.shutdown()
    report = live.ecu.receiver.report()
    assert report["received"] == sum(1 for f in plant if f.arbitration_id in CONSUMED)
    assert all(v == 0 for v in report["rejected"].values())
    mon = DtcMonitor(DB)
    for f in seen:
        mon.on_frame(f)
    assert mon.timeline == [] or all(not r.status & 0x01 for r in mon.timeline)
    assert live.sent > 0 and live.send_errors == 0
    ecu_frames = [f for f in seen if f.arbitration_id == STATUS.frame_id]
    assert len(ecu_frames) == pytest.approx(2.0 / (STATUS.cycle_time / 1000.0), abs=1)


@pytest.mark.parametrize("stall_periods", [None, 3.5])
def test_bus_stamps_time_the_frames_and_the_live_run_equals_the_replay_bit_for_bit(stall_periods):
    """stamps='bus': a frame's ECU time comes from msg.timestamp (the kernel's on SocketCAN),
    not from when the loop got it. The first frame reaches the shell late (0.7 period), so
    the grid starts late and later frames arrive before the tick that is theirs by stamp:
    the shell must hold them back. A tick at ECU time T sees exactly the frames stamped
    before T (FrameClock's rule), so ``replay(time_scale=...)`` of the same stamped frames,
    what ``ecu-fdi replay --time-scale`` does with a candump record, sends the very same
    frames at the very same times. With a stall of 3.5 periods at tick 100 the missed
    ticks are caught up late (not an overrun: their inputs are known by stamp), and the
    output is still the replay's."""
    import random

    from ecu_fdi.shell.replay import replay

    ch = channel()
    scale = 2.5
    period = DT * scale
    plant = [f for f in bf.plant_stream(bf.FILES / "rb_nominal.toml") if f.timestamp < 1.5]
    epoch0 = 1_765_000_000.123456  # the bus's clock (epoch), unrelated to the loop's clock
    rng = random.Random(7)
    clock = FakeClock()
    # wall arrival on the loop's clock: stamp time plus a latency of 0..0.3 period, 0.7 for the first
    arrivals = [
        clock.t0 + f.timestamp * scale + (0.7 if k == 0 else rng.uniform(0.0, 0.3)) * period
        for k, f in enumerate(plant)
    ]
    stamped = [Frame(epoch0 + f.timestamp * scale, f.arbitration_id, f.data) for f in plant]
    sender = vbus(ch)
    bus = WatchedBus(ch)
    live = LiveEcu(bus, Ecu(), time_scale=scale, clock=clock, sleep=clock.sleep, stamps="bus")
    delivered: list[tuple[int, float]] = []  # (index of the tick it went into, ECU time)
    tick_no = [1]
    on_frame = live.ecu.on_frame
    live.ecu.on_frame = lambda fr: (delivered.append((tick_no[0], fr.timestamp)), on_frame(fr))[1]
    sent = [0]

    def before_sleep(now: float, seconds: float) -> None:
        # the frames that arrive during this sleep are handed over before the clock moves on;
        # while the shell waits for traffic (1 ms sleeps) the first one goes at once
        while sent[0] < len(stamped) and (arrivals[sent[0]] < now + seconds or sent[0] == 0):
            f = stamped[sent[0]]
            sender.send(
                can.Message(timestamp=f.timestamp, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
            )
            sent[0] += 1
            if sent[0] == 1:
                clock.t = arrivals[0]  # the first frame's late arrival is the origin
        bus.wait_dispatched(sent[0])

    live_out: list[Frame] = []

    def on_tick(out):
        live_out.extend(out.frames)
        tick_no[0] += 1
        if stall_periods is not None and tick_no[0] == 100:
            clock.work(stall_periods * period)  # this tick took that long
            # what arrived meanwhile is in the kernel's buffer, and the Notifier queues it
            while sent[0] < len(stamped) and arrivals[sent[0]] < clock.t:
                f = stamped[sent[0]]
                sender.send(
                    can.Message(
                        timestamp=f.timestamp, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False
                    )
                )
                sent[0] += 1
            bus.wait_dispatched(sent[0])

    clock.before_sleep = before_sleep
    try:
        live.run(duration_s=1.4, on_tick=on_tick, start_on_traffic=True)
    finally:
        sender.shutdown()
    assert live.overruns == 0
    assert live.late_ticks == (2 if stall_periods else 0)  # 2.5 and 1.5 periods late; the third 0.5
    assert live.ticks == round(1.4 / DT)  # none skipped
    assert live.stamp0 == stamped[0].timestamp
    n_ticks = live.ticks
    # FrameClock's rule: the tick with ECU time T = (n - 1/2) dt sees the frames stamped in [T - dt, T)
    for n, t in delivered:
        assert (n - 1.5) * DT - 1e-9 <= t < (n - 0.5) * DT, (n, t)
    # ... and the rule was exercised: some frames had arrived a whole period before their tick
    origin = arrivals[0]
    # (frames are delivered in the order sent: the k-th delivered is plant[k])
    held = sum(1 for k, (n, _) in enumerate(delivered) if arrivals[k] < origin + (n - 1) * period)
    assert held > 100, f"only {held} frames were held back by their stamp"

    res = replay(stamped, Ecu(), time_scale=scale)
    replayed = [f for f in res.out_frames if f.timestamp < (n_ticks - 0.5) * DT + 1e-9]
    assert len(live_out) == len(replayed) > 0
    assert [(f.timestamp, f.arbitration_id, f.data) for f in live_out] == [
        (f.timestamp, f.arbitration_id, f.data) for f in replayed
    ]


def test_arrival_stamps_ignore_the_bus_timestamp():
    """stamps='arrival' (the default): a frame whose msg.timestamp is far off (another
    clock) is timed by when the shell got it, so it reaches the next tick."""
    ch = channel()
    sender = vbus(ch)
    live, bus, clock = make_live(ch)
    got: list[float] = []
    on_frame = live.ecu.on_frame
    live.ecu.on_frame = lambda fr: (got.append(fr.timestamp), on_frame(fr))[1]
    done = [False]

    def before_sleep(now: float, seconds: float) -> None:
        if not done[0] and now - clock.t0 > 10 * DT:
            f = bf.plant_stream(bf.FILES / "rb_nominal.toml")[0]
            sender.send(
                can.Message(timestamp=123.0, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
            )
            done[0] = True
            bus.wait_dispatched(1)

    clock.before_sleep = before_sleep
    try:
        live.run(duration_s=0.2)
    finally:
        sender.shutdown()
    assert len(got) == 1
    assert 10 * DT < got[0] < 12 * DT  # the loop's clock, relative to the start; not 123 s


# ------------------------------------------------------------------------------ the command
def _start(ch: str, *extra: str, report: Path | None = None) -> subprocess.Popen:
    args = [str(ECU_FDI), "run", "--interface", "virtual", "--channel", ch, *extra]
    if report is not None:
        args += ["--report", str(report)]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_ecu_fdi_run_stops_cleanly_on_a_signal(tmp_path, sig):
    report = tmp_path / "run.json"
    proc = _start("rb-live-sub", report=report)
    try:
        line = proc.stderr.readline()
        assert "running" in line, line + proc.stderr.read()
        time.sleep(0.3)  # let it tick a little (nothing below depends on how much)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert "ticks" in err  # the summary
    rep = json.loads(report.read_text())
    assert {"detections", "frames", "ticks", "overruns"} <= set(rep)
    assert rep["detections"] == []


def test_ecu_fdi_run_with_a_duration_exits_by_itself(tmp_path):
    report = tmp_path / "run.json"
    proc = _start("rb-live-dur", "--duration", "0.2", report=report)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    rep = json.loads(report.read_text())
    # 0.2 s of ECU time at 200 Hz; overruns on a loaded machine skip ticks, never add any.
    # (+1: the exact count on a real clock is the fake-clock test's business, see its notes)
    assert 1 <= rep["ticks"] <= round(0.2 / DT) + 1
