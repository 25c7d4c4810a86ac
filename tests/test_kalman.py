"""The derivative filter: design against filterpy, runtime against filterpy, tracking, bandwidth.

Every comparison is against filterpy's own KalmanFilter or against the signal's analytic
derivative, never against numbers copied from our code. Random signals are seeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.core.calibration import KalmanConfig
from ecu_fdi.core.kalman import (
    KalmanBank,
    brent_root,
    design,
    predict,
    q_over_r_for_bandwidth,
    steady_state,
    update,
    white_noise_q,
)

DT = 0.005  # the core's default step (200 Hz)


def _filterpy(dt: float, q_over_r: float) -> KalmanFilter:
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.B = np.array([[1.0], [0.0], [0.0]])
    kf.Q = Q_discrete_white_noise(dim=3, dt=dt, var=q_over_r)
    kf.R = np.array([[1.0]])
    return kf


@pytest.fixture(scope="module")
def des():
    return design(DT, 8.0)


def test_steady_gain_equals_filterpy_run_to_convergence(des):
    kf = _filterpy(DT, des.q_over_r)
    kf.P = np.eye(3) * 1e3
    for _ in range(5000):
        kf.predict()
        kf.update(np.array([[0.0]]))
    np.testing.assert_allclose(kf.K[:, 0], des.K, rtol=1e-9)
    np.testing.assert_allclose(kf.P, des.P_post, rtol=1e-8)
    np.testing.assert_allclose(kf.P_prior, des.P_prior, rtol=1e-8)


@pytest.mark.parametrize("dt", [0.005, 0.001, 0.01, 1.0 / 3.0])
def test_process_noise_is_filterpys_bit_for_bit(dt):
    for var in (1e-9, 3.7e-4, 1.0, 2.5e3):
        ours, theirs = white_noise_q(dt, var), Q_discrete_white_noise(dim=3, dt=dt, var=var)
        assert ours.dtype == theirs.dtype and ours.shape == (3, 3)
        assert ours.tobytes() == theirs.tobytes()


def test_gain_depends_on_q_over_r_only():
    # scaling q and r together leaves the gain unchanged: one gain serves every channel
    base = steady_state(DT, 123.0).K
    kf = _filterpy(DT, 123.0 * 50.0)
    kf.R = np.array([[50.0]])
    for _ in range(5000):
        kf.predict()
        kf.update(np.array([[0.0]]))
    np.testing.assert_allclose(kf.K[:, 0], base, rtol=1e-9)


def test_runtime_bank_matches_filterpy_on_a_recorded_noisy_signal(des):
    rng = np.random.default_rng(20240611)
    n_ch, n = 5, 1500
    t = np.arange(n) * DT
    # five recordings: sines of different frequency plus white noise
    z = np.stack(
        [np.sin(2 * np.pi * (0.5 + k) * t + k) * (1 + k) + rng.normal(0, 0.05, n) for k in range(n_ch)], axis=1
    )
    bank = KalmanBank(des, n_ch)
    bank.reset(z[0])
    filters = []
    for k in range(n_ch):
        kf = _filterpy(DT, des.q_over_r)
        kf.x = np.array([[z[0, k]], [0.0], [0.0]])
        kf.P = des.P_post.copy()  # start at the steady state: the full filter keeps this gain
        filters.append(kf)
    worst = 0.0
    for i in range(1, n):
        bank.predict()
        bank.update(z[i])
        for k, kf in enumerate(filters):
            kf.predict()
            kf.update(np.array([[z[i, k]]]))
            worst = max(worst, float(np.max(np.abs(kf.x[:, 0] - bank.x[:, k]))))
    assert worst < 1e-9


def test_predict_only_and_known_input_equal_filterpy_steady_state_forms(des):
    """Masked ticks (no fresh sample) predict only; the known input u shifts the value (B)."""
    rng = np.random.default_rng(7)
    n_ch, n = 4, 800
    z = np.cumsum(rng.normal(0, 0.1, (n, n_ch)), axis=0)
    u = rng.normal(0, 0.01, (n, n_ch))
    mask = rng.random((n, n_ch)) > 0.3
    bank = KalmanBank(des, n_ch)
    bank.reset(z[0])
    filters = []
    for k in range(n_ch):
        kf = _filterpy(DT, des.q_over_r)
        kf.x = np.array([[z[0, k]], [0.0], [0.0]])
        kf.K = des.K.reshape(3, 1).copy()
        filters.append(kf)
    worst = 0.0
    for i in range(1, n):
        bank.predict(u[i])
        bank.update(z[i], mask[i])
        for k, kf in enumerate(filters):
            kf.predict_steadystate(u=np.array([[u[i, k]]]))
            if mask[i, k]:
                kf.update_steadystate(np.array([[z[i, k]]]))
            worst = max(worst, float(np.max(np.abs(kf.x[:, 0] - bank.x[:, k]))))
    assert worst < 1e-9


def test_single_predict_equals_filterpy_predict(des):
    x = np.array([0.3, -1.2, 4.0])
    kf = _filterpy(DT, des.q_over_r)
    kf.x = x.reshape(3, 1).copy()
    kf.predict(u=np.array([[0.25]]))
    bank = KalmanBank(des, 1)
    bank.x[:, 0] = x
    bank.predict(np.array([0.25]))
    np.testing.assert_allclose(bank.x[:, 0], kf.x[:, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(predict(x.copy(), des.F, 0.25), kf.x[:, 0], rtol=0, atol=1e-15)


def test_functional_forms_equal_the_bank(des):
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 6))
    z = rng.normal(size=6)
    bank = KalmanBank(des, 6)
    bank.x[:] = x
    bank.predict()
    bank.update(z)
    np.testing.assert_allclose(update(predict(x, des.F), z, des.K), bank.x, atol=1e-14)


@pytest.mark.parametrize("order", [1, 2])
def test_ramp_and_parabola_tracked_with_zero_steady_state_error(des, order):
    n = 600
    t = np.arange(n) * DT
    if order == 1:
        y, dy, ddy = 3.0 + 2.5 * t, np.full(n, 2.5), np.zeros(n)
    else:
        y, dy, ddy = -1.0 + 0.7 * t + 4.0 * t * t, 0.7 + 8.0 * t, np.full(n, 8.0)
    bank = KalmanBank(des, 1)
    bank.reset(y[0])
    for i in range(1, n):
        bank.predict()
        bank.update(y[i : i + 1])
    # after the transient (~0.46 s to 1e-3 of the initial error; 3 s is far past 1e-9)
    assert abs(bank.x[0, 0] - y[-1]) < 1e-9
    assert abs(bank.x[1, 0] - dy[-1]) < 1e-9
    assert abs(bank.x[2, 0] - ddy[-1]) < 1e-7


@pytest.mark.parametrize("bw", [4.0, 8.0, 12.0])
def test_design_bandwidth_measured_on_a_simulated_sine(bw):
    """Feed sin(2 pi f t) at f = bandwidth: the rate estimate's amplitude is 1/sqrt(2) of the true one."""
    des = design(DT, bw)
    assert abs(des.bandwidth_hz() - bw) < 1e-6 * bw
    n = 4000
    t = np.arange(n) * DT
    w = 2 * np.pi * bw
    bank = KalmanBank(des, 1)
    bank.reset(0.0)
    rate = np.empty(n)
    for i in range(n):
        bank.predict()
        bank.update(np.sin(w * t[i : i + 1]))
        rate[i] = bank.x[1, 0]
    tail = rate[n // 2 :]
    amp = math.sqrt(2.0 * np.mean(tail**2))
    assert amp / w == pytest.approx(1.0 / math.sqrt(2.0), rel=2e-3)


def test_low_frequency_rate_is_the_derivative(des):
    # the gain error grows like f^2 toward the resonance near bandwidth/2: 0.08 % at 0.1 Hz
    f = 0.1
    assert des.rate_gain(f) == pytest.approx(1.0, abs=2e-3)
    assert 0.0 < des.rate_delay(f) < 0.01


def test_settling_time_bounds_the_start_up_transient(des):
    # a parabola from a zero-rate start: after settling_time(1e-3) the rate error is < 1e-3 of its start
    ts = des.settling_time(1e-3)
    n = int(3 * ts / DT)
    t = np.arange(n) * DT
    y = 2.0 * t + 0.5 * t * t
    bank = KalmanBank(des, 1)
    bank.reset(y[0])
    err0 = 2.0
    errs = []
    for i in range(1, n):
        bank.predict()
        bank.update(y[i : i + 1])
        errs.append(abs(bank.x[1, 0] - (2.0 + t[i])) / err0)
    k = int(math.ceil(ts / DT))
    assert max(errs[k:]) < 2e-2  # the slowest mode's envelope, times the non-normal transient factor
    assert errs[-1] < 1e-4


def test_bandwidth_above_a_quarter_of_nyquist_is_refused():
    with pytest.raises(ConfigError, match=r"\[kalman\]\.bandwidth_hz: expected"):
        q_over_r_for_bandwidth(DT, 30.0)


def test_kalman_config_validation():
    with pytest.raises(ConfigError, match="bandwidth_hz: expected 0.1..100 Hz, got 0.0"):
        KalmanConfig(bandwidth_hz=0.0).validate("cal.toml: [kalman]")
    with pytest.raises(ConfigError, match="settle_s: expected"):
        KalmanConfig(settle_s=-1.0).validate("cal.toml: [kalman]")
    KalmanConfig().validate("cal.toml: [kalman]")


def _brent_cases():
    rng = np.random.default_rng(20261225)
    cases = [
        (lambda x: x**3 - 2 * x - 5, 2.0, 3.0, {}),
        (lambda x: math.cos(x) - x, 0.0, 1.0, {}),
        (lambda x: math.exp(x) - 10.0, -5.0, 5.0, {"xtol": 1e-10}),
        (lambda x: (x - 0.3) ** 5, -1.0, 2.0, {}),  # flat: many bisections
        (lambda x: math.atan(50 * (x - 0.7)), -10.0, 10.0, {}),
        (lambda x: 1.0 if x > 0.25 else -1.0, 0.0, 1.0, {}),  # a step: bisection only
        (lambda x: x - 2.0, 2.0, 5.0, {}),  # a root at an end
    ]
    for _ in range(200):
        c = rng.normal(size=4)
        root = rng.uniform(-3, 3)
        cases.append(
            (
                lambda x, c=c, r=root: (x - r) * (c[0] ** 2 + 0.1 + c[1] * (x - r) ** 2) + c[2] * (x - r) ** 3,
                root - rng.uniform(0.1, 4),
                root + rng.uniform(0.1, 4),
                {"xtol": 10 ** rng.uniform(-14, -6)},
            )
        )
    return cases


def test_brent_root_is_scipys_brentq_bit_for_bit():
    from scipy.optimize import brentq

    def outcome(find, f, a, b, kw):
        try:
            return float(find(f, a, b, **kw)).hex()
        except ValueError:  # not bracketed (a random cubic may have three roots)
            return "ValueError"

    outcomes = [(outcome(brent_root, *case), outcome(brentq, *case)) for case in _brent_cases()]
    assert all(ours == theirs for ours, theirs in outcomes), [o for o in outcomes if o[0] != o[1]]
    assert sum(ours != "ValueError" for ours, _ in outcomes) > 150
    with pytest.raises(ValueError, match="different signs"):
        brent_root(lambda x: x * x + 1, -1.0, 1.0)
    with pytest.raises(RuntimeError, match="did not converge in 3 iterations"):
        brent_root(lambda x: math.cos(x) - x, 0.0, 1.0, maxiter=3)


@pytest.mark.parametrize("dt, bw", [(0.005, 5.0), (0.005, 12.0), (0.001, 30.0), (0.01, 2.0)])
def test_the_design_searches_give_scipys_roots(dt, bw, monkeypatch):
    """The two searches of the design (the bandwidth of a filter, the q/r of a bandwidth) with
    scipy's brentq in place of ours: the same q/r, bit for bit."""
    from scipy.optimize import brentq

    import ecu_fdi.core.kalman as kalman

    ours = kalman.q_over_r_for_bandwidth.__wrapped__(dt, bw)
    monkeypatch.setattr(kalman, "brent_root", lambda f, a, b, **kw: float(brentq(f, a, b, **kw)))
    assert kalman.q_over_r_for_bandwidth.__wrapped__(dt, bw).hex() == ours.hex()
