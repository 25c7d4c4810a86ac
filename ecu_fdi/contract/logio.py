"""Trace files: candump ``-L`` logs (our native format) and anything python-can reads.

``candump -L`` lines look like ``(1700000000.123456) vcan0 123#DEADBEEF`` (CAN FD:
``123##<flags><data>``). We write exactly that (no trailing `` R``/`` T``), so
``candump``/``canplayer``, python-can's ``LogReader`` and ``cantools decode`` all read our
logs.

Reading ``.log`` files goes through a small parser of our own: it is several times faster
than ``can.CanutilsLogReader`` and it reports the line number of a bad line
(``TRACE:LINE: ...``), which the standard reader cannot. Every other format is read by
python-can's reader of its suffix, under one set of rules (:class:`TraceReader`), so that
every format behaves the same:

* **Errors.** Anything that cannot be read raises :class:`TraceError` ``TRACE[:POS]: what``,
  never the reader's own exception. ``POS`` is a line number in the text formats
  (``.log .asc .csv .trc``, also gzipped as ``.asc.gz`` ...), ``byte N`` where a ``.blf``
  breaks, ``frame N`` (the N-th frame of the file) in the other binary formats.
* **The same frame checks** for every format: a finite timestamp, an 11-bit standard or
  29-bit extended id, at most 8 data bytes for a classic frame and a CAN FD length
  (0..8, 12, 16, 20, 24, 32, 48, 64) for a CAN FD one, and as many data bytes as the DLC
  says where the format records a DLC (a shorter frame is a truncated one). CSV has no
  CAN FD flag: a frame of more than 8 bytes there can only be CAN FD and is taken as one
  (one of up to 8 bytes cannot be told from a classic frame).
* **Truncation.** A line cut where its format can tell fails like any bad line. An
  ``.asc`` that opened a ``Begin Triggerblock`` and ends without its ``End TriggerBlock``
  is truncated (at its last line). A ``.blf`` is truncated when an object is cut
  (``byte N``: where that object starts) or the file is shorter than its header says.
  What cannot be told: a text file cut exactly at a line end; a ``.log`` line cut in its
  data at a byte boundary (candump has no DLC: the frame is shorter, and the receiver
  rejects it for its length); an ``.asc`` line cut before its direction (python-can takes
  it for one of the events it ignores).
* **skip_bad.** Text formats skip each bad line and go on, keeping every one in ``bad``
  with its line number. Binary formats cannot resynchronise after a corrupt object
  (``.blf`` containers are compressed; python-can's MF4 and SQLite readers stop at the
  first error): a frame the reader decoded but that fails the checks is skipped alone,
  but a corrupt or cut object ends the readable part; what came before is kept and the
  skipped rest is one entry of ``bad`` with its position. A file header that cannot be
  read is an error even with ``skip_bad`` (nothing of the file is readable); so is an
  ``.mf4`` that asammdf refuses to open (it checks the whole file when it opens it).
* **Nothing to read** is not an error here (an empty file yields no frames); the caller
  decides (``ecu-fdi replay`` refuses a trace without frames; :meth:`TraceReader.no_frames`
  says why there were none).
* **Optional packages.** ``.mf4`` needs asammdf: without it, ``TRACE: .mf4 needs asammdf:
  pip install 'suspension-fdi[mdf]'``.

What python-can 4.6's readers do with bad input, and what becomes of it here:

* ``.asc``: skips every line that does not look like a frame (events, comments, cut
  lines); ValueError or IndexError on a frame line cut before its data; a line cut in its
  data gives a frame shorter than its DLC, without a word. Here: the exceptions and the
  short frames are bad lines; a missing ``End TriggerBlock`` is a truncation.
* ``.csv``: skips line 1 unchecked (the header); ValueError (fields, numbers) and
  binascii.Error (base64) on a bad line. Here: line 1 must be the header; every exception
  is a bad line.
* ``.trc``: ValueError on a bad number; IndexError (too few columns) is only logged and
  the line dropped. Here: both are bad lines.
* ``.blf``: struct.error (short file header), BLFParseError (not BLF, a bad object
  signature, an object lost in a container), zlib.error (a corrupt container); a cut
  object is decoded silently as far as it goes. Here: errors at ``byte N``, cut objects
  detected.
* ``.mf4``: NotImplementedError without asammdf; asammdf raises MdfException, ValueError
  or zlib/isal errors on a corrupt file, logs tracebacks and complains from ``__del__``.
  Here: "needs asammdf"; one error line, the rest silenced.
* gzip (``.gz``): EOFError, BadGzipFile, zlib.error where the stream breaks. Here: the
  rest of the file from that line is unreadable.
"""

from __future__ import annotations

import contextlib
import gc
import gzip
import importlib.util
import logging
import math
import struct
import sys
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, TextIO

import can
from can.io.blf import FILE_HEADER_STRUCT, OBJ_HEADER_BASE_STRUCT, BLFParseError
from can.util import dlc2len

from ecu_fdi.contract.errors import TraceError
from ecu_fdi.contract.frame import Frame

CAN_EFF_FLAG = 0x80000000
CAN_ERR_FLAG = 0x20000000
#: The payload lengths a CAN FD frame can have.
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_FD_LENGTHS_TEXT = "0..8, 12, 16, 20, 24, 32, 48 or 64"
_HEX = frozenset("0123456789abcdefABCDEF")

#: Formats read line by line (positions are line numbers), and their readers.
TEXT_FORMATS = (".log", ".asc", ".csv", ".trc")
#: Formats whose reader needs a package that is not a dependency: (module, pip extra).
OPTIONAL_FORMATS = {".mf4": ("asammdf", "mdf")}
#: The header line of python-can's CSV format (its reader skips line 1 unchecked).
CSV_HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data"
_CSV_FIELDS = CSV_HEADER.count(",") + 1


def format_candump(frame: Frame, channel: str = "vcan0") -> str:
    """One ``candump -L`` line (with newline) for ``frame``.

    A CAN FD frame is written ``id##<flags><data>`` with flags 0 (:class:`Frame` does not
    carry the bit-rate-switch and error-state bits)."""
    if frame.is_error_frame:
        ident = f"{(frame.arbitration_id & 0x1FFFFFFF) | CAN_ERR_FLAG:08X}"
    elif frame.is_extended_id:
        ident = f"{frame.arbitration_id:08X}"
    else:
        ident = f"{frame.arbitration_id:03X}"
    if frame.is_remote_frame:
        body = f"R{len(frame.data) or ''}"
    elif frame.is_fd:
        body = "#0" + frame.data.hex().upper()
    else:
        body = frame.data.hex().upper()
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
    """What could not be read (kept when reading with ``skip_bad=True``).

    In a text trace one line: ``lineno``, its ``text``. In a binary trace either one
    frame that failed the checks (``position`` ``frame N``) or the unreadable rest of the
    file (``position`` ``byte N`` / ``frame N``, ``lineno`` None, ``text`` empty).
    """

    lineno: int | None
    text: str
    reason: str
    position: str = ""  # as printed after "TRACE:" when it is not the line number

    @property
    def where(self) -> str:
        """The position as an error message gives it: the line number, or ``position``."""
        return self.position or str(self.lineno)


def parse_candump_line(line: str) -> Frame:
    """Parse one ``candump -L`` line; raises ValueError with the reason.

    Frames as candump prints them: ``id#data`` (classic, ``_D`` after 8 bytes for a
    DLC of 9..15), ``id#R`` / ``id#R<dlc>`` (remote), ``id##<flags><data>`` (CAN FD, one hex
    digit of flags); a 3-digit id is a standard one (up to 7FF), a longer one extended,
    with the error flag 20000000 marking an error frame.
    """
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
    if not math.isfinite(timestamp):
        raise ValueError(f"bad timestamp: expected a finite number, got {ts_text!r}")
    ident_text, sep, body = frame_text.partition("#")
    if not sep or not ident_text:
        raise ValueError(f"expected 'id#data', got {frame_text!r}")
    try:
        ident = int(ident_text, 16)
    except ValueError:
        raise ValueError(f"bad id {ident_text!r}") from None
    extended = len(ident_text) > 3
    if extended:
        if len(ident_text) > 8:
            raise ValueError(f"bad id {ident_text!r}: expected at most 8 hex digits")
        is_error = bool(ident & CAN_ERR_FLAG)
        ident &= 0x1FFFFFFF
    else:
        if ident > 0x7FF:
            raise ValueError(f"bad id {ident_text!r}: expected a standard id up to 7FF (or 8 digits: extended)")
        is_error = False
    fd = False
    if body[:1] == "#":  # CAN FD: id##<flags><data>
        if body[1:2] not in _HEX:
            raise ValueError(f"expected a hex flags digit after '##' (CAN FD), got {body[1:2] or 'nothing'!r}")
        body = body[2:]
        fd = True
    elif body[:1] in ("R", "r"):
        return Frame(timestamp, ident, b"", extended, True, False, channel)
    elif body[-2:-1] == "_" and len(body) == 18:  # 8 bytes and a raw DLC of 9..15 (candump -8)
        if body[-1] not in "9ABCDEFabcdef":
            raise ValueError(f"bad DLC {body[-2:]!r}: expected _9.._F after 8 data bytes")
        body = body[:-2]
    if len(body) % 2:
        raise ValueError(f"odd number of hex digits in data {body!r}")
    try:
        data = bytes.fromhex(body)
    except ValueError:
        raise ValueError(f"bad data {body!r}") from None
    if fd:
        if len(data) not in FD_LENGTHS:
            raise ValueError(f"expected a CAN FD length ({_FD_LENGTHS_TEXT} bytes), got {len(data)}")
    elif len(data) > 8:
        raise ValueError(f"expected at most 8 data bytes, got {len(data)}")
    return Frame(timestamp, ident, data, extended and not is_error, False, is_error, channel, fd)


def read_candump(path: str | Path, skip_bad: bool = False, bad: list[BadLine] | None = None) -> Iterator[Frame]:
    """Frames of a candump ``-L`` log, in file order (whatever its suffix; ``.gz`` is unpacked).

    A malformed line raises :class:`TraceError` ``PATH:LINE: reason``; with ``skip_bad``
    it is appended to ``bad`` (if given) and skipped. Empty lines and lines that start
    with ``#`` are comments, as for ``canplayer``.
    """
    return iter(TraceReader(path, skip_bad, bad, fmt=".log"))


def read_trace(path: str | Path, skip_bad: bool = False, bad: list[BadLine] | None = None) -> TraceReader:
    """The frames of any trace (an iterable :class:`TraceReader`): ``.log`` by our parser,
    other suffixes by python-can's readers, all under the same rules (module docstring)."""
    return TraceReader(path, skip_bad, bad)


class _Cut(Exception):
    """A binary trace that breaks inside an object or its file header (raised by :class:`_Watched`)."""

    def __init__(self, at: int, reason: str) -> None:
        super().__init__(reason)
        self.at = at
        self.reason = reason


class _Unreadable(Exception):
    """The file itself cannot be read on (a gzip stream that breaks, an I/O error)."""


_FILE_HEAD = FILE_HEADER_STRUCT.size  # BLF file header: signature 'LOGG', header size, ...
_OBJ_HEAD = OBJ_HEADER_BASE_STRUCT.size  # BLF object header: signature 'LOBJ', header size, version, size, type


class _Watched:
    """A binary file for python-can's BLF reader that knows where each object starts.

    The reader reads its file header, then each object as: its 16-byte header, its body,
    its padding. A read that comes short inside the file header or an object's body means
    the file was cut there (python-can would decode what it got, or read past it): this
    raises :class:`_Cut` with the position of the object instead.
    """

    def __init__(self, fh: Any) -> None:
        self._fh = fh
        self.offset = 0
        self.head = b""  # the first bytes of the file
        self.tracking = False  # objects (set once python-can has read the file header)
        self.obj_at = 0
        self.obj_head = b""
        self._body_next = False

    def read(self, n: int = -1) -> bytes:
        at = self.offset
        try:
            data = self._fh.read(n)
        except (OSError, EOFError, zlib.error) as exc:
            raise _Unreadable(f"cannot read on: {_describe(exc)}") from exc
        self.offset = at + len(data)
        if not self.tracking:
            if not at:
                self.head = data
            if n < 0:
                raise _Cut(0, f"corrupt file header: expected a header size of at least {_FILE_HEAD} bytes")
            if len(data) < n:
                raise _Cut(0, f"truncated: expected a file header of {at + n} bytes, got {at + len(data)}")
        elif self._body_next:
            self._body_next = False
            if n < 0:
                raise _Cut(
                    self.obj_at,
                    f"corrupt object: expected an object size of at least {_OBJ_HEAD} bytes, got {n + _OBJ_HEAD}",
                )
            if len(data) < n:
                raise _Cut(
                    self.obj_at,
                    f"truncated: the object needs {n + _OBJ_HEAD} bytes, the file has only "
                    f"{len(data) + _OBJ_HEAD} from there",
                )
        elif n == _OBJ_HEAD:
            self.obj_at, self.obj_head = at, data
            self._body_next = len(data) == n
        return data

    def close(self) -> None:  # python-can's stop(); the trace reader closes the file itself
        pass


class _Lines:
    """The lines of a text trace for a python-can reader, counted (``lineno``: the line the
    reader took last, ``line`` its text).

    python-can's readers cannot go on after an exception, so a bad line costs the reader:
    :meth:`restart` gives a fresh reader the lines read before the first frame again (the
    preamble: header, comments; not counted twice), so that it goes on after the bad line
    in the same header state.
    """

    __slots__ = ("_fh", "lineno", "line", "_again", "_kept", "capturing", "skip_blank", "asc", "trigger_line")

    def __init__(self, fh: TextIO, skip_blank: bool = False, asc: bool = False) -> None:
        self._fh = fh
        self.lineno = 0
        self.line = ""
        self._again: list[str] = []  # lines to give again, last first
        self._kept: list[tuple[int, str]] = []  # lines read before the first frame (the preamble)
        self.capturing = True
        self.skip_blank = skip_blank
        self.asc = asc
        self.trigger_line = 0  # line of an ASC 'Begin Triggerblock' not closed yet (0: none)

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        if self._again:
            return self._again.pop()
        readline = self._fh.readline
        while True:
            try:
                line = readline()
            except (OSError, EOFError, zlib.error) as exc:
                raise _Unreadable(f"cannot read past line {self.lineno}: {_describe(exc)}") from exc
            if not line:
                raise StopIteration
            self.lineno += 1
            if not (self.skip_blank and line.isspace()):
                break
        self.line = line
        if self.capturing:
            self._kept.append((self.lineno, line))
        if self.asc and line[:1] in "BbEe":
            word = line.strip().lower()
            if word.startswith("begin triggerblock"):
                self.trigger_line = self.lineno
            elif word.startswith("end triggerblock"):
                self.trigger_line = 0
        return line

    def first_frame(self, lineno: int) -> None:
        """A frame came from ``lineno``; the first one ends the preamble (what came before it)."""
        if self.capturing:
            self.capturing = False
            self.forget_last(lineno)

    def forget_last(self, lineno: int) -> None:
        """Line ``lineno`` (the last one read) is no part of the preamble: a frame or a bad line."""
        if self._kept and self._kept[-1][0] == lineno:
            self._kept.pop()

    def restart(self) -> None:
        self._again = [line for _, line in reversed(self._kept)]

    def close(self) -> None:  # python-can's stop(); the trace reader closes the file itself
        pass


class _TRCReader(can.TRCReader):
    """python-can's TRC reader, except that a line with too few columns is an error:
    python-can only logs its IndexError and drops the line (a cut line would vanish)."""

    def _parse_line(self, line: str) -> can.Message | None:
        if not line or line.startswith(";"):
            return None
        cols = tuple(line.split(maxsplit=self._num_columns))
        try:
            return self._parse_cols(cols)
        except IndexError:
            raise ValueError(f"expected more columns, got {len(cols)}") from None


def _describe(exc: BaseException) -> str:
    """An exception as a reason: its message, and its type unless it is a plain ValueError."""
    text = str(exc) or "no message"
    cls = type(exc)
    if cls in (ValueError, _Unreadable, _Cut):
        return text
    name = cls.__name__ if cls.__module__ == "builtins" else f"{cls.__module__}.{cls.__name__}"
    return f"{text} ({name})"


def _detached(exc: BaseException) -> BaseException:
    """``exc`` (and what it was raised from) without tracebacks, whose frames would keep the
    reader's half-built objects alive past :class:`_Quiet`; collected now (the cause stays,
    for ``--debug``)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        e.__traceback__ = None
        e = e.__cause__ or e.__context__
    gc.collect()
    return exc


class _Quiet:
    """Silence a third-party reader that logs its errors with tracebacks and whose broken
    objects complain from ``__del__`` (asammdf), around each call into it: the error reaches
    the user once, as ours. Handle the reader's exception inside the block, through
    :func:`_detached`, so that its broken objects go while the complaints are silenced."""

    def __init__(self, logger_name: str) -> None:
        self._log = logging.getLogger(logger_name)

    def __enter__(self) -> None:
        self._saved = self._log.disabled, sys.unraisablehook
        self._log.disabled = True
        sys.unraisablehook = _ignore

    def __exit__(self, *exc: object) -> None:
        self._log.disabled, sys.unraisablehook = self._saved


def _ignore(_unraisable: object) -> None:
    pass


def _plugin_formats() -> set[str]:
    """Suffixes that python-can reader plugins add (entry points ``can.io.message_reader``)."""
    return {ep.name for ep in entry_points(group="can.io.message_reader")}


#: Binary formats python-can reads itself, besides the text ones.
BINARY_FORMATS = (".blf", ".mf4", ".db")


class TraceReader:
    """The frames of one trace file, in file order, whatever its format (by suffix; the
    module docstring gives the rules).

    Iterate it once. ``where()`` is the position of the frame yielded last (for errors found
    after reading it, such as time that runs backwards); ``bad`` the records skipped with
    ``skip_bad``; ``lines`` the lines read (text formats); :meth:`no_frames` why there was
    no frame.
    """

    def __init__(
        self, path: str | Path, skip_bad: bool = False, bad: list[BadLine] | None = None, fmt: str | None = None
    ) -> None:
        self.path = Path(path)
        self.skip_bad = skip_bad
        self.bad: list[BadLine] = [] if bad is None else bad
        suffixes = [s.lower() for s in self.path.suffixes]
        self.compressed = bool(suffixes) and suffixes[-1] == ".gz"
        if self.compressed:
            suffixes.pop()
        self.format = fmt or (suffixes[-1] if suffixes else "")
        self.lines = 0
        self._pos = 0  # line number (text formats) or index (binary) of the frame yielded last
        self._empty = False

    # ------------------------------------------------------------------ positions
    @property
    def text(self) -> bool:
        """A text format: positions are line numbers."""
        return self.format in TEXT_FORMATS

    def where(self) -> str:
        """Position of the frame yielded last: ``12`` (line 12) or ``frame 7`` (the 7th)."""
        return str(self._pos) if self.text else f"frame {self._pos}"

    def error(self, what: str, where: str | int | None = None) -> TraceError:
        """``TRACE:WHERE: what`` (``TRACE: what`` without a position)."""
        return TraceError(f"{self.path}:{where}: {what}" if where not in (None, "") else f"{self.path}: {what}")

    def no_frames(self) -> str:
        """Why iterating gave no frame, for ``TRACE: no frames: ...``."""
        if self._empty:
            return "the file is empty"
        if self.bad:
            first = self.bad[0]
            if first.lineno is not None:
                return (
                    f"every frame line was skipped as bad ({len(self.bad)} line(s), the first at line "
                    f"{first.lineno}: {first.reason})"
                )
            return f"nothing readable before {first.where}: {first.reason}"
        if self.text:
            return f"{self.lines} line(s), none of them a CAN frame of the {self.format} format"
        return f"the {self.format} file holds no CAN frame"

    # ------------------------------------------------------------------ reading
    def check(self) -> None:
        """Raise :class:`TraceError` now if the trace cannot be read at all: no such file, a
        format without a reader, a reader whose package is missing. Iterating checks it too."""
        fmt = self.format
        if fmt in OPTIONAL_FORMATS:
            module, extra = OPTIONAL_FORMATS[fmt]
            if importlib.util.find_spec(module) is None:
                raise self.error(f"{fmt} needs {module}: pip install 'suspension-fdi[{extra}]'")
        elif fmt not in TEXT_FORMATS and fmt not in BINARY_FORMATS and fmt not in _plugin_formats():
            known = " ".join((*TEXT_FORMATS, *BINARY_FORMATS))
            raise self.error(
                f"unsupported trace format {''.join(self.path.suffixes) or '(no suffix)'!r}: "
                f"expected one of {known}, or one of them gzipped (.gz)"
            )
        try:
            self._empty = self.path.stat().st_size == 0
        except FileNotFoundError:
            raise self.error("no such trace file") from None
        except OSError as exc:
            raise self.error(f"cannot read trace: {exc.strerror}") from None

    def __iter__(self) -> Iterator[Frame]:
        self.check()
        if self._empty:
            return
        fmt = self.format
        if fmt == ".log":
            yield from self._candump()
        elif fmt in TEXT_FORMATS:
            yield from self._python_can_text()
        elif fmt == ".blf":
            yield from self._blf()
        else:
            yield from self._python_can_other()

    def _open(self, binary: bool = False, encoding: str = "utf-8") -> Any:
        try:
            if self.compressed:
                if binary:
                    return gzip.open(self.path, "rb")
                return gzip.open(self.path, "rt", encoding=encoding, errors="replace")
            return open(self.path, "rb") if binary else open(self.path, encoding=encoding, errors="replace")
        except OSError as exc:
            raise self.error(f"cannot read trace: {exc.strerror or exc}") from None

    def _bad(self, lineno: int | None, text: str, reason: str, position: str = "") -> None:
        """A bad record: raise, or with ``skip_bad`` keep it in ``bad`` and go on."""
        if not self.skip_bad:
            raise self.error(reason, position or lineno)
        self.bad.append(BadLine(lineno, text.rstrip("\r\n"), reason, position))

    def _rest_skipped(self, reason: str, position: str, cause: BaseException | None = None) -> None:
        """What follows ``position`` cannot be read: raise, or with ``skip_bad`` keep the
        frames before it and report the rest as skipped."""
        if not self.skip_bad:
            raise self.error(reason, position) from cause
        self.bad.append(BadLine(None, "", f"{reason}; the rest of the file is skipped", position))

    # .log: candump -L, our own parser (the fast path)
    def _candump(self) -> Iterator[Frame]:
        skip_bad, bad, path = self.skip_bad, self.bad, self.path
        parse = parse_candump_line
        lineno = 0
        with self._open(encoding="ascii") as fh:
            try:
                for lineno, line in enumerate(fh, 1):  # noqa: B007 (lineno is read after the loop)
                    if not line.startswith("("):
                        if line.strip() and not line.lstrip().startswith("#"):
                            reason = "expected a line starting with '(timestamp)'"
                            if not skip_bad:
                                raise TraceError(f"{path}:{lineno}: {reason}")
                            bad.append(BadLine(lineno, line.rstrip("\n"), reason))
                        continue
                    try:
                        frame = parse(line)
                    except ValueError as exc:
                        if not skip_bad:
                            raise TraceError(f"{path}:{lineno}: {exc}") from None
                        bad.append(BadLine(lineno, line.rstrip("\n"), str(exc)))
                        continue
                    self._pos = lineno
                    yield frame
            except (OSError, EOFError, zlib.error) as exc:  # a gzipped log that breaks
                self.lines = lineno
                self._rest_skipped(f"cannot read past line {lineno}: {_describe(exc)}", str(lineno + 1), exc)
                return
            self.lines = lineno

    # .asc .csv .trc: python-can's readers, line by line
    def _python_can_text(self) -> Iterator[Frame]:
        fmt = self.format
        make: Callable[[Any], Any] = {".asc": can.ASCReader, ".csv": can.CSVReader, ".trc": _TRCReader}[fmt]
        dlc_is_code = fmt == ".trc"  # python-can's TRC reader gives a CAN FD frame its DLC code, the others its length
        with self._open() as fh:
            feed = _Lines(fh, skip_blank=fmt == ".csv", asc=fmt == ".asc")
            try:
                if fmt == ".csv":  # python-can skips line 1 as the header without a look
                    first = next(feed, "")
                    if first.strip() != CSV_HEADER:
                        self._bad(1, first, f"expected the CSV header {CSV_HEADER!r}, got {first.strip()[:80]!r}")
                    feed.restart()
                restart = True
                while restart:
                    restart = False
                    start = feed.lineno
                    it = iter(make(feed))
                    while True:
                        try:
                            msg = next(it)
                        except StopIteration:
                            break
                        except _Unreadable:
                            raise
                        except Exception as exc:  # noqa: BLE001 (whatever the reader raises is a bad line)
                            lineno = feed.lineno
                            reason = self._text_reason(exc, feed.line)
                            if lineno == start or not self.skip_bad:  # no line of its own: a bad header
                                raise self.error(reason, lineno) from exc
                            self.bad.append(BadLine(lineno, feed.line.rstrip("\r\n"), reason))
                            if feed.capturing:
                                feed.forget_last(lineno)
                            feed.restart()
                            restart = True
                            break
                        lineno = feed.lineno
                        feed.first_frame(lineno)
                        try:
                            frame = _checked(msg, dlc_is_code)
                        except ValueError as exc:
                            self._bad(lineno, feed.line, str(exc))
                            continue
                        self._pos = lineno
                        yield frame
            except _Unreadable as exc:
                self.lines = feed.lineno
                self._rest_skipped(str(exc), str(feed.lineno + 1), exc)
                return
            self.lines = feed.lineno
            if feed.trigger_line:
                self._bad(
                    feed.lineno,
                    "",
                    f"truncated: expected 'End TriggerBlock' for the 'Begin Triggerblock' of "
                    f"line {feed.trigger_line}, got the end of the file",
                )

    def _text_reason(self, exc: BaseException, line: str) -> str:
        fields = line.count(",") + 1
        if self.format == ".csv" and fields != _CSV_FIELDS:
            return f"expected {_CSV_FIELDS} comma-separated fields ({CSV_HEADER}), got {fields}"
        return f"bad {self.format[1:].upper()} line: {_describe(exc)}"

    # .blf: python-can's reader on a file that knows where its objects start
    def _blf(self) -> Iterator[Frame]:
        with self._open(binary=True) as fh:
            watched = _Watched(fh)
            try:
                reader = can.BLFReader(watched)
            except _Unreadable as exc:
                raise self.error(str(exc)) from exc
            except (_Cut, struct.error, BLFParseError) as exc:
                if not watched.head.startswith(b"LOGG"):
                    got = watched.head[:4]
                    raise self.error(f"not a BLF file: expected the signature b'LOGG', got {got!r}") from exc
                why = exc.reason if isinstance(exc, _Cut) else f"corrupt file header: {_describe(exc)}"
                raise self.error(why) from exc
            watched.tracking = True
            it = iter(reader)
            k = 0
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001 (whatever the reader raises ends the readable part)
                    at, reason = _blf_reason(exc, watched)
                    self._rest_skipped(f"{reason} (after frame {k})", f"byte {at}", exc)
                    return
                k += 1
                try:
                    frame = _checked(msg, False)
                except ValueError as exc:
                    self._bad(None, "", str(exc), f"frame {k}")
                    continue
                self._pos = k
                yield frame
            expected = getattr(reader, "file_size", 0)
            if expected and watched.offset < expected:
                self._rest_skipped(
                    f"truncated: the file header gives {expected} bytes, the file ends after "
                    f"{watched.offset} (after frame {k})",
                    f"byte {watched.offset}",
                )

    # .mf4 .db and reader plugins: python-can's reader as it comes
    def _python_can_other(self) -> Iterator[Frame]:
        fmt = self.format
        quiet: Any = _Quiet("asammdf") if fmt == ".mf4" else contextlib.nullcontext()
        with quiet:
            try:
                reader = can.LogReader(str(self.path))
                it = iter(reader)
            except Exception as exc:  # noqa: BLE001 (whatever the reader raises: the file cannot be read)
                raise self.error(f"cannot read the {fmt} file: {_describe(exc)}") from _detached(exc)
        try:
            k = 0
            while True:
                with quiet:
                    try:
                        msg = next(it)
                    except StopIteration:
                        break
                    except Exception as exc:  # noqa: BLE001 (whatever the reader raises ends the readable part)
                        self._rest_skipped(f"cannot read on: {_describe(exc)}", f"frame {k + 1}", _detached(exc))
                        return
                k += 1
                try:
                    frame = _checked(msg, False)
                except ValueError as exc:
                    self._bad(None, "", str(exc), f"frame {k}")
                    continue
                self._pos = k
                yield frame
        finally:
            with quiet, contextlib.suppress(Exception):
                reader.stop()


def _blf_reason(exc: BaseException, watched: _Watched) -> tuple[int, str]:
    """Where a BLF broke (the byte its object starts at) and why, from what python-can raised."""
    at = watched.obj_at
    if isinstance(exc, _Cut):
        return exc.at, exc.reason
    if isinstance(exc, _Unreadable):
        return watched.offset, str(exc)
    if isinstance(exc, struct.error) and len(watched.obj_head) < _OBJ_HEAD:
        return at, f"truncated: expected a {_OBJ_HEAD}-byte object header, got {len(watched.obj_head)} bytes"
    if isinstance(exc, BLFParseError) and not str(exc):
        return at, f"corrupt object: expected the signature b'LOBJ', got {watched.obj_head[:4]!r}"
    return at, f"corrupt container: {_describe(exc)}"


def _checked(msg: can.Message, dlc_is_code: bool) -> Frame:
    """A python-can message as a :class:`Frame`, after the checks every format shares
    (ValueError with the reason)."""
    ts = float(msg.timestamp)
    if not math.isfinite(ts):
        raise ValueError(f"bad timestamp: expected a finite number, got {ts}")
    ident = msg.arbitration_id
    ext = msg.is_extended_id
    channel = None if msg.channel is None else str(msg.channel)
    if msg.is_error_frame:
        return Frame(ts, ident & 0x1FFFFFFF, bytes(msg.data), ext, False, True, channel, bool(msg.is_fd))
    if ext:
        if not 0 <= ident <= 0x1FFFFFFF:
            raise ValueError(f"bad id 0x{ident:X}: expected an extended id up to 1FFFFFFF")
    elif not 0 <= ident <= 0x7FF:
        raise ValueError(f"bad id 0x{ident:X}: expected a standard id up to 7FF")
    fd = bool(msg.is_fd)
    if msg.is_remote_frame:
        return Frame(ts, ident, b"", ext, True, False, channel, fd)
    data = bytes(msg.data)
    n = len(data)
    dlc = msg.dlc
    if fd:
        if n not in FD_LENGTHS:
            raise ValueError(f"expected a CAN FD length ({_FD_LENGTHS_TEXT} bytes), got {n}")
        want = dlc2len(dlc) if dlc_is_code and 0 <= dlc <= 15 else dlc
    elif n > 8:
        if n not in FD_LENGTHS:
            raise ValueError(f"expected at most 8 data bytes (classic CAN) or a CAN FD length, got {n}")
        fd = True  # more than 8 bytes: CAN FD, in a format without the flag (CSV)
        want = dlc
    else:
        want = min(dlc, 8)
    if n != want:
        raise ValueError(f"{'truncated frame: ' if n < want else ''}expected {want} data bytes (DLC {dlc}), got {n}")
    return Frame(ts, ident, data, ext, False, False, channel, fd)
