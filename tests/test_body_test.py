"""Bs1 against the body channels (docs/method.md#bs1-against-the-body-channels).

* the hypothesis regressors ``ResidualSample.H`` are the damper residuals' derivatives along
  each body-channel fault, through the same filter (against finite differences of the
  generator itself);
* the low-pass that gives them the channels' values is a unit-gain 2nd-order Butterworth;
* ``BodyTest`` favours Bs1 on data a Bs1 change makes, and a rival on data a channel's fault
  makes (seeded synthetic data);
* end to end on an ISO 8608 class-C road: a Bs1 change is named alone (C1A20-92), and body
  channels' faults never are.
"""

from __future__ import annotations

import cmath
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.names import CHANNELS
from ecu_fdi.core import residuals as R
from ecu_fdi.core.body_test import RIVALS, BodyTest
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.shell.replay import replay
from plant_sim.bench.inprocess import run_virtual
from plant_sim.runner import PlantSession
from plant_sim.scenario import scenario_from_table

ROOT = Path(__file__).resolve().parent.parent
DB = default_database()


def iso_c(duration: float, faults=(), sensor_faults=(), seed: int = 3):
    table = tomllib.loads((ROOT / "scenarios" / "iso8608_c.toml").read_text())
    table.update(duration_s=duration, seed=seed)
    table["faults"] = [dict(f) for f in faults]
    table["sensor_faults"] = [dict(f) for f in sensor_faults]
    return scenario_from_table(table, "test")


@pytest.fixture(scope="module")
def inputs():
    """The residual generator's inputs over 6 s of class C with a Bs1 change from 3 s."""
    sc = iso_c(6.0, faults=[{"component": "Bs1", "change": -0.15, "start_s": 3.0, "end_s": 6.0}])
    session = PlantSession(sc)
    frames = []
    while not session.done:
        frames.extend(session.advance())
    cal = load_calibration()
    ecu = Ecu(cal, DB)
    rec = []
    gen = ecu.core.residuals
    step = gen.step

    def recording(values, fresh, valid):
        rec.append((values.copy(), fresh.copy(), valid.copy()))
        return step(values, fresh, valid)

    gen.step = recording
    replay(frames, ecu, keep_frames=False, monitor_residuals=False)
    return cal, rec


def _damper_residuals(cal, rec):
    g = R.ResidualGenerator(cal)
    return np.array([g.step(*x).r[4:].copy() for x in rec])


def test_hypothesis_regressors_are_the_damper_residuals_derivatives_along_each_fault(inputs, monkeypatch):
    """With the low-pass made the identity, H of each hypothesis equals (r(x + eps d) - r(x)) / eps
    of the generator itself, d = the channel's value (gain) or 1 (offset), to the finite
    difference's own error: the partial derivatives, the filter and the map are right."""
    cal, rec = inputs
    monkeypatch.setattr(R, "_biquad_lowpass", lambda fc, fs: (1.0, 0.0, 0.0, 0.0, 0.0))
    g = R.ResidualGenerator(cal)
    H = np.array([g.step(*x).H.copy() for x in rec])
    r0 = _damper_residuals(cal, rec)
    settled = np.abs(H).max(axis=(1, 2)) > 0.0  # H is zero until the generalised forces are settled
    assert settled.sum() > len(rec) // 2
    eps = 1e-5
    for h, (ch, kind) in enumerate(R.BODY_HYPOTHESES):
        k = CHANNELS.index(ch)
        moved = []
        for v, f, a in rec:
            v = v.copy()
            v[k] += eps * (v[k] if kind == "gain" else 1.0)
            moved.append((v, f, a))
        fd = (_damper_residuals(cal, moved) - r0) / eps
        scale = np.abs(fd[settled]).max()
        err = np.abs(fd[settled] - H[settled, :, h]).max()
        assert scale > 0.0, (ch, kind)
        # roll and pitch enter through sin/cos: the difference's second-order term is eps-sized
        assert err <= 1e-3 * scale, (ch, kind, err, scale)


def test_the_hypotheses_low_pass_is_a_unit_gain_butterworth():
    b0, b1, b2, a1, a2 = R._biquad_lowpass(R.HYPOTHESIS_LOWPASS_HZ, 200.0)

    def gain(f_hz):
        z = cmath.exp(-2j * math.pi * f_hz / 200.0)
        return abs((b0 + b1 * z + b2 * z * z) / (1.0 + a1 * z + a2 * z * z))

    assert gain(0.0) == pytest.approx(1.0, abs=1e-12)
    assert gain(R.HYPOTHESIS_LOWPASS_HZ) == pytest.approx(1.0 / math.sqrt(2.0), rel=1e-9)
    assert gain(30.0) < 0.011  # two decades a decade above: -40 dB per decade


def _synthetic(rng, n, kind):
    """n ticks of Res5..7 and regressors: the Bs1 regressor along (1, 1, -1), smooth random
    hypothesis and body regressors, white noise of 80 N; the residual made by ``kind``."""
    t = np.arange(n) * 0.005
    xb = np.outer(150.0 * np.sin(2 * math.pi * 1.3 * t) + 100.0 * np.sin(2 * math.pi * 7.1 * t + 1.0), [1, 1, -1])
    freqs = rng.uniform(0.3, 6.0, size=(R.N_HYP + R.N_BODY, 3))
    phases = rng.uniform(0, 2 * math.pi, size=freqs.shape)
    regs = 200.0 * np.sin(2 * math.pi * freqs[None] * t[:, None, None] + phases[None])  # (n, 13, 3)
    H = regs[:, : R.N_HYP].transpose(0, 2, 1)
    Zd = regs[:, R.N_HYP :].transpose(0, 2, 1)
    noise = rng.normal(0.0, 80.0, size=(n, 3))
    if kind == "bs1":
        r5 = -0.1 * xb + noise
    elif kind == "healthy":
        r5 = noise
    else:
        r5 = 0.1 * H[:, :, kind] + noise
    return xb, H, Zd, r5


@pytest.mark.parametrize("kind", ["bs1", "healthy", 2, 7])
def test_the_body_test_favours_what_made_the_data(kind):
    rng = np.random.default_rng(20261225)
    n = 3000
    xb, H, Zd, r5 = _synthetic(rng, n, kind)
    bt = BodyTest(0.005, gamma=1.0, llr=10.0, warmup_s=1.0)
    S = np.zeros((7, 8))
    Z = np.zeros((7, 3))
    r = np.zeros(7)
    usable = np.ones(7, dtype=bool)
    for i in range(n):
        S[4:, 4] = xb[i]
        Z[4:] = Zd[i]
        r[4:] = r5[i]
        bt.step(r, S, usable, H[i], Z, hold=False)
    if kind == "bs1":
        assert bt.favours_bs1 and not bt.open, bt.llr
    elif kind == "healthy":
        assert not bt.favours_bs1 and bt.open, bt.llr  # nothing to tell: neither wins by the margin
    else:
        ch = R.BODY_HYPOTHESES[kind][0]
        names = [name for name, _ in RIVALS]
        assert not bt.favours_bs1 and not bt.open
        assert bt.llr[names.index(ch)] <= -10.0, bt.llr


def test_an_alarm_episode_is_weighed_on_its_own_data():
    """A rival's long evidence before a damper alarm episode does not weigh on it: the episode
    starts from the blocks just before its alarms."""
    rng = np.random.default_rng(7)
    bt = BodyTest(0.005, gamma=1.0, llr=10.0, warmup_s=1.0)
    S, Z, r = np.zeros((7, 8)), np.zeros((7, 3)), np.zeros(7)
    usable = np.ones(7, dtype=bool)

    def feed(kind, n, hold):
        xb, H, Zd, r5 = _synthetic(rng, n, kind)
        for i in range(n):
            S[4:, 4], Z[4:], r[4:] = xb[i], Zd[i], r5[i]
            bt.step(r, S, usable, H[i], Z, hold)

    feed(4, 4000, hold=False)  # a rival's evidence, no alarm
    assert not bt.favours_bs1 and not bt.episode
    feed("bs1", 1600, hold=True)  # then a Bs1 change that alarms
    assert bt.episode and bt.favours_bs1, bt.llr


def _decisions(sc):
    res = run_virtual(sc, noise="default")
    return res.dtcs.detections(), res.dtcs.other_dtcs()


def test_a_bs1_change_on_a_class_c_road_is_named_alone():
    det, other = _decisions(iso_c(25.0, faults=[{"component": "Bs1", "change": -0.15, "start_s": 8.0, "end_s": 25.0}]))
    alone = [d for d in det if d["dtc"] == "C1A20-92"]
    assert alone and alone[0]["detected_s"] > 8.0, det
    assert all(d["candidates"] == ["Bs1"] for d in det), det
    assert abs(alone[0]["estimated_change"] + 0.15) <= 0.03, alone


@pytest.mark.parametrize(
    "fault",
    [
        {"signal": "BodyRoll", "kind": "offset", "size": 0.02},
        {"signal": "BodyRoll", "kind": "gain", "size": 0.3},
        {"signal": "BodyRateZ", "kind": "offset", "size": 0.02},
        {"signal": "BodyVx", "kind": "gain", "size": 0.1},
        {"signal": "BodyPitch", "kind": "drift", "size": 0.002},
    ],
    ids=lambda f: f"{f['signal']}-{f['kind']}",
)
def test_a_body_channels_fault_is_never_blamed_on_bs1_alone(fault):
    det, _other = _decisions(iso_c(25.0, sensor_faults=[{**fault, "onset_s": 8.0}]))
    # a candidate set with Bs1 (C1A30-92 {Bs1}, beside the channels' DTCs) is allowed, Bs1 alone is not
    assert not [d for d in det if d["dtc"] != "C1A30-92"], det
