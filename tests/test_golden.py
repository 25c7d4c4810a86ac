"""Golden data: the plant's log and the ECU's frames, against stored references, exactly.

Determinism run against run cannot catch a change that moves every output identically;
these references can. ``python tools/golden.py regenerate`` (``make golden``) rewrites
them after a change that is meant to move them; ``tests/golden/`` says what each is.
"""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("golden_tool", ROOT / "tools" / "golden.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)


def _assert_same(name: str, got: str) -> None:
    diff = golden.first_difference((golden.GOLDEN / name).read_text(encoding="ascii"), got)
    assert diff is None, f"{name}: {diff}\n(if the change is meant: python tools/golden.py regenerate)"


@pytest.mark.parametrize("name", sorted(golden.PLANT_REFS))
def test_the_plant_log_is_the_stored_reference_byte_for_byte(name):
    _assert_same(name, golden.plant_log(golden.PLANT_REFS[name]))


@pytest.mark.parametrize("name", sorted(golden.ECU_REFS))
def test_the_ecu_frames_are_the_stored_reference_byte_for_byte(name):
    _assert_same(name, golden.ecu_log(golden.INPUTS / golden.ECU_REFS[name][0]))


def test_the_faulty_reference_holds_a_damper_detection_and_the_healthy_one_none():
    # the references are worth keeping only if they show the behaviour they pin
    import gzip

    fault = (golden.GOLDEN / "ecu_fault.log").read_text()
    healthy = (golden.GOLDEN / "ecu_healthy.log").read_text()
    assert gzip.decompress((golden.INPUTS / "bs2.log.gz").read_bytes()).count(b"\n") == 19209
    from ecu_fdi.contract.dbc import default_database
    from ecu_fdi.contract.logio import parse_candump_line
    from ecu_fdi.shell.verdict import DtcMonitor

    def components(text):
        mon = DtcMonitor(default_database())
        for line in text.splitlines():
            mon.on_frame(parse_candump_line(line))
        return [d["component"] for d in mon.detections()]

    assert components(fault) == ["Bs2"]
    assert components(healthy) == []


def test_a_changed_frame_is_reported_with_its_position():
    text = (golden.GOLDEN / "plant_short.log").read_text()
    lines = text.splitlines(keepends=True)
    changed = list(lines)
    changed[41] = changed[41].replace("#", "#0", 1)[:-2] + "\n"
    assert golden.first_difference(text, "".join(changed)).startswith("frame 42 differs:")
    assert "expected 3209 frames, got 3208" in golden.first_difference(text, "".join(lines[:-1]))
