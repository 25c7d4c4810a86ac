"""The plant's fast frame path (plant_sim/packing.py) against the reference encoder.

Reference: ``SensorModel.frames``, one frame at a time through cantools' ``Message.encode``
and the E2E protector, fed with the measurements the session emitted (its truth). The
session's frames come from the compiled packer; both must be the same bytes, counters and
CRCs included, also when a bench command cuts a chunk short. Seeds are fixed; no timing.
"""

from __future__ import annotations

import pytest

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import Protector
from ecu_fdi.contract.frame import Frame
from plant_sim.packing import pack_layout
from plant_sim.runner import PlantSession
from plant_sim.scenario import scenario_from_table
from plant_sim.sensors import SensorModel, sensor_messages

DB = default_database()


def scenario(duration: float = 3.0, sensor_faults=()):
    table = {
        "name": "fastpath",
        "duration_s": duration,
        "seed": 11,
        "initial_speed_mps": 8.0,
        "inputs": {
            "motor_torque_nm": [80.0, 80.0, 0.0, 0.0],
            "steering": {"t_s": [0.0, 1.0, 2.0], "delta_rad": [0.0, 0.04, -0.02]},
            "road": [
                {"kind": "sine", "amplitude_mps": 1.0, "omega_radps": 20.0},
                {"kind": "sine", "amplitude_mps": 0.25, "omega_radps": 30.0},
                {"kind": "sine", "amplitude_mps": 0.3, "omega_radps": 25.0},
                {"kind": "zero"},
            ],
        },
        "faults": [{"component": "Ks2", "change": -0.1, "start_s": 0.5, "end_s": min(2.0, duration)}],
        "sensor_faults": [dict(f) for f in sensor_faults],
        "sensors": {"noise": "default"},
    }
    return scenario_from_table(table, "test")


SENSOR_FAULTS = [
    {"signal": "SpringForce_FL", "kind": "stuck", "onset_s": 0.733, "end_s": 1.9},
    {"signal": "MotorTorque_RR", "kind": "dropout", "onset_s": 0.4, "end_s": 1.2},  # SNA of a 13-bit signal
    {"signal": "BodyVz", "kind": "dropout", "onset_s": 1.5},  # SNA of a 16-bit signal
    {"signal": "BodyVx", "kind": "offset", "size": 80.0, "onset_s": 2.0},  # saturates at the DBC maximum
    {"signal": "BodyVy", "kind": "drift", "size": -0.3, "onset_s": 0.2},
]


def reference_frames(session: PlantSession) -> list[Frame]:
    """The emitted measurements encoded again by a fresh sensor model's reference encoder."""
    truth = session.truth()
    sc = session.scenario
    ref = SensorModel(DB, sc.sensors.sigmas(session.noise), sc.sensors.bias, session.seed)
    out = []
    for k, (t, row) in enumerate(zip(truth.t.tolist(), truth.measured.tolist(), strict=True)):
        assert t == session.time_of(k)
        out.extend(ref.frames(k, t, row))
    assert session.frames_sent == ref.frames_sent
    return out


def run(session: PlantSession, commands: dict[int, list[Frame]] | None = None) -> list[Frame]:
    out = []
    while not session.done:
        out.extend(session.advance())
        for frame in (commands or {}).get(session.k, []):
            session.handle_frame(frame)
    return out


@pytest.mark.parametrize("chunk", [20, 7, 1])
def test_the_packed_frames_are_the_cantools_and_e2e_encoding(chunk):
    session = PlantSession(scenario(sensor_faults=SENSOR_FAULTS), record_truth=True, chunk_samples=chunk)
    assert session.sensors.packer is not None  # the shipped DBC is packed by the compiled path
    got = run(session)
    ref = reference_frames(session)
    assert len(got) == len(ref) > 0
    assert got == ref  # timestamps, ids and bytes (E2E counters and CRCs) alike


def test_the_counters_stay_right_when_bench_commands_cut_chunks_short():
    fi = DB.get_message_by_name("HIL_FaultInject")
    sfi = DB.get_message_by_name("HIL_SensorFaultInject")
    p_fi, p_sfi = Protector(DB, fi), Protector(DB, sfi)
    signals = {str(v): k for k, v in sfi.get_signal_by_name("SFI_Signal").choices.items()}
    kinds = {str(v): k for k, v in sfi.get_signal_by_name("SFI_Kind").choices.items()}

    def fault(component: int, change: float, active: bool) -> Frame:
        return Frame(
            0.0, fi.frame_id, p_fi.encode({"FI_Component": component, "FI_Change": change, "FI_Active": int(active)})
        )

    def sensor_fault(signal: str, kind: str, size: float, active: bool) -> Frame:
        data = p_sfi.encode(
            {"SFI_Signal": signals[signal], "SFI_Kind": kinds[kind], "SFI_Size": size, "SFI_Active": int(active)}
        )
        return Frame(0.0, sfi.frame_id, data)

    commands = {
        37: [fault(3, 0.2, True)],
        61: [sensor_fault("WheelSpeedZ_RL", "stuck", 0.0, True), sensor_fault("BodyRoll", "dropout", 0.0, True)],
        62: [sensor_fault("BodyRoll", "dropout", 0.0, False)],
        203: [fault(0, 0.0, False), sensor_fault("None", "None", 0.0, False)],
    }
    session = PlantSession(scenario(duration=1.5), record_truth=True)
    got = run(session, commands)
    assert sum(e.applied for e in session.bench_events) == 2
    assert sum(e.applied for e in session.sensor_events) == 4
    assert got == reference_frames(session)


def test_the_cantools_path_is_kept_for_a_layout_the_packer_does_not_know(monkeypatch):
    sc = scenario(duration=1.0, sensor_faults=SENSOR_FAULTS[:2])
    fast = run(PlantSession(sc, chunk_samples=9))
    slow_session = PlantSession(sc, chunk_samples=9)
    slow_session.sensors.packer = None  # as for a DBC with big-endian or float sensor signals
    slow = run(slow_session)
    assert slow == fast
    msg = sensor_messages(DB)[0]
    big = msg.signals[2]
    monkeypatch.setattr(big, "byte_order", "big_endian")
    assert pack_layout([msg], [Protector(DB, msg).spec], [1], [[0]], [[big.name]]) is None
