"""Residuals on synthetic truth built from the equations of motion (no plant needed).

The synthetic vehicle: the body motion is prescribed analytically (smooth, bounded); the
corner forces it needs follow from Newton-Euler, F = pinv(M) [Fz', Tx', Ty'] plus an
arbitrary warp K(t) [1, -1, -1, 1] (invisible to the body); each strut then obeys
F_i = Fs_i + Bs_i v_i with dFs_i/dt = Ks_i v_i, a stable first-order ODE for Fs_i solved
to 1e-12; the wheel speed is mu_i = v_i + Z_i. The true Ks, Bs may differ from the
nominal ones (faults). Derivatives are analytic or the ODE's right-hand side. The physics
of the body equations is written out here independently of ecu_fdi.core.residuals.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.residuals import (
    DERIVATIVE_KEYS,
    ResidualGenerator,
    body_sensitivities_exact,
    corner_force_map,
    corner_force_residuals,
    residuals_exact,
    sensitivities_exact,
)
from ecu_fdi.core.signature import FSM

DT = 0.005
T_END = 3.0


@pytest.fixture(scope="module")
def cal():
    return load_calibration()


def synthesize(nom, theta, t_end=T_END, dt=DT):
    """Sampled truth (dict of arrays: channels, 'd_<channel>' derivatives, 'v_<corner>')."""
    Ks = np.array(nom.Ks) * (1 + theta[:4])
    Bs = np.array(nom.Bs) * (1 + theta[4:])
    xy = np.array(nom.corner_xy)
    x, y = xy[:, 0], xy[:, 1]
    m, Ixx, Iyy, Izz, h, R, g = nom.m, nom.Ixx, nom.Iyy, nom.Izz, nom.h, nom.R, nom.g
    ka = 0.5 * nom.rho * nom.Cx * nom.A
    # corner-force map built here from its definition: vertical sum, roll moment, pitch moment
    M = np.vstack([np.ones(4), y, -x])
    P = np.linalg.pinv(M)
    warp = np.array([1.0, -1.0, -1.0, 1.0])

    def body(t):
        b = dict(
            BodyVx=10 + 1.5 * t + 0.5 * np.sin(0.7 * t), d_BodyVx=1.5 + 0.35 * np.cos(0.7 * t),
            BodyVy=0.3 * np.sin(1.1 * t), d_BodyVy=0.33 * np.cos(1.1 * t),
            BodyVz=0.1 * np.sin(20 * t) + 0.03 * np.sin(47 * t + 1),
            d_BodyVz=2.0 * np.cos(20 * t) + 1.41 * np.cos(47 * t + 1),
            BodyRateX=0.08 * np.sin(25 * t + 0.4) + 0.02 * np.sin(41 * t),
            d_BodyRateX=2.0 * np.cos(25 * t + 0.4) + 0.82 * np.cos(41 * t),
            BodyRateY=0.06 * np.sin(17 * t + 1.1) + 0.02 * np.sin(53 * t + 2),
            d_BodyRateY=1.02 * np.cos(17 * t + 1.1) + 1.06 * np.cos(53 * t + 2),
            BodyRateZ=0.1 * np.sin(0.9 * t + 0.3),
            BodyRoll=0.02 * np.sin(1.3 * t), BodyPitch=0.01 * np.sin(0.8 * t + 1),
        )  # fmt: skip
        T = np.array([95 + 10 * np.sin(2 * t), 95.0, 5 * np.sin(3 * t), 0.0])
        return b, T

    def corner_forces(t):
        b, T = body(t)
        vx, vy, vz = b["BodyVx"], b["BodyVy"], b["BodyVz"]
        wx, wy, wz, ph, th = b["BodyRateX"], b["BodyRateY"], b["BodyRateZ"], b["BodyRoll"], b["BodyPitch"]
        # Newton-Euler in the body frame; weight R^T [0, 0, -m g] for Z-Y-X angles
        Fx = m * (b["d_BodyVx"] + wy * vz - wz * vy)
        Fy = m * (b["d_BodyVy"] + wz * vx - wx * vz)
        Fz = m * (b["d_BodyVz"] + wx * vy - wy * vx)
        Tx = Ixx * b["d_BodyRateX"] + (Izz - Iyy) * wy * wz
        Ty = Iyy * b["d_BodyRateY"] + (Ixx - Izz) * wz * wx
        W = m * g * np.array([np.sin(th), -np.sin(ph) * np.cos(th), -np.cos(ph) * np.cos(th)])
        # tyre forces: lateral at -h, longitudinal at -(h-R), motor reaction -T about y, drag at the CoM
        sFy = Fy - W[1]
        sFx = Fx - W[0] + ka * vx * abs(vx)
        need = np.array([Fz - W[2], Tx - h * sFy, Ty + (h - R) * sFx + T.sum()])
        K = 400 * np.sin(30 * t) + 200  # the warp: diagonal pairs pushing against each other
        return P @ need + K * warp, b, T

    F0, _, _ = corner_forces(0.0)
    sol = solve_ivp(
        lambda t, Fs: Ks * (corner_forces(t)[0] - Fs) / Bs,  # dFs/dt = Ks v, v = (F - Fs)/Bs
        (0, t_end), F0, method="DOP853", rtol=1e-12, atol=1e-9, dense_output=True,
    )  # fmt: skip
    ts = np.arange(int(round(t_end / dt))) * dt
    rows = []
    for t in ts:
        Fs = sol.sol(t)
        F, b, T = corner_forces(t)
        v = (F - Fs) / Bs
        mu = v + b["BodyVz"] + y * b["BodyRateX"] - x * b["BodyRateY"]
        row = dict(b)
        for i, c in enumerate(CORNERS):
            row[f"SpringForce_{c}"] = Fs[i]
            row[f"d_SpringForce_{c}"] = Ks[i] * v[i]
            row[f"WheelSpeedZ_{c}"] = mu[i]
            row[f"MotorTorque_{c}"] = T[i]
            row[f"v_{c}"] = v[i]
        rows.append(row)
    out = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    out["t"] = ts
    return out


def _deriv(d):
    return {k: d["d_" + k] for k in DERIVATIVE_KEYS}


def _v(d):
    return np.stack([d[f"v_{c}"] for c in CORNERS], axis=1)


def _run(gen, d, fresh=None, valid=None):
    vals = np.stack([d[c] for c in CHANNELS], axis=1)
    n = vals.shape[0]
    ones = np.ones(len(CHANNELS), dtype=bool)
    R, S, U, SC = np.zeros((n, 7)), np.zeros((n, 7, 8)), np.zeros((n, 7), bool), np.zeros((n, 7))
    for k in range(n):
        s = gen.step(vals[k], ones if fresh is None else fresh[k], ones if valid is None else valid[k])
        R[k], S[k], U[k], SC[k] = s.r, s.S, s.usable, s.scale
    return R, S, U, SC


def _fit(R, S, sel):
    """Least squares r = S theta over the selected ticks, residual rows normalised."""
    w = 1.0 / np.sqrt((S[sel] ** 2).sum(axis=2).mean(axis=0))
    A = (S[sel] * w[None, :, None]).reshape(-1, 8)
    b = (R[sel] * w[None, :]).reshape(-1)
    return np.linalg.lstsq(A, b, rcond=None)[0]


@pytest.fixture(scope="module")
def healthy(cal):
    return synthesize(cal.vehicle, np.zeros(8))


# -- exact residuals ---------------------------------------------------------------------------


def test_exact_residuals_vanish_when_healthy(cal, healthy):
    r = residuals_exact(healthy, _deriv(healthy), cal.vehicle)
    v_rms = np.sqrt((_v(healthy) ** 2).mean())
    bv_rms = np.sqrt(((_v(healthy) * np.array(cal.vehicle.Bs)) ** 2).mean())
    assert r.shape == (healthy["t"].size, 7)
    assert np.max(np.abs(r[:, :4])) < 1e-9 * v_rms
    assert np.max(np.abs(r[:, 4:])) < 1e-9 * bv_rms


def test_corner_force_residuals_are_the_warp_and_the_combinations_cancel_it(cal, healthy):
    ra = corner_force_residuals(healthy, _deriv(healthy), cal.vehicle)
    K = -ra[:, 0]
    assert np.sqrt(np.mean(K**2)) > 100.0  # a real warp is present (400 sin 30t + 200 N)
    np.testing.assert_allclose(ra, -K[:, None] * np.array([1.0, -1.0, -1.0, 1.0]), atol=1e-8)
    r = residuals_exact(healthy, _deriv(healthy), cal.vehicle)
    assert np.max(np.abs(r[:, 4:])) < 1e-8


def test_exact_scalar_call(cal, healthy):
    one = {k: float(v[10]) for k, v in healthy.items()}
    r = residuals_exact(one, _deriv(one), cal.vehicle)
    assert r.shape == (7,)
    with pytest.raises(KeyError, match="expected key 'BodyRateY'"):
        residuals_exact({k: v for k, v in one.items() if k != "BodyRateY"}, _deriv(one), cal.vehicle)


@pytest.mark.parametrize("k", range(8))
def test_exact_single_faults_give_s_theta_and_their_column(cal, k):
    theta = np.zeros(8)
    theta[k] = (-1) ** k * (0.05 + 0.01 * k)
    d = synthesize(cal.vehicle, theta, t_end=1.5)
    r = residuals_exact(d, _deriv(d), cal.vehicle)
    S = sensitivities_exact(d, cal.vehicle)
    # first order is exact here: Res_i = theta v_i, ResX_i = Bs_i theta v_i (true speeds)
    np.testing.assert_allclose(r, S @ theta, atol=1e-8)
    rms = np.sqrt((r**2).mean(axis=0))
    fired = rms > 1e-6
    assert np.array_equal(fired, FSM[:, k]), COMPONENTS[k]


def test_pinv_of_the_map_is_a_right_inverse(cal):
    M, P = corner_force_map(cal.vehicle)
    np.testing.assert_allclose(M @ P, np.eye(3), atol=1e-12)


# -- the streaming generator ---------------------------------------------------------------------


def test_streaming_healthy_residuals_are_small(cal, healthy):
    gen = ResidualGenerator(cal)
    R, S, U, SC = _run(gen, healthy)
    t = healthy["t"]
    settle = cal.kalman.settle_s
    assert not U[t < settle - 1e-9].any()
    assert U[t > settle + 2 * DT].all()
    sel = t > 1.0
    v_rms = np.sqrt((_v(healthy)[sel] ** 2).mean(axis=0))
    bv_rms = np.sqrt(((_v(healthy) * np.array(cal.vehicle.Bs))[sel] ** 2).mean(axis=0))
    rms = np.sqrt((R[sel] ** 2).mean(axis=0))
    # matched filtering: a healthy y_j is constant up to the quadrature error (Adams-Moulton,
    # ~(w dt)^4: 4e-5 of v at these 17..53 rad/s; the trapezoid would give ~3e-3)
    assert np.all(rms[:4] < 2e-4 * v_rms)
    assert np.all(rms[4:] < 2e-4 * bv_rms[[0, 0, 0]])
    # the scales: |matched v_i| for springs
    np.testing.assert_allclose(np.sqrt((SC[sel, :4] ** 2).mean(axis=0)), v_rms, rtol=0.7)


@pytest.mark.parametrize("k", [0, 3, 4, 5, 7])
def test_streaming_faults_show_their_column_and_regression_recovers_theta(cal, healthy, k):
    theta = np.zeros(8)
    theta[k] = 0.08 if k % 2 else -0.06
    d = synthesize(cal.vehicle, theta)
    gen = ResidualGenerator(cal)
    R, S, U, _ = _run(gen, d)
    R0, _, _, _ = _run(ResidualGenerator(cal), healthy)
    sel = d["t"] > 1.0
    rms, rms0 = np.sqrt((R[sel] ** 2).mean(axis=0)), np.sqrt((R0[sel] ** 2).mean(axis=0))
    fired = rms > 20 * rms0
    assert np.array_equal(fired, FSM[:, k])
    # sensitivities are matched to the residuals: r = S theta filter-exactly
    est = _fit(R, S, sel)
    np.testing.assert_allclose(est, theta, atol=2e-3)


def test_stale_ticks_predict_only_and_stay_matched(cal):
    """Corner FL's frame misses 5 % of the ticks: its values are held and its filter only predicts.

    The zero-order hold of the value-type terms (v_FL here) is not matched by anything; it
    costs ~dt v' per missed tick. Measured on this signal: theta off by 0.1..0.55 pp at 5 %
    (seeds 1..3), 0.6..1.2 pp at 15 %. The bound below is the acceptance margin (1 pp).
    """
    rng = np.random.default_rng(11)
    theta = np.zeros(8)
    theta[0] = 0.1
    d = synthesize(cal.vehicle, theta)
    n = d["t"].size
    fresh = np.ones((n, len(CHANNELS)), dtype=bool)
    miss = rng.random(n) < 0.05
    fl = [CHANNELS.index("SpringForce_FL"), CHANNELS.index("WheelSpeedZ_FL")]
    for c in fl:
        fresh[miss, c] = False
    held = {k: v.copy() for k, v in d.items()}
    for c in ("SpringForce_FL", "WheelSpeedZ_FL"):
        for i in np.nonzero(miss)[0]:
            if i > 0:
                held[c][i] = held[c][i - 1]  # zero-order hold, as the receive path does
    R, S, U, _ = _run(ResidualGenerator(cal), held, fresh=fresh)
    sel = d["t"] > 1.0
    assert U[sel].all()
    est = _fit(R, S, sel)
    assert abs(est[0] - 0.1) < 1e-2
    # the damper residuals read the held Fs_FL, mu_FL as value-type terms too
    assert np.all(np.abs(est[1:]) < 5e-3)
    # the other corners are untouched by FL's gaps
    R_ref, _, _, _ = _run(ResidualGenerator(cal), d)
    np.testing.assert_array_equal(R[:, 1:4], R_ref[:, 1:4])


def test_corner_loss_suspends_only_the_residuals_that_use_it(cal, healthy):
    n = healthy["t"].size
    valid = np.ones((n, len(CHANNELS)), dtype=bool)
    lost = (healthy["t"] >= 1.0) & (healthy["t"] < 1.3)
    for c in ("SpringForce_FR", "WheelSpeedZ_FR"):
        valid[lost, CHANNELS.index(c)] = False
    d = {k: v.copy() for k, v in healthy.items()}
    d["SpringForce_FR"][lost] = np.nan  # garbage while lost must not leak anywhere
    R, S, U, _ = _run(ResidualGenerator(cal), d, valid=valid)
    R_ref, _, U_ref, _ = _run(ResidualGenerator(cal), healthy)
    t = healthy["t"]
    back = t[lost][-1] + DT
    down = (t >= 1.0) & (t < back + cal.kalman.settle_s - 1e-9)
    users = [1, 4]  # Res2 and Res5 use corner FR
    others = [0, 2, 3, 5, 6]
    assert not U[down][:, users].any()
    assert U[t > back + cal.kalman.settle_s + 2 * DT][:, users].all()
    assert U[t > 0.6][:, others].all()
    np.testing.assert_array_equal(R[:, others], R_ref[:, others])
    assert np.isfinite(R).all() and np.isfinite(S).all()
    # after re-initialisation and settling the suspended residuals are healthy-small again
    late = t > back + cal.kalman.settle_s + 0.3
    np.testing.assert_allclose(
        R[late][:, users], R_ref[late][:, users], atol=1e-3 * np.abs(R_ref[late][:, users]).max() + 1e-6
    )


def test_start_up_with_no_samples_yet(cal, healthy):
    gen = ResidualGenerator(cal)
    nan = np.full(len(CHANNELS), np.nan)
    no = np.zeros(len(CHANNELS), dtype=bool)
    for _ in range(5):
        s = gen.step(nan, no, no)
        assert not s.usable.any()
    R, _, U, _ = _run(gen, healthy)
    assert np.isfinite(R).all()
    R_ref, _, _, _ = _run(ResidualGenerator(cal), healthy)
    # same filters started 5 ticks later in the integral ring: equal up to summation order
    np.testing.assert_allclose(R, R_ref, rtol=1e-9, atol=1e-9)


def test_reset_equals_a_fresh_generator(cal, healthy):
    gen = ResidualGenerator(cal)
    _run(gen, healthy)
    gen.reset()
    R, S, _, _ = _run(gen, healthy)
    R_ref, S_ref, _, _ = _run(ResidualGenerator(cal), healthy)
    np.testing.assert_array_equal(R, R_ref)
    np.testing.assert_array_equal(S, S_ref)


def test_sample_is_read_only_and_copyable(cal, healthy):
    gen = ResidualGenerator(cal)
    vals = np.array([healthy[c][0] for c in CHANNELS])
    ones = np.ones(len(CHANNELS), dtype=bool)
    s = gen.step(vals, ones, ones)
    with pytest.raises(ValueError):
        s.r[0] = 1.0
    kept = s.copy()
    s2 = gen.step(vals, ones, ones)
    assert kept.r is not s2.r


def test_settle_time_shorter_than_the_filter_is_refused(cal):
    import dataclasses

    bad = dataclasses.replace(cal, kalman=dataclasses.replace(cal.kalman, settle_s=0.05))
    with pytest.raises(ConfigError, match=r"\[kalman\]\.settle_s: expected >= 0\.4"):
        ResidualGenerator(bad)


# -- body-parameter sensitivities Z and set_vehicle --------------------------------------------

BODY_THETA = np.array([0.05, -0.08, 0.06])  # relative errors of m, Ixx, Iyy of the calibration


def _true_body(nom, theta_body):
    import dataclasses

    return dataclasses.replace(
        nom, m=nom.m * (1 + theta_body[0]), Ixx=nom.Ixx * (1 + theta_body[1]), Iyy=nom.Iyy * (1 + theta_body[2])
    )


def _run_z(gen, d):
    vals = np.stack([d[c] for c in CHANNELS], axis=1)
    ones = np.ones(len(CHANNELS), dtype=bool)
    R, S, Z, U = [], [], [], []
    for k in range(vals.shape[0]):
        s = gen.step(vals[k], ones, ones)
        R.append(s.r.copy()), S.append(s.S.copy()), Z.append(s.Z.copy()), U.append(s.usable.copy())
    return np.array(R), np.array(S), np.array(Z), np.array(U)


def test_exact_body_sensitivities_give_the_residual_of_a_wrong_body(cal):
    """A car heavier / with other inertias than the calibration: Res5..7 = Z theta_body exactly, Res1..4 untouched."""
    d = synthesize(_true_body(cal.vehicle, BODY_THETA), np.zeros(8))
    res = residuals_exact(d, _deriv(d), cal.vehicle)
    Z = body_sensitivities_exact(d, _deriv(d), cal.vehicle)
    assert Z.shape == (d["t"].size, 7, 3) and not Z[:, :4].any()
    scale = np.abs(res[:, 4:]).max()
    np.testing.assert_allclose(res[:, 4:], Z[:, 4:] @ BODY_THETA, atol=1e-9 * scale)
    np.testing.assert_allclose(res[:, :4], 0.0, atol=1e-9)


def test_streaming_z_is_matched_and_recovers_the_body_error(cal, healthy):
    d = synthesize(_true_body(cal.vehicle, BODY_THETA), np.zeros(8))
    R, S, Z, U = _run_z(ResidualGenerator(cal), d)
    sel = (d["t"] > 1.0) & U[:, 4:].all(axis=1)
    assert not Z[:, :4].any()
    X = np.concatenate([S[sel][:, 4:, 4:], Z[sel][:, 4:, :]], axis=2).reshape(-1, 7)
    est = np.linalg.lstsq(X, R[sel][:, 4:].reshape(-1), rcond=None)[0]
    np.testing.assert_allclose(est[4:], BODY_THETA, atol=2e-3)  # m, Ixx, Iyy
    np.testing.assert_allclose(est[:4], 0.0, atol=2e-3)  # no damper is blamed
    # matched: the filtered residual is Z theta up to the quadrature error, tick by tick
    fit = np.einsum("tjp,p->tj", Z[sel], BODY_THETA)
    assert np.sqrt(((R[sel][:, 4:] - fit[:, 4:]) ** 2).mean()) < 1e-3 * np.sqrt((fit[:, 4:] ** 2).mean())


def test_set_vehicle_restarts_and_equals_a_fresh_generator_of_that_vehicle(cal, healthy):
    import dataclasses

    loaded = dataclasses.replace(
        _true_body(cal.vehicle, BODY_THETA), a=cal.vehicle.a + 0.05, b=cal.vehicle.b - 0.05, c=0.72, d=0.78, h=0.8
    )
    d = synthesize(loaded, np.zeros(8))
    gen = ResidualGenerator(cal)
    _run_z(gen, healthy)
    gen.set_vehicle(loaded)
    R, S, Z, U = _run_z(gen, d)
    R_ref, S_ref, Z_ref, U_ref = _run_z(ResidualGenerator(dataclasses.replace(cal, vehicle=loaded)), d)
    np.testing.assert_array_equal(R, R_ref)
    np.testing.assert_array_equal(S, S_ref)
    np.testing.assert_array_equal(Z, Z_ref)
    np.testing.assert_array_equal(U, U_ref)
    settle = int(np.ceil(cal.kalman.settle_s / DT - 1e-9))
    assert not U[:settle].any() and U[settle + 1 :].all()  # unusable for settle_s, as after a signal loss
    # the loaded body's healthy residuals stay as small as the nominal one's
    sel = d["t"] > 1.0
    R0, _, _, _ = _run(ResidualGenerator(cal), healthy)
    assert (np.abs(R[sel]).max(axis=0) < 5 * np.abs(R0[sel]).max(axis=0) + 1e-9).all()
