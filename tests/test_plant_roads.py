"""Roads over travelled distance and the driver model (docs/plant.md).

Physics-based and seeded: the rear wheels ride the front tracks one wheelbase behind, a
car braked to standstill stands still on a constant road, a stop and a restart follow the
speed profile, hard braking and a lane change at speed run, and the diagnoser's reduced
body equations stay exact with the driver's wheel torques (braking included).
"""

from __future__ import annotations

import numpy as np
import pytest

from ecu_fdi.contract.names import CHANNELS, CORNERS
from ecu_fdi.core.calibration import VehicleNominal
from ecu_fdi.core.residuals import residuals_exact
from plant_sim import model as M
from plant_sim.params import load_vehicle
from plant_sim.runner import PlantSession
from plant_sim.scenario import load_scenario

ROADS = """road = [
  { kind = "iso8608", class = "C", seed = 11 },
  { kind = "iso8608", class = "C", seed = 12 },
  { kind = "iso8608", class = "C", seed = 11 },
  { kind = "iso8608", class = "C", seed = 12 },
]"""


def scenario(tmp_path, body: str, duration: float, extra: str = "", road_class: str = "C"):
    path = tmp_path / "s.toml"
    roads = ROADS.replace('"C"', f'"{road_class}"')
    path.write_text(f'name = "t"\nduration_s = {duration}\nseed = 4\n{extra}\n[inputs]\n{body}\n{roads}\n')
    return load_scenario(path)


def run(sc, chunk_samples: int = 20):
    session = PlantSession(sc, noise="none", record_truth=True, chunk_samples=chunk_samples)
    session.run()
    return session, session.truth()


@pytest.fixture(scope="module")
def stop_and_go(tmp_path_factory):
    """0 -> 15 m/s, hold, brake at 6 m/s^2 to a stop, stand 4 s, restart to 8 m/s."""
    sc = scenario(
        tmp_path_factory.mktemp("stop"),
        "speed_profile = { t_s = [0, 5, 6, 8.5, 13, 16], mps = [0, 15, 15, 0, 0, 8] }\n"
        "steering = { t_s = [0], delta_rad = [0] }",
        17.0,
    )
    return run(sc)


def col(truth, name):
    return truth.input[:, truth.input_names.index(name)]


def test_rear_wheel_sees_the_front_height_one_wheelbase_later(stop_and_go):
    session, truth = stop_and_go
    L = session.vehicle.wheelbase
    s = truth.outputs["PathLength"]
    zf, zr = col(truth, "zr_1"), col(truth, "zr_3")
    assert np.ptp(zf) > 0.02  # a real class C road under the wheels
    # the front wheel's height as a function of travelled distance, sampled densely while moving
    moving = np.r_[True, np.diff(s) > 1e-6]
    order = np.argsort(s[moving])
    s_f, z_f = s[moving][order], zf[moving][order]
    # the rear wheel at time t is where the front wheel was when the car had travelled L less:
    # pairs of samples whose distances differ by L to within 1 mm (slopes are below 5 %)
    target = s - L
    j = np.clip(np.searchsorted(s_f, target), 1, len(s_f) - 1)
    j = np.where(np.abs(s_f[j - 1] - target) < np.abs(s_f[j] - target), j - 1, j)
    pair = (np.abs(s_f[j] - target) < 1e-3) & (s > L + 1.0)
    assert pair.sum() > 50
    assert np.max(np.abs(zr[pair] - z_f[j[pair]])) < 1e-4
    # and exactly the same track function (no time delay, no speed): against the exact wave sum
    track = session.inputs.tracks.tracks[0]
    assert np.max(np.abs(zr - track.height(s - L))) < 1e-8
    assert np.max(np.abs(zf - track.height(s))) < 1e-8
    assert np.all(zr[s < L] == 0.0)  # before the rear wheels reach the track start, flat ground


def test_braked_to_standstill_the_car_stands_still_on_a_constant_road(stop_and_go):
    _, truth = stop_and_go
    t, o = truth.t, truth.outputs
    vx = o["BodyVx"]
    decel = -np.array([a[0] for a in o["BodyAccel"]])
    braking = (t > 6.5) & (t < 8.0)
    assert decel[braking].mean() == pytest.approx(6.0, rel=0.1)  # the driver follows the 6 m/s^2 ramp
    torque = np.stack([o[f"MotorTorque_{c}"] for c in CORNERS], axis=1)
    assert torque[braking].max() < 0.0 and torque[braking].min() > -2000.0  # braking: every wheel, negative
    still = (t >= 10.0) & (t < 13.0)  # three seconds stopped
    assert np.max(np.abs(vx[still])) < 1e-3 and vx.min() > -1e-3  # never backwards
    z = truth.input[:, [truth.input_names.index(f"zr_{i}") for i in range(1, 5)]]
    # the road stands still under a stopped car (the brakes hold it viscously: micrometres of creep)
    assert np.ptp(z[still], axis=0).max() < 1e-5
    assert np.ptp(o["PathLength"][still]) < 1e-3
    assert np.abs(truth.road_speed[still]).max() < 1e-5
    # then it starts again and follows the profile
    assert vx[np.searchsorted(t, 16.5)] == pytest.approx(8.0, abs=0.5)
    assert np.all(np.abs(torque[(t > 13.0) & (t < 14.0)].sum(axis=1)) > 0.0)


def test_path_length_and_road_speed_are_consistent(stop_and_go):
    _, truth = stop_and_go
    t, s, o = truth.t, truth.outputs["PathLength"], truth.outputs
    # s' is the forward ground speed (straight ahead: the body's vx up to the pitch)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (o["PathSpeed"][1:] + o["PathSpeed"][:-1]) * np.diff(t))])
    assert np.max(np.abs(s - integral)) < 1e-3
    assert np.max(np.abs(o["PathSpeed"] - o["BodyVx"])) < 0.02 * np.abs(o["BodyVx"]).max()
    # the recorded vertical road speed is the time derivative of the road height (checked while
    # slow, where 200 Hz samples resolve the shortest waves: 2.83 cycles/m at < 3 m/s)
    z = col(truth, "zr_2")
    slow = (t > 13.0) & (t < 14.0)
    vz = truth.road_speed[slow, 1]
    assert np.abs(vz).max() > 0.02
    assert np.max(np.abs(np.gradient(z, t)[slow] - vz)) < 0.05 * np.abs(vz).max()


def test_a_braking_car_sees_the_profile_slow_down(stop_and_go):
    _, truth = stop_and_go
    t, vs = truth.t, np.abs(truth.road_speed[:, 0])
    fast = (t > 5.0) & (t < 6.0)
    slow = (t > 8.0) & (t < 8.5)
    assert vs[slow].mean() < 0.3 * vs[fast].mean()


def test_chunking_never_changes_the_run(tmp_path):
    sc = scenario(tmp_path, "speed_profile = { t_s = [0, 1, 2], mps = [12, 12, 4] }", 2.0, "initial_speed_mps = 12.0")
    _, a = run(sc, chunk_samples=20)
    _, b = run(sc, chunk_samples=3)
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.input, b.input)


def test_hard_braking_and_a_lane_change_at_speed_run(tmp_path):
    sc = scenario(
        tmp_path,
        "speed_profile = { t_s = [0, 3, 7], mps = [30, 30, 6] }\n"
        "steering = { t_s = [0, 0.5, 1.0, 1.5, 2.0], delta_rad = [0, 0.012, 0, -0.012, 0] }",
        8.0,
        'initial_speed_mps = 30.0\nvehicle = "bmw320i"',
        road_class="B",  # a motorway
    )
    _, truth = run(sc)
    o = truth.outputs
    assert np.all(np.isfinite(truth.state))
    assert np.abs(o["BodyVy"]).max() > 0.1 and np.abs(o["BodyRateZ"]).max() > 0.05  # a real lane change
    decel = -np.array([a[0] for a in o["BodyAccel"]])
    assert decel[(truth.t > 4.0) & (truth.t < 6.5)].mean() == pytest.approx(6.0, rel=0.1)
    assert min(o[f"TyreLoad_{c}"].min() for c in CORNERS) > 0.0


def test_body_equations_stay_exact_with_driver_torques_payload_and_distance_roads(tmp_path):
    """docs/method.md#force-transmission: the residuals vanish on the plant's exact signals."""
    sc = scenario(
        tmp_path,
        "speed_profile = { t_s = [0, 1.5, 3], mps = [14, 14, 4] }\n"
        "steering = { t_s = [0, 0.5, 1.5], delta_rad = [0, 0.03, 0] }",
        3.0,
        "initial_speed_mps = 14.0\n[[payload]]\nmass_kg = 300.0\nx_m = -1.4\ny_m = 0.3\nz_m = 0.1\n",
    )
    session, truth = run(sc)
    p, o = session.vehicle, truth.outputs
    nominal = VehicleNominal(
        m=p.m, Ixx=p.Ixx, Iyy=p.Iyy, Izz=p.Izz, a=p.a, b=p.b, c=p.c, d=p.d, h=p.h, R=p.R,
        Ks=tuple(p.Ks), Bs=tuple(p.Bs), Cx=p.Cx, rho=p.rho, A=p.A, g=p.g,
    )  # fmt: skip
    sig = {k: o[k] for k in CHANNELS}
    acc, aacc = o["BodyAccel"], o["BodyAngAccel"]
    der = {f"SpringForce_{c}": o[f"SpringForceRate_{c}"] for c in CORNERS}
    der.update(BodyVx=acc[:, 0], BodyVy=acc[:, 1], BodyVz=acc[:, 2], BodyRateX=aacc[:, 0], BodyRateY=aacc[:, 1])
    r = residuals_exact(sig, der, nominal)
    torque = np.stack([o[f"MotorTorque_{c}"] for c in CORNERS], axis=1)
    assert torque.min() < -300.0  # the run brakes hard: the pitch equation sees the brake torques
    v = np.stack([o[f"CompressionSpeed_{c}"] for c in CORNERS], axis=1)
    scale = np.r_[np.sqrt((v**2).mean(axis=0)), np.full(3, np.sqrt((v**2).mean()) * max(p.Bs))]
    assert np.all(np.max(np.abs(r), axis=0) < 1e-9 * scale)


def test_driver_never_reverses_the_wheels_at_a_standstill_target():
    p = load_vehicle("default")
    x = M.initial_state(p)
    u = M.make_input(v_target=0.0)
    table = np.tile(u, (2 * 3000 + 1, 1))
    _, traj = M.integrate(x, 0.0, 1e-3, 3000, table, p.to_array())
    # held: nothing moves beyond rounding (the standstill brake is viscous and never drives)
    assert np.abs(traj[:, M.IOM : M.IOM + 4]).max() < 1e-9 and np.abs(traj[:, M.IVX]).max() < 1e-9
