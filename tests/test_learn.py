"""Baseline learning end to end: a spread car, ``ecu-fdi learn``, online learning, NvM, DTCs.

The car is drawn with production spread (springs +-4 %, dampers +-8 %, seeded) and driven
by the plant on ISO 8608 class C at 20 m/s. With the nominal calibration its healthy trip
raises spring DTCs; with the baseline learned from another healthy drive of the same car
it raises none. The other tests use the same drives (module fixtures).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import Protector
from ecu_fdi.contract.logio import CandumpWriter
from ecu_fdi.core.baseline import Baseline, calibration_id
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dtc import BASELINE_DISCARDED, BASELINE_IMPLAUSIBLE
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.shell.cli import main
from ecu_fdi.shell.learn import command_frame, learn_frames
from ecu_fdi.shell.nvm import Nvm
from ecu_fdi.shell.replay import replay
from ecu_fdi.shell.startup import BASELINE_BLOCK, make_ecu, persist
from plant_sim.params import load_vehicle
from plant_sim.runner import PlantSession
from plant_sim.scenario import load_scenario

REPO = Path(__file__).resolve().parent.parent
DB = default_database()
CAL = load_calibration()
LEARN_S = 240.0  # healthy driving the learning gets (4 min of class C at 20 m/s)


def _drive(vehicle, duration_s: float, seed: int) -> list:
    sc = load_scenario(REPO / "scenarios" / "iso8608_c.toml")
    sc = dataclasses.replace(
        sc,
        duration_s=duration_s,
        initial_speed_mps=20.0,
        inputs=dataclasses.replace(sc.inputs, speed_profile=dataclasses.replace(sc.inputs.speed_profile, mps=(20.0,))),
    )
    session = PlantSession(sc, vehicle=vehicle, seed=seed)
    frames = []
    while not session.done:
        frames.extend(session.advance())
    return frames


def _spread(rng, ks: float, bs: float, base=None):
    v = base or load_vehicle("default")
    fk = 1.0 + rng.uniform(-ks, ks, 4)
    fb = 1.0 + rng.uniform(-bs, bs, 4)
    return dataclasses.replace(v, Ks=tuple(k * f for k, f in zip(v.Ks, fk)), Bs=tuple(b * f for b, f in zip(v.Bs, fb)))


@pytest.fixture(scope="module")
def car():
    return _spread(np.random.default_rng(20261220), 0.04, 0.08)


@pytest.fixture(scope="module")
def learn_drive(car):
    return _drive(car, LEARN_S, seed=11)


@pytest.fixture(scope="module")
def learned(learn_drive):
    return learn_frames(learn_drive, CAL)


@pytest.fixture(scope="module")
def trip(car):
    return _drive(car, 40.0, seed=12)


def _c_codes(frames, cal) -> list[str]:
    res = replay(frames, Ecu(cal, DB), keep_frames=False, monitor_residuals=False)
    return [d["dtc"] for d in res.dtcs.detections()]


def test_learned_values_are_the_cars_own(car, learned):
    assert learned.ok, learned.message
    for i in range(4):
        assert learned.values[f"Ks{i + 1}"] == pytest.approx(car.Ks[i], rel=0.005)  # the issue's +-0.5 %
        assert learned.values[f"Bs{i + 1}"] == pytest.approx(car.Bs[i], rel=0.02)  # +-2 %
    assert learned.values["m"] == pytest.approx(car.m, rel=0.005)
    # its uncertainties are in the calibration, beside the values
    u = learned.calibration.uncertainty
    assert all(0 < s < 0.005 for s in u.Ks) and all(0 < s < 0.02 for s in u.Bs)
    assert learned.calibration.baseline.calibration_id == calibration_id(CAL)


def test_spread_car_alarms_with_the_nominal_calibration_and_not_after_learning(trip, learned):
    nominal = _c_codes(trip, CAL)
    assert any(code.startswith("C1A1") for code in nominal), nominal  # spring DTCs: production spread
    assert _c_codes(trip, learned.calibration) == []


def test_too_short_a_drive_says_how_much_more_driving_is_needed(car, tmp_path, capsys):
    log = tmp_path / "short.log"
    with CandumpWriter(log) as w:
        for f in _drive(car, 20.0, seed=13):
            w.write(f)
    out = tmp_path / "car.toml"
    assert main(["learn", str(log), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "not enough excitation" in err and "more minutes" in err and "nothing written" in err
    assert "Traceback" not in err and not out.exists()


def test_learn_cli_writes_a_calibration_replay_takes(learn_drive, trip, learned, tmp_path, capsys):
    log, trip_log, out = tmp_path / "drive.log", tmp_path / "trip.log", tmp_path / "car.toml"
    for path, frames in ((log, learn_drive), (trip_log, trip)):
        with CandumpWriter(path) as w:
            for f in frames:
                w.write(f)
    assert main(["learn", str(log), "--out", str(out), "-q"]) == 0
    cal = load_calibration(out)
    assert cal.vehicle == learned.calibration.vehicle  # the file holds the same floats
    assert cal.uncertainty == learned.calibration.uncertainty
    report = tmp_path / "r.json"
    assert main(["replay", str(trip_log), "--calibration", str(out), "--report", str(report), "-q"]) == 0
    r = json.loads(report.read_text())
    assert r["detections"] == [] and r["baseline"]["source"] == "LEARNED"


def _with_commands(frames, first: str | None, last: str | None) -> list:
    p = Protector(DB, "FDI_LearnRequest")
    out = list(frames)
    if first:
        out.insert(0, command_frame(DB, p, out[0].timestamp, first))
    if last:
        out.append(command_frame(DB, p, out[-1].timestamp, last))
    return out


def _decode(frames, name):
    msg = DB.get_message_by_name(name)
    return [msg.decode(f.data, decode_choices=True) for f in frames if f.arbitration_id == msg.frame_id]


def test_online_learning_stores_the_same_baseline_as_ecu_fdi_learn(learn_drive, learned, tmp_path):
    ecu, st = make_ecu(CAL, DB, tmp_path / "nvm")
    res = replay(_with_commands(learn_drive, "Start", "Stop"), ecu, on_tick=lambda o: persist(o, st.nvm))
    stored = Baseline.from_record(Nvm(tmp_path / "nvm").read(BASELINE_BLOCK).record)
    assert stored.values == learned.baseline.values and stored.sigma == learned.baseline.sigma
    status = _decode(res.out_frames, "FDI_LearnStatus")
    assert status[0]["LS_State"] == "LEARNING" and status[0]["LS_Baseline"] == "CALIBRATION"
    assert str(status[-1]["LS_State"]) == "DONE" and str(status[-1]["LS_Baseline"]) == "LEARNED"
    assert max(s["LS_Progress_Ks1"] for s in status) == 100
    # a restart with the NvM diagnoses against it, and says so
    ecu2, st2 = make_ecu(CAL, DB, tmp_path / "nvm")
    assert st2.source == "LEARNED" and ecu2.cal.vehicle == learned.calibration.vehicle


def test_a_stored_baseline_of_another_calibration_is_discarded_with_a_dtc(learned, trip, tmp_path):
    record = dataclasses.replace(learned.baseline, calibration_id="other#000000000000").to_record()
    Nvm(tmp_path).write(BASELINE_BLOCK, record)
    ecu, st = make_ecu(CAL, DB, tmp_path)
    assert st.source == "DISCARDED" and "other#000000000000" in st.discarded
    assert ecu.cal.vehicle == CAL.vehicle  # never silently: the calibration's values, and a DTC
    res = replay(trip[:4000], ecu, monitor_residuals=False)
    assert BASELINE_DISCARDED.code in [d["dtc"] for d in res.dtcs.other_dtcs()]
    assert {str(s["LS_Baseline"]) for s in _decode(res.out_frames, "FDI_LearnStatus")} == {"DISCARDED"}


def test_a_learned_calibration_of_another_software_version_is_discarded(learned):
    info = dataclasses.replace(learned.calibration.baseline, software_version="0.0.1")
    cal = dataclasses.replace(learned.calibration, baseline=info)
    ecu, st = make_ecu(cal, DB)
    assert st.source == "DISCARDED" and "software 0.0.1" in st.discarded
    assert ecu.cal.vehicle == CAL.vehicle


def test_learning_refuses_a_worn_car_and_says_which_part(tmp_path, capsys):
    worn = _spread(np.random.default_rng(5), 0.01, 0.02)
    ks = list(worn.Ks)
    ks[1] *= 0.82  # a sagged spring: Ks2 -18 %
    frames = _drive(dataclasses.replace(worn, Ks=tuple(ks)), 150.0, seed=14)
    res = replay(_with_commands(frames, "Start", "Stop"), Ecu(CAL, DB), monitor_residuals=False)
    assert BASELINE_IMPLAUSIBLE.code in [d["dtc"] for d in res.dtcs.other_dtcs()]
    status = _decode(res.out_frames, "FDI_LearnStatus")
    assert str(status[-1]["LS_State"]) == "IMPLAUSIBLE" and str(status[-1]["LS_Baseline"]) == "CALIBRATION"
    log = tmp_path / "worn.log"
    with CandumpWriter(log) as w:
        for f in frames:
            w.write(f)
    assert main(["learn", str(log), "--out", str(tmp_path / "x.toml"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "baseline implausible: Ks2 -18 %" in err and "C1A40-64" in err


def test_clear_baseline_returns_to_the_calibration_and_erases_the_nvm(learned, trip, tmp_path):
    Nvm(tmp_path).write(BASELINE_BLOCK, learned.baseline.to_record())
    ecu, st = make_ecu(CAL, DB, tmp_path)
    assert st.source == "LEARNED"
    replay(_with_commands(trip[:2000], "ClearBaseline", None), ecu, on_tick=lambda o: persist(o, st.nvm))
    assert Nvm(tmp_path).read(BASELINE_BLOCK).record is None
    assert ecu.core.cal.vehicle == CAL.vehicle and ecu.core.control.source == "CALIBRATION"


def test_a_replayed_command_frame_is_ignored():
    p = Protector(DB, "FDI_LearnRequest")
    start = command_frame(DB, p, 0.0, "Start")
    ecu = Ecu(CAL, DB)
    ecu.on_frame(start)
    ecu.on_frame(dataclasses.replace(start, timestamp=0.001))  # the same frame again: counter repeated
    assert len(ecu.receiver.tick_input(0.0025).commands) == 1
    assert ecu.receiver.counts["counter"] == 1
