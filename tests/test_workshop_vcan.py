"""The workshop's view on a real SocketCAN bus: three processes, as a workshop would run them.

``ecu-fdi run`` (the ECU, with its UDS server on the kernel's ISO-TP sockets and an NvM
folder), ``plant-sim run`` (a faulty scenario: Ks1 -10 % for a second), then ``fdi-tester
dtcs --snapshots`` (its kernel ISO-TP socket) reads what the ECU diagnosed; the ECU is stopped and started again and
``fdi-tester`` finds the same confirmed DTC in its memory. ``vcan`` tests: natively where
vcan0 exists, else in the emulated kernel (Python there is 10-30x slower: hence the time
scale, as in ``test_hil_vcan.py``). The printed outputs are the README's example.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import vcan_gate

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "tests" / "files" / "vcan_workshop.toml"  # Ks1 -10 % during 1.0-2.0 s of 2.5 s
SCALE = 20.0
BIN = Path(sys.executable).parent


def _start_ecu(nvm: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [
            str(BIN / "ecu-fdi"),
            "run",
            "--interface",
            "socketcan",
            "--channel",
            vcan_gate.CHANNEL,
            "--time-scale",
            str(SCALE),
            "--start-on-traffic",
            "--nvm",
            str(nvm),
        ],
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stderr.readline()
    assert "running" in line, line + proc.stderr.read()
    return proc


def _stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return out + err


def _tester(*args: str) -> subprocess.CompletedProcess:
    cmd = [str(BIN / "fdi-tester"), "--interface", "socketcan", "--channel", vcan_gate.CHANNEL]
    cmd += ["--timeout", "30", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.mark.vcan
def test_fdi_tester_reads_the_dtcs_a_faulty_scenario_raised_and_they_survive_a_restart(tmp_path):
    nvm = tmp_path / "nvm"
    ecu = _start_ecu(nvm)
    try:
        plant = subprocess.run(
            [
                str(BIN / "plant-sim"),
                "run",
                str(SCENARIO),
                "--interface",
                "socketcan",
                "--channel",
                vcan_gate.CHANNEL,
                "--time-scale",
                str(SCALE),
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert plant.returncode == 0, plant.stderr
        shown = _tester("dtcs", "--snapshots")
        print("$ fdi-tester dtcs --snapshots\n" + shown.stdout + shown.stderr)
        assert shown.returncode == 0, shown.stderr
        assert "C1A10-92" in shown.stdout  # Ks1, the spring of the scenario's fault
        as_json = _tester("--json", "dtcs", "--snapshots")  # the same, for exact checks
        assert as_json.returncode == 0, as_json.stderr
        dtcs = {d["dtc"]: d for d in json.loads(as_json.stdout)["dtcs"]}
        ks1 = dtcs["C1A10-92"]
        assert ks1["status"] & 0x08  # confirmed
        assert [r["record"] for r in ks1["snapshots"]] == [1, 2]
        assert not any(code.startswith("C1A1") and code != "C1A10-92" for code in dtcs)  # no other spring
    finally:
        print(_stop(ecu))
    ecu = _start_ecu(nvm)  # a new power cycle: the memory comes from the NvM folder
    try:
        again = _tester("--json", "dtcs")
        assert again.returncode == 0, again.stderr
        dtcs = {d["dtc"]: d for d in json.loads(again.stdout)["dtcs"]}
        assert dtcs["C1A10-92"]["status"] & 0x08, "the confirmed DTC survived the restart"
        assert not dtcs["C1A10-92"]["status"] & 0x01, "testFailed restarts with the new cycle"
    finally:
        _stop(ecu)
