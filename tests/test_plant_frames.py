"""docs/contract.md#sensor-frames: the plant's frames decode, their counter and CRC check, they arrive at
the DBC cycle time in simulated time, and the sensor model does what it says.

Independent expectations: cantools decodes with the DBC (not our encoder), E2E is checked
with ``ecu_fdi.contract.e2e.check``, the cycle times come from the DBC attribute, the quantisation
bound is half the DBC scale, and the noise statistics are those of N(bias, sigma^2) plus
uniform quantisation error (variance scale^2 / 12). Seeds are fixed; a failing case is
reproduced by rerunning the same test.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.dbc import cycle_time_s, default_database
from ecu_fdi.contract.e2e import E2EStatus, Protector, check, counter_of, e2e_spec
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import SENSOR_NODES
from plant_sim.runner import PlantSession
from plant_sim.scenario import DEFAULT_SIGMA, scenario_from_table
from plant_sim.truth import load_truth

DB = default_database()
SENSOR_MESSAGES = [m for m in DB.messages if set(m.senders) & set(SENSOR_NODES)]


def scenario(duration: float = 1.5, noise: str = "default", seed: int = 3, faults=(), bias=None, sigma=None):
    table = {
        "name": "test",
        "duration_s": duration,
        "seed": seed,
        "inputs": {
            "motor_torque_nm": [95.0, 95.0, 0.0, 0.0],
            "steering": {"t_s": [0.0, 0.5, 1.0], "delta_rad": [0.0, 0.04, 0.0]},
            "road": [
                {"kind": "sine", "amplitude_mps": 1.0, "omega_radps": 20.0},
                {"kind": "sine", "amplitude_mps": 0.25, "omega_radps": 30.0},
                {"kind": "sine", "amplitude_mps": 0.3, "omega_radps": 25.0},
                {"kind": "zero"},
            ],
        },
        "faults": [dict(f) for f in faults],
        "sensors": {"noise": noise, "bias": bias or {}, "sigma": sigma or {}},
    }
    return scenario_from_table(table, "test")


def run(session: PlantSession) -> list[Frame]:
    frames = []
    while not session.done:
        frames.extend(session.advance())
    return frames


def decode_all(frames: list[Frame]) -> dict[str, list[tuple[float, dict]]]:
    by_msg = defaultdict(list)
    for f in frames:
        msg = DB.get_message_by_frame_id(f.arbitration_id)
        by_msg[msg.name].append((f.timestamp, msg.decode(f.data, decode_choices=False)))
    return by_msg


@pytest.fixture(scope="module")
def default_run():
    session = PlantSession(
        scenario(faults=[{"component": "Ks1", "change": -0.05, "start_s": 0.5, "end_s": 1.0}]), record_truth=True
    )
    frames = run(session)
    return session, frames


def test_every_frame_decodes_and_passes_e2e(default_run):
    _, frames = default_run
    last: dict[int, int] = {}
    specs = {m.frame_id: e2e_spec(DB, m) for m in SENSOR_MESSAGES}
    for f in frames:
        msg = DB.get_message_by_frame_id(f.arbitration_id)
        assert msg in SENSOR_MESSAGES and not f.is_extended_id and len(f.data) == msg.length
        msg.decode(f.data)  # raises on a bad frame
        assert check(specs[f.arbitration_id], f.data, last.get(f.arbitration_id)) is E2EStatus.OK
        last[f.arbitration_id] = counter_of(f.data)
    assert set(last) == {m.frame_id for m in SENSOR_MESSAGES}


def test_frames_arrive_at_the_dbc_cycle_time_in_simulated_time(default_run):
    session, frames = default_run
    duration = session.scenario.duration_s
    times = defaultdict(list)
    for f in frames:
        times[f.arbitration_id].append(f.timestamp)
    for m in SENSOR_MESSAGES:
        period = cycle_time_s(m)
        ts = np.array(times[m.frame_id])
        assert len(ts) == math.floor(duration / period + 1e-9) + 1, m.name
        assert ts[0] == 0.0 and abs(ts[-1] - duration) < 1e-9
        assert np.allclose(np.diff(ts), period, rtol=0, atol=1e-9), m.name
    # frames are emitted in time order, all 5 ms messages at the same instants
    stamps = [f.timestamp for f in frames]
    assert stamps == sorted(stamps)


def test_noise_none_reproduces_the_exact_truth_within_quantisation():
    session = PlantSession(scenario(noise="none"), record_truth=True)
    decoded = decode_all(run(session))
    truth = session.truth()
    index = {round(t, 6): i for i, t in enumerate(truth.t)}
    checked = 0
    for m in SENSOR_MESSAGES:
        for s in m.signals:
            if s.name.startswith("E2E_"):
                continue
            for t, values in decoded[m.name]:
                exact = truth.output(s.name)[index[round(t, 6)]]
                assert s.minimum <= exact <= s.maximum  # nothing clipped in this scenario
                assert abs(values[s.name] - exact) <= 0.5 * s.scale + 1e-9, (s.name, t)
                checked += 1
    assert checked > 5000


def test_seeded_noise_is_reproducible_and_the_seed_matters():
    a = run(PlantSession(scenario(duration=0.5), seed=11))
    b = run(PlantSession(scenario(duration=0.5), seed=11))
    c = run(PlantSession(scenario(duration=0.5), seed=12))
    assert [f.data for f in a] == [f.data for f in b]
    assert [f.data for f in a] != [f.data for f in c]


def test_noise_std_and_bias_match_the_configuration():
    bias = {"SpringForce_FL": 25.0, "BodyVx": -0.02, "BodyRateZ": 0.01}
    sigma = {"BodyVz": 0.02}
    session = PlantSession(scenario(duration=2.0, seed=21, bias=bias, sigma=sigma), record_truth=True)
    decoded = decode_all(run(session))
    truth = session.truth()
    index = {round(t, 6): i for i, t in enumerate(truth.t)}
    expected_sigma = {**DEFAULT_SIGMA, **sigma}
    for m in SENSOR_MESSAGES:
        for s in m.signals:
            if s.name.startswith("E2E_"):
                continue
            rows = decoded[m.name]
            err = np.array([v[s.name] - truth.output(s.name)[index[round(t, 6)]] for t, v in rows])
            n = len(err)
            sd = math.sqrt(expected_sigma[s.name] ** 2 + s.scale**2 / 12.0)
            # sample std: relative standard error 1/sqrt(2n); allow 5 of them
            assert abs(err.std(ddof=1) / sd - 1.0) < 5.0 / math.sqrt(2 * n), (s.name, err.std(), sd)
            # sample mean: the bias, within 5 standard errors
            assert abs(err.mean() - bias.get(s.name, 0.0)) < 5.0 * sd / math.sqrt(n), (s.name, err.mean())


def test_values_are_clipped_to_the_dbc_range():
    session = PlantSession(
        scenario(duration=0.2, noise="none", bias={"SpringForce_FL": 50_000.0, "WheelSpeedZ_RR": -20.0})
    )
    decoded = decode_all(run(session))
    sf = DB.get_message_by_name("CORNER_FL").get_signal_by_name("SpringForce_FL")
    wz = DB.get_message_by_name("CORNER_RR").get_signal_by_name("WheelSpeedZ_RR")
    assert {v["SpringForce_FL"] for _, v in decoded["CORNER_FL"]} == {sf.maximum}
    assert {v["WheelSpeedZ_RR"] for _, v in decoded["CORNER_RR"]} == {wz.minimum}


def test_chunking_does_not_change_the_frames():
    faults = [{"component": "Bs3", "change": 0.1, "start_s": 0.2, "end_s": 0.6}]
    one = run(PlantSession(scenario(duration=0.8, faults=faults), chunk_samples=1))
    many = run(PlantSession(scenario(duration=0.8, faults=faults), chunk_samples=37))
    assert [(f.timestamp, f.arbitration_id, f.data) for f in one] == [
        (f.timestamp, f.arbitration_id, f.data) for f in many
    ]


# ---- bench fault injection -----------------------------------------------------------------
class Bench:
    """The bench side: protected HIL_FaultInject frames."""

    def __init__(self) -> None:
        self.msg = DB.get_message_by_name("HIL_FaultInject")
        self.protector = Protector(DB, self.msg)

    def frame(self, component: int, change: float, active: bool) -> Frame:
        data = self.protector.encode({"FI_Component": component, "FI_Change": change, "FI_Active": int(active)})
        return Frame(0.0, self.msg.frame_id, data, False)


def advance_to(session: PlantSession, t: float) -> None:
    while session.t < t - 1e-9:
        session.advance()


def test_bench_fault_applies_from_its_instant_and_adds_to_the_scenario():
    sc = scenario(
        duration=1.0, noise="none", faults=[{"component": "Ks2", "change": -0.05, "start_s": 0.5, "end_s": 1.0}]
    )
    session = PlantSession(sc, record_truth=True)
    bench = Bench()
    advance_to(session, 0.3)
    assert session.handle_frame(bench.frame(2, 0.10, True))  # Ks2 +10 % from t = 0.3
    advance_to(session, 0.7)
    assert session.handle_frame(bench.frame(2, 0.0, False))  # removed at t = 0.7
    run(session)
    truth = session.truth()
    t = truth.t
    ks2 = truth.fault_of("Ks2")
    expect = np.where(t > 0.3 + 1e-9, 0.10, 0.0) + np.where((t >= 0.5) & (t < 1.0), -0.05, 0.0)
    expect = np.where(t > 0.7 + 1e-9, np.where((t >= 0.5) & (t < 1.0), -0.05, 0.0), expect)
    assert np.allclose(ks2, expect)
    # Hooke's law with the changed rate: Fs = Ks2 (1 + change) (s_2 - s_free_2)
    v = session.vehicle
    stiffness = truth.output("SpringForce_FR") / (truth.state_of("s_2") - v.s_free()[1])
    assert np.allclose(stiffness, v.Ks[1] * (1.0 + expect), rtol=1e-9)
    assert len(truth.bench_events) == 2 and np.allclose(truth.bench_events[:, 0], [0.3, 0.7])


def test_bench_frames_are_e2e_checked():
    session = PlantSession(scenario(duration=0.3, noise="none"))
    bench = Bench()
    session.advance()
    good = bench.frame(5, 0.2, True)
    assert session.handle_frame(good)
    assert not session.handle_frame(good)  # repeated counter: rejected
    bad = bench.frame(6, 0.2, True)
    corrupt = Frame(0.0, bad.arbitration_id, bytes([bad.data[0] ^ 0xFF]) + bad.data[1:], False)
    assert not session.handle_frame(corrupt)  # CRC error: rejected
    assert session.bench[COMPONENT_BS2] == 0.0 and session.bench[COMPONENT_BS1] == 0.2
    assert session.handle_frame(bench.frame(6, -0.1, True))  # the counter moved on: OK_SOME_LOST accepted
    assert session.handle_frame(bench.frame(0, 0.0, False))  # component 0, inactive: clear all
    assert not session.bench.any()
    assert not session.handle_frame(Frame(0.0, 0x110, bytes(8), False))  # not a bench frame: ignored
    statuses = [e.status for e in session.bench_events]
    assert statuses[1] == "rejected: E2E repeated" and statuses[2] == "rejected: E2E error"
    assert session.stats()["bench_rejected"] == 2


COMPONENT_BS1, COMPONENT_BS2 = 4, 5


def test_truth_file_round_trip(tmp_path: Path, default_run):
    session, _ = default_run
    path = session.write_truth(tmp_path / "truth.npz")
    truth = load_truth(path)
    mem = session.truth()
    assert np.array_equal(truth.t, mem.t) and np.array_equal(truth.state, mem.state)
    assert truth.state_names[:3] == ("X", "Y", "Z") and truth.components[0] == "Ks1"
    assert truth.vehicle == session.vehicle and truth.scenario_name == "test"
    assert truth.output("BodyAccel").shape == (len(truth), 3)
    assert np.allclose(truth.fault_of("Ks1"), np.where((truth.t >= 0.5) & (truth.t < 1.0), -0.05, 0.0))
    # exact compression speed = wheel speed - corner speed (the convention of the preamble)
    assert np.allclose(
        truth.output("CompressionSpeed_FL"), truth.output("WheelSpeedZ_FL") - truth.output("CornerSpeedZ_FL")
    )
    assert truth.sigma["SpringForce_FL"] == 10.0 and truth.noise == "default"
    # the road speed column is the scenario's: sin(20 t) at wheel 1
    assert np.allclose(truth.road_speed[:, 0], np.sin(20.0 * truth.t))


def test_truth_rows_are_aligned_in_time():
    """Finite differences of the recorded signals over ``t`` match the recorded exact derivatives.

    An off-by-one between the time column and the states (or a chunk boundary error) would
    shift the signals by one 5 ms sample and break this by far more than the tolerance.
    """
    session = PlantSession(scenario(duration=1.0, noise="none"), record_truth=True, chunk_samples=7)
    run(session)
    truth = session.truth()
    t = truth.t
    assert np.allclose(np.diff(t), session.sample_period)
    inner = slice(2, -2)

    def close(derivative: np.ndarray, signal: np.ndarray, rel: float) -> bool:
        numeric = np.gradient(signal, t)  # central differences, O(dt^2)
        return np.max(np.abs(numeric - derivative)[inner]) < rel * np.max(np.abs(derivative))

    for i, corner in enumerate(("FL", "FR", "RL", "RR"), start=1):
        assert close(truth.output(f"SpringForceRate_{corner}"), truth.output(f"SpringForce_{corner}"), 0.02), corner
        assert close(truth.output(f"CompressionSpeed_{corner}"), truth.state_of(f"s_{i}"), 0.02), corner
    accel = truth.output("BodyAccel")
    for j, name in enumerate(("BodyVx", "BodyVy", "BodyVz")):
        assert close(accel[:, j], truth.output(name), 0.05), name


def test_reading_the_truth_mid_run_changes_nothing():
    a = PlantSession(scenario(duration=0.6), record_truth=True)
    b = PlantSession(scenario(duration=0.6), record_truth=True)
    frames_a = []
    while not a.done:
        frames_a += a.advance()
        if a.k in (0, 3, 20, 21, 77):
            assert len(a.truth()) == a.k + 1
    frames_b = run(b)
    assert [f.data for f in frames_a] == [f.data for f in frames_b]
    assert np.array_equal(a.truth().state, b.truth().state) and np.array_equal(a.truth().t, b.truth().t)
