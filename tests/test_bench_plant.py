"""The bench's seam: any Plant (the simulator, a recorded drive) is judged the same way."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ecu_fdi.contract.logio import CandumpWriter
from plant_sim.bench.inprocess import run_plant, run_virtual
from plant_sim.bench.plant import Plant, TracePlayer, load_truth
from plant_sim.runner import PlantSession
from plant_sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "tests" / "files" / "rb_fault.toml"


def _log(tmp_path: Path) -> Path:
    session = PlantSession(SCENARIO)
    log = tmp_path / "drive.log"
    with CandumpWriter(log) as w:
        while not session.done:
            for f in session.advance():
                w.write(f)
    return log


def test_the_simulator_and_a_trace_player_are_both_plants(tmp_path):
    assert isinstance(PlantSession(SCENARIO), Plant)
    assert isinstance(TracePlayer(_log(tmp_path)), Plant)


def test_a_trace_player_gives_the_frames_of_one_instant_together_stamped_from_zero(tmp_path):
    log = _log(tmp_path)
    shifted = tmp_path / "shifted.log"
    shifted.write_text(
        "".join(
            f"({float(line[1 : line.index(')')]) + 1_700_000_000.0:.6f}){line[line.index(')') + 1 :]}"
            for line in log.read_text().splitlines(keepends=True)
        )
    )
    a, b = TracePlayer(log), TracePlayer(shifted)
    first_a, first_b = a.advance(), b.advance()
    assert a.t == b.t == 0.0 and len(first_a) == len(first_b) > 1
    assert {f.timestamp for f in first_b} == {0.0}
    second = b.advance()
    assert b.t == pytest.approx(0.005, abs=1e-6) and {f.timestamp for f in second} == {b.t}


def test_a_recorded_drive_is_judged_like_the_simulated_one(tmp_path):
    scenario = load_scenario(SCENARIO)
    simulated = run_virtual(scenario, channel="bench-plant-sim")
    recorded = run_plant(TracePlayer(_log(tmp_path)), channel="bench-plant-rec")
    assert recorded.dtcs.detections() == simulated.dtcs.detections()
    assert [d["component"] for d in recorded.dtcs.detections()] == [f.component for f in scenario.faults]


def test_fdi_hil_judges_a_recorded_drive_against_its_truth_file(tmp_path):
    scenario = load_scenario(SCENARIO)
    truth = tmp_path / "truth.toml"
    truth.write_text(
        'name = "recorded rb-fault"\n'
        + "".join(
            f'[[faults]]\ncomponent = "{f.component}"\nchange = {f.change}\nstart_s = {f.start_s}\nend_s = {f.end_s}\n'
            for f in scenario.faults
        )
    )
    report = tmp_path / "report.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "plant_sim.bench.hil",
            str(truth),
            "--trace",
            str(_log(tmp_path)),
            "--report",
            str(report),
            "-q",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rep = json.loads(report.read_text())
    assert [c["component"] for c in rep["checks"][:-1]] == [f.component for f in scenario.faults]
    assert all(c["ok"] for c in rep["checks"]) and rep["noise"] == "recorded"


def test_a_truth_file_with_an_unknown_key_is_an_error_that_names_it(tmp_path):
    truth = tmp_path / "truth.toml"
    truth.write_text(
        'name = "x"\n[[faults]]\ncomponent = "Ks1"\nchange = -0.1\nstart_s = 1.0\nend_s = 2.0\nonset = 3\n'
    )
    from ecu_fdi.contract.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown key 'onset'"):
        load_truth(truth)
    proc = subprocess.run(
        [sys.executable, "-m", "plant_sim.bench.hil", str(truth), "--trace", str(truth)], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "error:" in proc.stderr and "Traceback" not in proc.stderr
