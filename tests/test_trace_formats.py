"""Every trace format behaves the same in ``ecu-fdi replay`` (.log .asc .blf .csv .trc, .mf4).

The traces are a slice of the golden plant log (``tests/golden/plant_short.log``), written
here in each format by python-can's own writers (``can.Logger`` by suffix), then cut,
corrupted or edited with what the formats' specifications say about their layout (line
per frame; BLF objects behind a 144-byte header, each with a 16-byte ``LOBJ`` header
giving its size). Every case runs through the real command: ``ecu_fdi.shell.cli.main``
in-process, and the console script in a subprocess where the interpreter's own output
matters. Each case checks the exit code, the ``error: TRACE[:POS]:`` line and that no
traceback is shown. Random bytes come from seeded generators.

What is expected comes from outside the reader under test: line numbers and byte
offsets from the file as written, frame counts from a replay of the same frames as a
plain candump log (the path the golden tests pin down) or from python-can reading a
clean prefix of the file.
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import importlib.util
import itertools
import json
import random
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import bus_faults as bf
import can
import pytest
from can.util import len2dlc

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import Protector
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.logio import format_candump, parse_candump_line, read_candump
from ecu_fdi.core.calibration import RxConfig
from ecu_fdi.core.rx import Receiver
from ecu_fdi.shell.cli import main as ecu_main

GOLDEN = Path(__file__).parent / "golden" / "plant_short.log"
ECU_FDI = Path(sys.executable).parent / "ecu-fdi"
TEXT = (".log", ".asc", ".csv", ".trc")
HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None
needs_asammdf = pytest.mark.skipif(not HAVE_ASAMMDF, reason="asammdf not installed (pip install 'suspension-fdi[mdf]')")

#: A frame line of each text format as python-can writes it (header, comments and
#: trailers are other lines).
FRAME_LINE = {
    ".log": re.compile(r"\(\d"),
    ".asc": re.compile(r"\s*\d+\.\d+\s+(\d+|CANFD)\s"),
    ".csv": re.compile(r"[\d.e+-]+,0x"),
    ".trc": re.compile(r"\s*\d+\s+\d+\.\d+\s+(DT|FD)\s"),
}


@pytest.fixture(scope="module", autouse=True)
def _kalman_design_once():
    with bf.kalman_design_cached():
        yield


@functools.cache
def drive(n: int = 400) -> tuple[Frame, ...]:
    """The first ``n`` frames of the golden plant log (about a quarter of a second)."""
    return tuple(itertools.islice(read_candump(GOLDEN), n))


def relative(frames) -> list[Frame]:
    """The frames stamped from 0."""
    t0 = frames[0].timestamp
    return [dataclasses.replace(f, timestamp=round(f.timestamp - t0, 6)) for f in frames]


def message(f: Frame) -> can.Message:
    return can.Message(
        timestamp=f.timestamp,
        arbitration_id=f.arbitration_id,
        data=f.data,
        dlc=len(f.data),
        is_extended_id=f.is_extended_id,
        is_remote_frame=f.is_remote_frame,
        is_fd=f.is_fd,
    )


def write(path: Path, frames, **kw) -> Path:
    """``frames`` in the format of ``path``'s suffix, by python-can's writer for it."""
    with can.Logger(str(path), **kw) as logger:
        for f in frames:
            logger(message(f))
    return path


def frame_lines(path: Path) -> list[int]:
    """Line numbers (1-based) of the frame lines of a text trace, in file order."""
    pattern = FRAME_LINE["".join(path.suffixes[-1:])]
    return [i for i, line in enumerate(path.read_text().splitlines(), 1) if pattern.match(line)]


def edit_line(path: Path, lineno: int, edit) -> None:
    lines = path.read_text().splitlines(keepends=True)
    lines[lineno - 1] = edit(lines[lineno - 1])
    path.write_text("".join(lines))


def line_at(path: Path, lineno: int) -> tuple[int, bytes]:
    """Byte offset and bytes (without its line end) of line ``lineno`` (1-based)."""
    lines = path.read_bytes().split(b"\n")
    return sum(len(line) + 1 for line in lines[: lineno - 1]), lines[lineno - 1].rstrip(b"\r")


def cut_at(path: Path, offset: int) -> Path:
    path.write_bytes(path.read_bytes()[:offset])
    return path


def blf_objects(path: Path) -> list[tuple[int, int]]:
    """(offset, size) of the top-level objects of a BLF file (the log containers)."""
    data = path.read_bytes()
    off = struct.unpack_from("<L", data, 4)[0]  # the file header's size
    out = []
    while off + 16 <= len(data):
        sig, _, _, size, _ = struct.unpack_from("<4sHHLL", data, off)
        assert sig == b"LOBJ"
        out.append((off, size))
        off += size + size % 4
    return out


def run(capsys, *args) -> tuple[int, str, str]:
    rc = ecu_main(["replay", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def run_script(*args, pre: str = "") -> subprocess.CompletedProcess:
    """The console script (or, with ``pre``, the same entry point after ``pre`` ran)."""
    if pre:
        code = f"{pre}\nimport sys\nfrom ecu_fdi.shell.cli import main\nsys.exit(main(sys.argv[1:]))"
        cmd = [sys.executable, "-c", code, "replay", *map(str, args)]
    else:
        cmd = [str(ECU_FDI), "replay", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def assert_error(rc: int, err: str, pattern: str) -> None:
    """Exit 2, one ``error:`` line matching ``pattern`` (a regex after 'error: '), no traceback."""
    assert rc == 2, err
    assert "Traceback" not in err, err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert re.match(pattern, err[len("error: ") :]), f"{err!r} does not match {pattern!r}"


def report_of(capsys, tmp_path: Path, trace: Path, *extra) -> dict:
    rep = tmp_path / f"{trace.name}.json"
    rc, _, err = run(capsys, trace, "-q", "--report", rep, *extra)
    assert rc == 0, err
    return json.loads(rep.read_text())


# ------------------------------------------------------------------------------ bad files
def _asc_cut_in_a_frame(tmp: Path):
    p = write(tmp / "t.asc", drive())
    line = frame_lines(p)[150]
    start, text = line_at(p, line)
    m = re.search(rb" d 8( [0-9A-F]{2}){3}", text)  # the DLC and 3 of its 8 data bytes
    cut_at(p, start + m.end())
    return p, rf"{re.escape(str(p))}:{line}: truncated frame: expected 8 data bytes \(DLC 8\), got 3$"


def _asc_without_its_end(tmp: Path):
    p = write(tmp / "t.asc", drive())
    lines = p.read_text().splitlines(keepends=True)
    assert lines[-1].startswith("End TriggerBlock")
    p.write_text("".join(lines[:-1]))  # cut at a line end
    return p, rf"{re.escape(str(p))}:{len(lines) - 1}: truncated: expected 'End TriggerBlock'"


def _asc_gz_cut(tmp: Path):
    p = write(tmp / "t.asc", drive())
    gz = tmp / "t.asc.gz"
    gz.write_bytes(gzip.compress(p.read_bytes(), mtime=0))
    cut_at(gz, gz.stat().st_size // 2)
    return gz, rf"{re.escape(str(gz))}:\d+: cannot read past line \d+: .*EOFError"


def _csv_garbage(tmp: Path):
    p = tmp / "t.csv"
    p.write_bytes(bytes(random.Random(7).randrange(256) for _ in range(4000)))
    return p, rf"{re.escape(str(p))}:1: expected the CSV header 'timestamp,arbitration_id,"


def _csv_cut(tmp: Path):
    p = write(tmp / "t.csv", drive())
    line = frame_lines(p)[200]
    start, text = line_at(p, line)
    cut_at(p, start + len(text) - 5)  # in the base64 of the data
    return p, rf"{re.escape(str(p))}:{line}: "


def _trc_cut_in_the_data(tmp: Path):
    p = write(tmp / "t.trc", drive())
    line = frame_lines(p)[200]
    start, text = line_at(p, line)
    assert text.endswith(b" 00 00")
    cut_at(p, start + len(text) - 6)  # two data bytes gone
    return p, rf"{re.escape(str(p))}:{line}: truncated frame: expected 8 data bytes \(DLC 8\), got 6$"


def _trc_cut_in_the_columns(tmp: Path):
    p = write(tmp / "t.trc", drive())
    line = frame_lines(p)[200]
    start, text = line_at(p, line)
    cut_at(p, start + text.index(b" Rx") + 3)  # python-can drops such a line silently
    return p, rf"{re.escape(str(p))}:{line}: bad TRC line: expected more columns"


def _log_cut(tmp: Path):
    p = write(tmp / "t.log", drive())
    line = frame_lines(p)[200]
    start, text = line_at(p, line)
    cut_at(p, start + text.index(b"#") + 6)  # 5 hex digits of data
    return p, rf"{re.escape(str(p))}:{line}: odd number of hex digits"


def _blf_not_blf(tmp: Path):
    p = tmp / "t.blf"
    p.write_text("(0.0) vcan0 110#00\n" * 20)
    return p, rf"{re.escape(str(p))}: not a BLF file: expected the signature b'LOGG', got b'\(0\.0'$"


def _blf_short_header(tmp: Path):
    p = cut_at(write(tmp / "t.blf", drive()), 100)
    return p, rf"{re.escape(str(p))}: truncated: expected a file header of 144 bytes, got 100$"


def _small_containers(tmp: Path) -> Path:
    p = write(tmp / "t.blf", drive(), max_container_size=2048)
    assert len(blf_objects(p)) >= 5
    return p


def _blf_cut_in_an_object(tmp: Path):
    p = _small_containers(tmp)
    at, size = blf_objects(p)[3]
    cut_at(p, at + size // 2)
    return p, rf"{re.escape(str(p))}:byte {at}: truncated: the object needs {size} bytes"


def _blf_cut_between_objects(tmp: Path):
    p = _small_containers(tmp)
    at, _ = blf_objects(p)[3]
    cut_at(p, at)  # python-can reads this as a complete file; its header gives the full size
    return p, rf"{re.escape(str(p))}:byte {at}: truncated: the file header gives \d+ bytes, the file ends after {at}"


def _blf_corrupt_container(tmp: Path):
    p = _small_containers(tmp)
    at, size = blf_objects(p)[2]
    data = bytearray(p.read_bytes())
    rnd = random.Random(3)
    for i in range(at + 40, at + 60):  # inside the compressed data, behind both headers
        data[i] ^= rnd.randrange(1, 256)
    p.write_bytes(bytes(data))
    return p, rf"{re.escape(str(p))}:byte {at}: corrupt container: .*zlib\.error"


def _blf_bad_signature(tmp: Path):
    p = _small_containers(tmp)
    at, _ = blf_objects(p)[2]
    data = bytearray(p.read_bytes())
    data[at : at + 4] = b"XOBJ"
    p.write_bytes(bytes(data))
    return p, rf"{re.escape(str(p))}:byte {at}: corrupt object: expected the signature b'LOBJ', got b'XOBJ'"


def _mf4_cut(tmp: Path):
    p = write(tmp / "t.mf4", drive())
    cut_at(p, p.stat().st_size - 7)
    return p, rf"{re.escape(str(p))}: cannot read the \.mf4 file: "


BAD_FILES = {
    "asc cut in a frame line": _asc_cut_in_a_frame,
    "asc cut before its End TriggerBlock": _asc_without_its_end,
    "asc.gz cut": _asc_gz_cut,
    "csv of random bytes": _csv_garbage,
    "csv cut in a line": _csv_cut,
    "trc cut in the data": _trc_cut_in_the_data,
    "trc cut in the columns": _trc_cut_in_the_columns,
    "log cut in a line": _log_cut,
    "blf that is not one": _blf_not_blf,
    "blf cut in its header": _blf_short_header,
    "blf cut in an object": _blf_cut_in_an_object,
    "blf cut between objects": _blf_cut_between_objects,
    "blf with a corrupt container": _blf_corrupt_container,
    "blf with a bad object signature": _blf_bad_signature,
    "mf4 cut": pytest.param(_mf4_cut, marks=needs_asammdf),
}


@pytest.mark.parametrize("make", BAD_FILES.values(), ids=BAD_FILES.keys())
def test_a_truncated_or_corrupt_trace_is_an_error_with_its_position(make, tmp_path, capsys):
    path, pattern = make(tmp_path)
    rc, out, err = run(capsys, path, "-q", "--out", tmp_path / "never.log")
    assert_error(rc, err, pattern)
    assert out == "" and not (tmp_path / "never.log").exists()


@pytest.mark.parametrize(
    "make",
    [_blf_corrupt_container, _csv_garbage, pytest.param(_mf4_cut, marks=needs_asammdf)],
    ids=["blf", "csv", "mf4"],
)
def test_the_console_script_shows_one_error_line_and_no_traceback(make, tmp_path):
    """In a real interpreter: nothing the readers log or leave behind (asammdf logs its
    errors with tracebacks, and its half-built objects complain at exit) reaches stderr."""
    path, pattern = make(tmp_path)
    proc = run_script(path)
    assert_error(proc.returncode, proc.stderr, pattern)


def test_mf4_without_asammdf_says_what_to_install(tmp_path):
    path = tmp_path / "t.mf4"
    if HAVE_ASAMMDF:
        write(path, drive())
    else:
        path.write_bytes(b"MDF     4.10    " + bytes(random.Random(5).randrange(256) for _ in range(500)))
    proc = run_script(path, pre="import sys; sys.modules['asammdf'] = None  # as if it were not installed")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == f"error: {path}: .mf4 needs asammdf: pip install 'suspension-fdi[mdf]'\n"


@needs_asammdf
def test_an_mf4_gives_the_frames_of_the_same_trace_as_a_log(tmp_path, capsys):
    ref = report_of(capsys, tmp_path, write(tmp_path / "t.log", drive()))
    got = report_of(capsys, tmp_path, write(tmp_path / "t.mf4", drive()))
    assert got["frames"] == ref["frames"]


_LAZY_MF4 = """
import sys, can, ecu_fdi.contract.lazymdf as lazymdf
print("eager" if "asammdf" in sys.modules else "deferred", lazymdf.deferred())
sent = [can.Message(timestamp=0.01 * k, arbitration_id=0x110 + k, data=bytes([k] * 8)) for k in range(5)]
with can.Logger(sys.argv[1]) as log:  # python-can's MF4Writer, as a user of python-can would
    for m in sent:
        log(m)
got = list(can.LogReader(sys.argv[1]))
print("asammdf" in sys.modules, lazymdf.deferred())
print([(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in sent])
"""


@needs_asammdf
@pytest.mark.parametrize("first", ["ecu_fdi.contract", "asammdf"])
def test_python_cans_mf4_support_loads_at_the_first_mf4_file(first, tmp_path):
    """``ecu_fdi.contract`` defers python-can's asammdf import (0.9 s of a start-up) to the
    first MF4 file, and that file then reads and writes as with asammdf imported first."""
    code = f"import {first}\n" + _LAZY_MF4
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "t.mf4")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    before = "deferred True" if first == "ecu_fdi.contract" else "eager False"
    assert proc.stdout.splitlines() == [before, "True False", "True"]


# ------------------------------------------------------------------------------ --skip-bad
#: How to spoil the id 110 in a frame line of each text format (a G is no hex digit).
SPOIL_ID = {
    ".log": lambda line: line.replace(" 110#", " 11G#"),
    ".asc": lambda line: line.replace(" 110 ", " 11G "),
    ".csv": lambda line: line.replace(",0x110,", ",0x11g,"),
    ".trc": lambda line: line.replace(" 0110 ", " 011G "),
}


@pytest.mark.parametrize("fmt", TEXT)
def test_skip_bad_skips_and_counts_a_bad_line_in_every_text_format(fmt, tmp_path, capsys):
    frames = drive()
    k = [i for i, f in enumerate(frames) if f.arbitration_id == 0x110][20]  # a consumed frame, well after start
    path = write(tmp_path / f"t{fmt}", frames)
    line = frame_lines(path)[k]
    was = line_at(path, line)[1]
    edit_line(path, line, SPOIL_ID[fmt])
    assert line_at(path, line)[1] != was

    rc, _, err = run(capsys, path, "-q")
    assert_error(rc, err, rf"{re.escape(str(path))}:{line}: ")

    rep = tmp_path / "skip.json"
    rc, out, err = run(capsys, path, "--skip-bad", "--report", rep)
    assert rc == 0, err
    got = json.loads(rep.read_text())
    assert [(b["line"], b["position"]) for b in got["bad_lines"]] == [(line, str(line))]
    assert f"skipped 1 malformed line(s), first at line {line}: " in out
    # the same as the trace without that frame, read as a plain candump log
    ref = report_of(capsys, tmp_path, write(tmp_path / "ref.log", frames[:k] + frames[k + 1 :]))
    assert got["frames"] == ref["frames"]


def test_skip_bad_in_a_blf_keeps_what_came_before_a_corrupt_container(tmp_path, capsys):
    path, _ = _blf_corrupt_container(tmp_path)
    at, _ = blf_objects(path)[2]
    prefix = tmp_path / "prefix.blf"
    prefix.write_bytes(path.read_bytes()[:at])
    before = len(list(can.BLFReader(str(prefix))))  # what python-can reads of the containers before it
    assert 0 < before < len(drive())

    rep = tmp_path / "skip.json"
    rc, out, err = run(capsys, path, "--skip-bad", "--report", rep)
    assert rc == 0, err
    got = json.loads(rep.read_text())
    assert [(b["line"], b["position"]) for b in got["bad_lines"]] == [(None, f"byte {at}")]
    assert "the rest of the file is skipped" in got["bad_lines"][0]["reason"]
    assert f"frames: {before} read," in out and f"skipped 1 bad part(s) of the file, first at byte {at}: " in out
    ref = report_of(capsys, tmp_path, write(tmp_path / "ref.log", drive()[:before]))
    assert got["frames"] == ref["frames"]


def test_a_blf_frame_that_fails_the_checks_is_skipped_alone(tmp_path, capsys):
    frames = list(drive())
    frames[100] = dataclasses.replace(frames[100], arbitration_id=0x800)  # no standard id
    path = write(tmp_path / "t.blf", frames)
    rc, _, err = run(capsys, path, "-q")
    assert_error(rc, err, rf"{re.escape(str(path))}:frame 101: bad id 0x800: expected a standard id up to 7FF$")
    got = report_of(capsys, tmp_path, path, "--skip-bad")
    assert [b["position"] for b in got["bad_lines"]] == ["frame 101"]
    ref = report_of(capsys, tmp_path, write(tmp_path / "ref.log", frames[:100] + frames[101:]))
    assert got["frames"] == ref["frames"]


# ------------------------------------------------------------------------------ no frames
@pytest.mark.parametrize("fmt", [*TEXT, ".blf", ".asc.gz", pytest.param(".mf4", marks=needs_asammdf)])
def test_an_empty_trace_is_an_error_not_a_clean_bill_of_health(fmt, tmp_path, capsys):
    path = tmp_path / f"empty{fmt}"
    path.write_bytes(b"")
    rc, out, err = run(capsys, path)
    assert_error(rc, err, rf"{re.escape(str(path))}: no frames: the file is empty$")
    assert "no DTC failed" not in out


@pytest.mark.parametrize("fmt", [".asc", ".csv", ".blf", ".log"])
def test_a_trace_with_no_frame_in_it_is_an_error(fmt, tmp_path, capsys):
    path = tmp_path / f"none{fmt}"
    if fmt == ".log":
        path.write_text("# a comment, no frame\n\n")
    else:
        write(path, [])  # python-can's header (and trailer) without a frame
    assert path.stat().st_size > 0
    rc, out, err = run(capsys, path)
    assert_error(rc, err, rf"{re.escape(str(path))}: no frames: ")
    assert "no DTC failed" not in out


@pytest.mark.parametrize("fmt", [".log", ".asc"])
def test_a_trace_whose_every_line_was_skipped_is_an_error(fmt, tmp_path, capsys):
    frames = [f for f in drive() if f.arbitration_id == 0x110][:3]
    path = write(tmp_path / f"t{fmt}", frames)
    lines = frame_lines(path)
    for line in lines:
        edit_line(path, line, SPOIL_ID[fmt])
    rc, out, err = run(capsys, path, "--skip-bad")
    assert_error(
        rc,
        err,
        rf"{re.escape(str(path))}: no frames: every frame line was skipped as bad "
        rf"\(3 line\(s\), the first at line {lines[0]}: ",
    )
    assert "no DTC failed" not in out


# ------------------------------------------------------------------------------ time
#: The timestamp of a frame line: where it is, and its unit in seconds.
TIME_FIELD = {
    ".log": (re.compile(r"\((?P<t>[\d.]+)\)"), 1.0),
    ".asc": (re.compile(r"\s*(?P<t>\d+\.\d+)\s"), 1.0),
    ".csv": (re.compile(r"(?P<t>[\d.e+]+),"), 1.0),
    ".trc": (re.compile(r"\s*\d+\s+(?P<t>\d+\.\d+)\s"), 1e-3),
}


@pytest.mark.parametrize("fmt", [*TEXT, ".blf"])
def test_time_that_runs_backwards_is_an_error_at_its_position(fmt, tmp_path, capsys):
    frames = list(drive())
    k = 300  # about 0.19 s into the trace
    if fmt == ".blf":  # python-can's BLF writer keeps the stamps it is given
        frames[k] = dataclasses.replace(frames[k], timestamp=frames[k - 1].timestamp - 0.1)
        path = write(tmp_path / "t.blf", frames)
        where = f"frame {k + 1}"
    else:  # the text writers clamp such a stamp: edit the written line
        path = write(tmp_path / f"t{fmt}", frames)
        pattern, unit = TIME_FIELD[fmt]
        lines = frame_lines(path)
        before = float(pattern.match(path.read_text().splitlines()[lines[k - 1] - 1]).group("t"))

        def back(line: str) -> str:
            m = pattern.match(line)
            return line[: m.start("t")] + f"{before - 0.1 / unit:.6f}" + line[m.end("t") :]

        edit_line(path, lines[k], back)
        where = str(lines[k])
    rc, _, err = run(capsys, path, "-q")
    assert_error(rc, err, rf"{re.escape(str(path))}:{where}: time runs backwards: ")


@pytest.mark.parametrize("where", ["last, after stamps from 0", "first, before epoch stamps"])
def test_a_line_stamped_1e9_s_is_a_power_cycle_and_does_not_hang(where, tmp_path, capsys):
    """A gap longer than MAX_GAP_S is a power cycle: not ticked through (1e9 s would take
    2e11 ticks), reported in the text output and the report."""
    stray = Frame(1e9, 0x110, drive()[0].data)
    if where.startswith("last"):
        frames = [*relative(drive()), stray]
    else:
        frames = [stray, *drive()]  # stamped from 2026-01-01
    normal = write(tmp_path / "normal.log", [f for f in frames if f is not stray])
    path = write(tmp_path / "t.log", frames)
    ref = report_of(capsys, tmp_path, normal)

    rep = tmp_path / "t.json"
    started = time.perf_counter()
    rc, out, err = run(capsys, path, "--report", rep)
    took = time.perf_counter() - started
    assert rc == 0, err
    got = json.loads(rep.read_text())
    assert took < 60
    assert got["ticks"] <= ref["ticks"] + 3  # bounded by the trace's content
    assert len(got["power_cycles"]) == 1
    gap = got["power_cycles"][0]
    assert gap["to_s"] - gap["from_s"] > 1e8
    assert "power cycles: 1 (gaps of more than 5 s" in out


def test_a_line_stamped_1e9_s_in_the_middle_makes_the_next_one_go_back(tmp_path, capsys):
    frames = relative(drive())
    frames.insert(200, Frame(1e9, 0x110, frames[0].data))
    path = write(tmp_path / "t.log", frames)
    rc, _, err = run(capsys, path, "-q")
    assert_error(rc, err, rf"{re.escape(str(path))}:202: time runs backwards: ")


# ------------------------------------------------------------------------------ CAN FD, extended
def _extras(t: float) -> list[Frame]:
    """Frames of other kinds at ``t``: one CAN FD frame of a DBC id, three of other nodes."""
    return [
        Frame(t, 0x110, bytes(range(64)), is_fd=True),  # a DBC id (consumed) as CAN FD: fd
        Frame(t, 0x5AB, bytes(12), is_fd=True),  # another node, CAN FD: unknown
        Frame(t, 0x110, bytes(8), is_extended_id=True),  # extended 0x110: not the DBC's standard 0x110: unknown
        Frame(t, 0x1ABCDE, bytes(16), is_extended_id=True, is_fd=True),  # extended CAN FD: unknown
    ]


def _write_trc(path: Path, frames) -> Path:
    """A TRC 2.1 file: python-can's writer for the classic frames (it skips CAN FD ones),
    the CAN FD frames as lines of type FD in the same columns (N O T B I d R L D)."""
    classic = [f for f in frames if not f.is_fd]
    write(path, classic)
    lines = path.read_text().splitlines()
    rows = frame_lines(path)
    body = iter(lines[n - 1] for n in rows)
    out = []
    for n, f in enumerate(frames):
        if not f.is_fd:
            out.append(next(body))
            continue
        ident = f"{f.arbitration_id:07X}" if f.is_extended_id else f"{f.arbitration_id:04X}"
        out.append(
            f"{n:>7} {(f.timestamp - classic[0].timestamp) * 1000:13.3f} FD {1:>2} {ident:>8} Rx -  "
            f"{len2dlc(len(f.data)):<4} {' '.join(f'{b:02X}' for b in f.data)}"
        )
    path.write_text("\n".join([*lines[: rows[0] - 1], *out, *lines[rows[-1] :]]) + "\n")
    return path


@pytest.mark.parametrize("fmt", [".log", ".asc", ".blf", ".trc", ".csv"])
def test_can_fd_and_extended_frames_are_counted_alike_in_every_format(fmt, tmp_path, capsys):
    frames = list(drive())
    k = [i for i, f in enumerate(frames) if f.arbitration_id == 0x111][10]  # a consumed frame
    assert 50 < k < 150
    extras = _extras(frames[150].timestamp)
    if fmt == ".csv":  # no CAN FD flag: an 8-byte CAN FD frame would be a classic one there
        stream, reference, fd = [*frames[:151], *extras, *frames[151:]], frames, 1
    else:  # frame k as a CAN FD frame (same id, same data): not the DBC's message
        base = [*frames]
        base[k] = dataclasses.replace(frames[k], is_fd=True)
        stream = [*base[:151], *extras, *base[151:]]
        reference, fd = frames[:k] + frames[k + 1 :], 2
    path = _write_trc(tmp_path / "t.trc", stream) if fmt == ".trc" else write(tmp_path / f"t{fmt}", stream)

    got = report_of(capsys, tmp_path, path)
    ref = report_of(capsys, tmp_path, write(tmp_path / "ref.log", reference))
    expected = {**ref["frames"], "unknown": ref["frames"]["unknown"] + 3, "fd": fd}
    assert got["frames"] == expected


def test_the_receiver_rejects_a_dbc_id_as_can_fd_and_counts_it():
    db = default_database()
    rx = Receiver(db, RxConfig())
    protect = Protector(db, "CORNER_FL")
    good = protect.encode({"SpringForce_FL": 3800.0, "WheelSpeedZ_FL": 0.0})
    rx.on_frame(Frame(0.0, 0x110, good, is_fd=True))  # consumed id, right length and CRC
    rx.on_frame(Frame(0.0, 0x300, bytes(8), is_fd=True))  # the ECU's own FDI_Status id
    rx.on_frame(Frame(0.0, 0x5AB, bytes(64), is_fd=True))  # no DBC id
    c = rx.counts
    assert (c["fd"], c["unknown"], c["received"], c["dlc"], c["crc"], c["own"]) == (2, 1, 0, 0, 0, 0)
    assert rx.message_states()["CORNER_FL"]["state"] == "NODATA"  # nothing reached the E2E check
    assert rx.report()["fd"] == 2


# ------------------------------------------------------------------------------ the .log parser
def test_the_log_parser_reads_can_fd_frames_as_candump_writes_them():
    f = parse_candump_line("(1.5) can0 123##1" + "AB" * 12 + "\n")
    assert (f.arbitration_id, f.is_fd, f.data, f.is_extended_id) == (0x123, True, b"\xab" * 12, False)
    f = parse_candump_line("(1.5) can0 1ABCDE00##0\n")  # no data
    assert (f.arbitration_id, f.is_fd, f.data, f.is_extended_id) == (0x1ABCDE00, True, b"", True)
    f = parse_candump_line("(1.5) can0 123#0011223344556677_9\n")  # candump -8: a raw DLC of 9
    assert (f.data, f.is_fd) == (bytes.fromhex("0011223344556677"), False)
    fd = Frame(2.0, 0x110, bytes(range(16)), is_fd=True)
    back = parse_candump_line(format_candump(fd))
    assert (back.arbitration_id, back.data, back.is_fd) == (0x110, fd.data, True)


@pytest.mark.parametrize(
    "line, reason",
    [
        ("(0.1) vcan0 123##1" + "00" * 9, "expected a CAN FD length"),
        ("(0.1) vcan0 123##G00", "expected a hex flags digit"),
        ("(0.1) vcan0 800#00", "expected a standard id up to 7FF"),
        ("(0.1) vcan0 1234567890#00", "at most 8 hex digits"),
        ("(nan) vcan0 123#00", "expected a finite number"),
        ("(inf) vcan0 123#00", "expected a finite number"),
    ],
)
def test_the_log_parser_rejects_what_candump_would_not_write(line, reason):
    with pytest.raises(ValueError, match=reason):
        parse_candump_line(line)


def test_replay_help_says_what_bad_input_gets(capsys):
    with pytest.raises(SystemExit) as exc:
        ecu_main(["replay", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for needle in (
        "error: TRACE[:POS]: what",
        "no frames",
        "--skip-bad counts and reports",
        "byte N",
        "frame N",
        "power cycle",
        "asammdf",
        "runs backwards",
        "counted as 'fd'",
    ):
        assert needle in text, needle
