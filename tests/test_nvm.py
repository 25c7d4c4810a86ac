"""NvM blocks: two CRC copies, each replaced atomically; a torn or corrupt copy falls back."""

from __future__ import annotations

import json
import os

import pytest

from ecu_fdi.shell.nvm import Nvm, NvmError

RECORD = {"values": {"Ks1": 35012.5}, "n": 3}


def test_a_record_reads_back_from_copy_a(tmp_path):
    nvm = Nvm(tmp_path / "nvm")
    nvm.write("baseline", RECORD)
    got = nvm.read("baseline")
    assert got.record == RECORD and got.copy == "a" and got.problem is None
    a, b = nvm.paths("baseline")
    assert a.read_bytes() == b.read_bytes()
    assert [p.name for p in (tmp_path / "nvm").iterdir() if p.name.endswith(".tmp")] == []


def test_no_block_is_no_record_and_no_problem(tmp_path):
    got = Nvm(tmp_path).read("baseline")
    assert got.record is None and got.problem is None


def test_a_corrupt_copy_a_falls_back_to_copy_b(tmp_path):
    nvm = Nvm(tmp_path)
    nvm.write("baseline", RECORD)
    a, _ = nvm.paths("baseline")
    text = json.loads(a.read_text())
    text["record"]["n"] = 4  # one value changed, the CRC not: a bit error in the flash
    a.write_text(json.dumps(text))
    got = nvm.read("baseline")
    assert got.record == RECORD and got.copy == "b"


def test_a_torn_copy_a_falls_back_to_copy_b(tmp_path):
    nvm = Nvm(tmp_path)
    nvm.write("baseline", RECORD)
    a, _ = nvm.paths("baseline")
    a.write_bytes(a.read_bytes()[:10])  # cut: what a non-atomic write would leave
    assert nvm.read("baseline").copy == "b"


def test_both_copies_bad_is_a_problem_that_says_why(tmp_path):
    nvm = Nvm(tmp_path)
    nvm.write("baseline", RECORD)
    for p in nvm.paths("baseline"):
        p.write_text("{")
    got = nvm.read("baseline")
    assert got.record is None and "baseline.a.json: unreadable" in got.problem and "baseline.b.json" in got.problem


def test_a_write_that_fails_midway_leaves_the_old_copies_whole(tmp_path, monkeypatch):
    nvm = Nvm(tmp_path)
    nvm.write("baseline", RECORD)
    real = os.replace
    calls = []

    def dying_replace(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # power lost after copy a was replaced, before copy b
            raise OSError(5, "power lost")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", dying_replace)
    new = {**RECORD, "n": 9}
    with pytest.raises(OSError):
        nvm.write("baseline", new)
    monkeypatch.setattr(os, "replace", real)
    assert nvm.read("baseline").record == new  # copy a is the new one, whole
    a, b = nvm.paths("baseline")
    assert json.loads(b.read_text())["record"] == RECORD  # copy b still the old one, whole
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_erase_removes_both_copies(tmp_path):
    nvm = Nvm(tmp_path)
    nvm.write("baseline", RECORD)
    nvm.erase("baseline")
    assert nvm.read("baseline").record is None and not any(p.exists() for p in nvm.paths("baseline"))


def test_a_file_where_the_directory_should_be_is_a_clear_error(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(NvmError, match="cannot create the directory|not a directory"):
        Nvm(f)
