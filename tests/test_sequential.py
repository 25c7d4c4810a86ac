"""The sequential tests (ecu_fdi/core/sequential.py): evidence over minutes, its Dem rule, the bound.

The bank is first driven with synthetic block statistics of known information (the exact
likelihood model it is built on: U ~ N(theta I, I) per block and component), then through
the whole ECU on the plant's class-C road (docs/method.md#sequential-tests).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.contract.uds import CONFIRMED_DTC, PENDING_DTC, TEST_FAILED
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dem import Dem, TestResult
from ecu_fdi.core.dtc import DTC_TABLE, component_dtc
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.core.evaluation import Evaluator

CAL = load_calibration()


def bank(**changes):
    cal = dataclasses.replace(CAL, sequential=dataclasses.replace(CAL.sequential, **changes)) if changes else CAL
    return Evaluator(cal).seq


def feed(seq, rng, theta, n_blocks, info_per_block=40.0, bias=None):
    """Blocks whose rows see each component's change ``theta`` (8,) with information
    ``info_per_block`` per row slot: U = theta I + sqrt(I) n, rows uncorrelated."""
    ev_pairs = seq.comp_pairs
    theta = np.asarray(theta, dtype=float) + (0.0 if bias is None else np.asarray(bias, dtype=float))
    decided_at = {}
    for b in range(n_blocks):
        I_slot = np.zeros(15)
        U_slot = np.zeros(15)
        for k in range(8):
            for e in ev_pairs[k]:
                if e == seq.pad:
                    continue
                I_slot[e] = info_per_block
                U_slot[e] += theta[k] * info_per_block
        # the noise of a slot is shared by the components of its row (one residual)
        for j in range(7):
            n = math.sqrt(info_per_block) * rng.standard_normal()
            U_slot[2 * j] += n
            U_slot[2 * j + 1] += n
        A_d = np.zeros((4, 4))
        b_d = np.zeros(4)
        for i, k in enumerate(seq.damper_comp):
            idx = [e for e in ev_pairs[k] if e != seq.pad]
            A_d[i, i] = I_slot[idx].sum()
            b_d[i] = U_slot[idx].sum()
        seq.update(I_slot[:14].reshape(7, 2), U_slot[:14].reshape(7, 2), A_d, b_d)
        for k in np.flatnonzero(seq.failed):
            decided_at.setdefault(COMPONENTS[k], b + 1)
    return decided_at


def test_no_change_never_decides_and_completes_at_the_needed_information():
    seq = bank()
    rng = np.random.default_rng(1)
    blocks = 4000  # 200 s of blocks
    assert feed(seq, rng, np.zeros(8), blocks) == {}
    assert seq.stat.max() < 0.5
    # progress = information / what a change of theta_min needs: ln(64 ARL0) / (theta_min^2 / 2)
    need = seq.h_det / (0.5 * np.asarray(CAL.sequential.theta_min) ** 2)
    assert seq.info == pytest.approx(40.0 * blocks * np.array([1, 1, 1, 1, 3, 1, 1, 1]))
    assert seq.progress == pytest.approx(seq.info / need)
    assert (seq.completed == (seq.progress >= 1.0)).all()
    assert seq.h_det == pytest.approx(math.log(64 * 1000.0 * 3600.0 / 0.05))


@pytest.mark.parametrize("comp,theta", [("Bs2", -0.10), ("Bs1", -0.08), ("Bs4", 0.16), ("Ks3", -0.05)])
def test_a_change_is_decided_for_its_component_alone_and_sized(comp, theta):
    seq = bank()
    k = COMPONENTS.index(comp)
    th = np.zeros(8)
    th[k] = theta
    decided = feed(seq, np.random.default_rng(k), th, 3000)
    assert set(decided) == {comp}
    # the delay is within a small factor of Lorden's bound (a bound on the expected delay: one
    # run's noise can bring it below)
    info_per_block = 40.0 * (3 if comp == "Bs1" else 1)
    bound_blocks = seq.lorden_delay_info(theta) / info_per_block
    assert 0.5 * bound_blocks <= decided[comp] <= 4.0 * bound_blocks
    assert seq.est[k] == pytest.approx(theta, abs=3.0 * seq.est_sigma[k] + 1e-3)


def test_a_bias_inside_the_declared_uncertainty_never_decides_and_one_outside_does():
    """The bank alone tolerates a bias below theta_min / 2 (4 % for a damper); a learned part
    off by 6 % needs its declared uncertainty, which then costs the test its completion."""
    bias = np.zeros(8)
    bias[5] = 0.06  # Bs2 learned 6 % off
    bare = bank()
    assert "Bs2" in feed(bare, np.random.default_rng(5), np.zeros(8), 6000, bias=bias)
    told = bank()
    told.set_uncertainty(np.r_[np.zeros(4), np.full(4, 0.04)], np.zeros(3))  # 1.5 x 4 % = 6 % allowed
    assert feed(told, np.random.default_rng(5), np.zeros(8), 6000, bias=bias) == {}
    assert np.isinf(told.needed[4:]).all() and not told.completed[4:].any()  # 6 % >= theta_min / 2: never
    small = bank()
    small.set_uncertainty(np.r_[np.zeros(4), np.full(4, 0.01)], np.zeros(3))
    assert (np.isfinite(small.needed) & (small.needed[4:] > bare.needed[4:]).all()).all()


def test_a_change_that_ends_is_released_and_its_evidence_starts_afresh():
    seq = bank()
    rng = np.random.default_rng(9)
    th = np.zeros(8)
    th[6] = -0.2  # Bs3
    assert "Bs3" in feed(seq, rng, th, 400)
    assert seq.failed[6]
    feed(seq, rng, np.zeros(8), 400)
    assert not seq.failed[6] and np.isnan(seq.est[6])
    assert seq.stat[6] < 0.5


def test_the_isolation_needs_a_margin_over_every_other_component():
    """Bs1 is in every damper row: a change of Bs1 alone must never be named Bs2..Bs4."""
    for seed in range(3):
        seq = bank()
        th = np.zeros(8)
        th[4] = -0.06  # below theta_min: the explanation grid has its size, Bs2..4's nearest sizes lose
        decided = feed(seq, np.random.default_rng(100 + seed), th, 4000)
        assert set(decided) <= {"Bs1"}


# -- the Dem's operation-cycle rule ----------------------------------------------------------------


def test_a_failure_of_the_sequential_tests_alone_is_pending_then_confirmed_the_next_cycle():
    dem = Dem(CAL.dem, CAL.ecu.dt, DTC_TABLE)
    slot = dem.slot(component_dtc("Bs2").dtc)
    res = np.zeros(dem.n, dtype=np.int8)
    res[slot] = int(TestResult.FAILED)
    for _ in range(10):
        dem.process(res, slow=[slot])
    st = dem.status_bytes[slot]
    assert st & TEST_FAILED and st & PENDING_DTC and not st & CONFIRMED_DTC
    dem.start_operation_cycle()
    for _ in range(10):
        dem.process(res, slow=[slot])
    assert dem.status_bytes[slot] & CONFIRMED_DTC
    # the windows' own failure confirms within its first cycle, as before
    dem2 = Dem(CAL.dem, CAL.ecu.dt, DTC_TABLE)
    for _ in range(10):
        dem2.process(res, slow=[])
    assert dem2.status_bytes[slot] & CONFIRMED_DTC
    # a pending slow failure the windows then confirm: confirmed at once
    dem3 = Dem(CAL.dem, CAL.ecu.dt, DTC_TABLE)
    for _ in range(10):
        dem3.process(res, slow=[slot])
    assert not dem3.status_bytes[slot] & CONFIRMED_DTC
    dem3.process(res, slow=[])
    assert dem3.status_bytes[slot] & CONFIRMED_DTC


# -- through the whole ECU, on the plant ----------------------------------------------------------


def _drive(fault: str | None, change: float = 0.0, duration: float = 60.0):
    pytest.importorskip("plant_sim")
    from ecu_fdi.shell.replay import replay
    from plant_sim.bench.campaign.bound import InfoProbe
    from plant_sim.bench.campaign.run import _frames
    from plant_sim.runner import PlantSession
    from plant_sim.scenario import scenario_from_table

    road = ", ".join(f'{{ kind = "iso8608", class = "C", seed = {s} }}' for s in (101, 202, 101, 202))
    text = f"""
name = "seq"
duration_s = {duration}
seed = 7
vehicle = "default"
initial_speed_mps = 15.0
[inputs]
speed_profile = {{ t_s = [0.0], mps = [15.0] }}
road = [{road}]
[sensors]
noise = "default"
"""
    if fault:
        text += f'[[faults]]\ncomponent = "{fault}"\nchange = {change}\nstart_s = 10.0\nend_s = {duration}\n'
    db = default_database()
    ecu = Ecu(CAL, db)
    probe = InfoProbe(ecu, fault or "Bs1", change or 0.1, 10.0)
    res = replay(
        _frames(PlantSession(scenario_from_table(tomllib.loads(text)), db=db)),
        ecu,
        on_tick=probe.on_tick,
        keep_frames=False,
        monitor_residuals=False,
    )
    return ecu, res, probe


def test_a_ten_percent_damper_loss_on_a_class_c_road_is_decided_pending_and_sized():
    ecu, res, probe = _drive("Bs2", -0.10, 45.0)
    seq = ecu.core.diagnostics.evaluator.seq
    assert seq.failed.tolist() == [c == "Bs2" for c in COMPONENTS]
    assert seq.est[5] == pytest.approx(-0.10, abs=0.015)
    failed = [d for d in res.dtcs.detections(failed=True) if d["detected_s"] >= 10.0]
    assert failed and failed[0]["component"] == "Bs2" and failed[0]["confirmed_s"] is None
    assert failed[0]["decided_by"] == "sequential"  # FDI_Evidence: the windows never named it
    assert failed[0]["estimated_change"] == pytest.approx(-0.10, abs=0.015)
    st = ecu.core.diagnostics.dem.status(component_dtc("Bs2").dtc)
    assert st & PENDING_DTC and not st & CONFIRMED_DTC  # the sequential tests alone: confirmed next cycle
    delay = failed[0]["detected_s"] - 10.0
    out = probe.result(delay)
    # the decision is within a small factor of the bound from the run's own information
    assert out["bound_s"] is not None and 0.5 <= out["efficiency"] <= 4.0


def test_healthy_class_c_driving_decides_nothing():
    ecu, res, _ = _drive(None, duration=60.0)
    seq = ecu.core.diagnostics.evaluator.seq
    assert not seq.failed.any() and seq.stat.max() < 0.5
    assert res.dtcs.detections(failed=True) == []
    assert seq.completed[:4].all()  # the springs' tests complete within the minute


# -- evidence across operation cycles ---------------------------------------------------------------


def test_evidence_outlives_the_operation_cycle_and_a_decided_part_must_fail_again():
    th = np.zeros(8)
    th[6] = -0.10  # Bs3
    first = bank()
    need = feed(bank(), np.random.default_rng(21), th, 3000)["Bs3"]  # blocks a fresh bank takes
    feed(first, np.random.default_rng(21), th, need // 2)  # the first trip ends halfway
    assert not first.failed.any()
    record = first.to_record()
    import json

    record = json.loads(json.dumps(record))  # through NvM: JSON
    second = bank()
    second.restore(record)
    carried = feed(second, np.random.default_rng(22), th, 3000)["Bs3"]
    fresh = feed(bank(), np.random.default_rng(22), th, 3000)["Bs3"]
    assert carried < fresh  # the second trip decides sooner: the first one's evidence counts
    # a part decided in the last cycle starts the next one capped below its threshold: new evidence first
    third = bank()
    third.restore(second.to_record())
    assert third.S.max() <= third.h_det - third.h_iso + 1e-9 and not third.failed.any()
    # a record of other hypotheses is refused (another calibration: the evidence starts afresh)
    other = bank(theta_min=(0.05,) * 4 + (0.10,) * 4)
    with pytest.raises(ValueError, match="other hypotheses"):
        other.restore(record)
    with pytest.raises(ValueError, match="expected a record"):
        other.restore({"S": []})


def test_a_power_cycle_carries_the_evidence_and_a_clear_forgets_it():
    ecu = Ecu(CAL, default_database())
    seq = ecu.core.diagnostics.evaluator.seq
    seq.S[:] = 3.0
    ecu.core.power_cycle()
    assert ecu.core.diagnostics.evaluator.seq.S == pytest.approx(np.full(seq.S.shape, 3.0))
    from ecu_fdi.core.dcm import EVIDENCE_BLOCK, Dcm, Identity

    dcm = Dcm(ecu, Identity(), seed=lambda: b"\x01\x02\x03\x04")
    ans = dcm.handle(bytes.fromhex("14FFFFFF"), False, 0.0)
    assert ans.response == b"\x54"
    assert any(w.block == EVIDENCE_BLOCK and w.record is None for w in ans.writes)
    assert not ecu.core.diagnostics.evaluator.seq.S.any()


def test_fdi_evidence_carries_who_names_each_part_and_the_progress():
    from ecu_fdi.core.tx import EvidenceView, Transmitter

    db = default_database()
    tx = Transmitter(db, CAL.ecu.dt)
    view = EvidenceView(
        tuple(c == "Ks2" for c in COMPONENTS),
        tuple(c == "Bs3" for c in COMPONENTS),
        (0.0, 0.19, 0.5, 0.999, 1.0, 1.26, 2.0, float("nan")),
    )
    kw = dict(
        residuals=np.zeros(7),
        thresholds=np.ones(7),
        alarms=np.zeros(7, dtype=bool),
        completed=np.ones(7, dtype=bool),
        stats=np.zeros(7),
        component_flags=(False,) * 8,
        node_status=np.zeros(6, dtype=np.int8),
        ecu_state=1,
        overrun_count=0,
        events=(),
        active=[],
    )
    msg = db.get_message_by_name("FDI_Evidence")
    frames = [f for f in tx.step(0, 0.0, evidence=view, **kw) if f.arbitration_id == msg.frame_id]
    assert len(frames) == 1
    sig = msg.decode(frames[0].data, decode_choices=False)
    assert [sig[f"Win_Named_{c}"] for c in COMPONENTS] == [int(c == "Ks2") for c in COMPONENTS]
    assert [sig[f"Seq_Decided_{c}"] for c in COMPONENTS] == [int(c == "Bs3") for c in COMPONENTS]
    # 10 % steps rounded down (100 % only once completed), saturating at 150 %; NaN (no test) is 0
    assert [sig[f"Seq_Progress_{c}"] for c in COMPONENTS] == [0, 10, 50, 90, 100, 120, 150, 0]
    # cyclic 100 ms: not at the next tick
    assert not [f for f in tx.step(1, CAL.ecu.dt, evidence=view, **kw) if f.arbitration_id == msg.frame_id]
