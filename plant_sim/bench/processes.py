"""Plant and ECU as separate processes on a real bus, recorded by a third, judged from the record.

``plant-sim run`` and ``ecu-fdi run`` run in real time (``--time-scale`` slows both, on the
same scaled clock) and ``candump -L`` records the bus on socketcan (:class:`Recorder`).
This process is the bench: it starts and stops them, optionally runs other traffic beside
them (``--extra-traffic``, e.g. cangen). The verdict comes only from the ECU's FDI_DTC
frames in the record, on the ECU's time base (:func:`judge_record`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ecu_fdi.contract.bus import open_bus
from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.errors import BusError, FdiError
from ecu_fdi.contract.frame import from_message
from ecu_fdi.contract.logio import CandumpWriter, read_trace
from ecu_fdi.core.ecu import FrameClock
from ecu_fdi.shell.verdict import DtcMonitor, ResidualMonitor
from plant_sim.bench.inprocess import HilResult


class Recorder:
    """A record of the bus in candump -L format, from a process of its own.

    ``candump -L CHANNEL`` (can-utils) where the interface is socketcan and candump is
    installed: a third process, with the kernel's timestamps. Otherwise an in-process
    python-can listener writing the same format (``msg.timestamp`` of the interface).
    """

    def __init__(self, interface: str, channel: str, path: Path) -> None:
        self.path = path
        self.tool = shutil.which("candump") if interface == "socketcan" else None
        self._proc = None
        self._bus = self._notifier = self._writer = None
        if self.tool:
            self._fh = open(path, "w", encoding="ascii")
            self._proc = subprocess.Popen(
                [self.tool, "-L", channel], stdout=self._fh, stderr=subprocess.PIPE, text=True
            )
        else:
            import can

            self._bus = open_bus(interface, channel)
            self._writer = CandumpWriter(path, channel)
            writer = self._writer

            class _Write(can.Listener):
                def on_message_received(self, msg):
                    writer.write(from_message(msg))

            self._notifier = can.Notifier(self._bus, [_Write()], timeout=0.05)

    def lines(self) -> int:
        """Lines written so far (candump buffers its output: a lower bound)."""
        try:
            with open(self.path, "rb") as fh:
                return sum(1 for _ in fh)
        except OSError:
            return 0

    def stop(self) -> None:
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.terminate()  # candump flushes and exits on SIGTERM
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._fh.close()
            if self._proc.returncode not in (0, -15):
                raise BusError(f"candump failed ({self._proc.returncode}): {self._proc.stderr.read().strip()}")
            self._proc.stderr.close()
        if self._notifier is not None:
            self._notifier.stop()
            self._bus.shutdown()
            self._writer.close()


def judge_record(path: Path, db, scale: float, duration_s: float | None):
    """(DtcMonitor, ResidualMonitor, frames) of a bus record, on the ECU's time base.

    ECU time 0 is the first frame of the record (the plant's first frame: the recorder and
    the ECU start before the plant, other traffic after it), and a stamp t maps to
    ``(t - t_first) / scale``, as in the live ECU. Frames after ``duration_s`` are not
    judged: once the plant has stopped, its sensors are silent and the ECU rightly
    reports lost communication.
    """
    dtcs, resmon = DtcMonitor(db), ResidualMonitor(db)
    frames = []
    clock = FrameClock(1.0, scale)  # the ECU's mapping of stamps to ECU time
    for f in read_trace(path):
        fr = dataclasses.replace(f, timestamp=clock.ecu_time(f.timestamp))
        frames.append(fr)
        if duration_s is None or fr.timestamp <= duration_s:
            dtcs.on_frame(fr)
            resmon.on_frame(fr)
    return dtcs, resmon, frames


def ecu_command(args, report: Path, start_on_traffic: bool = True) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "ecu_fdi.shell.cli",
        "run",
        "--interface",
        args.interface,
        "--channel",
        args.channel,
        "--time-scale",
        str(args.time_scale),
        "--report",
        str(report),
    ]
    if start_on_traffic:
        cmd.append("--start-on-traffic")
    if getattr(args, "calibration", None):
        cmd += ["--calibration", args.calibration]
    return cmd


def plant_command(args, scenario_path: Path) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "plant_sim.cli",
        "run",
        str(scenario_path),
        "--interface",
        args.interface,
        "--channel",
        args.channel,
        "--time-scale",
        str(args.time_scale),
    ]
    if getattr(args, "noise", None):
        cmd += ["--noise", args.noise]
    if getattr(args, "seed", None) is not None:
        cmd += ["--seed", str(args.seed)]
    return cmd


def start_ecu(args, report: Path, env: dict | None = None, start_on_traffic: bool = True) -> subprocess.Popen:
    """``ecu-fdi run [--start-on-traffic]`` as a process; returns once it says it is running."""
    proc = subprocess.Popen(
        ecu_command(args, report, start_on_traffic),
        env=env or dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stderr.readline()
    if "running" not in line:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        raise BusError(f"the ECU process did not start: {line.strip()} {proc.stderr.read().strip()}")
    return proc


def stop_process(proc: subprocess.Popen | None, timeout: float = 30.0) -> str:
    """SIGTERM, wait, SIGKILL if need be; returns what it wrote on its pipes."""
    if proc is None:
        return ""
    if proc.poll() is None:
        proc.terminate()
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return ((out or "") + (err or "")).strip()


def run_processes(scenario_path: Path, scenario, args, progress=None) -> HilResult:
    """Plant and ECU as separate processes on a real bus, recorded by a third; the verdict
    comes from that record (see :class:`Recorder`, :func:`judge_record`)."""
    db = default_database()
    scale = args.time_scale
    tmp = Path(tempfile.mkdtemp(prefix="fdi-hil-"))
    record = Path(args.log) if args.log else tmp / "bus.log"
    ecu_report = tmp / "ecu.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    started = time.perf_counter()
    recorder = Recorder(args.interface, args.channel, record)
    ecu_proc = plant_proc = extra_proc = None
    plant_err = ecu_err = ""
    try:
        # The ECU first: it starts its schedule with the plant's first frame.
        ecu_proc = start_ecu(args, ecu_report, env)
        plant_proc = subprocess.Popen(
            plant_command(args, scenario_path), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        if args.extra_traffic:
            # Other traffic shares the bus once the plant is on it (the record's first frame
            # stays the plant's, the time base of judge_record).
            while recorder.lines() == 0 and plant_proc.poll() is None and ecu_proc.poll() is None:
                time.sleep(0.05)
            time.sleep(0.05 * scale)
            try:
                extra_proc = subprocess.Popen(
                    shlex.split(args.extra_traffic), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
                )
            except OSError as exc:
                raise FdiError(f"--extra-traffic: cannot start {args.extra_traffic!r}: {exc.strerror}") from None
        plant_t0, shown = None, 0.0
        while plant_proc.poll() is None:
            if ecu_proc.poll() is not None:
                raise BusError(
                    f"the ECU process ended during the run ({ecu_proc.returncode}): {stop_process(ecu_proc)}"
                )
            time.sleep(0.1)
            if progress is not None:
                # simulated time from the wall clock since the plant's first frame (display only)
                if plant_t0 is None and recorder.lines() > 0:
                    plant_t0 = time.monotonic()
                if plant_t0 is not None:
                    t_sim = min((time.monotonic() - plant_t0) / scale, scenario.duration_s)
                    progress(t_sim - shown)
                    shown = t_sim
        plant_err = stop_process(plant_proc)
        if plant_proc.returncode != 0:
            raise BusError(f"plant-sim failed ({plant_proc.returncode}): {plant_err}")
        if extra_proc is not None:
            stop_process(extra_proc)
        time.sleep(0.1 * scale)  # the last frames reach the ECU, its last ticks the record
    finally:
        if extra_proc is not None and extra_proc.poll() is None:
            stop_process(extra_proc)
        ecu_err = stop_process(ecu_proc)
        if plant_proc is not None and plant_proc.poll() is None:
            stop_process(plant_proc)
        recorder.stop()
    dtcs, resmon, frames = judge_record(record, db, scale, scenario.duration_s)
    ecu_json = json.loads(ecu_report.read_text()) if ecu_report.exists() else {}
    res = HilResult(
        dtcs,
        resmon,
        ecu_json.get("frames", {}),
        int(ecu_json.get("ticks", 0)),
        time.perf_counter() - started,
        len(frames),
    )
    res.processes = {
        "recorder": recorder.tool or "python-can (in the bench process)",
        "record": str(record),
        "plant": plant_err.splitlines()[-4:] if plant_err else [],
        "ecu": {
            k: ecu_json.get(k)
            for k in ("ticks", "overruns", "late_ticks", "max_late_s", "sent", "send_errors", "timestamps")
        },
        # the ECU's own view: DTC changes at the ECU time of the tick that made them (the
        # record shows them later by the transmit latency, half a step plus computing)
        "ecu_detections": ecu_json.get("detections"),
        "ecu_stderr": ecu_err.splitlines()[-2:] if ecu_err else [],
        "extra_traffic": args.extra_traffic,
    }
    return res
