"""Raw bit layouts of the DBC's messages, worked out once: the packing cantools redoes per call.

cantools encodes and decodes through bitstruct with a dict of every signal per call; on the
ECU's receive and transmit paths that costs several microseconds per frame in Python
wrappers, most of a replay's time per frame (``docs/architecture.md#performance``). A
:class:`Layout` holds, per signal, where its bits sit in the payload read as one integer
(``int.from_bytes(data, "little")`` for Intel signals, ``"big"`` for Motorola ones), their
mask and their sign:

* :meth:`Layout.unpack` gives the raw integers of every signal, in the message's signal
  order: what ``message.decode_simple(data, decode_choices=False, scaling=False)`` gives
  as values;
* :meth:`Layout.pack` ORs raw integers into a payload, unused bits 0: what
  ``message.encode(..., scaling=False, padding=False)`` gives, for the signals named (of a
  multiplexed message: the multiplexer and the signals of its branch).

The unpacker is one generated function per message (the shift-and-mask expressions of its
signals, joined), since a loop over the signals costs twice as much per frame. Equal to
cantools on every message of the DBC over random payloads and values:
``tests/test_codec.py``. A message with a float signal has no layout (:meth:`Layout.of`
returns None) and keeps cantools.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from cantools.database.can import Message

__all__ = ["Layout"]


class Layout:
    """The bit layout of one message (see the module docstring); build it with :meth:`of`."""

    __slots__ = ("name", "length", "names", "_fields", "unpack")

    def __init__(self, message: Message) -> None:
        self.name = message.name
        self.length = message.length
        self.names: tuple[str, ...] = tuple(s.name for s in message.signals)
        bits = 8 * message.length
        fields: dict[str, tuple[bool, int, int, int, int, int]] = {}
        exprs = []
        for sig in message.signals:
            n = sig.length
            if sig.byte_order == "little_endian":
                big, shift = False, sig.start
            else:  # Motorola: sig.start is the MSB in the DBC's sawtooth numbering
                msb = 8 * (sig.start // 8) + (7 - sig.start % 8)  # from the payload's first bit
                big, shift = True, bits - msb - n
            if shift < 0 or shift + n > bits:
                raise ValueError(f"DBC message {message.name}: signal {sig.name} does not fit in {bits} bits")
            mask = (1 << n) - 1
            sign = 1 << (n - 1) if sig.is_signed else 0
            lo, hi = (-sign, sign - 1) if sig.is_signed else (0, mask)
            fields[sig.name] = (big, shift, mask, sign, lo, hi)
            e = f"({'b' if big else 'w'} >> {shift} & {mask})"
            exprs.append(f"(({e} ^ {sign}) - {sign})" if sign else e)
        self._fields = fields
        src = ["def unpack(data, _int=int.from_bytes):"]
        if any(not f[0] for f in fields.values()):
            src.append("    w = _int(data, 'little')")
        if any(f[0] for f in fields.values()):
            src.append("    b = _int(data, 'big')")
        src.append(f"    return ({', '.join(exprs)}{',' if exprs else ''})")
        namespace: dict[str, object] = {}
        exec("\n".join(src), namespace)  # noqa: S102 - code built above from the DBC's integers only
        #: ``unpack(data) -> tuple[int, ...]``: every signal's raw value, in :attr:`names` order
        #: (``data`` must have the message's length: the caller checks the DLC first)
        self.unpack: Callable[[bytes], tuple[int, ...]] = namespace["unpack"]  # type: ignore[assignment]

    def field(self, name: str) -> tuple[bool, int, int, int, int, int]:
        """``(big endian, shift, mask, sign bit, raw min, raw max)`` of signal ``name`` (KeyError if none)."""
        return self._fields[name]

    @classmethod
    def of(cls, message: Message) -> Layout | None:
        """The layout of ``message``, or None if a signal is a float (cantools handles those)."""
        if any(s.is_float for s in message.signals):
            return None
        return cls(message)

    def pack(self, raw: Mapping[str, int]) -> bytes:
        """The payload carrying ``raw`` (signal name -> raw integer); unnamed bits are 0.

        Raises ValueError for an unknown signal or a value that does not fit its bits, as
        bitstruct does under cantools."""
        w = b = 0
        fields = self._fields
        for name, value in raw.items():
            try:
                big, shift, mask, _sign, lo, hi = fields[name]
            except KeyError:
                raise ValueError(f"DBC message {self.name}: no signal {name!r}") from None
            if not lo <= value <= hi:
                raise ValueError(f"DBC message {self.name}: {name} = {value} does not fit its bits ({lo}..{hi})")
            if big:
                b |= (value & mask) << shift
            else:
                w |= (value & mask) << shift
        n = self.length
        return (w | int.from_bytes(b.to_bytes(n, "big"), "little")).to_bytes(n, "little")
