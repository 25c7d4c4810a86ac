"""``ecu-fdi monitor`` and ``fdi-hil --monitor``: the live view of a bus (``ecu_fdi/shell/monitor.py``).

The model is fed real frames: the ECU's, from replaying the stored plant log of
``scenarios/single/bs2.toml`` (a Bs2 +5 % fault from 3 s to 10 s), and that log's own
sensor frames; odd frames are made with the project's encoders and then broken. The
rendered text is what is asserted (values, codes, bits, counts), never how long
anything took. The last two run ``fdi-hil --monitor`` and ``ecu-fdi monitor`` in tmux,
read the screen as a person would, and stop them with Ctrl-C.
"""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections import Counter
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest
from rich.console import Console

from ecu_fdi.contract.bus import open_bus
from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import Protector, e2e_spec
from ecu_fdi.contract.frame import Frame, to_message
from ecu_fdi.contract.logio import read_trace
from ecu_fdi.contract.uds import status_text
from ecu_fdi.core.dtc import by_code
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.shell import cli
from ecu_fdi.shell.monitor import MonitorState, PacedView, watch_bus
from ecu_fdi.shell.replay import replay

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
TRACE = ROOT / "tests" / "golden" / "inputs" / "bs2.log.gz"
DB = default_database()


def _id(name: str) -> int:
    return DB.get_message_by_name(name).frame_id


@pytest.fixture(scope="module")
def bus_frames():
    """(the plant's frames, the ECU's frames), both in ECU time (0 at the trace's first frame)."""
    plant = list(read_trace(TRACE))
    t0 = plant[0].timestamp
    plant = [replace(f, timestamp=f.timestamp - t0) for f in plant]
    ecu = replay(iter(plant), Ecu(), monitor_residuals=False).out_frames
    return plant, ecu


def _text(renderable, width: int = 160) -> str:
    console = Console(record=True, width=width, file=io.StringIO(), color_system=None)
    console.print(renderable)
    return console.export_text()


def _fed(frames, until: float | None = None) -> MonitorState:
    state = MonitorState(DB, source="test")
    for f in frames:
        if until is None or f.timestamp < until:
            state.on_frame(f)
    return state


def _cells(text: str, first: str) -> list[str]:
    """The words of the one line (in a panel) that starts with ``first``."""
    rows = [ln.strip("│ ").split() for ln in text.splitlines()]
    hits = [r for r in rows if r and r[0] == first]
    assert len(hits) == 1, f"expected one line starting with {first!r}, got {len(hits)}:\n{text}"
    return hits[0]


def _line(text: str, *words: str) -> str:
    """The one line of ``text`` that holds every word (in order)."""
    hits = [ln for ln in text.splitlines() if all(w in ln for w in words)]
    assert len(hits) == 1, f"expected one line with {words}, got {len(hits)}:\n{text}"
    line = hits[0]
    pos = [line.index(w) for w in words]
    assert pos == sorted(pos), f"{words} out of order in {line!r}"
    return line


def test_each_residual_shows_its_value_against_its_threshold_and_its_test(bus_frames):
    _, ecu = bus_frames
    now = 5.0  # Bs2 confirmed, its residuals alarming
    state = _fed(ecu, until=now)
    res_msg = DB.get_message_by_name("FDI_Residual")
    last = {}
    for f in ecu:
        if f.timestamp < now and f.arbitration_id == res_msg.frame_id:
            sig = res_msg.decode(f.data, decode_choices=False)
            last[int(sig["ResIndex"])] = sig
    assert sorted(last) == list(range(1, 8))
    narrow, wide = _text(state.render(now), 100), _text(state.render(now), 160)  # stacked, side by side
    for j, sig in last.items():
        value, thr = float(sig[f"Res{j}_Value"]), float(sig[f"Res{j}_Threshold"])
        digits = 4 if j <= 4 else 1
        ratio = abs(value) / thr
        bar = "#" * min(int(ratio * 6), 6) + "." * (6 - min(int(ratio * 6), 6)) + "|"
        completed = "no" if sig["Res_NotCompleted"] else "yes"
        alarm = "-" if sig["Res_NotCompleted"] else ("ALARM" if sig["Res_Alarm"] else "ok")
        cells = [
            f"Res{j}",
            f"{value:+.{digits}f}",
            f"{thr:.{digits}f}",
            "m/s" if j <= 4 else "N",
            f"{ratio:.2f}",
        ]
        got = _cells(narrow, f"Res{j}")
        assert got[:5] == cells and got[5].startswith(bar), got
        assert got[6:] == [f"{float(sig['Res_TestStat']):.1f}", completed, alarm], got
        _line(wide, *(f"{c} " for c in cells))
    assert any(sig["Res_Alarm"] for sig in last.values()), "the fault should show as an alarm at 5 s"


def test_a_confirmed_dtc_shows_its_status_bits_candidates_and_text(bus_frames):
    _, ecu = bus_frames
    dtc = by_code("C1A21-92")  # damper Bs2
    text = _text(_fed(ecu, until=5.0).render(5.0))
    line = _line(text, "C1A21-92", "0xAF", "TF TFTOC PDTC CDTC TFSLC WIR", "Bs2", "est", "since")
    assert "est n/a" not in line  # by 5 s the identification has settled
    assert dtc.text in text
    _line(text, "faults", "Bs2")
    _line(text, "state", "RUN")
    _line(text, "counts", "overruns 0", "active DTCs 1")
    # after the window testFailed has fallen: the DTC stays, confirmed, without TF
    text = _text(_fed(ecu).render(ecu[-1].timestamp))
    _line(text, "C1A21-92", "0xAE", status_text(0xAE))
    assert "TF TFTOC" not in text
    _line(text, "faults", "none")
    _line(text, "counts", "active DTCs 0")
    # the DTCs that passed are counted, not listed
    dtc_msg = DB.get_message_by_name("FDI_DTC")
    reported = {
        dtc_msg.decode(f.data, decode_choices=False)["DTC"] for f in ecu if f.arbitration_id == dtc_msg.frame_id
    }
    passed = reported - {dtc.dtc}
    _line(text, f"{len(passed)} more reported: passed or not yet tested")


def test_frame_counts_and_rates_per_id_over_the_window(bus_frames):
    plant, ecu = bus_frames
    frames = sorted(plant + ecu, key=lambda f: f.timestamp)  # stable: the order on the bench's bus
    state = _fed(frames)
    now = frames[-1].timestamp + 0.001  # off the 5 ms grid: no frame on the window's edge
    text = _text(state.render(now), 100)
    counts = Counter(f.arbitration_id for f in frames)
    assert len(counts) == 17  # 9 sensor messages, 8 of the ECU (FDI_Evidence among them)
    for fid, n in counts.items():
        msg = DB.get_message_by_frame_id(fid)
        recent = sum(1 for f in frames if f.arbitration_id == fid and now - 1.0 < f.timestamp <= now)
        cycle = f"{msg.cycle_time:g}"
        assert (
            _cells(text, f"0x{fid:03X}") == [f"0x{fid:03X}", msg.name, str(n), f"{recent:.1f}", cycle, "ms"] + ["0"] * 4
        )
    assert counts[_id("FDI_Residual")] == counts[_id("CORNER_FL")]  # one per tick, one per sample
    assert _cells(text, f"0x{_id('CORNER_FL'):03X}")[3] == "200.0"
    assert _cells(text, f"0x{_id('FDI_Status'):03X}")[3] == "50.0"
    _line(text, f"{len(frames)} frames")
    _line(text, "rejected: crc 0, counter 0, lost 0", "undecodable 0")
    _line(text, "unknown ids: 0 frames; remote 0, error frames 0")
    # the ECU's own receive counts: its last FDI_BusStats
    stats = DB.get_message_by_name("FDI_BusStats")
    last = stats.decode([f for f in ecu if f.arbitration_id == stats.frame_id][-1].data)
    _line(
        text,
        f"unknown {last['RxUnknown']}",
        f"not consumed {last['RxNotConsumed']}",
        f"rejected {last['RxRejected']}",
        f"tx failed {last['TxFailed']}",
    )
    assert last["RxNotConsumed"] > 0  # PT_Steering: on the bus, not consumed by the ECU


def _encode(protector: Protector, **signals: float) -> bytes:
    """A protected payload of ``protector``'s message: the signals given, 0 for the others."""
    names = (s.name for s in protector.message.signals if s.name not in ("E2E_CRC", "E2E_Counter"))
    return protector.encode({name: signals.get(name, 0) for name in names})


def test_frames_failing_e2e_or_decoding_are_counted_and_not_believed():
    status = Protector(DB, "FDI_Status")
    frames = [Frame(0.02 * k, status.message.frame_id, _encode(status, EcuState=1)) for k in range(4)]
    dtc = Protector(DB, "FDI_DTC")
    good_dtc = _encode(dtc, DTC=by_code("C1A10-92").dtc, DTC_Status=0xAF, DTC_Candidates=1)
    bad_crc = bytearray(good_dtc)
    bad_crc[0] ^= 0xFF
    res = DB.get_message_by_name("FDI_Residual")
    no_mux = bytearray(8)  # ResIndex 0: no such residual, but a valid CRC
    no_mux[0] = e2e_spec(DB, res).crc(no_mux)
    sid = status.message.frame_id
    odd = [Frame(0.10, dtc.message.frame_id, bytes(bad_crc))]  # CRC broken: counted, not believed
    odd.append(Frame(0.12, sid, frames[-1].data))  # the same frame again: counter repeated
    odd.append(Frame(0.14, sid, _encode(status, EcuState=1)))  # the next counter: fine
    _encode(status, EcuState=1)  # encoded, never sent: the next frame's counter jumps by 2
    odd.append(Frame(0.20, sid, _encode(status, EcuState=1)))  # one frame lost
    odd.append(Frame(0.22, sid, _encode(status, EcuState=1)[:7]))  # 7 bytes: does not decode
    odd.append(Frame(0.24, res.frame_id, bytes(no_mux)))  # does not decode
    odd.append(Frame(0.26, 0x7FF, bytes(8)))  # not in the DBC
    odd.append(Frame(0.27, sid, bytes(8), is_extended_id=True))  # an extended 0x300: unknown too
    odd.append(Frame(0.28, 0, b"", is_error_frame=True))
    odd.append(Frame(0.29, sid, b"", is_remote_frame=True))
    state = _fed(frames + odd)
    text = _text(state.render(0.3), 100)
    # id, message, frames, /s (over the 0.3 s since the first frame), cycle, crc, cnt, lost, bad
    assert _cells(text, "0x300") == ["0x300", "FDI_Status", "8", "26.7", "20", "ms", "0", "1", "1", "1"]
    assert _cells(text, "0x301") == ["0x301", "FDI_DTC", "1", "3.3", "100", "ms", "1", "0", "0", "0"]
    assert _cells(text, "0x302") == ["0x302", "FDI_Residual", "1", "3.3", "5", "ms", "0", "0", "0", "1"]
    _line(text, "rejected: crc 1, counter 1, lost 1", "undecodable 2")
    _line(text, "unknown ids: 2 frames (0x7FF x1, 0x300x x1); remote 1, error frames 1")
    assert "C1A10-92" not in text  # the frame with the broken CRC said it, so nobody believes it
    _line(text, "no FDI_DTC yet")
    _line(text, "Res1", "no frame yet")
    assert (state.crc_errors, state.counter_errors, state.lost, state.decode_errors) == (1, 1, 1, 2)


def test_learning_progress_and_the_load_estimate_as_the_ecu_sends_them():
    learn, load, inertia = (Protector(DB, n) for n in ("FDI_LearnStatus", "FDI_Load", "FDI_LoadInertia"))
    progress = {f"LS_Progress_{n}": 4.0 * i for i, n in enumerate(("Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2"))}
    progress |= {"LS_Progress_Bs3": 100.0, "LS_Progress_Bs4": 96.0, "LS_Progress_Body": 52.0}
    frames = [
        Frame(0.1, learn.message.frame_id, learn.encode({"LS_State": 1, "LS_Baseline": 1, **progress})),
        Frame(
            0.1,
            load.message.frame_id,
            load.encode(
                {"LoadState": 1, "LoadMass": 1612.3, "LoadCogX": 0.012, "LoadCogY": -0.004, "LoadMassSigma": 2.1}
            ),
        ),
        Frame(0.1, inertia.message.frame_id, inertia.encode({"LoadIxx": 540.2, "LoadIyy": 2210.0, "LoadIzz": 2480.5})),
    ]
    text = _text(_fed(frames).render(0.2))
    _line(text, "learning", "LEARNING", "baseline LEARNED")
    _line(text, "Ks1   0 %", "Ks2   4 %", "Ks3   8 %", "Ks4  12 %")
    _line(text, "Bs1  16 %", "Bs2  20 %", "Bs3 100 %", "Bs4  96 %", "Body  52 %")
    _line(text, "load", "ESTIMATED", "mass 1612.3 +- 2.1 kg", "x +12 mm, y -4 mm")
    _line(text, "inertia", "Ixx 540.2", "Iyy 2210.0", "Izz 2480.5 kg m2")


def test_watch_bus_reads_a_python_can_bus_until_its_duration(bus_frames):
    _, ecu = bus_frames
    channel = f"monitor-test-{uuid.uuid4().hex}"
    mon = open_bus("virtual", channel)
    sender = open_bus("virtual", channel)
    try:
        for f in ecu[:1000]:
            sender.send(to_message(f))
        state = MonitorState(DB, source=f"virtual:{channel}")
        out = io.StringIO()
        console = Console(record=True, width=160, file=out, color_system=None)
        n = watch_bus(mon, state, refresh_hz=20, duration_s=0.3, console=console)
    finally:
        mon.shutdown()
        sender.shutdown()
    assert n == 1000 and state.frames == 1000
    text = console.export_text()  # not a terminal: the view is printed once, at the end
    _line(text, "ecu-fdi monitor", f"virtual:{channel}", "1000 frames")
    fid = _id("FDI_Residual")
    _line(text, f"0x{fid:03X}", "FDI_Residual", f" {sum(1 for f in ecu[:1000] if f.arbitration_id == fid)} ")


def test_the_paced_view_holds_a_run_to_the_wall_clock():
    wall = [100.0]
    slept = []

    def sleep(s):
        slept.append(round(s, 9))
        wall[0] += s

    out = io.StringIO()
    console = Console(file=out, width=160, color_system=None)
    with PacedView(DB, time_scale=0.5, console=console, clock=lambda: wall[0], sleep=sleep) as view:
        for k in range(5):
            view.at(0.5 * k)  # the run is instantly there: the view waits for the wall clock
    assert slept == [0.25, 0.25, 0.25, 0.25]  # half a second of run per quarter second of wall
    with pytest.raises(ValueError, match="time_scale"):
        PacedView(DB, time_scale=0)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--interface", "no-such-interface"], "error: cannot open no-such-interface bus on 'vcan0'"),
        (["--refresh-hz", "0"], "error: --refresh-hz: expected a positive number"),
        (["--window", "-1"], "error: --window: expected a positive number"),
        (["--duration", "nan"], "error: --duration: expected a positive number"),
    ],
)
def test_bad_monitor_options_and_buses_exit_2_with_a_message(argv, message, capsys):
    assert cli.main(["monitor", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_the_bench_monitor_needs_the_in_process_bench(capsys):
    from plant_sim.bench import hil

    scenario = str(ROOT / "scenarios" / "short.toml")
    assert hil.main([scenario, "--monitor", "--interface", "socketcan"]) == 2
    err = capsys.readouterr().err
    assert "--monitor: expected the virtual interface" in err and "ecu-fdi monitor --interface socketcan" in err


def test_help_says_what_the_monitor_shows_and_how_it_ends():
    proc = subprocess.run([str(BIN / "ecu-fdi"), "monitor", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0
    for words in ("--refresh-hz", "--duration", "--interface", "Ctrl-C", "fdi-hil --monitor", "E2E"):
        assert words in proc.stdout
    proc = subprocess.run([str(BIN / "fdi-hil"), "--help"], capture_output=True, text=True, cwd=ROOT)
    assert "--monitor" in proc.stdout and "real time" in proc.stdout


# -- as a person sees it ---------------------------------------------------------------------------

needs_tmux = pytest.mark.skipif(
    shutil.which("tmux") is None, reason="needs tmux (apt install tmux; .ci/run installs it)"
)


class _Pane:
    """A command in a detached 160 x 50 tmux pane on a private server, read as a person reads it.

    The command runs under ``bash -c 'CMD; echo "exit status $?"'``: the pane shows the exit
    status, as a shell would (bash carries on after Ctrl-C when its child handled it; the
    tmux server's own pane_dead_status is not always reaped in time to be read).
    """

    def __init__(self, sock: str) -> None:
        self.sock = sock

    def tmux(self, *args: str) -> str:
        # env given: pytest imports readline, which exports COLUMNS=80 and LINES=24 into the C
        # environment (not os.environ) that a child would otherwise inherit, and rich believes them
        return subprocess.run(
            ["tmux", "-L", self.sock, "-f", os.devnull, *args],
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
            env=dict(os.environ),
        ).stdout

    def text(self) -> str:
        return self.tmux("capture-pane", "-p", "-t", "mon", "-S", "-200")

    def wait(self, done, deadline: float) -> str:
        """Poll the pane until ``done(text)``, the command's end or the deadline; its last text."""
        while True:
            text = self.text()
            if done(text) or _exit_status(text) is not None or time.monotonic() > deadline:
                return text
            time.sleep(0.2)


def _exit_status(text: str) -> str | None:
    lines = [ln for ln in text.splitlines() if ln.startswith("exit status ")]
    return lines[-1].removeprefix("exit status ").strip() if lines else None


@contextmanager
def _pane(*cmd: str):
    sock = f"fdi-monitor-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    pane = _Pane(sock)
    script = '"$@"; echo "exit status $?"; sleep 600'
    size = ("-x", "160", "-y", "50")
    socket = None
    try:
        pane.tmux("new-session", "-d", *size, "-s", "mon", "-c", str(ROOT), "bash", "-c", script, "bash", *cmd)
        socket = Path(pane.tmux("display-message", "-p", "#{socket_path}").strip())
        yield pane
    finally:
        subprocess.run(["tmux", "-L", sock, "kill-server"], capture_output=True, timeout=30)
        if socket is not None:
            socket.unlink(missing_ok=True)  # the server leaves it behind


@needs_tmux
def test_fdi_hil_monitor_in_a_terminal_shows_the_dtc_and_ends_on_ctrl_c():
    # single/ks1: Ks1 -5 % from 3 s, confirmed about 0.2 s later; the run lasts 10 s. At
    # --time-scale 0.5 (twice real time at most: a slow machine only makes it slower) the
    # DTC shows some 1.6 s after the start and the run still has 3.4 s to go.
    deadline = time.monotonic() + 120  # generous: a loaded machine is slow, never wrong
    wanted = ("C1A10-92", "TF TFTOC PDTC CDTC TFSLC WIR", by_code("C1A10-92").text, "Res1", "CORNER_FL")
    cmd = (str(BIN / "fdi-hil"), "scenarios/single/ks1.toml", "--monitor", "--time-scale", "0.5")
    with _pane(*cmd) as pane:
        text = pane.wait(lambda text: all(w in text for w in wanted), deadline)
        assert all(w in text for w in wanted), f"the view never showed {wanted}:\n{text}"
        assert _exit_status(text) is None, f"the run ended before Ctrl-C could stop it:\n{text}"
        _line(text, "faults", "Ks1")
        _line(text, "state", "RUN")
        _line(text, "ecu-fdi monitor", "fdi-hil single-ks1, 1 simulated s per 0.5 s")
        _line(text, "Ctrl-C stops the run")
        pane.tmux("send-keys", "-t", "mon", "C-c")
        text = pane.wait(lambda text: False, deadline)
        assert _exit_status(text) == "130", f"expected exit 130 after Ctrl-C:\n{text}"
        assert "fdi-hil: interrupted" in text
        assert "Traceback" not in text and "Error" not in text, text
        assert text.count("ecu-fdi monitor  fdi-hil") == 1, f"the view is drawn once, in place:\n{text}"


@needs_tmux
def test_ecu_fdi_monitor_in_a_terminal_waits_for_frames_and_ends_on_ctrl_c():
    # a virtual bus of its own (no other process can reach it): the view, then Ctrl-C
    deadline = time.monotonic() + 60
    channel = f"monitor-{uuid.uuid4().hex[:8]}"
    cmd = (str(BIN / "ecu-fdi"), "monitor", "--interface", "virtual", "--channel", channel, "--refresh-hz", "10")
    with _pane(*cmd) as pane:
        wanted = ("waiting for frames", f"virtual:{channel}", "no FDI_Status yet", "Res7", "Ctrl-C ends the monitor")
        text = pane.wait(lambda text: all(w in text for w in wanted), deadline)
        assert all(w in text for w in wanted), f"the view never showed {wanted}:\n{text}"
        pane.tmux("send-keys", "-t", "mon", "C-c")
        text = pane.wait(lambda text: False, deadline)
        assert _exit_status(text) == "0", f"expected exit 0 after Ctrl-C:\n{text}"
        _line(text, "ecu-fdi monitor: 0 frames in", f"on virtual:{channel}")
        assert "Traceback" not in text and "Error" not in text, text
        assert text.count(f"ecu-fdi monitor  virtual:{channel}") == 1, f"the view is drawn once, in place:\n{text}"
