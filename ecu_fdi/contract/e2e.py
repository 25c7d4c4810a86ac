"""AUTOSAR-style end-to-end protection of our frames: CRC-8 SAE J1850 and alive counter.

The layout is part of the bus contract and is checked against the DBC when a message
spec is built (:func:`e2e_spec`), so code never assumes it silently:

* byte 0 is ``E2E_CRC``: CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not
  reflected; check("123456789") = 0x4B) over the message's 16-bit data id, low byte
  first, followed by bytes 1..DLC-1;
* the low nibble of byte 1 is ``E2E_Counter``, +1 mod 16 per transmission;
* ``E2E_DataID`` (message attribute, nonzero) and ``E2E_MaxDeltaCounter`` come from the
  DBC.

Sender side: :class:`Protector` fills counter and CRC. Receiver side: :func:`check`
classifies one frame the way AUTOSAR's E2E_P01Check does (OK, REPEATED, OKSOMELOST,
WRONGSEQUENCE, ERROR); the state machine over those statuses lives with the receive
path.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

from cantools.database.can import Database, Message

from ecu_fdi.contract.codec import Layout
from ecu_fdi.contract.dbc import message_attribute
from ecu_fdi.contract.errors import ContractError

CRC_SIGNAL = "E2E_CRC"
COUNTER_SIGNAL = "E2E_Counter"
COUNTER_MODULO = 16


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850_TABLE = _make_table(0x1D)


def crc8_sae_j1850(data: bytes | bytearray | memoryview, crc: int = 0xFF, final: bool = True) -> int:
    """CRC-8 SAE J1850 of ``data`` (poly 0x1D, init 0xFF, xorout 0xFF).

    ``crc`` continues a running CRC: pass the non-finalised value of an earlier call made
    with ``final=False``.
    """
    table = _J1850_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF if final else crc


class E2EStatus(enum.Enum):
    """Result of checking one received frame (AUTOSAR E2E profile 1 naming)."""

    OK = "ok"
    REPEATED = "repeated"  # counter delta 0
    OK_SOME_LOST = "ok_some_lost"  # delta 2..max_delta
    WRONG_SEQUENCE = "wrong_sequence"  # delta > max_delta
    ERROR = "error"  # CRC mismatch


@dataclass(frozen=True, slots=True)
class E2ESpec:
    """E2E parameters of one message, read from the DBC."""

    name: str
    frame_id: int
    length: int
    data_id: int
    max_delta_counter: int
    #: running CRC over the two data-id bytes, not finalised; saves work per frame
    crc_seed: int

    def crc(self, data: bytes | bytearray) -> int:
        """The CRC that byte 0 of ``data`` must hold."""
        return crc8_sae_j1850(memoryview(data)[1:], self.crc_seed)


def e2e_spec(db: Database, message: Message) -> E2ESpec | None:
    """Build the E2E spec of ``message``, or None if it has no ``E2E_DataID``.

    Raises :class:`ContractError` if the message is protected but its CRC and counter
    signals are not where this module puts them.
    """
    data_id = message_attribute(db, message, "E2E_DataID")
    if not data_id:
        return None
    where = f"DBC message {message.name} (0x{message.frame_id:X})"
    try:
        crc_sig = message.get_signal_by_name(CRC_SIGNAL)
        cnt_sig = message.get_signal_by_name(COUNTER_SIGNAL)
    except KeyError as exc:
        raise ContractError(f"{where}: E2E_DataID is set, but signal {exc} is missing") from None
    if (crc_sig.start, crc_sig.length, crc_sig.byte_order) != (0, 8, "little_endian"):
        raise ContractError(f"{where}: expected {CRC_SIGNAL} at 0|8@1+, got {crc_sig.start}|{crc_sig.length}")
    if (cnt_sig.start, cnt_sig.length, cnt_sig.byte_order) != (8, 4, "little_endian"):
        raise ContractError(f"{where}: expected {COUNTER_SIGNAL} at 8|4@1+, got {cnt_sig.start}|{cnt_sig.length}")
    max_delta = int(message_attribute(db, message, "E2E_MaxDeltaCounter") or 1)
    seed = crc8_sae_j1850(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)), final=False)
    return E2ESpec(message.name, message.frame_id, message.length, int(data_id), max_delta, seed)


def counter_of(data: bytes | bytearray) -> int:
    """The alive counter carried in ``data``."""
    return data[1] & 0x0F


def check(spec: E2ESpec, data: bytes | bytearray, last_counter: int | None) -> E2EStatus:
    """Classify one received frame (length must have been checked by the caller)."""
    if data[0] != spec.crc(data):
        return E2EStatus.ERROR
    if last_counter is None:
        return E2EStatus.OK
    delta = (counter_of(data) - last_counter) % COUNTER_MODULO
    if delta == 0:
        return E2EStatus.REPEATED
    if delta == 1:
        return E2EStatus.OK
    if delta <= spec.max_delta_counter:
        return E2EStatus.OK_SOME_LOST
    return E2EStatus.WRONG_SEQUENCE


class Protector:
    """Sender side of one message: encodes, stamps the alive counter and the CRC."""

    __slots__ = ("message", "spec", "counter", "_layout", "_to_raw", "_checked", "_packers")

    def __init__(self, db: Database, message: Message | str) -> None:
        self.message = db.get_message_by_name(message) if isinstance(message, str) else message
        spec = e2e_spec(db, self.message)
        if spec is None:
            raise ContractError(f"DBC message {self.message.name}: no E2E_DataID, cannot protect it")
        self.spec = spec
        self.counter = 0
        # the non-strict path packs through the message's precomputed layout, with cantools'
        # own physical-to-raw conversion per signal: the same bytes (tests/test_codec.py)
        self._layout = Layout.of(self.message)
        self._to_raw = {s.name: s.conversion.numeric_scaled_to_raw for s in self.message.signals}
        self._checked: set[tuple[str, ...]] = set()  # signal sets cantools has accepted once
        self._packers: dict[tuple[str, ...], Callable[..., bytes]] = {}

    def encode(self, signals: dict[str, float], strict: bool = True) -> bytes:
        """Encode ``signals`` (physical values, without counter and CRC) into a protected payload.

        With ``strict`` (the default), raises cantools' EncodeError if a value is outside
        its DBC range. Senders that saturate values to the DBC ranges themselves pass
        ``strict=False``: no range checks, and the payload is packed through the message's
        :class:`~ecu_fdi.contract.codec.Layout` (the same bytes, several times cheaper). There
        ``signals`` names exactly the signals cantools would encode (of a multiplexed message
        the multiplexer and its branch's signals); a missing one raises cantools' error the
        first time a set of names is seen, an unknown one ValueError.
        """
        layout = self._layout
        if strict or layout is None:
            payload = dict(signals)
            payload[CRC_SIGNAL] = 0
            payload[COUNTER_SIGNAL] = self.counter
            data = bytearray(self.message.encode(payload, scaling=True, padding=False, strict=strict))
        else:
            names = tuple(signals)
            if names not in self._checked:  # a missing signal raises here, as cantools raises it
                payload = {**signals, CRC_SIGNAL: 0, COUNTER_SIGNAL: 0}
                self.message.encode(payload, scaling=True, padding=False, strict=False)
                self._checked.add(names)
            to_raw = self._to_raw
            try:
                raw = {name: to_raw[name](value) for name, value in signals.items()}
            except KeyError as exc:
                raise ValueError(f"DBC message {self.message.name}: no signal {exc}") from None
            raw[COUNTER_SIGNAL] = self.counter  # the CRC's bits stay 0 until it is computed
            data = bytearray(layout.pack(raw))
        data[0] = self.spec.crc(data)
        self.counter = (self.counter + 1) % COUNTER_MODULO
        return bytes(data)

    def packer(self, names: tuple[str, ...], values: tuple) -> Callable[..., bytes]:
        """``pack(*values)``: ``encode(dict(zip(names, values)), strict=False)``, generated once per
        signal set: one function of the values in ``names`` order, without the dicts.

        The same bytes as :meth:`encode` (``tests/test_codec.py``): each value through cantools'
        own physical-to-raw conversion, the raw range check of :meth:`Layout.pack
        <ecu_fdi.contract.codec.Layout.pack>`, the message's bit positions, the alive counter
        and the CRC. The first time a set is seen cantools encodes ``values`` (the first frame's),
        as :meth:`encode` does: a missing signal raises its error there. Needs a layout (no
        float signal)."""
        fn = self._packers.get(names)
        if fn is not None:
            return fn
        layout = self._layout
        if layout is None:
            raise ValueError(f"DBC message {self.message.name}: a float signal, no packer (use encode)")
        if names not in self._checked:  # a missing signal raises here, as cantools raises it
            payload = {**dict(zip(names, values, strict=True)), CRC_SIGNAL: 0, COUNTER_SIGNAL: 0}
            self.message.encode(payload, scaling=True, padding=False, strict=False)
            self._checked.add(names)
        ns: dict[str, object] = {"table": _J1850_TABLE, "seed": self.spec.crc_seed, "p": self, "M": COUNTER_MODULO}
        args = [f"v{k}" for k in range(len(names))]
        body = []
        w_terms, b_terms = [], []
        for k, name in enumerate([*names, COUNTER_SIGNAL]):
            try:
                big, shift, mask, _sign, lo, hi = layout.field(name)
            except KeyError:
                raise ValueError(f"DBC message {self.message.name}: no signal {name!r}") from None
            if name == COUNTER_SIGNAL:
                body.append("    r_c = p.counter")
                var = "r_c"
            else:
                ns[f"c{k}"] = self._to_raw[name]
                var = f"r{k}"
                body.append(f"    {var} = c{k}(v{k})")
                body.append(f"    if not {lo} <= {var} <= {hi}:")
                body.append(
                    f"        raise ValueError(f'DBC message {self.message.name}: {name} = {{{var}}} does not fit "
                    f"its bits ({lo}..{hi})')"
                )
            (b_terms if big else w_terms).append(f"(({var} & {mask}) << {shift})")
        n = layout.length
        body.append(f"    w = {' | '.join(w_terms) or '0'}")
        if b_terms:
            body.append(f"    w |= int.from_bytes(({' | '.join(b_terms)}).to_bytes({n}, 'big'), 'little')")
        body.append(f"    data = w.to_bytes({n}, 'little')")
        body.append("    crc = seed")
        body.append(f"    for i in range(1, {n}):")
        body.append("        crc = table[crc ^ data[i]]")
        body.append("    p.counter = (r_c + 1) % M")
        body.append("    return bytes(((crc ^ 0xFF),)) + data[1:]")
        src = f"def pack({', '.join(args)}):\n" + "\n".join(body)
        exec(src, ns)  # noqa: S102 - code built above from the DBC's integers and names only
        fn = self._packers[names] = ns["pack"]  # type: ignore[assignment]
        return fn
