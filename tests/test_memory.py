"""What the live ECU remembers (ecu_fdi/shell/memory.py): the DTC memory across a restart,
the NvM writer's order and coalescing, and an unreadable memory said with U3000-44."""

from __future__ import annotations

import json
import threading

from replayed import replay_input

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.uds import (
    CONFIRMED_DTC,
    PENDING_DTC,
    TEST_FAILED,
    TEST_FAILED_SINCE_LAST_CLEAR,
    TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE,
)
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.dcm import DEM_BLOCK, Write
from ecu_fdi.core.dtc import MEMORY_LOST, component_dtc
from ecu_fdi.shell.memory import MemoryKeeper, NvmWriter
from ecu_fdi.shell.nvm import Nvm
from ecu_fdi.shell.startup import make_ecu

BS2 = component_dtc("Bs2").dtc


def _drive(ecu, keeper) -> None:
    replay_input("bs2.log.gz", ecu, on_tick=keeper.after_tick)


def test_the_dtc_memory_survives_a_restart(tmp_path):
    cal, db = load_calibration(), default_database()
    ecu, st = make_ecu(cal, db, tmp_path / "nvm")
    assert st.restored is not None and not st.restored.dem_loaded and st.restored.dem_problem is None
    keeper = MemoryKeeper(ecu, st.nvm)
    _drive(ecu, keeper)
    keeper.close()
    dem = ecu.core.diagnostics.dem
    before = dem.status(BS2)
    assert before & CONFIRMED_DTC
    snaps = dem.snapshots[dem.slot(BS2)]

    again, st2 = make_ecu(cal, db, tmp_path / "nvm")
    assert st2.restored.dem_loaded
    dem2 = again.core.diagnostics.dem
    status = dem2.status(BS2)
    # the power-up rule: the memory bits stay, this cycle's bits restart
    assert status & CONFIRMED_DTC and status & PENDING_DTC and status & TEST_FAILED_SINCE_LAST_CLEAR
    assert not status & TEST_FAILED and status & TEST_NOT_COMPLETED_THIS_OPERATION_CYCLE
    assert dem2.snapshots[dem2.slot(BS2)] == snaps
    assert dem2.occurrence[dem2.slot(BS2)] == dem.occurrence[dem.slot(BS2)]
    assert dem2.operation_cycle == dem.operation_cycle + 1


def test_an_unreadable_memory_starts_empty_and_says_so(tmp_path):
    cal, db = load_calibration(), default_database()
    nvm = Nvm(tmp_path)
    nvm.write(DEM_BLOCK, {"format": "ecu_fdi.dem/1"})
    for path in nvm.paths(DEM_BLOCK):  # both copies broken: the CRC no longer holds
        raw = json.loads(path.read_text())
        raw["crc32"] ^= 1
        path.write_text(json.dumps(raw))
    ecu, st = make_ecu(cal, db, tmp_path)
    assert st.restored.dem_problem and "CRC" in st.restored.dem_problem
    diag = ecu.core.diagnostics
    # U3000-44 fails at the first ticks (an ECU-class DTC qualifies at once)
    ticker_out = [ecu.tick(0.0025 + k * 0.005) for k in range(3)]
    assert ticker_out and diag.dem.status(MEMORY_LOST.dtc) & TEST_FAILED


def test_a_memory_of_another_table_is_not_used(tmp_path):
    cal, db = load_calibration(), default_database()
    ecu, _ = make_ecu(cal, db, tmp_path)
    record = ecu.core.diagnostics.dem.to_record()
    record["dtcs"] = record["dtcs"][:-1]
    Nvm(tmp_path).write(DEM_BLOCK, record)
    _, st = make_ecu(cal, db, tmp_path)
    assert st.restored.dem_problem and not st.restored.dem_loaded


def test_copy_b_is_used_when_copy_a_is_broken(tmp_path):
    cal, db = load_calibration(), default_database()
    ecu, st = make_ecu(cal, db, tmp_path)
    keeper = MemoryKeeper(ecu, st.nvm)
    _drive(ecu, keeper)
    keeper.close()
    a, _b = st.nvm.paths(DEM_BLOCK)
    a.write_text(a.read_text()[:40])  # torn
    again, st2 = make_ecu(cal, db, tmp_path)
    assert st2.restored.dem_loaded and st2.restored.dem_problem is None
    assert again.core.diagnostics.dem.status(BS2) & CONFIRMED_DTC


def test_the_writer_keeps_order_and_lets_the_latest_dtc_memory_win(tmp_path):
    nvm = Nvm(tmp_path)
    written: list[tuple[str, dict | None]] = []
    gate = threading.Event()
    real_write = nvm.write

    def slow_write(name, record):
        gate.wait(10)
        written.append((name, record))
        real_write(name, record)

    nvm.write = slow_write
    writer = NvmWriter(nvm)
    writer.submit([Write("first", {"n": 0})])
    for n in range(1, 6):  # while "first" blocks, five background records: only the last is written
        writer.submit([Write(DEM_BLOCK, {"n": n})], background=True)
    done = []
    writer.submit([Write("settings", {"n": 9})], on_done=lambda ok, problem: done.append((ok, problem)))
    gate.set()
    assert writer.flush(10)
    writer.close()
    assert written == [("first", {"n": 0}), (DEM_BLOCK, {"n": 5}), ("settings", {"n": 9})]
    assert done == [(True, None)]
    assert nvm.read(DEM_BLOCK).record == {"n": 5}


def test_a_failed_write_is_reported_not_raised(tmp_path):
    nvm = Nvm(tmp_path)

    def broken(name, record):
        raise OSError(28, "No space left on device")

    nvm.write = broken
    writer = NvmWriter(nvm)
    done = []
    writer.submit([Write(DEM_BLOCK, {"n": 1})], on_done=lambda ok, problem: done.append((ok, problem)))
    writer.close()
    assert done and done[0][0] is False and "No space left" in done[0][1]
