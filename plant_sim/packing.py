"""Fast frame packing: every sensor frame of a chunk of samples in one compiled call.

The reference encoder of a sensor frame is :meth:`plant_sim.sensors.SensorModel.frames`:
cantools' ``Message.encode`` (scaling on, no padding, not strict) through the E2E
:class:`~ecu_fdi.contract.e2e.Protector`, one frame at a time. :class:`ChunkPacker` gives the
same bytes for a whole chunk at once, from a layout precomputed per message:

* raw value of a signal ``round((v - offset) / scale)`` (half to even, as Python's ``round``
  in cantools' linear conversions; the measurements are already quantised and saturated);
* its two's complement in ``length`` bits at bit ``start`` of the little-endian payload
  (cantools' Intel layout); unused bits 0;
* the alive counter ``(counter + i) % 16`` in the low nibble of byte 1, counted per message
  from the protector's counter at the chunk's start;
* byte 0 the CRC-8 SAE J1850 over the data id and bytes 1..DLC-1, by table lookup
  (``ecu_fdi.contract.e2e``).

:func:`pack_layout` returns None for a message it cannot lay out exactly (big-endian or
float signals, value tables, payloads over 8 bytes); the sensor model then keeps the
cantools path. ``tests/test_plant_fastpath.py`` checks the bytes against the reference.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from cantools.database.can import Message
from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion
from numba import njit

from ecu_fdi.contract.e2e import COUNTER_MODULO, COUNTER_SIGNAL, CRC_SIGNAL, E2ESpec, crc8_sae_j1850
from ecu_fdi.contract.frame import Frame

_CONVERSIONS = (IdentityConversion, LinearConversion, LinearIntegerConversion)
#: CRC-8 SAE J1850 table: one byte's step from a running CRC of 0
_TABLE = np.array([crc8_sae_j1850(bytes((b,)), 0, final=False) for b in range(256)], dtype=np.int64)


@dataclass(frozen=True, slots=True)
class PackLayout:
    """Bit layout of a list of E2E-protected messages, as flat arrays for the compiled packer."""

    divisor: np.ndarray  # (n_msg,) a message is due at sample k when k % divisor == 0
    length: np.ndarray  # (n_msg,) DLC
    crc_seed: np.ndarray  # (n_msg,) running CRC over the data id (E2ESpec.crc_seed)
    sig_first: np.ndarray  # (n_msg + 1,) signals of message m: sig_first[m]:sig_first[m + 1]
    sig_col: np.ndarray  # column of the signal in the measurement array
    sig_start: np.ndarray  # start bit (little endian)
    sig_len: np.ndarray  # bit length
    sig_scale: np.ndarray
    sig_offset: np.ndarray


def _layout_ok(message: Message) -> bool:
    if message.length > 8 or message.is_container or message.is_multiplexed():
        return False
    for s in message.signals:
        if s.byte_order != "little_endian" or s.is_float or s.choices:
            return False
        if type(s.conversion) not in _CONVERSIONS or s.start + s.length > 8 * message.length:
            return False
    return True


def pack_layout(
    messages: Sequence[Message],
    specs: Sequence[E2ESpec],
    divisors: Sequence[int],
    columns: Sequence[Sequence[int]],
    signals: Sequence[Sequence[str]],
) -> PackLayout | None:
    """The layout of ``messages`` (DBC messages with their E2E specs, divisors and the
    measurement columns of their ``signals``), or None if one of them is not supported."""
    if not all(_layout_ok(m) for m in messages):
        return None
    first, col, start, length, scale, offset = [0], [], [], [], [], []
    for m, cols, names in zip(messages, columns, signals, strict=True):
        for c, name in zip(cols, names, strict=True):
            s = m.get_signal_by_name(name)
            col.append(c)
            start.append(s.start)
            length.append(s.length)
            scale.append(float(s.scale))
            offset.append(float(s.offset))
        first.append(len(col))
        if (m.get_signal_by_name(CRC_SIGNAL).start, m.get_signal_by_name(COUNTER_SIGNAL).start) != (0, 8):
            return None  # e2e_spec has checked this already; kept so the packer never assumes it
    i64 = np.int64
    return PackLayout(
        divisor=np.array(divisors, dtype=i64),
        length=np.array([m.length for m in messages], dtype=i64),
        crc_seed=np.array([s.crc_seed for s in specs], dtype=i64),
        sig_first=np.array(first, dtype=i64),
        sig_col=np.array(col, dtype=i64),
        sig_start=np.array(start, dtype=i64),
        sig_len=np.array(length, dtype=i64),
        sig_scale=np.array(scale, dtype=np.float64),
        sig_offset=np.array(offset, dtype=np.float64),
    )


@njit(cache=True, nogil=True)
def _pack(
    measured, k0, counter0, divisor, length, crc_seed, sig_first, sig_col, sig_start, sig_len, scale, offset, table
):
    """Payloads (n_frames, 8) of every frame due at samples k0..k0+n-1, sample by sample, then in message order."""
    n, n_msg = measured.shape[0], divisor.shape[0]
    n_frames = 0
    for j in range(n):
        for m in range(n_msg):
            if (k0 + j) % divisor[m] == 0:
                n_frames += 1
    out = np.zeros((n_frames, 8), dtype=np.uint8)
    counters = counter0.copy()
    f = 0
    for j in range(n):
        for m in range(n_msg):
            if (k0 + j) % divisor[m] != 0:
                continue
            word = counters[m] << 8
            counters[m] = (counters[m] + 1) % 16
            for s in range(sig_first[m], sig_first[m + 1]):
                raw = np.int64(np.rint((measured[j, sig_col[s]] - offset[s]) / scale[s]))
                word |= (raw & ((np.int64(1) << sig_len[s]) - 1)) << sig_start[s]
            for b in range(8):
                out[f, b] = (word >> (8 * b)) & 0xFF
            crc = crc_seed[m]
            for b in range(1, length[m]):
                crc = table[crc ^ out[f, b]]
            out[f, 0] = crc ^ 0xFF
            f += 1
    return out


class ChunkPacker:
    """Frames of the sensor messages for a chunk of samples (see the module docstring).

    ``frame_ids``/``extended`` per message, in the layout's order; ``base_period_ms``: the
    sample grid (timestamps ``k * base_period_ms / 1000.0``, as the sensor model's).
    """

    def __init__(
        self, layout: PackLayout, frame_ids: Sequence[int], extended: Sequence[bool], base_period_ms: int
    ) -> None:
        self.layout = layout
        self.base_period_ms = base_period_ms
        div = [int(d) for d in layout.divisor]
        period = int(np.lcm.reduce(np.array(div, dtype=np.int64))) if div else 1
        lengths = [int(x) for x in layout.length]
        #: per phase k % period: (frame id, extended, DLC) of the messages due, in order
        self._phases = [
            tuple((int(frame_ids[m]), bool(extended[m]), lengths[m]) for m in range(len(div)) if phase % div[m] == 0)
            for phase in range(period)
        ]
        self._period = period

    def payloads(self, measured: np.ndarray, k0: int, counters: Sequence[int]) -> np.ndarray:
        """The raw payloads (n_frames, 8) of samples k0..k0+len(measured)-1."""
        lay = self.layout
        return _pack(
            np.ascontiguousarray(measured, dtype=np.float64),
            int(k0),
            np.array(counters, dtype=np.int64) % COUNTER_MODULO,
            lay.divisor,
            lay.length,
            lay.crc_seed,
            lay.sig_first,
            lay.sig_col,
            lay.sig_start,
            lay.sig_len,
            lay.sig_scale,
            lay.sig_offset,
            _TABLE,
        )

    def frames(self, measured: np.ndarray, k0: int, counters: Sequence[int]) -> list[list[Frame]]:
        """The frames of each sample k0..k0+len(measured)-1, counters from ``counters`` (per message)."""
        blob = self.payloads(measured, k0, counters).tobytes()
        phases, period, base = self._phases, self._period, self.base_period_ms
        out = []
        f = 0
        for k in range(k0, k0 + len(measured)):
            t = k * base / 1000.0
            row = []
            for fid, ext, dlc in phases[k % period]:
                row.append(Frame(t, fid, blob[f : f + dlc], ext))
                f += 8
            out.append(row)
        return out
