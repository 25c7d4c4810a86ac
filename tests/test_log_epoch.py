"""Logs the whole ecosystem reads exactly: the plant's --log is stamped from a real epoch.

can-utils' ``log2asc`` assumes wall-clock stamps; a log that starts at t = 0 (1970) comes
back from ``log2asc`` shifted (here: the detection one second early). Stamped from the
plant's fixed epoch start, ``log2asc`` then ``asc2log`` keep the timeline, and every
report gives times relative to the trace's first frame, in every format.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from plant_sim.cli import LOG_START

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "tests" / "files" / "rb_fault.toml"
needs_can_utils = pytest.mark.skipif(
    shutil.which("log2asc") is None or shutil.which("asc2log") is None,
    reason="can-utils not installed (apt-get install can-utils)",
)


def _plant_log(path: Path, *extra: str) -> Path:
    subprocess.run(
        [sys.executable, "-m", "plant_sim.cli", "run", str(SCENARIO), "--no-realtime", "--log", str(path), *extra],
        check=True,
        capture_output=True,
    )
    return path


def _detections(trace: Path) -> list[tuple[str, float]]:
    report = trace.with_suffix(trace.suffix + ".json")
    subprocess.run(
        [sys.executable, "-m", "ecu_fdi.shell.cli", "replay", str(trace), "-q", "--report", str(report)],
        check=True,
        capture_output=True,
    )
    return [(d["dtc"], d["detected_s"]) for d in json.loads(report.read_text())["detections"]]


def _round_trip(log: Path) -> tuple[Path, Path]:
    asc, back = log.with_suffix(".asc"), log.with_name(log.stem + "-back.log")
    subprocess.run(["log2asc", "-I", str(log), "-O", str(asc), "vcan0"], check=True, capture_output=True)
    subprocess.run(["asc2log", "-I", str(asc), "-O", str(back)], check=True, capture_output=True)
    return asc, back


def test_the_plant_log_starts_at_the_fixed_epoch_and_the_start_is_settable(tmp_path):
    first = _plant_log(tmp_path / "a.log").read_text().splitlines()[0]
    assert first.startswith(f"({LOG_START:.6f}) vcan0 ")
    other = _plant_log(tmp_path / "b.log", "--log-start", "1800000000.5").read_text().splitlines()
    assert other[0].startswith("(1800000000.500000) ")
    # byte-identical runs: the start is fixed, not the time of the run
    assert _plant_log(tmp_path / "c.log").read_bytes() == (tmp_path / "a.log").read_bytes()


@needs_can_utils
def test_log2asc_then_asc2log_then_replay_give_the_original_timeline(tmp_path):
    log = _plant_log(tmp_path / "drive.log")
    original = _detections(log)
    assert [d for d, _ in original] == ["C1A10-92"]  # rb_fault: Ks1
    asc, back = _round_trip(log)
    assert _detections(asc) == original  # python-can's ASC reader
    assert _detections(back) == original  # asc2log's candump log (stamped at the time of conversion)


@needs_can_utils
def test_a_log_stamped_from_1970_is_what_log2asc_mis_converts(tmp_path):
    # the defect the epoch start removes: the same drive stamped from t = 0
    log = _plant_log(tmp_path / "drive0.log", "--log-start", "0")
    original = _detections(log)
    asc, back = _round_trip(log)
    assert _detections(back) != original
