"""Real dampers: the plant's asymmetric, digressive, temperature-dependent characteristic and
the ECU's learned one (docs/plant.md#dampers, docs/method.md#nonlinear-dampers).

Plant: the curve of ``plant_sim/vehicles/nonlinear.toml`` and its worn variants, checked
against the documented numbers (rebound stronger than compression, the slope dropping beyond
the knee, the force never feeding energy in, -0.3 %/K of force, a fault scaling the whole curve).

ECU: the residuals with a ``[vehicle.damper]`` shape vanish on the exact truth of the
nonlinear plant, and their shape regressors identify the curve; then end to end (plant ->
frames -> ECU, the in-process path of tests/test_learn.py): the baseline learned with the
characteristic keeps the healthy car silent on roads and speeds it was not learned on, while
the best linear Bs does not; a damper worn by 30 % is found and sized. Seeds are fixed; every
figure below was measured on those seeds.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_paper_consistency import fit, magnitudes, nominal_of, rms, signals, simulate

from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.names import CHANNELS, CORNERS
from ecu_fdi.core.baseline import (
    Baseline,
    apply_baseline,
    baseline_of,
    calibration_id,
    discard_baseline,
)
from ecu_fdi.core.calibration import DEFAULT_CALIBRATION, SHAPE_SLOPES, DamperShape, load_calibration
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.core.learnctl import baseline_from_result
from ecu_fdi.core.residuals import (
    ResidualGenerator,
    residuals_exact,
    sensitivities_exact,
    shape_sensitivities_exact,
)
from ecu_fdi.core.signature import FSM
from ecu_fdi.shell.learn import calibration_text, learn_frames
from ecu_fdi.shell.replay import replay
from plant_sim import model as M
from plant_sim.params import DamperCurve, load_vehicle
from plant_sim.runner import PlantSession
from plant_sim.scenario import load_scenario

CAL = load_calibration()
NL_CAL = load_calibration(DEFAULT_CALIBRATION.parent / "nonlinear.toml")
NL = load_vehicle("nonlinear")
SPEEDS = np.linspace(-1.5, 1.5, 3001)


def damper_force(vehicle, sd, bs_change=0.0):
    """The compiled plant's damper forces at compression speeds ``sd`` (all four corners alike)."""
    n = len(sd)
    x = np.tile(M.initial_state(vehicle), (n, 1))
    x[:, M.ISD : M.ISD + 4] = np.asarray(sd)[:, None]
    u = M.make_input(bs_change=(bs_change,) * 4)
    out = M.outputs(x, u, vehicle)
    return np.stack([out[f"DamperForce_{c}"] for c in CORNERS], axis=1)


# -- the plant's characteristic ---------------------------------------------------------------


def test_the_healthy_curve_has_the_documented_values():
    """Front damper (Bs 2500 N s/m): 0.6 / 1.4 of Bs up to the knees 0.08 / 0.12 m/s, 0.25 / 0.55 beyond."""
    F = damper_force(NL, np.array([0.05, 0.08, 0.5, -0.05, -0.12, -0.5]))[:, 0]
    expected = [
        1500 * 0.05,
        1500 * 0.08,
        1500 * 0.08 + 625 * 0.42,  # 383 N at 0.5 m/s in compression
        -3500 * 0.05,
        -3500 * 0.12,
        -(3500 * 0.12 + 1375 * 0.38),  # 943 N at 0.5 m/s in rebound
    ]
    np.testing.assert_allclose(F, expected, rtol=1e-12)


@pytest.mark.parametrize("name", ["nonlinear", "nonlinear_worn_oil_rl", "nonlinear_worn_valve_fr"])
def test_rebound_is_stronger_than_compression_and_the_curve_is_digressive(name):
    v = load_vehicle(name)
    pos = SPEEDS[SPEEDS > 0]
    Fc = damper_force(v, pos)
    Fr = -damper_force(v, -pos)
    assert (Fr > Fc).all()  # asymmetric: at every speed, rebound (extension) pulls harder
    d = v.damper
    for k in range(4):
        # digressive: the slope beyond the knee is below the low-speed one, in both directions
        for sign, knee in ((1, d.knee_compression_mps[k]), (-1, d.knee_rebound_mps[k])):
            lo = sign * np.diff(damper_force(v, sign * np.array([0.2, 0.8]) * knee)[:, k])[0] / (0.6 * knee)
            hi = sign * np.diff(damper_force(v, sign * np.array([1.5 * knee, 1.5 * knee + 0.3]))[:, k])[0] / 0.3
            assert 0 < hi < 0.7 * lo, (k, sign, lo, hi)


@pytest.mark.parametrize("change", [0.0, -0.3, 0.4])
def test_the_damper_only_dissipates(change):
    for name in ("nonlinear", "nonlinear_worn_oil_rl", "nonlinear_worn_valve_fr"):
        F = damper_force(load_vehicle(name), SPEEDS, change)
        assert (F * SPEEDS[:, None] >= 0.0).all()
        assert (np.diff(F, axis=0) > 0.0).all()  # the force grows with the speed: no negative damping


def test_a_fault_scales_the_whole_curve():
    F0 = damper_force(NL, SPEEDS)
    np.testing.assert_allclose(damper_force(NL, SPEEDS, -0.3), 0.7 * F0, rtol=1e-12, atol=1e-12)


def test_the_force_drifts_with_the_oil_temperature():
    hot = dataclasses.replace(NL, damper=dataclasses.replace(NL.damper, temperature_C=(60.0, 60.0, 20.0, 90.0)))
    ratio = damper_force(hot, SPEEDS[SPEEDS != 0]) / damper_force(NL, SPEEDS[SPEEDS != 0])
    np.testing.assert_allclose(ratio, np.broadcast_to([0.88, 0.88, 1.0, 0.79], ratio.shape), rtol=1e-12)


def test_the_default_vehicle_keeps_its_linear_damper():
    v = load_vehicle("default")
    assert v.damper is None
    np.testing.assert_array_equal(damper_force(v, SPEEDS), SPEEDS[:, None] * np.array(v.Bs))


def test_the_plant_runs_the_curve_and_dissipates_on_a_rough_road(tmp_path):
    sc = _scenario(tmp_path, 6.0, "D", 20.0, 3)
    s = PlantSession(sc, vehicle=NL, seed=3, record_truth=True)
    while not s.done:
        s.advance()
    tr = s.truth()
    sd = np.stack([tr.state_of(f"sd_{i + 1}") for i in range(4)], axis=1)
    F = np.stack([tr.outputs[f"DamperForce_{c}"] for c in CORNERS], axis=1)
    assert np.abs(sd).max() > 0.3 and (sd > NL.damper.knee_compression_mps[0]).any()  # beyond the knees
    assert (F * sd >= 0.0).all()
    expected = np.stack([NL.Bs[k] * NL.damper.shape(sd[:, k], k) for k in range(4)], axis=1)
    np.testing.assert_allclose(F, expected, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize(
    "bad,key",
    [
        ("compression = -0.6", "damper.compression"),
        ("knee_rebound_mps = [0.12, 0.12, 0.0, 0.12]", "damper.knee_rebound_mps"),
        ("temperature_C = 500.0", "damper.temperature_C"),
        ("reference_temperature_C = 20.0\nvalve = 3", "valve"),
    ],
)
def test_a_bad_damper_table_is_refused_with_its_key(tmp_path, bad, key):
    from plant_sim.params import VEHICLES_DIR

    text = (VEHICLES_DIR / "nonlinear.toml").read_text()
    first = bad.split(" =")[0]
    lines = [ln for ln in text.splitlines() if not ln.startswith(first + " =")]
    path = tmp_path / "bad.toml"
    path.write_text("\n".join(lines) + "\n" + bad + "\n")
    with pytest.raises(ConfigError, match=key):
        load_vehicle(path)


# -- the ECU's model of the characteristic -------------------------------------------------------


def shape_of(curve: DamperCurve, Bs) -> tuple[DamperShape, tuple[float, ...]]:
    """The ECU's shape and Bs equal to a plant curve (normalised: Bs the mean low-speed rate)."""
    s = [0.5 * (c + r) for c, r in zip(curve.compression, curve.rebound, strict=True)]
    norm = {k: tuple(e / f for e, f in zip(getattr(curve, k), s, strict=True)) for k in SHAPE_SLOPES}
    shape = DamperShape(curve.knee_compression_mps, curve.knee_rebound_mps, **norm)
    return shape, tuple(b * f for b, f in zip(Bs, s, strict=True))


def test_the_nonlinear_calibration_is_the_default_one_plus_the_damper_table():
    from ecu_fdi.contract.config import to_table

    a, b = to_table(CAL), to_table(NL_CAL)
    damper = b["vehicle"].pop("damper")
    assert a.pop("name") != b.pop("name") and a == b
    assert set(damper) == {"knee_compression_mps", "knee_rebound_mps", *SHAPE_SLOPES}
    assert NL_CAL.vehicle.damper.is_linear  # the slopes start linear: learned per car
    np.testing.assert_array_equal(NL_CAL.vehicle.damper.g(SPEEDS, 2), SPEEDS)


@pytest.mark.parametrize(
    "old,new,key",
    [
        ("compression = [1.0, 1.0, 1.0, 1.0]", "compression = [1.2, 1.0, 1.0, 1.0]", "vehicle.damper.rebound"),
        ("rebound_high = [1.0, 1.0, 1.0, 1.0]", "rebound_high = [1.0, 0.0, 1.0, 1.0]", "vehicle.damper.rebound_high"),
        ("knee_rebound_mps = [0.12, 0.12, 0.12, 0.12]", "", "missing key 'knee_rebound_mps'"),
        ("knee_rebound_mps = [0.12, 0.12, 0.12, 0.12]", "knee_rebound_mps = [0.12]", "vehicle.damper.knee_rebound"),
    ],
)
def test_a_bad_damper_shape_is_refused_with_its_key(tmp_path, old, new, key):
    text = (DEFAULT_CALIBRATION.parent / "nonlinear.toml").read_text()
    assert old in text
    path = tmp_path / "cal.toml"
    path.write_text(text.replace(old, new))
    with pytest.raises(ConfigError, match=key):
        load_calibration(path)


@pytest.fixture(scope="module")
def nl_truth():
    out = simulate(NL, np.zeros(8))
    shape, Bs = shape_of(NL.damper, NL.Bs)
    exact = dataclasses.replace(nominal_of(NL), Bs=Bs, damper=shape)
    return out, exact


def test_exact_residuals_vanish_with_the_curve_and_not_with_a_linear_damper(nl_truth):
    out, nominal = nl_truth
    sig, der = signals(out)
    mag = magnitudes(out, nominal)
    r = residuals_exact(sig, der, nominal)
    assert np.all(np.abs(r).max(axis=0) < 1e-9 * mag)
    linear = residuals_exact(sig, der, dataclasses.replace(nominal, damper=None))
    assert np.all(rms(linear[:, 4:]) > 0.05 * mag[4:])  # one Bs is 5..30 % of the force off
    # a uniform change of one damper's curve: r = S theta with S = C Bs g(v), the fault's column
    for k in range(4, 8):
        theta = np.zeros(8)
        theta[k] = -0.3
        sig, der = signals(simulate(NL, theta))
        r = residuals_exact(sig, der, nominal)
        assert np.array_equal(rms(r) > 1e-3 * mag, FSM[:, k])
        assert np.all(np.abs(r - sensitivities_exact(sig, nominal) @ theta).max(axis=0) < 1e-9 * mag)


def _stream(out, cal, every=5):
    vals = np.stack([out[c] for c in CHANNELS], axis=1)[every - 1 :: every]
    gen = ResidualGenerator(cal)
    ones = np.ones(len(CHANNELS), dtype=bool)
    n = vals.shape[0]
    R, S, G, U = np.zeros((n, 7)), np.zeros((n, 7, 8)), np.zeros((n, 3, 16)), np.zeros((n, 7), dtype=bool)
    for i in range(n):
        s = gen.step(vals[i], ones, ones)
        R[i], S[i], U[i] = s.r, s.S, s.usable
        G[i] = s.G.reshape(3, 16)
    t = out["t"][every - 1 :: every]
    return R, S, G, U, t > cal.kalman.settle_s + 0.5


def test_streaming_residuals_follow_the_curve_and_their_shape_regressors_identify_it(nl_truth):
    out, nominal = nl_truth
    # the right curve: small residuals, and r = S theta identifies nothing. Measured 4e-4 of the force
    # (1e-5 for a linear damper): the curve's kinks at the knees and at 0 cost the quadrature its order
    R, S, G, U, sel = _stream(out, dataclasses.replace(CAL, vehicle=nominal))
    assert U[sel].all()
    assert np.all(rms(R[sel, 4:]) < 1e-3 * magnitudes(out, nominal)[4:])
    np.testing.assert_allclose(fit(R, S, sel), 0.0, atol=1e-3)  # measured: within 2e-4
    # the curve unknown (a linear shape with the right knees): the residuals are the curve's error,
    # exactly linear in the weights' changes delta = w_true - w, and G finds them
    lin = dataclasses.replace(nominal, damper=dataclasses.replace(NL_CAL.vehicle.damper, **_ones()))
    R, S, G, U, sel = _stream(out, dataclasses.replace(CAL, vehicle=lin))
    delta = np.linalg.lstsq(G[sel].reshape(-1, 16), R[sel, 4:].reshape(-1), rcond=None)[0]
    true = (np.array(nominal.damper.weights()) - np.array(lin.damper.weights())).reshape(-1)
    np.testing.assert_allclose(delta, true, atol=0.01)  # measured: within 0.005 (the kinks, as above)
    # G is the streaming form of the exact shape sensitivities, with which r = G delta holds exactly
    sig, der = signals(out)
    r = residuals_exact(sig, der, lin)
    Gx = shape_sensitivities_exact(sig, lin).reshape(len(out["t"]), 7, 16)
    assert np.all(np.abs(r - Gx @ true).max(axis=0) < 1e-9 * magnitudes(out, nominal))


def _ones():
    return {k: (1.0,) * 4 for k in SHAPE_SLOPES}


def test_a_linear_shape_gives_the_linear_residuals(nl_truth):
    """All slopes 1 is g(v) = v: the generator with a shape table computes what the linear one does."""
    out = simulate(load_vehicle("default"), np.zeros(8), t_end=1.5)
    vals = np.stack([out[c] for c in CHANNELS], axis=1)[4::5]
    ones = np.ones(len(CHANNELS), dtype=bool)
    a, b = ResidualGenerator(CAL), ResidualGenerator(NL_CAL)
    for v in vals:
        sa, sb = a.step(v, ones, ones), b.step(v, ones, ones)
        np.testing.assert_allclose(sb.r, sa.r, rtol=1e-9, atol=1e-9 * (1 + np.abs(sa.r).max()))
        np.testing.assert_allclose(sb.S, sa.S, rtol=1e-9, atol=1e-9 * (1 + np.abs(sa.S).max()))
        assert (sb.usable == sa.usable).all()
    assert a.bank_g is None and b.bank_g is not None


# -- the baseline record -------------------------------------------------------------------


def test_the_calibration_id_holds_the_knees_not_the_slopes():
    learned_shape = dataclasses.replace(NL_CAL.vehicle.damper, compression=(0.6,) * 4, rebound=(1.4,) * 4)
    other = dataclasses.replace(NL_CAL, vehicle=dataclasses.replace(NL_CAL.vehicle, damper=learned_shape))
    assert calibration_id(other) == calibration_id(NL_CAL) != calibration_id(CAL)
    knees = dataclasses.replace(NL_CAL.vehicle.damper, knee_rebound_mps=(0.1,) * 4)
    assert calibration_id(dataclasses.replace(NL_CAL, vehicle=dataclasses.replace(NL_CAL.vehicle, damper=knees))) != (
        calibration_id(NL_CAL)
    )


def test_a_baseline_with_a_shape_round_trips_and_an_old_record_still_loads():
    values = {**{f"Ks{i}": k for i, k in enumerate(CAL.vehicle.Ks, 1)}, **{f"Bs{i}": 2400.0 for i in range(1, 5)}}
    values.update(m=1400.0, Ixx=900.0, Iyy=2000.0)
    sigma = dict.fromkeys(values, 0.01)
    shape = {"compression": (0.6,) * 4, "rebound": (1.4,) * 4, "compression_high": (0.25,) * 4}
    shape["rebound_high"] = (0.55,) * 4
    b = Baseline(values, sigma, calibration_id(NL_CAL), "9.9", ("drive.log",), shape)
    record = json.loads(json.dumps(b.to_record()))
    assert Baseline.from_record(record) == b
    cal = apply_baseline(NL_CAL, b)
    assert cal.vehicle.damper.compression == (0.6,) * 4 and cal.vehicle.damper.knee_rebound_mps == (0.12,) * 4
    assert baseline_of(cal) == b
    back = discard_baseline(cal)  # the calibration's own (linear) shape again
    assert back.vehicle.damper == NL_CAL.vehicle.damper and back.vehicle.Bs == NL_CAL.vehicle.Bs
    # a record written before dampers had shapes: it loads, the calibration keeps its own shape
    del record["damper_shape"]
    old = Baseline.from_record(record)
    assert old.shape is None and apply_baseline(NL_CAL, old).vehicle.damper == NL_CAL.vehicle.damper
    record["damper_shape"] = {"compression": [0.6] * 4}
    with pytest.raises(ConfigError, match="damper_shape"):
        Baseline.from_record(record)
    record["damper_shape"] = {k: [0.6, 0.6, -0.1, 0.6] for k in SHAPE_SLOPES}
    with pytest.raises(ConfigError, match="damper_shape"):
        Baseline.from_record(record)
    with pytest.raises(ConfigError, match="no \\[vehicle.damper\\]"):
        apply_baseline(CAL, b)  # a shape needs a calibration with knees


# -- end to end: learn the healthy car, drive it elsewhere, wear a damper ------------------------


def _scenario(tmp_path, duration, road_class, speed, seed, faults=""):
    """Random roads of one class under all four wheels (rear on the front tracks), a slow slalom, a
    driver holding the speed."""
    road = ", ".join(f'{{ kind = "iso8608", class = "{road_class}", seed = {seed * 10 + w % 2} }}' for w in range(4))
    t_s = [2.0 * k for k in range(int(duration / 2.0) + 1)]
    delta = [0.02 * (0, 1, 0, -1)[k % 4] for k in range(len(t_s))]
    path = tmp_path / f"drive_{road_class}_{speed:g}_{seed}.toml"
    path.write_text(
        f"""
name = "drive"
duration_s = {duration}
seed = {seed}
vehicle = "default"
initial_speed_mps = {speed}
[inputs]
speed_profile = {{ t_s = [0.0], mps = [{speed}] }}
steering = {{ t_s = {t_s}, delta_rad = {delta} }}
road = [{road}]
{faults}
[sensors]
noise = "default"
"""
    )
    return load_scenario(path)


def _drive(vehicle, scenario, seed):
    session = PlantSession(scenario, vehicle=vehicle, seed=seed)
    frames = []
    while not session.done:
        frames.extend(session.advance())
    return frames


def _detections(frames, cal):
    return replay(frames, Ecu(cal), keep_frames=False, monitor_residuals=False).dtcs.detections()


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """3 minutes of class C at 20 m/s on the healthy nonlinear car, learned twice: with the
    characteristic (nonlinear.toml) and with one Bs per damper (default.toml)."""
    frames = _drive(NL, _scenario(tmp_path_factory.mktemp("learn"), 180.0, "C", 20.0, 11), 11)
    return learn_frames(frames, NL_CAL), learn_frames(frames, CAL)


@pytest.fixture(scope="module")
def calibrations(learned):
    shaped, linear = learned
    # the linear learning is refused (implausible, below); its best Bs are applied anyway, to compare
    best_linear = apply_baseline(CAL, baseline_from_result(linear.result, CAL, "test"))
    return shaped.calibration, best_linear


def test_the_characteristic_is_learned_from_healthy_driving(learned, tmp_path):
    shaped, linear = learned
    assert shaped.ok, shaped.message
    r = shaped.result
    truth = np.array([[0.6, 1.4, 0.25, 0.55]] * 4)
    # measured: the slopes beyond the knees within 0.012; the low-speed ones 0.05..0.08 more asymmetric
    # than the plant's (compression 0.52..0.55 for 0.6), 2..4 of their sigmas: errors in variables, the
    # hinge functions are evaluated on the measured speeds, whose noise (about 7 mm/s per tick) blurs
    # the kink at v = 0 (without sensor noise the same drive gives every slope within 0.003). The
    # learned curve is the one that predicts the force from the speeds the ECU measures.
    assert np.all(np.abs(r.shape[:, :2] - truth[:, :2]) < 0.12), r.shape
    assert np.all(np.abs(r.shape[:, 2:] - truth[:, 2:]) < 0.03), r.shape
    assert np.all(r.shape_sigma[:, 2:] < 0.015) and np.all(r.shape_sigma[:, :2] < 0.06)
    np.testing.assert_allclose(shaped.calibration.vehicle.Bs, NL.Bs, rtol=0.03)  # measured: within 1.5 %
    # the learned calibration names its curve and reads back as it was written
    path = tmp_path / "car.toml"
    path.write_text(calibration_text(shaped.calibration, shaped))
    back = load_calibration(path)
    assert back.vehicle == shaped.calibration.vehicle and not back.vehicle.damper.is_linear
    assert back.baseline.nominal.damper == NL_CAL.vehicle.damper
    # one coefficient per damper cannot be this car: its least-squares Bs are 42..46 % low
    assert linear.state == "IMPLAUSIBLE" and linear.refused and all(t < -0.35 for t in linear.result.theta[4:8])


@pytest.mark.parametrize("road_class,speed,seed", [("A", 25.0, 15), ("D", 20.0, 17)])
def test_the_healthy_nonlinear_car_stays_silent_with_its_learned_characteristic_only(
    calibrations, tmp_path, road_class, speed, seed
):
    """Learned on class C at 20 m/s; driven on a smooth highway (low speeds: the low-speed slopes) and a
    bad road (high speeds). Measured: no DTC with the curve; the best linear Bs raises 3 Bs1 DTCs on each."""
    shaped, best_linear = calibrations
    frames = _drive(NL, _scenario(tmp_path, 40.0, road_class, speed, seed), seed)
    assert _detections(frames, shaped) == []
    wrong = _detections(frames, best_linear)
    # a damper DTC, or Bs1's candidate set (C1A30-92: five body channels share its column)
    assert wrong and all(d["dtc"].startswith(("C1A2", "C1A30")) for d in wrong), wrong


def test_a_damper_worn_by_30_percent_is_found_and_sized(calibrations, tmp_path):
    """Bs3 (RL) -30 % from 10 s to 35 s: every episode is C1A22-92 (Bs3), the first within 3 s of the
    onset; measured: one episode held to the end by the sequential tests, estimate -0.296 (before
    them, five detect-and-clear episodes of the windows, -0.28..-0.35; the best linear Bs: one late
    episode, -0.46)."""
    shaped, _ = calibrations
    fault = '[[faults]]\ncomponent = "Bs3"\nchange = -0.3\nstart_s = 10.0\nend_s = 35.0\n'
    frames = _drive(NL, _scenario(tmp_path, 40.0, "C", 20.0, 21, fault), 21)
    det = _detections(frames, shaped)
    # every episode names Bs3: its own DTC, or the candidate set C1A30-92 {Bs3} while a sensor's
    # column matches (docs/method.md#sensor-faults); the estimates are its own DTC's
    assert det and all(d["component"] == "Bs3" and d["dtc"] in ("C1A22-92", "C1A30-92") for d in det), det
    own = [d for d in det if d["dtc"] == "C1A22-92"]
    assert own and 10.0 < det[0]["detected_s"] < 13.0
    est = np.array([d["estimated_change"] for d in own if d["estimated_change"] is not None])
    assert len(est) >= 1 and np.all(np.abs(est + 0.3) < 0.06), est
    assert abs(est.mean() + 0.3) < 0.03, est


@pytest.mark.parametrize(
    "vehicle,dtc,component",
    [("nonlinear_worn_oil_rl", "C1A22-92", "Bs3"), ("nonlinear_worn_valve_fr", "C1A21-92", "Bs2")],
)
def test_a_worn_damper_of_another_shape_is_found(calibrations, tmp_path, vehicle, dtc, component):
    """Oil loss on RL (the high-speed and rebound force lost most) and a worn valve on FR (the low-speed
    force lost most): each found at its corner only; measured as one scale, about -0.36 and -0.28."""
    shaped, _ = calibrations
    frames = _drive(load_vehicle(vehicle), _scenario(tmp_path, 40.0, "C", 20.0, 23), 23)
    det = _detections(frames, shaped)
    assert det and all(d["component"] == component and d["dtc"] in (dtc, "C1A30-92") for d in det), det
    own = [d for d in det if d["dtc"] == dtc]
    est = np.array([d["estimated_change"] for d in own if d["estimated_change"] is not None])
    assert own and np.all((est < -0.2) & (est > -0.45)), est


def test_hot_dampers_look_like_wear_of_all_four(calibrations, tmp_path):
    """Learned at 20 C; driven with every damper at 60 C (-12 %), the damper residuals see it (measured:
    Bs1 at -0.15..-0.18 and a candidate set, the signature of all four changing together); at 30 C
    (-3 %, within theta_min and the learned uncertainty) nothing. The ECU measures no temperature."""
    shaped, _ = calibrations

    def at(temp):
        car = dataclasses.replace(NL, damper=dataclasses.replace(NL.damper, temperature_C=(temp,) * 4))
        return _detections(_drive(car, _scenario(tmp_path, 40.0, "C", 20.0, 24), 24), shaped)

    hot = at(60.0)
    assert hot and all(d["dtc"] in ("C1A20-92", "C1A30-92") for d in hot), hot
    # Bs1's own DTC sizes it; since the sensor faults it is mostly C1A30-92 {Bs1}, which carries no estimate
    est = [d["estimated_change"] for d in hot if d["dtc"] == "C1A20-92" and d["estimated_change"] is not None]
    assert all(-0.25 < e < -0.08 for e in est), est
    assert at(30.0) == []


def test_a_learned_curve_that_is_no_damper_is_implausible(learned):
    from ecu_fdi.core.learning import implausible

    shaped, _ = learned
    r = shaped.result
    assert implausible(r, NL_CAL.vehicle) == []
    bad = r.shape.copy()
    bad[2, 3] = -0.05  # RL: the force would fall beyond the rebound knee
    assert implausible(dataclasses.replace(r, shape=bad), NL_CAL.vehicle) == ["Bs3 rebound_high slope -0.05"]


def test_set_vehicle_between_a_linear_and_a_shaped_damper_model_equals_a_fresh_generator(nl_truth):
    out, nominal = nl_truth
    vals = np.stack([out[c] for c in CHANNELS], axis=1)[4::5][:200]
    ones = np.ones(len(CHANNELS), dtype=bool)
    for start, target in ((CAL.vehicle, nominal), (nominal, CAL.vehicle)):
        gen = ResidualGenerator(dataclasses.replace(CAL, vehicle=start))
        for v in vals[:50]:
            gen.step(v, ones, ones)
        gen.set_vehicle(target)
        fresh = ResidualGenerator(dataclasses.replace(CAL, vehicle=target))
        for v in vals:
            a, b = gen.step(v, ones, ones), fresh.step(v, ones, ones)
            np.testing.assert_array_equal(a.r, b.r)
            np.testing.assert_array_equal(a.S, b.S)
            assert (a.G is None) == (target.damper is None)


def test_a_stored_baseline_brings_its_curve_back_at_the_next_start(learned, tmp_path):
    """The baseline the ECU stores in NvM (``--nvm``) holds the curve; the next start runs on it."""
    from ecu_fdi.contract.dbc import default_database
    from ecu_fdi.shell.nvm import Nvm
    from ecu_fdi.shell.startup import BASELINE_BLOCK, make_ecu

    shaped, _ = learned
    Nvm(tmp_path).write(BASELINE_BLOCK, shaped.baseline.to_record())
    ecu, st = make_ecu(NL_CAL, default_database(), tmp_path)
    assert st.source == "LEARNED" and st.discarded is None
    assert ecu.core.cal.vehicle == shaped.calibration.vehicle
    assert ecu.core.residuals.vehicle.damper == shaped.calibration.vehicle.damper
    # the same record under the linear calibration: another calibration id, discarded with its reason
    ecu, st = make_ecu(CAL, default_database(), tmp_path)
    assert st.source == "DISCARDED" and "learned with calibration nonlinear-set-A#" in st.discarded
