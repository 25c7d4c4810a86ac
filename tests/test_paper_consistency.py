"""Paper consistency (docs/method.md#checking-the-signs): the plant's signs agree with the diagnostic model.

The 14-DoF plant (``plant_sim.model``) is simulated with road inputs under all four
wheels, steering and drive torque. Its exact truth (states, exact spring-force rates,
body accelerations) goes into the DBG residuals with nominal parameters:

* healthy, Res1..Res7 vanish to rounding (the plant transmits forces exactly as the
  diagnoser's reduced equations assume, so nothing but the small-angle-free algebra is
  left);
* under each of the eight single faults (+-5..15 %) exactly that fault's column of the
  signature matrix (docs/method.md#fault-signature-matrix) responds, and r = S theta holds
  with the sensitivities of docs/method.md#sensitivities, signs included.

Then the streaming ResidualGenerator is fed the same signals sampled at 200 Hz (noise
free, not quantised): healthy residuals stay small, the faults show their columns, and
least squares r ~ S theta over the run recovers theta.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS
from ecu_fdi.core.calibration import VehicleNominal, load_calibration
from ecu_fdi.core.residuals import ResidualGenerator, residuals_exact, sensitivities_exact
from ecu_fdi.core.signature import FSM, candidate_sets

M = pytest.importorskip("plant_sim.model")
params_mod = pytest.importorskip("plant_sim.params")

DT = 1e-3  # plant step
EVERY = 5  # 200 Hz sampling for the streaming generator
T_END = 3.0
V0 = 10.0  # initial forward speed, m/s (wheels rolling)
# single faults: sign and size per component (+-5..15 %)
FAULTS = [(k, (0.05 + 0.10 * (k % 3) / 2) * (1 if k % 2 == 0 else -1)) for k in range(8)]


def nominal_of(p) -> VehicleNominal:
    """The diagnoser's nominal parameters equal to the plant's (model mismatch is not tested here)."""
    return VehicleNominal(
        m=p.m, Ixx=p.Ixx, Iyy=p.Iyy, Izz=p.Izz, a=p.a, b=p.b, c=p.c, d=p.d, h=p.h, R=p.R,
        Ks=tuple(p.Ks), Bs=tuple(p.Bs), Cx=p.Cx, rho=p.rho, A=p.A, g=p.g,
    )  # fmt: skip


def inputs(t: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Input table: paper road speeds plus one under RR, a sine steer, front drive torque."""
    u = np.zeros((t.size, M.N_INPUTS))
    u[:, M.INPUT_INDEX["T_1"]] = 95.0
    u[:, M.INPUT_INDEX["T_2"]] = 95.0
    u[:, M.INPUT_INDEX["T_3"]] = 10.0 * np.sin(3.0 * t)
    u[:, M.INPUT_INDEX["delta"]] = 0.04 * np.sin(2 * np.pi * 0.5 * t) * (t > 0.5)
    # road heights = integrals of the vertical road speeds A sin(w t)
    for i, (amp, w) in enumerate([(1.0, 20.0), (0.25, 30.0), (0.3, 25.0), (0.2, 17.0)]):
        u[:, M.INPUT_INDEX[f"zr_{i + 1}"]] = amp * (1.0 - np.cos(w * t)) / w
    for i in range(4):
        u[:, M.INPUT_INDEX[f"ks_change_{i + 1}"]] = theta[i]
        u[:, M.INPUT_INDEX[f"bs_change_{i + 1}"]] = theta[4 + i]
    return u


def simulate(p, theta: np.ndarray, t_end: float = T_END) -> dict:
    n = int(round(t_end / DT))
    U = np.ascontiguousarray(inputs(np.arange(2 * n + 1) * DT / 2, theta))
    x0 = np.array(M.initial_state(p), dtype=float)
    x0[M.STATE_INDEX["vx"]] = V0
    for i in range(4):
        x0[M.STATE_INDEX[f"om_{i + 1}"]] = V0 / p.R
    _, traj = M.integrate(x0, 0.0, DT, n, U, p.to_array())
    out = M.outputs(traj, U[2::2], p)
    out["t"] = (np.arange(n) + 1) * DT
    return out


def signals(out: dict) -> tuple[dict, dict]:
    sig = {k: out[k] for k in CHANNELS}
    acc, aacc = out["BodyAccel"], out["BodyAngAccel"]
    der = {f"SpringForce_{c}": out[f"SpringForceRate_{c}"] for c in CORNERS}
    der.update(BodyVx=acc[:, 0], BodyVy=acc[:, 1], BodyVz=acc[:, 2], BodyRateX=aacc[:, 0], BodyRateY=aacc[:, 1])
    return sig, der


def magnitudes(out: dict, nominal: VehicleNominal) -> np.ndarray:
    """Signal magnitude per residual: rms v_i for springs, rms Bs v over the residual's corners for dampers."""
    v = np.stack([out[f"CompressionSpeed_{c}"] for c in CORNERS], axis=1)
    v_rms = np.sqrt((v**2).mean(axis=0))
    bv_rms = v_rms * np.asarray(nominal.Bs)
    return np.r_[v_rms, bv_rms[[0, 1]].max(), bv_rms[[0, 2]].max(), bv_rms[[0, 3]].max()]


def rms(a: np.ndarray) -> np.ndarray:
    return np.sqrt((a**2).mean(axis=0))


@pytest.fixture(scope="module", params=["default", "bmw320i"])
def vehicle(request):
    p = params_mod.load_vehicle(request.param)
    return p, nominal_of(p)


@pytest.fixture(scope="module")
def healthy(vehicle):
    p, nominal = vehicle
    return simulate(p, np.zeros(8))


def test_the_run_excites_every_corner(vehicle, healthy):
    _, nominal = vehicle
    mag = magnitudes(healthy, nominal)
    assert np.all(mag[:4] > 0.05)  # every compression speed > 5 cm/s rms
    assert np.ptp(healthy["BodyRoll"]) > 0.01 and np.ptp(healthy["BodyVy"]) > 0.05  # steering acts
    assert min(healthy[f"TyreLoad_{c}"].min() for c in CORNERS) > 0.0  # no lift-off: the run stays in range


def test_exact_residuals_vanish_on_the_healthy_plant(vehicle, healthy):
    _, nominal = vehicle
    sig, der = signals(healthy)
    r = residuals_exact(sig, der, nominal)
    # bound: 1e-9 of the signal magnitude (measured: springs ~1e-16 m/s, dampers ~1e-12 N)
    assert np.all(np.max(np.abs(r), axis=0) < 1e-9 * magnitudes(healthy, nominal))


@pytest.mark.parametrize("k,change", FAULTS, ids=[COMPONENTS[k] for k, _ in FAULTS])
def test_exact_residuals_show_the_fault_column_with_the_model_sign(vehicle, healthy, k, change):
    p, nominal = vehicle
    theta = np.zeros(8)
    theta[k] = change
    out = simulate(p, theta)
    sig, der = signals(out)
    r = residuals_exact(sig, der, nominal)
    mag = magnitudes(out, nominal)
    fired = rms(r) > 1e-3 * mag
    quiet = rms(r) < 1e-9 * mag
    assert np.array_equal(fired, FSM[:, k]), f"{COMPONENTS[k]}: fired {fired.astype(int)}"
    assert np.array_equal(quiet, ~FSM[:, k])
    # the sensitivities of docs/method.md#sensitivities, signs included: r = S theta (first order is exact here)
    S = sensitivities_exact(sig, nominal)
    assert np.all(np.max(np.abs(r - S @ theta), axis=0) < 1e-9 * mag)


def test_double_damper_fault_reports_candidates(vehicle):
    p, nominal = vehicle
    theta = np.zeros(8)
    theta[4], theta[5] = -0.1, 0.1
    sig, der = signals(simulate(p, theta, t_end=1.5))
    r = residuals_exact(sig, der, nominal)
    fired = rms(r) > 1e-3 * magnitudes(simulate(p, np.zeros(8), t_end=1.5), nominal)
    assert fired.tolist() == [False] * 4 + [True] * 3
    assert ("Bs1",) in candidate_sets(fired) and ("Bs1", "Bs2") in candidate_sets(fired)


# -- the streaming generator on the sampled truth -------------------------------------------


def stream(out: dict, cal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vals = np.stack([out[c] for c in CHANNELS], axis=1)[EVERY - 1 :: EVERY]
    gen = ResidualGenerator(cal)
    ones = np.ones(len(CHANNELS), dtype=bool)
    n = vals.shape[0]
    R, S, U = np.zeros((n, 7)), np.zeros((n, 7, 8)), np.zeros((n, 7), dtype=bool)
    for i in range(n):
        s = gen.step(vals[i], ones, ones)
        R[i], S[i], U[i] = s.r, s.S, s.usable
    return R, S, U


def fit(R: np.ndarray, S: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Least squares r ~ S theta over the selected ticks, each residual row normalised."""
    w = 1.0 / np.sqrt((S[sel] ** 2).sum(axis=2).mean(axis=0))
    A = (S[sel] * w[None, :, None]).reshape(-1, 8)
    b = (R[sel] * w[None, :]).reshape(-1)
    return np.linalg.lstsq(A, b, rcond=None)[0]


@pytest.fixture(scope="module")
def cal_default():
    p = params_mod.load_vehicle("default")
    cal = load_calibration()
    # the shipped calibration describes the default vehicle; use the plant's exact values
    # (the calibration rounds nothing today, but this test must not depend on that)
    return dataclasses.replace(cal, vehicle=nominal_of(p)), p


@pytest.fixture(scope="module")
def streamed_healthy(cal_default):
    cal, p = cal_default
    out = simulate(p, np.zeros(8))
    return out, stream(out, cal)


def _sel(out, cal):
    t = out["t"][EVERY - 1 :: EVERY]
    return t > cal.kalman.settle_s + 0.5


def test_streaming_healthy_residuals_are_small(cal_default, streamed_healthy):
    cal, _ = cal_default
    out, (R, S, U) = streamed_healthy
    sel = _sel(out, cal)
    assert U[sel].all()
    # measured: ~1e-5 of the magnitude for springs, ~1e-5 for dampers
    assert np.all(rms(R[sel]) < 1e-4 * magnitudes(out, cal.vehicle))
    np.testing.assert_allclose(fit(R, S, sel), 0.0, atol=1e-4)


@pytest.mark.parametrize("k,change", FAULTS, ids=[COMPONENTS[k] for k, _ in FAULTS])
def test_streaming_faults_show_their_column_and_identify(cal_default, streamed_healthy, k, change):
    cal, p = cal_default
    theta = np.zeros(8)
    theta[k] = change
    out = simulate(p, theta)
    R, S, U = stream(out, cal)
    sel = _sel(out, cal)
    R0 = streamed_healthy[1][0]
    ratio = rms(R[sel]) / rms(R0[sel])
    assert np.array_equal(ratio > 100.0, FSM[:, k]), f"{COMPONENTS[k]}: ratio {np.round(ratio, 1)}"
    assert np.all(ratio[~FSM[:, k]] < 2.0)
    est = fit(R, S, sel)
    # identification within 0.25 percentage point (measured: ~0.001 pp); the others stay ~0
    assert abs(est[k] - change) < 2.5e-3, f"{COMPONENTS[k]}: {est[k]:.4f} vs {change}"
    assert np.all(np.abs(np.delete(est, k)) < 2.5e-3)
