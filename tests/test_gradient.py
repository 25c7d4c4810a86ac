"""Gradient plausibility in the receive path: data corrupted past the CRC cannot fake a fault.

CRC-8 SAE J1850 detects every 1- and 2-bit error of our frames but lets about 1 in 200
3-bit errors through (``make fuzz`` found one): a CORNER_FR frame with a valid CRC and
counter and its spring force off by 1024 N confirmed a false Ks2 DTC within 0.1 s. A
signal cannot move faster than physics allows between two frames of its message
(``[rx.max_rate]`` of the calibration, plus a noise band); a frame that does is rejected
like an out-of-range one and counted as ``gradient``.
"""

import dataclasses
from dataclasses import replace

import pytest

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import e2e_spec
from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.core.calibration import RxConfig, load_calibration
from ecu_fdi.core.ecu import Ecu, FrameTicker
from ecu_fdi.shell.verdict import DtcMonitor
from plant_sim.runner import PlantSession

DB = default_database()
MSG = DB.get_message_by_name("CORNER_FR")
SPEC = e2e_spec(DB, MSG)


@pytest.fixture(scope="module")
def healthy():
    s = PlantSession("scenarios/nominal.toml")
    frames = []
    while not s.done and s.t < 14.0:
        frames.extend(s.advance())
    return frames


def _with_force_offset(f, raw_offset: int):
    sig = MSG.decode(f.data, decode_choices=False, scaling=False)
    sig["SpringForce_FR"] += raw_offset
    data = bytearray(MSG.encode(sig, scaling=False, padding=False, strict=False))
    data[0] = SPEC.crc(data)  # the corruption the CRC does not see
    return replace(f, data=bytes(data))


def _run(frames, cal=None, at=12.4, raw_offset=-2048):
    ecu = Ecu(cal, DB)
    ticker, mon = FrameTicker(ecu), DtcMonitor(DB)
    for f in frames:
        if f.arbitration_id == MSG.frame_id and abs(f.timestamp - at) < 1e-9:
            f = _with_force_offset(f, raw_offset)
        for out in ticker.feed(f):
            for x in out.frames:
                mon.on_frame(x)
    return mon.detections(), ecu.receiver.report()["rejected"]


def test_one_corrupt_spring_force_sample_past_the_crc_is_rejected_and_raises_no_dtc(healthy):
    detections, rejected = _run(healthy)
    assert detections == [] and rejected["gradient"] == 1
    assert MSG.get_signal_by_name("SpringForce_FR").scale * 2048 == 1024.0  # N: the fuzzer's case


def test_without_the_gradient_check_the_same_sample_confirms_a_false_ks2(healthy):
    cal = load_calibration()
    off = dataclasses.replace(cal, rx=dataclasses.replace(cal.rx, max_rate={}))
    detections, rejected = _run(healthy, off)
    assert [d["dtc"] for d in detections] == ["C1A11-92"] and rejected["gradient"] == 0


def test_a_healthy_drive_loses_no_frame_to_the_gradient_check(healthy):
    detections, rejected = _run(healthy, raw_offset=0)
    assert detections == [] and rejected["gradient"] == 0


def test_the_check_uses_the_time_since_the_last_accepted_frame():
    # after a silence the reference is dropped (timeout): a big step is then accepted
    from ecu_fdi.core.rx import Receiver

    cal = load_calibration()
    rx = Receiver(DB, cal.rx, sensor_sigma=cal.sensors.sigma)
    s = PlantSession("scenarios/nominal.toml")
    frames = []
    while not s.done and s.t < 1.0:
        frames.extend(f for f in s.advance() if f.arbitration_id == MSG.frame_id)
    for f in frames[:50]:
        rx.on_frame(f)
    rx.tick_input(frames[49].timestamp + 0.001)
    jump = _with_force_offset(replace(frames[50], timestamp=frames[49].timestamp + 0.5), 4000)
    rx.tick_input(jump.timestamp - 0.001)  # the message times out: no reference
    rx.on_frame(jump)
    assert rx.report()["rejected"]["gradient"] == 0 and rx.counts["received"] == 51


def test_a_negative_max_rate_is_a_calibration_error():
    with pytest.raises(ConfigError, match="max_rate.SpringForce"):
        RxConfig(max_rate={"SpringForce": -1.0}).validate("rx")
