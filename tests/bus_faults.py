"""Frame-stream manglers for the end-to-end robustness tests: what a bad bus or a bad sender does.

Every mangler is a pure function ``(frames, ...) -> Mangled``: it takes a time-ordered
list of :class:`~ecu_fdi.contract.frame.Frame` and returns a new list plus ``n``, the number of
frames it acted on. That count is the test's own bookkeeping of the fault it injected,
so the expected rejection counts of a test come from the injection, never from the ECU.

What each mangler does to a frame, and what an AUTOSAR E2E receiver must make of it:

=====================  =================================================  =====================
mangler                change                                             receiver's verdict
=====================  =================================================  =====================
:func:`corrupt`        XOR one byte with a nonzero mask (one byte is a    CRC error
                       burst of at most 8 bits, which CRC-8 always
                       detects)
:func:`repeat`         the same frame delivered twice in a row            repeated counter
:func:`drop`           frames lost                                        nothing, or timeout
:func:`silence`        every frame of a sensor node lost over a window    timeout (missing)
:func:`set_signal`     a sender that encodes a value outside the DBC      range
                       range, with a correct counter and CRC
:func:`set_length`     payload truncated or padded                        data length
:func:`insert`         foreign frames added (unknown id, frames the ECU   unknown /
                       does not consume, remote and error frames)         not consumed / ...
:func:`apply_ops`      a list of the above at random places (the          (any of the above)
                       property-based test)
=====================  =================================================  =====================

Frames are selected with :class:`Select` (ids, a time window, every n-th match). The
streams themselves come from the plant (:func:`plant_stream`); :func:`run_replay` runs a
fresh ECU over a stream on the same frame clock as ``ecu-fdi replay``;
:func:`decode_status` reads its ``FDI_Status`` frames; :func:`kalman_design_cached` makes
a fresh ECU per test case cheap.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from cantools.database.can import Database

from ecu_fdi.contract.dbc import cycle_time_s, default_database, is_diagnostic
from ecu_fdi.contract.e2e import COUNTER_SIGNAL, CRC_SIGNAL, e2e_spec
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import SENSOR_NODES

FILES = Path(__file__).parent / "files"


@dataclass(frozen=True, slots=True)
class Mangled:
    """A mangled stream and the number of frames the mangler acted on."""

    frames: list[Frame]
    n: int


@dataclass(frozen=True, slots=True)
class Select:
    """Which frames a mangler acts on: by id, inside ``[start_s, end_s)``, every n-th match.

    ``every=2, offset=1`` picks the 2nd, 4th, ... matching frame (counted from the first
    match in the window).
    """

    ids: frozenset[int] | None = None  # None: every id
    start_s: float = -math.inf
    end_s: float = math.inf
    every: int = 1
    offset: int = 0

    def indices(self, frames: Sequence[Frame]) -> list[int]:
        out = []
        k = 0
        for i, f in enumerate(frames):
            if self.ids is not None and f.arbitration_id not in self.ids:
                continue
            if not self.start_s <= f.timestamp < self.end_s:
                continue
            if k % self.every == self.offset % self.every:
                out.append(i)
            k += 1
        return out


def ids_of(db: Database, *names: str) -> frozenset[int]:
    """Frame ids of the named DBC messages."""
    return frozenset(db.get_message_by_name(n).frame_id for n in names)


def node_ids(db: Database, node: str) -> frozenset[int]:
    """Frame ids of every message the DBC lists ``node`` as sender of (consumed or not)."""
    return frozenset(m.frame_id for m in db.messages if node in m.senders)


# ------------------------------------------------------------------------------ manglers
def corrupt(frames: Sequence[Frame], sel: Select, byte: int = 0, mask: int = 0x01) -> Mangled:
    """XOR ``byte`` of the selected frames with ``mask`` (1..255): a CRC error, always.

    CRC-8 detects every error burst of length <= 8 bits, and a change inside one byte is
    such a burst, so the mangled frame can never pass the E2E check by chance.
    """
    if not 1 <= mask <= 0xFF:
        raise ValueError(f"mask: expected 1..255, got {mask}")
    out = list(frames)
    n = 0
    for i in sel.indices(frames):
        f = out[i]
        if byte >= len(f.data):
            continue
        data = bytearray(f.data)
        data[byte] ^= mask
        out[i] = replace(f, data=bytes(data))
        n += 1
    return Mangled(out, n)


def repeat(frames: Sequence[Frame], sel: Select) -> Mangled:
    """Deliver each selected frame twice in a row (same counter: E2E REPEATED)."""
    picked = set(sel.indices(frames))
    out: list[Frame] = []
    for i, f in enumerate(frames):
        out.append(f)
        if i in picked:
            out.append(f)
    return Mangled(out, len(picked))


def drop(frames: Sequence[Frame], sel: Select) -> Mangled:
    """Lose the selected frames."""
    picked = set(sel.indices(frames))
    return Mangled([f for i, f in enumerate(frames) if i not in picked], len(picked))


def silence(frames: Sequence[Frame], db: Database, node: str, start_s: float, end_s: float) -> Mangled:
    """A sensor node that stops sending at ``start_s`` and comes back at ``end_s``."""
    return drop(frames, Select(node_ids(db, node), start_s, end_s))


def set_signal(frames: Sequence[Frame], db: Database, sel: Select, **physical: float) -> Mangled:
    """A faulty sender: re-encode the selected frames with some signals set to ``physical``.

    The counter is kept and the CRC recomputed, so the frame passes the E2E check; the
    values are not range-checked against the DBC (they must still fit the bit width), so
    a value beyond the DBC [min|max] reaches the receiver's range check.
    """
    out = list(frames)
    n = 0
    for i in sel.indices(frames):
        f = out[i]
        msg = db.get_message_by_frame_id(f.arbitration_id)
        spec = e2e_spec(db, msg)
        sig = msg.decode(f.data, decode_choices=False)
        sig.update(physical)
        data = bytearray(msg.encode(sig, scaling=True, padding=False, strict=False))
        if spec is not None:
            data[0] = spec.crc(data)  # counter kept (it was decoded with the rest), CRC made right
        out[i] = replace(f, data=bytes(data))
        n += 1
    return Mangled(out, n)


def set_length(frames: Sequence[Frame], sel: Select, length: int) -> Mangled:
    """Truncate the selected payloads to ``length`` bytes, or pad them with zeros (0..8)."""
    if not 0 <= length <= 8:
        raise ValueError(f"length: expected 0..8, got {length}")
    out = list(frames)
    n = 0
    for i in sel.indices(frames):
        f = out[i]
        data = f.data[:length] + bytes(max(0, length - len(f.data)))
        out[i] = replace(f, data=data)
        n += 1
    return Mangled(out, n)


def insert(frames: Sequence[Frame], extra: Iterable[Frame]) -> Mangled:
    """Add ``extra`` frames, each after every original frame with the same or an earlier time."""
    out = list(frames)
    added = sorted(extra, key=lambda f: f.timestamp)
    for f in reversed(added):  # reversed + bisect-right keeps equal-time extras in their order
        lo, hi = 0, len(out)
        while lo < hi:
            mid = (lo + hi) // 2
            if out[mid].timestamp <= f.timestamp:
                lo = mid + 1
            else:
                hi = mid
        out.insert(lo, f)
    return Mangled(out, len(added))


# ------------------------------------------------------------------------------ random mangling
#: Operation kinds of :func:`apply_ops` (what the property-based test draws from).
OP_KINDS: tuple[str, ...] = (
    "drop",
    "repeat",
    "flip",
    "length",
    "spurious",
    "remote",
    "error",
    "extended",
    "silence",
    "swap",
    "range",
)

#: A frame id that the DBC does not define.
UNKNOWN_ID = 0x7A5


@dataclass(frozen=True, slots=True)
class Op:
    """One random bus fault: ``kind`` at stream position ``where`` (a fraction 0..1), ``arg`` its size."""

    kind: str
    where: float
    arg: int


def apply_ops(frames: Sequence[Frame], db: Database, ops: Iterable[Op]) -> list[Frame]:
    """Apply ``ops`` one after the other; positions are fractions of the current stream.

    Every kind models a fault of the bus or of a sender that the receive path must reject
    or absorb: none may ever put a wrong value into the diagnoser (single-byte corruptions
    only, see :func:`corrupt`; repeats are adjacent; swaps are of neighbours).
    """
    out = list(frames)
    for op in ops:
        if not out:
            break
        i = min(int(op.where * len(out)), len(out) - 1)
        f = out[i]
        one = Select(frozenset({f.arbitration_id}), f.timestamp, math.nextafter(f.timestamp, math.inf))
        if op.kind == "drop":
            out = drop(out, Select(None, f.timestamp, f.timestamp + 0.005 * (1 + op.arg % 8))).frames
        elif op.kind == "repeat":
            out = repeat(out, one).frames
        elif op.kind == "flip":
            byte = op.arg % max(1, len(f.data))
            out = corrupt(out, one, byte=byte, mask=1 + (op.arg * 37) % 255).frames
        elif op.kind == "length":
            out = set_length(out, one, op.arg % 9).frames if len(f.data) != op.arg % 9 else out
        elif op.kind == "spurious":
            out = insert(out, [Frame(f.timestamp, UNKNOWN_ID, bytes(op.arg % 9))]).frames
        elif op.kind == "remote":
            out = insert(out, [Frame(f.timestamp, f.arbitration_id, b"", is_remote_frame=True)]).frames
        elif op.kind == "error":
            out = insert(out, [Frame(f.timestamp, 0x004, bytes(8), is_error_frame=True)]).frames
        elif op.kind == "extended":
            out = insert(out, [replace(f, is_extended_id=True)]).frames
        elif op.kind == "silence":
            node = SENSOR_NODES[op.arg % len(SENSOR_NODES)]
            out = silence(out, db, node, f.timestamp, f.timestamp + 0.05 * (1 + op.arg % 20)).frames
        elif op.kind == "swap":
            # swap with the next frame of the same message (a reordering by the bus or a gateway)
            j = next((k for k in range(i + 1, len(out)) if out[k].arbitration_id == f.arbitration_id), None)
            if j is not None:
                out[i], out[j] = replace(out[j], timestamp=f.timestamp), replace(f, timestamp=out[j].timestamp)
        elif op.kind == "range":
            msg = _message_or_none(db, f)
            if msg is not None and set(msg.senders) & set(SENSOR_NODES) and _intact(db, msg, f):
                sig = next((s for s in msg.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)), None)
                if sig is not None and not sig.is_float:
                    beyond = _beyond_range(sig)
                    if beyond is not None:
                        out = set_signal(out, db, one, **{sig.name: beyond}).frames
        else:
            raise ValueError(f"op kind: expected one of {', '.join(OP_KINDS)}, got {op.kind!r}")
    return out


def _message_or_none(db: Database, f: Frame):
    if f.is_extended_id or f.is_remote_frame or f.is_error_frame:
        return None
    try:
        return db.get_message_by_frame_id(f.arbitration_id)
    except KeyError:
        return None


def _intact(db: Database, msg, f: Frame) -> bool:
    """Right length and CRC: re-encoding it cannot launder an earlier corruption."""
    spec = e2e_spec(db, msg)
    return len(f.data) == msg.length and (spec is None or f.data[0] == spec.crc(f.data))


def _beyond_range(sig) -> float | None:
    """A physical value just above the DBC maximum that still fits the signal's bit width."""
    raw_max = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    top = raw_max * sig.scale + sig.offset
    value = sig.maximum + sig.scale
    return value if value <= top else None


# ------------------------------------------------------------------------------ streams
def plant_stream(
    scenario, noise: str | None = None, seed: int | None = None, db: Database | None = None
) -> list[Frame]:
    """Every frame the plant emits for ``scenario`` (a Scenario or a TOML path), in bus order."""
    from plant_sim.runner import PlantSession

    session = PlantSession(scenario, db=db if db is not None else default_database(), noise=noise, seed=seed)
    frames: list[Frame] = []
    while not session.done:
        frames.extend(session.advance())
    return frames


def run_replay(frames: Iterable[Frame], cal=None, db: Database | None = None, on_tick: Callable | None = None):
    """Run a fresh ECU over ``frames`` like ``ecu-fdi replay``; returns ``(ecu, ReplayResult)``."""
    from ecu_fdi.core.ecu import Ecu
    from ecu_fdi.shell.replay import replay

    ecu = Ecu(cal, db)
    return ecu, replay(frames, ecu, on_tick=on_tick)


def decode_status(out_frames: Iterable[Frame], db: Database) -> list[tuple[float, dict[str, float]]]:
    """The ECU's ``FDI_Status`` frames among its output, decoded: ``(t, signals)``."""
    msg = db.get_message_by_name("FDI_Status")
    return [
        (f.timestamp, msg.decode(f.data, decode_choices=False))
        for f in out_frames
        if f.arbitration_id == msg.frame_id and not f.is_extended_id
    ]


@contextlib.contextmanager
def kalman_design_cached():
    """Compute the Kalman filter's q/r for the calibrated bandwidth once, not per ECU.

    ``ecu_fdi.core.kalman.q_over_r_for_bandwidth(dt, bandwidth_hz)`` is a pure function of two
    floats that costs about 1.4 s (a root search over frequency-response sweeps), paid by
    every ``Ecu()``. Memoising it returns the very same float, so nothing the tests observe
    changes; it only makes a fresh ECU per case affordable.
    """
    import ecu_fdi.core.kalman as kalman

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(kalman, "q_over_r_for_bandwidth", functools.lru_cache(maxsize=8)(kalman.q_over_r_for_bandwidth))
        yield


def consumed_messages(db: Database) -> dict:
    """The messages the ECU consumes, by frame id (what its receive path monitors)."""
    return {
        m.frame_id: m
        for m in db.messages
        if any("FDI_ECU" in s.receivers for s in m.signals) and "FDI_ECU" not in m.senders and not is_diagnostic(db, m)
    }


def silent_nodes(frames, t0: float, t1: float, tail: bool = True, *, db: Database, timeout_cycles: float) -> set[str]:
    """Sensor nodes of which a consumed message was silent on the bus for longer than the
    ECU's receive timeout (``timeout_cycles`` of its cycle time), in a silence overlapping
    [t0, t1] (the frames' time base). The silence after a message's last frame lasts for
    ever; ``tail=False`` leaves it out."""
    consumed = consumed_messages(db)
    times: dict[int, list[float]] = {}
    for f in frames:
        if f.arbitration_id in consumed and not f.is_extended_id:
            times.setdefault(f.arbitration_id, []).append(f.timestamp)
    out = set()
    for fid, msg in consumed.items():
        if cycle_time_s(msg) is None:
            continue  # a command (FDI_LearnRequest): no deadline, its silence is no timeout
        ts = sorted(times.get(fid, [])) + ([math.inf] if tail else [])
        limit = timeout_cycles * cycle_time_s(msg)
        if any(b - a > limit and a < t1 and b > t0 for a, b in zip(ts, ts[1:])):
            out.add(msg.senders[0])
    return out
