#!/usr/bin/env python3
"""Fuzz the receive path and the core with mutated frames (``make fuzz``; a tool, not a CI test).

The stream is a healthy drive of the plant (``--scenario``, default ``scenarios/nominal.toml``,
generated once in memory per run, from the scenario's seed) with mutations interleaved, so
the diagnoser keeps being driven by mostly valid data while it receives everything a bad bus
or a bad sender can produce. One fresh :class:`~ecu_fdi.core.ecu.Ecu` receives the whole
stream through :class:`~ecu_fdi.core.ecu.FrameTicker` (the frame clock of ``ecu-fdi replay``),
and its ``FDI_DTC`` frames go to a :class:`~ecu_fdi.shell.verdict.DtcMonitor`, as a bench sees
them. When the plant's run ends the stream starts again after a 10 s gap, which the ECU treats
as a power cycle (``MAX_GAP_S``): a *lap*. Mutations are drawn from ``random.Random(--seed)``:
the same seed gives the same stream and the same counts.

Every frame belongs to one *kind* (:data:`KINDS`); ``valid`` are the plant's frames as sent
(they are the carrier: some of them are rejected as the fallout of a mutation next to them,
e.g. the frame after a counter jump), the others are mutations, which replace the carrier
frame, are inserted next to it, or (``reorder``) permute several. Time stays monotonic: an
inserted frame has its carrier's stamp, and a reordered window keeps its stamps in order
(the payloads move, as behind a gateway that reorders), since a frame stamped before its
predecessor is a ``TimeError`` of the frame clock.

How each frame was counted is read from the receiver's own counters
(``Ecu.receiver.counts``, plus any count that ``report()`` has and ``counts`` lacks), before
and after each run of frames of one kind; ``timeout`` counts tick events, not frames, and is
left out. So per kind: *accepted* (``received``), *rejected* (``crc``, ``counter``, ``range``,
``dlc``) and *ignored* (every other count: ``unknown``, ``not_consumed``, ``own``, ``remote``,
``error_frames``, and whatever the receiver adds, e.g. ``fd``). Kinds whose verdict the bus
contract fixes carry an expectation (the ``expect`` column); frames counted otherwise are
listed as *unexpected*. The expectations that rest on CRC properties were checked by brute
force over every error pattern: CRC-8 SAE J1850 over the 2 data-id bytes and bytes 1..7 of an
8-byte frame detects every 1- and 2-bit error and every burst of at most 8 bits within bytes
1..7, but not every 3-bit error (198 of the 41,664 patterns); two consumed ids one bit apart
have different data ids, hence different CRC seeds, so an id flip onto a consumed id always
fails the CRC.

Must hold (exit code 1 otherwise): no exception, no suspension DTC (a C code episode in the
``FDI_DTC`` frames), and 100 % of the single-bit flips (``flip1``) rejected. The last line::

    fuzz: N frames, E exceptions, D suspension DTCs, R % single-bit flips rejected, F frames/s

``N`` counts every frame fed (carrier and mutations; the table gives the split); ``F`` is N over
the time of the fuzz loop (the plant's generation and the ECU's construction excluded).
Exceptions are caught per frame, counted per kind and the first ones printed with their frame
index, so ``--frames`` just past that index with the same ``--seed`` reproduces one.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCENARIO = ROOT / "scenarios" / "nominal.toml"
DEFAULT_FRAMES = 1_000_000
DEFAULT_SEED = 20250601
#: Silence between laps (ECU seconds): longer than ``ecu_fdi.core.ecu.MAX_GAP_S``, so a power cycle.
LAP_GAP_S = 10.0
#: Progress on stderr for runs of at least this many frames (unless --quiet).
PROGRESS_MIN_FRAMES = 100_000
PROGRESS_EVERY_S = 2.0

ACCEPTED = "received"
REJECTED = ("crc", "counter", "range", "gradient", "dlc")  # gradient: corrupted past the CRC, implausible
NOT_FRAMES = ("timeout",)  # counted at ticks, not per frame
NOT_ACCEPTED = "not accepted"  # an expectation: any count but received
#: Kinds whose counts are read around every single frame (the others per run of one kind).
PER_FRAME = frozenset({"flip1"})

#: kind -> (what it is, the expected counts: a set of count names, NOT_ACCEPTED or None)
KINDS: dict[str, tuple[str, frozenset[str] | str | None]] = {
    "valid": ("the plant's frames as sent (the carrier)", None),
    "flip1": ("one payload bit flipped: CRC-8 detects every single-bit error", frozenset({"crc"})),
    "flip2": ("two payload bits flipped: always detected at this length", frozenset({"crc"})),
    "flip3+": ("3..16 payload bits flipped: CRC-8 misses about 1 in 256", None),
    "burst": ("a burst of 2..8 bits within bytes 1..7: always detected", frozenset({"crc"})),
    "dlc": ("payload cut to 0..7 bytes or padded to 9..15", frozenset({"dlc"})),
    "range": ("a signal outside its DBC range, counter and CRC right", frozenset({"range"})),
    "counter": ("alive counter repeated or jumped, CRC right", frozenset({"counter"})),
    "duplicate": ("a carrier frame delivered twice", frozenset({"counter"})),
    "reorder": ("2..6 carrier frames shuffled, stamps kept in order", None),
    "id_flip": ("one bit of the 11-bit id flipped", NOT_ACCEPTED),
    "ext_id": ("the carrier frame with a 29-bit id", frozenset({"unknown"})),
    "fd": ("CAN FD: carrier copies, 12..64-byte payloads, random ids", None),
    "remote": ("remote frames (consumed, known and random ids)", frozenset({"remote"})),
    "error": ("error frames", frozenset({"error_frames"})),
    "random_id": ("random 11/29-bit id, DLC 0..8, payload", None),
    "flood": ("20..200 frames at one instant: unknown ids, id 0, not consumed, repeats, flips", NOT_ACCEPTED),
    "own": ("the ECU's own output frames echoed back", frozenset({"own"})),
}

#: Mutation probabilities per carrier frame. ``consumed``: only for frames of a message the
#: ECU consumes. About 43 % of the frames fed are mutations; the plant's frames of a consumed
#: message are turned into an E2E error (CRC, length, range) about 4 % of the time, so that
#: their E2E state machines (3 errors in 8 frames -> INVALID) stay VALID most of the time:
#: every consumed message is VALID and in time at about 95 % of the sampled instants.
OPS: tuple[tuple[str, float, bool], ...] = (
    ("flip1", 0.015, True),
    ("flip2", 0.004, True),
    ("flip3+", 0.004, True),
    ("burst", 0.003, True),
    ("dlc", 0.004, True),
    ("range", 0.003, True),
    ("counter", 0.003, True),
    ("id_flip", 0.003, True),
    ("ext_id", 0.003, True),
    ("duplicate", 0.020, True),
    ("reorder", 0.010, False),
    ("fd", 0.020, False),
    ("remote", 0.040, False),
    ("error", 0.040, False),
    ("random_id", 0.350, False),
    ("own", 0.050, False),
    ("flood", 0.0008, False),
)

_OP_NAMES = {"flip3+": "flipn"}  # kind -> Mutator method suffix, where the kind is no identifier
FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)


# --------------------------------------------------------------------------- the bus contract
@dataclass
class _Msg:
    """What the mutator needs of one DBC message."""

    name: str
    frame_id: int
    length: int
    consumed: bool
    spec: object | None  # E2ESpec of a consumed message
    #: (start bit, length, signed, raw values outside the DBC range: list of (lo, hi) intervals)
    out_of_range: list[tuple[int, int, bool, list[tuple[int, int]]]] = field(default_factory=list)


def _exact(x: float) -> Fraction:
    return Fraction(repr(x)) if isinstance(x, float) else Fraction(x)


def _out_of_range(sig) -> list[tuple[int, int]]:
    """Raw intervals a signal can carry that lie outside its DBC [min|max] (none for [0|0])."""
    if sig.is_float or (sig.minimum in (None, 0) and sig.maximum in (None, 0)):
        return []
    rep_lo, rep_hi = (
        (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
    )
    scale, offset = _exact(sig.scale), _exact(sig.offset)
    lo_phys, hi_phys = _exact(sig.minimum), _exact(sig.maximum)
    a, b = (lo_phys - offset) / scale, (hi_phys - offset) / scale
    lo, hi = (math.ceil(min(a, b)), math.floor(max(a, b)))
    out = []
    if rep_lo <= lo - 1:
        out.append((rep_lo, lo - 1))
    if hi + 1 <= rep_hi:
        out.append((hi + 1, rep_hi))
    return out


class Contract:
    """The DBC as the mutator sees it: consumed, known and own ids, E2E specs, range limits."""

    def __init__(self, db, node: str) -> None:
        from ecu_fdi.contract.e2e import COUNTER_SIGNAL, CRC_SIGNAL, e2e_spec

        self.msgs: dict[int, _Msg] = {}
        self.known: set[int] = set()
        self.not_consumed: list[_Msg] = []
        for m in db.messages:
            if m.is_extended_frame:
                continue
            self.known.add(m.frame_id)
            receives = any(node in s.receivers for s in m.signals)
            consumed = receives and node not in m.senders
            msg = _Msg(m.name, m.frame_id, m.length, consumed, e2e_spec(db, m) if consumed else None)
            if consumed:
                for s in m.signals:
                    if s.name in (CRC_SIGNAL, COUNTER_SIGNAL) or s.byte_order != "little_endian":
                        continue
                    iv = _out_of_range(s)
                    if iv:
                        msg.out_of_range.append((s.start, s.length, s.is_signed, iv))
            elif node not in m.senders:
                self.not_consumed.append(msg)
            self.msgs[m.frame_id] = msg
        self.consumed = {i for i, m in self.msgs.items() if m.consumed}


def _set_bits(data: bytes, start: int, length: int, raw: int) -> bytes:
    """``data`` with a little-endian (Intel) signal at ``start|length`` set to ``raw``."""
    x = int.from_bytes(data, "little")
    mask = (1 << length) - 1
    x = (x & ~(mask << start)) | ((raw & mask) << start)
    return x.to_bytes(len(data), "little")


def _protect(spec, data: bytes, counter: int) -> bytes:
    """``data`` with the alive counter set and the CRC recomputed (a sender that means it)."""
    b = bytearray(data)
    b[1] = (b[1] & 0xF0) | (counter & 0x0F)
    b[0] = spec.crc(b)
    return bytes(b)


def _flip(data: bytes, bits) -> bytes:
    """``data`` with the given bits flipped; bit j is bit 7 - j % 8 of byte j // 8 (the bus order)."""
    b = bytearray(data)
    for j in bits:
        b[j >> 3] ^= 0x80 >> (j & 7)
    return bytes(b)


# --------------------------------------------------------------------------- the carrier
class Carrier:
    """The plant's frames of one run of the scenario, generated on demand and kept in memory."""

    def __init__(self, scenario: Path, db) -> None:
        from plant_sim.runner import PlantSession

        t = time.perf_counter()
        self._session = PlantSession(scenario, db=db)
        self.frames: list = []
        self.plant_s = time.perf_counter() - t

    def get(self, i: int):
        """Frame ``i`` of the run, or None after its end."""
        frames = self.frames
        while i >= len(frames):
            if self._session.done:
                return None
            t = time.perf_counter()
            frames.extend(self._session.advance())
            self.plant_s += time.perf_counter() - t
        return frames[i]

    def lap_period(self) -> float:
        """Stamp offset from one lap to the next (only once the whole run is generated)."""
        return self.frames[-1].timestamp + LAP_GAP_S


# --------------------------------------------------------------------------- the mutator
class Mutator:
    """Yields ``(kind, frame)``: the carrier with mutations interleaved (see the module docstring).

    It reads the receiver's state where a mutation must be built against it (the alive-counter
    reference of ``counter`` and ``range``), so it must be consumed one frame at a time, each
    frame fed before the next is asked for.
    """

    def __init__(self, rng: random.Random, contract: Contract, carrier: Carrier, receiver, last_tx: list) -> None:
        self.rng = rng
        self.c = contract
        self.carrier = carrier
        self.receiver = receiver
        self.last_tx = last_tx  # the ECU's latest output frames (shared with the driver)
        self.lap = 0
        self.prev_t: float | None = None  # stamp of the last frame yielded
        self._tables = {}
        for consumed in (False, True):
            cum, acc = [], 0.0
            for kind, p, only_consumed in OPS:
                if only_consumed and not consumed:
                    continue
                acc += p
                cum.append((acc, kind))
            self._tables[consumed] = cum
        self._handlers: dict[str, Callable] = {
            k: getattr(self, "_op_" + _OP_NAMES.get(k, k)) for k, _, _ in OPS if k != "reorder"
        }
        self._has_states = callable(getattr(receiver, "message_states", None))
        self._unknown_ids = [i for i in range(0x800) if i not in contract.known]

    # -- stream
    def __iter__(self) -> Iterator[tuple[str, object]]:
        i = 0
        offset = 0.0
        while True:
            f = self.carrier.get(i)
            if f is None:
                offset += self.carrier.lap_period()
                self.lap += 1
                i = 0
                continue
            if offset:
                f = replace(f, timestamp=f.timestamp + offset)
            msg = self.c.msgs.get(f.arbitration_id) if not f.is_extended_id else None
            consumed = msg is not None and msg.consumed
            u = self.rng.random()
            kind = None
            for acc, k in self._tables[consumed]:
                if u < acc:
                    kind = k
                    break
            if kind == "reorder":
                window = self._window(i, offset)
                if window is not None:
                    for fr in window:
                        yield self._emit("reorder", fr)
                    i += len(window)
                    continue
                kind = None
            if kind is None:
                yield self._emit("valid", f)
            else:
                for k, fr in self._handlers[kind](f, msg):
                    yield self._emit(k, fr)
            i += 1

    def _emit(self, kind: str, frame) -> tuple[str, object]:
        self.prev_t = frame.timestamp
        return kind, frame

    def _window(self, i: int, offset: float):
        rng = self.rng
        w = rng.randint(2, 6)
        frames = [self.carrier.get(i + j) for j in range(w)]
        if frames[-1] is None:
            return None  # not across the end of a lap
        if offset:
            frames = [replace(f, timestamp=f.timestamp + offset) for f in frames]
        order = list(range(w))
        while order == sorted(order):
            rng.shuffle(order)
        return [replace(frames[order[j]], timestamp=frames[j].timestamp) for j in range(w)]

    def _last_counter(self, msg: _Msg):
        """The receiver's alive-counter reference of ``msg`` now; ``...`` if it cannot be known."""
        if not self._has_states:
            return ...
        return self.receiver.message_states()[msg.name]["last_counter"]

    # -- payload corruption (replace the carrier)
    def _op_flip1(self, f, msg):
        return [("flip1", replace(f, data=_flip(f.data, (self.rng.randrange(8 * len(f.data)),))))]

    def _op_flip2(self, f, msg):
        return [("flip2", replace(f, data=_flip(f.data, self.rng.sample(range(8 * len(f.data)), 2))))]

    def _op_flipn(self, f, msg):
        k = self.rng.randint(3, 16)
        return [("flip3+", replace(f, data=_flip(f.data, self.rng.sample(range(8 * len(f.data)), k))))]

    def _op_burst(self, f, msg):
        rng = self.rng
        n = rng.randint(2, 8)
        start = rng.randint(8, 8 * len(f.data) - n)  # within bytes 1..7
        bits = [start, start + n - 1] + [start + j for j in range(1, n - 1) if rng.random() < 0.5]
        return [("burst", replace(f, data=_flip(f.data, bits)))]

    def _op_dlc(self, f, msg):
        rng = self.rng
        if rng.random() < 0.75:
            data = f.data[: rng.randrange(len(f.data))]
        else:
            data = f.data + rng.randbytes(rng.randint(1, 7))
        return [("dlc", replace(f, data=data))]

    # The random draws of every operation come before anything the ECU's state decides (here the
    # counter reference, in ``own`` its last output), so that which carrier frames are mutated,
    # and how, does not depend on the ECU: the same seed gives the same mutations to any ECU.
    def _op_range(self, f, msg):
        # Built against the receiver's counter reference, so that the frame passes length, CRC and
        # counter and fails on its range alone; only with no tick between the previous frame and
        # this one (same stamp), since a tick's timeout drops the reference.
        rng = self.rng
        if not msg.out_of_range:
            return [("valid", f)]  # a message whose signals all fill their bits: no raw value is out of range
        start, length, _signed, intervals = rng.choice(msg.out_of_range)
        lo, hi = rng.choice(intervals)
        raw = (lo, hi, rng.randint(lo, hi))[rng.randrange(3)]
        if f.timestamp != self.prev_t:
            return [("valid", f)]
        last = self._last_counter(msg)
        if last is ...:
            return [("valid", f)]
        counter = f.data[1] & 0x0F if last is None else (last + 1) % 16
        return [("range", replace(f, data=_protect(msg.spec, _set_bits(f.data, start, length, raw), counter)))]

    def _op_counter(self, f, msg):
        rng = self.rng
        delta = 0 if rng.random() < 0.4 else rng.randint(msg.spec.max_delta_counter + 1, 15)
        if f.timestamp != self.prev_t:
            return [("valid", f)]
        last = self._last_counter(msg)
        if last is ... or last is None:
            return [("valid", f)]  # no reference: any counter is accepted
        return [("counter", replace(f, data=_protect(msg.spec, f.data, (last + delta) % 16)))]

    def _op_duplicate(self, f, msg):
        return [("valid", f), ("duplicate", f)]

    def _op_id_flip(self, f, msg):
        return [("id_flip", replace(f, arbitration_id=f.arbitration_id ^ (1 << self.rng.randrange(11))))]

    def _op_ext_id(self, f, msg):
        return [("ext_id", replace(f, is_extended_id=True))]

    # -- other frames on the bus (inserted next to the carrier)
    def _op_fd(self, f, msg):
        rng = self.rng
        v = rng.randrange(4)
        if v == 0:  # the carrier as an FD frame, instead of the classic one
            return [("fd", replace(f, is_fd=True))]
        if v == 1:  # an FD copy after the classic frame
            return [("valid", f), ("fd", replace(f, is_fd=True))]
        if v == 2:  # the carrier's id and payload, padded to an FD length
            n = rng.choice(FD_LENGTHS)
            fd = replace(f, data=f.data + rng.randbytes(n - len(f.data)), is_fd=True)
        else:  # a random FD frame
            n = rng.choice(FD_LENGTHS + tuple(range(9)))
            fd = replace(f, arbitration_id=rng.randrange(0x800), data=rng.randbytes(n), is_fd=True)
        return [("fd", fd), ("valid", f)]

    def _op_remote(self, f, msg):
        rng = self.rng
        v = rng.randrange(4)
        ident = f.arbitration_id if v < 2 else rng.randrange(0x800)
        data = f.data if v == 1 else (bytes(8) if v == 3 else b"")  # some drivers hand data over anyway
        return [("remote", replace(f, arbitration_id=ident, data=data, is_remote_frame=True)), ("valid", f)]

    def _op_error(self, f, msg):
        rng = self.rng
        v = rng.randrange(3)
        if v == 0:
            err = replace(f, is_error_frame=True)  # a carrier's id and payload, flagged as error frame
        else:
            err = replace(
                f,
                arbitration_id=rng.randrange(0x800) if v == 1 else 0,
                data=rng.randbytes(rng.randint(0, 8)),
                is_error_frame=True,
            )
        return [("error", err), ("valid", f)]

    def _op_random_id(self, f, msg):
        rng = self.rng
        ext = rng.random() < 0.2
        fr = replace(
            f,
            arbitration_id=rng.randrange(1 << 29) if ext else rng.randrange(0x800),
            is_extended_id=ext,
            data=rng.randbytes(rng.randint(0, 8)),
        )
        return [("random_id", fr), ("valid", f)]

    def _op_own(self, f, msg):
        u = self.rng.random()
        if not self.last_tx:
            return [("valid", f)]
        tx = self.last_tx[int(u * len(self.last_tx))]
        return [("own", replace(tx, timestamp=f.timestamp)), ("valid", f)]

    def _op_flood(self, f, msg):
        rng = self.rng
        n = rng.randint(20, 200)
        consumed = msg is not None and msg.consumed
        v = rng.randrange(5 if consumed else 3)
        if v == 0:  # one unknown id
            ident = rng.choice(self._unknown_ids)
            frames = [replace(f, arbitration_id=ident, data=rng.randbytes(8)) for _ in range(n)]
        elif v == 1:  # the highest priority, id 0
            frames = [replace(f, arbitration_id=0, data=rng.randbytes(rng.randint(0, 8))) for _ in range(n)]
        elif v == 2:  # a DBC message the ECU does not consume
            m = rng.choice(self.c.not_consumed)
            frames = [replace(f, arbitration_id=m.frame_id, data=rng.randbytes(m.length)) for _ in range(n)]
        elif v == 3:  # a babbling sender: the carrier frame over and over (repeated counter)
            return [("valid", f)] + [("flood", f)] * n
        else:  # single-bit flips of the carrier
            nbits = 8 * len(f.data)
            return [("valid", f)] + [
                ("flood", replace(f, data=_flip(f.data, (rng.randrange(nbits),)))) for _ in range(n)
            ]
        return [("flood", fr) for fr in frames] + [("valid", f)]


# --------------------------------------------------------------------------- the driver
def _flatten(d: dict, out: dict | None = None) -> dict[str, int]:
    out = {} if out is None else out
    for k, v in d.items():
        if isinstance(v, dict):
            _flatten(v, out)
        elif isinstance(v, int) and not isinstance(v, bool):
            out[k] = v
    return out


def _snapshotter(receiver) -> Callable[[], dict[str, int]]:
    """The receiver's frame counts, flat: ``counts``, plus what only ``report()`` has (e.g. ``fd``)."""
    counts = getattr(receiver, "counts", None)
    report = _flatten(receiver.report())
    if not isinstance(counts, dict):
        return lambda: _flatten(receiver.report())
    extra = set(report) - set(counts)
    if not extra:
        return lambda: receiver.counts
    return lambda: {**receiver.counts, **{k: v for k, v in _flatten(receiver.report()).items() if k in extra}}


@dataclass
class FuzzResult:
    frames: int
    seed: int
    scenario: str
    per_kind: dict[str, Counter]  # kind -> count name -> frames (plus "frames")
    unexpected: dict[str, Counter]  # kind -> count name -> frames counted against the expectation
    exceptions: Counter  # kind -> exceptions
    miscounted: Counter  # kind -> runs of frames whose counts moved by other than their number of frames
    tracebacks: list[str]
    detections: list[dict]  # suspension DTC episodes
    other_dtcs: list[dict]  # U-code episodes
    c_test_failed: int  # C-code DTC status changes with testFailed (confirmed or not)
    receiver_counts: dict[str, int]  # final, flat
    counted: int  # frames the receiver counted (every count but timeout)
    count_keys: tuple[str, ...]
    laps: int
    power_cycles: int
    ticks: int
    valid_samples: int
    all_valid_samples: int
    loop_s: float
    plant_s: float
    setup_s: float

    @property
    def n_exceptions(self) -> int:
        return sum(self.exceptions.values())

    @property
    def n_suspension_dtcs(self) -> int:
        return len(self.detections)

    def rejected(self, kind: str) -> int:
        c = self.per_kind.get(kind, Counter())
        return sum(c[k] for k in REJECTED)

    def accepted(self, kind: str) -> int:
        return self.per_kind.get(kind, Counter())[ACCEPTED]

    @property
    def flip1(self) -> tuple[int, int]:
        """(single-bit flips fed, of them rejected)."""
        return self.per_kind.get("flip1", Counter())["frames"], self.rejected("flip1")

    @property
    def fps(self) -> float:
        return self.frames / self.loop_s if self.loop_s > 0 else math.inf

    @property
    def ok(self) -> bool:
        n, r = self.flip1
        return self.n_exceptions == 0 and self.n_suspension_dtcs == 0 and n > 0 and r == n


def run(
    frames: int = DEFAULT_FRAMES,
    seed: int = DEFAULT_SEED,
    scenario: Path | str = DEFAULT_SCENARIO,
    progress: Callable[[int, int, float], None] | None = None,
) -> FuzzResult:
    """Feed ``frames`` frames (carrier and mutations) to a fresh ECU; the counts of what happened."""
    from ecu_fdi.contract.dbc import ECU_NODE, default_database
    from ecu_fdi.core.dtc import dtc_to_str
    from ecu_fdi.core.ecu import Ecu, FrameTicker
    from ecu_fdi.shell.verdict import DtcMonitor

    t_setup = time.perf_counter()
    db = default_database()
    carrier = Carrier(Path(scenario), db)
    ecu = Ecu(db=db)
    ticker = FrameTicker(ecu)
    monitor = DtcMonitor(db)
    receiver = ecu.receiver
    snap = _snapshotter(receiver)
    last_tx: list = []
    mutator = Mutator(random.Random(seed), Contract(db, ECU_NODE), carrier, receiver, last_tx)
    setup_s = time.perf_counter() - t_setup - carrier.plant_s

    per_kind: dict[str, Counter] = {k: Counter() for k in KINDS}
    unexpected: dict[str, Counter] = {k: Counter() for k in KINDS}
    exceptions: Counter = Counter()
    miscounted: Counter = Counter()
    tracebacks: list[str] = []
    c_failed = 0
    valid_samples = all_valid = 0
    names = [n for n, s in (receiver.message_states().items() if mutator._has_states else ())]

    def handle(outs) -> None:
        nonlocal c_failed
        for o in outs:
            if o.frames:
                last_tx[:] = o.frames
                for f in o.frames:
                    try:
                        monitor.on_frame(f)
                    except Exception:  # noqa: BLE001 - the bench's decoder is under test too
                        exceptions["(monitor)"] += 1
                        if len(tracebacks) < 5:
                            tracebacks.append(f"monitor, output frame {f}:\n{traceback.format_exc()}")
            for ev in o.events:
                if ev.status & 0x01 and dtc_to_str(ev.dtc)[0] == "C":
                    c_failed += 1

    def close(kind: str, n: int, before: dict, after: dict) -> None:
        stats = per_kind[kind]
        stats["frames"] += n
        expect = KINDS[kind][1]
        moved = 0
        for k, v in after.items():
            d = v - before.get(k, 0)
            if d and k not in NOT_FRAMES:
                stats[k] += d
                moved += d
                if expect is NOT_ACCEPTED:
                    if k == ACCEPTED:
                        unexpected[kind][k] += d
                elif expect is not None and k not in expect:
                    unexpected[kind][k] += d
        if moved != n:
            miscounted[kind] += 1

    plant_before = carrier.plant_s
    t0 = time.perf_counter()
    t_report = t0
    cur_kind, cur_n = None, 0
    before = snap()
    stream = iter(mutator)
    for index in range(frames):
        kind, frame = next(stream)
        if kind != cur_kind:
            if cur_kind is not None:
                after = snap()
                close(cur_kind, cur_n, before, after)
                before = after
            cur_kind, cur_n = kind, 0
        cur_n += 1
        try:
            outs = ticker.feed(frame)
        except Exception:  # noqa: BLE001 - counting them is the point
            exceptions[kind] += 1
            if len(tracebacks) < 5:
                tracebacks.append(f"frame {index} ({kind}): {frame}\n{traceback.format_exc()}")
            outs = ()
        if kind in PER_FRAME:
            after = snap()
            close(kind, 1, before, after)
            before, cur_kind = after, None
        if outs:
            handle(outs)
        if index & 0x1FF == 0x1FF:
            if names:
                states = receiver.message_states()
                valid_samples += 1
                all_valid += all(states[n]["state"] == "VALID" and not states[n]["timed_out"] for n in names)
            if progress is not None and index & 0x1FFF == 0x1FFF:
                now = time.perf_counter()
                if now - t_report >= PROGRESS_EVERY_S:
                    t_report = now
                    progress(index + 1, frames, now - t0 - (carrier.plant_s - plant_before))
    if cur_kind is not None:
        close(cur_kind, cur_n, before, snap())
    try:
        last = ticker.finish()
        if last is not None:
            handle((last,))
    except Exception:  # noqa: BLE001
        exceptions["(finish)"] += 1
        tracebacks.append(f"finish:\n{traceback.format_exc()}")
    loop_s = time.perf_counter() - t0 - (carrier.plant_s - plant_before)

    final = snap()
    return FuzzResult(
        frames=frames,
        seed=seed,
        scenario=str(scenario),
        per_kind=per_kind,
        unexpected=unexpected,
        exceptions=exceptions,
        miscounted=miscounted,
        tracebacks=tracebacks,
        detections=monitor.detections(),
        other_dtcs=monitor.other_dtcs(),
        c_test_failed=c_failed,
        receiver_counts=final,
        counted=sum(v for k, v in final.items() if k not in NOT_FRAMES),
        count_keys=tuple(final),
        laps=mutator.lap + 1,
        power_cycles=len(ticker.power_cycles),
        ticks=ticker.ticks,
        valid_samples=valid_samples,
        all_valid_samples=all_valid,
        loop_s=loop_s,
        plant_s=carrier.plant_s,
        setup_s=setup_s,
    )


# --------------------------------------------------------------------------- the report
def pct(num: int, den: int) -> str:
    """A percentage that never rounds up to 100 when something is missing."""
    if den == 0:
        return "n/a"
    if num == den:
        return "100"
    return f"{math.floor(num / den * 1e6) / 1e4:.4f}"


def _expect_text(expect) -> str:
    if expect is None:
        return "-"
    if expect is NOT_ACCEPTED:
        return NOT_ACCEPTED
    return "/".join(sorted(expect))


def report_lines(r: FuzzResult) -> list[str]:
    """The printed report; the last line is the summary line of the module docstring."""
    lines = []
    ignored_keys = [k for k in r.count_keys if k not in (ACCEPTED, *REJECTED, *NOT_FRAMES)]
    head = (
        f"{'kind':<10} {'frames':>8} {'accepted':>8} {'rejected':>8} {'crc':>7} {'counter':>7} "
        f"{'range':>6} {'dlc':>6} {'ignored':>8} {'exc':>4}  {'expect':<13} unexpected"
    )
    lines.append(
        f"fuzz: seed {r.seed}, {r.frames} frames, carrier {Path(r.scenario).name} "
        f"({r.laps} lap{'s' if r.laps != 1 else ''}, {r.power_cycles} power cycles between laps), "
        f"{r.ticks} ticks"
    )
    lines.append(head)
    lines.append("-" * len(head))
    tot = Counter()
    mutated = 0
    for kind, (_, expect) in KINDS.items():
        c = r.per_kind[kind]
        if not c["frames"] and not r.exceptions[kind]:
            continue
        ign = sum(c[k] for k in ignored_keys)
        unexp = r.unexpected[kind]
        unexp_text = "0" if not unexp else ", ".join(f"{v} {k}" for k, v in sorted(unexp.items()))
        if expect is None:
            unexp_text = ""
        lines.append(
            f"{kind:<10} {c['frames']:>8} {c[ACCEPTED]:>8} {r.rejected(kind):>8} {c['crc']:>7} "
            f"{c['counter']:>7} {c['range']:>6} {c['dlc']:>6} {ign:>8} {r.exceptions[kind]:>4}  "
            f"{_expect_text(expect):<13} {unexp_text}"
        )
        tot.update(c)
        tot["ignored"] += ign
        if kind != "valid":
            mutated += c["frames"]
    lines.append("-" * len(head))
    lines.append(
        f"{'total':<10} {tot['frames']:>8} {tot[ACCEPTED]:>8} {sum(tot[k] for k in REJECTED):>8} "
        f"{tot['crc']:>7} {tot['counter']:>7} {tot['range']:>6} {tot['dlc']:>6} {tot['ignored']:>8} "
        f"{r.n_exceptions:>4}"
    )
    lines.append(
        f"mutations: {mutated} of {r.frames} frames ({100 * mutated / max(r.frames, 1):.1f} %); "
        f"ignored = {' + '.join(ignored_keys)}: " + ", ".join(f"{k} {tot[k]}" for k in ignored_keys)
    )
    for kind in ("flip3+", "fd", "random_id"):
        if r.accepted(kind):
            why = {
                "flip3+": "CRC-8 collisions, delivered to the core (E2E's residual error rate)",
                "fd": "CAN FD frames counted as classic frames by the receiver",
                "random_id": "random payloads that passed CRC, counter and ranges",
            }[kind]
            lines.append(f"note: {r.accepted(kind)} {kind} frames accepted: {why}")
    lines.append(f"receiver: {', '.join(f'{k} {v}' for k, v in r.receiver_counts.items())}")
    ok_count = "yes" if r.counted == r.frames else f"NO ({r.counted} counts for {r.frames} frames)"
    if r.miscounted:
        ok_count += "; NO for " + ", ".join(f"{v} runs of {k}" for k, v in r.miscounted.items())
    lines.append(f"receiver counted every frame exactly once: {ok_count} (single-bit flips checked one by one)")
    bad = {k: v for k, v in r.unexpected.items() if v and KINDS.get(k, (None, None))[1] is not None}
    if bad:
        lines.append("UNEXPECTED: " + "; ".join(f"{k}: {dict(v)}" for k, v in bad.items()))
    if r.valid_samples:
        lines.append(
            f"E2E: every consumed message VALID and in time at "
            f"{100 * r.all_valid_samples / r.valid_samples:.1f} % of {r.valid_samples} samples"
        )
    lines.append(
        f"DTCs: {r.n_suspension_dtcs} suspension episodes, {r.c_test_failed} C-code testFailed "
        f"changes, {len(r.other_dtcs)} communication/ECU episodes"
        + (f" ({', '.join(sorted({d['dtc'] for d in r.other_dtcs}))})" if r.other_dtcs else "")
    )
    for d in r.detections:
        lines.append(f"  SUSPENSION DTC {d['dtc']} {'/'.join(d['candidates'])} at {d['detected_s']} s")
    if r.exceptions:
        lines.append("exceptions: " + ", ".join(f"{k} {v}" for k, v in r.exceptions.items()))
    lines.append(f"time: fuzz loop {r.loop_s:.1f} s, plant {r.plant_s:.1f} s, ECU setup {r.setup_s:.1f} s")
    n, rej = r.flip1
    lines.append(
        f"fuzz: {r.frames} frames, {r.n_exceptions} exceptions, {r.n_suspension_dtcs} suspension DTCs, "
        f"{pct(rej, n)} % single-bit flips rejected, {r.fps:.0f} frames/s"
    )
    return lines


def main(argv: list[str] | None = None) -> int:
    legend = "\n".join(
        f"  {k:<10} {what}" + (f" (expect: {_expect_text(e)})" if e is not None else "")
        for k, (what, e) in KINDS.items()
    )
    ap = argparse.ArgumentParser(
        description="Drive mutated CAN frames through the ECU's receive path and core; exit 1 unless there is "
        "no exception, no suspension DTC and every single-bit flip is rejected.",
        epilog=f"kinds of frame in the table:\n{legend}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--frames",
        type=int,
        default=DEFAULT_FRAMES,
        help=f"frames to feed, carrier and mutations (default {DEFAULT_FRAMES:_}; at least 1000)",
    )
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"mutation seed (default {DEFAULT_SEED})")
    ap.add_argument(
        "--scenario",
        type=Path,
        default=DEFAULT_SCENARIO,
        help="the healthy drive the mutations ride on (default scenarios/nominal.toml)",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ap.add_argument("--debug", action="store_true", help="a traceback for errors of the input")
    args = ap.parse_args(argv)
    if args.frames < 1000:
        ap.error(f"--frames: expected at least 1000, got {args.frames}")
    progress = None
    if not args.quiet and args.frames >= PROGRESS_MIN_FRAMES:

        def progress(done: int, total: int, elapsed: float) -> None:
            rate = done / elapsed if elapsed > 0 else 0.0
            eta = (total - done) / rate if rate > 0 else math.inf
            print(
                f"fuzz: {done}/{total} frames ({100 * done / total:.0f} %), {rate:.0f} frames/s, ETA {eta:.0f} s",
                file=sys.stderr,
                flush=True,
            )

    from ecu_fdi.contract.errors import FdiError

    try:
        result = run(args.frames, args.seed, args.scenario, progress)
    except (FdiError, OSError) as exc:  # a scenario that does not load: bad input, not a finding
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for tb in result.tracebacks:
        print(tb, file=sys.stderr)
    print("\n".join(report_lines(result)), flush=True)
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
