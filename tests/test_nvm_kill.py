"""The NvM kill test (``tools/nvm_kill.py``, ``make kill-test``) at CI size: 30 seeded points.

``make kill-test`` kills the ECU at 1,000 points; this kills it at 30 of the same kind (every
write step at the hook, the rest at seeded random times) and asserts the figures the tool
reports: no confirmed DTC lost, none invented, no memory unreadable (nor a baseline lost or
invented, a memory off the committed window, a harness error). Then it shows the harness can
fail: a writer that writes its block in place, one copy, without the temporary file and the
rename, leaves a half-written memory at the write hook's ``tmp-written`` step, which the
harness reports unreadable. And two kills in a row, which the harness (one kill per run,
from a whole directory) does not make: a write cut between its copies, then the erase cut
between its removals. Nothing here measures time.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import sys
import zlib
from pathlib import Path

import pytest

from ecu_fdi.shell.nvm import KILL_ENV, WRITE_STEPS, Nvm, _canonical

ROOT = Path(__file__).resolve().parent.parent
POINTS = 30


def _load_tool():
    name = "nvm_kill_tool"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / "nvm_kill.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while it executes
    spec.loader.exec_module(module)
    return module


kill = _load_tool()

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the kill test forks its children")


def _quiet(line: str) -> None:
    pass


def test_thirty_kills_lose_no_dtc_invent_none_and_leave_every_memory_readable(tmp_path):
    summary = kill.run(POINTS, seed=1, jobs=2, directory=tmp_path, say=_quiet)
    assert len(summary.outcomes) == POINTS
    kinds = summary.kinds()
    assert all(kinds[f"hook {s}"] >= 1 for s in WRITE_STEPS), kinds  # every step of the write path
    assert sum(o.point.kind == "random" for o in summary.outcomes) >= POINTS // 3
    assert all(o.killed for o in summary.outcomes if o.point.kind == "hook")
    notes = [(o.point, o.notes) for o in summary.outcomes if o.bad]
    assert summary.total("lost") == 0, notes
    assert summary.total("invented") == 0, notes
    assert summary.total("unreadable") == 0, notes
    assert not summary.failed, notes


def _in_place_write(self: Nvm, name: str, record: dict) -> None:
    """A broken Nvm.write: copy a only, rewritten in place (truncated, then written), no rename."""
    payload = _canonical(record)
    text = (json.dumps({"crc32": zlib.crc32(payload), "record": record}, sort_keys=True, indent=1) + "\n").encode()
    hook = self.hook
    if hook:
        hook("begin")
    with open(self.paths(name)[0], "wb") as fh:
        fh.write(text[: len(text) // 2])
        fh.flush()
        if hook:
            hook("tmp-written")
        fh.write(text[len(text) // 2 :])
        fh.flush()
        if hook:
            hook("tmp-synced")
        os.fsync(fh.fileno())
    if hook:
        hook("renamed")
        hook("dir-synced")


def test_a_writer_without_temporary_file_and_rename_is_caught(tmp_path, monkeypatch):
    monkeypatch.setattr(Nvm, "write", _in_place_write)  # the forked children inherit it
    summary = kill.run(10, seed=1, jobs=2, hook_share=1.0, directory=tmp_path, say=_quiet)
    torn = [o for o in summary.outcomes if o.point.step == "tmp-written"]
    assert torn and all(o.unreadable for o in torn)
    assert summary.total("unreadable") == len(torn)
    assert summary.failed and summary.total("harness") == 0


def _in_child(fn) -> bool:
    """Run ``fn`` in a forked child; True if it died of SIGKILL."""
    pid = os.fork()
    if pid == 0:
        try:
            fn()
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL


def test_an_erase_cut_after_a_write_cut_between_its_copies_brings_no_older_record_back(tmp_path):
    Nvm(tmp_path).write("baseline", {"learned": 1})

    def write_second():  # killed once copy a holds the new record, before copy b
        os.environ[KILL_ENV] = "renamed:1"
        Nvm(tmp_path).write("baseline", {"learned": 2})

    assert _in_child(write_second)
    assert Nvm(tmp_path).read("baseline").record == {"learned": 2}  # what the restarted ECU runs on

    def erase():  # killed between the removal of the two copies
        real = Path.unlink

        def unlink(self, *args, **kwargs):
            real(self, *args, **kwargs)
            os.kill(os.getpid(), signal.SIGKILL)

        Path.unlink = unlink
        Nvm(tmp_path).erase("baseline")

    assert _in_child(erase)
    assert Nvm(tmp_path).read("baseline").record in ({"learned": 2}, None)  # before or after the erase
