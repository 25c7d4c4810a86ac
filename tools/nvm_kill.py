#!/usr/bin/env python3
"""Kill test of the NvM (``make kill-test``): SIGKILL the ECU at many points of its writes.

The ECU's life is a fixed script (:data:`SCRIPT`) of *phases*, each one power-up of an
``Ecu`` built by ``startup.make_ecu`` from the NvM directory, with a
``MemoryKeeper``, driven by ``FrameTicker`` over a stored trace (``tests/golden/inputs``:
the damper fault of ``bs2.log.gz``, the healthy drive of ``nominal.log.gz``), with scripted
events at fixed ECU times: ClearDiagnosticInformation (``14 FF FF FF`` through
``Dcm.handle``, its writes to ``keeper.submit``), operation-cycle restarts (routine
``31 01 02 03``; the calibration ages a confirmed DTC out after 2 passed cycles), a learning
(``FDI_LearnRequest`` Start / Stop: the calibration's learning targets are 5 % so that 10 s
of the healthy drive complete it) that is adopted and stored, and its clearing (routine
``31 01 02 02`` behind SecurityAccess: an erase). Between phases the ECU is switched off
(``keeper.close()``) and the next phase powers up from what the directory holds. Over the
script C1A21-92 is confirmed, cleared, confirmed again, aged out, confirmed a third time;
the baseline is stored, then erased.

Each phase runs in a child forked from this process after the imports (milliseconds per
child). The child reports on a pipe, around every block write of the keeper's writer thread:
``S seq block digest`` before it (the digest of the record's canonical JSON, ``-`` for an
erase) and ``D seq`` once ``Nvm.write`` / ``Nvm.erase`` returned, i.e. once it is durable.
So "reported" means: a ``D`` line, written only after the data is on disk. A kill between
the end of a write and its ``D`` leaves that write *in flight* for the parent, which then
accepts either the old or the new state of the block, but nothing older than the last
``D``.

**The oracle** runs the script once without kills, in *sync* mode (the tick loop waits for
the writer after every tick), so that every state the DTC memory takes at a tick end or a
request is written: the committed states S_0..S_n of each block, by digest, and for every
write step of ``ecu_fdi.shell.nvm.WRITE_STEPS`` which passage belongs to which write and
which copy. The NvM directory at each phase's start is kept, so a kill point only runs its
own phase. A *dry run* of each phase in *free* mode (the keeper as the live ECU uses it:
the tick thread never waits, latest wins) measures the phase's duration and checks that
it ends in the oracle's state.

**Kill points**, shuffled, two children at a time (``--jobs``):

* *hook*: every step of ``WRITE_STEPS`` times every k-th passage of it over the whole script
  (``FDI_NVM_KILL_AT=STEP:N``: the process SIGKILLs itself there), in sync mode, so that the
  N-th passage is the same write and copy as in the oracle. The parent knows the write and
  the copy it kills: the block must then hold exactly the new record if copy a was renamed
  already (step ``renamed`` or ``dir-synced`` of copy a, any step of copy b), else exactly
  the block's last completed state;
* *random*: a SIGKILL from the parent at a seeded random time of the phase (free mode),
  anywhere in the ticks, the requests, or a write (an erase too, which has no hook).

**After each kill** the directory is opened afresh: ``Nvm(dir).read`` of ``dem`` and
``baseline``, and ``make_ecu`` (``Dem.restore``, the stored baseline) as the restarted ECU
does. Figures: *memories unreadable* (a block with no whole copy, or a record the start-up
refuses); *DTCs lost* (confirmed in the state the block must hold, not confirmed in the
restarted ECU); *DTCs invented* (confirmed in the restarted ECU, not in that state). The
state it "must hold" is the last reported (``D``) state of the block, or the in-flight one
(random kills), or the exact one (hook kills); a loaded record that is neither (an older
committed state, or one never committed) counts in *off the window* even if its confirmed
DTCs agree, and the baseline block counts its own lost / invented. ``main`` exits 1 if any
of these is non-zero, 2 if the harness itself failed (a hook that did not strike where the
oracle says, a workload that differs from the oracle).

    python tools/nvm_kill.py --points 1000 --seed 1    # make kill-test
"""

from __future__ import annotations

import os

# one thread per child: the pool of two children uses the two cores (set before numpy's import)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import gzip  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import random  # noqa: E402
import select  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

from ecu_fdi.contract.dbc import default_database  # noqa: E402
from ecu_fdi.contract.e2e import Protector  # noqa: E402
from ecu_fdi.contract.logio import read_trace  # noqa: E402
from ecu_fdi.contract.uds import CONFIRMED_DTC, security_key  # noqa: E402
from ecu_fdi.core.calibration import Calibration, load_calibration  # noqa: E402
from ecu_fdi.core.dcm import BASELINE_BLOCK, DEM_BLOCK, EVIDENCE_BLOCK, Dcm, Identity  # noqa: E402
from ecu_fdi.core.dtc import dtc_to_str  # noqa: E402
from ecu_fdi.core.ecu import FrameTicker  # noqa: E402
from ecu_fdi.core.learnctl import COMMAND_MESSAGE  # noqa: E402
from ecu_fdi.shell.learn import command_frame  # noqa: E402
from ecu_fdi.shell.memory import MemoryKeeper  # noqa: E402
from ecu_fdi.shell.nvm import KILL_ENV, WRITE_STEPS, Nvm  # noqa: E402
from ecu_fdi.shell.startup import make_ecu  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
INPUTS = ROOT / "tests" / "golden" / "inputs"
TRACES = {"fault": "bs2.log.gz", "healthy": "nominal.log.gz"}
BLOCKS = (DEM_BLOCK, BASELINE_BLOCK, EVIDENCE_BLOCK)  # the evidence block: written by a clear (erased)
SEED_BYTES = b"\x12\x34\x56\x78"  # SecurityAccess seeds of the workload (the key follows from it)
#: steps after which copy a holds the new record (a kill there must find the new one)
RENAMED = ("renamed", "dir-synced")


@dataclass(frozen=True, slots=True)
class Phase:
    """One power-up: ``trace`` driven for ``duration_s`` ECU seconds, ``events`` at ECU times."""

    trace: str
    duration_s: float
    events: tuple[tuple[float, str], ...] = ()


#: The ECU's life (module docstring). Events: clear, cycle, learn-start, learn-stop, clear-baseline.
SCRIPT: tuple[Phase, ...] = (
    Phase("fault", 9.0, ((5.0, "clear"), (7.5, "cycle"))),  # confirmed at 3.8 s; cleared; confirmed again
    Phase("healthy", 12.0, ((0.0, "learn-start"), (3.0, "cycle"), (6.0, "cycle"), (10.0, "learn-stop"))),
    Phase("fault", 8.0, ((2.0, "clear-baseline"), (6.5, "cycle"))),  # the baseline erased; confirmed again
    Phase("healthy", 3.0),  # powers up with it
)


def workload_calibration(cal: Calibration) -> Calibration:
    """``cal`` with aging after 2 passed cycles and learning targets a 10 s drive completes."""
    return dataclasses.replace(
        cal,
        dem=dataclasses.replace(cal.dem, aging_cycles=2),
        learning=dataclasses.replace(cal.learning, target_sigma_Ks=0.05, target_sigma_Bs=0.05, target_sigma_body=0.05),
    )


def digest(record: dict | None) -> str | None:
    """The digest of a record's canonical JSON (None: no record)."""
    if record is None:
        return None
    text = json.dumps(record, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


class HarnessError(Exception):
    """The harness could not do what it set out to (not a finding about the NvM)."""


# -- the child's side ----------------------------------------------------------------------


class Reporter:
    """Lines to the parent on a pipe (each one ``os.write``: atomic, and kept by the pipe when the
    child dies). ``keep``: the oracle's list of every record written."""

    def __init__(self, fd: int, keep: list | None = None) -> None:
        self.fd = fd
        self.keep = keep
        self.seq = 0

    def say(self, line: str) -> None:
        os.write(self.fd, (line + "\n").encode())


class ReportingNvm:
    """What the keeper's writer thread writes through: ``S`` before each write, ``D`` once durable."""

    def __init__(self, nvm: Nvm, reporter: Reporter) -> None:
        self.nvm = nvm
        self.rep = reporter

    def _do(self, block: str, record: dict | None, action: Callable[[], None]) -> None:
        rep = self.rep
        rep.seq += 1
        seq = rep.seq
        d = digest(record)
        if rep.keep is not None:
            rep.keep.append([block, d, record])
        rep.say(f"S {seq} {block} {d or '-'}")
        try:
            action()
        except BaseException:
            rep.say(f"F {seq}")
            raise
        rep.say(f"D {seq}")

    def write(self, block: str, record: dict) -> None:
        self._do(block, record, lambda: self.nvm.write(block, record))

    def erase(self, block: str) -> None:
        self._do(block, None, lambda: self.nvm.erase(block))


class _PassageLog:
    """The oracle's write hook: reports every passage of a write step (``P step``)."""

    def __init__(self, reporter: Reporter) -> None:
        self.rep = reporter

    def __call__(self, step: str) -> None:
        self.rep.say(f"P {step}")


class Workload:
    """The script, the calibration and the traces, loaded once before the children fork."""

    def __init__(self, script: tuple[Phase, ...] = SCRIPT) -> None:
        self.script = script
        self.db = default_database()
        self.cal = workload_calibration(load_calibration())
        self.frames = {}
        with tempfile.TemporaryDirectory() as tmp:
            for name in sorted({ph.trace for ph in script}):
                log = Path(tmp) / f"{name}.log"
                log.write_bytes(gzip.decompress((INPUTS / TRACES[name]).read_bytes()))
                frames = list(read_trace(log))
                longest = max(ph.duration_s for ph in script if ph.trace == name)
                self.frames[name] = [f for f in frames if f.timestamp - frames[0].timestamp < longest]

    def run_phase(self, p: int, nvm_dir: Path, rep: Reporter, sync: bool, log_passages: bool = False) -> None:
        """Power up from ``nvm_dir``, drive phase ``p``, switch off (everything written)."""
        phase = self.script[p]
        ecu, st = make_ecu(self.cal, self.db, nvm_dir)
        if log_passages:
            st.nvm.hook = _PassageLog(rep)
        keeper = MemoryKeeper(ecu, ReportingNvm(st.nvm, rep))
        dcm = Dcm(ecu, Identity(), lambda: SEED_BYTES)
        ticker = FrameTicker(ecu)
        protector = Protector(self.db, COMMAND_MESSAGE)
        last_t = 0.0

        def after(out) -> None:
            nonlocal last_t
            last_t = out.t
            keeper.after_tick(out)
            dcm.after_tick(out)
            if sync:
                keeper.flush()

        def request(payload: bytes) -> bytes:
            answer = dcm.handle(payload, False, last_t)
            if answer.negative or answer.response is None:
                raise HarnessError(f"request {payload.hex(' ')}: answer {answer.response!r}")
            if answer.writes:
                keeper.submit(answer.writes, lambda ok, problem: None)
                if sync:
                    keeper.flush()
            return answer.response

        def event(what: str, stamp: float) -> None:
            if what in ("learn-start", "learn-stop"):
                cmd = command_frame(self.db, protector, stamp, "Start" if what == "learn-start" else "Stop")
                for out in ticker.feed(cmd):
                    after(out)
            elif what == "clear":
                request(b"\x14\xff\xff\xff")
            elif what == "cycle":
                request(b"\x10\x03")
                request(b"\x31\x01\x02\x03")
                request(b"\x10\x01")
            elif what == "clear-baseline":
                request(b"\x10\x03")
                seed = request(b"\x27\x01")[2:6]
                request(b"\x27\x02" + security_key(seed))
                request(b"\x31\x01\x02\x02")
                request(b"\x10\x01")
            else:
                raise HarnessError(f"unknown event {what!r}")

        frames = self.frames[phase.trace]
        t0 = frames[0].timestamp
        events = sorted(phase.events)
        i = 0
        for f in frames:
            t = f.timestamp - t0
            if t >= phase.duration_s:
                break
            while i < len(events) and events[i][0] <= t:
                event(events[i][1], f.timestamp)
                i += 1
            for out in ticker.feed(f):
                after(out)
        out = ticker.finish()
        if out is not None:
            after(out)
        keeper.close()


def _child(wl: Workload, p: int, nvm_dir: Path, fd: int, sync: bool, kill_at: str | None, record: Path | None):
    code = 0
    try:
        if kill_at:
            os.environ[KILL_ENV] = kill_at
        else:
            os.environ.pop(KILL_ENV, None)
        rep = Reporter(fd, [] if record is not None else None)
        wl.run_phase(p, nvm_dir, rep, sync, log_passages=record is not None)
        if record is not None:
            record.write_text(json.dumps(rep.keep))
        rep.say("E")
    except BaseException:
        traceback.print_exc()
        code = 3
    os._exit(code)


def spawn(
    wl: Workload, p: int, nvm_dir: Path, sync: bool, kill_at: str | None = None, record: Path | None = None
) -> tuple[int, int]:
    """Fork a child running phase ``p`` in ``nvm_dir``: (pid, the read end of its report pipe)."""
    r, w = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        _child(wl, p, nvm_dir, w, sync, kill_at, record)
    os.close(w)
    return pid, r


def _collect(pid: int, fd: int) -> tuple[list[str], int]:
    """Read a child's reports to the end, then its exit status."""
    chunks = []
    while True:
        data = os.read(fd, 65536)
        if not data:
            break
        chunks.append(data)
    os.close(fd)
    _, status = os.waitpid(pid, 0)
    return b"".join(chunks).decode().splitlines(), status


# -- reports ---------------------------------------------------------------------------


@dataclass
class Trail:
    """What a child's reports say about its writes."""

    completed: dict[str, str | None]  # block -> digest of its last D'd state (None: no record)
    inflight: tuple[int, str, str | None] | None  # (seq, block, digest) started, not reported done
    writes: list[tuple[int, str, str | None]]  # every S, in order
    passages: list[tuple[str, int]]  # (step, seq of the write it belongs to), in order
    ended: bool


def parse_reports(lines: list[str], start: dict[str, str | None]) -> Trail:
    completed = dict(start)
    started: dict[int, tuple[int, str, str | None]] = {}
    inflight = None
    writes: list[tuple[int, str, str | None]] = []
    passages: list[tuple[str, int]] = []
    ended = False
    for line in lines:
        kind, *rest = line.split()
        if kind == "S":
            seq, block, d = int(rest[0]), rest[1], (None if rest[2] == "-" else rest[2])
            inflight = started[seq] = (seq, block, d)
            writes.append(inflight)
        elif kind == "D":
            seq, block, d = started[int(rest[0])]
            completed[block] = d
            inflight = None
        elif kind == "F":
            inflight = None  # the write failed (said to the caller); the block may hold either state
        elif kind == "P":
            if inflight is None:
                raise HarnessError(f"a write-step passage outside a write: {line!r}")
            passages.append((rest[0], inflight[0]))
        elif kind == "E":
            ended = True
    return Trail(completed, inflight, writes, passages, ended)


# -- the oracle ------------------------------------------------------------------------


@dataclass
class Oracle:
    """The uninterrupted script: committed states, phase starts, passages, durations."""

    records: dict[str, dict]  # digest -> record, every committed state of every block
    order: dict[str, dict[str | None, int]]  # block -> digest -> index in its history (None: 0)
    starts: list[dict[str, str | None]]  # per phase: the blocks' states at its power-up
    start_dirs: list[Path]  # per phase: a copy of the directory at its power-up
    passages: list[dict[str, list[tuple[int, int]]]]  # per phase, step -> [(write seq, copy index)]
    durations: list[float] = field(default_factory=list)  # per phase, wall seconds of a free-mode run

    def confirmed(self, d: str | None) -> set[int]:
        rec = self.records.get(d) if d is not None else None
        if rec is None:
            return set()
        return {dtc for dtc, s in zip(rec["dtcs"], rec["status"], strict=True) if s & CONFIRMED_DTC}


def build_oracle(wl: Workload, root: Path, say: Callable[[str], None] = print) -> Oracle:
    """Run the script once in sync mode (the committed states), then each phase once in free mode."""
    work = root / "oracle"
    work.mkdir()
    records: dict[str, dict] = {}
    order: dict[str, dict[str | None, int]] = {b: {None: 0} for b in BLOCKS}
    starts, start_dirs, passages = [], [], []
    state: dict[str, str | None] = dict.fromkeys(BLOCKS)
    for p in range(len(wl.script)):
        start_dir = root / f"start-{p}"
        shutil.copytree(work, start_dir)
        starts.append(dict(state))
        start_dirs.append(start_dir)
        dump = root / f"oracle-{p}.json"
        pid, fd = spawn(wl, p, work, sync=True, record=dump)
        lines, status = _collect(pid, fd)
        if status != 0:
            raise HarnessError(f"the oracle's phase {p} failed (status {status}): see its traceback above")
        trail = parse_reports(lines, state)
        for block, d, rec in json.loads(dump.read_text()):
            if d is not None:
                records[d] = rec
            order[block].setdefault(d, len(order[block]))
        per_step: dict[str, list[tuple[int, int]]] = {s: [] for s in WRITE_STEPS}
        within: Counter = Counter()
        for step, seq in trail.passages:
            per_step[step].append((seq, within[seq, step]))
            within[seq, step] += 1
        passages.append(per_step)
        state = trail.completed
        read = {b: Nvm(work).read(b) for b in BLOCKS}
        if any(r.problem for r in read.values()) or {b: digest(read[b].record) for b in BLOCKS} != state:
            raise HarnessError(f"the oracle's directory after phase {p} does not hold its last writes")
        n_writes = sum(1 for w in trail.writes if w[2] is not None)
        say(f"oracle: phase {p} ({wl.script[p].trace}, {wl.script[p].duration_s:g} s): {n_writes} writes")
    oracle = Oracle(records, order, starts, start_dirs, passages)
    ends = starts[1:] + [state]
    for p in range(len(wl.script)):  # free mode: the durations, and the same end
        run = root / f"dry-{p}"
        shutil.copytree(start_dirs[p], run)
        t0 = time.perf_counter()
        pid, fd = spawn(wl, p, run, sync=False)
        lines, status = _collect(pid, fd)
        oracle.durations.append(time.perf_counter() - t0)
        trail = parse_reports(lines, starts[p])
        if status != 0 or not trail.ended:
            raise HarnessError(f"the free-mode run of phase {p} failed (status {status})")
        strange = [w for w in trail.writes if w[2] not in order[w[1]]]
        if strange or trail.completed != ends[p]:
            raise HarnessError(f"the free-mode run of phase {p} differs from the oracle: {strange or trail.completed}")
        shutil.rmtree(run)
    return oracle


# -- kill points -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Point:
    index: int
    kind: str  # "hook" or "random"
    phase: int
    step: str | None = None  # hook: the write step
    passage: int | None = None  # hook: N of STEP:N, within the phase (from 1)
    delay: float | None = None  # random: seconds after the fork


def plan(oracle: Oracle, points: int, seed: int, hook_share: float = 0.5) -> list[Point]:
    """Hook points at every step, every k-th passage over the script; random times for the rest."""
    rng = random.Random(seed)
    total = {s: sum(len(ph[s]) for ph in oracle.passages) for s in WRITE_STEPS}
    budget = min(round(points * hook_share), sum(total.values()))
    k = max(1, math.ceil(sum(total.values()) / budget)) if budget else 0
    out: list[tuple] = []
    for s in WRITE_STEPS if k else ():
        flat = [(p, n + 1) for p, ph in enumerate(oracle.passages) for n in range(len(ph[s]))]
        out.extend(("hook", p, s, n, None) for p, n in flat[rng.randrange(k) :: k])
    out = out[:points]
    durations = oracle.durations
    for _ in range(points - len(out)):
        p = rng.choices(range(len(durations)), weights=durations)[0]
        out.append(("random", p, None, None, rng.uniform(0.0, durations[p])))
    rng.shuffle(out)
    return [Point(i, *o) for i, o in enumerate(out)]


# -- one point's check -----------------------------------------------------------------


@dataclass
class Outcome:
    point: Point
    killed: bool = False
    in_write: bool = False  # killed while a write (or an erase) was in flight
    lost: int = 0
    invented: int = 0
    unreadable: int = 0
    baseline_lost: int = 0
    baseline_invented: int = 0
    off_window: int = 0
    harness: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def bad(self) -> bool:
        return any(
            (
                self.lost,
                self.invented,
                self.unreadable,
                self.baseline_lost,
                self.baseline_invented,
                self.off_window,
                self.harness,
            )
        )


def expected_states(oracle: Oracle, pt: Point, trail: Trail) -> tuple[dict[str, list[str | None]], str | None]:
    """Per block, the states it may hold after this kill (exact for a hook kill); a harness problem."""
    allowed = {b: [trail.completed[b]] for b in BLOCKS}
    if pt.kind == "hook":
        table = oracle.passages[pt.phase][pt.step]
        seq, copy = table[pt.passage - 1]
        if trail.ended or trail.inflight is None or trail.inflight[0] != seq:
            return allowed, f"hook {pt.step}:{pt.passage} did not strike in write {seq} (reports: {trail.inflight})"
        _, block, d = trail.inflight
        if copy > 0 or pt.step in RENAMED:
            allowed[block] = [d]  # copy a holds the new record
    elif trail.inflight is not None:
        _, block, d = trail.inflight
        allowed[block].append(d)
    return allowed, None


def check(wl: Workload, oracle: Oracle, pt: Point, nvm_dir: Path, lines: list[str], status: int) -> Outcome:
    """What the restarted ECU finds in ``nvm_dir`` against what the child reported (module docstring)."""
    res = Outcome(pt, killed=os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL)
    if not res.killed and not (os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0):
        res.harness += 1
        res.notes.append(f"the child failed (status {status})")
    trail = parse_reports(lines, oracle.starts[pt.phase])
    allowed, problem = expected_states(oracle, pt, trail)
    if problem:
        res.harness += 1
        res.notes.append(problem)
    res.in_write = res.killed and trail.inflight is not None
    nvm = Nvm(nvm_dir)
    got, bad = {}, set()
    for b in BLOCKS:
        read = nvm.read(b)
        if read.problem is not None:
            bad.add(b)
            res.notes.append(f"{b} unreadable: {read.problem}")
        got[b] = digest(read.record)
    ecu, st = make_ecu(wl.cal, wl.db, nvm_dir)
    if st.restored.dem_problem is not None and got[DEM_BLOCK] is not None:
        bad.add(DEM_BLOCK)  # a whole copy the start-up refuses
        res.notes.append(f"dem refused: {st.restored.dem_problem}")
    if st.discarded is not None and got[BASELINE_BLOCK] is not None:
        bad.add(BASELINE_BLOCK)
        res.notes.append(f"baseline refused: {st.discarded}")
    res.unreadable = len(bad)
    # the DTC memory: the restarted ECU's confirmed DTCs against the state the block must hold
    now = set(ecu.core.diagnostics.dem.confirmed())
    if DEM_BLOCK not in bad:  # an unreadable memory counts there only
        cands = allowed[DEM_BLOCK]
        ref = got[DEM_BLOCK] if got[DEM_BLOCK] in cands else None
        if ref is None:
            hist = oracle.order[DEM_BLOCK]
            ref = min(reversed(cands), key=lambda d: len(oracle.confirmed(d) ^ now))
            where = f"state {hist[got[DEM_BLOCK]]}" if got[DEM_BLOCK] in hist else "never committed"
            res.notes.append(
                f"dem holds {where}, expected state {' or '.join(str(hist.get(c)) for c in cands)}"
                f" (last reported {hist.get(trail.completed[DEM_BLOCK])})"
            )
        must = oracle.confirmed(ref)
        res.lost += len(must - now)
        res.invented += len(now - must)
        if must - now or now - must:
            res.notes.append(
                f"confirmed: expected {sorted(map(dtc_to_str, must))},"
                f" the restarted ECU has {sorted(map(dtc_to_str, now))}"
            )
        elif got[DEM_BLOCK] not in cands:
            res.off_window += 1
    # the baseline: the restarted ECU runs on a learned one exactly when the block must hold one
    cands = allowed[BASELINE_BLOCK]
    if BASELINE_BLOCK in bad:
        pass
    elif got[BASELINE_BLOCK] not in cands:
        hist = oracle.order[BASELINE_BLOCK]
        res.notes.append(
            f"baseline holds {hist.get(got[BASELINE_BLOCK], 'never committed')}, expected"
            f" {' or '.join(str(hist.get(c)) for c in cands)}"
        )
        if got[BASELINE_BLOCK] is None:
            res.baseline_lost += 1
        elif all(c is None for c in cands):
            res.baseline_invented += 1
        else:
            res.off_window += 1
    elif (st.source == "LEARNED") != (got[BASELINE_BLOCK] is not None):
        res.baseline_lost += got[BASELINE_BLOCK] is not None
        res.baseline_invented += got[BASELINE_BLOCK] is None
        res.notes.append(f"the restarted ECU runs on {st.source} values")
    return res


# -- the run ---------------------------------------------------------------------------


@dataclass
class Summary:
    outcomes: list[Outcome]
    wall_s: float
    root: Path

    def total(self, name: str) -> int:
        return sum(getattr(o, name) for o in self.outcomes)

    @property
    def failed(self) -> bool:
        return any(o.bad for o in self.outcomes)

    def kinds(self) -> Counter:
        c: Counter = Counter()
        for o in self.outcomes:
            pt = o.point
            if pt.kind == "hook":
                c[f"hook {pt.step}"] += 1
            else:
                c["random (killed)" if o.killed else "random (ended before the kill)"] += 1
                c["random (killed in a write)"] += o.in_write
        return c

    def table(self) -> str:
        rows = [("points tried", len(self.outcomes))]
        kinds = self.kinds()
        rows += [(f"  hook {s}", kinds[f"hook {s}"]) for s in WRITE_STEPS]
        rows += [("  random (killed)", kinds["random (killed)"])]
        rows += [("    of which in a write", kinds["random (killed in a write)"])]
        rows += [("  random (ended before the kill)", kinds["random (ended before the kill)"])]
        rows += [
            ("DTCs lost", self.total("lost")),
            ("DTCs invented", self.total("invented")),
            ("memories unreadable", self.total("unreadable")),
            ("baselines lost", self.total("baseline_lost")),
            ("baselines invented", self.total("baseline_invented")),
            ("memories off the window", self.total("off_window")),
            ("harness errors", self.total("harness")),
        ]
        width = max(len(r[0]) for r in rows)
        lines = [f"{name:<{width}}  {value:>6}" for name, value in rows]
        lines.append(f"{'wall time':<{width}}  {self.wall_s:>6.1f} s")
        return "\n".join(lines)


def run(
    points: int = 1000,
    seed: int = 1,
    jobs: int = 2,
    hook_share: float = 0.5,
    directory: str | Path | None = None,
    say: Callable[[str], None] = print,
    keep: bool = False,
) -> Summary:
    """Build the oracle, kill at ``points`` points, check each. The work directory is removed
    unless ``keep`` or a point failed (then the failing points' directories stay)."""
    t_start = time.perf_counter()
    wl = Workload()
    root = Path(tempfile.mkdtemp(prefix="nvm-kill-", dir=directory))
    oracle = build_oracle(wl, root, say)
    todo = plan(oracle, points, seed, hook_share)
    n_hook = sum(pt.kind == "hook" for pt in todo)
    say(f"{len(todo)} kill points: {n_hook} at the write hook, {len(todo) - n_hook} at random times (seed {seed})")
    outcomes: list[Outcome] = []
    running: dict[int, dict] = {}  # fd -> the child's run
    queue = list(todo)
    every = max(1, len(todo) // 20)

    def start(pt: Point) -> None:
        d = root / f"point-{pt.index:05d}"
        shutil.copytree(oracle.start_dirs[pt.phase], d)
        kill_at = f"{pt.step}:{pt.passage}" if pt.kind == "hook" else None
        pid, fd = spawn(wl, pt.phase, d, sync=pt.kind == "hook", kill_at=kill_at)
        now = time.perf_counter()
        deadline = now + pt.delay if pt.kind == "random" else None
        limit = now + 30.0 + 20.0 * oracle.durations[pt.phase]  # a hung child is a harness error
        running[fd] = dict(pt=pt, pid=pid, dir=d, chunks=[], deadline=deadline, limit=limit, hung=False)

    def finish(fd: int, run_: dict) -> None:
        os.close(fd)
        _, status = os.waitpid(run_["pid"], 0)
        lines = b"".join(run_["chunks"]).decode().splitlines()
        res = check(wl, oracle, run_["pt"], run_["dir"], lines, status)
        if run_["hung"]:
            res.harness += 1
            res.notes.append("the child hung: killed at its time limit")
        outcomes.append(res)
        if res.bad:
            say(f"point {res.point}: " + "; ".join(res.notes) + f" [{run_['dir']}]")
        else:
            shutil.rmtree(run_["dir"])
        if len(outcomes) % every == 0 or len(outcomes) == len(todo):
            s = Summary(outcomes, 0.0, root)
            say(
                f"  {len(outcomes):>5}/{len(todo)} points: lost {s.total('lost')}, invented {s.total('invented')},"
                f" unreadable {s.total('unreadable')}, other {sum(o.bad for o in outcomes)} bad points"
            )

    while queue or running:
        while queue and len(running) < jobs:
            start(queue.pop(0))
        now = time.perf_counter()
        waits = [r["deadline"] for r in running.values() if r["deadline"] is not None] + [
            r["limit"] for r in running.values()
        ]
        timeout = max(0.0, min(waits) - now) if waits else None
        ready, _, _ = select.select(list(running), [], [], timeout)
        for fd in ready:
            data = os.read(fd, 65536)
            if data:
                running[fd]["chunks"].append(data)
            else:
                finish(fd, running.pop(fd))
        now = time.perf_counter()
        for r in running.values():
            if r["deadline"] is not None and now >= r["deadline"]:
                r["deadline"] = None
                _kill(r["pid"])
            elif now >= r["limit"]:
                r["limit"] = math.inf
                r["hung"] = True
                _kill(r["pid"])
    summary = Summary(outcomes, time.perf_counter() - t_start, root)
    if not keep and not summary.failed:
        shutil.rmtree(root, ignore_errors=True)
    else:
        say(f"work directory kept: {root}")
    return summary


def _kill(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass  # it ended first


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="nvm_kill.py",
        description="SIGKILL the ECU at many points of its NvM writes; check what the restarted ECU finds.",
        epilog=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--points", type=int, default=1000, help="kill points (default 1000)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the points' choice (default 1)")
    ap.add_argument("--jobs", type=int, default=2, help="children at a time (default 2)")
    ap.add_argument("--hook-share", type=float, default=0.5, help="share of the points at the write hook (0.5)")
    ap.add_argument("--dir", default=None, help="where the NvM directories go (default: the temp directory)")
    ap.add_argument("--keep", action="store_true", help="keep the work directory")
    args = ap.parse_args(argv)
    if args.points < 1 or args.jobs < 1 or not 0.0 <= args.hook_share <= 1.0:
        ap.error("--points and --jobs: at least 1; --hook-share: 0..1")
    try:
        summary = run(args.points, args.seed, args.jobs, args.hook_share, args.dir, keep=args.keep)
    except HarnessError as exc:
        print(f"nvm_kill: {exc}", file=sys.stderr)
        return 2
    print(summary.table())
    if summary.total("harness"):
        return 2
    return 1 if summary.failed else 0


if __name__ == "__main__":
    sys.exit(main())
