"""Each trip's load against the plant: payloads placed with ``plant_sim.params.with_payload``.

The plant carries the payloads (its body signals at the loaded CoM); the ECU knows only the
empty car (its calibration) and estimates the load from the spring forces, standing or
driving (``ecu_fdi.core.load``). Truth: the loaded plant vehicle's m, CoM shift (a, b, c, d
moved), h and inertias.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.contract.uds import TEST_FAILED
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dtc import component_dtc
from ecu_fdi.core.ecu import Ecu, FrameTicker
from ecu_fdi.core.load import LoadEstimator

CAL = load_calibration()
CAL_LOAD = dataclasses.replace(CAL, load=dataclasses.replace(CAL.load, enabled=True))
C_DTCS = {component_dtc(c).dtc for c in COMPONENTS}


def scenario(tmp_path, duration, speed, seed=6, road_class="C", steer=0.03):
    from plant_sim.scenario import load_scenario

    t_s = [2.0 * k for k in range(int(duration / 2.0) + 1)]
    delta = [(steer if speed else 0.0) * (0, 1, 0, -1)[k % 4] for k in range(len(t_s))]
    road = ", ".join(f'{{ kind = "iso8608", class = "{road_class}", seed = {seed * 10 + w % 2} }}' for w in range(4))
    torque = 8.0 if speed else 0.0
    path = tmp_path / f"load_{seed}_{duration}_{speed}.toml"
    path.write_text(
        f"""
name = "load"
duration_s = {duration}
seed = {seed}
vehicle = "default"
initial_speed_mps = {speed}
[inputs]
motor_torque_nm = [{torque}, {torque}, 0.0, 0.0]
steering = {{ t_s = {t_s}, delta_rad = {delta} }}
road = [{road}]
"""
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return load_scenario(path)


def payloads():
    from plant_sim.params import Payload

    return {
        "empty": [],
        "driver": [Payload(80.0, 0.3, 0.35, -0.15)],
        "front pair and rear middle": [
            Payload(80.0, 0.3, 0.35, -0.15),
            Payload(75.0, 0.3, -0.35, -0.15),
            Payload(120.0, -0.6, 0.0, -0.15),
        ],
        "400 kg in the boot": [Payload(400.0, -1.9, 0.0, -0.25)],
        "400 kg, left rear and front right": [Payload(300.0, -0.7, 0.45, 0.0), Payload(100.0, 0.3, -0.35, -0.2)],
    }


def drive(sc, vehicle, cal, on_tick=None):
    from plant_sim.runner import PlantSession

    ecu = Ecu(cal)
    ticker = FrameTicker(ecu)
    plant = PlantSession(sc, vehicle=vehicle)
    outs = []
    while not plant.done:
        for frame in plant.advance():
            for out in ticker.feed(frame):
                if on_tick is not None:
                    on_tick(ecu, out)
                outs.append(out)
    return ecu, outs


def truth_of(base, loaded):
    return {"m": loaded.m, "x": base.a - loaded.a, "y": base.c - loaded.c, "Ixx": loaded.Ixx, "Iyy": loaded.Iyy}


@pytest.fixture(scope="module")
def estimates(tmp_path_factory):
    from plant_sim.params import load_vehicle, with_payload

    tmp = tmp_path_factory.mktemp("load")
    base = load_vehicle("default")
    out = {}
    for name, items in payloads().items():
        car = with_payload(base, items) if items else base
        for speed in (0.0, 12.0):
            ecu, outs = drive(scenario(tmp, 5.0, speed), car, CAL_LOAD)
            out[name, speed] = (truth_of(base, car), ecu.core.load.estimate, outs, ecu)
    return out


def test_the_mass_and_the_cog_of_each_payload_within_the_targets(estimates):
    for (name, speed), (truth, est, _, _) in estimates.items():
        assert est is not None, (name, speed)
        assert abs(est.m / truth["m"] - 1.0) < 0.005, (name, speed, est.m, truth["m"])  # mass within 0.5 %
        assert abs(est.x_cg - truth["x"]) < 0.01, (name, speed, est.x_cg, truth["x"])  # CoG within 1 cm
        assert abs(est.y_cg - truth["y"]) < 0.01, (name, speed, est.y_cg, truth["y"])
        # the reported sigma covers the error
        assert abs(est.m - truth["m"]) < 4 * est.m_sigma
        assert abs(est.x_cg - truth["x"]) < 4 * est.x_sigma and abs(est.y_cg - truth["y"]) < 4 * est.y_sigma


def test_inertias_from_the_parallel_axis_theorem_within_their_sigma(estimates):
    for (name, speed), (truth, est, _, _) in estimates.items():
        for key in ("Ixx", "Iyy"):
            err = getattr(est, key) - truth[key]
            assert abs(err) < 3 * getattr(est, f"{key}_sigma") + 1e-6 * truth[key], (name, speed, key, err)
            assert abs(err) / truth[key] < 0.06, (name, speed, key, err)


def test_the_core_holds_the_tests_until_the_load_is_known_then_uses_it(estimates):
    truth, est, outs, ecu = estimates["400 kg in the boot", 12.0]
    ready = next(k for k, o in enumerate(outs) if o.load is not None)
    assert ready * CAL.ecu.dt == pytest.approx(CAL.load.window_s, abs=0.05)
    # no test completed before: the damper residuals need the body, the spring residuals its CoG
    assert not any(o.completed.any() for o in outs[:ready])  # (they run once it is known: the next test)
    v = ecu.core.residuals.vehicle
    assert v.m == pytest.approx(truth["m"], rel=0.005)
    assert v.a == pytest.approx(CAL.vehicle.a - truth["x"], abs=0.01)
    ev = ecu.core.evaluator
    assert ev._unc_body and (ev.delta_body > 0).all()
    np.testing.assert_allclose(ev.delta_body, CAL.uncertainty.z * est.relative_body_sigma(), rtol=1e-12)


def test_a_loaded_trip_with_the_load_estimated_raises_no_damper_alarm(tmp_path):
    from plant_sim.params import Payload, load_vehicle, with_payload

    base = load_vehicle("default")
    car = with_payload(base, [Payload(300.0, -1.5, 0.3, -0.2)])
    _, outs = drive(scenario(tmp_path, 20.0, 12.0, seed=8), car, CAL_LOAD)
    failed = {e.dtc for o in outs for e in o.events if e.status & TEST_FAILED}
    assert not failed & C_DTCS
    late = [o for o in outs if o.t > CAL.load.window_s + 2 * CAL.kalman.settle_s]
    assert any(o.completed[:4].all() for o in late)  # the tests held for the load run once it is known
    assert all(o.completed[4:].all() or not o.completed.any() for o in late[-200:])
    assert not any(o.alarms.any() for o in late)


def test_the_estimator_restarts_each_trip_and_ignores_invalid_data():
    est = LoadEstimator(CAL, CAL.vehicle)
    v = CAL.vehicle
    w = v.m * v.g
    L, W = v.a + v.b, v.c + v.d
    fs = [w * v.b / L * v.d / W, w * v.b / L * v.c / W, w * v.a / L * v.d / W, w * v.a / L * v.c / W]
    values = np.array([*fs] + [0.0] * 16)
    ok = np.ones(20, dtype=bool)
    bad = ok.copy()
    bad[0] = False
    for _ in range(int(CAL.load.window_s / CAL.ecu.dt) + 200):
        est.step(values, bad)
    assert not est.ready  # nothing valid, nothing learned
    for _ in range(int(CAL.load.window_s / CAL.ecu.dt) + 10):
        est.step(values, ok)
    assert est.ready
    assert est.estimate.m == pytest.approx(v.m, rel=1e-9)
    assert abs(est.estimate.x_cg) < 1e-9 and abs(est.estimate.y_cg) < 1e-9
    loaded = est.vehicle()  # no payload: the base body
    for key in ("m", "a", "b", "c", "d", "h", "Ixx", "Iyy", "Izz"):
        assert getattr(loaded, key) == pytest.approx(getattr(v, key), rel=1e-9)
    est.reset()
    assert not est.ready and est.estimate is None
