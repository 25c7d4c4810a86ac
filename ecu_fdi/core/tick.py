"""The data that crosses the boundary of the pure fixed-step core, once per tick.

``Receiver.tick_input(t)`` (``ecu_fdi/core/rx.py``) produces a :class:`TickInput`;
``DiagnoserCore.step(TickInput) -> TickOutput`` (``ecu_fdi/core/diagnoser.py``) consumes
it. Live operation, offline replay and the tests all drive the core through these two
records.

Channels are DBC signal names; their order is ``ecu_fdi.contract.names.CHANNELS``. Sensor
nodes are DBC node names; their order is ``ecu_fdi.contract.names.SENSOR_NODES``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ecu_fdi.contract.frame import Frame

if TYPE_CHECKING:
    from ecu_fdi.core.baseline import Baseline
    from ecu_fdi.core.load import LoadEstimate


class NodeStatus(enum.IntEnum):
    """Communication status of one sensor node, as seen by the receive path."""

    OK = 0  # every message of the node is VALID and fresh enough
    MISSING = 1  # no data yet, or a message timed out (DTC failure type 0x87)
    INVALID = 2  # data arrives but its E2E state is INVALID (DTC failure type 0x81)


@dataclass(frozen=True, slots=True)
class TickInput:
    """What the receive path hands the core at one tick."""

    t: float  # tick time in s (simulated, frame or monotonic clock; the core never reads a clock)
    values: np.ndarray  # (len(CHANNELS),) float64: latest valid sample, NaN if none yet
    fresh: np.ndarray  # (len(CHANNELS),) bool: a new valid sample arrived since the last tick
    valid: np.ndarray  # (len(CHANNELS),) bool: the channel's message is VALID and not timed out
    node_status: np.ndarray  # (len(SENSOR_NODES),) int8 of NodeStatus
    overrun: bool = False  # the live shell missed the previous deadline
    rx_counts: tuple[int, int, int] = (0, 0, 0)  # frames so far: unknown id, not consumed, rejected
    tx_failed: int = 0  # frames the shell could not send so far (full TX queue)
    # commands accepted since the last tick, in arrival order: (message name, raw signal values)
    commands: tuple[tuple[str, dict[str, float]], ...] = ()


@dataclass(frozen=True, slots=True)
class DtcEvent:
    """A DTC whose UDS status byte changed at this tick."""

    dtc: int  # 24-bit DTC
    status: int  # UDS status byte after the change
    previous: int  # UDS status byte before the change
    est_change: float  # estimated relative change (0.0 if not a component fault)
    candidates: tuple[str, ...]  # components (from COMPONENTS); () for comm/ECU DTCs


@dataclass(frozen=True, slots=True)
class TickOutput:
    """What the core returns from one tick."""

    tick: int
    t: float
    residuals: np.ndarray  # (7,) Res1..Res7 (m/s for 1..4, N for 5..7), matched-filtered
    thresholds: np.ndarray  # (7,) current adaptive thresholds, same units
    alarms: np.ndarray  # (7,) bool
    completed: np.ndarray  # (7,) bool: False = test not completed (no verdict this tick)
    estimates: np.ndarray  # (8,) estimated relative change per component, NaN if none
    events: tuple[DtcEvent, ...]  # DTC status changes at this tick
    frames: tuple[Frame, ...]  # frames the ECU transmits at this tick (counter and CRC set)
    load: LoadEstimate | None = None  # this trip's load estimate once ready ([load] enabled), else None
    learning: np.ndarray | None = None  # (11,) baseline learning progress while learning, else None
    store_baseline: Baseline | None = None  # a baseline adopted at this tick: the shell stores it durably
    erase_baseline: bool = False  # the learned baseline was cleared at this tick: the shell erases it
    stat: np.ndarray | None = None  # (7,) normalised test statistics (> 1 significant), NaN if not completed
