"""E2E protection: CRC-8 SAE J1850 against its published check value and an independent implementation."""

import random

import pytest
from crccheck.crc import Crc8SaeJ1850

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import E2EStatus, Protector, check, counter_of, crc8_sae_j1850, e2e_spec
from ecu_fdi.contract.errors import ContractError


def test_crc_check_value():
    # The catalogue check value of CRC-8/SAE-J1850 over "123456789".
    assert crc8_sae_j1850(b"123456789") == 0x4B


def test_crc_matches_crccheck_on_random_data():
    rng = random.Random(1234)
    for _ in range(500):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12)))
        assert crc8_sae_j1850(data) == Crc8SaeJ1850.calc(data)


def test_protected_frame_crc_covers_data_id_and_payload():
    db = default_database()
    p = Protector(db, "CORNER_FL")
    data = p.encode({"SpringForce_FL": 3800.0, "WheelSpeedZ_FL": -0.25})
    did = p.spec.data_id
    assert data[0] == Crc8SaeJ1850.calc(bytes([did & 0xFF, did >> 8]) + data[1:])
    decoded = p.message.decode(data)
    assert decoded["SpringForce_FL"] == 3800.0 and decoded["WheelSpeedZ_FL"] == pytest.approx(-0.25)


def test_counter_wraps_and_check_classifies_deltas():
    db = default_database()
    p = Protector(db, "BMU_Rate")
    frames = [p.encode({"BodyRateX": 0.0, "BodyRateY": 0.0, "BodyRateZ": 0.0}) for _ in range(20)]
    assert [counter_of(f) for f in frames] == [i % 16 for i in range(20)]
    spec = p.spec
    assert check(spec, frames[5], counter_of(frames[4])) is E2EStatus.OK
    assert check(spec, frames[5], counter_of(frames[5])) is E2EStatus.REPEATED
    assert check(spec, frames[7], counter_of(frames[4])) is E2EStatus.OK_SOME_LOST  # delta 3 = max
    assert check(spec, frames[8], counter_of(frames[4])) is E2EStatus.WRONG_SEQUENCE
    assert check(spec, frames[17], counter_of(frames[15])) is E2EStatus.OK_SOME_LOST  # across the wrap
    corrupted = bytearray(frames[5])
    corrupted[3] ^= 0x10
    assert check(spec, bytes(corrupted), counter_of(frames[4])) is E2EStatus.ERROR


def test_data_id_distinguishes_messages_with_equal_payloads():
    db = default_database()
    a, b = e2e_spec(db, db.get_message_by_name("CORNER_FL")), e2e_spec(db, db.get_message_by_name("CORNER_FR"))
    payload = bytearray(8)
    assert a.crc(payload) != b.crc(payload)


def test_layout_violation_is_a_contract_error(tmp_path):
    import cantools

    text = (
        'VERSION ""\nBU_: A\nBO_ 16 M: 8 A\n SG_ E2E_CRC : 8|8@1+ (1,0) [0|255] "" A\n'
        ' SG_ E2E_Counter : 0|4@1+ (1,0) [0|15] "" A\n'
        'BA_DEF_ BO_ "E2E_DataID" INT 0 65535;\nBA_DEF_DEF_ "E2E_DataID" 0;\nBA_ "E2E_DataID" BO_ 16 7;\n'
    )
    path = tmp_path / "x.dbc"
    path.write_text(text)
    db = cantools.database.load_file(str(path))
    with pytest.raises(ContractError, match="expected E2E_CRC at 0\\|8"):
        e2e_spec(db, db.get_message_by_name("M"))
