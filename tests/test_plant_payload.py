"""Payloads and per-corner wheels (docs/plant.md#payloads): statics, inertias, validation.

Expectations are computed here by hand (force and moment balance, the parallel-axis
theorem), independently of ``with_payload``.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from ecu_fdi.contract.errors import ConfigError
from plant_sim import model as M
from plant_sim.params import (
    RK4_REAL_LIMIT,
    STABLE_LOAD_FACTOR,
    VEHICLES_DIR,
    Payload,
    load_vehicle,
    v_reg_min,
    with_payload,
)
from plant_sim.runner import PlantSession
from plant_sim.scenario import load_scenario

CORNERS = ("FL", "FR", "RL", "RR")


@pytest.fixture(scope="module")
def car():
    return load_vehicle("default")


def static_outputs(p):
    out = M.outputs(M.initial_state(p), M.make_input(), p)
    return np.array([out[f"SpringForce_{c}"] for c in CORNERS]), np.array([out[f"TyreLoad_{c}"] for c in CORNERS])


def test_parallel_axis_inertias_by_hand(car):
    q1 = Payload(100.0, -1.5, 0.2, 0.1, Ixx=3.0, Iyy=4.0, Izz=5.0)
    q2 = Payload(50.0, 0.4, -0.5, -0.2)
    p = with_payload(car, [q1, q2])
    M_ = 1400.0 + 150.0
    xc, yc, zc = (100 * -1.5 + 50 * 0.4) / M_, (100 * 0.2 + 50 * -0.5) / M_, (100 * 0.1 + 50 * -0.2) / M_
    assert (p.m, p.a, p.b, p.c, p.d, p.h) == pytest.approx((M_, 1.14 - xc, 1.40 + xc, 0.75 - yc, 0.75 + yc, 0.75 + zc))
    ixx = (
        900
        + 1400 * (yc**2 + zc**2)
        + 3
        + 100 * ((0.2 - yc) ** 2 + (0.1 - zc) ** 2)
        + 50 * ((-0.5 - yc) ** 2 + (-0.2 - zc) ** 2)
    )
    iyy = (
        2000
        + 1400 * (xc**2 + zc**2)
        + 4
        + 100 * ((-1.5 - xc) ** 2 + (0.1 - zc) ** 2)
        + 50 * ((0.4 - xc) ** 2 + (-0.2 - zc) ** 2)
    )
    izz = (
        2420
        + 1400 * (xc**2 + yc**2)
        + 5
        + 100 * ((-1.5 - xc) ** 2 + (0.2 - yc) ** 2)
        + 50 * ((0.4 - xc) ** 2 + (-0.5 - yc) ** 2)
    )
    assert (p.Ixx, p.Iyy, p.Izz) == pytest.approx((ixx, iyy, izz), rel=1e-12)
    # the corners stay on the body: the wheelbase and track do not move
    assert p.wheelbase == pytest.approx(car.wheelbase) and p.c + p.d == pytest.approx(car.c + car.d)
    assert with_payload(car, []) is car and with_payload(car, [Payload(0.0, 1.0, 0.0, 0.0)]) is car


@pytest.mark.parametrize(
    "payload",
    [Payload(400.0, -1.6, 0.6, 0.2), Payload(250.0, 0.6, -0.6, -0.3), Payload(120.0, -0.9, 0.0, 0.0)],
    ids=["boot-400kg", "front-seat", "rear-bench"],
)
def test_static_spring_forces_carry_the_load_and_centre_on_the_new_com(car, payload):
    p = with_payload(car, [payload])
    fs, fz = static_outputs(p)
    g = car.g
    assert fs.sum() == pytest.approx((car.m + payload.mass_kg) * g, rel=1e-12)
    assert fz.sum() == pytest.approx((car.m + payload.mass_kg + sum(car.mu)) * g, rel=1e-12)
    # their moments put the CoM where with_payload says, in the unloaded body frame
    x_corner = np.array([car.a, car.a, -car.b, -car.b])
    y_corner = np.array([car.c, -car.d, car.c, -car.d])
    m_tot = car.m + payload.mass_kg
    assert (fs @ x_corner) / fs.sum() == pytest.approx(payload.mass_kg * payload.x_m / m_tot, abs=1e-12)
    assert (fs @ y_corner) / fs.sum() == pytest.approx(payload.mass_kg * payload.y_m / m_tot, abs=1e-12)
    # and it is an equilibrium: two seconds at rest, nothing moves
    table = np.tile(M.make_input(), (2 * 2000 + 1, 1))
    x0 = M.initial_state(p)
    x_end, _ = M.integrate(x0, 0.0, 1e-3, 2000, table, p.to_array())
    assert np.max(np.abs(x_end - x0)) < 1e-9


def test_payloads_anywhere_in_the_cabin_and_boot_are_accepted(car):
    for mass, x, y, z in itertools.product(
        (0.0, 200.0, 400.0), (-1.6, -1.2, -0.9, 0.0, 0.6), (-0.6, 0.0, 0.6), (-0.3, 0.2)
    ):
        for base in (car, load_vehicle("bmw320i")):
            p = with_payload(base, [Payload(mass, x, y, z)])
            p.validate("loaded")  # no refusal: the heavy corners included
            assert p.v_reg == base.v_reg  # the floor rises with the load inside the plant instead


def test_a_heavy_corner_stays_rk4_stable_at_25x_load(car):
    """The load-proportional slip floor: the 400 kg boot load at 2.5x its static loads, at rest."""
    loaded = with_payload(car, [Payload(400.0, -1.6, 0.6, 0.2)])
    assert v_reg_min(loaded) > loaded.v_reg  # a fixed floor would be unstable here
    p = dataclasses.replace(loaded, mu_road=loaded.mu_road * STABLE_LOAD_FACTOR)  # slip stiffness of 2.5x load
    x0 = M.initial_state(p)
    u = M.make_input()
    n = M.N_STATES
    jac = np.empty((n, n))
    for j in range(n):
        dx = np.zeros(n)
        dx[j] = 1e-6
        jac[:, j] = (M.f(0.0, x0 + dx, u, p) - M.f(0.0, x0 - dx, u, p)) / 2e-6
    z = np.linalg.eigvals(jac) * 1e-3
    assert np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24).max() <= 1.0 + 1e-9
    assert np.abs(z.real).max() < RK4_REAL_LIMIT


def test_per_corner_unsprung_mass_and_tyre_stiffness_set_the_static_wheel_loads(car):
    mu = (76.0, 84.0, 79.0, 81.0)
    kt = (180000.0, 220000.0, 195000.0, 205000.0)
    p = dataclasses.replace(car, mu=mu, Kt=kt)
    fs, fz = static_outputs(p)
    fs0, fz0 = static_outputs(car)
    np.testing.assert_allclose(fs, fs0, rtol=1e-12)  # the springs carry the same sprung loads
    np.testing.assert_allclose(fz - fz0, (np.array(mu) - 80.0) * car.g, rtol=1e-9, atol=1e-9)
    # each wheel centre sits its own tyre deflection above the road
    s = M.initial_state(p)[M.IS : M.IS + 4]
    np.testing.assert_allclose(s, car.R - fz / np.array(kt) - car.h, rtol=1e-12)
    arr = p.to_array()
    assert list(arr[M.P_MU : M.P_MU + 4]) == list(mu) and list(arr[M.P_KT : M.P_KT + 4]) == list(kt)


def test_vehicle_file_takes_a_number_or_four_corners(tmp_path):
    text = (VEHICLES_DIR / "default.toml").read_text()
    path = tmp_path / "v.toml"
    path.write_text(text.replace("mu = 80.0 ", "mu = [78.0, 82.0, 80.0, 80.0] "))
    assert load_vehicle(path).mu == (78.0, 82.0, 80.0, 80.0)
    assert load_vehicle("default").Kt == (200000.0,) * 4
    path.write_text(text.replace("Kt = 200000.0", "Kt = [2e5, 2e5, 2e5]"))
    with pytest.raises(ConfigError, match=r"v\.toml: Kt: .*4 values"):
        load_vehicle(path)


BASE = """\
name = "p"
duration_s = 1.0
[inputs]
speed_profile = { t_s = [0], mps = [10] }
"""


@pytest.mark.parametrize(
    ("table", "key", "what"),
    [
        ("mass_kg = 80.0\nx_m = 0.0\ny_m = 0.0\nz_m = 0.0\nweight = 1.0", "payload[0]", "unknown key 'weight'"),
        ("mass_kg = -5.0\nx_m = 0.0\ny_m = 0.0\nz_m = 0.0", "payload[0].mass_kg", "expected a mass of 0..5000 kg"),
        ("mass_kg = 80.0\nx_m = 0.0\ny_m = 9.0\nz_m = 0.0", "payload[0].y_m", "expected a position"),
        ("mass_kg = 80.0\nx_m = 0.0\ny_m = 0.0", "payload[0]", "missing key 'z_m'"),
        ("mass_kg = 80.0\nx_m = 0.0\ny_m = 0.0\nz_m = 0.0\nIxx = -1.0", "payload[0].Ixx", "expected a finite inertia"),
        ("mass_kg = 5000.0\nx_m = -4.0\ny_m = 0.0\nz_m = 0.0", "payload", "expected the loaded CoM between the wheels"),
    ],
)
def test_bad_payload_is_a_config_error_naming_file_and_key(tmp_path, table, key, what):
    path = tmp_path / "s.toml"
    path.write_text(BASE + "\n[[payload]]\n" + table + "\n")
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and key in msg and what in msg, msg


def test_scenario_payload_loads_the_plant(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        BASE.replace("duration_s = 1.0", "duration_s = 1.0\ninitial_speed_mps = 10.0")
        + "\n[[payload]]\nmass_kg = 400.0\nx_m = -1.4\ny_m = 0.0\nz_m = 0.0\n"
        + "\n[[payload]]\nmass_kg = 75.0\nx_m = 0.1\ny_m = 0.35\nz_m = 0.1\n"
    )
    sc = load_scenario(path)
    session = PlantSession(sc, noise="none", record_truth=True)
    session.run()
    base = load_vehicle("default")
    assert session.vehicle == with_payload(base, sc.payload)
    assert session.vehicle.m == pytest.approx(1875.0)
    # a campaign's vehicle (here: the same car, dispersed unsprung masses) gets the payload on top
    dispersed = dataclasses.replace(base, mu=(80.0, 82.0, 78.0, 80.0))
    other = PlantSession(sc, noise="none", vehicle=dispersed)
    assert other.vehicle == with_payload(dispersed, sc.payload)
    truth = session.truth()
    fs = np.stack([truth.outputs[f"SpringForce_{c}"] for c in CORNERS], axis=1)
    assert fs.sum(axis=1).mean() == pytest.approx(1875.0 * 9.81, rel=0.01)
