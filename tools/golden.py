#!/usr/bin/env python3
"""Golden data: stored reference outputs, compared exactly (``tests/test_golden.py``).

Three references, in ``tests/golden/``:

* ``plant_short.log``: the plant's ``candump -L`` log of ``scenarios/short.toml`` (what
  ``plant-sim run scenarios/short.toml --no-realtime --log ...`` writes);
* ``ecu_fault.log``: the frames the ECU sends when it replays the plant's log of
  ``scenarios/single/bs2.toml`` (a damper fault), i.e. ``ecu-fdi replay IN.log --out ...``;
* ``ecu_healthy.log``: the same for ``scenarios/nominal.toml`` (a healthy drive).

The ECU references replay stored inputs (``tests/golden/inputs/*.log.gz``), so a change
of the plant never moves them: each file pins one side of the bus.

A change that is meant to move a reference regenerates it, and the commit says why::

    python tools/golden.py regenerate      # or: make golden (the stored inputs are kept; --inputs rewrites them)
    python tools/golden.py check           # what the test does, with the first difference
"""

from __future__ import annotations

import argparse
import gzip
import io
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden"
INPUTS = GOLDEN / "inputs"

#: reference file -> (what produces it, scenario)
PLANT_REFS = {"plant_short.log": ROOT / "scenarios" / "short.toml"}
ECU_REFS = {
    "ecu_fault.log": ("bs2.log.gz", ROOT / "scenarios" / "single" / "bs2.toml"),
    "ecu_healthy.log": ("nominal.log.gz", ROOT / "scenarios" / "nominal.toml"),
}


def _candump(frames: Iterable) -> str:
    from ecu_fdi.contract.logio import format_candump

    return "".join(format_candump(f) for f in frames)


def plant_log(scenario: Path) -> str:
    """The plant's candump log of ``scenario``, as ``plant-sim run --no-realtime --log`` writes it."""
    from plant_sim.cli import LOG_START, stamped
    from plant_sim.runner import PlantSession

    session = PlantSession(scenario)
    out = io.StringIO()
    while not session.done:
        out.write(_candump(stamped(f, LOG_START) for f in session.advance()))
    return out.getvalue()


def ecu_log(trace: Path) -> str:
    """The ECU's frames replaying the gzipped log ``trace`` (``ecu-fdi replay TRACE --out``)."""
    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.core.ecu import Ecu
    from ecu_fdi.shell.replay import replay

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / trace.name.removesuffix(".gz")
        log.write_bytes(gzip.decompress(trace.read_bytes()))
        return _candump(replay(read_trace(log), Ecu(), monitor_residuals=False).out_frames)


def first_difference(expected: str, got: str) -> str | None:
    """None if equal, else which line (frame) first differs, and how."""
    if expected == got:
        return None
    a, b = expected.splitlines(), got.splitlines()
    for i, (x, y) in enumerate(zip(a, b), 1):
        if x != y:
            return f"frame {i} differs:\n  expected {x}\n  got      {y}"
    return f"lengths differ: expected {len(a)} frames, got {len(b)} (the first {min(len(a), len(b))} are equal)"


def produce() -> dict[str, str]:
    """Every reference as the code gives it now."""
    out = {name: plant_log(sc) for name, sc in PLANT_REFS.items()}
    for name, (inp, _) in ECU_REFS.items():
        out[name] = ecu_log(INPUTS / inp)
    return out


def regenerate(inputs: bool = False) -> None:
    """Rewrite the references; ``inputs``: also the stored ECU inputs, from the plant as it is now
    (a change meant to move the ECU's side alone keeps them: they pin the plant's side)."""
    INPUTS.mkdir(parents=True, exist_ok=True)
    for inp, scenario in (
        ECU_REFS.values() if inputs or not all((INPUTS / i).exists() for i, _ in ECU_REFS.values()) else ()
    ):
        text = plant_log(scenario).encode("ascii")
        # mtime 0 and no name: the same log gives the same .gz bytes
        with open(INPUTS / inp, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
            gz.write(text)
        print(f"wrote {INPUTS / inp} ({text.count(10)} frames of {scenario.relative_to(ROOT)})")
    for name, text in produce().items():
        (GOLDEN / name).write_text(text, encoding="ascii")
        print(f"wrote {GOLDEN / name} ({text.count(chr(10))} frames)")


def check() -> int:
    bad = 0
    for name, text in produce().items():
        diff = first_difference((GOLDEN / name).read_text(encoding="ascii"), text)
        print(f"{name}: {'same' if diff is None else diff}")
        bad += diff is not None
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("check", "regenerate"))
    p.add_argument(
        "--inputs",
        action="store_true",
        help="regenerate: also rewrite the stored ECU inputs from the current plant (default: keep them)",
    )
    args = p.parse_args(argv)
    if args.action == "regenerate":
        regenerate(args.inputs)
        return 0
    return check()


if __name__ == "__main__":
    sys.exit(main())
