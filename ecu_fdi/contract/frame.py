"""Our own frame type at the boundary.

Everything inside the project passes :class:`Frame`; ``can.Message`` appears only at the
edges (bus and log I/O), through :func:`from_message` and :func:`to_message`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import can


@dataclass(frozen=True, slots=True, init=False)
class Frame:
    """One CAN frame: timestamp (s), id, payload and flags (``is_fd``: a CAN FD frame).

    Immutable (frozen), compared and hashed by value, ``dataclasses.replace``-able. Its
    ``__init__`` (below the class) fills the slots through their descriptors: the frozen
    dataclass's own goes through ``object.__setattr__`` per field, twice the cost, and every
    frame the plant sends and the ECU reads is built once.
    """

    timestamp: float
    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False
    channel: str | None = None
    is_fd: bool = False

    @property
    def dlc(self) -> int:
        return len(self.data)


def _frame_init():
    set_ts, set_id, set_data, set_ext, set_rtr, set_err, set_ch, set_fd = (
        Frame.__dict__[f.name].__set__ for f in fields(Frame)
    )

    def __init__(  # noqa: N807 - Frame's constructor
        self,
        timestamp: float,
        arbitration_id: int,
        data: bytes,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_error_frame: bool = False,
        channel: str | None = None,
        is_fd: bool = False,
    ) -> None:
        set_ts(self, timestamp)
        set_id(self, arbitration_id)
        set_data(self, data)
        set_ext(self, is_extended_id)
        set_rtr(self, is_remote_frame)
        set_err(self, is_error_frame)
        set_ch(self, channel)
        set_fd(self, is_fd)

    __init__.__qualname__ = "Frame.__init__"
    return __init__


Frame.__init__ = _frame_init()  # type: ignore[method-assign]


def from_message(msg: can.Message) -> Frame:
    """Convert a python-can message into a :class:`Frame` (the receive edge)."""
    return Frame(
        timestamp=float(msg.timestamp),
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data),
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=None if msg.channel is None else str(msg.channel),
        is_fd=bool(msg.is_fd),
    )


def to_message(frame: Frame) -> can.Message:
    """Convert a :class:`Frame` into a python-can message (the transmit edge)."""
    return can.Message(
        timestamp=frame.timestamp,
        arbitration_id=frame.arbitration_id,
        data=frame.data,
        is_extended_id=frame.is_extended_id,
        is_remote_frame=frame.is_remote_frame,
        is_error_frame=frame.is_error_frame,
        channel=frame.channel,
        is_fd=frame.is_fd,
    )
