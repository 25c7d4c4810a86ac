"""Non-volatile memory of the live ECU: the learned baseline, in the directory ``--nvm DIR``.

A block is a JSON record in two copies, ``NAME.a.json`` and ``NAME.b.json``, each
``{"crc32": C, "record": {...}}`` with C the CRC-32 of the record's canonical JSON text.
A write replaces copy a, then copy b, each atomically: the text goes to a temporary file
in the same directory, is flushed and ``fsync``-ed, renamed over the copy (``os.replace``:
atomic on POSIX), and the directory is ``fsync``-ed so that the rename itself survives a
power loss. A power loss at any point so leaves at least one whole copy, old or new,
never a half-written file. A read takes copy a if its CRC holds, else copy b; if neither
holds the block is *unreadable* and the caller is told why (the ECU then falls back to its
calibration and reports it with a DTC). Without ``--nvm`` the ECU keeps no memory across
runs.

Fault injection (the kill test, ``tools/nvm_kill.py``): with ``FDI_NVM_KILL_AT=STEP:N`` in
the environment the process SIGKILLs itself at the N-th time (from 1) it reaches write
step STEP of :data:`WRITE_STEPS` (the steps of one copy's replacement, for every copy of
every block). Without it the hook costs one attribute test per step.
"""

from __future__ import annotations

import json
import os
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

from ecu_fdi.contract.errors import FdiError

#: The steps of one copy's replacement, where the fault-injection hook may strike.
WRITE_STEPS = ("begin", "tmp-written", "tmp-synced", "renamed", "dir-synced")
KILL_ENV = "FDI_NVM_KILL_AT"


class _KillHook:
    """SIGKILL this process at the N-th passage of one write step (``FDI_NVM_KILL_AT``)."""

    def __init__(self, spec: str) -> None:
        step, _, n = spec.partition(":")
        if step not in WRITE_STEPS or not n.isdigit() or int(n) < 1:
            raise NvmError(f"{KILL_ENV}: expected STEP:N with STEP one of {', '.join(WRITE_STEPS)}, got {spec!r}")
        self.step, self.left = step, int(n)

    def __call__(self, step: str) -> None:
        if step == self.step:
            self.left -= 1
            if self.left == 0:
                import signal

                os.kill(os.getpid(), signal.SIGKILL)


def _hook_from_env():
    spec = os.environ.get(KILL_ENV)
    return _KillHook(spec) if spec else None


class NvmError(FdiError):
    """The NvM directory cannot be used (not a directory, not writable)."""


@dataclass(frozen=True, slots=True)
class NvmRead:
    """What a read found: the record (None if none), which copy, and why not, if not."""

    record: dict | None
    copy: str | None  # "a" or "b"
    problem: str | None  # set when a block exists but no copy of it is readable


def _canonical(record: dict) -> bytes:
    return json.dumps(record, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


class Nvm:
    """Blocks of the ECU's non-volatile memory in ``directory`` (created if missing)."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise NvmError(f"--nvm {self.dir}: cannot create the directory: {exc.strerror}") from None
        if not self.dir.is_dir():
            raise NvmError(f"--nvm {self.dir}: not a directory")
        if not os.access(self.dir, os.W_OK):
            raise NvmError(f"--nvm {self.dir}: not writable")
        self.hook = _hook_from_env()  # None unless the kill test asks for it
        for stale in self.dir.glob(".*.tmp"):  # a write cut short (power loss): its copy is intact
            try:
                stale.unlink()
            except OSError:
                pass

    def paths(self, name: str) -> tuple[Path, Path]:
        return self.dir / f"{name}.a.json", self.dir / f"{name}.b.json"

    def write(self, name: str, record: dict) -> None:
        """Store ``record`` as block ``name``: copy a, then copy b, each atomically (module docstring)."""
        payload = _canonical(record)
        text = json.dumps({"crc32": zlib.crc32(payload), "record": record}, sort_keys=True, indent=1) + "\n"
        for path in self.paths(name):
            self._replace(path, text.encode())

    def _replace(self, path: Path, data: bytes) -> None:
        hook = self.hook
        if hook:
            hook("begin")
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=self.dir)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                if hook:
                    hook("tmp-written")
                os.fsync(fh.fileno())
            if hook:
                hook("tmp-synced")
            os.replace(tmp, path)
            if hook:
                hook("renamed")
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        self._sync_dir()
        if hook:
            hook("dir-synced")

    def _sync_dir(self) -> None:
        """fsync the directory: a rename or an unlink in it survives a power loss."""
        dfd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def read(self, name: str) -> NvmRead:
        """Block ``name``: copy a if whole, else copy b, else none (``problem`` says why)."""
        problems = []
        for path, copy in zip(self.paths(name), ("a", "b"), strict=True):
            try:
                raw = json.loads(path.read_text())
                record = raw["record"]
                if zlib.crc32(_canonical(record)) != raw["crc32"]:
                    problems.append(f"{path.name}: CRC mismatch")
                    continue
                return NvmRead(record, copy, None)
            except FileNotFoundError:
                continue
            except (OSError, ValueError, KeyError, TypeError) as exc:
                problems.append(f"{path.name}: unreadable ({type(exc).__name__})")
        if problems:
            return NvmRead(None, None, "; ".join(problems))
        return NvmRead(None, None, None)

    def erase(self, name: str) -> None:
        """Remove block ``name`` (both copies), durably: copy b first. A write cut short between
        its copies leaves copy a newer than copy b, and a read takes copy a: removed first, it
        would let a second cut, between the removals, bring back the older record of copy b."""
        for path in reversed(self.paths(name)):
            try:
                path.unlink()
            except FileNotFoundError:
                pass
        self._sync_dir()
