"""The fuzz tool (``tools/fuzz.py``, ``make fuzz``) at CI size: 10^4 mutated and valid frames, seeded.

``make fuzz`` drives 10^6 frames; this runs 10^4 of the same stream (the default seed) through
one fresh ECU and checks the three conditions the tool must report (no exception, no
suspension DTC, every single-bit flip rejected), and that the rejection counts are
consistent: every frame the fuzzer fed is counted exactly once by the receiver
(``Ecu.receiver.counts``), the counts attributed to the kinds of mutation add up to the
receiver's own totals, and the kinds whose verdict the bus contract fixes (a CRC error for a
flip the CRC always detects, a length error for a wrong DLC, a counter error for a duplicate,
...) were counted so. Nothing here measures time.
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 10_000


def _load_tool():
    name = "fuzz_tool"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / "fuzz.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while it executes
    spec.loader.exec_module(module)
    return module


fuzz = _load_tool()


@pytest.fixture(scope="module")
def result():
    return fuzz.run(FRAMES, fuzz.DEFAULT_SEED)


def test_fuzz_10k_frames_no_exception_no_suspension_dtc_every_single_bit_flip_rejected(result):
    assert result.frames == FRAMES
    assert result.n_exceptions == 0, "\n".join(result.tracebacks)
    assert result.detections == [], result.detections
    assert result.c_test_failed == 0
    n, rejected = result.flip1
    assert n >= 50, f"expected a useful number of single-bit flips in {FRAMES} frames, got {n}"
    assert rejected == n
    assert result.per_kind["flip1"]["crc"] == n  # a single-bit error is a CRC error, before any other check
    assert result.accepted("flip1") == 0
    assert result.ok


def test_fuzz_rejection_counts_are_consistent(result):
    per_kind, counts = result.per_kind, result.receiver_counts
    # every frame fed is counted exactly once by the receiver (timeouts are tick events, not frames)
    assert sum(c["frames"] for c in per_kind.values()) == FRAMES
    assert result.counted == FRAMES
    assert not result.miscounted, result.miscounted  # per run of one kind, and per single-bit flip
    # what was attributed to the kinds adds up to the receiver's own totals, count by count
    for key, total in counts.items():
        if key in fuzz.NOT_FRAMES:
            continue
        assert sum(c[key] for c in per_kind.values()) == total, key
    # every kind with a verdict fixed by the contract got it, and each one occurred
    for kind, (_, expect) in fuzz.KINDS.items():
        assert per_kind[kind]["frames"] > 0, f"no {kind} frames in {FRAMES}"
        if expect is not None:
            assert not result.unexpected[kind], (kind, dict(result.unexpected[kind]))
    # the CRC errors the receiver counted include every flip and burst the CRC always detects
    always_detected = sum(per_kind[k]["frames"] for k in ("flip1", "flip2", "burst"))
    assert counts["crc"] >= always_detected
    for kind in ("flip1", "flip2", "burst"):
        assert per_kind[kind]["crc"] == per_kind[kind]["frames"], kind
    assert per_kind["dlc"]["dlc"] == per_kind["dlc"]["frames"]
    assert per_kind["duplicate"]["counter"] == per_kind["duplicate"]["frames"]
    assert per_kind["range"]["range"] == per_kind["range"]["frames"]
    assert per_kind["counter"]["counter"] == per_kind["counter"]["frames"]
    # the carrier is mostly accepted: the diagnoser was driven by valid data
    assert result.accepted("valid") > 0.9 * per_kind["valid"]["frames"]


def test_fuzz_report_last_line(result):
    lines = fuzz.report_lines(result)
    m = re.fullmatch(
        r"fuzz: (\d+) frames, (\d+) exceptions, (\d+) suspension DTCs, (\S+) % single-bit flips "
        r"rejected, (\d+) frames/s",
        lines[-1],
    )
    assert m, lines[-1]
    assert m.groups()[:4] == (str(FRAMES), "0", "0", "100")
    # one row per kind in the table, with its frame count
    for kind in fuzz.KINDS:
        row = next(line for line in lines if line.split()[:1] == [kind])
        assert int(row.split()[1]) == result.per_kind[kind]["frames"]


def test_fuzz_is_reproducible_for_a_seed():
    a, b = (fuzz.run(2_000, 7) for _ in range(2))
    assert a.per_kind == b.per_kind
    assert a.receiver_counts == b.receiver_counts
    c = fuzz.run(2_000, 8)
    assert c.per_kind != a.per_kind


def test_fuzz_percentage_never_rounds_up_to_100():
    assert fuzz.pct(10, 10) == "100"
    assert fuzz.pct(999_999, 1_000_000) == "99.9999"
    assert fuzz.pct(9_999_999, 10_000_000) == "99.9999"
    assert fuzz.pct(0, 0) == "n/a"


def test_fuzz_cli_refuses_too_few_frames(capsys):
    with pytest.raises(SystemExit) as exc:
        fuzz.main(["--frames", "10"])
    assert exc.value.code == 2
    assert "at least 1000" in capsys.readouterr().err
