"""What the live ECU remembers: its NvM blocks, written behind the tick thread.

The fixed-step core never waits for a disk. :class:`NvmWriter` is one thread that writes
blocks in the order they were submitted (``ecu_fdi.shell.nvm``: two copies, each
atomically, fsync'ed). :class:`MemoryKeeper` runs in the tick thread after every tick,
and submits three kinds of write:

* the **DTC memory** (block ``dem``), whenever the Dem's persistent content changed
  (``Dem.revision``). Latest wins: while one write of it waits in the queue, a newer
  record replaces it. And the record is built only when no write of it is waiting, so
  a flapping DTC costs at most one ``to_record`` per write, not one per tick;
* the **learned baseline** (block ``baseline``), stored when a learning is adopted and
  erased when it is cleared (``TickOutput.store_baseline`` / ``erase_baseline``);
* a **diagnostic request's writes** (``ecu_fdi.core.dcm.Write``), with a callback that
  sends the final answer once they are durable (``ecu_fdi.shell.uds``);
* the sequential tests' **evidence** (block ``evidence``), once, when the operation cycle
  ends cleanly (:meth:`MemoryKeeper.close` with ``end_of_cycle``): it changes every block,
  so it is not written as it goes; a SIGKILL loses the evidence of that cycle, never the
  DTC memory.

:meth:`MemoryKeeper.flush` waits until everything submitted is durable: at the end of a
run, and before an ECUReset restarts the ECU from what the memory holds.
:func:`restore` is the start-up's half: it loads the DTC memory and the settings into a
new ECU.
"""

from __future__ import annotations

import collections
import sys
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from ecu_fdi.contract.errors import FdiError
from ecu_fdi.contract.uds import STATUS_AFTER_CLEAR
from ecu_fdi.core.dcm import BASELINE_BLOCK, DEM_BLOCK, EVIDENCE_BLOCK, SETTINGS_BLOCK, Write
from ecu_fdi.core.dem import TestResult
from ecu_fdi.core.dtc import DTC_TABLE, DtcDef, DtcError
from ecu_fdi.shell.nvm import Nvm


@dataclass
class _Job:
    writes: list[Write]
    on_done: Callable[[bool, str | None], None] | None
    background: bool  # a DTC-memory write of the keeper's own (may be replaced by a newer one)


class NvmWriter:
    """One thread that makes blocks durable, in submission order (see the module docstring)."""

    def __init__(self, nvm: Nvm) -> None:
        self.nvm = nvm
        self._jobs: collections.deque[_Job] = collections.deque()
        self._cond = threading.Condition()
        self._busy = False
        self._closed = False
        self.written = 0  # blocks written
        self.failures: list[str] = []
        self._thread = threading.Thread(target=self._run, name="nvm-writer", daemon=True)
        self._thread.start()

    def submit(
        self, writes: Iterable[Write], on_done: Callable[[bool, str | None], None] | None = None, background=False
    ) -> None:
        """Queue ``writes``; ``on_done(ok, problem)`` runs in the writer thread once they are durable."""
        job = _Job(list(writes), on_done, background)
        with self._cond:
            if self._closed:
                raise FdiError("NvM writer: closed, no more writes")
            last = self._jobs[-1] if self._jobs else None
            if background and last is not None and last.background:
                last.writes = job.writes  # latest wins: the newer DTC memory replaces the waiting one
            else:
                self._jobs.append(job)
            self._cond.notify()

    def background_waiting(self) -> bool:
        """A DTC-memory write of the keeper's waits in the queue (not yet started)."""
        with self._cond:
            return bool(self._jobs) and self._jobs[-1].background

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every submitted write is durable (False: timed out)."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._jobs and not self._busy, timeout)

    def close(self) -> None:
        """Write what is queued, then end the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._jobs or self._closed)
                if not self._jobs:
                    return  # closed and drained
                job = self._jobs.popleft()
                self._busy = True
            ok, problem = True, None
            for w in job.writes:
                try:
                    if w.record is None:
                        self.nvm.erase(w.block)
                    else:
                        self.nvm.write(w.block, w.record)
                    self.written += 1
                except OSError as exc:  # a full or failing disk: said, not fatal to the tick thread
                    ok, problem = False, f"NvM block {w.block}: write failed: {exc.strerror or exc}"
                    self.failures.append(problem)
                except (ValueError, TypeError) as exc:  # a record JSON cannot hold (a non-finite number)
                    ok, problem = False, f"NvM block {w.block}: record not storable: {exc}"
                    self.failures.append(problem)
            if not ok and len(self.failures) == 1:  # said once: a failing disk fails every write
                print(f"ecu-fdi: {problem}", file=sys.stderr, flush=True)
            if job.on_done is not None:
                job.on_done(ok, problem)
            with self._cond:
                self._busy = False
                self._cond.notify_all()


class MemoryKeeper:
    """Per tick, submit what the ECU must remember (module docstring). ``ecu`` may be replaced
    (:meth:`follow`) after an ECUReset."""

    def __init__(self, ecu, nvm: Nvm) -> None:
        self.nvm = nvm
        self.writer = NvmWriter(nvm)
        self.follow(ecu)

    def follow(self, ecu) -> None:
        """Keep the memory of ``ecu`` (its Dem's current content counts as written)."""
        self.ecu = ecu
        self._dem = ecu.core.diagnostics.dem
        self._written_revision = self._dem.revision
        self._dirty = False

    def after_tick(self, out) -> None:
        """What this tick changed: the baseline to store or erase, the DTC memory."""
        if out.store_baseline is not None:
            self.writer.submit([Write(BASELINE_BLOCK, out.store_baseline.to_record())])
        if out.erase_baseline:
            self.writer.submit([Write(BASELINE_BLOCK, None)])
        dem = self._dem
        if dem.revision != self._written_revision or self._dirty:
            if self.writer.background_waiting():
                self._dirty = True  # build the record once the waiting write has started
                return
            self._written_revision = dem.revision
            self._dirty = False
            self.writer.submit([Write(DEM_BLOCK, dem.to_record())], background=True)

    def submit(self, writes: Iterable[Write], on_done: Callable[[bool, str | None], None]) -> None:
        """A diagnostic request's writes (the DTC memory among them counts as written)."""
        writes = list(writes)
        if any(w.block == DEM_BLOCK for w in writes):
            self._written_revision = self._dem.revision
            self._dirty = False
        self.writer.submit(writes, on_done)

    def flush(self, timeout: float | None = None) -> bool:
        return self.writer.flush(timeout)

    def close(self, end_of_cycle: bool = False) -> None:
        """Write the last DTC memory and everything queued, then stop the writer.
        ``end_of_cycle``: the operation cycle ended cleanly, so the sequential tests' evidence
        is written too (block ``evidence``: it outlives the cycle as the DTC memory does)."""
        if self._dem.revision != self._written_revision or self._dirty:
            self.writer.submit([Write(DEM_BLOCK, self._dem.to_record())])
        if end_of_cycle:
            record = self.ecu.core.evidence_record()
            if record is not None:
                self.writer.submit([Write(EVIDENCE_BLOCK, record)])
        self.writer.close()


@dataclass(frozen=True, slots=True)
class Restored:
    """What :func:`restore` found: whether a DTC memory was loaded, and why not if not."""

    dem_loaded: bool
    dem_problem: str | None  # the DTC memory existed but could not be used (U3000-44)
    tolerance: tuple[float, ...] | None
    settings_problem: str | None
    evidence_loaded: bool = False  # the sequential tests' evidence of the last cycle was carried in
    evidence_problem: str | None = None  # it existed but could not be used (the evidence starts afresh)


#: What a slot holds after a clear, per DTC-memory column (Dem.to_record), for the rows a newer table appended.
_NEW_SLOT = {
    "status": STATUS_AFTER_CLEAR,
    "occurrence": 0,
    "max_fdc": 0,
    "cycles_since_failed": None,
    "failed_cycles": 0,
    "aging": 0,
    "healing": 0,
    "snapshots": {},
}


def upgrade_record(record: object, table: tuple[DtcDef, ...] = DTC_TABLE) -> object:
    """A DTC memory stored by a software whose table this one's extends (new rows are only
    ever appended, ``ecu_fdi/core/dtc.py``): the stored slots kept, each appended DTC as
    after a clear. Anything else (another table, a malformed record) is returned as it is,
    for ``Dem.restore`` to refuse."""
    if not isinstance(record, dict):
        return record
    theirs, ours = record.get("dtcs"), [d.dtc for d in table]
    if not isinstance(theirs, list) or not 0 < len(theirs) < len(ours) or theirs != ours[: len(theirs)]:
        return record
    n_new = len(ours) - len(theirs)
    out = dict(record, dtcs=ours)
    for key, value in _NEW_SLOT.items():
        column = record.get(key)
        if not isinstance(column, list) or len(column) != len(theirs):
            return record
        out[key] = column + [dict(value) if isinstance(value, dict) else value for _ in range(n_new)]
    return out


def restore(ecu, nvm: Nvm) -> Restored:
    """Load the DTC memory and the settings of ``nvm`` into a freshly built ``ecu``.

    A DTC memory that exists but cannot be read (both copies broken) or does not fit the
    DTC table is *not* used: the ECU starts with an empty memory and DTC U3000-44 fails. A
    memory of an older table that this one extends is kept (:func:`upgrade_record`).
    Settings that cannot be used are ignored, and said so.
    """
    dem = ecu.core.diagnostics.dem
    read = nvm.read(DEM_BLOCK)
    loaded, problem = False, read.problem
    if read.record is not None:
        try:
            dem.restore(upgrade_record(read.record, dem.table))
            loaded = True
        except (DtcError, KeyError, TypeError, ValueError) as exc:
            problem = f"{DEM_BLOCK}: {exc}"
    ecu.core.diagnostics.set_memory_result(int(TestResult.FAILED if problem is not None else TestResult.PASSED))
    tolerance, settings_problem = None, None
    s = nvm.read(SETTINGS_BLOCK)
    if s.problem is not None:
        settings_problem = s.problem
    elif s.record is not None:
        try:
            theta = tuple(float(x) for x in s.record["theta_min"])
            ecu.core.set_tolerance(theta)
            tolerance = theta
        except (KeyError, TypeError, ValueError) as exc:
            settings_problem = f"{SETTINGS_BLOCK}: {exc}"
    # after the settings: a tolerance rebuilds the evaluation, which would drop the evidence
    ev = nvm.read(EVIDENCE_BLOCK)
    evidence_loaded, evidence_problem = False, ev.problem
    if ev.record is not None:
        evidence_loaded = ecu.core.restore_evidence(ev.record)
        if not evidence_loaded:
            evidence_problem = f"{EVIDENCE_BLOCK}: of other hypotheses (another calibration) or damaged: not used"
    return Restored(loaded, problem, tolerance, settings_problem, evidence_loaded, evidence_problem)
