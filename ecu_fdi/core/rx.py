"""The diagnoser's receive path: DBC-driven frame checks, the AUTOSAR E2E state machine per
message, and the latest valid sample of every channel for the fixed-step core.

:class:`Receiver` gets every frame in arrival order (:meth:`Receiver.on_frame`) and hands
the core one :class:`~ecu_fdi.core.tick.TickInput` per tick (:meth:`Receiver.tick_input`).
It does no I/O and reads no clock: frame stamps and tick times are both ECU time
(:class:`~ecu_fdi.core.ecu.FrameClock`). Everything comes from the DBC, and a DBC without
the layout this code relies on is a :class:`ContractError` at construction. A rejected
frame updates nothing but the E2E bookkeeping, and data are published only while the
message is VALID. The checks in order, the state machine and its deviations from AUTOSAR,
timeouts and what a tick sees: ``docs/contract.md#receive-checks``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from cantools.database.can import Database, Message, Signal

from ecu_fdi.contract.codec import Layout
from ecu_fdi.contract.dbc import ECU_NODE, cycle_time_s, is_diagnostic, raw_limits
from ecu_fdi.contract.e2e import (
    COUNTER_MODULO,
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    E2ESpec,
    E2EStatus,
    check,
    counter_of,
    e2e_spec,
)
from ecu_fdi.contract.errors import ContractError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import CHANNELS, SENSOR_NODES
from ecu_fdi.core.calibration import RxConfig
from ecu_fdi.core.tick import NodeStatus, TickInput

#: Rejection reasons, in report order.
REASONS: tuple[str, ...] = ("crc", "counter", "timeout", "range", "gradient", "dlc")

_EFF = 0x80000000  # key bit for 29-bit ids, so that 0x110 standard and 0x110 extended differ


class SMState(enum.IntEnum):
    """AUTOSAR E2E_SMStateType (DEINIT is not needed: the machine exists from construction)."""

    NODATA = 0
    INIT = 1
    VALID = 2
    INVALID = 3


class PStatus(enum.IntEnum):
    """Profile-independent frame status in the window (AUTOSAR E2E_PCheckStatusType)."""

    NOTAVAILABLE = 0  # empty window slot
    OK = 1
    ERROR = 2
    REPEATED = 3
    WRONGSEQUENCE = 4


# Plain ints for the hot path (IntEnum comparisons are slower).
_NODATA, _INIT, _VALID, _INVALID = (int(s) for s in SMState)
_P_NA, _P_OK, _P_ERROR, _P_REPEATED, _P_WRONGSEQ = (int(s) for s in PStatus)
_E2E_ERROR = E2EStatus.ERROR
_E2E_REPEATED = E2EStatus.REPEATED
_E2E_WRONGSEQ = E2EStatus.WRONG_SEQUENCE


class _Slot:
    """Receive state of one consumed message (tables built once, state updated per frame)."""

    __slots__ = (
        # tables
        "name",
        "frame_id",
        "length",
        "spec",
        "unpack",
        "index",
        "ranges",
        "range_names",
        "chans",
        "channel_idx",
        "node",
        "cycle_s",
        "timeout_s",
        # state
        "last_counter",
        "last_valid_t",
        "timed_out",
        "new",
        "sm",
        "win",
        "win_i",
        "ok",
        "err",
        # counts
        "n_received",
        "n_crc",
        "n_counter",
        "n_range",
        "n_dlc",
        "n_timeout",
        "n_gradient",
        # gradient plausibility: (signal, max rate, noise band, scale, offset), the reference frame's values
        "grad",
        "ref_t",
        "ref",
        "ref_counter",
        # a command message: event-driven, no channels, no E2E state machine (see Receiver.on_frame)
        "command",
    )

    def __init__(
        self, message: Message, spec: E2ESpec, node: int, cycle_s: float | None, timeout_s: float | None, window: int
    ) -> None:
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.spec = spec
        #: ``unpack(data)``: the raw integers of every signal, in the DBC's signal order (what
        #: cantools' decode gives with decode_choices=False, scaling=False), from the message's
        #: precomputed layout (ecu_fdi.contract.codec); cantools itself for a float signal
        layout = Layout.of(message)
        if layout is not None:
            self.unpack: Callable[[bytes], tuple[Any, ...]] = layout.unpack
        else:
            names = tuple(sig.name for sig in message.signals)
            decode = message.decode_simple
            self.unpack = lambda data: tuple(decode(data, False, False)[n] for n in names)  # noqa: E731
        #: signal name -> its position in what unpack returns
        self.index = {sig.name: i for i, sig in enumerate(message.signals)}
        ranged = [sig for sig in message.signals if sig.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        #: (position, raw_lo, raw_hi) for every signal with a range, E2E bytes excluded (always in range)
        self.ranges = tuple((self.index[sig.name], *raw_limits(sig)) for sig in ranged)
        self.range_names = tuple(sig.name for sig in ranged)
        #: (position, channel index, scale, offset) for the signals the core consumes
        self.chans: tuple[tuple[int, int, float, float], ...] = ()
        self.channel_idx: tuple[int, ...] = ()
        self.node = node
        self.cycle_s = cycle_s
        self.timeout_s = timeout_s
        self.last_counter: int | None = None
        self.last_valid_t: float | None = None
        self.timed_out = False
        self.new = False
        self.sm = _NODATA
        self.win = [_P_NA] * window
        self.win_i = 0
        self.ok = 0
        self.err = 0
        self.n_received = self.n_crc = self.n_counter = self.n_range = self.n_dlc = self.n_timeout = 0
        self.n_gradient = 0
        self.grad: tuple[tuple[int, float, float], ...] = ()  # (position, max rate, noise band), raw units
        self.ref_t: float | None = None
        self.ref: list[float] = []  # the reference frame's raw values of the gradient-checked signals
        self.ref_counter = 0
        self.command = False


def _receivers(message: Message) -> set[str]:
    """Nodes that receive any signal of ``message`` (the DBC lists receivers per signal)."""
    out: set[str] = set()
    for sig in message.signals:
        out.update(sig.receivers)
    return out


class Receiver:
    """Receive path of one node (default the FDI ECU); the design: ``docs/contract.md#receive-checks``.

    ``on_frame(frame)`` for every frame in arrival order; ``tick_input(t)`` once per tick, after
    the frames stamped before ``t``.
    """

    def __init__(
        self, db: Database, cal_rx: RxConfig, node: str = ECU_NODE, sensor_sigma: dict[str, float] | None = None
    ) -> None:
        node_names = [n.name for n in db.nodes]
        if node not in node_names:
            raise ContractError(f"DBC: receiving node {node!r} not found, expected one of {', '.join(node_names)}")
        self.node = node
        self.cal = cal_rx
        self._window = cal_rx.window_size
        self._min_ok_init, self._max_err_init = cal_rx.min_ok_state_init, cal_rx.max_error_state_init
        self._min_ok_valid, self._max_err_valid = cal_rx.min_ok_state_valid, cal_rx.max_error_state_valid
        self._min_ok_invalid, self._max_err_invalid = cal_rx.min_ok_state_invalid, cal_rx.max_error_state_invalid
        self._first_timeout_s = cal_rx.first_timeout_s

        self._known: set[int] = set()
        self._own: set[int] = set()  # ids of the messages this node sends
        self._slots: dict[int, _Slot] = {}
        for message in db.messages:
            key = message.frame_id | _EFF if message.is_extended_frame else message.frame_id
            self._known.add(key)
            if node in message.senders:
                self._own.add(key)
            if node not in _receivers(message) or node in message.senders or is_diagnostic(db, message):
                continue  # not for this node, its own output, or UDS (the diagnostic server's ISO-TP)
            where = f"DBC message {message.name} (0x{message.frame_id:X})"
            spec = e2e_spec(db, message)
            if spec is None:
                raise ContractError(f"{where}: consumed by {node}, expected an E2E_DataID (CRC and counter), got none")
            if message.is_multiplexed():
                raise ContractError(f"{where}: consumed by {node}, expected a plain message, got a multiplexed one")
            senders = [s for s in message.senders if s in SENSOR_NODES]
            if len(senders) > 1:
                raise ContractError(f"{where}: expected at most one sensor node as sender, got {', '.join(senders)}")
            cycle = cycle_time_s(message)
            timeout = None if cycle is None else cal_rx.timeout_cycles * cycle
            self._slots[key] = _Slot(
                message, spec, SENSOR_NODES.index(senders[0]) if senders else -1, cycle, timeout, self._window
            )
        self._slot_list = tuple(self._slots.values())

        # Channel -> message mapping by signal name, every channel exactly once.
        carriers: dict[str, list[_Slot]] = {}
        signals: dict[str, Signal] = {}
        for slot in self._slot_list:
            for sig in db.get_message_by_frame_id(slot.frame_id).signals:
                if node in sig.receivers:  # a channel must be a signal the DBC sends to this node
                    carriers.setdefault(sig.name, []).append(slot)
                    signals[sig.name] = sig
        chans: dict[_Slot, list[tuple[str, int, float, float]]] = {}
        for ci, name in enumerate(CHANNELS):
            found = carriers.get(name, [])
            if len(found) != 1:
                got = "none" if not found else ", ".join(s.name for s in found)
                raise ContractError(
                    f"DBC: channel {name!r} of ecu_fdi.contract.names.CHANNELS: expected a signal received by {node} "
                    "in "
                    f"exactly one message it consumes ({', '.join(s.name for s in self._slot_list)}), got {got}"
                )
            sig = signals[name]
            chans.setdefault(found[0], []).append((name, ci, float(sig.scale), float(sig.offset)))
        for slot, entries in chans.items():
            slot.chans = tuple((slot.index[name], ci, scale, offset) for name, ci, scale, offset in entries)
            slot.channel_idx = tuple(e[1] for e in entries)
            # gradient limits of the consumed signals whose name starts with a max_rate key, in raw
            # units per second (the check compares raw integers, no scaling per frame); the noise
            # band is rate_band_sigmas sensor sigmas of two samples' difference
            grad = []
            for name, _, scale, _ in entries:
                rate = next((r for prefix, r in cal_rx.max_rate.items() if name.startswith(prefix) and r > 0), None)
                if rate is not None:
                    band = cal_rx.rate_band_sigmas * math.sqrt(2.0) * (sensor_sigma or {}).get(name, 0.0)
                    grad.append((slot.index[name], rate / abs(scale), band / abs(scale)))
            slot.grad = tuple(grad)
        for slot in self._slot_list:
            # a consumed message without channels and without a cycle time is a command
            slot.command = not slot.chans and slot.cycle_s is None
        for ni, sensor in enumerate(SENSOR_NODES):
            if not any(s.node == ni for s in self._slot_list):
                raise ContractError(
                    f"DBC: sensor node {sensor!r} of ecu_fdi.contract.names.SENSOR_NODES: expected it to send at "
                    "least one "
                    f"message that {node} consumes, got none"
                )

        self._values = [math.nan] * len(CHANNELS)
        self._t0: float | None = None
        self._n_unknown = self._n_not_consumed = self._n_remote = self._n_error_frames = 0
        self._n_fd = 0  # CAN FD frames with an id of the DBC (whose messages are classic frames)
        self._n_rejected = 0  # all reasons but timeouts, for FDI_BusStats
        self._n_own = 0  # frames with the ids this node sends (in a bus record)
        self._commands: list[tuple[str, dict[str, float]]] = []  # accepted commands, for the next tick

    # ------------------------------------------------------------------ per frame
    def on_frame(self, frame: Frame) -> None:
        """Check one frame and, if it passes and its message is VALID, publish its values."""
        if frame.is_error_frame:
            self._n_error_frames += 1
            return
        if frame.is_remote_frame:
            self._n_remote += 1
            return
        key = frame.arbitration_id | _EFF if frame.is_extended_id else frame.arbitration_id
        s = self._slots.get(key)
        if s is None:
            if key not in self._known:
                self._n_unknown += 1  # another node's frame, CAN FD or not
            elif frame.is_fd:
                self._n_fd += 1  # a DBC id as CAN FD: not a frame of the DBC (all classic)
            elif key in self._own:
                # our own transmissions: a live ECU does not receive them (no own-receive),
                # a record of the bus has them; replay ignores them, uncounted elsewhere
                self._n_own += 1
            else:
                self._n_not_consumed += 1
            return
        if frame.is_fd:
            # a consumed id as a CAN FD frame: the DBC's messages are classic frames, so this
            # is not the message, whatever it carries; rejected before any check, like a
            # remote frame (no E2E status, nothing updated)
            self._n_fd += 1
            return
        data = frame.data
        if len(data) != s.length:
            s.n_dlc += 1
            self._n_rejected += 1
            self._sm_check(s, _P_ERROR)  # the E2E check cannot run: E2E_P_ERROR
            return
        status = check(s.spec, data, s.last_counter)  # CRC first, then the alive counter
        if status is _E2E_ERROR:
            s.n_crc += 1
            self._n_rejected += 1
            self._sm_check(s, _P_ERROR)
            return
        s.last_counter = counter_of(data)  # E2E_P05Check: any CRC-valid frame is the new counter reference
        if s.command:
            # A command is sporadic: no deadline, no state machine (its INIT phase would drop the
            # first commands). A CRC-valid frame is taken unless its counter repeats the last
            # one's (a replayed or duplicated frame); a jump in the counter is a sender that
            # restarted or commands this node did not see, and the command still counts.
            if status is _E2E_REPEATED:
                s.n_counter += 1
                self._n_rejected += 1
                return
            raw = s.unpack(data)
            for i, lo, hi in s.ranges:
                if not lo <= raw[i] <= hi:
                    s.n_range += 1
                    self._n_rejected += 1
                    return
            s.n_received += 1
            s.last_valid_t = frame.timestamp
            self._commands.append((s.name, {name: raw[i] for (i, _, _), name in zip(s.ranges, s.range_names)}))
            return
        if status is _E2E_REPEATED:
            s.n_counter += 1
            self._n_rejected += 1
            self._sm_check(s, _P_REPEATED)
            return
        if status is _E2E_WRONGSEQ:
            s.n_counter += 1
            self._n_rejected += 1
            self._sm_check(s, _P_WRONGSEQ)
            return
        raw = s.unpack(data)  # raw integers; as cantools' decode_choices=False, scaling=False
        for i, lo, hi in s.ranges:
            if not lo <= raw[i] <= hi:  # written so that a NaN (float signal) fails too
                s.n_range += 1
                self._n_rejected += 1
                self._sm_check(s, _P_ERROR)
                return
        grad = s.grad
        if grad:
            # Gradient plausibility: no signal moves faster than its calibrated rate since the
            # last accepted frame of the message (plus a noise band). A frame that does carries
            # corrupt data the CRC missed (CRC-8 lets about 1 in 200 3-bit errors through).
            t = frame.timestamp
            ref, ref_t = s.ref, s.ref_t
            values = [raw[i] for i, _, _ in grad]
            counter = counter_of(data)
            if ref_t is not None:
                # time since the reference: its stamps, but at least the cycles its alive
                # counter says passed (frames queued and stamped on arrival come in bursts)
                dt = t - ref_t
                if s.cycle_s is not None:
                    dt = max(dt, ((counter - s.ref_counter) % COUNTER_MODULO) * s.cycle_s)
                for k, (_, rate, band) in enumerate(grad):
                    if abs(values[k] - ref[k]) > rate * dt + band:
                        s.n_gradient += 1
                        self._n_rejected += 1
                        self._sm_check(s, _P_ERROR)
                        return
            s.ref, s.ref_t, s.ref_counter = values, t, counter
        s.n_received += 1
        s.last_valid_t = frame.timestamp
        s.timed_out = False
        if s.sm == _VALID:
            # Hot path, E2E_SMAddStatus(OK) inlined: an OK never lowers the OK count nor raises the
            # ERROR count, so a VALID machine stays VALID and only the window moves.
            win, i = s.win, s.win_i
            old = win[i]
            if old != _P_OK:
                win[i] = _P_OK
                s.ok += 1
                if old == _P_ERROR:
                    s.err -= 1
            i += 1
            s.win_i = 0 if i == self._window else i
            publish = True
        else:
            publish = self._sm_check(s, _P_OK) == _VALID
        if publish:
            values = self._values
            for i, ci, scale, offset in s.chans:
                values[ci] = raw[i] * scale + offset  # DBC linear conversion: physical = raw * factor + offset
            s.new = True

    def _sm_check(self, s: _Slot, status: int) -> int:
        """AUTOSAR E2E_SMCheck for one frame status; returns the new state."""
        state = s.sm
        if state == _NODATA:
            if status != _P_ERROR:  # NONEWDATA is never fed (docs/contract.md#deviations-from-autosar)
                self._sm_clear(s)
                s.sm = _INIT
            return s.sm
        # E2E_SMAddStatus: the window is a ring; OK and ERROR counts kept incrementally.
        win, i = s.win, s.win_i
        old = win[i]
        if old == _P_OK:
            s.ok -= 1
        elif old == _P_ERROR:
            s.err -= 1
        win[i] = status
        if status == _P_OK:
            s.ok += 1
        elif status == _P_ERROR:
            s.err += 1
        i += 1
        s.win_i = 0 if i == self._window else i
        ok, err = s.ok, s.err
        if state == _VALID:
            if err > self._max_err_valid or ok < self._min_ok_valid:
                s.sm = _INVALID
        elif state == _INIT:
            if err <= self._max_err_init and ok >= self._min_ok_init:
                s.sm = _VALID
            elif err > self._max_err_init:
                s.sm = _INVALID
        elif err <= self._max_err_invalid and ok >= self._min_ok_invalid:  # INVALID
            s.sm = _VALID
        return s.sm

    def _sm_clear(self, s: _Slot) -> None:
        """E2E_SMClearStatus: empty window, zero counts."""
        s.win[:] = [_P_NA] * self._window
        s.win_i = s.ok = s.err = 0

    # ------------------------------------------------------------------ per tick
    def tick_input(self, t: float, overrun: bool = False, tx_failed: int = 0) -> TickInput:
        """Evaluate timeouts at ``t`` and return what the core sees at this tick.

        Call it after ``on_frame`` for every frame stamped before ``t``. ``overrun`` and
        ``tx_failed`` (frames the shell could not send so far) are passed through for the
        live shell.
        """
        if self._t0 is None:
            self._t0 = t
        n = len(CHANNELS)
        fresh = [False] * n
        valid = [False] * n
        nodes = [int(NodeStatus.OK)] * len(SENSOR_NODES)
        for s in self._slot_list:
            if not s.timed_out and s.timeout_s is not None:
                if s.last_valid_t is not None:
                    expired = t - s.last_valid_t > s.timeout_s
                else:
                    expired = self._first_timeout_s > 0.0 and t - self._t0 > self._first_timeout_s
                if expired:
                    self._timeout(s)
            usable = s.sm == _VALID and not s.timed_out
            for ci in s.channel_idx:
                valid[ci] = usable
            if s.new:
                for ci in s.channel_idx:
                    fresh[ci] = True
                s.new = False
            if s.node >= 0:
                if s.sm == _INVALID:
                    status = int(NodeStatus.INVALID)
                elif not usable:
                    status = int(NodeStatus.MISSING)
                else:
                    continue
                if status > nodes[s.node]:
                    nodes[s.node] = status
        return TickInput(
            t=t,
            values=np.array(self._values, dtype=np.float64),
            fresh=np.array(fresh, dtype=bool),
            valid=np.array(valid, dtype=bool),
            node_status=np.array(nodes, dtype=np.int8),
            overrun=overrun,
            rx_counts=(self._n_unknown, self._n_not_consumed, self._n_rejected),
            tx_failed=tx_failed,
            commands=self._take_commands(),
        )

    def _take_commands(self) -> tuple[tuple[str, dict[str, float]], ...]:
        if not self._commands:
            return ()
        out = tuple(self._commands)
        self._commands.clear()
        return out

    def _timeout(self, s: _Slot) -> None:
        """One timeout event: count it, drop the counter reference, requalify a VALID machine."""
        s.timed_out = True
        s.n_timeout += 1
        s.last_counter = None
        s.ref_t = None
        if s.sm == _VALID:
            self._sm_clear(s)
            s.sm = _INIT

    def power_cycle(self) -> None:
        """Power off and on: every message back to NODATA with no counter reference and no
        data, the first-timeout clock restarted; the frame counts keep counting."""
        for s in self._slot_list:
            s.last_counter = None
            s.ref_t = None
            s.last_valid_t = None
            s.timed_out = False
            s.new = False
            s.sm = _NODATA
            self._sm_clear(s)
        self._values = [math.nan] * len(CHANNELS)
        self._t0 = None
        self._commands.clear()  # a command that arrived before the power cycle is not carried over

    # ------------------------------------------------------------------ reporting
    @property
    def counts(self) -> dict[str, int]:
        """Frame counts: received (accepted), one key per rejection reason, and the ignored kinds."""
        slots = self._slot_list
        return {
            "received": sum(s.n_received for s in slots),
            "crc": sum(s.n_crc for s in slots),
            "counter": sum(s.n_counter for s in slots),
            "timeout": sum(s.n_timeout for s in slots),
            "range": sum(s.n_range for s in slots),
            "gradient": sum(s.n_gradient for s in slots),
            "dlc": sum(s.n_dlc for s in slots),
            "unknown": self._n_unknown,
            "not_consumed": self._n_not_consumed,
            "own": self._n_own,
            "remote": self._n_remote,
            "error_frames": self._n_error_frames,
            "fd": self._n_fd,
        }

    def report(self) -> dict[str, Any]:
        """The JSON-ready ``frames`` block of the replay and HIL reports."""
        c = self.counts
        return {
            "received": c["received"],
            "rejected": {reason: c[reason] for reason in REASONS},
            "unknown": c["unknown"],
            "not_consumed": c["not_consumed"],
            "own": c["own"],
            "remote": c["remote"],
            "error_frames": c["error_frames"],
            "fd": c["fd"],
        }

    def message_states(self) -> dict[str, dict[str, Any]]:
        """Per consumed message, for diagnostics: E2E state, window counts, counter, timing, counts."""
        out: dict[str, dict[str, Any]] = {}
        for s in self._slot_list:
            out[s.name] = {
                "frame_id": s.frame_id,
                "node": SENSOR_NODES[s.node] if s.node >= 0 else None,
                "state": SMState(s.sm).name,
                "ok_count": s.ok,
                "error_count": s.err,
                "window": [PStatus(s.win[(s.win_i + k) % self._window]).name for k in range(self._window)],
                "last_counter": s.last_counter,
                "last_valid_t": s.last_valid_t,
                "timed_out": s.timed_out,
                "cycle_s": s.cycle_s,
                "timeout_s": s.timeout_s,
                "received": s.n_received,
                "rejected": {
                    "crc": s.n_crc,
                    "counter": s.n_counter,
                    "timeout": s.n_timeout,
                    "range": s.n_range,
                    "gradient": s.n_gradient,
                    "dlc": s.n_dlc,
                },
            }
        return out
