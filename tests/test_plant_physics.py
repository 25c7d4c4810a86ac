"""One test per physical law the 14-DoF plant must obey (docs/architecture.md#tests-as-evidence).

Expectations are derived independently of the plant code: textbook two-mass quarter-car
frequencies, an energy function written here from the model's stated assumptions, force
and moment balances, roll-stiffness estimates. ISO 8855 throughout (x forward, y left,
z up; phi > 0 right side down). Deterministic: no random inputs.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant_sim import model as M
from plant_sim.params import RK4_REAL_LIMIT, STABLE_LOAD_FACTOR, load_vehicle

DT = 1.0e-3


@pytest.fixture(scope="module", params=["default", "bmw320i"])
def vehicle(request):
    return load_vehicle(request.param)


@pytest.fixture(scope="module")
def set_a():
    return load_vehicle("default")


def run(x0, u, n, params):
    """Integrate ``n`` steps with a constant input vector ``u``."""
    table = np.tile(u, (2 * n + 1, 1))
    return M.integrate(x0, 0.0, DT, n, table, params.to_array())


def jacobian(params, x, u, eps=1e-6):
    """Central-difference Jacobian of f with respect to the state."""
    J = np.empty((M.N_STATES, M.N_STATES))
    for j in range(M.N_STATES):
        dx = np.zeros(M.N_STATES)
        dx[j] = eps
        J[:, j] = (M.f(0.0, x + dx, u, params) - M.f(0.0, x - dx, u, params)) / (2.0 * eps)
    return J


def rotation(phi, theta, psi):
    """Body -> world rotation Rz(psi) Ry(theta) Rx(phi), written out independently."""
    cx, sx, cy, sy, cz, sz = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# ---------------------------------------------------------------------------------------
# 1. static equilibrium
# ---------------------------------------------------------------------------------------
def test_static_equilibrium_loads_deflections_and_rest(vehicle):
    p = vehicle
    x0 = M.initial_state(p)
    u = M.make_input()
    out = M.outputs(x0, u, p)
    Fz = np.array([out[f"TyreLoad_{c}"] for c in M.CORNERS])
    Fs = np.array([out[f"SpringForce_{c}"] for c in M.CORNERS])
    L = p.a + p.b
    # corner loads carry the whole weight, body plus four unsprung masses
    assert Fz.sum() == pytest.approx((p.m + sum(p.mu)) * p.g, rel=1e-12)
    # front/rear split by the lever rule on the sprung mass; each wheel carries its own weight
    assert Fz[0] + Fz[1] == pytest.approx(p.m * p.g * p.b / L + (p.mu[0] + p.mu[1]) * p.g, rel=1e-12)
    assert Fz[2] + Fz[3] == pytest.approx(p.m * p.g * p.a / L + (p.mu[2] + p.mu[3]) * p.g, rel=1e-12)
    assert Fs.sum() == pytest.approx(p.m * p.g, rel=1e-12)
    # static spring deflection = sprung corner load / Ks
    s = x0[M.IS : M.IS + 4]
    s_free = np.array(p.s_free())
    np.testing.assert_allclose(s - s_free, Fs / np.array(p.Ks), rtol=1e-12)
    np.testing.assert_allclose(Fs[0], p.m * p.g * (p.b / L) * (p.d / (p.c + p.d)), rtol=1e-12)
    # body level at CoM height h, at rest
    assert x0[M.IZ] == p.h and not np.any(x0[M.IPHI : M.IWZ + 1])
    # it stays put: tiny derivative, and 2 s of integration do not move it
    assert np.abs(M.f(0.0, x0, u, p)).max() < 1e-9
    x_end, traj = run(x0, u, 2000, p)
    assert np.abs(traj - x0).max() < 1e-9


# ---------------------------------------------------------------------------------------
# 2. natural frequencies
# ---------------------------------------------------------------------------------------
def quarter_car_frequencies(ms, mu, ks, kt):
    """Undamped two-mass quarter car: det([[ks - ms w^2, -ks], [-ks, ks + kt - mu w^2]]) = 0."""
    a = ms * mu
    b = -(ms * (ks + kt) + mu * ks)
    c = ks * kt
    disc = math.sqrt(b * b - 4 * a * c)
    w2 = sorted(((-b - disc) / (2 * a), (-b + disc) / (2 * a)))
    return math.sqrt(w2[0]) / (2 * math.pi), math.sqrt(w2[1]) / (2 * math.pi)


def test_heave_and_wheel_hop_frequencies_match_quarter_car(vehicle):
    p = vehicle
    ms_front = p.m * (p.b / (p.a + p.b)) * (p.d / (p.c + p.d))  # sprung share of corner FL
    f_heave, f_hop = quarter_car_frequencies(ms_front, p.mu[0], p.Ks[0], p.Kt[0])
    # undamped linearisation at equilibrium: the dampers are removed through the fault inputs
    u = M.make_input(bs_change=(-1.0, -1.0, -1.0, -1.0))
    ev, vecs = np.linalg.eig(jacobian(p, M.initial_state(p), u))
    osc = np.imag(ev) > 1e-3
    freqs = np.abs(ev[osc]) / (2 * math.pi)
    modes = vecs[:, osc]
    # body heave: the mode dominated by vertical CoM motion (lever-arm normalised vs pitch/roll)
    heave_share = np.abs(modes[M.IZ]) / (
        np.abs(modes[M.IZ]) + p.a * np.abs(modes[M.ITHETA]) + p.c * np.abs(modes[M.IPHI])
    )
    f_body = freqs[np.argmax(heave_share)]
    assert f_body == pytest.approx(f_heave, rel=0.05)
    # wheel hop of a front wheel: the mode dominated by s_1 with the body almost still
    hop_share = np.abs(modes[M.IS]) / np.abs(modes[: M.IS]).sum(axis=0).clip(1e-300)
    f_wheel = freqs[np.argmax(hop_share)]
    assert f_wheel == pytest.approx(f_hop, rel=0.05)


# ---------------------------------------------------------------------------------------
# 3. passivity
# ---------------------------------------------------------------------------------------
def mechanical_energy(p, X):
    """Kinetic + gravity + spring + tyre energy of states X (N, 24), from the model's assumptions.

    Body: translation and rotation. Struts: point masses whose inertia acts along body z only
    (massless horizontally). Wheels: spin inertia. Potential: gravity of body and wheels
    (world heights), springs 0.5 Ks (s - s_free)^2, tyres 0.5 Kt pen^2 while in contact.
    """
    xy = np.array(p.corner_xy)
    v, w = X[:, 6:9], X[:, 9:12]
    s, sd, om = X[:, 12:16], X[:, 16:20], X[:, 20:24]
    ke = 0.5 * p.m * (v**2).sum(1) + 0.5 * (p.Ixx * w[:, 0] ** 2 + p.Iyy * w[:, 1] ** 2 + p.Izz * w[:, 2] ** 2)
    wheel_vz = v[:, 2:3] + w[:, 0:1] * xy[:, 1] - w[:, 1:2] * xy[:, 0] + sd
    ke += 0.5 * (np.array(p.mu) * wheel_vz**2).sum(1) + 0.5 * p.Iw * (om**2).sum(1)
    pe = p.m * p.g * X[:, 2]
    for i in range(4):
        z_i = (
            np.array([(rotation(r[3], r[4], r[5]) @ np.array([xy[i, 0], xy[i, 1], r[12 + i]]))[2] for r in X]) + X[:, 2]
        )
        pe += p.mu[i] * p.g * z_i + 0.5 * p.Kt[i] * np.maximum(0.0, p.R - z_i) ** 2
    pe += 0.5 * (np.array(p.Ks) * (s - np.array(p.s_free())) ** 2).sum(1)
    return ke + pe


def test_free_decay_after_drop_never_gains_energy(vehicle):
    p = vehicle
    x0 = M.initial_state(p)
    x0[M.IZ] += 0.03  # body (and wheels with it) released 3 cm above equilibrium
    _, traj = run(x0, M.make_input(), 2500, p)
    X = np.vstack([x0, traj[::5]])
    E = mechanical_energy(p, X)
    # the car really falls and bounces (tyres lift off, then land)
    assert traj[:, M.IZ].min() < M.initial_state(p)[M.IZ] - 0.005
    # dampers and tyre slip only dissipate: energy never rises beyond round-off
    assert np.diff(E).max() < 1e-6 * E[0]
    # and it really dissipates most of the drop energy (m_total g 3 cm)
    drop = (p.m + sum(p.mu)) * p.g * 0.03
    assert E[0] - E[-1] > 0.5 * drop


# ---------------------------------------------------------------------------------------
# 4. straight-line acceleration
# ---------------------------------------------------------------------------------------
def test_straight_line_acceleration_matches_effective_mass(vehicle):
    """Struts are massless horizontally, so only the body and the wheel spin inertia resist:
    m a = sum(T/R - Iw a/R^2) - F_aero  =>  a = (sum T/R - F_aero)/(m + sum Iw/R^2)."""
    p = vehicle
    T = (120.0, 120.0, 80.0, 80.0)
    u = M.make_input(T=T)
    _, traj = run(M.initial_state(p), u, 4000, p)
    out = M.outputs(traj, np.tile(u, (len(traj), 1)), p)
    for k in (1500, 2500, 3999):
        x = traj[k]
        R = rotation(x[M.IPHI], x[M.ITHETA], x[M.IPSI])
        v, w = x[M.IVX : M.IVZ + 1], x[M.IWX : M.IWZ + 1]
        a_world = R @ (out["BodyAccel"][k] + np.cross(w, v))  # absolute CoM acceleration
        f_aero = 0.5 * p.rho * p.Cx * p.A * v[0] ** 2
        expected = (sum(T) / p.R - f_aero) / (p.m + 4 * p.Iw / p.R**2)
        assert a_world[0] == pytest.approx(expected, rel=0.01)
        assert abs(a_world[2]) < 0.01 * expected  # stays on the road (pitch settling only)
    # and the same from the trajectory itself (finite difference of the world velocity)
    vw = np.array([rotation(*r[3:6]) @ r[6:9] for r in traj[[2000, 3000]]])
    a_fd = (vw[1, 0] - vw[0, 0]) / 1.0
    v_mid = traj[2500, M.IVX]
    assert a_fd == pytest.approx(
        (sum(T) / p.R - 0.5 * p.rho * p.Cx * p.A * v_mid**2) / (p.m + 4 * p.Iw / p.R**2), rel=0.01
    )
    # the drive makes the nose rise (squat, theta < 0 in ISO)
    assert traj[-1, M.ITHETA] < 0.0


# ---------------------------------------------------------------------------------------
# 5. steady cornering
# ---------------------------------------------------------------------------------------
def steady_turn(p, v_target, delta, seconds=8.0):
    """Ramp the steer to ``delta`` in 1 s and hold the speed with a P controller on rear torque."""
    pa = p.to_array()
    x = M.initial_state(p)
    x[M.IVX] = v_target
    x[M.IOM : M.IOM + 4] = v_target / p.R
    blk = 10
    hist = []
    for k in range(int(seconds / (blk * DT))):
        t = k * blk * DT
        torque = 400.0 * (v_target - x[M.IVX]) + 40.0
        u = M.make_input(T=(0.0, 0.0, torque, torque), delta=delta * min(1.0, t / 1.0))
        x, traj = M.integrate(x, t, DT, blk, np.tile(u, (2 * blk + 1, 1)), pa)
        hist.append(traj)
    return x, u, np.vstack(hist)


def test_steady_cornering_kinematics_roll_and_load_transfer(set_a):
    p = set_a
    x, u, traj = steady_turn(p, 15.0, 0.04)  # left turn
    out = M.outputs(x, u, p)
    # world-frame path of the last 2 s: speed, yaw rate, centripetal acceleration
    last = traj[-2000:]
    vw = np.array([rotation(*r[3:6]) @ r[6:9] for r in last[::100]])
    speed = np.hypot(vw[:, 0], vw[:, 1])
    yaw_rate = np.gradient(np.unwrap(last[::100, M.IPSI]), 0.1)
    assert np.ptp(speed) < 0.01 * speed.mean()  # it is steady
    R_turn = speed.mean() / yaw_rate.mean()
    heading = np.arctan2(vw[:, 1], vw[:, 0])
    a_lat = speed.mean() * np.gradient(np.unwrap(heading), 0.1).mean()  # |dV/dt| of a constant-speed turn
    assert a_lat == pytest.approx(speed.mean() ** 2 / R_turn, rel=0.02)
    assert a_lat > 2.0  # a real turn, well above measurement noise
    # the same from the body-frame signals: centripetal = (v' + w x v) projected on the world horizontal
    a_abs = rotation(*x[3:6]) @ (out["BodyAccel"] + np.cross(x[9:12], x[6:9]))
    assert np.hypot(a_abs[0], a_abs[1]) == pytest.approx(a_lat, rel=0.02)
    # a left turn (yaw rate > 0) rolls the body outward, right side down: phi > 0 in ISO
    assert yaw_rate.mean() > 0.0 and x[M.IPHI] > 0.0
    # roll angle from the roll stiffness (springs in series with tyres, roll about the ground)
    track_y = np.array([y for _, y in p.corner_xy])
    k_spring = sum(k * y * y for k, y in zip(p.Ks, track_y, strict=True))
    k_tyre = (np.array(p.Kt) * track_y**2).sum()
    k_roll = 1.0 / (1.0 / k_spring + 1.0 / k_tyre)
    phi_expected = p.m * a_lat * p.h / (k_roll - p.m * p.g * p.h)
    assert x[M.IPHI] == pytest.approx(phi_expected, rel=0.05)
    # load moves to the outer (right) wheels, by the overturning moment about the ground
    Fz = np.array([out[f"TyreLoad_{c}"] for c in M.CORNERS])
    assert Fz[1] > Fz[0] and Fz[3] > Fz[2]
    transfer = (Fz[1] + Fz[3] - Fz[0] - Fz[2]) * p.c  # c = d on set A
    moment = p.m * a_lat * p.h + p.m * p.g * p.h * math.sin(x[M.IPHI])  # lateral force + rolled CoM
    assert transfer == pytest.approx(moment, rel=0.05)
    # vertical balance in the world: tyre loads plus the world-vertical part of the tyre forces,
    # which lie in the body x-y plane and so tilt with the roll (the model's stated choice)
    R = rotation(*x[3:6])
    lift = 0.0
    for i, c in enumerate(M.CORNERS):
        dl = u[M.IU_DELTA] if i < 2 else 0.0
        fl, fs = out[f"TyreForceLong_{c}"], out[f"TyreForceLat_{c}"]
        f_body = np.array([np.cos(dl) * fl - np.sin(dl) * fs, np.sin(dl) * fl + np.cos(dl) * fs, 0.0])
        lift += (R @ f_body)[2]
    assert lift > 0.0  # a left turn rolls the body right side down, so the lateral forces tilt upward
    # ... equals the weight plus the vertical inertia: the body's, and the struts' along the
    # tilted body z axis (their only inertia), here the body-z part of the centripetal acceleration
    a_body = out["BodyAccel"] + np.cross(x[9:12], x[6:9])
    inertia = p.m * (R @ a_body)[2] + sum(p.mu) * a_body[2] * R[2, 2]
    assert inertia < -2e-3 * (p.m + sum(p.mu)) * p.g  # significant: the tilted struts feel the centripetal acceleration
    assert Fz.sum() + lift == pytest.approx((p.m + sum(p.mu)) * p.g + inertia, rel=5e-4)


# ---------------------------------------------------------------------------------------
# integrator, outputs and faults
# ---------------------------------------------------------------------------------------
def varied_inputs(n, dt=DT):
    """Input table at t = 0, dt/2, dt, ...: drive, steer, the paper's road and two faults."""
    t = np.arange(2 * n + 1) * (dt / 2)
    U = np.zeros((len(t), M.N_INPUTS))
    U[:, M.IU_T : M.IU_T + 2] = 95.0
    U[:, M.IU_DELTA] = 0.05 * np.sin(2.0 * t)
    # the paper's road vertical speeds sin(20 t), 0.25 sin(30 t), 0.3 sin(25 t), integrated to heights
    U[:, M.IU_ZR] = (1 - np.cos(20 * t)) / 20
    U[:, M.IU_ZR + 1] = 0.25 * (1 - np.cos(30 * t)) / 30
    U[:, M.IU_ZR + 2] = 0.3 * (1 - np.cos(25 * t)) / 25
    U[:, M.IU_KS] = np.where(t >= 0.2, -0.05, 0.0)
    U[:, M.IU_BS + 1] = np.where(t >= 0.25, 0.15, 0.0)
    return t, U


def test_python_reference_equals_compiled_integrate(set_a):
    p = set_a
    n = 400
    _, U = varied_inputs(n)
    x = M.initial_state(p)
    x[M.IVX] = 8.0
    x[M.IOM : M.IOM + 4] = 8.0 / p.R
    x_end, traj = M.integrate(x, 0.0, DT, n, U, p.to_array())
    ref = x.copy()
    for k in range(n):
        ref = M.rk4_step(M.f, k * DT, ref, DT, U[2 * k], U[2 * k + 1], U[2 * k + 2], p)
        np.testing.assert_allclose(traj[k], ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(x_end, traj[-1])
    # the compiled right-hand side equals its interpreted source
    xd = np.empty(M.N_STATES)
    M._rhs.py_func(traj[-1], U[-1], p.to_array(), xd, np.empty(M.N_AUX))
    np.testing.assert_allclose(M.f(0.0, traj[-1], U[-1], p), xd, rtol=1e-12, atol=1e-12)
    # and the motion was not trivial: the road and steer moved the suspension and the heading
    assert np.ptp(traj[:, M.IS]) > 1e-3 and abs(traj[-1, M.IPSI]) > 1e-3


def test_outputs_are_exact_derivatives_and_vectorised(set_a):
    p = set_a
    n = 600
    _, U = varied_inputs(n)
    x0 = M.initial_state(p)
    _, traj = M.integrate(x0, 0.0, DT, n, U, p.to_array())
    Uk = U[2::2]  # inputs at the state times
    out = M.outputs(traj, Uk, p)
    # vectorised equals per-sample
    single = M.outputs(traj[123], Uk[123], p)
    for key, val in single.items():
        np.testing.assert_allclose(out[key][123], val, rtol=1e-14, atol=0)
    # rates are the time derivatives of their signals (central differences, away from the fault steps)
    k = np.arange(300, 590)
    fs = out["SpringForce_RL"]
    np.testing.assert_allclose(
        (fs[k + 1] - fs[k - 1]) / (2 * DT),
        out["SpringForceRate_RL"][k],
        rtol=0,
        atol=2e-3 * np.abs(out["SpringForceRate_RL"]).max(),
    )
    vel = traj[:, M.IVX : M.IVZ + 1]
    np.testing.assert_allclose(
        (vel[k + 1] - vel[k - 1]) / (2 * DT), out["BodyAccel"][k], rtol=0, atol=2e-3 * np.abs(out["BodyAccel"]).max()
    )
    rate = traj[:, M.IWX : M.IWZ + 1]
    np.testing.assert_allclose(
        (rate[k + 1] - rate[k - 1]) / (2 * DT),
        out["BodyAngAccel"][k],
        rtol=0,
        atol=2e-3 * np.abs(out["BodyAngAccel"]).max(),
    )
    # wheel vertical speed = body corner speed + compression speed (the paper's Res_i kinematics)
    for i, c in enumerate(M.CORNERS):
        x_i, y_i = p.corner_xy[i]
        corner = traj[:, M.IVZ] + y_i * traj[:, M.IWX] - x_i * traj[:, M.IWY]
        np.testing.assert_allclose(out[f"CornerSpeedZ_{c}"], corner, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(
            out[f"WheelSpeedZ_{c}"] - out[f"CornerSpeedZ_{c}"], out[f"CompressionSpeed_{c}"], atol=1e-14
        )
    # the paper's spring residual Res_i = Fs'/Ks_eff - (Z_i - WheelSpeedZ_i)... vanishes with the sign convention
    ks_eff = p.Ks[0] * (1 + Uk[:, M.IU_KS])
    res1 = out["SpringForceRate_FL"] / ks_eff - (out["WheelSpeedZ_FL"] - out["CornerSpeedZ_FL"])
    assert np.abs(res1).max() < 1e-12
    # the body z equation of the diagnoser holds exactly: sum Fsus = m (vz' + wx vy - wy vx) - m g_bz
    fsus = sum(out[f"SpringForce_{c}"] + out[f"DamperForce_{c}"] for c in M.CORNERS)
    az = out["BodyAccel"][:, 2] + traj[:, M.IWX] * traj[:, M.IVY] - traj[:, M.IWY] * traj[:, M.IVX]
    np.testing.assert_allclose(fsus, p.m * (az - out["GravityBody"][:, 2]), rtol=1e-12)


def test_faults_through_inputs_scale_spring_and_damper(set_a):
    p = set_a
    n = 400
    _, U = varied_inputs(n)
    x0 = M.initial_state(p)
    _, traj = M.integrate(x0, 0.0, DT, n, U, p.to_array())
    x = traj[-1]  # the suspension is moving here
    healthy = M.outputs(x, M.make_input(), p)
    faulty = M.outputs(x, M.make_input(ks_change=(-0.05, 0.0, 0.1, 0.0), bs_change=(0.0, 0.15, 0.0, -0.3)), p)
    # at fault onset the state is continuous, so the force jumps by change * force
    assert faulty["SpringForce_FL"] - healthy["SpringForce_FL"] == pytest.approx(
        -0.05 * healthy["SpringForce_FL"], rel=1e-12
    )
    assert faulty["SpringForce_RL"] - healthy["SpringForce_RL"] == pytest.approx(
        0.10 * healthy["SpringForce_RL"], rel=1e-12
    )
    assert faulty["SpringForce_FR"] == healthy["SpringForce_FR"]
    assert abs(healthy["DamperForce_FR"]) > 1.0
    assert faulty["DamperForce_FR"] - healthy["DamperForce_FR"] == pytest.approx(
        0.15 * healthy["DamperForce_FR"], rel=1e-12
    )
    assert faulty["DamperForce_RR"] == pytest.approx(0.7 * healthy["DamperForce_RR"], rel=1e-12)
    assert faulty["SpringForceRate_FL"] == pytest.approx(0.95 * healthy["SpringForceRate_FL"], rel=1e-12)
    # a softer spring lets its corner sag: 20 % off Ks1 at rest lowers the FL wheel-to-body distance
    x_end, _ = run(M.initial_state(p), M.make_input(ks_change=(-0.2, 0.0, 0.0, 0.0)), 3000, p)
    x_ref = M.initial_state(p)
    assert x_end[M.IS] - x_ref[M.IS] > 0.5 * 0.25 * (x_ref[M.IS] - p.s_free()[0])  # compression grows


def test_low_speed_regularisation_keeps_rk4_stable_at_25x_load(vehicle):
    """The documented v_reg design: at STABLE_LOAD_FACTOR x static load, every eigenvalue of
    the linearised plant at rest satisfies RK4's stability condition at 1 ms."""
    p = dataclasses.replace(vehicle, mu_road=vehicle.mu_road * STABLE_LOAD_FACTOR)  # same slip stiffness as 2.5x load
    ev = np.linalg.eigvals(jacobian(p, M.initial_state(p), M.make_input()))
    z = ev * DT
    amplification = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)
    assert amplification.max() <= 1.0 + 1e-9
    # and the regularisation is what sets the fastest mode: it is real and near the limit's scale
    fastest = ev[np.argmax(np.abs(ev))]
    assert abs(fastest.imag) < 1e-6 * abs(fastest.real)
    assert 0.5 * RK4_REAL_LIMIT < abs(fastest.real) * DT < RK4_REAL_LIMIT


def test_integrate_rejects_a_short_input_table(set_a):
    x0 = M.initial_state(set_a)
    with pytest.raises(ValueError, match="u_table"):
        M.integrate(x0, 0.0, DT, 5, np.zeros((10, M.N_INPUTS)), set_a.to_array())
