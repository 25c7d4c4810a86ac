"""Baseline learning against the plant: a car off its calibration, learned from healthy driving.

The car is drawn (seeded) with the production spread of the brief, springs +-4 % and dampers
+-8 % uniform around the calibration's ``[vehicle]``, driven by the plant on an ISO 8608
class C road at 12 m/s with a slow slalom, and learned through the core
(``DiagnoserCore.start_learning`` / ``stop_learning``) from the frames the plant sends,
ticked by :class:`~ecu_fdi.core.ecu.FrameTicker` as in replay. Truth: the plant's own Ks, Bs.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.ecu import Ecu, FrameTicker
from ecu_fdi.core.learning import PARAMS, LearnResult, implausible

CAL = load_calibration()


def drive_scenario(tmp_path, duration, road_class="C", speed=12.0, seed=5, steer=0.03, torque=8.0, noise="default"):
    """A plant scenario: a random road under all four wheels, a slalom, a torque that holds the speed."""
    from plant_sim.scenario import load_scenario

    t_s = [2.0 * k for k in range(int(duration / 2.0) + 1)]
    delta = [steer * (0, 1, 0, -1)[k % 4] for k in range(len(t_s))]
    road = ", ".join(f'{{ kind = "iso8608", class = "{road_class}", seed = {seed * 10 + w % 2} }}' for w in range(4))
    text = f"""
name = "drive"
duration_s = {duration}
seed = {seed}
vehicle = "default"
initial_speed_mps = {speed}
[inputs]
motor_torque_nm = [{torque}, {torque}, 0.0, 0.0]
steering = {{ t_s = {t_s}, delta_rad = {delta} }}
road = [{road}]
[sensors]
noise = "{noise}"
"""
    path = tmp_path / f"drive_{seed}_{duration}.toml"
    path.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return load_scenario(path)


def spread_car(seed, ks=0.04, bs=0.08):
    from plant_sim.params import load_vehicle

    rng = np.random.default_rng(seed)
    v = load_vehicle("default")
    return dataclasses.replace(
        v,
        Ks=tuple(float(k) for k in np.array(v.Ks) * (1 + rng.uniform(-ks, ks, 4))),
        Bs=tuple(float(b) for b in np.array(v.Bs) * (1 + rng.uniform(-bs, bs, 4))),
    )


def learn(scenario, vehicle, cal=CAL):
    """Drive the plant into an ECU that learns; the LearnResult and the per-tick progress."""
    from plant_sim.runner import PlantSession

    ecu = Ecu(cal)
    ticker = FrameTicker(ecu)
    ecu.core.start_learning()
    plant = PlantSession(scenario, vehicle=vehicle)
    progress = []
    while not plant.done:
        for frame in plant.advance():
            for out in ticker.feed(frame):
                progress.append(out.learning)
    return ecu.core.stop_learning(), progress, ecu


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    car = spread_car(3)
    result, progress, ecu = learn(drive_scenario(tmp_path_factory.mktemp("learn"), 180.0, seed=3), car)
    return car, result, progress, ecu


def test_a_spread_car_is_learned_within_the_targets_in_three_minutes_of_class_c(learned):
    car, res, _, _ = learned
    ks_err = np.array(res.value[:4]) / np.array(car.Ks) - 1.0
    bs_err = np.array(res.value[4:8]) / np.array(car.Bs) - 1.0
    assert res.identified[:8].all() and res.complete, res.message
    assert (np.abs(ks_err) < 0.005).all(), ks_err  # target: every spring within 0.5 %
    assert (np.abs(bs_err) < 0.02).all(), bs_err  # target: dampers within 2 %
    # the reported sigma is honest: every error within 4 sigma
    assert (np.abs(np.r_[ks_err, bs_err]) < 4 * res.rel_sigma[:8] + 1e-4).all()
    # the empty car's body: the mass from the static load, the inertias from the drive
    np.testing.assert_allclose(res.value[8:], [CAL.vehicle.m, CAL.vehicle.Ixx, CAL.vehicle.Iyy], rtol=0.03)
    assert res.message == "baseline complete: every parameter identified"
    assert implausible(res, CAL.vehicle) == []  # a +-4 % / +-8 % car is within production tolerance


def test_the_result_gives_the_vehicle_and_its_uncertainty(learned):
    car, res, _, _ = learned
    v = res.vehicle(CAL.vehicle)
    np.testing.assert_allclose(v.Ks, car.Ks, rtol=0.005)
    np.testing.assert_allclose(v.Bs, car.Bs, rtol=0.02)
    assert (v.a, v.b, v.h, v.R) == (CAL.vehicle.a, CAL.vehicle.b, CAL.vehicle.h, CAL.vehicle.R)
    unc = res.uncertainty()
    assert set(unc) == {"Ks", "Bs", "m", "Ixx", "Iyy"}
    assert all(s <= CAL.learning.target_sigma_Ks for s in unc["Ks"])
    # a learned damper is never trusted to better than the floor that covers its bias
    assert all(s == CAL.learning.sigma_floor_Bs for s in unc["Bs"])
    # it is what the calibration's [uncertainty] table takes
    table = dataclasses.replace(CAL.uncertainty, Ks=tuple(unc["Ks"]), Bs=tuple(unc["Bs"]), m=unc["m"])
    table.validate("uncertainty")


def test_progress_is_reported_every_tick_and_grows_to_one(learned):
    _, res, progress, ecu = learned
    assert all(p is not None and p.shape == (len(PARAMS),) for p in progress)
    p = np.array(progress)
    assert ((p >= 0) & (p <= 1)).all()
    assert (np.diff(p[:, :8], axis=0) >= -0.05).all()  # information only grows (the noise level moves it a little)
    np.testing.assert_array_equal(p[-1], res.progress)
    assert ecu.core.learning_progress() is None  # stopped


def test_a_too_short_drive_says_how_much_more_and_what_kind(tmp_path):
    res, _, _ = learn(drive_scenario(tmp_path, 15.0, seed=4), spread_car(4))
    assert not res.complete
    assert res.message.startswith("not enough excitation: ")
    lacking = [n for n, ok in zip(res.names, res.identified, strict=True) if not ok]
    assert lacking and set(lacking) & {"Bs3", "Bs4"}  # the rear dampers need the most driving
    for line in res.messages():
        name, rest = line.split(": ", 1)
        k = PARAMS.index(name)
        assert rest.startswith(f"{100 * res.progress[k]:.0f} % of the information needed; drive about ")
        assert "more minutes on a class B-C road" in rest
    # a parameter not identified keeps its nominal value and is only known to its production tolerance
    k = PARAMS.index(lacking[0])
    assert res.value[k] == res.nominal[k]
    unc = res.uncertainty()
    flat = [*unc["Ks"], *unc["Bs"], unc["m"], unc["Ixx"], unc["Iyy"]]
    assert flat[k] >= res.tolerance[k] / res.z


def test_implausible_names_what_is_beyond_the_production_tolerance():
    n = 11
    nominal = np.array([*CAL.vehicle.Ks, *CAL.vehicle.Bs, CAL.vehicle.m, CAL.vehicle.Ixx, CAL.vehicle.Iyy])
    theta = np.zeros(n)
    theta[1], theta[6], theta[8] = -0.18, 0.20, 0.05
    ident = np.ones(n, dtype=bool)
    ident[10] = False
    res = LearnResult(
        names=PARAMS,
        value=nominal * (1 + theta),
        rel_sigma=np.full(n, 0.001),
        identified=ident,
        progress=np.ones(n),
        theta=theta,
        nominal=nominal,
        driven_s=600.0,
        minutes_left=np.zeros(n),
        tolerance=np.array([0.08] * 4 + [0.15] * 4 + [0.10, 0.20, 0.20]),
    )
    assert implausible(res, CAL.vehicle) == ["Ks2 -18 %", "Bs3 +20 %"]


def test_learning_is_off_by_default_and_stop_without_start_is_an_error():
    ecu = Ecu(CAL)
    assert ecu.core.learning_progress() is None
    with pytest.raises(RuntimeError):
        ecu.core.stop_learning()


def test_the_calibration_takes_the_baseline_record_and_the_uncertainty_table(tmp_path):
    from ecu_fdi.contract.errors import ConfigError
    from ecu_fdi.core.calibration import DEFAULT_CALIBRATION

    text = DEFAULT_CALIBRATION.read_text()
    assert load_calibration().baseline is None
    record = """
[baseline]
calibration_id = "VIN123-2026-01"
software_version = "0.2.0"
learned_from = ["drive1.log", "drive2.log"]
[baseline.nominal]
Ks = [35000.0, 35000.0, 30000.0, 30000.0]
Bs = [2500.0, 2500.0, 2000.0, 2000.0]
m = 1400.0
Ixx = 900.0
Iyy = 2000.0
"""
    path = tmp_path / "learned.toml"
    path.write_text(text + record)
    cal = load_calibration(path)
    assert cal.baseline.calibration_id == "VIN123-2026-01"
    assert cal.baseline.learned_from == ("drive1.log", "drive2.log")
    assert cal.baseline.nominal.Ks == (35000.0, 35000.0, 30000.0, 30000.0)
    for old, bad in (('"VIN123-2026-01"', '""'), ("m = 1400.0", "m = -1400.0")):
        path.write_text(text + record.replace(old, bad))
        with pytest.raises(ConfigError):
            load_calibration(path)
    path.write_text(text.replace("Ks = [0.0, 0.0, 0.0, 0.0]\nBs", "Ks = [0.001, 0.001, 0.6, 0.001]\nBs"))
    with pytest.raises(ConfigError, match="uncertainty.Ks"):
        load_calibration(path)
    path.write_text(text.replace("sub_window_s = 0.5", "sub_window_s = 3.0"))
    with pytest.raises(ConfigError, match="load.sub_window_s"):
        load_calibration(path)
