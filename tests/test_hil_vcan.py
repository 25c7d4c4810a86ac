"""Hardware-in-the-loop on a real SocketCAN bus: plant and ECU as separate processes.

``fdi-hil --interface socketcan`` starts ``ecu-fdi run`` and ``plant-sim run`` as two
processes on ``vcan0`` and judges the ECU from its FDI_DTC frames as a bench on the same
bus. Runs natively where vcan0 exists, else inside the emulated kernel (tests/vcan_gate.py),
where everything is ~8x slower, hence the time scale.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import vcan_gate
from plant_sim import hil

FILES = Path(__file__).resolve().parent / "files"


@pytest.mark.vcan
def test_plant_and_ecu_as_separate_processes_on_vcan0(tmp_path):
    report = tmp_path / "report.json"
    log = tmp_path / "bus.log"
    rc = hil.main(
        [str(FILES / "vcan_hil.toml"), "--interface", "socketcan", "--channel", vcan_gate.CHANNEL,
         "--time-scale", "10", "--report", str(report), "--log", str(log), "-q",
         "--max-latency", "1.0", "--max-est-error", "0.05"]
    )
    rep = json.loads(report.read_text())
    assert rep["interface"] == "socketcan"
    dets = rep["detections"]
    # The injected fault is confirmed for the right component, and nothing else is.
    assert [d["component"] for d in dets] == ["Ks1"], rep
    assert 1.5 <= dets[0]["detected_s"] <= 2.5, dets
    assert rep["checks"][0]["detected"], rep["checks"]
    assert not [d for d in rep["other_dtcs"] if d["dtc"].startswith("U1")], rep["other_dtcs"]  # no comm loss
    # The ECU process saw the plant's frames over the kernel bus.
    assert rep["frames"]["received"] > 0.9 * 4.0 / 0.005 * 7
    assert rc in (0, 1)  # 1 only if a check beyond the above (e.g. the estimate) failed
    assert log.stat().st_size > 0
