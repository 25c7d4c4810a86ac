"""The bench's pieces that do not need a real bus (plant_sim/bench/): judging a record on
the ECU's time base, the comparison with the virtual-bus run, and bad input."""

from __future__ import annotations

import subprocess
import sys

import bus_faults as bf
import pytest

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.logio import CandumpWriter
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.shell.replay import replay
from plant_sim.bench import checks, processes

DB = default_database()


@pytest.fixture(scope="module", autouse=True)
def _kalman_design_once():
    with bf.kalman_design_cached():
        yield


def test_a_slowed_record_is_judged_on_the_ecu_time_base(tmp_path):
    """A bus record of a run 20x slowed down, with epoch stamps: judge_record maps each
    stamp to (t - t_first) / 20 and finds the DTCs at the ECU times of the unslowed run."""
    frames = bf.plant_stream(bf.FILES / "rb_fault.toml")
    res = replay(frames, Ecu())
    want = res.dtcs.detections()
    assert want, "the fixture scenario must produce a detection"
    epoch0, scale = 1_765_000_000.0, 20.0
    record = tmp_path / "bus.log"
    t_first = frames[0].timestamp
    with CandumpWriter(record) as w:
        for f in sorted(frames + res.out_frames, key=lambda f: f.timestamp):
            w.write(Frame(epoch0 + (f.timestamp - t_first) * scale, f.arbitration_id, f.data))
    dtcs, _, judged = processes.judge_record(record, DB, scale, None)
    got = dtcs.detections()
    assert [d["dtc"] for d in got] == [d["dtc"] for d in want]
    # the candump text keeps 1 us of the slowed stamps: 50 ns of ECU time
    for g, w in zip(got, want):
        assert g["detected_s"] == pytest.approx(w["detected_s"] - t_first, abs=1e-6)
    assert judged[0].timestamp == 0.0 and len(judged) == len(frames) + len(res.out_frames)
    # frames after the scenario's duration are not judged
    cut = processes.judge_record(record, DB, scale, got[0]["detected_s"] - 0.01)[0]
    assert cut.detections() == []


def _det(dtc: str, t: float) -> dict:
    return {"dtc": dtc, "component": "Ks1", "detected_s": t}


@pytest.mark.parametrize(
    "bus, virtual, ok",
    [
        ([_det("C1A10-92", 1.5671)], [_det("C1A10-92", 1.5625)], True),
        ([_det("C1A10-92", 1.5800)], [_det("C1A10-92", 1.5625)], False),  # 17.5 ms apart
        ([_det("C1A10-92", 1.5625), _det("C1A11-92", 2.0)], [_det("C1A10-92", 1.5625)], False),  # one more here
        ([], [_det("C1A10-92", 1.5625)], False),  # missed
        ([], [], True),
    ],
)
def test_the_reference_comparison_wants_the_same_dtcs_within_the_tolerance(bus, virtual, ok):
    out = checks.compare_reference(bus, virtual, 0.015)
    assert out["ok"] is ok
    assert out["same_dtcs"] is ([d["dtc"] for d in bus] == [d["dtc"] for d in virtual])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--reference"], "expected a real bus"),
        (["--extra-traffic", "cangen vcan0"], "expected a real bus"),
        (["--time-scale", "0"], "--time-scale: expected a positive number"),
        (["--interface", "socketcan", "--ref-tolerance", "-1"], "--ref-tolerance: expected a positive number"),
    ],
)
def test_bad_bench_options_exit_2_with_a_message_and_no_traceback(argv, message):
    proc = subprocess.run(
        [sys.executable, "-m", "plant_sim.bench.hil", str(bf.FILES / "rb_nominal.toml"), *argv],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
