"""The ``plant-sim`` command: a run writes a log that python-can and cantools read back, bench
commands on the bus are applied, and errors give ``error: ...``, exit 2 and no traceback.

The subprocess tests run the installed console script (the user's entry point); the rest
call ``main()`` in-process. No assertion depends on wall-clock timing.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from ecu_fdi.contract.dbc import DEFAULT_DBC, cycle_time_s, default_database
from ecu_fdi.contract.e2e import Protector
from ecu_fdi.contract.names import SENSOR_NODES
from plant_sim.cli import LOG_START, main
from plant_sim.truth import load_truth

BIN = Path(sys.executable).parent
PLANT_SIM = BIN / "plant-sim"
CANTOOLS = BIN / "cantools"
DB = default_database()
SENSOR_MESSAGES = [m for m in DB.messages if set(m.senders) & set(SENSOR_NODES)]

SHORT = """\
name = "cli-test"
duration_s = {duration}
seed = 4
[inputs]
motor_torque_nm = [95.0, 95.0, 0.0, 0.0]
road = [
  {{ kind = "sine", amplitude_mps = 1.0, omega_radps = 20.0 }},
  {{ kind = "sine", amplitude_mps = 0.25, omega_radps = 30.0 }},
  {{ kind = "sine", amplitude_mps = 0.3, omega_radps = 25.0 }},
  {{ kind = "zero" }},
]
[[faults]]
component = "Bs1"
change = 0.1
start_s = {start}
end_s = {end}
"""


def short_scenario(tmp_path: Path, duration: float = 1.0) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(SHORT.format(duration=duration, start=0.2 * duration, end=0.6 * duration))
    return path


def expected_frames(duration: float) -> int:
    return sum(math.floor(duration / cycle_time_s(m) + 1e-9) + 1 for m in SENSOR_MESSAGES)


def test_run_no_realtime_writes_a_log_that_python_can_and_cantools_read(tmp_path, capsys):
    scen = short_scenario(tmp_path)
    log = tmp_path / "out.log"
    truth = tmp_path / "truth.npz"
    rc = main(
        ["run", str(scen), "--no-realtime", "--log", str(log), "--truth", str(truth), "--channel", "plant_cli_test_1"]
    )
    out = capsys.readouterr().out
    assert rc == 0
    n = expected_frames(1.0)
    assert f"frames sent: {n}" in out and "log:" in out
    # python-can reads it: every frame, simulated timestamps from the log start (a real epoch) to + duration
    msgs = list(can.LogReader(str(log)))
    assert len(msgs) == n
    assert msgs[0].timestamp == LOG_START and abs(msgs[-1].timestamp - LOG_START - 1.0) < 1e-6
    assert all(not m.is_extended_id for m in msgs)
    assert {m.arbitration_id for m in msgs} == {m.frame_id for m in SENSOR_MESSAGES}
    # cantools decode reads it and knows every frame
    proc = subprocess.run(
        [str(CANTOOLS), "decode", "--single-line", str(DEFAULT_DBC)],
        input=log.read_text(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == n
    assert all("::" in line and "Unknown" not in line for line in lines)
    assert sum("CORNER_FL(" in line for line in lines) == 201
    # the truth file holds every sample
    tr = load_truth(truth)
    assert len(tr) == 201 and tr.scenario_name == "cli-test"


def test_seed_and_noise_options_override_the_scenario(tmp_path, capsys):
    scen = short_scenario(tmp_path, duration=0.2)
    logs = []
    for i, extra in enumerate((["--noise", "none"], ["--noise", "none", "--seed", "9"], ["--seed", "9"])):
        log = tmp_path / f"{i}.log"
        assert (
            main(["run", str(scen), "--no-realtime", "--log", str(log), "--channel", "plant_cli_test_2", *extra]) == 0
        )
        logs.append([line.split()[2] for line in log.read_text().splitlines()])
    capsys.readouterr()
    assert logs[0] == logs[1]  # noise none: the seed does not matter
    assert logs[0] != logs[2]


def test_bench_fault_on_the_bus_is_applied(tmp_path, capsys):
    """A bench on the same virtual channel sends HIL_FaultInject once the plant is running."""
    scen = short_scenario(tmp_path, duration=1.0)
    truth = tmp_path / "truth.npz"
    channel = "plant_cli_test_bench"
    bench = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    msg = DB.get_message_by_name("HIL_FaultInject")
    protector = Protector(DB, msg)
    sent = threading.Event()

    def bench_side():
        try:
            if bench.recv(timeout=30) is None:  # wait for the plant's first frame
                return
            data = protector.encode({"FI_Component": 3, "FI_Change": -0.2, "FI_Active": 1})  # Ks3 -20 %
            bench.send(can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False))
            sent.set()
        except can.CanError:
            pass

    thread = threading.Thread(target=bench_side, daemon=True)
    thread.start()
    try:
        # paced (slowed) so that the bench's frame arrives while the plant runs
        rc = main(["run", str(scen), "--time-scale", "2", "--truth", str(truth), "--channel", channel])
    finally:
        thread.join(timeout=30)
        bench.shutdown()
    out = capsys.readouterr().out
    assert rc == 0 and sent.is_set()
    assert "bench commands: 1 applied, 0 rejected" in out
    assert "deadline overruns:" in out
    tr = load_truth(truth)
    ks3 = tr.fault_of("Ks3")
    assert ks3[0] == 0.0 and ks3[-1] == pytest.approx(-0.2, abs=1e-4)
    t_on = tr.t[np.argmax(ks3 != 0.0)]
    assert np.all(ks3[tr.t >= t_on] == ks3[-1])  # stays on from its instant to the end
    assert len(tr.bench_events) == 1 and tr.bench_events[0, 1] == 3


def test_socketcan_on_a_kernel_without_can_is_an_error_exit_2():
    """This machine's kernel has no CAN: opening socketcan raises a bare OSError (errno 97)."""
    scen = Path(__file__).resolve().parent.parent / "scenarios" / "short.toml"
    proc = subprocess.run(
        [str(PLANT_SIM), "run", str(scen), "--interface", "socketcan", "--channel", "vcan0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if proc.returncode == 0:
        pytest.skip("this kernel has SocketCAN and vcan0: the error path cannot be exercised here")
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and "socketcan" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "args, needle",
    [
        (["run", "{tmp}/missing.toml"], "missing.toml: file not found"),
        (["run", "{bad}"], "faults[0].component"),
        (["check", "{bad}"], "faults[0].component"),
        (["run", "{good}", "--interface", "no_such_interface"], "no_such_interface"),
        (["run", "{good}", "--no-realtime", "--log", "{tmp}/no/dir/out.log"], "cannot write log"),
        (["run", "{good}", "--no-realtime", "--truth", "{tmp}/no/dir/t.npz"], "cannot write truth file"),
    ],
)
def test_errors_exit_2_with_a_message_and_no_traceback(tmp_path, capsys, args, needle):
    good = short_scenario(tmp_path, duration=0.1)
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT.format(duration=1.0, start=0.2, end=0.6).replace('"Bs1"', '"Bs9"'))
    argv = [a.format(tmp=tmp_path, bad=bad, good=good) for a in args]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error: ") and needle in err and "Traceback" not in err


def test_debug_shows_the_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT.format(duration=1.0, start=0.2, end=0.6).replace('"Bs1"', '"Bs9"'))
    from ecu_fdi.contract.errors import ConfigError

    with pytest.raises(ConfigError):
        main(["run", str(bad), "--debug"])


def test_help_describes_the_scenario_file_and_gives_examples(capsys):
    with pytest.raises(SystemExit) as info:
        main(["run", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for needle in (
        "--interface",
        "--no-realtime",
        "--time-scale",
        "--log",
        "--truth",
        "duration_s",
        "[[faults]]",
        "component",
        "examples:",
        "plant-sim run scenarios/paper_fig16.toml",
    ):
        assert needle in text, needle


def test_check_summarises_a_scenario(capsys):
    scen = Path(__file__).resolve().parent.parent / "scenarios" / "paper_fig16.toml"
    assert main(["check", str(scen)]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "Ks1 -5 % during 5..11.5 s" in out and "Ks3 +5 % during 15..22 s" in out
    assert "5001 samples" in out


@pytest.mark.skipif(os.name != "posix", reason="SIGINT delivery to a child needs POSIX")
def test_sigint_stops_cleanly_and_flushes_the_log(tmp_path):
    scen = short_scenario(tmp_path, duration=30.0)
    log = tmp_path / "int.log"
    truth = tmp_path / "int.npz"
    proc = subprocess.Popen(
        [str(PLANT_SIM), "run", str(scen), "--log", str(log), "--truth", str(truth)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 10_000):
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted at" in out
    msgs = list(can.LogReader(str(log)))  # every line complete
    assert len(msgs) > 0
    tr = load_truth(truth)
    assert 0 < len(tr) and tr.t[-1] < 30.0
