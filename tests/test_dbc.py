"""The bus contract: the DBC loads strictly, every range fits its scaling, E2E layout holds."""

import subprocess
import sys

import cantools
import pytest

from ecu_fdi.contract.dbc import DEFAULT_DBC, ECU_NODE, cycle_time_s, load_database, message_attribute
from ecu_fdi.contract.e2e import e2e_spec
from ecu_fdi.contract.errors import ContractError
from ecu_fdi.contract.names import CHANNELS, SENSOR_NODES

DB = load_database()
SENSOR_MESSAGES = [m for m in DB.messages if set(m.senders) & set(SENSOR_NODES)]


def raw_limits(sig):
    """Smallest and largest physical value the signal's raw field can carry."""
    if sig.is_signed:
        lo_raw, hi_raw = -(2 ** (sig.length - 1)), 2 ** (sig.length - 1) - 1
    else:
        lo_raw, hi_raw = 0, 2**sig.length - 1
    a, b = lo_raw * sig.scale + sig.offset, hi_raw * sig.scale + sig.offset
    return min(a, b), max(a, b)


def test_loads_strictly_with_cantools():
    db = cantools.database.load_file(str(DEFAULT_DBC), strict=True)
    assert {n.name for n in db.nodes} >= {*SENSOR_NODES, ECU_NODE, "HIL_BENCH"}


@pytest.mark.parametrize("sig", [s for m in DB.messages for s in m.signals], ids=lambda s: s.name)
def test_every_signal_range_fits_its_scaling(sig):
    assert sig.minimum is not None and sig.maximum is not None, f"{sig.name}: no range"
    lo, hi = raw_limits(sig)
    assert lo <= sig.minimum < sig.maximum <= hi, f"{sig.name}: [{sig.minimum}, {sig.maximum}] outside [{lo}, {hi}]"


@pytest.mark.parametrize("msg", SENSOR_MESSAGES, ids=lambda m: m.name)
def test_sensor_frames_have_cycle_time_and_e2e(msg):
    assert cycle_time_s(msg) in (0.005, 0.010)
    spec = e2e_spec(DB, msg)
    assert spec is not None and spec.data_id > 0
    assert msg.length == 8


def test_e2e_data_ids_are_unique():
    ids = [message_attribute(DB, m, "E2E_DataID") for m in DB.messages]
    assert len(ids) == len(set(ids)) and all(ids)


def test_every_consumed_channel_is_sent_to_the_ecu():
    consumed = {s.name for m in DB.messages for s in m.signals if ECU_NODE in s.receivers}
    assert set(CHANNELS) <= consumed


def test_signal_comments_state_resolution():
    for msg in SENSOR_MESSAGES:
        for sig in msg.signals:
            if sig.name.startswith("E2E_"):
                continue
            assert sig.comment and "resolution" in sig.comment.lower() and "range" in sig.comment.lower(), f"{msg.name}.{sig.name}: comment must state resolution"


def test_cantools_dump_prints_it():
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DEFAULT_DBC)], capture_output=True, text=True, check=True
    ).stdout
    assert "CORNER_FL" in out and "FDI_DTC" in out


def test_missing_or_broken_dbc_is_a_contract_error(tmp_path):
    with pytest.raises(ContractError, match="not found"):
        load_database(tmp_path / "none.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 1 X: 8 Y\n SG_ A : 0|80@1+ (1,0) [0|1] "" Y\n')
    with pytest.raises(ContractError, match="bad.dbc"):
        load_database(bad)
