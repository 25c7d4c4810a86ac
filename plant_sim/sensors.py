"""The sensor model: exact plant outputs -> noisy, biased, clipped, quantised, E2E-protected frames.

Everything about the frames comes from the DBC: the sensor messages are those sent by
the sensor nodes (``ecu_fdi.contract.names.SENSOR_NODES``: CORNER_*, BMU, PTS); their ids, signal
layouts, scaling, ranges and cycle times (``GenMsgCycleTime``) are read from it.

Timing. Samples are taken on a common grid whose period is the greatest common divisor
of the sensor cycle times (5 ms in the shipped DBC). Sample ``k`` is at ``t = k * base``;
a message of cycle time ``T`` is sent at every sample with ``k % (T / base) == 0``, so
all 5 ms messages go out at the same instants and the 10 ms ones every other instant,
all starting at t = 0.

Measurement of one signal at one sample (vectorised over a block of samples)::

    v   = y_exact + bias + sigma * n,     n ~ N(0, 1) from a seeded numpy Generator
    raw = clip(round((v - offset) / scale), raw_min, raw_max)   # DBC range and bit width
    q   = raw * scale + offset                                   # what the ECU decodes

The noise stream is drawn in sample order, one row of standard normals per sample over
all signals (sent or not), so a seed gives the same frames however the caller chunks
the simulation.

Sensor faults (:class:`SensorFault`, ``docs/plant.md#sensor-faults``). A fault of one
signal is active on the samples with ``onset_s <= t < end_s`` (t = k * base, from the
integer index) and changes the measurement of that signal as a faulty sensor would::

    gain     v = (1 + size) y_exact + bias + sigma n      size relative (0.05 = 5 % high)
    offset   v = y_exact + size + bias + sigma n          size in the signal's unit
    drift    v = y_exact + size (t - onset_s) + bias + sigma n    size in unit/s
    stuck    raw = the raw value of the fault's first sample, held    (size unused)
    dropout  raw = the signal-not-available value (SNA)              (size unused)

Faults of one signal combine in that order (gain, offset and drift add up; stuck holds
what they gave at its first sample; dropout overrides everything). The first faulty
sample of a stuck is the first sample at or after ``onset_s``: it holds what the sensor
measured there (noise included), so the held value is the same however the simulation
is chunked. A dropout is a sensor element that has failed while its node keeps sending:
the node reports the signal as not available with the raw value just outside the DBC
range (the bit width's most negative value for a signed signal, ``0x8000`` for a 16-bit
one; the all-ones value for an unsigned one), in a frame whose CRC and counter are good.
The receiver's range check rejects such a frame (``docs/contract.md``), so the whole
message (both signals of a corner module) is lost to the ECU while it lasts, exactly as
for corrupt data. With no fault the frames are bit for bit those of a model without
faults.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from cantools.database.can import Database, Message

from ecu_fdi.contract.dbc import cycle_time_s, raw_limits
from ecu_fdi.contract.e2e import COUNTER_MODULO, COUNTER_SIGNAL, CRC_SIGNAL, Protector
from ecu_fdi.contract.errors import ConfigError, ContractError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import SENSOR_NODES
from plant_sim.packing import ChunkPacker, pack_layout

_E2E_SIGNALS = (CRC_SIGNAL, COUNTER_SIGNAL)
_NOISE_BLOCK = 512  # rows of standard normals drawn at a time


#: Kinds of sensor fault, in the order they combine on one signal.
SENSOR_FAULT_KINDS: tuple[str, ...] = ("gain", "offset", "drift", "stuck", "dropout")


@dataclass(frozen=True, slots=True)
class SensorFault:
    """A fault of one measured signal over ``[onset_s, end_s)`` (see the module docstring)."""

    signal: str  # DBC signal name of a sensor message
    kind: str  # one of SENSOR_FAULT_KINDS
    size: float = 0.0  # gain: relative; offset: unit; drift: unit/s; stuck, dropout: unused
    onset_s: float = 0.0
    end_s: float = math.inf

    def __post_init__(self) -> None:
        if self.kind not in SENSOR_FAULT_KINDS:
            raise ConfigError(
                f"sensor fault of {self.signal}: kind: expected one of {', '.join(SENSOR_FAULT_KINDS)}, "
                f"got {self.kind!r}"
            )
        if not math.isfinite(self.size):
            raise ConfigError(f"sensor fault of {self.signal}: size: expected a finite number, got {self.size}")
        if self.kind == "gain" and self.size <= -1.0:
            raise ConfigError(f"sensor fault of {self.signal}: size: expected a gain error > -1, got {self.size}")
        if not (self.onset_s >= 0.0 and self.end_s > self.onset_s):
            raise ConfigError(
                f"sensor fault of {self.signal}: expected 0 <= onset_s < end_s, got {self.onset_s}..{self.end_s}"
            )


def sna_raw(lo: float, hi: float, length: int, signed: bool) -> int:
    """The raw signal-not-available value of a signal: just outside its DBC range ``[lo, hi]``
    (raw units), the bit width's most negative value (signed) or all ones (unsigned)."""
    value = -(2 ** (length - 1)) if signed else 2**length - 1
    if lo <= value <= hi:
        raise ContractError(
            f"signal-not-available: expected a DBC range that leaves the raw value {value} free, got {lo}..{hi}"
        )
    return value


def sensor_messages(db: Database) -> list[Message]:
    """The DBC's sensor messages (sent by a sensor node), in DBC order; each must be cyclic."""
    messages = [m for m in db.messages if set(m.senders) & set(SENSOR_NODES)]
    if not messages:
        raise ContractError(f"DBC: no message sent by any of {', '.join(SENSOR_NODES)}")
    for m in messages:
        if cycle_time_s(m) is None:
            raise ContractError(f"DBC message {m.name}: expected a GenMsgCycleTime for a sensor message, got none")
    return messages


@dataclass(frozen=True, slots=True)
class _MessagePlan:
    """What the emitter needs per message, precomputed once."""

    name: str
    protector: Protector
    frame_id: int
    is_extended_id: bool
    divisor: int  # sent when k % divisor == 0
    signals: tuple[str, ...]
    columns: tuple[int, ...]  # columns of these signals in the measurement array


class SensorModel:
    """Samples exact outputs into quantised measurements and encodes them as frames.

    Parameters
    ----------
    db : the bus contract.
    sigma : 1-sigma noise per DBC signal name (SI); every sensor signal must be present.
    bias : constant bias per DBC signal name (SI); missing signals have no bias.
    seed : noise seed (``numpy.random.default_rng``).
    faults : sensor faults (:class:`SensorFault`); :meth:`set_faults` replaces them at run time.
    """

    def __init__(
        self,
        db: Database,
        sigma: Mapping[str, float],
        bias: Mapping[str, float] | None = None,
        seed: int = 0,
        faults: Iterable[SensorFault] = (),
    ) -> None:
        self.db = db
        messages = sensor_messages(db)
        cycles_ms = [int(round(m.cycle_time)) for m in messages]
        base_ms = math.gcd(*cycles_ms)
        #: period of the common sample grid, s (5 ms in the shipped DBC)
        self.base_period_s = base_ms / 1000.0
        self.base_period_ms = base_ms
        names: list[str] = []
        scale, offset, raw_lo, raw_hi, sna = [], [], [], [], []
        plans = []
        for m, cycle in zip(messages, cycles_ms, strict=True):
            cols = []
            sigs = []
            for s in m.signals:
                if s.name in _E2E_SIGNALS:
                    continue
                if s.is_multiplexer or s.multiplexer_ids:
                    raise ContractError(f"DBC message {m.name}: multiplexed sensor signal {s.name} is not supported")
                if s.name in names:
                    raise ContractError(f"DBC signal {s.name}: sent by two sensor messages")
                cols.append(len(names))
                sigs.append(s.name)
                names.append(s.name)
                scale.append(float(s.scale))
                offset.append(float(s.offset))
                lo, hi = (float(x) for x in raw_limits(s))
                raw_lo.append(lo)
                raw_hi.append(hi)
                try:
                    sna.append(float(sna_raw(lo, hi, s.length, s.is_signed)))
                except ContractError as exc:
                    raise ContractError(f"DBC signal {s.name}: {exc}") from None
            plans.append(
                _MessagePlan(
                    m.name,
                    Protector(db, m),
                    m.frame_id,
                    bool(m.is_extended_frame),
                    cycle // base_ms,
                    tuple(sigs),
                    tuple(cols),
                )
            )
        self.messages: tuple[_MessagePlan, ...] = tuple(plans)
        #: measured signals, in column order of :meth:`measure`
        self.signal_names: tuple[str, ...] = tuple(names)
        self.scale = np.array(scale)
        self.offset = np.array(offset)
        self.raw_lo = np.array(raw_lo)
        self.raw_hi = np.array(raw_hi)
        #: raw signal-not-available value per signal (a dropout)
        self.sna = np.array(sna)
        missing = [n for n in names if n not in sigma]
        if missing:
            raise ConfigError(f"sensor noise: expected a sigma for every sensor signal, missing {missing}")
        bias = dict(bias or {})
        unknown = sorted(set(bias) - set(names)) + sorted(set(sigma) - set(names))
        if unknown:
            raise ConfigError(
                f"sensor model: {unknown[0]!r} is not a signal of a sensor message of the DBC "
                f"(expected one of {', '.join(names)})"
            )
        self.sigma = np.array([float(sigma[n]) for n in names])
        self.bias = np.array([float(bias.get(n, 0.0)) for n in names])
        self._noisy = bool(np.any(self.sigma > 0.0))
        self._rng = np.random.default_rng(seed)
        self._noise = np.zeros((0, len(names)))
        self._noise_k0 = 0  # sample index of row 0 of self._noise
        self.frames_sent = {p.name: 0 for p in self.messages}
        self._faults: tuple[SensorFault, ...] = ()
        self._held: dict[SensorFault, tuple[int, float]] = {}  # stuck: (first sample, raw value held)
        self.set_faults(faults)
        layout = pack_layout(
            messages,
            [p.protector.spec for p in plans],
            [p.divisor for p in plans],
            [p.columns for p in plans],
            [p.signals for p in plans],
        )
        #: the compiled packer of :meth:`chunk_frames` (None: a DBC layout it does not support, cantools then)
        self.packer = (
            None
            if layout is None
            else ChunkPacker(layout, [p.frame_id for p in plans], [p.is_extended_id for p in plans], base_ms)
        )

    # ---- faults --------------------------------------------------------------------------
    @property
    def faults(self) -> tuple[SensorFault, ...]:
        return self._faults

    def set_faults(self, faults: Iterable[SensorFault]) -> None:
        """The sensor faults from now on (held values of stuck faults that stay are kept)."""
        faults = tuple(faults)
        for f in faults:
            if f.signal not in self.signal_names:
                raise ConfigError(
                    f"sensor fault: signal: expected a signal of a sensor message of the DBC "
                    f"({', '.join(self.signal_names)}), got {f.signal!r}"
                )
        order = {k: i for i, k in enumerate(SENSOR_FAULT_KINDS)}
        self._faults = tuple(sorted(faults, key=lambda f: order[f.kind]))  # stable: the order they combine in
        self._held = {f: h for f, h in self._held.items() if f in self._faults}

    def _first_sample(self, t_s: float) -> int:
        """Index of the first sample at or after ``t_s``."""
        k = math.ceil(t_s * 1000.0 / self.base_period_ms - 1e-9)
        return max(k, 0)

    # ---- measurement ---------------------------------------------------------------------
    def _noise_rows(self, k0: int, n: int) -> np.ndarray:
        """Standard normals of samples k0..k0+n-1 (requests must not go back before an earlier k0)."""
        if k0 < self._noise_k0:
            raise ValueError(f"noise stream: sample {k0} was already dropped (stream at {self._noise_k0})")
        drop = k0 - self._noise_k0
        if drop:
            self._noise = self._noise[drop:]
            self._noise_k0 = k0
        short = n - len(self._noise)
        if short > 0:
            more = self._rng.standard_normal((max(short, _NOISE_BLOCK), len(self.signal_names)))
            self._noise = np.concatenate([self._noise, more]) if len(self._noise) else more
        return self._noise[:n]

    def measure(self, exact: np.ndarray, k0: int) -> np.ndarray:
        """Quantised measurements (n, n_signals) of exact values (n, n_signals) at samples k0..k0+n-1.

        Call it in sample order: a block that starts at or before a stuck fault's first
        sample (re)computes the value it holds; a later block holds the stored one.
        """
        faults = self._faults
        if faults:
            exact = np.array(exact, dtype=float)
            n = len(exact)
            k = np.arange(k0, k0 + n)
            t = k * self.base_period_ms / 1000.0  # as the frames' time stamps
            cols = {f: self.signal_names.index(f.signal) for f in faults}
            rows = {f: (t >= f.onset_s) & (t < f.end_s) for f in faults}
            for f in faults:
                j, on = cols[f], rows[f]
                if not on.any():
                    continue
                if f.kind == "gain":
                    exact[on, j] *= 1.0 + f.size
                elif f.kind == "offset":
                    exact[on, j] += f.size
                elif f.kind == "drift":
                    exact[on, j] += f.size * (t[on] - f.onset_s)
        v = exact + self.bias
        if self._noisy:
            v = v + self.sigma * self._noise_rows(k0, len(exact))  # y = y_exact + bias + sigma n
        raw = np.clip(np.rint((v - self.offset) / self.scale), self.raw_lo, self.raw_hi)  # DBC range, bit width
        if faults:
            for f in faults:
                j, on = cols[f], rows[f]
                if f.kind == "stuck":
                    first = self._first_sample(f.onset_s)
                    if k0 <= first < k0 + n:
                        self._held[f] = (first, float(raw[first - k0, j]))  # what it measured there
                    if on.any():
                        held = self._held.get(f)
                        if held is None:
                            raise ValueError(f"sensor fault {f}: its first sample {first} was never measured")
                        raw[on, j] = held[1]
                elif f.kind == "dropout":
                    raw[on, j] = self.sna[j]
        return raw * self.scale + self.offset  # the physical value the receiver decodes

    def exact_matrix(self, outputs: Mapping[str, np.ndarray], n: int) -> np.ndarray:
        """Stack the measured signals of an ``outputs`` dict into (n, n_signals)."""
        out = np.empty((n, len(self.signal_names)))
        for j, name in enumerate(self.signal_names):
            try:
                out[:, j] = outputs[name]
            except KeyError:
                raise ContractError(
                    f"plant outputs: expected signal {name} of the DBC, got {sorted(outputs)}"
                ) from None
        return out

    # ---- frames --------------------------------------------------------------------------
    def frames(self, k: int, t: float, row: list[float]) -> list[Frame]:
        """The frames due at sample ``k`` (time ``t``), encoded from one row of measurements.

        The reference encoder (cantools and the E2E protector, one frame at a time); it counts
        the frames as sent. :meth:`chunk_frames` gives the same frames for a block of samples.
        """
        out = []
        for plan in self.messages:
            if k % plan.divisor:
                continue
            values = {name: row[c] for name, c in zip(plan.signals, plan.columns)}
            # counter and CRC stamped by the E2E sender; measure() saturated every value to its DBC
            # range but a dropout's signal-not-available, which is meant to lie outside it
            data = plan.protector.encode(values, strict=False)
            out.append(Frame(t, plan.frame_id, data, plan.is_extended_id))
            self.frames_sent[plan.name] += 1
        return out

    def chunk_frames(self, k0: int, measured: np.ndarray) -> list[list[Frame]]:
        """The frames due at each of the samples k0..k0+n-1 of ``measured`` (n, n_signals), as
        :meth:`frames` would encode them one sample after the other from now on.

        Nothing is counted as sent: the alive counters continue from the protectors' and stay
        there until :meth:`mark_sent` says how many of the samples went out (a chunk may be
        cut short by a bench command).
        """
        if self.packer is not None:
            return self.packer.frames(measured, k0, [p.protector.counter for p in self.messages])
        counters = [p.protector.counter for p in self.messages]
        sent = dict(self.frames_sent)
        rows = measured.tolist()
        try:
            return [self.frames(k, k * self.base_period_ms / 1000.0, rows[k - k0]) for k in range(k0, k0 + len(rows))]
        finally:
            for p, c in zip(self.messages, counters, strict=True):
                p.protector.counter = c
            self.frames_sent = sent

    def mark_sent(self, k0: int, n: int) -> None:
        """Count the frames of samples k0..k0+n-1 as sent (alive counters and :attr:`frames_sent`)."""
        if n <= 0:
            return
        for p in self.messages:
            d = p.divisor
            count = (k0 + n - 1) // d - (k0 - 1) // d  # multiples of d in [k0, k0 + n - 1]
            p.protector.counter = (p.protector.counter + count) % COUNTER_MODULO
            self.frames_sent[p.name] += count
