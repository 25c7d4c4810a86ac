"""Residual evaluation, identification and the diagnosis glue, on synthetic residuals.

The residuals follow the evaluator's input contract: ``r = S theta + e`` with the
sensitivity structure of docs/method.md#sensitivities (``S[i, i] = v_i`` for the springs, ``Bs_k v_k`` with
signs for the dampers), corner compression speeds ``v`` as sines of distinct frequencies
(like the paper's road inputs), and coloured noise ``e`` (white noise through a 2nd-order
8 Hz low-pass, like the Kalman-filtered sensor noise). Every random draw is seeded; rerun
one case with its seed to reproduce it.
"""

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, freqz, lfilter

from ecu_fdi.contract.errors import ConfigError, FdiError
from ecu_fdi.contract.names import COMPONENTS, SENSOR_NODES
from ecu_fdi.contract.uds import CONFIRMED_DTC, TEST_FAILED, TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.diagnostics import Diagnostics
from ecu_fdi.core.dtc import NOT_ISOLABLE, component_dtc, is_sensor_dtc, node_dtc
from ecu_fdi.core.evaluation import Evaluator
from ecu_fdi.core.signature import FSM
from ecu_fdi.core.tick import NodeStatus

_spec = importlib.util.spec_from_file_location(
    "fit_noise_tool", Path(__file__).resolve().parent.parent / "tools" / "fit_noise.py"
)
_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_tool)
fit_noise = _tool.fit_noise

BASE = load_calibration()
DT = BASE.ecu.dt
BS = np.asarray(BASE.vehicle.Bs)
OMEGA = np.array([20.0, 30.0, 25.0, 17.0])  # rad/s, one per corner
AMP = (0.6, 0.4, 0.4, 0.4)  # m/s compression-speed amplitudes
SIGMA = (0.005,) * 4 + (10.0,) * 3  # residual noise: m/s (Res1..4), N (Res5..7)
LOWPASS = butter(2, 8.0 / (0.5 / DT))
OK_NODES = np.zeros(len(SENSOR_NODES), dtype=np.int8)
C_DTCS = {component_dtc(c).dtc for c in COMPONENTS}


def sensitivity(v: np.ndarray) -> np.ndarray:
    """(T, 7, 8) sensitivity of Res1..Res7 to the relative changes of Ks1..Ks4, Bs1..Bs4
    (docs/method.md#sensitivities)."""
    S = np.zeros((v.shape[0], 7, 8))
    for i in range(4):
        S[:, i, i] = v[:, i]  # spring residual i: theta_Ks_i v_i
    S[:, 4, 4], S[:, 4, 5] = BS[0] * v[:, 0], BS[1] * v[:, 1]  # Res5 = ResA + ResB
    S[:, 5, 4], S[:, 5, 6] = BS[0] * v[:, 0], BS[2] * v[:, 2]  # Res6 = ResA + ResC
    S[:, 6, 4], S[:, 6, 7] = -BS[0] * v[:, 0], BS[3] * v[:, 3]  # Res7 = -ResA + ResD
    return S


def coloured_noise(rng, n: int, sigma) -> np.ndarray:
    e = lfilter(*LOWPASS, rng.normal(size=(n + 400, 7)), axis=0)[400:]
    return e / e.std(axis=0) * np.asarray(sigma)


def scenario(duration, faults=(), sigma=SIGMA, seed=0, amp=AMP, usable_from=0.5):
    """Synthetic tick data: t, r (T, 7), S (T, 7, 8), usable (T, 7); faults are (component, change, t0, t1)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(duration / DT))) * DT
    v = np.asarray(amp) * np.sin(t[:, None] * OMEGA + np.array([0.0, 0.3, 0.6, 0.9]))
    S = sensitivity(v)
    theta = np.zeros((t.size, 8))
    for comp, change, t0, t1 in faults:
        theta[(t >= t0) & (t < t1), COMPONENTS.index(comp)] += change
    r = np.einsum("tij,tj->ti", S, theta)
    if sigma is not None:
        r = r + coloured_noise(rng, t.size, sigma)
    usable = np.broadcast_to((t >= usable_from)[:, None], r.shape).copy()
    return t, r, S, usable


def with_eval(cal, **changes):
    return dataclasses.replace(cal, evaluation=dataclasses.replace(cal.evaluation, **changes))


def without_sequential(cal):
    """``cal`` with the windowed tests alone (no evidence over minutes)."""
    return dataclasses.replace(cal, sequential=dataclasses.replace(cal.sequential, enabled=False))


# The noise calibration the lead would do: corr_ticks fitted on a healthy noisy run (its own seed).
_t, _r, _S, _u = scenario(40.0, seed=1000)
FIT = fit_noise(_r[_u[:, 0]], _S[_u[:, 0]], _u[_u[:, 0]], BASE)
CAL = with_eval(BASE, corr_ticks=tuple(float(g) for g in FIT.corr_ticks))


def run(cal, t, r, S, usable, nodes=None, overrun=None):
    """Drive Diagnostics over a scenario; collect per-tick outputs and all DTC events."""
    diag = Diagnostics(cal)
    out = {"alarms": [], "completed": [], "thresholds": [], "estimates": [], "iso": [], "events": []}
    for k in range(t.size):
        res = diag.step(
            r[k],
            S[k],
            usable[k],
            None,
            OK_NODES if nodes is None else nodes[k],
            False if overrun is None else bool(overrun[k]),
        )
        out["alarms"].append(res.alarms)
        out["completed"].append(res.completed)
        out["thresholds"].append(res.thresholds)
        out["estimates"].append(res.estimates)
        out["iso"].append(res.isolation)
        out["events"] += [(t[k], e) for e in res.events]
    for key in ("alarms", "completed", "thresholds", "estimates"):
        out[key] = np.array(out[key])
    out["diag"] = diag
    return out


def failed_dtcs(out):
    return {e.dtc for _, e in out["events"] if e.status & TEST_FAILED}


# -- noise calibration ------------------------------------------------------------------------


def test_fit_noise_measures_sigma_and_the_coloured_noise_inflation():
    """gamma of a sine regressor at w0 is the noise PSD there over the white level: |H(w0)|^2 / sum h^2."""
    _, h = freqz(*LOWPASS, worN=OMEGA * DT)
    impulse = lfilter(*LOWPASS, np.r_[1.0, np.zeros(4000)])
    gamma_expected = np.abs(h) ** 2 / np.sum(impulse**2)
    assert FIT.sigma == pytest.approx(np.asarray(SIGMA), rel=0.05)
    # spring residual i has the single regressor v_i at OMEGA[i]
    assert FIT.corr_ticks[:4] == pytest.approx(gamma_expected, rel=0.2)
    assert "corr_ticks = [" in FIT.toml() and "sigma = [" in FIT.toml()


# -- detection, isolation, identification --------------------------------------------------------


@pytest.mark.parametrize("change", [-0.05, 0.05])
@pytest.mark.parametrize("comp", COMPONENTS)
def test_single_fault_alarms_its_signature_only_is_isolated_and_identified(comp, change):
    k = COMPONENTS.index(comp)
    t, r, S, u = scenario(7.0, [(comp, change, 2.0, 5.0)], seed=k * 2 + (change > 0))
    out = run(CAL, t, r, S, u)
    # alarms only on the residuals of the component's column (docs/method.md#fault-signature-matrix), and on all of them
    assert not out["alarms"][:, ~FSM[:, k]].any()
    assert out["alarms"][(t > 2.0) & (t < 5.0)][:, FSM[:, k]].any(axis=0).all()
    # the isolation never names another component, and names this one; Bs1's column is also that
    # of five body channels (docs/method.md#sensor-faults), and this test feeds r and S only, without
    # the regressors the body test needs (H, Z): never Bs1 alone but C1A30-92 {Bs1}
    named = {iso.component for iso in out["iso"] if iso.component is not None}
    shared = comp == "Bs1"
    assert named == (set() if shared else {comp})
    # its DTC is confirmed during the fault, no other suspension DTC ever fails, testFailed heals
    own = NOT_ISOLABLE.dtc if shared else component_dtc(comp).dtc
    confirmed = [
        (tt, e) for tt, e in out["events"] if e.dtc == own and e.status & CONFIRMED_DTC and e.status & TEST_FAILED
    ]
    assert confirmed and 2.0 < confirmed[0][0] < 5.0
    assert confirmed[0][1].candidates == (comp,)
    # (beside C1A30-92 {Bs1}, the body channels' candidate DTCs C1Bxx-64)
    assert {d for d in failed_dtcs(out) if not is_sensor_dtc(d)} == {own}
    assert not out["diag"].dem.status(own) & TEST_FAILED
    # the identified change, as it stood when the fault ended, within 2 percentage points
    est = out["estimates"][np.searchsorted(t, 5.0) - 1, k]
    assert est == pytest.approx(change, abs=0.02)


@pytest.mark.parametrize("comp", ["Ks3", "Bs1", "Bs4"])
def test_noise_free_fault_is_identified_closely(comp):
    k = COMPONENTS.index(comp)
    t, r, S, u = scenario(7.0, [(comp, -0.05, 2.0, 5.0)], sigma=None)
    out = run(BASE, t, r, S, u)
    own = NOT_ISOLABLE.dtc if comp == "Bs1" else component_dtc(comp).dtc  # Bs1: shared by body channels
    assert {d for d in failed_dtcs(out) if not is_sensor_dtc(d)} == {own}
    assert out["estimates"][np.searchsorted(t, 5.0) - 1, k] == pytest.approx(-0.05, abs=0.005)


def test_identification_is_unbiased_and_its_sigma_is_honest():
    """Over seeds, the Ks2 estimate centres on the true change and spreads as its reported sigma says."""
    ests, sigmas = [], []
    for seed in range(10):
        t, r, S, u = scenario(5.0, [("Ks2", 0.06, 1.0, 5.0)], sigma=(0.01,) * 4 + (20.0,) * 3, seed=200 + seed)
        ev = Evaluator(CAL)
        for k in range(t.size):
            res = ev.step(r[k], S[k], u[k])
        ests.append(res.estimates[1])
        sigmas.append(res.est_sigma[1])
    ests, sigma = np.array(ests), float(np.mean(sigmas))
    assert np.isfinite(ests).all()
    assert abs(ests.mean() - 0.06) < 3 * sigma / np.sqrt(len(ests)) + 0.002
    assert 0.4 < ests.std(ddof=1) / sigma < 2.0


def test_dampers_are_identified_jointly():
    t, r, S, u = scenario(6.0, [("Bs3", -0.06, 1.5, 6.0)], seed=31)
    out = run(CAL, t, r, S, u)
    est = out["estimates"][-1]
    sig = out["diag"].evaluator.est_sig
    assert est[6] == pytest.approx(-0.06, abs=0.015)
    others = [4, 5, 7]
    assert (np.abs(est[others]) < 3 * sig[others] + 0.005).all()


def test_double_damper_fault_reports_a_candidate_set_never_one_component():
    """The windows see one signature no single damper has: a candidate set, never one damper.
    The sequential tests weigh each damper's own evidence (a single-fault bank): they may name
    a changed damper, each with its own DTC, but never a healthy one."""
    t, r, S, u = scenario(6.0, [("Bs1", -0.06, 1.5, 6.0), ("Bs2", 0.06, 1.5, 6.0)], seed=41)
    out = run(CAL, t, r, S, u)
    assert all(iso.component is None for iso in out["iso"])
    named = failed_dtcs(out) & C_DTCS
    assert named <= {component_dtc("Bs1").dtc, component_dtc("Bs2").dtc}
    out = run(without_sequential(CAL), t, r, S, u)
    assert not failed_dtcs(out) & C_DTCS
    ambiguous = [iso for iso in out["iso"] if iso.ambiguous]
    assert ambiguous and {"Bs1", "Bs2"} <= set(ambiguous[-1].candidates)
    nis = [e for _, e in out["events"] if e.status & TEST_FAILED and e.candidates and e.dtc not in C_DTCS]
    assert nis and {"Bs1", "Bs2"} <= set(nis[0].candidates)


# -- no false alarms, not completed -------------------------------------------------------------


def test_no_alarm_on_noise_alone_over_a_long_run():
    t, r, S, u = scenario(120.0, seed=77)
    out = run(CAL, t, r, S, u)
    assert not out["alarms"].any()
    assert failed_dtcs(out) == set()


def test_model_mismatch_below_the_tolerance_never_alarms_even_when_significant():
    """Noise-free, every parameter 1 % off (inside theta_min = 2 %): statistically clear, not relevant."""
    t, r, S, u = scenario(20.0, sigma=None)
    r = r + 0.01 * S.sum(axis=2) + 1e-4 * np.sin(3.0 * t)[:, None]
    out = run(BASE, t, r, S, u)
    assert not out["alarms"].any()
    assert failed_dtcs(out) == set()


def test_zero_excitation_is_not_completed_never_passed():
    t, r, S, u = scenario(10.0, amp=(0.0, 0.0, 0.0, 0.0))
    out = run(CAL, t, r, S, u)
    assert not out["completed"].any() and not out["alarms"].any()
    dem = out["diag"].dem
    for c in COMPONENTS:
        assert dem.status(component_dtc(c).dtc) & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    assert np.isfinite(out["thresholds"]).all()


def test_an_unexcited_corner_leaves_only_its_damper_untested():
    t, r, S, u = scenario(8.0, amp=(0.6, 0.4, 0.4, 0.0))
    out = run(CAL, t, r, S, u)
    dem = out["diag"].dem
    assert dem.status(component_dtc("Bs4").dtc) & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    assert dem.status(component_dtc("Ks4").dtc) & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    for c in ("Ks1", "Ks2", "Ks3", "Bs1", "Bs2", "Bs3"):
        assert not dem.status(component_dtc(c).dtc) & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE  # tested, passed
    assert out["completed"][-1, 6]  # Res7 still tests Bs1


def test_threshold_follows_the_excitation():
    """tau = sum_k (theta_min + z sigma_theta_k) |S_jk| + noise band: above theta_min |S|, nearly proportional."""
    t, r, S_lo, u = scenario(4.0, amp=(0.2,) * 4, sigma=None)
    lo = run(CAL, t, r, S_lo, u)["thresholds"]
    t, r, S_hi, u = scenario(4.0, amp=(0.4,) * 4, sigma=None)
    hi = run(CAL, t, r, S_hi, u)["thresholds"]
    band = Evaluator(CAL).thr0  # the noise band alone (nu = 1 without noise)
    late = slice(int(2.0 / DT), None)
    tol = np.abs(S_hi[late]).sum(axis=2) * 0.02  # theta_min |S|: what the tolerated change produces
    assert (hi[late] - band >= tol - 1e-12).all()
    # sigma_theta halves when the excitation doubles, so the excitation part grows a little less than 2x
    ratio = (hi[late] - band).max(axis=0) / (lo[late] - band).max(axis=0)
    assert ((ratio > 1.7) & (ratio <= 2.0 + 1e-9)).all()
    zero = run(CAL, *scenario(2.0, amp=(0.0,) * 4, sigma=None))["thresholds"]
    assert np.allclose(zero, band)


def test_a_sensor_node_that_stops_gives_its_comm_dtc_and_no_suspension_dtc():
    t, r, S, u = scenario(6.0, seed=5)
    lost = (t >= 2.0) & (t < 4.0)
    r[lost, 4:] = 5e4 * np.sin(t[lost, None])  # garbage in the damper residuals...
    u[lost, 4:] = False  # ...which the residual generator flags unusable (BMU silent)
    nodes = np.zeros((t.size, len(SENSOR_NODES)), dtype=np.int8)
    nodes[lost, SENSOR_NODES.index("BMU")] = NodeStatus.MISSING
    out = run(CAL, t, r, S, u, nodes=nodes)
    assert not out["alarms"].any()
    assert not out["completed"][lost][:, 4:].any()
    failed = failed_dtcs(out)
    assert failed == {node_dtc("BMU", "missing").dtc}
    assert not out["diag"].dem.status(node_dtc("BMU", "missing").dtc) & TEST_FAILED  # healed after 4 s


def test_invalid_node_data_gives_the_0x81_dtc():
    t, r, S, u = scenario(2.0, seed=6)
    nodes = np.zeros((t.size, len(SENSOR_NODES)), dtype=np.int8)
    nodes[t >= 1.0, SENSOR_NODES.index("CORNER_RL")] = NodeStatus.INVALID
    out = run(CAL, t, r, S, u, nodes=nodes)
    assert failed_dtcs(out) == {node_dtc("CORNER_RL", "invalid").dtc}


def test_comm_tests_wait_for_the_first_ok_or_the_startup_delay():
    t, r, S, u = scenario(CAL.dem.comm_startup_s + 1.0, seed=8)
    nodes = np.full((t.size, len(SENSOR_NODES)), NodeStatus.MISSING, dtype=np.int8)
    nodes[t >= 0.2] = NodeStatus.OK  # all nodes come up after 0.2 s, before comm_startup_s
    nodes[t >= 0.2, SENSOR_NODES.index("PTS")] = NodeStatus.MISSING  # except PTS, which never does
    out = run(CAL, t, r, S, u, nodes=nodes)
    failed = [(tt, e.dtc) for tt, e in out["events"] if e.status & TEST_FAILED]
    assert {d for _, d in failed} == {node_dtc("PTS", "missing").dtc}
    assert min(tt for tt, _ in failed) >= CAL.dem.comm_startup_s


def test_overrun_dtc_fails_on_an_overrun_tick():
    t, r, S, u = scenario(1.0, seed=9)
    overrun = np.zeros(t.size, dtype=bool)
    overrun[100] = True
    out = run(CAL, t, r, S, u, overrun=overrun)
    failed = [(tt, e) for tt, e in out["events"] if e.status & TEST_FAILED]
    assert len(failed) == 1 and failed[0][0] == t[100]


# -- configuration and inputs ---------------------------------------------------------------------


def test_chi_square_normalisation_gives_the_nominal_false_alarm_rate():
    """White noise, gamma = 1, one window, no relevance gate: the test fires at about alpha per tick."""
    cal = with_eval(
        BASE,
        windows_s=(0.5,),
        decision_s=0.02,
        alpha=0.02,
        theta_min=(1e-9,) * 8,
        release_ratio=1.0,
        sigma=(0.01,) * 4 + (20.0,) * 3,
        corr_ticks=(1.0,) * 7,
        sigma_online=False,
    )
    rng = np.random.default_rng(11)
    t, _, S, u = scenario(200.0, sigma=None)
    r = rng.normal(size=(t.size, 7)) * np.asarray((0.01,) * 4 + (20.0,) * 3)
    ev = Evaluator(cal)
    fired = np.zeros(7)
    n = 0
    for k in range(t.size):
        res = ev.step(r[k], S[k], u[k])
        if res.completed.all():
            fired += res.alarms
            n += 1
    rate = fired / n
    assert rate == pytest.approx(np.full(7, 0.02), abs=0.012)


def test_wrong_input_shapes_are_an_error():
    ev = Evaluator(BASE)
    with pytest.raises(FdiError, match="expected r"):
        ev.step(np.zeros(6), np.zeros((7, 8)), np.ones(7, bool))


def test_calibration_knobs_are_validated():
    from ecu_fdi.contract.config import from_table
    from ecu_fdi.core.calibration import EvalConfig

    with pytest.raises(ConfigError, match="decision_s"):
        from_table(EvalConfig, {"windows_s": [0.2, 0.5], "decision_s": 0.3}, "cal.toml: [evaluation]")
    with pytest.raises(ConfigError, match="windows_s"):
        from_table(EvalConfig, {"windows_s": [0.5, 0.2]}, "cal.toml: [evaluation]")
    with pytest.raises(ConfigError, match="unknown key"):
        from_table(EvalConfig, {"window_s": 0.25}, "cal.toml: [evaluation]")


# -- parameter uncertainty in the tests (docs/method.md#parameter-uncertainty-in-the-tests) ----------


def run_uncertain(cal, t, r, S, usable, Z=None, delta_comp=None, delta_body=None):
    """As :func:`run`, with the evaluator's parameter bounds set and Z fed before every tick."""
    diag = Diagnostics(cal)
    if delta_comp is not None or delta_body is not None:
        diag.evaluator.set_uncertainty(
            np.zeros(8) if delta_comp is None else delta_comp, np.zeros(3) if delta_body is None else delta_body
        )
    out = {"alarms": [], "thresholds": [], "events": []}
    for k in range(t.size):
        if Z is not None:
            diag.evaluator.feed_body(Z[k])
        res = diag.step(r[k], S[k], usable[k], None, OK_NODES, False)
        out["alarms"].append(res.alarms)
        out["thresholds"].append(res.thresholds)
        out["events"] += [(t[k], e) for e in res.events]
    out["alarms"] = np.array(out["alarms"])
    out["thresholds"] = np.array(out["thresholds"])
    return out


def test_zero_uncertainty_changes_nothing():
    t, r, S, u = scenario(6.0, faults=[("Bs2", 0.1, 3.0, 6.0)], seed=11)
    plain = run(CAL, t, r, S, u)
    zero = run_uncertain(CAL, t, r, S, u, Z=np.zeros((t.size, 7, 3)), delta_comp=np.zeros(8), delta_body=np.zeros(3))
    assert np.array_equal(plain["alarms"], zero["alarms"])
    assert np.array_equal(plain["thresholds"], zero["thresholds"])


def test_a_spring_known_to_half_a_percent_barely_changes_its_test():
    """delta_Ks = 0.5 % adds exactly 0.5 points to the relevance limit of the spring rows: the displayed
    spring thresholds grow by a few %, a 5 % spring fault is still confirmed as fast."""
    t, r, S, u = scenario(8.0, faults=[("Ks2", 0.05, 4.0, 8.0)], seed=12)
    plain = run_uncertain(CAL, t, r, S, u)
    dc = np.r_[[0.005] * 4, [0.0] * 4]
    unc = run_uncertain(CAL, t, r, S, u, delta_comp=dc)
    healthy = slice(int(1.0 / DT), int(4.0 / DT))
    growth = unc["thresholds"][healthy, :4].mean(axis=0) / plain["thresholds"][healthy, :4].mean(axis=0) - 1.0
    assert (growth > 0).all() and (growth < 0.10).all(), growth
    assert np.array_equal(unc["thresholds"][:, 4:], plain["thresholds"][:, 4:])  # the damper rows: untouched

    def first_alarm(out):
        return t[np.argmax(out["alarms"][:, 1])]

    assert plain["alarms"][:, 1].any() and unc["alarms"][:, 1].any()
    assert first_alarm(unc) - first_alarm(plain) <= 0.1
    assert failed_dtcs(unc) == failed_dtcs(plain) == {component_dtc("Ks2").dtc}


def _mass_like_bs1(t, S, k=10.0 / 3.0):
    """Z whose m column is k times Bs1's column: a 3 % mass error reads as a 10 % change of Bs1."""
    Z = np.zeros((t.size, 7, 3))
    Z[:, 4:, 0] = k * S[:, 4:, 4]
    return Z


def test_a_declared_mass_uncertainty_absorbs_a_mass_error_with_a_damper_signature():
    t, r, S, u = scenario(8.0, seed=13)
    Z = _mass_like_bs1(t, S)
    r = r + Z[:, :, 0] * 0.03  # the car is 3 % heavier than the calibration
    bare = run_uncertain(CAL, t, r, S, u, Z=Z)
    assert bare["alarms"][:, 4:].any()  # without the bound: a damper alarm (Bs1's signature: C1A30-92 {Bs1})
    suspension = C_DTCS | {NOT_ISOLABLE.dtc}
    assert failed_dtcs(bare) & suspension
    told = run_uncertain(CAL, t, r, S, u, Z=Z, delta_body=np.array([0.033, 0.0, 0.0]))
    assert not told["alarms"].any()
    assert not failed_dtcs(told) & suspension
    # the bound on another parameter does not hide it
    other = run_uncertain(CAL, t, r, S, u, Z=Z, delta_body=np.array([0.0, 0.05, 0.05]))
    assert other["alarms"][:, 4:].any()
    # the displayed thresholds carry delta |Z|
    late = slice(int(3.0 / DT), None)
    assert (told["thresholds"][late, 4:] >= 0.033 * np.abs(Z[late, 4:, 0]) + 0.02 * np.abs(S[late, 4:, 4])).all()


def test_a_real_damper_fault_beyond_the_bound_is_still_found():
    t, r, S, u = scenario(8.0, faults=[("Bs2", 0.15, 4.0, 8.0)], seed=14)
    Z = _mass_like_bs1(t, S)
    out = run_uncertain(CAL, t, r, S, u, Z=Z, delta_body=np.array([0.01, 0.0, 0.0]))
    assert component_dtc("Bs2").dtc in failed_dtcs(out)


def test_uncertainty_bounds_are_validated():
    ev = Evaluator(CAL)
    with pytest.raises(FdiError):
        ev.set_uncertainty(np.full(8, -0.1), np.zeros(3))
    with pytest.raises(FdiError):
        ev.set_uncertainty(np.zeros(7), np.zeros(3))
    with pytest.raises(FdiError):
        ev.feed_body(np.zeros((7, 2)))
