"""A wheel that works anywhere: built from this tree, installed in a fresh venv outside it.

The ECU alone (``pip install suspension-fdi``) must run from any directory with the DBC
and calibration it carries as package data, import nothing the car does not need
(no plant, no numba, no tqdm, no matplotlib unless it plots), and the plant's commands
must say which extra they need. With the ``bench`` extra, the plant, the HIL bench and a
campaign run from another directory too. Installing needs the package index (or pip's
cache), as ``.ci/run`` has.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def _run(cmd, cwd, **kw):
    return subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=900, **kw)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    proc = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", out, ROOT], out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (whl,) = out.glob("suspension_fdi-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("venv")
    proc = _run([sys.executable, "-m", "venv", d], d)
    assert proc.returncode == 0, proc.stderr
    return d / "bin"


def test_the_wheel_carries_the_dbc_and_the_calibrations(wheel):
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    assert "ecu_fdi/contract/fdi_vehicle.dbc" in names
    assert "ecu_fdi/core/calibrations/default.toml" in names
    assert {"plant_sim/vehicles/default.toml", "plant_sim/vehicles/bmw320i.toml"} <= set(names)


def test_the_ecu_alone_runs_anywhere_and_the_bench_with_its_extra(wheel, venv, tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    # a drive recorded by the plant of this tree, handed to the installed ECU
    log = work / "drive.log"
    proc = _run(
        [
            sys.executable,
            "-m",
            "plant_sim.cli",
            "run",
            ROOT / "tests" / "files" / "rb_fault.toml",
            "--no-realtime",
            "--log",
            log,
        ],
        work,
    )
    assert proc.returncode == 0, proc.stderr

    proc = _run([venv / "pip", "install", "--quiet", wheel], work)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    installed = {line.split("==")[0].lower() for line in _run([venv / "pip", "freeze"], work).stdout.split()}
    assert not {"numba", "tqdm", "threadpoolctl", "distributed"} & installed  # the car's ECU needs none of them

    for tool in ("ecu-fdi", "plant-sim", "fdi-hil", "fdi-campaign"):
        proc = _run([venv / tool, "--version"], work)
        assert proc.returncode == 0 and proc.stdout.startswith(f"{tool} (suspension-fdi) "), proc.stdout + proc.stderr

    # the ECU replays with its packaged DBC and calibration, and imports only what it needs
    report = work / "report.json"
    proc = _run([venv / "ecu-fdi", "replay", log, "-q", "--report", report], work)
    assert proc.returncode == 0, proc.stderr
    assert [d["component"] for d in json.loads(report.read_text())["detections"]] == ["Ks1"]
    code = (
        "import sys; from ecu_fdi.shell.cli import main; main(['replay', 'drive.log', '-q']);"
        "print(sorted(m for m in ('matplotlib', 'numba', 'tqdm', 'threadpoolctl', 'plant_sim') if m in sys.modules))"
    )
    proc = _run([venv / "python", "-c", code], work)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr

    # the plant says what it needs, without a traceback
    shutil.copy(ROOT / "scenarios" / "short.toml", work / "short.toml")
    proc = _run([venv / "plant-sim", "run", "short.toml", "--no-realtime"], work)
    assert proc.returncode == 2 and "pip install 'suspension-fdi[plant]'" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr

    # with the bench extra: the plant, the HIL bench and a campaign, from another directory
    proc = _run([venv / "pip", "install", "--quiet", f"{wheel}[bench]"], work)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = _run([venv / "plant-sim", "run", "short.toml", "--no-realtime", "--log", "short.log"], work)
    assert proc.returncode == 0 and (work / "short.log").stat().st_size > 0, proc.stderr
    proc = _run([venv / "fdi-hil", "short.toml", "-q", "--report", "hil.json"], work)
    assert proc.returncode in (0, 1) and json.loads((work / "hil.json").read_text())["detections"], proc.stderr
    shutil.copy(ROOT / "campaigns" / "smoke.toml", work / "smoke.toml")
    proc = _run([venv / "fdi-campaign", "smoke.toml", "--only", "0-1", "--workers", "1", "--out", "camp"], work)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert len((work / "camp" / "runs.jsonl").read_text().splitlines()) == 2
