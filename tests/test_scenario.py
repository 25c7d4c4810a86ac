"""Scenario files: the shipped ones load as documented, every schema error names file + key.

Also the input functions against independent expectations: the road height is the
integral of the road speed (checked numerically), profiles interpolate linearly, fault
windows are half-open, and an ISO 8608 road has the variance of its class.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.names import COMPONENTS
from plant_sim.inputs import InputSchedule, half_step_times
from plant_sim.model import INPUT_NAMES
from plant_sim.scenario import DEFAULT_SIGMA, ISO8608_BAND, ISO8608_GD0, ISO8608_N0, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"

BASE = """\
name = "t"
duration_s = 3.0
seed = 5
[inputs]
motor_torque_nm = [95.0, 95.0, 0.0, 0.0]
steering = { t_s = [0, 1, 2], delta_rad = [0, 0.04, 0] }
road = [
  { kind = "sine", amplitude_mps = 1.0, omega_radps = 20.0 },
  { kind = "sine", amplitude_mps = 0.25, omega_radps = 30.0, phase_rad = 0.5 },
  { kind = "zero" },
  { kind = "zero" },
]
[[faults]]
component = "Ks1"
change = -0.05
start_s = 0.5
end_s = 1.5
[sensors]
noise = "default"
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    return str(info.value)


# ---- shipped scenarios ---------------------------------------------------------------------
def test_every_shipped_scenario_loads():
    files = sorted(SCENARIOS.glob("*.toml")) + sorted((SCENARIOS / "single").glob("*.toml"))
    assert len(files) >= 11
    for path in files:
        sc = load_scenario(path)
        assert sc.duration_s > 0


def test_paper_scenarios_follow_reading_section_7():
    fig16 = load_scenario(SCENARIOS / "paper_fig16.toml")
    fig17 = load_scenario(SCENARIOS / "paper_fig17.toml")
    nominal = load_scenario(SCENARIOS / "nominal.toml")
    assert [(f.component, f.change, f.start_s, f.end_s) for f in fig16.faults] == [
        ("Ks1", -0.05, 5.0, 11.5),
        ("Ks3", 0.05, 15.0, 22.0),
    ]
    assert [(f.component, f.change, f.start_s, f.end_s) for f in fig17.faults] == [
        ("Bs2", 0.15, 5.0, 10.0),
        ("Bs1", -0.05, 15.0, 21.0),
    ]
    assert nominal.faults == ()
    for sc in (fig16, fig17, nominal):
        assert sc.duration_s == 25.0
        assert sc.inputs.motor_torque_nm == (95.0, 95.0, 0.0, 0.0)
        road = sc.inputs.road
        assert [(r.kind, r.amplitude_mps, r.omega_radps) for r in road] == [
            ("sine", 1.0, 20.0),
            ("sine", 0.25, 30.0),
            ("sine", 0.3, 25.0),
            ("zero", None, None),
        ]
        assert sc.inputs == fig16.inputs  # same inputs in all three


def test_single_fault_scenarios_cover_every_component_with_road_at_every_wheel():
    seen = {}
    for path in sorted((SCENARIOS / "single").glob("*.toml")):
        sc = load_scenario(path)
        assert len(sc.faults) == 1
        fault = sc.faults[0]
        assert abs(abs(fault.change) - 0.05) < 1e-12
        assert all(r.kind != "zero" for r in sc.inputs.road)
        seen[fault.component] = path.name
    assert sorted(seen) == sorted(COMPONENTS)


# ---- errors name the file and the key --------------------------------------------------------
@pytest.mark.parametrize(
    "old, new, key, problem",
    [
        ("duration_s = 3.0", "durations_s = 3.0", "durations_s", "unknown key"),
        ("[inputs]", "[inputs]\nroads = 1", "roads", "unknown key"),
        ("duration_s = 3.0", 'duration_s = "3"', "duration_s", "expected a number"),
        ("seed = 5", "seed = 5.5", "seed", "expected an integer"),
        ("seed = 5", "seed = 5\ninitial_speed_mps = -1.0", "initial_speed_mps", "expected 0..70 m/s"),
        ('component = "Ks1"', 'component = "Ks9"', "faults[0].component", "expected one of Ks1"),
        ("end_s = 1.5", "end_s = 3.5", "faults[0].end_s", "inside the duration"),
        ("end_s = 1.5", "end_s = 0.2", "faults[0].end_s", "expected > start_s"),
        ("change = -0.05", "change = -1.0", "faults[0].change", "(-1, 10]"),
        ('{ kind = "zero" },\n]', '{ kind = "bump" },\n]', "inputs.road[3].kind", "expected one of"),
        (
            '{ kind = "zero" },\n]',
            '{ kind = "zero", amplitude_mps = 1.0 },\n]',
            "inputs.road[3].amplitude_mps",
            "not a key of road kind 'zero'",
        ),
        (
            "amplitude_mps = 1.0, omega_radps = 20.0 }",
            "amplitude_mps = 1.0 }",
            "inputs.road[0]",
            "needs key 'omega_radps'",
        ),
        ("delta_rad = [0, 0.04, 0]", "delta_rad = [0, 0.04]", "inputs.steering.delta_rad", "expected 3 values"),
        ("t_s = [0, 1, 2]", "t_s = [0, 2, 1]", "inputs.steering.t_s", "strictly increasing"),
        ('noise = "default"', 'noise = "loud"', "sensors.noise", "expected one of"),
        (
            'noise = "default"',
            'noise = "default"\nbias = { SpringForce_XX = 1.0 }',
            "sensors.bias.SpringForce_XX",
            "expected a sensor signal",
        ),
        ('noise = "default"', 'noise = "default"\nsigma = { BodyVx = -1.0 }', "sensors.sigma.BodyVx", "sigma >= 0"),
        (
            "motor_torque_nm = [95.0, 95.0, 0.0, 0.0]",
            "motor_torque_nm = [95.0, 95.0, 0.0]",
            "inputs.motor_torque_nm",
            "expected an array of 4",
        ),
        (
            "motor_torque_nm = [95.0, 95.0, 0.0, 0.0]",
            "motor_torque_nm = [95.0, 95.0, 0.0, 0.0]\nmotor_torque = { t_s = [0], nm = [[1, 1, 1, 1]] }",
            "inputs.motor_torque",
            "got both",
        ),
        (
            '{ kind = "zero" },\n]',
            '{ kind = "iso8608", class = "Z", speed_mps = 10.0 },\n]',
            "inputs.road[3].class",
            "expected one of A",
        ),
    ],
)
def test_schema_errors_name_file_key_and_problem(tmp_path, old, new, key, problem):
    assert old in BASE
    path = write(tmp_path, BASE.replace(old, new, 1))
    message = error_of(path)
    assert message.startswith(str(path) + ":"), message
    assert key in message, message
    assert problem in message, message


def test_overlapping_windows_of_one_component_are_an_error(tmp_path):
    text = BASE + '[[faults]]\ncomponent = "Ks1"\nchange = 0.1\nstart_s = 1.0\nend_s = 2.0\n'
    message = error_of(write(tmp_path, text))
    assert str(tmp_path / "s.toml") in message and "faults[1]" in message and "overlaps faults[0]" in message


def test_adjacent_windows_and_other_components_may_share_time(tmp_path):
    text = (
        BASE
        + '[[faults]]\ncomponent = "Ks1"\nchange = 0.1\nstart_s = 1.5\nend_s = 2.0\n'
        + '[[faults]]\ncomponent = "Bs2"\nchange = 0.1\nstart_s = 0.0\nend_s = 3.0\n'
    )
    sc = load_scenario(write(tmp_path, text))
    assert len(sc.faults) == 3


def test_missing_duration_and_syntax_error_and_missing_file(tmp_path):
    message = error_of(write(tmp_path, BASE.replace("duration_s = 3.0\n", "")))
    assert "missing key 'duration_s'" in message and "s.toml" in message
    message = error_of(write(tmp_path, BASE.replace("seed = 5", "seed = = 5"), "bad.toml"))
    assert "bad.toml" in message and "invalid TOML" in message and "line 3" in message
    message = error_of(tmp_path / "nope.toml")
    assert "nope.toml" in message and "not found" in message


def test_vehicle_is_resolved_relative_to_the_scenario_and_checked(tmp_path):
    message = error_of(write(tmp_path, 'vehicle = "missing.toml"\n' + BASE))
    assert "s.toml" in message and "vehicle" in message and "missing.toml" in message
    vehicle_text = (ROOT / "plant_sim" / "vehicles" / "default.toml").read_text()
    (tmp_path / "cars").mkdir()
    (tmp_path / "cars" / "mine.toml").write_text(vehicle_text.replace("m = 1400.0", "m = 1500.0"))
    sc = load_scenario(write(tmp_path, 'vehicle = "cars/mine.toml"\n' + BASE))
    assert Path(sc.vehicle_ref()) == tmp_path / "cars" / "mine.toml"
    assert load_scenario(write(tmp_path, 'vehicle = "bmw320i"\n' + BASE)).vehicle_ref() == "bmw320i"


def test_defaults_and_sigma_table():
    from plant_sim.scenario import scenario_from_table

    sc = scenario_from_table({"duration_s": 1.0})
    assert sc.vehicle == "default" and sc.step_s == 0.001 and sc.faults == ()
    assert sc.sensors.sigmas() == DEFAULT_SIGMA
    # the plant's sensor-noise table (docs/calibration.md#the-plants-sensor-noise), 1 sigma
    expect = {
        "SpringForce_FL": 10.0,
        "WheelSpeedZ_RR": 0.005,
        "BodyVx": 0.01,
        "BodyVy": 0.01,
        "BodyVz": 0.005,
        "BodyRateZ": 0.002,
        "SteerAngle": 0.0005,
        "MotorTorque_FR": 1.0,
    }
    assert all(DEFAULT_SIGMA[k] == v for k, v in expect.items())
    assert set(sc.sensors.sigmas("none").values()) == {0.0}


# ---- inputs -----------------------------------------------------------------------------------
def schedule(tmp_path: Path, text: str = BASE) -> InputSchedule:
    return InputSchedule(load_scenario(write(tmp_path, text)), INPUT_NAMES)


def test_road_height_is_the_integral_of_the_road_speed(tmp_path):
    sched = schedule(tmp_path)
    t = np.linspace(0.0, 3.0, 30001)
    v = sched.road_speed(t)
    h = sched.road_height(t)
    # independent: trapezoidal integral of the speed from 0
    integral = np.concatenate([np.zeros((1, 4)), np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], axis=0)])
    assert np.max(np.abs(h - integral)) < 1e-6
    assert np.allclose(h[0], 0.0)
    # wheel 1: speed sin(20 t), height (1 - cos 20 t)/20 between 0 and 0.1 m
    assert np.allclose(v[:, 0], np.sin(20.0 * t))
    assert h[:, 0].min() >= -1e-12 and abs(h[:, 0].max() - 0.1) < 1e-6
    assert np.allclose(v[:, 1], 0.25 * np.sin(30.0 * t + 0.5))
    assert np.all(v[:, 2:] == 0.0) and np.all(h[:, 2:] == 0.0)


def test_profiles_interpolate_linearly_and_hold_at_the_ends(tmp_path):
    text = BASE.replace(
        "motor_torque_nm = [95.0, 95.0, 0.0, 0.0]",
        "motor_torque = { t_s = [1, 2], nm = [[100, 100, 0, 0], [0, 0, 50, 50]] }",
    )
    sched = schedule(tmp_path, text)
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.9])
    u = sched.evaluate(t)
    delta = u[:, INPUT_NAMES.index("delta")]
    assert np.allclose(delta, [0.0, 0.02, 0.04, 0.02, 0.0, 0.0])
    T1 = u[:, INPUT_NAMES.index("T_1")]
    T3 = u[:, INPUT_NAMES.index("T_3")]
    assert np.allclose(T1, [100, 100, 100, 50, 0, 0]) and np.allclose(T3, [0, 0, 0, 25, 50, 50])


def test_fault_windows_are_half_open_and_bench_faults_add(tmp_path):
    sched = schedule(tmp_path)
    t = np.array([0.0, 0.4999, 0.5, 1.0, 1.4999, 1.5, 2.0])
    u = sched.evaluate(t)
    ks1 = u[:, INPUT_NAMES.index("ks_change_1")]
    assert np.allclose(ks1, [0, 0, -0.05, -0.05, -0.05, 0, 0])
    bench = np.zeros(8)
    bench[0] = 0.02  # Ks1
    bench[5] = 0.1  # Bs2
    u = sched.evaluate(t, bench)
    assert np.allclose(u[:, INPUT_NAMES.index("ks_change_1")], [0.02, 0.02, -0.03, -0.03, -0.03, 0.02, 0.02])
    assert np.allclose(u[:, INPUT_NAMES.index("bs_change_2")], 0.1)


def test_half_step_times_are_exact_multiples():
    t = half_step_times(5000, 0.001, 5)
    assert len(t) == 11 and t[0] == 5.0 and t[-1] == 5.005 and t[1] == 5.0005


ISO_TRACKS = BASE.replace(
    '{ kind = "zero" },\n  { kind = "zero" },',
    '{ kind = "iso8608", class = "C", seed = 3 },\n  { kind = "iso8608", class = "D" },',
)


def test_iso8608_track_has_the_variance_of_its_class(tmp_path):
    sched = schedule(tmp_path, ISO_TRACKS)
    track = sched.tracks.tracks[sched.tracks.wheel_track[2]]
    x = np.arange(0.0, 20000.0, 0.5)
    h = track.height(x)
    # var = integral of Gd(n0) (n/n0)^-2 dn over the band = Gd(n0) n0^2 (1/n_lo - 1/n_hi)
    n_lo, n_hi = ISO8608_BAND
    var = ISO8608_GD0["C"] * ISO8608_N0**2 * (1.0 / n_lo - 1.0 / n_hi)
    assert abs(np.std(h) / math.sqrt(var) - 1.0) < 0.15
    assert abs(h[0]) < 1e-12 and np.all(track.height(np.array([-3.0, -0.1])) == 0.0)  # starts at 0, flat before
    # the slope is the derivative of the height
    xx = np.linspace(10.0, 12.0, 20001)
    assert np.allclose(np.gradient(track.height(xx), xx)[1:-1], track.slope(xx)[1:-1], atol=1e-4)
    # the default seed of a right wheel is the scenario's + 1 (class D on RR here)
    assert sched.tracks.tracks[sched.tracks.wheel_track[3]].key == ("D", 5 + 1, 200)
    assert list(sched.tracks.wheel_track[:2]) == [-1, -1]  # the sine wheels stay time roads


def test_rear_wheel_rides_the_front_track_one_wheelbase_behind(tmp_path):
    text = BASE.replace(
        """road = [
  { kind = "sine", amplitude_mps = 1.0, omega_radps = 20.0 },
  { kind = "sine", amplitude_mps = 0.25, omega_radps = 30.0, phase_rad = 0.5 },
  { kind = "zero" },
  { kind = "zero" },
]""",
        """road = [
  { kind = "iso8608", class = "C", seed = 11 },
  { kind = "iso8608", class = "B", seed = 12 },
  { kind = "iso8608", class = "C", seed = 11 },
  { kind = "iso8608", class = "B", seed = 12 },
]""",
    )
    sched = InputSchedule(load_scenario(write(tmp_path, text)), INPUT_NAMES, wheelbase=2.54)
    tracks = sched.tracks
    assert len(tracks.tracks) == 2 and list(tracks.wheel_track) == [0, 1, 0, 1]
    s = np.linspace(0.0, 30.0, 3001)
    tracks.cover(0.0, 30.0)
    z, _ = tracks.heights(s)
    z_later, _ = tracks.heights(s + 2.54)
    # rear at s + L is the front at s (to the rounding of (s + L) - L)
    np.testing.assert_allclose(z_later[:, 2:], z[:, :2], rtol=0, atol=1e-14)
    assert np.all(z[s < 2.54, 2:] == 0.0)  # the rear wheels start on the flat before the track
    # the interpolation (1 cm nodes, cubic Hermite with exact slopes) against the exact wave sums
    exact = np.stack([tracks.tracks[0].height(s), tracks.tracks[1].height(s)], axis=1)
    assert np.max(np.abs(z[:, :2] - exact)) < 1e-8
    # and the same outside the node window (exact fallback), and for any window
    tracks.cover(100.0, 110.0)
    z2, _ = tracks.heights(s)
    assert np.max(np.abs(z2 - z)) < 1e-8
    tracks.cover(0.0, 5.0)
    z3, _ = tracks.heights(s[:200])
    np.testing.assert_array_equal(z3, z[:200])  # nodes never depend on the window


def test_deprecated_time_road_keys_warn_and_are_ignored(tmp_path):
    text = BASE.replace(
        '{ kind = "zero" },\n  { kind = "zero" },',
        '{ kind = "iso8608", class = "C", speed_mps = 10.0, seed = 3 },\n'
        '  { kind = "iso8608", class = "C", speed_mps = 10.0, seed = 3, delay_s = 0.25 },',
    )
    path = write(tmp_path, text)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sc = load_scenario(path)
    messages = sorted(str(w.message) for w in caught if w.category is FutureWarning)
    assert len(messages) == 3  # speed_mps twice, delay_s once, each naming the file and the key
    assert all(m.startswith(f"{path}: inputs.road[") and "deprecated and ignored" in m for m in messages)
    assert any("road[3].delay_s" in m for m in messages)
    sched = InputSchedule(sc, INPUT_NAMES, wheelbase=2.54)
    assert list(sched.tracks.wheel_track) == [-1, -1, 0, 0]  # one track: speed and delay play no part
