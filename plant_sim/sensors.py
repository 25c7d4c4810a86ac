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
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from cantools.database.can import Database, Message

from ecu_fdi.contract.dbc import cycle_time_s, raw_limits
from ecu_fdi.contract.e2e import COUNTER_SIGNAL, CRC_SIGNAL, Protector
from ecu_fdi.contract.errors import ConfigError, ContractError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import SENSOR_NODES

_E2E_SIGNALS = (CRC_SIGNAL, COUNTER_SIGNAL)
_NOISE_BLOCK = 512  # rows of standard normals drawn at a time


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
    """

    def __init__(
        self, db: Database, sigma: Mapping[str, float], bias: Mapping[str, float] | None = None, seed: int = 0
    ) -> None:
        self.db = db
        messages = sensor_messages(db)
        cycles_ms = [int(round(m.cycle_time)) for m in messages]
        base_ms = math.gcd(*cycles_ms)
        #: period of the common sample grid, s (5 ms in the shipped DBC)
        self.base_period_s = base_ms / 1000.0
        self.base_period_ms = base_ms
        names: list[str] = []
        scale, offset, raw_lo, raw_hi = [], [], [], []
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
        """Quantised measurements (n, n_signals) of exact values (n, n_signals) at samples k0..k0+n-1."""
        v = exact + self.bias
        if self._noisy:
            v = v + self.sigma * self._noise_rows(k0, len(exact))  # y = y_exact + bias + sigma n
        raw = np.clip(np.rint((v - self.offset) / self.scale), self.raw_lo, self.raw_hi)  # DBC range, bit width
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
        """The frames due at sample ``k`` (time ``t``), encoded from one row of measurements."""
        out = []
        for plan in self.messages:
            if k % plan.divisor:
                continue
            values = {name: row[c] for name, c in zip(plan.signals, plan.columns)}
            data = plan.protector.encode(values)  # counter and CRC stamped by the E2E sender
            out.append(Frame(t, plan.frame_id, data, plan.is_extended_id))
            self.frames_sent[plan.name] += 1
        return out
