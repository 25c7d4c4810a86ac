"""Dem: counter debouncing (AUTOSAR) and the UDS status byte (ISO 14229-1 D.2)."""

import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.uds import (
    CONFIRMED_DTC,
    PENDING_DTC,
    STATUS_AFTER_CLEAR,
    TEST_FAILED,
    TEST_FAILED_SINCE_LAST_CLEAR,
    TEST_FAILED_THIS_OPERATION_CYCLE,
    TEST_NOT_COMPLETED_SINCE_LAST_CLEAR,
    TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE,
    WARNING_INDICATOR_REQUESTED,
    status_text,
)
from ecu_fdi.core.calibration import DemConfig
from ecu_fdi.core.dem import Dem, Report, Snapshot, TestResult, ticks
from ecu_fdi.core.dtc import DTC_TABLE, OVERRUN, DtcError, Kind, component_dtc, node_dtc

DT = 0.005
# 10 ticks to fail, 20 to pass for the suspension class; 4 / 8 for comm
CFG = DemConfig(
    suspension_fail_s=0.05,
    suspension_pass_s=0.1,
    comm_fail_s=0.02,
    comm_pass_s=0.04,
    ecu_fail_s=0.0,
    ecu_pass_s=0.05,
    jump_down=True,
    jump_up=True,
    confirm_cycles=1,
    aging_cycles=3,
    healing_cycles=2,
)
KS1 = component_dtc("Ks1").dtc
LOST_BMU = node_dtc("BMU", "missing").dtc
F, P, NC = TestResult.FAILED, TestResult.PASSED, TestResult.NOT_COMPLETED


def feed(dem, dtc, result, n, **kw):
    events = []
    for _ in range(n):
        events += dem.step([Report(dtc, result, **kw)])
    return events


def test_ticks_are_int_of_time_over_dt():
    assert ticks(0.05, 0.005) == 10  # 0.05 / 0.005 is 9.999... in binary floating point
    assert ticks(0.0, 0.005) == 1
    assert ticks(0.0126, 0.005) == 2


def test_power_up_status_is_0x50_for_every_dtc():
    dem = Dem(CFG, DT)
    assert STATUS_AFTER_CLEAR == 0x50
    assert all(dem.status(d.dtc) == 0x50 for d in DTC_TABLE)
    assert dem.active() == []


def test_failing_sets_failed_pending_confirmed_and_the_lamp_at_the_threshold():
    dem = Dem(CFG, DT)
    assert feed(dem, KS1, F, 9, est_change=-0.05, candidates=("Ks1",)) == []
    assert dem.status(KS1) == 0x50
    (ev,) = feed(dem, KS1, F, 1, est_change=-0.05, candidates=("Ks1",))
    expected = (
        TEST_FAILED
        | TEST_FAILED_THIS_OPERATION_CYCLE
        | PENDING_DTC
        | CONFIRMED_DTC
        | TEST_FAILED_SINCE_LAST_CLEAR
        | WARNING_INDICATOR_REQUESTED
    )
    assert (ev.dtc, ev.previous, ev.status) == (KS1, 0x50, expected) and expected == 0xAF
    assert ev.est_change == -0.05 and ev.candidates == ("Ks1",)
    assert feed(dem, KS1, F, 50) == []  # saturated: no further change
    assert dem.active() == [(KS1, 0xAF, -0.05, ("Ks1",))]
    assert status_text(0xAF) == "TF TFTOC PDTC CDTC TFSLC WIR"


def test_a_comm_dtc_does_not_request_the_lamp():
    dem = Dem(CFG, DT)
    (ev,) = feed(dem, LOST_BMU, F, 4)
    assert ev.status == 0x2F


def test_healing_clears_test_failed_but_keeps_confirmed():
    dem = Dem(CFG, DT)
    feed(dem, KS1, F, 10)
    # jump-down: the counter restarts from 0 and needs 20 passed reports to reach -20
    assert feed(dem, KS1, P, 19) == []
    (ev,) = feed(dem, KS1, P, 1)
    assert ev.status == 0xAE and not ev.status & TEST_FAILED and ev.status & CONFIRMED_DTC
    assert dem.active() == []


def test_without_jump_down_healing_walks_the_whole_counter():
    dem = Dem(dataclasses.replace(CFG, jump_down=False), DT)
    feed(dem, KS1, F, 10)
    assert feed(dem, KS1, P, 29) == []  # from +10 down to -19
    assert len(feed(dem, KS1, P, 1)) == 1


def test_jump_up_restarts_a_negative_counter_from_zero():
    for jump_up, needed in ((True, 10), (False, 30)):
        dem = Dem(dataclasses.replace(CFG, jump_up=jump_up), DT)
        feed(dem, KS1, P, 40)  # counter at -20, status 0x00
        assert dem.status(KS1) == 0x00
        assert feed(dem, KS1, F, needed - 1) == []
        assert len(feed(dem, KS1, F, 1)) == 1


def test_not_completed_reports_leave_counter_and_status_unchanged():
    dem = Dem(CFG, DT)
    feed(dem, KS1, F, 5)
    assert feed(dem, KS1, NC, 100) == []
    assert dem.status(KS1) == 0x50 and dem.counter[dem.slot(KS1)] == 5
    assert feed(dem, KS1, F, 4) == []
    assert len(feed(dem, KS1, F, 1)) == 1  # 5 + 5 failed reports, whatever lay between


def test_a_first_passed_result_clears_the_not_completed_bits():
    dem = Dem(CFG, DT)
    (ev,) = feed(dem, KS1, P, 20)
    assert (ev.previous, ev.status) == (0x50, 0x00)


def test_operation_cycle_restart_and_pending_and_aging():
    dem = Dem(CFG, DT)
    feed(dem, KS1, F, 10)
    feed(dem, KS1, P, 20)
    assert dem.status(KS1) == 0xAE
    # cycle 1 ends having failed: pending stays; the new cycle restarts the this-cycle bits
    dem.end_operation_cycle()
    assert dem.status(KS1) == 0xAE
    dem.start_operation_cycle()
    assert dem.status(KS1) == (0xAE & ~TEST_FAILED_THIS_OPERATION_CYCLE) | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    # cycle 2: tested, passed: pending cleared at its end, confirmed stays (aging 1 of 3), lamp healing 1 of 2
    feed(dem, KS1, P, 20)
    assert dem.status(KS1) == 0xAC
    dem.restart_operation_cycle()
    assert dem.status(KS1) == 0xA8 | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    # cycle 3: not tested at all: nothing ages, nothing heals
    dem.restart_operation_cycle()
    assert dem.status(KS1) == 0xE8
    # cycles 4 and 5 passed: the lamp goes off after 2 passed cycles, confirmed ages out after 3
    feed(dem, KS1, P, 20)
    dem.restart_operation_cycle()
    assert dem.status(KS1) == 0x28 | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    feed(dem, KS1, P, 20)
    dem.restart_operation_cycle()
    assert dem.status(KS1) == 0x20 | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE  # only testFailedSinceLastClear left


def test_two_trip_confirmation():
    dem = Dem(dataclasses.replace(CFG, confirm_cycles=2), DT)
    (ev,) = feed(dem, KS1, F, 10)
    assert ev.status & PENDING_DTC and not ev.status & CONFIRMED_DTC and not ev.status & WARNING_INDICATOR_REQUESTED
    dem.restart_operation_cycle()
    (ev,) = feed(dem, KS1, F, 10)
    assert ev.status & CONFIRMED_DTC and ev.status & WARNING_INDICATOR_REQUESTED


def test_test_failed_survives_a_cycle_restart_until_tested_passed():
    dem = Dem(CFG, DT)
    feed(dem, KS1, F, 10)
    dem.restart_operation_cycle()
    assert dem.status(KS1) & TEST_FAILED
    assert feed(dem, KS1, F, 10) != []  # TFTOC set again in the new cycle
    assert dem.status(KS1) & TEST_FAILED_THIS_OPERATION_CYCLE


def test_clear_resets_to_0x50():
    dem = Dem(CFG, DT)
    feed(dem, KS1, F, 10)
    feed(dem, LOST_BMU, F, 4)
    events = dem.clear(KS1)
    assert [(e.dtc, e.status) for e in events] == [(KS1, 0x50)]
    assert dem.status(LOST_BMU) & TEST_FAILED
    dem.clear()
    assert all(dem.status(d.dtc) == 0x50 for d in DTC_TABLE)
    assert dem.status(KS1) & TEST_NOT_COMPLETED_SINCE_LAST_CLEAR
    assert feed(dem, KS1, F, 9) == []  # the counter was reset too


def test_overrun_fails_on_one_report():
    dem = Dem(CFG, DT)
    (ev,) = feed(dem, OVERRUN.dtc, F, 1)
    assert ev.status & TEST_FAILED


def test_unknown_dtc_is_an_error():
    dem = Dem(CFG, DT)
    with pytest.raises(Exception, match="expected a DTC of the table"):
        dem.step([Report(0x123456, F)])


def _nan_equal(events):
    """Events as tuples with NaN estimates ("not available yet") as None, so that they compare equal."""
    return [
        (e.dtc, e.status, e.previous, None if e.est_change != e.est_change else e.est_change, e.candidates)
        for e in events
    ]


def test_vectorised_process_matches_report_by_report_stepping():
    """The array fast path and the Report path give the same statuses and events (seeded random reports)."""
    rng = np.random.default_rng(7)
    a, b = Dem(CFG, DT), Dem(CFG, DT)
    n = len(DTC_TABLE)
    # sticky random results: long runs of one result, as real monitors produce
    results = np.zeros(n, dtype=np.int8)
    for tick in range(3000):
        flip = rng.random(n) < 0.02
        results = np.where(flip, rng.integers(0, 3, n), results).astype(np.int8)
        if tick % 997 == 0:
            assert _nan_equal(a.restart_operation_cycle()) == _nan_equal(b.restart_operation_cycle())
        ev_a = a.process(results)
        ev_b = b.step([Report(d.dtc, TestResult(int(r))) for d, r in zip(DTC_TABLE, results, strict=True)])
        assert _nan_equal(ev_a) == _nan_equal(ev_b)
    assert a.status_bytes.tolist() == b.status_bytes.tolist()
    assert a.counter.tolist() == b.counter.tolist()


def test_a_new_failure_carries_no_stale_estimate():
    """The estimate belongs to its failure episode: a DTC that fails again without a new
    estimate reports NaN ("not available"), not the previous episode's value."""
    dem = Dem(CFG, DT)
    slot = dem.slot(DTC_TABLE[0].dtc)
    failed = np.full(len(DTC_TABLE), int(TestResult.NOT_COMPLETED), dtype=np.int8)
    failed[slot] = int(TestResult.FAILED)
    passed = failed.copy()
    passed[slot] = int(TestResult.PASSED)
    for _ in range(200):
        dem.process(failed, est={slot: -0.05})
    assert dem.est[slot] == -0.05
    for _ in range(400):
        dem.process(passed)
    assert not dem.status(DTC_TABLE[0].dtc) & 0x01
    events = []
    for _ in range(200):
        events += dem.process(failed, est={slot: float("nan")})
    rising = [e for e in events if e.status & 0x01 and not e.previous & 0x01]
    assert rising and rising[0].est_change != rising[0].est_change  # NaN


# -- what a DTC keeps: counters, snapshots, ControlDTCSetting, persistence ------------------------

KS1_SLOT = DTC_TABLE.index(component_dtc("Ks1"))


def _snap(t, residual=1, estimate=-0.05, cycle=0):
    return Snapshot(t, cycle, 12.5, 1400.0, residual, 0.5 * residual, 2.0, estimate)


def _episode(dem, n_failed, n_passed=20, dtc=KS1):
    """``n_failed`` failed reports then ``n_passed`` passed ones; the slots newly failed on the way."""
    new = []
    for _ in range(n_failed):
        dem.step([Report(dtc, F)])
        new += dem.new_failures
    for _ in range(n_passed):
        dem.step([Report(dtc, P)])
        assert dem.new_failures == []
    return new


def test_occurrence_counts_qualified_failures_across_episodes_and_saturates():
    rng = np.random.default_rng(11)
    dem = Dem(CFG, DT)
    expected = 0
    for n_failed in rng.integers(1, 25, 60):
        new = _episode(dem, int(n_failed))
        qualified = n_failed >= 10  # F = 10 ticks; jump-up restarts each episode from 0
        assert new == ([KS1_SLOT] if qualified else [])
        expected += int(qualified)
        assert dem.occurrence[KS1_SLOT] == expected
    assert 0 < expected < 60
    # a failure that stays qualified is one occurrence however long it lasts
    feed(dem, KS1, F, 500)
    assert dem.occurrence[KS1_SLOT] == expected + 1
    feed(dem, KS1, P, 20)
    for _ in range(300):
        _episode(dem, 10)
    assert dem.occurrence[KS1_SLOT] == 255
    assert all(dem.occurrence[i] == 0 for i in range(dem.n) if i != KS1_SLOT)


def test_fault_detection_counter_is_scaled_to_minus_128_plus_127():
    dem = Dem(CFG, DT)  # suspension class: F = 10, P = 20
    assert dem.fdc(KS1_SLOT) == 0
    fdcs = []
    for _ in range(10):
        feed(dem, KS1, F, 1)
        fdcs.append(dem.fdc(KS1_SLOT))
    assert fdcs == [round(127 * c / 10) for c in range(1, 11)] and fdcs[-1] == 127
    feed(dem, KS1, P, 10)  # jump-down to 0, then -1 .. -10
    assert dem.fdc(KS1_SLOT) == -64
    feed(dem, KS1, P, 10)
    assert dem.fdc(KS1_SLOT) == -128
    # the overrun's class fails on one report: 127 at once
    feed(dem, OVERRUN.dtc, F, 1)
    assert dem.fdc(dem.slot(OVERRUN.dtc)) == 127


def test_max_fdc_is_the_largest_since_the_last_clear():
    dem = Dem(CFG, DT)
    feed(dem, KS1, F, 5)
    assert dem.max_fdc[KS1_SLOT] == round(127 * 5 / 10) == 64
    feed(dem, KS1, P, 20)  # down to -128: the maximum stays
    assert dem.max_fdc[KS1_SLOT] == 64 and dem.fdc(KS1_SLOT) == -128
    feed(dem, KS1, F, 3)
    assert dem.max_fdc[KS1_SLOT] == 64
    feed(dem, KS1, F, 7)  # qualified failed
    assert dem.max_fdc[KS1_SLOT] == 127
    dem.restart_operation_cycle()  # the counter restarts, the maximum is kept
    assert dem.fdc(KS1_SLOT) == 0 and dem.max_fdc[KS1_SLOT] == 127
    dem.clear()
    assert dem.max_fdc[KS1_SLOT] == 0


def test_cycles_since_failed_counts_the_cycles_ended_after_the_last_failing_one():
    dem = Dem(CFG, DT)
    assert dem.cycles_since_failed[KS1_SLOT] is None  # never failed
    dem.restart_operation_cycle()
    assert dem.cycles_since_failed[KS1_SLOT] is None
    feed(dem, KS1, F, 10)
    assert dem.cycles_since_failed[KS1_SLOT] == 0  # during the failing cycle
    feed(dem, KS1, P, 20)
    dem.end_operation_cycle()
    assert dem.cycles_since_failed[KS1_SLOT] == 0  # at the end of the failing cycle
    dem.start_operation_cycle()
    for n in (1, 2):
        feed(dem, KS1, P, 20)  # tested and passed
        dem.restart_operation_cycle()
        assert dem.cycles_since_failed[KS1_SLOT] == n
    dem.restart_operation_cycle()  # not tested at all: a cycle ended all the same
    assert dem.cycles_since_failed[KS1_SLOT] == 3
    feed(dem, KS1, F, 10)  # fails again
    assert dem.cycles_since_failed[KS1_SLOT] == 0
    dem.restart_operation_cycle()
    assert dem.cycles_since_failed[KS1_SLOT] == 0
    for _ in range(300):
        dem.restart_operation_cycle()
    assert dem.cycles_since_failed[KS1_SLOT] == 255
    dem.clear(KS1)
    assert dem.cycles_since_failed[KS1_SLOT] is None


def test_operation_cycle_counts_the_cycles_started():
    dem = Dem(CFG, DT)
    assert dem.operation_cycle == 0
    dem.end_operation_cycle()
    assert dem.operation_cycle == 0
    dem.start_operation_cycle()
    dem.restart_operation_cycle()
    assert dem.operation_cycle == 2
    dem.clear()
    assert dem.operation_cycle == 2  # a clear is no new cycle


def test_failed_cycles_aging_and_healing_are_public_and_count_as_before():
    dem = Dem(dataclasses.replace(CFG, confirm_cycles=2), DT)
    feed(dem, KS1, F, 10)
    assert dem.failed_cycles[KS1_SLOT] == 1 and not dem.status(KS1) & CONFIRMED_DTC
    dem.restart_operation_cycle()
    feed(dem, KS1, F, 10)
    assert dem.failed_cycles[KS1_SLOT] == 2 and dem.status(KS1) & CONFIRMED_DTC
    feed(dem, KS1, P, 20)
    dem.restart_operation_cycle()  # failed in it: nothing ages
    assert (dem.aging[KS1_SLOT], dem.healing[KS1_SLOT]) == (0, 0)
    feed(dem, KS1, P, 20)
    dem.restart_operation_cycle()
    assert (dem.failed_cycles[KS1_SLOT], dem.aging[KS1_SLOT], dem.healing[KS1_SLOT]) == (0, 1, 1)


def test_confirmation_threshold_per_kind_defaults_to_the_calibration():
    dem = Dem(CFG, DT)
    assert dem.confirm_at == [CFG.confirm_cycles] * dem.n
    dem = Dem(CFG, DT, confirm_cycles={Kind.COMM: 2})
    (ev,) = feed(dem, LOST_BMU, F, 4)
    assert not ev.status & CONFIRMED_DTC  # comm: two cycles
    (ev,) = feed(dem, KS1, F, 10)
    assert ev.status & CONFIRMED_DTC  # the others: the calibration's one cycle
    dem.restart_operation_cycle()
    feed(dem, LOST_BMU, P, 8)
    (ev,) = feed(dem, LOST_BMU, F, 4)
    assert ev.status & CONFIRMED_DTC
    with pytest.raises(DtcError, match="expected a Kind mapped to an integer 1..255"):
        Dem(CFG, DT, confirm_cycles={Kind.COMM: 0})


def test_snapshot_1_is_the_first_failure_and_2_the_latest():
    dem = Dem(CFG, DT)
    assert dem.snapshots[KS1_SLOT] == {}
    for t in (1.0, 2.0, 3.0):
        assert _episode(dem, 10) == [KS1_SLOT]
        dem.capture(KS1_SLOT, _snap(t))
        assert dem.snapshots[KS1_SLOT][1] == _snap(1.0)
        assert dem.snapshots[KS1_SLOT][2] == _snap(t)
    assert dem.new_failures == []  # emptied by the next step
    with pytest.raises(DtcError, match="expected a Snapshot, got dict"):
        dem.capture(KS1_SLOT, {"t": 1.0})
    # emptied by the next process() too
    failed = np.zeros(dem.n, dtype=np.int8)
    failed[KS1_SLOT] = F
    for _ in range(10):
        dem.process(failed)
    assert dem.new_failures == [KS1_SLOT]
    dem.process(failed)
    assert dem.new_failures == []


def test_clear_resets_status_counters_and_snapshots():
    rng = np.random.default_rng(5)
    dem = Dem(CFG, DT)
    for tick in range(2000):
        results = rng.integers(0, 3, dem.n).astype(np.int8)
        dem.process(results)
        for i in dem.new_failures:
            dem.capture(i, _snap(tick * DT, cycle=dem.operation_cycle))
        if tick % 500 == 499:
            dem.restart_operation_cycle()
    # with the random results every DTC may fail: make sure some did
    assert sum(dem.occurrence) > 0 and any(dem.snapshots)
    revision = dem.revision
    dem.clear()
    assert dem.revision > revision
    assert dem.status_bytes.tolist() == [STATUS_AFTER_CLEAR] * dem.n
    assert dem.occurrence == dem.max_fdc == dem.failed_cycles == dem.aging == dem.healing == [0] * dem.n
    assert dem.cycles_since_failed == [None] * dem.n
    assert dem.snapshots == [{}] * dem.n
    assert dem.counter.tolist() == [0] * dem.n and dem.new_failures == []


def test_recording_off_freezes_status_and_counters():
    dem = Dem(CFG, DT)
    feed(dem, KS1, F, 5)
    before = (dem.status_bytes.tolist(), dem.counter.tolist(), dem.revision, dem.max_fdc[KS1_SLOT])
    dem.set_recording(False)
    assert feed(dem, KS1, F, 100) == [] and feed(dem, LOST_BMU, F, 100) == []
    failed = np.full(dem.n, int(F), dtype=np.int8)
    assert all(dem.process(failed) == () for _ in range(50))
    assert dem.new_failures == []
    assert (dem.status_bytes.tolist(), dem.counter.tolist(), dem.revision, dem.max_fdc[KS1_SLOT]) == before
    # the cycles and a clear still apply while recording is off
    dem.restart_operation_cycle()
    assert dem.operation_cycle == 1
    dem.set_recording(True)
    # the same results, taken at once: no change of result is needed to wake the Dem up
    events = []
    for _ in range(10):
        events += dem.process(failed)
    assert KS1 in {e.dtc for e in events} and dem.status(KS1) & TEST_FAILED


def test_revision_moves_with_the_persistent_state_only():
    dem = Dem(CFG, DT)
    assert dem.revision == 0
    nothing = np.zeros(dem.n, dtype=np.int8)
    dem.process(nothing)
    feed(dem, KS1, NC, 10)
    assert dem.revision == 0  # not completed: no-op ticks
    passed = np.full(dem.n, int(P), dtype=np.int8)
    for _ in range(5):
        dem.process(passed)
    assert dem.revision == 0  # a counter on its way down is not stored
    revisions = []
    for _ in range(300):
        dem.process(passed)
        revisions.append(dem.revision)
    assert revisions[-1] > 0  # the statuses changed (0x50 -> 0x00)
    assert revisions[-1] == revisions[-100]  # then settled: the idle ticks change nothing
    r = dem.revision
    feed(dem, KS1, F, 1)
    assert dem.revision == r + 1  # the max FDC rose
    feed(dem, KS1, F, 9)
    assert dem.revision > r + 1 and dem.status(KS1) & TEST_FAILED
    r = dem.revision
    feed(dem, KS1, F, 50)  # saturated, settled
    assert dem.revision == r
    dem.capture(KS1_SLOT, _snap(1.0))
    assert dem.revision == r + 1
    dem.start_operation_cycle()
    assert dem.revision > r + 1
    r = dem.revision
    dem.set_recording(False)
    dem.set_recording(True)
    assert dem.revision == r
    dem.clear()
    r = dem.revision
    dem.clear()  # nothing left to change: still a new revision, a clear always asks for a write
    assert dem.revision == r + 1


def _busy_dem(seed):
    """A Dem after a seeded random history of reports, cycles and snapshots."""
    rng = np.random.default_rng(seed)
    dem = Dem(CFG, DT)
    results = np.zeros(dem.n, dtype=np.int8)
    for tick in range(4000):
        flip = rng.random(dem.n) < 0.03
        results = np.where(flip, rng.integers(0, 3, dem.n), results).astype(np.int8)
        dem.process(results)
        for i in dem.new_failures:
            estimate = float("nan") if i % 2 else float(rng.normal(0, 0.1))
            dem.capture(i, Snapshot(tick * DT, dem.operation_cycle, float("nan"), 1400.0, i % 8, 1.0, 2.0, estimate))
        if tick % 700 == 699:
            dem.restart_operation_cycle()
    dem.process(results)
    return dem


def test_record_round_trip_through_json_applies_the_power_up_rule():
    import json

    dem = _busy_dem(3)
    record = dem.to_record()
    text = json.dumps(record, allow_nan=False)  # strict JSON: NaN fields are null
    assert json.dumps(dem.to_record(), allow_nan=False) == text  # deterministic
    assert record["dtcs"] == [d.dtc for d in DTC_TABLE]
    assert any(s & TEST_FAILED for s in record["status"]) and any(record["snapshots"])
    fresh = Dem(CFG, DT)
    fresh.restore(json.loads(text))
    got = fresh.to_record()
    # the power-up: testFailed and testFailedThisOperationCycle cleared, testNotCompletedThisOperationCycle set
    keep = PENDING_DTC | CONFIRMED_DTC | TEST_FAILED_SINCE_LAST_CLEAR | TEST_NOT_COMPLETED_SINCE_LAST_CLEAR
    keep |= WARNING_INDICATOR_REQUESTED
    assert got["status"] == [(s & keep) | TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE for s in record["status"]]
    assert not any(s & (TEST_FAILED | TEST_FAILED_THIS_OPERATION_CYCLE) for s in got["status"])
    assert got["operation_cycle"] == record["operation_cycle"] + 1  # a new cycle starts at power-up
    assert got["revision"] == record["revision"]
    for key in ("occurrence", "max_fdc", "cycles_since_failed", "failed_cycles", "aging", "healing", "snapshots"):
        assert got[key] == record[key], key
    assert fresh.counter.tolist() == [0] * fresh.n and fresh.active() == []
    assert fresh.snapshots[next(i for i, s in enumerate(dem.snapshots) if s)][1].t >= 0.0
    # and it runs on: a fault still present fails again after its debounce time, one more occurrence
    occurrence = fresh.occurrence[KS1_SLOT]
    feed(fresh, KS1, F, 10)
    assert fresh.status(KS1) & TEST_FAILED and fresh.occurrence[KS1_SLOT] == min(occurrence + 1, 255)


def test_restore_refuses_another_table_and_malformed_records_and_changes_nothing():
    import json

    record = json.loads(json.dumps(_busy_dem(4).to_record(), allow_nan=False))
    other = Dem(CFG, DT, DTC_TABLE[:-1])
    with pytest.raises(DtcError, match=f"expected the {len(DTC_TABLE) - 1} DTCs of this table.*another DTC table"):
        other.restore(record)
    dem = Dem(CFG, DT)
    with pytest.raises(DtcError, match="another DTC table"):
        dem.restore({**record, "dtcs": list(reversed(record["dtcs"]))})
    n = dem.n
    bad = [
        ([], "expected a dict"),
        ({k: v for k, v in record.items() if k != "aging"}, "expected the keys"),
        ({**record, "format": "ecu_fdi.dem/0"}, "expected format"),
        ({**record, "status": record["status"][:-1]}, f"status: expected a list of {n} values"),
        ({**record, "occurrence": [256] * n}, r"occurrence\[0\]: expected an integer 0..255, got 256"),
        ({**record, "max_fdc": [True] * n}, r"max_fdc\[0\]: expected an integer -128..127"),
        ({**record, "cycles_since_failed": ["x"] * n}, r"cycles_since_failed\[0\]"),
        ({**record, "revision": -1}, "revision: expected an integer >= 0"),
        ({**record, "snapshots": [{"3": {}}] * n}, "expected an object with the records '1' and/or '2'"),
        ({**record, "snapshots": [{"1": {"t": 1.0}}] * n}, "expected an object with the fields t, cycle"),
    ]
    snap = {
        "t": 1.0,
        "cycle": 0,
        "speed": None,
        "mass": 1400.0,
        "residual": 9,
        "value": 1,
        "threshold": 2,
        "estimate": None,
        "stat": None,
    }
    bad.append(({**record, "snapshots": [{"1": snap}] * n}, r"residual: expected an integer 0..7, got 9"))
    bad.append(
        ({**record, "snapshots": [{"2": {**snap, "residual": 1, "t": None}}] * n}, "t: expected a finite number")
    )
    before = dem.to_record()
    for rec, message in bad:
        with pytest.raises(DtcError, match=message):
            dem.restore(rec)
        assert dem.to_record() == before
    ok = {**snap, "residual": 1}
    dem.restore({**record, "snapshots": [{"1": ok, "2": ok}] * n})
    assert dem.snapshots[0][1].speed != dem.snapshots[0][1].speed  # null: NaN
    assert dem.snapshots[0][1].value == 1.0 and isinstance(dem.snapshots[0][1].value, float)


def test_restore_turns_recording_on_and_starts_the_counters_at_zero():
    dem = _busy_dem(6)
    record = dem.to_record()
    dem.set_recording(False)
    feed(dem, KS1, F, 3)
    dem.restore(record)
    assert dem.recording and dem.counter.tolist() == [0] * dem.n
    assert dem.fdc(KS1_SLOT) == 0


# -- through Diagnostics and the core -------------------------------------------------------------


def test_memory_lost_result_is_set_once_and_held():
    from ecu_fdi.core.calibration import load_calibration
    from ecu_fdi.core.diagnostics import Diagnostics
    from ecu_fdi.core.dtc import MEMORY_LOST

    diag = Diagnostics(load_calibration())
    nodes = np.zeros(6, dtype=np.int8)

    def tick():
        return diag.step(np.zeros(7), np.zeros((7, 8)), np.zeros(7, dtype=bool), None, nodes, False)

    for _ in range(10):
        tick()
    assert diag.dem.status(MEMORY_LOST.dtc) == 0x50  # not completed while the shell said nothing
    diag.set_memory_result(TestResult.FAILED)
    (ev,) = [e for e in tick().events if e.dtc == MEMORY_LOST.dtc]
    assert ev.status & TEST_FAILED and not ev.status & WARNING_INDICATOR_REQUESTED
    diag.reset()  # a power cycle of a trace: the start-up read is not repeated, the result holds
    diag.dem.restart_operation_cycle()
    tick()
    assert diag.dem.status(MEMORY_LOST.dtc) & TEST_FAILED_THIS_OPERATION_CYCLE
    diag.set_memory_result(TestResult.PASSED)
    for _ in range(int(load_calibration().dem.ecu_pass_s / DT) + 1):
        tick()
    assert not diag.dem.status(MEMORY_LOST.dtc) & TEST_FAILED
    with pytest.raises(ValueError, match="expected a TestResult"):
        diag.set_memory_result(3)


def test_a_real_damper_fault_captures_its_snapshot_through_the_ecu():
    """The stored Bs2 +5 % trace (3-10 s) of the golden data, replayed through the Ecu."""
    import gzip
    import math

    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.contract.names import RESIDUALS
    from ecu_fdi.core.ecu import Ecu, FrameTicker
    from ecu_fdi.core.signature import FSM

    path = Path(__file__).parent / "golden" / "inputs" / "bs2.log.gz"
    ecu = Ecu()
    ticker = FrameTicker(ecu)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "bs2.log"
        log.write_bytes(gzip.decompress(path.read_bytes()))
        for frame in read_trace(log):
            ticker.feed(frame)
    ticker.finish()
    dem = ecu.core.diagnostics.dem
    bs2 = dem.slot(component_dtc("Bs2").dtc)
    assert dem.occurrence[bs2] == 1 and dem.max_fdc[bs2] == 127
    snap = dem.snapshots[bs2]
    assert snap[1] == snap[2]  # one failure: both records hold it
    s = snap[1]
    column = [j + 1 for j in range(len(RESIDUALS)) if FSM[j, 5]]
    assert s.residual in column and s.residual == 5  # Bs2's only residual
    assert 3.0 < s.t < 10.0 and s.cycle == 0
    assert math.isfinite(s.threshold) and s.threshold > 0 and math.isfinite(s.value)
    assert math.isfinite(s.estimate) and 0.0 < s.estimate < 0.1  # +5 % injected
    assert s.mass == ecu.cal.vehicle.m and math.isfinite(s.speed)
    # every DTC that ever failed has its snapshot, and no other does
    assert [bool(x) for x in dem.snapshots] == [n > 0 for n in dem.occurrence]


def test_the_snapshot_residual_is_the_largest_statistic_of_the_dtc_signature():
    from types import SimpleNamespace

    from ecu_fdi.core.ecu import Ecu

    core = Ecu().core
    dem = core.diagnostics.dem
    nan = float("nan")
    values = np.full(20, nan)
    values[8] = 13.0  # BodyVx
    inp = SimpleNamespace(t=7.5, values=values, valid=np.ones(20, dtype=bool))
    rs = SimpleNamespace(r=np.arange(1.0, 8.0) * 10)
    stat = np.array([9.0, nan, nan, nan, 1.2, -3.0, 2.0])  # Res1 the largest of all; Res6 of Bs1's column
    d = SimpleNamespace(stat=stat, thresholds=np.arange(1.0, 8.0), estimates=np.linspace(-0.4, 0.3, 8))
    bs1, bmu = dem.slot(component_dtc("Bs1").dtc), dem.slot(LOST_BMU)
    dem.new_failures = [bs1, bmu]
    dem.est[bs1] = -0.25  # the estimate the DTC carries (not the evaluator's raw one of this tick)
    core._capture(inp, rs, d)
    assert dem.snapshots[bs1][1] == Snapshot(7.5, 0, 13.0, core.cal.vehicle.m, 6, 60.0, 6.0, -0.25, -3.0)
    s = dem.snapshots[bmu][1]
    assert (s.residual, s.value, s.threshold, s.speed) == (1, 10.0, 1.0, 13.0) and s.estimate != s.estimate
    # nothing completed: residual 0; an invalid speed channel: unknown
    inp.valid[8] = False
    d.stat = np.full(7, nan)
    dem.new_failures = [bmu]
    core._capture(inp, rs, d)
    s = dem.snapshots[bmu][2]
    assert s.residual == 0 and s.value != s.value and s.threshold != s.threshold and s.speed != s.speed


def test_events_made_outside_a_tick_go_out_with_the_next_one():
    from ecu_fdi.core.ecu import Ecu

    ecu = Ecu()
    dem = ecu.core.diagnostics.dem
    feed(dem, OVERRUN.dtc, F, 1)
    events = dem.clear(OVERRUN.dtc)  # e.g. a ClearDiagnosticInformation between two ticks
    assert len(events) == 1
    ecu.core.queue_events(events)
    ecu.core.queue_events(())
    out = ecu.tick(0.0025)
    assert out.events[: len(events)] == events
    assert ecu.tick(0.0075).events == ()


def test_a_snapshot_frozen_before_the_identification_gets_its_first_estimate_only():
    dem = Dem(CFG, DT)
    nan = float("nan")
    dem.capture(KS1_SLOT, _snap(1.0, estimate=nan))  # the failing tick: no estimate yet (FDI_DTC says n/a)
    rev = dem.revision
    results = np.zeros(dem.n, dtype=np.int64)
    dem.process(results, est={KS1_SLOT: -0.08})
    first = dem.snapshots[KS1_SLOT]
    assert first[1].estimate == -0.08 and first[2].estimate == -0.08 and first[1].t == 1.0
    assert dem.revision > rev  # to be written
    dem.process(results, est={KS1_SLOT: -0.11})  # later estimates are the DTC's, not the freeze frame's
    assert dem.snapshots[KS1_SLOT][1].estimate == -0.08
    # a second failure with a known estimate keeps record 1 and freezes record 2 as it is
    dem.capture(KS1_SLOT, _snap(9.0, estimate=-0.12))
    dem.process(results, est={KS1_SLOT: -0.2})
    assert dem.snapshots[KS1_SLOT][1].estimate == -0.08 and dem.snapshots[KS1_SLOT][2].estimate == -0.12
