"""``ecu-fdi monitor``: a live terminal view of a CAN bus, from what the diagnoser says on it.

Two parts (``docs/architecture.md``, "The monitor"):

* :class:`MonitorState`, the pure model: :meth:`~MonitorState.on_frame` for every frame of
  the bus, :meth:`~MonitorState.render` for the view at a given time (a ``rich``
  renderable). No I/O, no clock, no thread: the caller says what time it is, in the clock
  of the frames' stamps (or of the ``at=`` it passed with each frame).
* two thin loops around it: :func:`watch_bus` reads a python-can bus and redraws with
  ``rich.live.Live`` (``ecu-fdi monitor``), and :class:`PacedView` is the view of a run in
  this process, held to the wall clock (``fdi-hil --monitor``).

It reads only the bus: the ECU's frames (FDI_Status, FDI_DTC, FDI_Residual, FDI_BusStats,
FDI_LearnStatus, FDI_Load, FDI_LoadInertia) decoded with the DBC, plus the DTC table
(:mod:`ecu_fdi.core.dtc`) for the texts of the codes. Every frame counts towards its id's
rate over a sliding window. A frame whose id the DBC does not have counts as unknown. A
frame of a DBC id that is not a classic frame of the DBC's length, or does not decode,
counts as undecodable. Frames of E2E-protected messages are checked as a receiver checks
them (:func:`ecu_fdi.contract.e2e.check`): a CRC failure is counted and the frame is not
used, and alive-counter repeats and jumps are counted (the frame is still used: its CRC
holds). The ECU's own receive counts come from its FDI_BusStats.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
from cantools.database import DecodeError
from cantools.database.can import Database, Message
from rich.console import Console, ConsoleOptions, Group, RenderableType, RenderResult
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from ecu_fdi.contract.dbc import cycle_time_s
from ecu_fdi.contract.e2e import COUNTER_MODULO, E2EStatus, check, counter_of, e2e_spec
from ecu_fdi.contract.errors import BusError, ContractError, FdiError
from ecu_fdi.contract.frame import Frame, from_message
from ecu_fdi.contract.names import COMPONENTS, RESIDUALS, SENSOR_NODES
from ecu_fdi.contract.uds import (
    CONFIRMED_DTC,
    PENDING_DTC,
    TEST_FAILED,
    TEST_FAILED_SINCE_LAST_CLEAR,
    TEST_FAILED_THIS_OPERATION_CYCLE,
    WARNING_INDICATOR_REQUESTED,
    status_text,
)
from ecu_fdi.core.dtc import DtcError, by_code, dtc_to_str

#: Status bits that make a DTC worth a row: it failed at some point since the clear.
_SHOWN_BITS = (
    TEST_FAILED
    | TEST_FAILED_THIS_OPERATION_CYCLE
    | PENDING_DTC
    | CONFIRMED_DTC
    | TEST_FAILED_SINCE_LAST_CLEAR
    | WARNING_INDICATOR_REQUESTED
)
#: Cells of the residual bar per threshold: the bar spans 0 .. 2 x the threshold.
_BAR_HALF = 6


@dataclass(slots=True)
class IdStats:
    """What the bus showed of one DBC id."""

    name: str
    cycle_s: float | None
    frames: int = 0
    recent: deque = field(default_factory=deque)  # times of the frames in the window
    last_t: float | None = None
    crc: int = 0  # E2E CRC failures (frame not used)
    counter: int = 0  # alive counter repeated or out of sequence
    lost: int = 0  # frames missing by the alive counter (jumps within the allowed delta)
    bad: int = 0  # not a classic frame of the DBC length, or content that does not decode
    last_counter: int | None = None


@dataclass(slots=True)
class ResidualView:
    t: float
    value: float
    threshold: float
    stat: float
    alarm: bool
    not_completed: bool


@dataclass(slots=True)
class DtcView:
    dtc: int
    status: int
    est_change: float | None  # None: "not available" (the identification has not settled)
    candidates: tuple[str, ...]
    since: float  # time of the last status change
    last_t: float


class MonitorState:
    """The pure model of the view: frames in, a rich renderable out.

    ``window_s``: the sliding window of the frame rates. ``source``: what the header names
    (``socketcan:vcan0``). Times on the screen are the frames' times minus ``t0``.
    """

    def __init__(self, db: Database, *, window_s: float = 1.0, source: str = "", t0: float = 0.0) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s: expected a positive number, got {window_s}")
        self.db = db
        self.window_s = window_s
        self.source = source
        self.t0 = t0
        self._msgs: dict[int, Message] = {m.frame_id: m for m in db.messages if not m.is_extended_frame}
        self._specs = {fid: e2e_spec(db, m) for fid, m in self._msgs.items()}
        handlers = {
            "FDI_Status": self._on_status,
            "FDI_DTC": self._on_dtc,
            "FDI_Residual": self._on_residual,
            "FDI_BusStats": self._on_busstats,
            "FDI_LearnStatus": self._on_learn,
            "FDI_Load": self._on_load,
            "FDI_LoadInertia": self._on_inertia,
        }
        self._handlers: dict[int, Callable[[float, dict], None]] = {}
        for name, handler in handlers.items():
            try:
                msg = db.get_message_by_name(name)
            except KeyError:
                raise ContractError(f"DBC: expected the ECU's message {name}, it has none") from None
            self._handlers[msg.frame_id] = handler
        self._choices = {
            (m, s): {
                int(raw): str(text)
                for raw, text in (db.get_message_by_name(m).get_signal_by_name(s).choices or {}).items()
            }
            for m, s in (
                ("FDI_Status", "EcuState"),
                ("FDI_LearnStatus", "LS_State"),
                ("FDI_LearnStatus", "LS_Baseline"),
                ("FDI_Load", "LoadState"),
            )
        }
        est = db.get_message_by_name("FDI_DTC").get_signal_by_name("DTC_EstChange")
        na = [raw for raw, text in (est.choices or {}).items() if str(text) == "n/a"]
        self._est_na = na[0] * est.scale + est.offset if na else None
        self._est_lsb = abs(est.scale)
        res = db.get_message_by_name("FDI_Residual")
        values = {j: res.get_signal_by_name(f"Res{j}_Value") for j in range(1, len(RESIDUALS) + 1)}
        self._res_units = {j: sig.unit or "" for j, sig in values.items()}
        #: decimals of each residual: those of its DBC resolution (1e-4 m/s, 0.5 N)
        self._res_digits = {j: max(0, -math.floor(math.log10(abs(sig.scale)))) for j, sig in values.items()}
        # what the bus showed
        self.frames = 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self._recent: deque = deque()
        self.ids: dict[int, IdStats] = {}
        self.unknown: Counter = Counter()  # (id, extended) -> frames
        self._unknown_recent: deque = deque()
        self.remote = 0
        self.error_frames = 0
        # what the ECU said
        self.residuals: dict[int, ResidualView] = {}
        self.status: dict | None = None
        self.status_t: float | None = None
        self.dtcs: dict[int, DtcView] = {}
        self.busstats: dict | None = None
        self.learn: dict | None = None
        self.load: dict | None = None
        self.inertia: dict | None = None

    # -- frames in ---------------------------------------------------------------------

    def on_frame(self, frame: Frame, at: float | None = None) -> None:
        """Take one frame of the bus; ``at`` is its time if not its own stamp (arrival time)."""
        t = frame.timestamp if at is None else at
        self.frames += 1
        if self.t_first is None:
            self.t_first = t
        self.t_last = t if self.t_last is None else max(self.t_last, t)
        self._slide(self._recent, t)
        if frame.is_error_frame:
            self.error_frames += 1
            return
        if frame.is_remote_frame:
            self.remote += 1
            return
        fid = frame.arbitration_id
        msg = None if frame.is_extended_id else self._msgs.get(fid)
        if msg is None:
            self.unknown[(fid, frame.is_extended_id)] += 1
            self._slide(self._unknown_recent, t)
            return
        st = self.ids.get(fid)
        if st is None:
            st = self.ids[fid] = IdStats(msg.name, cycle_time_s(msg))
        st.frames += 1
        st.last_t = t
        self._slide(st.recent, t)
        data = frame.data
        if frame.is_fd or len(data) != msg.length:
            st.bad += 1
            return
        spec = self._specs[fid]
        if spec is not None:
            e2e = check(spec, data, st.last_counter)
            if e2e is E2EStatus.ERROR:
                st.crc += 1
                return
            if e2e is E2EStatus.REPEATED or e2e is E2EStatus.WRONG_SEQUENCE:
                st.counter += 1
            elif e2e is E2EStatus.OK_SOME_LOST:
                st.lost += (counter_of(data) - st.last_counter) % COUNTER_MODULO - 1
            st.last_counter = counter_of(data)
        handler = self._handlers.get(fid)
        if handler is None:
            return
        try:
            sig = msg.decode(data, decode_choices=False)
        except DecodeError:
            st.bad += 1
            return
        handler(t, sig)

    def _slide(self, times: deque, t: float) -> None:
        times.append(t)
        lo = t - self.window_s
        while times and times[0] <= lo:
            times.popleft()

    def _on_residual(self, t: float, sig: dict) -> None:
        j = int(sig["ResIndex"])
        self.residuals[j] = ResidualView(
            t,
            float(sig[f"Res{j}_Value"]),
            float(sig[f"Res{j}_Threshold"]),
            float(sig["Res_TestStat"]),
            bool(sig["Res_Alarm"]),
            bool(sig["Res_NotCompleted"]),
        )

    def _on_status(self, t: float, sig: dict) -> None:
        self.status, self.status_t = sig, t

    def _on_dtc(self, t: float, sig: dict) -> None:
        dtc, status = int(sig["DTC"]), int(sig["DTC_Status"])
        est = float(sig["DTC_EstChange"])
        if self._est_na is not None and abs(est - self._est_na) < self._est_lsb / 2:
            est = None
        mask = int(sig["DTC_Candidates"])
        cands = tuple(name for i, name in enumerate(COMPONENTS) if mask >> i & 1)
        old = self.dtcs.get(dtc)
        since = old.since if old is not None and old.status == status else t
        self.dtcs[dtc] = DtcView(dtc, status, est, cands, since, t)

    def _on_busstats(self, t: float, sig: dict) -> None:
        self.busstats = sig

    def _on_learn(self, t: float, sig: dict) -> None:
        self.learn = sig

    def _on_load(self, t: float, sig: dict) -> None:
        self.load = sig

    def _on_inertia(self, t: float, sig: dict) -> None:
        self.inertia = sig

    # -- counts ------------------------------------------------------------------------

    def rate(self, times: deque, now: float) -> float | None:
        """Frames per second among ``times`` over the window ending at ``now`` (None before
        any time has passed since the first frame)."""
        if self.t_first is None:
            return None
        span = min(self.window_s, now - self.t_first)
        if not span > 0:
            return None
        lo = now - self.window_s
        return sum(1 for t in times if lo < t <= now) / span

    @property
    def decode_errors(self) -> int:
        return sum(st.bad for st in self.ids.values())

    @property
    def crc_errors(self) -> int:
        return sum(st.crc for st in self.ids.values())

    @property
    def counter_errors(self) -> int:
        return sum(st.counter for st in self.ids.values())

    @property
    def lost(self) -> int:
        return sum(st.lost for st in self.ids.values())

    # -- the view ----------------------------------------------------------------------

    def render(self, now: float) -> RenderableType:
        """The view at time ``now`` (the clock of the frames)."""
        left = Group(self._residual_panel(), self._status_panel(now), self._dtc_panel(), self._learn_panel())
        right = Group(self._bus_panel(now), self._ecu_rx_panel())
        return _Screen(self._header(now), left, right)

    def _t(self, t: float) -> str:
        return f"{t - self.t0:.3f} s"

    def _header(self, now: float) -> Text:
        head = Text()
        head.append("ecu-fdi monitor", style="bold")
        if self.source:
            head.append(f"  {self.source}")
        head.append(f"  t {self._t(now)}")
        if self.frames == 0:
            head.append("  waiting for frames...", style="yellow")
        else:
            rate = self.rate(self._recent, now)
            head.append(f"  {self.frames} frames")
            if rate is not None:
                head.append(f" ({rate:,.0f}/s over {self.window_s:g} s)")
        return head

    def _residual_panel(self) -> Panel:
        table = Table(box=None, pad_edge=False, expand=True)
        for name, justify in (
            ("res", "left"),
            ("value", "right"),
            ("threshold", "right"),
            ("unit", "left"),
            ("|r|/thr", "right"),
            ("", "left"),
            ("stat", "right"),
            ("completed", "left"),
            ("alarm", "left"),
        ):
            table.add_column(name, justify=justify, no_wrap=True)
        for j, name in enumerate(RESIDUALS, start=1):
            r = self.residuals.get(j)
            unit = self._res_units[j]
            if r is None:
                table.add_row(name, "-", "-", unit, "-", Text("no frame yet", style="dim"), "-", "-", "-")
                continue
            digits = self._res_digits[j]
            ratio = abs(r.value) / r.threshold if r.threshold > 0 else None
            test = Text("no", style="yellow") if r.not_completed else Text("yes", style="green")
            if r.not_completed:
                alarm = Text("-", style="dim")
            else:
                alarm = Text("ALARM", style="bold red") if r.alarm else Text("ok", style="green")
            table.add_row(
                name,
                f"{r.value:+.{digits}f}",
                f"{r.threshold:.{digits}f}",
                unit,
                "-" if ratio is None else f"{ratio:.2f}",
                _bar(ratio),
                f"{r.stat:.1f}",
                test,
                alarm,
            )
        return Panel(
            table,
            title="residuals (FDI_Residual)",
            title_align="left",
            subtitle="alarm: the windowed test (stat > 1), not |r|/thr",
            subtitle_align="left",
        )

    def _status_panel(self, now: float) -> Panel:
        grid = Table.grid(padding=(0, 1))
        grid.add_column(style="bold", no_wrap=True)
        grid.add_column()
        s = self.status
        if s is None:
            grid.add_row("state", Text("no FDI_Status yet", style="yellow"))
            return Panel(grid, title="ECU (FDI_Status)", title_align="left")
        raw = int(s["EcuState"])
        state = self._choices[("FDI_Status", "EcuState")].get(raw, f"state {raw}")
        style = {"RUN": "bold green", "INIT": "yellow"}.get(state, "bold red")
        line = Text(state, style=style)
        line.append(f"  last frame {now - self.status_t:.2f} s ago", style="dim")
        grid.add_row("state", line)
        faults = [c for c in COMPONENTS if s[f"Fault_{c}"]]
        grid.add_row("faults", _names(faults, "none", "bold red"))
        n = len(RESIDUALS)
        alarms = [RESIDUALS[j] for j in range(n) if s[f"ResAlarm_{j + 1}"]]
        grid.add_row("alarms", _names(alarms, "none", "bold red"))
        pending = [RESIDUALS[j] for j in range(n) if s[f"ResNotCompleted_{j + 1}"]]
        grid.add_row("not completed", _names(pending, "none (every test completed)", "yellow"))
        lost = [node for node in SENSOR_NODES if s.get(f"CommLost_{node}")]
        grid.add_row("comm lost", _names(lost, "none", "bold red"))
        grid.add_row("counts", f"overruns {int(s['OverrunCount'])}  active DTCs {int(s['ActiveDtcCount'])}")
        return Panel(grid, title="ECU (FDI_Status)", title_align="left")

    def _dtc_panel(self) -> Panel:
        shown = [d for d in self.dtcs.values() if d.status & _SHOWN_BITS]
        shown.sort(key=lambda d: (not d.status & TEST_FAILED, d.dtc))
        lines: list[Text] = []
        for d in shown:
            failed = bool(d.status & TEST_FAILED)
            line = Text(dtc_to_str(d.dtc), style="bold red" if failed else "bold")
            line.append(f"  0x{d.status:02X}  ")
            line.append(status_text(d.status), style="red" if failed else "")
            if d.candidates:
                line.append(f"  {'/'.join(d.candidates)}")
                line.append("  est n/a" if d.est_change is None else f"  est {d.est_change * 100:+.1f} %")
            line.append(f"  since {self._t(d.since)}", style="dim")
            lines.append(line)
            try:
                text = by_code(d.dtc).text
            except DtcError:
                text = "(not in the DTC table)"
            lines.append(Text(f"    {text}", style="italic", overflow="ellipsis", no_wrap=True))
        others = len(self.dtcs) - len(shown)
        if not shown:
            lines.append(
                Text("no DTC failed" if self.dtcs else "no FDI_DTC yet", style="green" if self.dtcs else "dim")
            )
        if others:
            lines.append(Text(f"{others} more reported: passed or not yet tested", style="dim"))
        return Panel(Group(*lines), title="DTCs (FDI_DTC)", title_align="left")

    def _learn_panel(self) -> Panel:
        grid = Table.grid(padding=(0, 1))
        grid.add_column(style="bold", no_wrap=True)
        grid.add_column()
        ls = self.learn
        if ls is None:
            grid.add_row("learning", Text("no FDI_LearnStatus yet", style="dim"))
        else:
            state = self._choices[("FDI_LearnStatus", "LS_State")].get(int(ls["LS_State"]), str(ls["LS_State"]))
            base = self._choices[("FDI_LearnStatus", "LS_Baseline")].get(int(ls["LS_Baseline"]), str(ls["LS_Baseline"]))
            grid.add_row("learning", f"{state}  baseline {base}")
            for names in (COMPONENTS[:4], (*COMPONENTS[4:], "Body")):
                row = Text()
                for name in names:
                    p = float(ls[f"LS_Progress_{name}"])
                    row.append(f"{name} ")
                    row.append(f"{p:3.0f} %", style="green" if p >= 100 else "")
                    row.append("  ")
                grid.add_row("progress" if names[0] == COMPONENTS[0] else "", row)
        ld = self.load
        if ld is None:
            grid.add_row("load", Text("no FDI_Load yet", style="dim"))
        else:
            state = self._choices[("FDI_Load", "LoadState")].get(int(ld["LoadState"]), str(ld["LoadState"]))
            if state == "ESTIMATED":
                grid.add_row(
                    "load",
                    f"{state}  mass {float(ld['LoadMass']):.1f} +- {float(ld['LoadMassSigma']):.1f} kg  CoG shift "
                    f"x {float(ld['LoadCogX']) * 1e3:+.0f} mm, y {float(ld['LoadCogY']) * 1e3:+.0f} mm",
                )
                if self.inertia is not None:
                    i = self.inertia
                    grid.add_row(
                        "inertia",
                        "  ".join(f"{k} {float(i['Load' + k]):.1f}" for k in ("Ixx", "Iyy", "Izz")) + " kg m2",
                    )
            else:
                grid.add_row("load", state)
        return Panel(grid, title="learning and load (FDI_LearnStatus, FDI_Load)", title_align="left")

    def _bus_panel(self, now: float) -> Panel:
        table = Table(box=None, pad_edge=False, expand=True)
        for name, justify in (
            ("id", "left"),
            ("message", "left"),
            ("frames", "right"),
            ("/s", "right"),
            ("cycle", "right"),
            ("crc", "right"),
            ("cnt", "right"),
            ("lost", "right"),
            ("bad", "right"),
        ):
            table.add_column(name, justify=justify, no_wrap=True)
        for fid in sorted(self.ids):
            st = self.ids[fid]
            rate = self.rate(st.recent, now)
            table.add_row(
                f"0x{fid:03X}",
                st.name,
                str(st.frames),
                "-" if rate is None else f"{rate:.1f}",
                "event" if st.cycle_s is None else f"{st.cycle_s * 1e3:g} ms",
                _count(st.crc),
                _count(st.counter),
                _count(st.lost),
                _count(st.bad),
            )
        if self.unknown:
            rate = self.rate(self._unknown_recent, now)
            table.add_row(
                "",
                f"unknown ids ({len(self.unknown)})",
                str(sum(self.unknown.values())),
                "-" if rate is None else f"{rate:.1f}",
                "",
                "",
                "",
                "",
                "",
                style="yellow",
            )
        lines: list[RenderableType] = [table]
        if not self.ids and not self.unknown:
            lines.append(Text("no frames yet", style="dim"))
        rej = Text("rejected: ")
        rej.append(f"crc {self.crc_errors}, counter {self.counter_errors}, lost {self.lost} (alive-counter jumps), ")
        rej.append(f"undecodable {self.decode_errors}")
        lines.append(rej)
        unknown = Text(f"unknown ids: {sum(self.unknown.values())} frames")
        if self.unknown:
            top = ", ".join(f"0x{fid:X}{'x' if ext else ''} x{n}" for (fid, ext), n in self.unknown.most_common(4))
            unknown.append(f" ({top}{', ...' if len(self.unknown) > 4 else ''})")
        unknown.append(f"; remote {self.remote}, error frames {self.error_frames}")
        lines.append(unknown)
        return Panel(
            Group(*lines),
            title=f"bus (rates over {self.window_s:g} s; crc/cnt/lost: E2E as a receiver checks it)",
            title_align="left",
        )

    def _ecu_rx_panel(self) -> Panel:
        b = self.busstats
        if b is None:
            body = Text("no FDI_BusStats yet", style="dim")
        else:
            body = Text(
                f"unknown {int(b['RxUnknown'])}  not consumed {int(b['RxNotConsumed'])}  rejected "
                f"{int(b['RxRejected'])}  tx failed {int(b['TxFailed'])}"
            )
        return Panel(body, title="the ECU's receive counts since power-up (FDI_BusStats)", title_align="left")


class _Screen:
    """The header above two columns (side by side where the terminal is wide enough)."""

    WIDE = 140

    def __init__(self, header: Text, left: RenderableType, right: RenderableType) -> None:
        self.header, self.left, self.right = header, left, right

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        yield self.header
        if options.max_width >= self.WIDE:
            grid = Table.grid(expand=True, padding=(0, 1))
            grid.add_column(ratio=9)
            grid.add_column(ratio=8)
            grid.add_row(self.left, self.right)
            yield grid
        else:
            yield self.left
            yield self.right


def _bar(ratio: float | None) -> Text:
    """|r|/threshold as a bar over 0..2: the threshold is the mark in the middle."""
    if ratio is None:
        return Text("")
    cells = min(int(ratio * _BAR_HALF), 2 * _BAR_HALF)
    below = min(cells, _BAR_HALF)
    above = cells - below
    bar = Text()
    bar.append("#" * below, style="green")
    bar.append("." * (_BAR_HALF - below), style="dim")
    bar.append("|", style="bold")
    bar.append("#" * above, style="bold red")
    bar.append("." * (_BAR_HALF - above), style="dim")
    return bar


def _names(names: list[str], none: str, style: str) -> Text:
    return Text(" ".join(names), style=style) if names else Text(none, style="green" if none.startswith("none") else "")


def _count(n: int) -> Text:
    return Text(str(n), style="bold red" if n else "dim")


# -- the loops -----------------------------------------------------------------------------

_WATCH_HINT = "Ctrl-C ends the monitor"


def _end_line(console: Console) -> None:
    """End the last line of the view: rich does on a terminal, not on a file or a pipe (where
    Live prints the view once, at its end)."""
    if not console.is_terminal:
        console.line()


def _footed(view: RenderableType, hint: str) -> RenderableType:
    """The view with a short last line: the terminal echoes ^C after it, and the redraw at
    the end must find the cursor on the view's last line (after a full-width line the echo
    would wrap, scroll, and leave the view's first line doubled above it)."""
    return Group(view, Text(hint, style="dim"))


def watch_bus(
    bus: can.BusABC,
    state: MonitorState,
    *,
    refresh_hz: float = 4.0,
    duration_s: float | None = None,
    console: Console | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """Read ``bus`` into ``state`` and redraw its view ``refresh_hz`` times a second, until
    SIGINT or SIGTERM (handled in the main thread: the loop ends, nothing is raised) or
    ``duration_s`` seconds. Frames are timed by their arrival here, in seconds from the
    start, whatever clock the interface stamps them with. The caller opens and shuts down
    the bus. Returns the number of frames read."""
    if not refresh_hz > 0:
        raise ValueError(f"refresh_hz: expected a positive number, got {refresh_hz}")
    stop = threading.Event()
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handlers[sig] = signal.signal(sig, lambda *_: stop.set())
    period = 1.0 / refresh_hz
    start = clock()
    end = None if duration_s is None else start + duration_s
    n = 0
    try:
        with Live(
            _footed(state.render(0.0), _WATCH_HINT),
            console=console,
            auto_refresh=False,
            redirect_stdout=False,
            redirect_stderr=False,
        ) as live:
            next_draw = start + period
            while not stop.is_set():
                now = clock()
                if end is not None and now >= end:
                    break
                msg = bus.recv(max(0.0, min(next_draw, end if end is not None else next_draw) - now))
                while msg is not None:
                    n += 1
                    state.on_frame(from_message(msg), at=clock() - start)
                    if clock() >= next_draw:
                        break
                    msg = bus.recv(0)
                now = clock()
                if now >= next_draw:
                    live.update(_footed(state.render(now - start), _WATCH_HINT), refresh=True)
                    next_draw = max(next_draw + period, now)
            live.update(state.render(clock() - start), refresh=True)  # ended: no hint any more
        _end_line(live.console)
    except can.CanError as exc:
        raise BusError(f"reading {state.source or 'the bus'}: {exc}") from None
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
    return n


def run_monitor(args) -> int:
    """``ecu-fdi monitor``: open the bus, watch it until Ctrl-C or ``--duration``, say what was read."""
    from ecu_fdi.contract.bus import open_bus
    from ecu_fdi.contract.dbc import default_database, load_database

    for name, value in (("--refresh-hz", args.refresh_hz), ("--window", args.window), ("--duration", args.duration)):
        if value is not None and not value > 0:
            raise FdiError(f"{name}: expected a positive number, got {value}")
    db = load_database(args.dbc) if args.dbc else default_database()
    state = MonitorState(db, window_s=args.window, source=f"{args.interface}:{args.channel}")
    bus = open_bus(args.interface, args.channel)
    started = time.monotonic()
    try:
        n = watch_bus(bus, state, refresh_hz=args.refresh_hz, duration_s=args.duration)
    finally:
        bus.shutdown()
    print(
        f"ecu-fdi monitor: {n} frames in {time.monotonic() - started:.1f} s on {args.interface}:{args.channel}; "
        f"unknown ids {sum(state.unknown.values())}, undecodable {state.decode_errors}, crc {state.crc_errors}, "
        f"counter {state.counter_errors}, lost {state.lost}",
        file=sys.stderr,
    )
    return 0


class PacedView:
    """The monitor's view of a run in this process (``fdi-hil --monitor``).

    ``on_frame`` takes every frame of the run's bus, stamped in the run's own (simulated)
    time; ``at(t)``, called as the run reaches time t, holds the run to the wall clock,
    ``time_scale`` times slower than real time, and redraws ``refresh_hz`` times a second.
    The rates and times on the screen are in the run's time. A context manager: the view
    shows from ``__enter__`` and its last state stays on the terminal after ``__exit__``.
    """

    def __init__(
        self,
        db: Database,
        *,
        time_scale: float = 1.0,
        refresh_hz: float = 4.0,
        source: str = "",
        console: Console | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not time_scale > 0 or not refresh_hz > 0:
            raise ValueError(f"time_scale, refresh_hz: expected positive numbers, got {time_scale}, {refresh_hz}")
        self.state = MonitorState(db, source=source)
        self.scale = time_scale
        self.period = 1.0 / refresh_hz
        self._clock, self._sleep = clock, sleep
        self.t = 0.0
        self._live = Live(
            self._view(), console=console, auto_refresh=False, redirect_stdout=False, redirect_stderr=False
        )
        self._origin: float | None = None  # wall time of run time 0
        self._next = 0.0

    def __enter__(self) -> PacedView:
        self._live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._live.update(self.state.render(self.t))  # the last view, without the hint: Live.stop draws it
        self._live.__exit__(*exc)
        _end_line(self._live.console)

    def on_frame(self, frame: Frame) -> None:
        self.state.on_frame(frame)

    def _view(self) -> RenderableType:
        return _footed(self.state.render(self.t), "Ctrl-C stops the run")

    def at(self, t: float) -> None:
        now = self._clock()
        if self._origin is None:
            self._origin = now - t * self.scale
            self._next = now
        ahead = self._origin + t * self.scale - now
        if ahead > 0.001:
            self._sleep(ahead)
            now += ahead
        self.t = t
        if now >= self._next:
            self._live.update(self._view(), refresh=True)
            self._next = now + self.period
