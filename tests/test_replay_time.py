"""Replay's time rules at the edges: reordering in a capture against time that runs backwards.

candump on a machine with several CPUs can record frames a few milliseconds out of stamp
order (seen on vcan0 in the emulated kernel: 4..15 times per HIL run, up to 4 ms). Such a
frame is delivered in file order with its own stamp, as the live ECU takes it; a step back
of more than ``MAX_BACKSTEP_S`` is an error with its position.
"""

import json
import subprocess
import sys
from pathlib import Path

from ecu_fdi.contract.logio import read_trace
from ecu_fdi.core.ecu import MAX_BACKSTEP_S, Ecu, FrameTicker

ROOT = Path(__file__).resolve().parent.parent
LOG = ROOT / "tests" / "golden" / "plant_short.log"  # the plant's log of scenarios/short.toml (Ks1)


def _swap_stamps(lines: list[str], k: int, step_s: float) -> list[str]:
    """Line k stamped ``step_s`` before line k - 1 (a capture that reordered them)."""
    prev = float(lines[k - 1][1 : lines[k - 1].index(")")])
    out = list(lines)
    out[k] = f"({prev - step_s:.6f})" + lines[k][lines[k].index(")") + 1 :]
    return out


def _replay(path: Path) -> tuple[int, dict | None, str]:
    report = path.with_suffix(".json")
    proc = subprocess.run(
        [sys.executable, "-m", "ecu_fdi.shell.cli", "replay", str(path), "-q", "--report", str(report)],
        capture_output=True,
        text=True,
    )
    return proc.returncode, json.loads(report.read_text()) if proc.returncode == 0 else None, proc.stderr


def test_a_frame_a_few_ms_out_of_order_is_taken_as_the_live_ecu_takes_it(tmp_path):
    lines = LOG.read_text().splitlines(keepends=True)
    reordered = tmp_path / "reordered.log"
    reordered.write_text("".join(_swap_stamps(lines, 1000, 0.004)))
    rc, rep, err = _replay(reordered)
    assert rc == 0, err
    unchanged = tmp_path / "original.log"
    unchanged.write_text("".join(lines))  # (reports go beside the trace: not into the source tree)
    rc0, original, _ = _replay(unchanged)
    assert rep["detections"] == original["detections"] and rep["ticks"] == original["ticks"]
    assert rep["frames"]["received"] == original["frames"]["received"]


def test_a_step_back_beyond_the_tolerance_is_an_error_at_its_line(tmp_path):
    lines = LOG.read_text().splitlines(keepends=True)
    back = tmp_path / "back.log"
    back.write_text("".join(_swap_stamps(lines, 1000, MAX_BACKSTEP_S + 0.005)))
    rc, _, err = _replay(back)
    assert rc == 2 and "back.log:1001: time runs backwards" in err and "Traceback" not in err


def test_the_ticker_runs_no_tick_for_a_reordered_frame():
    frames = list(read_trace(LOG))
    ticker = FrameTicker(Ecu())
    for f in frames[:1000]:
        ticker.feed(f)
    ticks = ticker.ticks
    late = frames[1000].__class__(frames[999].timestamp - 0.003, frames[1000].arbitration_id, frames[1000].data)
    assert ticker.feed(late) == [] and ticker.ticks == ticks
