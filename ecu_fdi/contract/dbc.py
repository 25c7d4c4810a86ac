"""Loading the bus contract (the DBC) and reading its project attributes.

The DBC is the single source of ids, layouts, scaling, ranges, cycle times and E2E data
ids. Code reads them from here and never repeats them.
"""

from __future__ import annotations

from functools import lru_cache
from importlib.resources import files
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from ecu_fdi.contract.errors import ContractError

#: The shipped DBC: package data of this subpackage, so that a wheel carries it
#: (``dbc/fdi_vehicle.dbc`` at the top of the repository is a link to this file).
DEFAULT_DBC = Path(str(files("ecu_fdi.contract").joinpath("fdi_vehicle.dbc")))

#: The diagnoser's node name in the DBC.
ECU_NODE = "FDI_ECU"


def load_database(path: str | Path | None = None) -> Database:
    """Load a DBC strictly (overlaps and signals that do not fit are errors)."""
    path = Path(path) if path is not None else DEFAULT_DBC
    try:
        return cantools.database.load_file(str(path), strict=True)
    except FileNotFoundError:
        raise ContractError(f"{path}: DBC file not found") from None
    except Exception as exc:  # cantools raises several unrelated types
        raise ContractError(f"{path}: cannot load DBC: {exc}") from None


@lru_cache(maxsize=4)
def default_database() -> Database:
    """The shipped DBC, loaded once per process."""
    return load_database(DEFAULT_DBC)


def message_attribute(db: Database, message: Message, name: str) -> int | float | str | None:
    """A message attribute (``BA_ ... BO_``), falling back to the ``BA_DEF_DEF_`` default."""
    if message.dbc is not None and name in message.dbc.attributes:
        return message.dbc.attributes[name].value
    if db.dbc is not None and name in db.dbc.attribute_definitions:
        return db.dbc.attribute_definitions[name].default_value
    return None


def cycle_time_s(message: Message) -> float | None:
    """The DBC ``GenMsgCycleTime`` in seconds, or None for event-driven frames."""
    ms = message.cycle_time
    return None if not ms else ms / 1000.0
