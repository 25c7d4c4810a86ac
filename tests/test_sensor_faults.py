"""Sensor faults: the plant's injection (plant_sim/sensors.py, the scenario's [[sensor_faults]],
the bench frame HIL_SensorFaultInject) and the ECU's sensor monitors (docs/method.md#sensor-faults).

Independent expectations: the decoded values come from cantools with the DBC, a fault-free
run of the same seed is the reference (the noise stream is per sample, so a fault changes
only its own signal inside its window), and an offset that is a multiple of the DBC scale
moves the raw value by exactly that many LSB. Seeds are fixed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import E2EStatus, Protector, check, e2e_spec
from ecu_fdi.contract.errors import ConfigError, FdiError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import CHANNELS
from ecu_fdi.contract.uds import dtc_to_str
from plant_sim.runner import PlantSession
from plant_sim.scenario import scenario_from_table
from plant_sim.sensors import SensorFault, sna_raw

DB = default_database()


def scenario(duration: float = 1.5, noise: str = "default", seed: int = 5, sensor_faults=(), speed: float = 10.0):
    table = {
        "name": "sensor-faults",
        "duration_s": duration,
        "seed": seed,
        "initial_speed_mps": speed,
        "inputs": {
            "motor_torque_nm": [60.0, 60.0, 0.0, 0.0],
            "steering": {"t_s": [0.0, 0.5, 1.0], "delta_rad": [0.0, 0.03, 0.0]},
            "road": [
                {"kind": "sine", "amplitude_mps": 0.4, "omega_radps": 20.0},
                {"kind": "sine", "amplitude_mps": 0.25, "omega_radps": 30.0},
                {"kind": "sine", "amplitude_mps": 0.3, "omega_radps": 25.0},
                {"kind": "sine", "amplitude_mps": 0.2, "omega_radps": 17.0},
            ],
        },
        "sensor_faults": [dict(f) for f in sensor_faults],
        "sensors": {"noise": noise},
    }
    return scenario_from_table(table, "test")


def frames_of(session: PlantSession) -> list[Frame]:
    out = []
    while not session.done:
        out.extend(session.advance())
    return out


def series(frames: list[Frame], signal: str, raw: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(t, decoded value) of ``signal`` over ``frames`` (cantools, not our decoder)."""
    msg = next(m for m in DB.messages if signal in [s.name for s in m.signals])
    t, v = [], []
    for f in frames:
        if f.arbitration_id == msg.frame_id:
            t.append(f.timestamp)
            v.append(msg.decode(f.data, decode_choices=False, scaling=not raw)[signal])
    return np.array(t), np.array(v, dtype=float)


def clean_and_faulty(fault: dict, **kw):
    clean = frames_of(PlantSession(scenario(**kw)))
    faulty_session = PlantSession(scenario(sensor_faults=[fault], **kw), record_truth=True)
    faulty = frames_of(faulty_session)
    return clean, faulty, faulty_session


def others_unchanged(clean, faulty, signal):
    """Every other signal decodes to the same values (a frame shared with ``signal`` differs in its CRC only)."""
    for name in CHANNELS:
        if name != signal:
            ta, a = series(clean, name)
            tb, b = series(faulty, name)
            assert np.array_equal(ta, tb) and np.array_equal(a, b), name


# ---- the plant -----------------------------------------------------------------------------------
def test_no_fault_is_bit_for_bit_the_old_frames_and_other_signals_stay():
    fault = {"signal": "SpringForce_FL", "kind": "offset", "size": 300.0, "onset_s": 0.5, "end_s": 1.0}
    clean, faulty, _ = clean_and_faulty(fault)
    assert len(clean) == len(faulty)
    others_unchanged(clean, faulty, "SpringForce_FL")
    # outside the window the faulty signal is the clean one, frames identical byte for byte
    t, a = series(clean, "SpringForce_FL")
    _, b = series(faulty, "SpringForce_FL")
    out = (t < 0.5) | (t >= 1.0)
    assert np.array_equal(a[out], b[out]) and not np.array_equal(a[~out], b[~out])
    same = [(f.timestamp, f.arbitration_id, f.data) for f in clean if not 0.5 <= f.timestamp < 1.0]
    assert same == [(f.timestamp, f.arbitration_id, f.data) for f in faulty if not 0.5 <= f.timestamp < 1.0]


def test_offset_moves_the_raw_value_by_exactly_its_lsb():
    fault = {"signal": "SpringForce_FL", "kind": "offset", "size": 300.0, "onset_s": 0.5, "end_s": 1.0}
    clean, faulty, _ = clean_and_faulty(fault)
    t, a = series(clean, "SpringForce_FL", raw=True)
    _, b = series(faulty, "SpringForce_FL", raw=True)
    on = (t >= 0.5) & (t < 1.0)
    assert np.array_equal(b[on] - a[on], np.full(on.sum(), 600.0))  # 300 N / 0.5 N per LSB


def test_drift_grows_from_its_onset():
    rate = 0.02  # m/s per s on a wheel speed
    fault = {"signal": "WheelSpeedZ_RR", "kind": "drift", "size": rate, "onset_s": 0.4}
    clean, faulty, _ = clean_and_faulty(fault)
    t, a = series(clean, "WheelSpeedZ_RR")
    _, b = series(faulty, "WheelSpeedZ_RR")
    on = t >= 0.4
    assert np.array_equal(a[~on], b[~on])
    assert np.abs((b - a)[on] - rate * (t[on] - 0.4)).max() <= 0.0002 + 1e-12  # one LSB


def test_gain_scales_the_true_value():
    fault = {"signal": "BodyRateX", "kind": "gain", "size": 0.2, "onset_s": 0.3}
    clean, faulty, session = clean_and_faulty(fault, noise="none")
    truth = session.truth()
    t, b = series(faulty, "BodyRateX")
    exact = np.interp(t, truth.t, truth.output("BodyRateX"))
    on = t >= 0.3
    assert np.abs(b[on] - 1.2 * exact[on]).max() <= 0.5e-4 + 1e-12  # half an LSB
    assert np.abs(b[~on] - exact[~on]).max() <= 0.5e-4 + 1e-12
    assert np.abs(exact[on]).max() > 0.01  # the test means something: the rate moves


def test_stuck_holds_the_value_of_its_first_sample_then_recovers():
    fault = {"signal": "SpringForce_RL", "kind": "stuck", "onset_s": 0.4025, "end_s": 1.2}
    clean, faulty, _ = clean_and_faulty(fault)
    t, a = series(clean, "SpringForce_RL")
    _, b = series(faulty, "SpringForce_RL")
    on = (t >= 0.4025) & (t < 1.2)
    first = int(np.flatnonzero(on)[0])
    assert t[first] == pytest.approx(0.405)  # the first sample at or after the onset
    assert np.all(b[on] == a[first])  # what the sensor measured there, noise included
    assert np.array_equal(a[~on], b[~on])
    assert np.ptp(a[on]) > 100.0  # the live signal moves


def test_dropout_sends_the_sna_value_and_the_ecu_rejects_those_frames():
    from ecu_fdi.core.calibration import load_calibration
    from ecu_fdi.core.rx import Receiver

    fault = {"signal": "SpringForce_FR", "kind": "dropout", "onset_s": 0.5, "end_s": 1.0}
    clean, faulty, _ = clean_and_faulty(fault)
    t, raw = series(faulty, "SpringForce_FR", raw=True)
    on = (t >= 0.5) & (t < 1.0)
    assert np.all(raw[on] == -32768) and np.all(raw[~on] > -32000)
    sig = DB.get_message_by_name("CORNER_FR").get_signal_by_name("SpringForce_FR")
    assert sna_raw(-32000, 32000, sig.length, sig.is_signed) == -32768
    spec = e2e_spec(DB, DB.get_message_by_name("CORNER_FR"))
    dropped = [f for f in faulty if f.arbitration_id == 0x111 and 0.5 <= f.timestamp < 1.0]
    assert all(check(spec, f.data, None) is E2EStatus.OK for f in dropped)  # CRC good: the node is alive
    cal = load_calibration()
    rx = Receiver(DB, cal.rx, sensor_sigma=cal.sensors.sigma)
    for f in faulty:
        rx.on_frame(f)
    assert rx.counts["range"] == len(dropped)


def test_chunking_never_changes_the_frames():
    faults = [
        {"signal": "SpringForce_FL", "kind": "stuck", "onset_s": 0.33},
        {"signal": "BodyVz", "kind": "drift", "size": -0.05, "onset_s": 0.21, "end_s": 0.9},
        {"signal": "MotorTorque_RR", "kind": "dropout", "onset_s": 0.6},
    ]
    sc = scenario(duration=1.0, sensor_faults=faults)
    ref = [(f.timestamp, f.arbitration_id, f.data) for f in frames_of(PlantSession(sc, chunk_samples=20))]
    for chunk in (1, 7):
        got = [(f.timestamp, f.arbitration_id, f.data) for f in frames_of(PlantSession(sc, chunk_samples=chunk))]
        assert got == ref, chunk


class SensorBench:
    def __init__(self) -> None:
        self.msg = DB.get_message_by_name("HIL_SensorFaultInject")
        self.p = Protector(DB, self.msg)
        self.signals = {str(v): k for k, v in self.msg.get_signal_by_name("SFI_Signal").choices.items()}
        self.kinds = {str(v): k for k, v in self.msg.get_signal_by_name("SFI_Kind").choices.items()}

    def frame(self, signal: str, kind: str, size: float, active: bool) -> Frame:
        data = self.p.encode(
            {
                "SFI_Signal": self.signals[signal],
                "SFI_Kind": self.kinds[kind],
                "SFI_Size": size,
                "SFI_Active": int(active),
            }
        )
        return Frame(0.0, self.msg.frame_id, data, False)


def test_bench_frame_is_the_scenario_fault_from_the_next_sample():
    bench = SensorBench()
    session = PlantSession(scenario(duration=1.0))
    out = []
    while session.t < 0.3 - 1e-9:
        out.extend(session.advance())
    assert session.handle_frame(bench.frame("SpringForce_FL", "stuck", 0.0, True))
    while session.t < 0.7 - 1e-9:
        out.extend(session.advance())
    assert session.handle_frame(bench.frame("SpringForce_FL", "stuck", 0.0, False))
    out.extend(frames_of(session))
    # the scenario's fault over [next sample, the next sample after the removal)
    ref = frames_of(
        PlantSession(
            scenario(
                duration=1.0,
                sensor_faults=[{"signal": "SpringForce_FL", "kind": "stuck", "onset_s": 0.305, "end_s": 0.705}],
            )
        )
    )
    assert [(f.timestamp, f.arbitration_id, f.data) for f in out] == [
        (f.timestamp, f.arbitration_id, f.data) for f in ref
    ]
    assert [e.applied for e in session.sensor_events] == [True, True]


def test_bench_frame_is_e2e_checked_and_clears():
    bench = SensorBench()
    session = PlantSession(scenario(duration=0.3))
    session.advance()
    good = bench.frame("BodyVx", "offset", 0.5, True)
    assert session.handle_frame(good)
    assert not session.handle_frame(good)  # a repeated counter: rejected
    assert session.bench_sensor["BodyVx"] == SensorFault("BodyVx", "offset", 0.5, 0.005)
    bad = bench.frame("BodyVy", "gain", 0.1, True)
    assert not session.handle_frame(Frame(0.0, bad.arbitration_id, bytes([bad.data[0] ^ 0x5A]) + bad.data[1:]))
    assert session.handle_frame(bench.frame("BodyVy", "gain", -0.1, True))
    assert not session.handle_frame(bench.frame("BodyVy", "gain", -1.5, True))  # not a gain error
    assert session.handle_frame(bench.frame("None", "None", 0.0, False))  # clear all
    assert session.bench_sensor == {}
    statuses = [e.status for e in session.sensor_events]
    assert statuses[1].startswith("rejected: E2E") and statuses[2].startswith("rejected: E2E")
    assert "gain error > -1" in statuses[4]


def test_the_ecu_does_not_consume_the_bench_frame():
    from ecu_fdi.core.calibration import load_calibration
    from ecu_fdi.core.rx import Receiver

    cal = load_calibration()
    rx = Receiver(DB, cal.rx, sensor_sigma=cal.sensors.sigma)
    rx.on_frame(SensorBench().frame("BodyVx", "offset", 0.5, True))
    assert rx.counts["not_consumed"] == 1 and rx.counts["received"] == 0


@pytest.mark.parametrize(
    "fault, key, words",
    [
        ({"signal": "SteerAngle", "kind": "offset"}, "sensor_faults[0].signal", "a signal the ECU reads"),
        ({"signal": "BodyVx", "kind": "wobble"}, "sensor_faults[0].kind", "expected one of"),
        ({"signal": "BodyVx", "kind": "gain", "size": -1.0}, "sensor_faults[0].size", "> -1"),
        ({"signal": "BodyVx", "kind": "offset", "size": math.inf}, "sensor_faults[0].size", "finite"),
        ({"signal": "BodyVx", "kind": "offset", "onset_s": 0.5, "end_s": 0.5}, "sensor_faults[0].end_s", "> onset_s"),
        ({"signal": "BodyVx", "kind": "offset", "onset_s": 9.0}, "sensor_faults[0].onset_s", "inside the duration"),
        ({"signal": "BodyVx", "kind": "offset", "colour": 1}, "sensor_faults[0]", "colour"),
    ],
)
def test_bad_sensor_faults_are_config_errors(fault, key, words):
    with pytest.raises(ConfigError) as err:
        scenario(sensor_faults=[fault])
    assert key in str(err.value) and words in str(err.value)


def test_overlapping_windows_of_one_signal_are_refused():
    faults = [
        {"signal": "BodyVz", "kind": "offset", "size": 0.1, "onset_s": 0.2},
        {"signal": "BodyVz", "kind": "stuck", "onset_s": 1.0},
    ]
    with pytest.raises(ConfigError, match=r"sensor_faults\[1\].*overlaps sensor_faults\[0\]"):
        scenario(sensor_faults=faults)
    faults[0]["end_s"] = 1.0
    scenario(sensor_faults=faults)  # back to back is fine


# ---- the ECU: signal-level monitors ------------------------------------------------------------
from ecu_fdi.contract.names import CHANNEL_INDEX  # noqa: E402
from ecu_fdi.core.calibration import load_calibration  # noqa: E402
from ecu_fdi.core.diagnoser import channel_lsb  # noqa: E402
from ecu_fdi.core.dtc import STUCK_CHANNELS, sensor_dtc  # noqa: E402
from ecu_fdi.core.isolation import Isolation, SensorIsolator  # noqa: E402
from ecu_fdi.core.sensor_monitor import (  # noqa: E402
    OFFSET_DIRECTIONS,
    BiasMonitor,
    SensorMonitor,
    SensorMonitorConfig,
)

DT = 0.005
LSB = channel_lsb(DB)
NC, PASSED, FAILED = 0, 1, 2


def signals(rng, n, speed=15.0):
    """n ticks of live, noisy decoded values (quantised to the DBC scale), all fresh and valid."""
    v = rng.normal(0.0, 1.0, (n, len(CHANNELS))) * 20 * LSB
    v[:, CHANNEL_INDEX["BodyVx"]] += speed
    return np.round(v / LSB) * LSB


def test_stuck_monitor_fails_a_held_channel_only_while_moving():
    rng = np.random.default_rng(11)
    mon = SensorMonitor(LSB, STUCK_CHANNELS, DT, SensorMonitorConfig(stuck_window_s=1.0))
    vals = signals(rng, 600)
    k = CHANNEL_INDEX["SpringForce_RL"]
    vals[200:, k] = vals[200, k]  # stuck from tick 200
    vals[300:, k] += np.where(np.arange(300) % 2, LSB[k], 0.0)  # and dithering by one LSB: still stuck
    fresh = valid = np.ones(len(CHANNELS), dtype=bool)
    results = []
    for row in vals:
        mon.step(row, fresh, valid)
        results.append(mon.result.copy())
    results = np.array(results)
    assert (results[150:, CHANNEL_INDEX["WheelSpeedZ_FL"]] == PASSED).all()
    assert (results[210:399, k] == PASSED).all()  # not yet a window
    assert (results[400:, k] == FAILED).all() and results[399, k] == PASSED  # exactly the window after the last move
    assert (results[:, CHANNEL_INDEX["MotorTorque_FL"]] == NC).all()  # not watched
    assert mon.stuck.tolist() == [i == k for i in range(len(CHANNELS))]  # the channel is convicted
    # standing still: not completed, even for a held channel
    mon.reset()
    still = signals(rng, 300, speed=0.0)
    still[:, k] = still[0, k]
    for row in still:
        mon.step(row, fresh, valid)
    assert (mon.result == NC).all()
    # an invalid channel is not completed and restarts its window
    mon.reset()
    valid_k = valid.copy()
    valid_k[k] = False
    for row in vals[200:]:
        mon.step(row, fresh, valid_k)
    assert mon.result[k] == NC


def test_a_convicted_channel_stays_stuck_through_a_stop_until_it_moves():
    """A stop cannot clear a conviction: the fleet campaign's stuck SpringForce_FR lost it at a
    3.5 s stop and its spring residual blamed Ks2 alone as the car pulled away, 0.45 s before
    the monitor could convict it again."""
    rng = np.random.default_rng(13)
    mon = SensorMonitor(LSB, STUCK_CHANNELS, DT, SensorMonitorConfig(stuck_window_s=0.45))
    k = CHANNEL_INDEX["SpringForce_FR"]
    moving, stopped, again = signals(rng, 200), signals(rng, 400, speed=0.0), signals(rng, 300)
    vals = np.concatenate([moving, stopped, again])
    vals[50:, k] = vals[50, k]  # stuck from tick 50, through the stop and after it
    vals[650:, k] += np.arange(250) * 20 * LSB[k]  # until tick 650: then it moves again
    fresh = valid = np.ones(len(CHANNELS), dtype=bool)
    stuck, result = [], []
    for row in vals:
        mon.step(row, fresh, valid)
        stuck.append(bool(mon.stuck[k]))
        result.append(int(mon.result[k]))
    first = stuck.index(True)
    assert first == 50 + mon.window  # convicted a window after its last move
    assert all(stuck[first:650])  # through the stop (not completed there) and the first window after it
    assert set(result[200:600]) == {NC} and result[first] == FAILED
    assert not any(stuck[651:]) and result[-1] == PASSED  # seen to move while moving: no longer stuck


def test_bias_monitor_convicts_the_corner_whose_offset_explains_the_means():
    rng = np.random.default_rng(12)
    cfg = SensorMonitorConfig()
    for corner in range(4):
        mon = BiasMonitor(DT, cfg)
        usable = np.ones(7, dtype=bool)
        for _ in range(400):
            r = np.concatenate([rng.normal(0, 0.01, 4), rng.normal(0, 40.0, 3) + 250.0 * OFFSET_DIRECTIONS[:, corner]])
            mon.step(r, usable)
        assert mon.convicted.tolist() == [i == corner for i in range(4)], corner
        assert mon.estimate[corner] == pytest.approx(250.0, abs=25.0)
        assert mon.result[corner] == FAILED and not mon.clear
    # no mean: clear, every corner passes
    mon = BiasMonitor(DT, cfg)
    for _ in range(400):
        mon.step(np.concatenate([rng.normal(0, 0.01, 4), rng.normal(0, 40.0, 3)]), usable)
    assert mon.clear and (mon.result == PASSED).all() and not mon.biased.any()
    # the FL direction with a mean in Res1 too is the wheel-speed sensor's, not the spring-force sensor's
    mon = BiasMonitor(DT, cfg)
    for _ in range(400):
        r = np.concatenate([[0.02, 0.0, 0.0, 0.0], 250.0 * OFFSET_DIRECTIONS[:, 0]]) + rng.normal(0, 1e-3, 7)
        mon.step(r, usable)
    assert not mon.convicted.any() and mon.biased.tolist() == [True, False, False, False, True, True, True]
    # not usable: nothing known
    mon.step(np.zeros(7), np.zeros(7, dtype=bool))
    assert (mon.result == NC).all() and not mon.clear


def _isolator():
    return SensorIsolator(load_calibration().evaluation, DT, confirm_wait_s=1.0)


def _res(*alarmed):
    a = np.zeros(7, dtype=bool)
    a[[j - 1 for j in alarmed]] = True
    return a


NO = np.zeros(len(CHANNELS), dtype=bool)


def test_a_damper_is_named_alone_only_once_offsets_are_cleared_and_the_wait_is_over():
    named = Isolation("Bs2", ("Bs2",), -0.3, True)
    alarms, done = _res(5), np.ones(7, dtype=bool)
    iso = _isolator()
    verdicts = [iso.step(named, alarms, done, NO, offset_clear=True) for _ in range(int(1.0 / DT) + 1)]
    assert all(not v.decided for v in verdicts[:-1])  # a corner sensor's other residual may respond later
    assert verdicts[-1] is named
    # the same alarms with the means not clear: the spring-force offset FR has Bs2's column
    iso = _isolator()
    v = iso.step(named, alarms, done, NO, offset_clear=False)
    assert v.ambiguous and v.candidates == ("Bs2",) and v.sensors == ("SpringForce_FR",)


def test_bs1_is_never_named_alone_the_body_channels_share_its_column():
    v = _isolator().step(Isolation("Bs1", ("Bs1",), 0.3, True), _res(5, 6, 7), np.ones(7, bool), NO, True)
    assert v.ambiguous and v.candidates == ("Bs1",)
    assert set(v.sensors) == {"BodyVx", "BodyVy", "BodyRateZ", "BodyRoll", "BodyPitch"}


def test_a_spring_waits_for_the_residuals_its_corner_sensors_would_also_fire():
    named = Isolation("Ks2", ("Ks2",), -0.1, True)
    iso = _isolator()
    out = [iso.step(named, _res(2), np.ones(7, bool), NO, True) for _ in range(int(1.0 / DT) + 1)]
    assert not out[0].decided and out[-1] is named
    # Res5 not completed: the FR sensors stay pending candidates, then the candidate set
    done = np.ones(7, dtype=bool)
    done[4] = False
    iso = _isolator()
    out = [iso.step(named, _res(2), done, NO, True) for _ in range(iso.timeout_ticks + 2)]
    assert not out[0].decided and set(out[0].sensors) >= {"SpringForce_FR", "WheelSpeedZ_FR"}
    assert out[-1].ambiguous and out[-1].candidates == ("Ks2",)
    # the sensor's other residual fires: a sure candidate at once
    v = _isolator().step(named, _res(2, 5), np.ones(7, bool), NO, True)
    assert v.ambiguous and {"SpringForce_FR", "WheelSpeedZ_FR"} <= set(v.sensors)


def test_a_residual_mean_is_a_sensor_fault_whatever_the_isolation_named():
    conv = NO.copy()
    conv[CHANNEL_INDEX["SpringForce_RR"]] = True
    biased = _res(7)
    v = _isolator().step(Isolation("Ks4", ("Ks4",), 0.1, True), _res(4), np.ones(7, bool), conv, False, biased)
    assert v.ambiguous and v.candidates == ("Ks4",) and v.sensors == ("SpringForce_RR",)
    # no alarm at all: the isolation stays healthy (no C1A30) but names the sensor
    healthy = Isolation(None, (), math.nan, True)
    v = _isolator().step(healthy, _res(), np.ones(7, bool), NO, False, _res(1, 2, 3, 4))
    assert v.healthy and set(v.sensors) == {"BodyVz", "BodyRateX", "BodyRateY"}


# ---- the ECU end to end --------------------------------------------------------------------------
NOMINAL = Path(__file__).resolve().parent.parent / "scenarios" / "nominal.toml"


def ecu_run(sensor_faults=(), duration=16.0):
    import dataclasses

    from ecu_fdi.core.ecu import Ecu, FrameTicker
    from plant_sim.scenario import SensorFaultSpec, load_scenario

    sc = load_scenario(NOMINAL)
    sc = dataclasses.replace(sc, duration_s=duration, sensor_faults=tuple(SensorFaultSpec(**f) for f in sensor_faults))
    plant = PlantSession(sc, db=DB)
    ecu = Ecu(None, DB)
    ticker = FrameTicker(ecu)
    failed: dict[str, float] = {}
    last = None
    while not plant.done:
        for f in plant.advance():
            for out in ticker.feed(f):
                last = out
                for e in out.events:
                    if e.status & 0x08 and dtc_to_str(e.dtc) not in failed:  # confirmed
                        failed[dtc_to_str(e.dtc)] = out.t
    ecu.last_output = last
    return failed, ecu


def _component_blamed(confirmed):
    return sorted(c for c in confirmed if c[:4] in ("C1A1", "C1A2"))


def test_healthy_drive_confirms_no_dtc_and_the_sensor_tests_pass():
    confirmed, ecu = ecu_run()
    assert confirmed == {}
    dem = ecu.core.diagnostics.dem
    for ch in CHANNELS:
        assert dem.status(sensor_dtc(ch, "implausible").dtc) & 0x10 == 0, ch  # testNotCompletedSinceLastClear cleared
    for ch in STUCK_CHANNELS:
        assert dem.status(sensor_dtc(ch, "stuck").dtc) & 0x10 == 0, ch


@pytest.mark.parametrize(
    "fault, expect",
    [
        ({"signal": "SpringForce_FR", "kind": "offset", "size": 300.0, "onset_s": 8.0}, "C1B01-28"),
        ({"signal": "SpringForce_FL", "kind": "stuck", "onset_s": 8.0}, "C1B00-2A"),
        ({"signal": "SpringForce_RR", "kind": "gain", "size": 0.1, "onset_s": 8.0}, "C1B03-28"),
    ],
)
def test_sensor_faults_get_their_own_dtc_and_no_component_is_blamed_alone(fault, expect):
    confirmed, ecu = ecu_run([fault])
    assert expect in confirmed and confirmed[expect] > 8.0
    assert _component_blamed(confirmed) == []
    if fault["kind"] == "stuck":  # the residuals that read a stuck channel are suspended: Res1, Res5..Res7
        assert ecu.last_output.completed.tolist()[0] is False and not ecu.last_output.completed[4:].any()
        assert ecu.last_output.completed[1:4].any()


def test_a_dtc_memory_of_the_older_table_is_kept_and_the_sensor_rows_start_cleared():
    from ecu_fdi.core.dem import Dem
    from ecu_fdi.core.dtc import DTC_TABLE, MEMORY_LOST
    from ecu_fdi.shell.memory import upgrade_record

    cal = load_calibration()
    old_table = DTC_TABLE[: DTC_TABLE.index(MEMORY_LOST) + 1]  # the table before the sensor rows
    old = Dem(cal.dem, DT, old_table)
    bs2 = old.slot(old_table[5].dtc)
    for _ in range(50):
        results = np.full(old.n, 1, dtype=np.int8)
        results[bs2] = 2
        old.process(results, None, None)
    record = old.to_record()
    dem = Dem(cal.dem, DT)
    with pytest.raises(FdiError, match="another DTC table"):
        dem.restore(record)  # the Dem alone refuses it
    dem.restore(upgrade_record(record, dem.table))
    assert dem.status(old_table[5].dtc) & 0x08  # the confirmed damper DTC survived the update
    assert dem.occurrence[bs2] == 1
    new = sensor_dtc("BodyVx", "implausible").dtc
    assert dem.status(new) == 0x50 | 0x40 and dem.occurrence[dem.slot(new)] == 0  # as after a clear, new cycle
    # another table (not a prefix) is left for the Dem to refuse
    other = dict(record, dtcs=list(reversed(record["dtcs"])))
    assert upgrade_record(other, dem.table) is other


# ---- the fleet campaign ------------------------------------------------------------------------
def _fleet(fraction):
    from plant_sim.bench.campaign.fleet import load_any_spec

    spec = load_any_spec(Path(__file__).resolve().parent.parent / "campaigns" / "fleet-smoke.toml")
    import dataclasses

    out = dataclasses.replace(spec, sensor_fault=dataclasses.replace(spec.sensor_fault, fraction=fraction))
    for name in ("source", "vehicle_params", "cal"):  # set on load, not fields of the TOML
        object.__setattr__(out, name, getattr(spec, name))
    return out


def test_sensor_faults_are_drawn_on_healthy_trips_only_and_leave_the_other_draws_alone():
    from plant_sim.bench.campaign.fleet import draw_trip

    none, every = _fleet(0.0), _fleet(1.0)
    kinds = set()
    for index in range(none.n_runs):
        a, b = draw_trip(none, index), draw_trip(every, index)
        pa, pb = dict(a.params), dict(b.params)
        sf = pb.pop("sensor_fault")
        assert pa.pop("sensor_fault") is None and pa == pb  # every other draw as it was
        assert a.scenario.faults == b.scenario.faults and a.scenario.sensor_faults == ()
        if pb["component"] is not None:
            assert sf is None and b.scenario.sensor_faults == ()
        else:
            assert sf is not None and len(b.scenario.sensor_faults) == 1
            (spec,) = b.scenario.sensor_faults
            assert (spec.signal, spec.kind, spec.size, spec.onset_s) == (
                sf["signal"],
                sf["kind"],
                sf["size"],
                sf["onset_s"],
            )
            assert sf["onset_s"] <= pb["duration_s"] - every.sensor_fault.min_duration_s + 1e-9
            kinds.add(sf["kind"])
    assert kinds  # fleet-smoke has healthy trips


def _outcome(detections=(), other=(), exposure=90.0):
    return {
        "detections": [dict(d) for d in detections],
        "other_dtcs": [dict(o) for o in other],
        "false_alarms": [
            {"t": d["t"], "dtc": d["dtc"], "component": d["component"], "candidates": [d["component"]]}
            for d in detections
        ],
        "exposure_s": exposure,
    }


def test_a_trip_is_scored_against_its_sensor_fault():
    from plant_sim.bench.campaign.sensor_score import score_trip, sensor_targets, summarise_sensor

    fault = {"signal": "SpringForce_FR", "kind": "offset", "size": 300.0, "onset_s": 40.0, "above_detectable": True}
    det = [
        {"t": 10.0, "dtc": "C1A21-92", "component": "Bs2"},  # before the onset: a false alarm
        {"t": 41.0, "dtc": "C1A30-92", "component": "Bs2"},  # a candidate set with one component: not blame
        {"t": 45.0, "dtc": "C1A11-92", "component": "Ks2"},  # blame
    ]
    other = [
        {"dtc": "C1B01-28", "detected_s": 41.5, "cleared_s": None},
        {"dtc": "C1B20-64", "detected_s": 5.0, "cleared_s": 6.0},  # a sensor DTC in healthy driving
        {"dtc": "U1A10-87", "detected_s": 50.0, "cleared_s": None},  # another node: stays a defect
    ]
    o = _outcome(det, other)
    s = score_trip(o, {"sensor_fault": fault})
    assert o["exposure_s"] == 40.0 and [a["t"] for a in o["false_alarms"]] == [10.0]
    assert [d["dtc"] for d in o["other_dtcs"]] == ["U1A10-87"]
    assert s["detected"] and s["delay_s"] == pytest.approx(1.5)
    assert s["blamed_alone"] == [{"t": 45.0, "dtc": "C1A11-92", "component": "Ks2"}] and s["candidate_sets"] == 1
    assert [d["dtc"] for d in s["false_alarms"]] == ["C1B20-64"]
    # a dropout is detected by its node's invalid-data DTC
    drop = {"signal": "BodyVz", "kind": "dropout", "size": 0.0, "onset_s": 30.0, "above_detectable": True}
    o2 = _outcome((), [{"dtc": "U0125-81", "detected_s": 30.2, "cleared_s": None}])
    s2 = score_trip(o2, {"sensor_fault": drop})
    assert s2["detected"] and o2["other_dtcs"] == [] and s2["blamed_alone"] == []
    summary = summarise_sensor(
        [
            {"index": 0, "outcome": o},
            {"index": 1, "outcome": o2},
            {"index": 2, "outcome": {**_outcome(), "sensor": None}},
        ]
    )
    assert summary["trips"] == 2 and summary["above_detectable"]["k"] == 2
    assert summary["blamed_alone"]["trips"] == 1
    rows = {r["key"]: r for r in sensor_targets(summary, {"all": {"events": 1}, "hours": 0.1})}
    assert (
        rows["sensor_detected"]["met"] and not rows["sensor_blamed"]["met"] and not rows["sensor_false_alarms"]["met"]
    )


def test_the_wait_lasts_only_while_a_superset_sensor_shows_a_first_sign():
    named = Isolation("Ks2", ("Ks2",), -0.1, True)
    done = np.ones(7, dtype=bool)
    quiet_rows = np.zeros(7, dtype=bool)
    iso = _isolator()
    out = [iso.step(named, _res(2), done, NO, True, None, quiet_rows, NO) for _ in range(int(0.1 / DT))]
    first = next(i for i, v in enumerate(out) if v.decided)
    assert out[first] is named and first == iso.min_wait_ticks  # only the 30 ms every verdict waits
    still = NO.copy()
    still[CHANNEL_INDEX["SpringForce_FR"]] = True  # not moving: perhaps stuck
    iso = _isolator()
    out = [iso.step(named, _res(2), done, NO, True, None, quiet_rows, still) for _ in range(iso.wait_ticks + 1)]
    assert not any(v.decided for v in out[:-1]) and out[-1] is named
    rising = _res(5)  # FR's other residual moves: a first sign; Res2 (the spring's own) would not be one
    iso = _isolator()
    out = [iso.step(named, _res(2), done, NO, True, None, rising, NO) for _ in range(iso.wait_ticks)]
    assert not any(v.decided for v in out)
    iso = _isolator()
    out = [iso.step(named, _res(2), done, NO, True, None, _res(2), NO) for _ in range(iso.min_wait_ticks + 1)]
    assert out[-1] is named
