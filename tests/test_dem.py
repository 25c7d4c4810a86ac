"""Dem: counter debouncing (AUTOSAR) and the UDS status byte (ISO 14229-1 D.2)."""

import dataclasses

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
from ecu_fdi.core.dem import Dem, Report, TestResult, ticks
from ecu_fdi.core.dtc import DTC_TABLE, OVERRUN, component_dtc, node_dtc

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
