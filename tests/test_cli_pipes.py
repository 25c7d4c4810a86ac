"""No command prints a traceback when its reader goes away (``ecu-fdi dtcs | head -1``).

The reader here closes the pipe before the command has written anything, so every write
of the command meets a closed pipe (EPIPE), the worst case of ``| head``.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def _closed_reader(cmd: list[str]) -> tuple[int, str]:
    read, write = os.pipe()
    os.close(read)  # the reader is gone before the command starts
    try:
        proc = subprocess.run(cmd, stdout=write, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=300)
    finally:
        os.close(write)
    return proc.returncode, proc.stderr


@pytest.mark.parametrize(
    "cmd",
    [
        ["ecu-fdi", "dtcs"],
        ["ecu-fdi", "--help"],
        ["ecu-fdi", "replay", "tests/golden/plant_short.log"],
        ["plant-sim", "check", "scenarios/paper_fig16.toml"],
        ["fdi-hil", "--help"],
        ["fdi-campaign", "--help"],
    ],
)
def test_a_closed_pipe_ends_a_command_quietly(cmd):
    code, err = _closed_reader([str(BIN / cmd[0]), *cmd[1:]])
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert code == 0, err
