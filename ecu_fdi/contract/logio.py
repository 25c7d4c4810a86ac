"""Trace files: candump ``-L`` logs (our native format) and anything python-can reads.

``candump -L`` lines look like ``(1700000000.123456) vcan0 123#DEADBEEF``. We write
exactly that (no trailing `` R``/`` T``), so ``candump``/``canplayer``, python-can's
``LogReader`` and ``cantools decode`` all read our logs.

Reading ``.log`` files goes through a small parser of our own: it is several times faster
than ``can.CanutilsLogReader`` and it reports the line number of a bad line
(``TRACE:LINE: ...``), which the standard reader cannot. Other suffixes (``.asc``,
``.blf``, ``.trc``, ``.csv``, ``.mf4``, ...) are read by ``can.LogReader``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import can

from ecu_fdi.contract.errors import TraceError
from ecu_fdi.contract.frame import Frame, from_message

CAN_EFF_FLAG = 0x80000000
CAN_ERR_FLAG = 0x20000000


def format_candump(frame: Frame, channel: str = "vcan0") -> str:
    """One ``candump -L`` line (with newline) for ``frame``."""
    if frame.is_error_frame:
        ident = f"{(frame.arbitration_id & 0x1FFFFFFF) | CAN_ERR_FLAG:08X}"
    elif frame.is_extended_id:
        ident = f"{frame.arbitration_id:08X}"
    else:
        ident = f"{frame.arbitration_id:03X}"
    body = f"R{len(frame.data) or ''}" if frame.is_remote_frame else frame.data.hex().upper()
    return f"({frame.timestamp:.6f}) {frame.channel or channel} {ident}#{body}\n"


class CandumpWriter:
    """Writes frames as a ``candump -L`` log. Use as a context manager."""

    def __init__(self, path: str | Path, channel: str = "vcan0") -> None:
        self.path = Path(path)
        self.channel = channel
        try:
            self._fh: TextIO = open(self.path, "w", encoding="ascii", newline="\n")
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot write log: {exc.strerror}") from None
        self.count = 0

    def write(self, frame: Frame) -> None:
        self._fh.write(format_candump(frame, self.channel))
        self.count += 1

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> CandumpWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True, slots=True)
class BadLine:
    """A line that could not be parsed (kept when reading with ``skip_bad=True``)."""

    lineno: int
    text: str
    reason: str


def parse_candump_line(line: str) -> Frame:
    """Parse one ``candump -L`` line; raises ValueError with the reason."""
    parts = line.split()
    if len(parts) < 3:
        raise ValueError("expected '(timestamp) interface id#data'")
    ts_text, channel, frame_text = parts[0], parts[1], parts[2]
    if not (ts_text.startswith("(") and ts_text.endswith(")")):
        raise ValueError(f"expected '(timestamp)', got {ts_text!r}")
    try:
        timestamp = float(ts_text[1:-1])
    except ValueError:
        raise ValueError(f"bad timestamp {ts_text!r}") from None
    ident_text, sep, body = frame_text.partition("#")
    if not sep or not ident_text:
        raise ValueError(f"expected 'id#data', got {frame_text!r}")
    if body.startswith("#"):
        raise ValueError("CAN FD frames are not supported")
    try:
        ident = int(ident_text, 16)
    except ValueError:
        raise ValueError(f"bad id {ident_text!r}") from None
    extended = len(ident_text) > 3
    is_error = bool(ident & CAN_ERR_FLAG) and extended
    if body[:1] in ("R", "r"):
        return Frame(timestamp, ident & 0x1FFFFFFF, b"", extended, True, False, channel)
    if len(body) % 2:
        raise ValueError(f"odd number of hex digits in data {body!r}")
    try:
        data = bytes.fromhex(body)
    except ValueError:
        raise ValueError(f"bad data {body!r}") from None
    if len(data) > 8:
        raise ValueError(f"expected at most 8 data bytes, got {len(data)}")
    return Frame(timestamp, ident & 0x1FFFFFFF, data, extended and not is_error, False, is_error, channel)


def read_candump(path: str | Path, skip_bad: bool = False, bad: list[BadLine] | None = None) -> Iterator[Frame]:
    """Frames of a candump ``-L`` log, in file order.

    A malformed line raises :class:`TraceError` ``PATH:LINE: reason``; with ``skip_bad``
    it is appended to ``bad`` (if given) and skipped. Empty lines and lines that do not
    start with ``(`` are comments, as for ``canplayer``.
    """
    path = Path(path)
    try:
        fh = open(path, encoding="ascii", errors="replace")
    except OSError as exc:
        raise TraceError(f"{path}: cannot read trace: {exc.strerror}") from None
    with fh:
        for lineno, line in enumerate(fh, 1):
            if not line.startswith("("):
                if line.strip() and not line.lstrip().startswith("#"):
                    reason = "expected a line starting with '(timestamp)'"
                    if not skip_bad:
                        raise TraceError(f"{path}:{lineno}: {reason}")
                    if bad is not None:
                        bad.append(BadLine(lineno, line.rstrip("\n"), reason))
                continue
            try:
                yield parse_candump_line(line)
            except ValueError as exc:
                if not skip_bad:
                    raise TraceError(f"{path}:{lineno}: {exc}") from None
                if bad is not None:
                    bad.append(BadLine(lineno, line.rstrip("\n"), str(exc)))


def read_trace(path: str | Path, skip_bad: bool = False, bad: list[BadLine] | None = None) -> Iterator[Frame]:
    """Frames of any trace: ``.log`` by our parser, other suffixes by ``can.LogReader``."""
    path = Path(path)
    if not path.exists():
        raise TraceError(f"{path}: no such trace file")
    if path.suffix.lower() == ".log":
        yield from read_candump(path, skip_bad, bad)
        return
    try:
        reader = can.LogReader(str(path))
    except ValueError as exc:
        raise TraceError(f"{path}: unsupported trace format: {exc}") from None
    try:
        for msg in reader:
            yield from_message(msg)
    except (ValueError, IndexError) as exc:
        raise TraceError(f"{path}: cannot parse trace: {exc}") from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
