"""The diagnostic server (ecu_fdi/core/dcm.py) byte for byte, against docs/uds.md.

The ECU under test has diagnosed a real fault: the stored input trace of a damper fault
(Bs2, ``tests/golden/inputs/bs2.log.gz``) replayed through the fixed-step core, so its
Dem holds a confirmed C1A21-92 with snapshots. Requests go straight to
:meth:`Dcm.handle`; the transports are tested in ``test_uds_conformance.py``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import random
import struct

import pytest
from replayed import replay_input

from ecu_fdi import __version__
from ecu_fdi.contract.uds import (
    CONFIRMED_DTC,
    DID_BY_NUMBER,
    EXTENDED_RECORDS,
    SNAPSHOT_DIDS,
    STATUS_AFTER_CLEAR,
    TEST_FAILED,
    security_key,
)
from ecu_fdi.core.dcm import BASELINE_BLOCK, DEM_BLOCK, EVIDENCE_BLOCK, SETTINGS_BLOCK, Dcm, Identity
from ecu_fdi.core.dtc import component_dtc

BS2 = component_dtc("Bs2").dtc


@pytest.fixture(scope="module")
def faulty():
    ecu, last = replay_input("bs2.log.gz")
    return ecu, last


@pytest.fixture
def server(faulty):
    ecu, last = copy.deepcopy(faulty)
    rng = random.Random(7)
    dcm = Dcm(ecu, Identity(serial="TEST-SERIAL-0001"), seed=lambda: rng.randbytes(4))
    dcm.after_tick(last)
    return dcm


def ask(dcm: Dcm, hexstr: str, functional: bool = False, t: float = 100.0):
    return dcm.handle(bytes.fromhex(hexstr.replace(" ", "")), functional, t)


def answer(dcm: Dcm, hexstr: str, **kw) -> str:
    a = ask(dcm, hexstr, **kw)
    return "" if a.response is None else a.response.hex(" ").upper()


def unlock(dcm: Dcm, t: float = 100.0) -> None:
    assert answer(dcm, "10 03", t=t).startswith("50 03")
    seed = ask(dcm, "27 01", t=t).response[2:]
    assert answer(dcm, "27 02" + security_key(seed).hex(), t=t) == "67 02"


# -- the fault the ECU saw ----------------------------------------------------------------------


def test_the_replayed_fault_is_confirmed(faulty):
    dem = faulty[0].core.diagnostics.dem
    assert dem.status(BS2) & CONFIRMED_DTC
    assert dem.snapshots[dem.slot(BS2)], "a confirmed DTC has its first-failure snapshot"


# -- sessions, timing, tester present ---------------------------------------------------------


def test_session_control_announces_p2_and_p2_star(server):
    assert answer(server, "10 03") == "50 03 00 32 01 F4"  # P2 50 ms, P2* 500 x 10 ms
    assert answer(server, "22 F1 86") == "62 F1 86 03"
    assert answer(server, "10 01") == "50 01 00 32 01 F4"
    assert ask(server, "10 83").suppress


def test_extended_session_times_out_after_s3(server):
    answer(server, "10 03", t=10.0)
    server.after_tick(dataclasses.replace(server.last, t=14.9))
    assert server.session == 0x03
    server.after_tick(dataclasses.replace(server.last, t=15.2))
    assert server.session == 0x01, "S3 = 5 s without a request: back to the default session"


def test_tester_present_and_its_suppress_bit(server):
    assert answer(server, "3E 00") == "7E 00"
    a = ask(server, "3E 80")
    assert a.suppress and a.response == b"\x7e\x00"
    assert answer(server, "3E 00 00") == "7F 3E 13"
    assert answer(server, "3E 01") == "7F 3E 12"


# -- the NRC order -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "request_hex, nrc",
    [
        ("83", 0x11),  # a SID not offered at all
        ("27 01", 0x7F),  # SecurityAccess in the default session
        ("31 01 02 01", 0x7F),  # RoutineControl in the default session
        ("85 02", 0x7F),
        ("2E FD 20 00", 0x7F),  # the session comes before the length and the security
        ("10", 0x13),  # no subfunction byte
        ("10 02", 0x12),  # programming session: not offered
        ("10 01 00", 0x13),
        ("11 03", 0x12),
        ("14 FF FF", 0x13),
        ("14 12 34 56", 0x31),
        ("19", 0x13),
        ("19 03 FF", 0x12),
        ("19 82 FF", 0x12),  # 0x19 has no suppress bit: 0x82 is another subfunction
        ("19 02", 0x13),
        ("19 04 12 34 56 01", 0x31),
        ("19 04 5A 21 92 03", 0x31),
        ("19 06 5A 21 92 07", 0x31),
        ("22", 0x13),
        ("22 F1", 0x13),
        ("22 12 34", 0x31),
        ("22 F1 95 12 34", 0x31),  # one DID not offered fails the whole read
        ("22" + " F1 95" * 9, 0x13),  # more than 8 DIDs
    ],
)
def test_nrc_in_the_default_session(server, request_hex, nrc):
    assert answer(server, request_hex) == f"7F {request_hex[:2]} {nrc:02X}"


@pytest.mark.parametrize(
    "request_hex, nrc",
    [
        ("2E FD 20" + "00 C8" * 8, 0x33),  # security before the DID's own checks
        ("27 02 00 00 00 00", 0x24),  # a key without a seed
        ("27 01 00", 0x13),
        ("27 03", 0x12),
        ("31 01", 0x13),
        ("31 01 12 34", 0x31),
        ("31 02 02 02", 0x12),  # clearLearnedBaseline has no stop
        ("31 01 02 01", 0x33),  # learning start needs security
        ("31 01 02 02", 0x33),
        ("31 02 02 01", 0x33),
        ("31 03 02 01", 0x24),  # results before any learning
        ("31 01 02 03 00", 0x13),
        ("85 01 FF FF", 0x13),
        ("85 01 00 00 01", 0x31),
        ("85 03", 0x12),
    ],
)
def test_nrc_in_the_extended_session(server, request_hex, nrc):
    assert answer(server, "10 03").startswith("50 03")
    assert answer(server, request_hex) == f"7F {request_hex[:2]} {nrc:02X}"


@pytest.mark.parametrize(
    "request_hex, nrc",
    [
        ("2E FD 20 00", 0x13),
        ("2E F1 95" + "20" * 16, 0x31),  # not writable
        ("2E 12 34 00", 0x31),
        ("2E FD 20" + "00 C8" * 7, 0x13),
        ("2E FD 20" + "00 01" * 8, 0x31),  # 0.01 %: below the tolerance's range
        ("31 02 02 01", 0x24),  # stop without a learning
        ("31 01 02 01 00", 0x13),
    ],
)
def test_nrc_when_unlocked(server, request_hex, nrc):
    unlock(server)
    assert answer(server, request_hex) == f"7F {request_hex[:2]} {nrc:02X}"


def test_functional_requests_suppress_the_nrcs_the_standard_says(server):
    for req in ("83", "10 02", "22 12 34", "27 01"):  # 0x11, 0x12, 0x31, 0x7F
        assert ask(server, req, functional=True).response is None, req
    assert answer(server, "10", functional=True) == "7F 10 13"  # not among the suppressed
    assert answer(server, "3E 00", functional=True) == "7E 00"


# -- security access -----------------------------------------------------------------------------


def test_security_attempts_and_delay(server):
    answer(server, "10 03", t=1.0)
    for i, nrc in enumerate(("35", "35", "36")):
        seed = ask(server, "27 01", t=1.0 + i).response[2:]
        assert seed != b"\0\0\0\0"
        wrong = bytes(b ^ 0xFF for b in security_key(seed))
        assert answer(server, "27 02" + wrong.hex(), t=1.0 + i) == f"7F 27 {nrc}"
    assert answer(server, "27 01", t=5.0) == "7F 27 37"  # within the 10 s delay
    seed = ask(server, "27 01", t=13.5).response[2:]
    assert answer(server, "27 02" + security_key(seed).hex(), t=13.5) == "67 02"
    assert answer(server, "27 01", t=13.6) == "67 01 00 00 00 00"  # unlocked: the zero seed
    answer(server, "10 03", t=14.0)
    assert not server.unlocked, "a new session locks again"


def test_the_documented_key():
    # docs/uds.md: k = (rotl32(s ^ 0x46444931, 11) + 0x0D1A6E5B) mod 2^32
    s = 0x11223344 ^ 0x46444931
    k = ((((s << 11) | (s >> 21)) & 0xFFFFFFFF) + 0x0D1A6E5B) & 0xFFFFFFFF
    assert security_key(bytes.fromhex("11223344")) == k.to_bytes(4, "big")


# -- ReadDTCInformation --------------------------------------------------------------------------


def test_read_dtcs_by_mask_and_count(server):
    dem = server.dem
    confirmed = [d.dtc for i, d in enumerate(dem.table) if dem.status_bytes[i] & CONFIRMED_DTC]
    assert BS2 in confirmed
    r = ask(server, "19 02 08").response
    assert r[:3] == b"\x59\x02\xff" and (len(r) - 3) % 4 == 0
    got = [int.from_bytes(r[i : i + 3], "big") for i in range(3, len(r), 4)]
    assert got == confirmed
    n = ask(server, "19 01 08").response
    assert n[:4] == b"\x59\x01\xff\x01" and struct.unpack(">H", n[4:])[0] == len(confirmed)
    every = ask(server, "19 0A").response
    assert (len(every) - 3) // 4 == dem.n


def test_snapshot_records_of_the_fault(server):
    r = ask(server, "19 04 5A 21 92 FF").response
    assert r[:5] == bytes.fromhex("59 04 5A 21 92") and r[5] & CONFIRMED_DTC
    pos, records = 6, {}
    while pos < len(r):
        rec, n = r[pos], r[pos + 1]
        pos += 2
        assert n == len(SNAPSHOT_DIDS)
        values = {}
        for d in SNAPSHOT_DIDS:
            assert int.from_bytes(r[pos : pos + 2], "big") == d.did
            values[d.name] = d.decode(r[pos + 2 : pos + 2 + d.length])
            pos += 2 + d.length
        records[rec] = values
    assert set(records) == {1, 2}
    first = records[1]
    assert first["snapshotResidual"]["residual"] in (5, 6)  # Bs2's signature: Res5 and Res6
    assert math.isfinite(first["snapshotResidual"]["threshold"]) and first["snapshotResidual"]["threshold"] > 0
    assert first["snapshotTime"]["t"] > 0
    assert 0 < first["snapshotMass"]["mass"] < 5000


def test_extended_data_records(server):
    r = ask(server, "19 06 5A 21 92 FF").response
    assert r[:5] == bytes.fromhex("59 06 5A 21 92")
    body = r[6:]
    assert [body[i] for i in range(0, len(body), 2)] == list(EXTENDED_RECORDS)
    data = {body[i]: body[i + 1] for i in range(0, len(body), 2)}
    assert data[0x01] >= 1  # occurrence counter
    assert data[0x04] == 0  # failed in this cycle
    assert data[0x05] >= 1  # failed cycles towards confirmation
    assert answer(server, "19 06 5A 21 92 01") == f"59 06 5A 21 92 {r[5]:02X} 01 {data[1]:02X}"


# -- Clear --------------------------------------------------------------------------------------


def test_clear_all_is_durable_first_and_resets_to_0x50(server):
    a = ask(server, "14 FF FF FF")
    assert a.response == b"\x54"
    # the DTC memory, and the sequential tests' evidence erased (a repaired part starts afresh)
    assert [w.block for w in a.writes] == [DEM_BLOCK, EVIDENCE_BLOCK] and a.writes[1].record is None
    dem = server.dem
    assert all(int(s) == STATUS_AFTER_CLEAR for s in dem.status_bytes)
    assert answer(server, "19 02 08") == "59 02 FF"
    assert answer(server, "19 04 5A 21 92 FF") == "59 04 5A 21 92 50"  # no snapshots left
    restored_record = a.writes[0].record
    assert restored_record == dem.to_record()


def test_clear_one_dtc(server):
    dem = server.dem
    before = {d.dtc: int(dem.status_bytes[i]) for i, d in enumerate(dem.table)}
    assert answer(server, "14 5A 21 92") == "54"
    assert dem.status(BS2) == STATUS_AFTER_CLEAR
    others = {d.dtc: int(dem.status_bytes[i]) for i, d in enumerate(dem.table) if d.dtc != BS2}
    assert others == {k: v for k, v in before.items() if k != BS2}


# -- ReadDataByIdentifier / WriteDataByIdentifier -----------------------------------------------------


def test_read_identification_dids(server):
    r = ask(server, "22 F1 95 F1 8C").response
    assert r[:3] == b"\x62\xf1\x95"
    assert r[3:19].decode().rstrip() == __version__
    assert r[19:21] == b"\xf1\x8c" and r[21:37].decode().rstrip() == "TEST-SERIAL-0001"


@pytest.mark.parametrize("did", sorted(DID_BY_NUMBER))
def test_every_did_has_its_documented_length(server, did):
    r = ask(server, f"22 {did:04X}").response
    assert r[:3] == b"\x62" + did.to_bytes(2, "big")
    assert len(r) - 3 == DID_BY_NUMBER[did].length
    DID_BY_NUMBER[did].decode(r[3:])


def test_residual_statistics_and_baseline(server):
    stats = DID_BY_NUMBER[0xFD10].decode(ask(server, "22 FD 10").response[3:])
    out = server.last
    assert stats["Res5_value"] == pytest.approx(float(out.residuals[4]), rel=1e-6)
    assert stats["Res5_threshold"] == pytest.approx(float(out.thresholds[4]), rel=1e-6)
    base = DID_BY_NUMBER[0xFD01].decode(ask(server, "22 FD 01").response[3:])
    v = server.core.control.cal.vehicle
    assert base["source"] == 0
    assert base["Ks1"] == pytest.approx(v.Ks[0], abs=0.01) and base["Bs2"] == pytest.approx(v.Bs[1], abs=0.01)


def test_write_the_operator_tolerance(server):
    unlock(server)
    a = ask(server, "2E FD 20" + "01 F4" * 8)  # 5.00 %
    assert a.response == b"\x6e\xfd\x20"
    assert a.writes[0].block == SETTINGS_BLOCK and a.writes[0].record == {"theta_min": [0.05] * 8}
    assert answer(server, "22 FD 20") == "62 FD 20" + " 01 F4" * 8


# -- RoutineControl, ControlDTCSetting, ECUReset ---------------------------------------------------------


def test_learning_routine(server):
    unlock(server)
    assert answer(server, "31 01 02 01") == "71 01 02 01 01"
    assert server.core.learner is not None
    assert answer(server, "31 01 02 01") == "7F 31 22"  # already learning
    assert answer(server, "31 03 02 01").startswith("71 03 02 01 01")  # LEARNING
    a = ask(server, "31 02 02 01")
    assert a.response[:4] == bytes.fromhex("71 02 02 01")
    assert a.response[4] == 3  # INSUFFICIENT: no driving since the start
    assert a.writes == ()  # nothing adopted, nothing to store


def test_clear_baseline_routine_erases_durably(server):
    unlock(server)
    a = ask(server, "31 01 02 02")
    assert a.response == bytes.fromhex("71 01 02 02 00")
    assert [(w.block, w.record) for w in a.writes] == [(BASELINE_BLOCK, None)]


def test_operation_cycle_routine_ages(server):
    answer(server, "10 03")
    dem = server.dem
    slot = dem.slot(BS2)
    a = ask(server, "31 01 02 03")
    assert a.response == bytes.fromhex("71 01 02 03 00") and a.writes[0].block == DEM_BLOCK
    assert not dem.status_bytes[slot] & TEST_FAILED  # a new cycle: this cycle's bits restart
    assert dem.status_bytes[slot] & CONFIRMED_DTC


def test_dtc_setting_off_freezes_the_memory(server):
    answer(server, "10 03")
    assert answer(server, "85 02 FF FF FF") == "C5 02"
    assert not server.dem.recording
    answer(server, "10 01")
    assert server.dem.recording, "leaving the extended session turns DTC setting back on"


def test_reset_answers_then_asks_for_a_restart(server):
    a = ask(server, "11 01")
    assert a.response == b"\x51\x01" and a.reset


def test_identified_changes_carry_the_dtcs_estimates(server):
    got = DID_BY_NUMBER[0xFD11].decode(ask(server, "22 FD 11").response[3:])
    dem = server.dem
    bs2 = float(dem.est[dem.slot(BS2)])
    assert got["Bs2"] == pytest.approx(bs2, abs=1e-4) and 0.0 < got["Bs2"] < 0.1  # +5 % injected
    assert all(v is None for k, v in got.items() if k != "Bs2"), got  # never failed: n/a
    answer(server, "14 FF FF FF")
    assert all(v is None for v in DID_BY_NUMBER[0xFD11].decode(ask(server, "22 FD 11").response[3:]).values())
