"""The precomputed bit layouts (ecu_fdi/contract/codec.py) against cantools, the reference.

Every message of the DBC, Intel and Motorola signals, signed and unsigned, multiplexed or
not: random payloads decode to cantools' raw values, random raw values pack to cantools'
bytes, and the E2E protector's fast path gives the bytes of its cantools path. Seeded.
"""

from __future__ import annotations

import random
import zlib

import pytest
from cantools.database.errors import DecodeError

from ecu_fdi.contract.codec import Layout
from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import COUNTER_SIGNAL, CRC_SIGNAL, Protector, e2e_spec

DB = default_database()
MESSAGES = [m.name for m in DB.messages]


def _raw_range(sig) -> tuple[int, int]:
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _branches(message) -> list[tuple[int | None, list]]:
    """The signal sets cantools encodes, with the multiplexer's value: (None, all signals), or per
    multiplexer value the signals outside the multiplexing, the multiplexer and its branch."""
    if not message.is_multiplexed():
        return [(None, list(message.signals))]
    common = [s for s in message.signals if not s.multiplexer_ids]  # the multiplexer is one of them
    values = sorted({v for s in message.signals for v in (s.multiplexer_ids or ())})
    return [(v, common + [s for s in message.signals if s.multiplexer_ids and v in s.multiplexer_ids]) for v in values]


def _physical_values(signals, mux, rng) -> list[float]:
    """A random physical value of each signal (its range's ends or inside), the multiplexer's ``mux``."""
    values = []
    for s in signals:
        if s.is_multiplexer:
            values.append(float(mux))
            continue
        lo = s.minimum if s.minimum is not None else _raw_range(s)[0] * s.scale + s.offset
        hi = s.maximum if s.maximum is not None else _raw_range(s)[1] * s.scale + s.offset
        values.append(rng.choice([lo, hi, rng.uniform(lo, hi)]))
    return values


def test_every_message_of_the_dbc_has_a_layout():
    # no float signals in our DBC: every message takes the fast path
    assert all(Layout.of(m) is not None for m in DB.messages)
    assert any(s.byte_order == "big_endian" for m in DB.messages for s in m.signals)  # Motorola is covered


@pytest.mark.parametrize("name", MESSAGES)
def test_unpack_gives_cantools_raw_values(name):
    message = DB.get_message_by_name(name)
    layout = Layout.of(message)
    rng = random.Random(zlib.crc32(name.encode()))
    patterns = [bytes(message.length), b"\xff" * message.length]
    patterns += [bytes(rng.randrange(256) for _ in range(message.length)) for _ in range(300)]
    compared = 0
    for data in patterns:
        if message.is_multiplexed():
            # cantools decodes only the selected branch (and refuses an unknown multiplexer value)
            try:
                ref = message.decode(data, decode_choices=False, scaling=False)
            except DecodeError:
                continue
        else:
            ref = message.decode_simple(data, False, False)
        got = dict(zip(layout.names, layout.unpack(data), strict=True))
        assert {k: got[k] for k in ref} == ref, data.hex()
        compared += 1
    assert compared >= 100


@pytest.mark.parametrize("name", MESSAGES)
def test_pack_gives_cantools_bytes(name):
    message = DB.get_message_by_name(name)
    layout = Layout.of(message)
    rng = random.Random(1000 + (zlib.crc32(name.encode())))
    for mux, signals in _branches(message):
        for _ in range(200):
            raw = {}
            for s in signals:
                lo, hi = _raw_range(s)
                if s.is_multiplexer:
                    raw[s.name] = mux
                else:
                    raw[s.name] = rng.choice([lo, hi, rng.randint(lo, hi)])
            ref = message.encode(raw, scaling=False, padding=False, strict=False)
            assert layout.pack(raw) == ref, raw


def test_pack_refuses_what_does_not_fit():
    layout = Layout.of(DB.get_message_by_name("CORNER_FL"))
    with pytest.raises(ValueError, match="does not fit"):
        layout.pack({"SpringForce_FL": 1 << 15})
    with pytest.raises(ValueError, match="no signal"):
        layout.pack({"NoSuchSignal": 1})


@pytest.mark.parametrize("name", [m.name for m in DB.messages if e2e_spec(DB, m) is not None])
def test_protector_fast_path_is_the_cantools_path(name):
    """encode(strict=False) (layout) and the cantools path give the same protected bytes, counter after counter."""
    message = DB.get_message_by_name(name)
    fast, ref = Protector(DB, message), Protector(DB, message)
    rng = random.Random(77 + (zlib.crc32(name.encode())))
    for mux, signals in _branches(message):
        signals = [s for s in signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        for _ in range(100):
            phys = dict(zip((s.name for s in signals), _physical_values(signals, mux, rng), strict=True))
            # the reference: cantools' encode of the same values (strict=False), counter and CRC by the protector
            payload = {**phys, CRC_SIGNAL: 0, COUNTER_SIGNAL: ref.counter}
            data = bytearray(message.encode(payload, scaling=True, padding=False, strict=False))
            data[0] = ref.spec.crc(data)
            ref.counter = (ref.counter + 1) % 16
            assert fast.encode(phys, strict=False) == bytes(data), phys


@pytest.mark.parametrize("name", [m.name for m in DB.messages if e2e_spec(DB, m) is not None])
def test_protector_packer_is_its_encode(name):
    """The generated packer of each signal set gives encode(strict=False)'s bytes, counter after counter."""
    message = DB.get_message_by_name(name)
    packed, ref = Protector(DB, message), Protector(DB, message)
    rng = random.Random(88 + (zlib.crc32(name.encode())))
    for mux, signals in _branches(message):
        signals = [s for s in signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        names = tuple(s.name for s in signals)
        for _ in range(100):
            values = _physical_values(signals, mux, rng)
            got = packed.packer(names, tuple(values))(*values)
            assert got == ref.encode(dict(zip(names, values, strict=True)), strict=False), values
        assert packed.counter == ref.counter


def test_protector_packer_refuses_what_encode_refuses():
    p = Protector(DB, "CORNER_FL")
    with pytest.raises(KeyError):
        p.packer(("SpringForce_FL",), (1.0,))  # WheelSpeedZ_FL missing: cantools' error
    with pytest.raises(ValueError, match="no signal"):
        p.packer(("SpringForce_FL", "WheelSpeedZ_FL", "Bogus"), (1.0, 0.0, 1.0))
    pack = p.packer(("SpringForce_FL", "WheelSpeedZ_FL"), (1.0, 0.0))
    with pytest.raises(ValueError, match="does not fit"):
        pack(1e9, 0.0)


def test_protector_fast_path_refuses_a_missing_or_unknown_signal():
    p = Protector(DB, "CORNER_FL")
    with pytest.raises(KeyError):
        p.encode({"SpringForce_FL": 1.0}, strict=False)  # WheelSpeedZ_FL missing: cantools' error
    with pytest.raises(ValueError, match="no signal"):
        p.encode({"SpringForce_FL": 1.0, "WheelSpeedZ_FL": 0.0, "Bogus": 1.0}, strict=False)
