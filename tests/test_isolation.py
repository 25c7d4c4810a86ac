"""Isolation from the alarm signature and the joint damper identification (docs/method.md#isolation)."""

import dataclasses
import itertools
import math

import numpy as np
import pytest

from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.isolation import HEALTHY, Isolator, consistent_columns
from ecu_fdi.core.signature import FSM, columns_matching

CAL = load_calibration()
DT = CAL.ecu.dt
ALL = np.ones(7, dtype=bool)
READY = np.ones(8, dtype=bool)
NAN8 = np.full(8, np.nan)


def sig_of(*comps):
    """The single- or multi-fault alarm signature straight from the table of docs/method.md#fault-signature-matrix
    (independent of signature.py)."""
    table = {"Ks1": [1], "Ks2": [2], "Ks3": [3], "Ks4": [4], "Bs1": [5, 6, 7], "Bs2": [5], "Bs3": [6], "Bs4": [7]}
    out = np.zeros(7, dtype=bool)
    for c in comps:
        out[[i - 1 for i in table[c]]] = True
    return out


def estimates(**changes):
    """Joint estimates with a small standard deviation (a well-excited identification)."""
    est = np.full(8, np.nan)
    est[4:] = 0.0
    for c, v in changes.items():
        est[COMPONENTS.index(c)] = v
    sigma = np.where(np.isnan(est), np.nan, 0.003)
    return est, sigma


def test_full_signatures_match_like_columns_matching():
    for bits in itertools.product([False, True], repeat=7):
        alarms = np.array(bits)
        match, _ = consistent_columns(alarms, ALL, FSM)
        assert [c for c, m in zip(COMPONENTS, match, strict=True) if m] == columns_matching(alarms)


def test_a_test_not_completed_is_unknown_not_passed():
    alarms = sig_of("Bs1").copy()
    alarms[6] = False  # Res7 silent...
    completed = ALL.copy()
    completed[6] = False  # ...because its test is not completed
    match, explains = consistent_columns(alarms, completed, FSM)
    assert [c for c, m in zip(COMPONENTS, match, strict=True) if m] == ["Bs1"]
    # had Res7 passed, Bs1 would be excluded and only the partial explanations remain
    match, explains = consistent_columns(alarms, ALL, FSM)
    assert not match.any()
    assert [c for c, m in zip(COMPONENTS, explains, strict=True) if m] == ["Bs2", "Bs3"]


def test_healthy_without_alarms():
    iso = Isolator(CAL.evaluation, DT)
    assert iso.step(np.zeros(7, bool), ALL, NAN8, NAN8, READY) is HEALTHY


@pytest.mark.parametrize("comp", COMPONENTS)
def test_each_single_fault_signature_isolates_its_component(comp):
    est, sigma = estimates(**{comp: -0.05})
    res = Isolator(CAL.evaluation, DT).step(sig_of(comp), ALL, est, sigma, READY)
    assert res.decided and res.component == comp and res.candidates == (comp,)
    assert res.est_change == pytest.approx(-0.05)


def test_double_damper_fault_with_a_single_column_signature_is_a_candidate_set():
    # Bs1 + Bs2 fires Res5..Res7, exactly Bs1's column; the joint estimate shows both
    est, sigma = estimates(Bs1=-0.05, Bs2=0.06)
    res = Isolator(CAL.evaluation, DT).step(sig_of("Bs1", "Bs2"), ALL, est, sigma, READY)
    assert res.ambiguous and res.component is None
    assert {"Bs1", "Bs2"} <= set(res.candidates)
    assert math.isnan(res.est_change)


def test_double_damper_fault_with_no_matching_column_is_a_candidate_set():
    est, sigma = estimates(Bs2=0.05, Bs3=-0.05)
    res = Isolator(CAL.evaluation, DT).step(sig_of("Bs2", "Bs3"), ALL, est, sigma, READY)
    assert res.ambiguous and set(res.candidates) == {"Bs2", "Bs3"}


def test_two_springs_are_a_candidate_set():
    est = np.full(8, np.nan)
    est[0], est[1] = -0.05, 0.05
    res = Isolator(CAL.evaluation, DT).step(sig_of("Ks1", "Ks2"), ALL, est, np.full(8, 0.003), READY)
    assert res.ambiguous and res.candidates == ("Ks1", "Ks2")


def test_spring_plus_damper_is_a_candidate_set():
    est, sigma = estimates(Bs2=0.05)
    est[0], sigma[0] = -0.05, 0.003
    res = Isolator(CAL.evaluation, DT).step(sig_of("Ks1", "Bs2"), ALL, est, sigma, READY)
    assert res.ambiguous and set(res.candidates) == {"Ks1", "Bs2"}


def test_conflicting_evidence_is_undecided_then_a_candidate_set_after_the_timeout():
    # Res5 and Res7 fire (no single column), the joint estimate names Bs3 (outside them): no verdict yet
    est, sigma = estimates(Bs3=-0.05)
    iso = Isolator(CAL.evaluation, DT)
    timeout = int(CAL.evaluation.isolation_timeout_s / DT + 1e-9)
    for _ in range(timeout):
        res = iso.step(sig_of("Bs2", "Bs4"), ALL, est, sigma, READY)
        assert not res.decided and res.component is None
    res = iso.step(sig_of("Bs2", "Bs4"), ALL, est, sigma, READY)
    # then a candidate set: the suspects and every component of the alarmed residuals
    assert res.ambiguous and set(res.candidates) == {"Bs1", "Bs2", "Bs3", "Bs4"}


def test_partial_signature_isolates_only_with_the_joint_estimate_and_when_enabled():
    # Res5 alone is Bs2's column; the joint estimate (pooling Res5..Res7) names Bs1 alone
    est, sigma = estimates(Bs1=-0.05)
    on = Isolator(CAL.evaluation, DT).step(sig_of("Bs2"), ALL, est, sigma, READY)
    assert on.component == "Bs1"  # Res5 is part of Bs1's column: its other tests are just slower
    off_cfg = dataclasses.replace(CAL.evaluation, isolate_partial=False)
    off = Isolator(off_cfg, DT).step(sig_of("Bs2"), ALL, est, sigma, READY)
    assert off.component is None and not off.decided
    # an alarm outside the named damper's column is never explained away
    res = Isolator(CAL.evaluation, DT).step(sig_of("Bs2", "Ks1"), ALL, est, sigma, READY)
    assert res.component is None


def test_identification_not_ready_is_undecided():
    est, sigma = estimates(Bs3=-0.05)
    not_ready = READY.copy()
    not_ready[4:] = False
    res = Isolator(CAL.evaluation, DT).step(sig_of("Bs3"), ALL, est, sigma, not_ready)
    assert not res.decided


def test_a_fading_damper_signature_stays_isolated():
    cfg = dataclasses.replace(CAL.evaluation, isolate_partial=False)
    est, sigma = estimates(Bs1=-0.05)
    iso = Isolator(cfg, DT)
    assert iso.step(sig_of("Bs1"), ALL, est, sigma, READY).component == "Bs1"
    fading = sig_of("Bs1")
    fading[5] = False  # Res6 let go first
    assert iso.step(fading, ALL, est, sigma, READY).component == "Bs1"
    # a fresh isolator (without partial isolation) would not name Bs1 from that partial signature
    assert Isolator(cfg, DT).step(fading, ALL, est, sigma, READY).component is None


def test_another_damper_possibly_changed_holds_the_isolation_back():
    est, sigma = estimates(Bs2=-0.05)
    est[COMPONENTS.index("Bs3")], sigma[COMPONENTS.index("Bs3")] = 0.03, 0.01  # resolvable, 1 sigma beyond 2 %
    res = Isolator(CAL.evaluation, DT).step(sig_of("Bs2"), ALL, est, sigma, READY)
    assert not res.decided and "Bs3" in res.candidates
    # the same damper barely excited (its corner does not move) cannot be what Res5 shows
    excited = READY.copy()
    excited[COMPONENTS.index("Bs3")] = False
    res = Isolator(CAL.evaluation, DT).step(sig_of("Bs2"), ALL, est, sigma, READY, excited)
    assert res.component == "Bs2"


def test_never_a_guessed_component_on_any_signature():
    """Exhaustively: a named component's column is the alarm signature (or, with partial
    isolation, contains it and the joint estimate names that component)."""
    rng = np.random.default_rng(3)
    for bits in itertools.product([False, True], repeat=7):
        alarms = np.array(bits)
        for _ in range(4):
            est = np.full(8, np.nan)
            est[4:] = rng.choice([0.0, 0.0, -0.05, 0.05], 4)
            est[:4] = rng.choice([np.nan, -0.05], 4)
            for partial in (False, True):
                cfg = dataclasses.replace(CAL.evaluation, isolate_partial=partial)
                res = Isolator(cfg, DT).step(alarms, ALL, est, np.full(8, 0.003), READY)
                if res.component is not None:
                    k = COMPONENTS.index(res.component)
                    if partial and k >= 4:  # a damper: alarms within its column, the joint estimate names it
                        assert not (alarms & ~FSM[:, k]).any() and abs(est[k]) > 0.02
                    else:
                        assert np.array_equal(FSM[:, k], alarms)
                if res.ambiguous:
                    assert len(res.candidates) >= 2
