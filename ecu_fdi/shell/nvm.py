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
"""

from __future__ import annotations

import json
import os
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

from ecu_fdi.contract.errors import FdiError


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

    def paths(self, name: str) -> tuple[Path, Path]:
        return self.dir / f"{name}.a.json", self.dir / f"{name}.b.json"

    def write(self, name: str, record: dict) -> None:
        """Store ``record`` as block ``name``: copy a, then copy b, each atomically (module docstring)."""
        payload = _canonical(record)
        text = json.dumps({"crc32": zlib.crc32(payload), "record": record}, sort_keys=True, indent=1) + "\n"
        for path in self.paths(name):
            self._replace(path, text.encode())

    def _replace(self, path: Path, data: bytes) -> None:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=self.dir)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        self._sync_dir()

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
        """Remove block ``name`` (both copies), durably."""
        for path in self.paths(name):
            try:
                path.unlink()
            except FileNotFoundError:
                pass
        self._sync_dir()
