"""Loading the bus contract (the DBC) and reading its project attributes.

The DBC is the single source of ids, layouts, scaling, ranges, cycle times and E2E data
ids. Code reads them from here and never repeats them.
"""

from __future__ import annotations

import math
from fractions import Fraction
from functools import lru_cache
from importlib.resources import files
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Signal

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


def is_diagnostic(db: Database, message: Message) -> bool:
    """A UDS request or response (``DiagRequest`` / ``DiagResponse`` = Yes): ISO-TP frames of
    the diagnostic server (``docs/uds.md``), not signals of the receive path."""
    return any(message_attribute(db, message, name) in (1, "Yes") for name in ("DiagRequest", "DiagResponse"))


def cycle_time_s(message: Message) -> float | None:
    """The DBC ``GenMsgCycleTime`` in seconds, or None for event-driven frames."""
    ms = message.cycle_time
    return None if not ms else ms / 1000.0


def _exact(x: float | int) -> Fraction:
    """A DBC number as the decimal it was written as (repr gives the shortest round-trip digits)."""
    return Fraction(repr(x)) if isinstance(x, float) else Fraction(x)


def raw_limits(sig: Signal) -> tuple[float | int, float | int]:
    """The raw values ``sig`` may carry: its DBC ``[minimum|maximum]`` in raw units
    (physical = raw * scale + offset), within what its bit width holds.

    Exact for decimal scalings (a value at the limit is in, one LSB beyond is out): the
    sender quantises into these limits, the receiver rejects a frame outside them. A DBC
    range ``[0|0]`` means "no range" (the DBC convention). IEEE float signals keep float
    bounds (infinite without a range).
    """
    lo_phys, hi_phys = sig.minimum, sig.maximum
    if lo_phys == 0 and hi_phys == 0:
        lo_phys = hi_phys = None
    if sig.scale < 0:
        lo_phys, hi_phys = hi_phys, lo_phys  # a negative scale reverses the order
    if sig.is_float:
        lo = -math.inf if lo_phys is None else (lo_phys - sig.offset) / sig.scale
        hi = math.inf if hi_phys is None else (hi_phys - sig.offset) / sig.scale
        return lo, hi
    bits_lo, bits_hi = (
        (-(2 ** (sig.length - 1)), 2 ** (sig.length - 1) - 1) if sig.is_signed else (0, 2**sig.length - 1)
    )
    scale, offset = _exact(sig.scale), _exact(sig.offset)
    lo = bits_lo if lo_phys is None else max(bits_lo, math.ceil((_exact(lo_phys) - offset) / scale))
    hi = bits_hi if hi_phys is None else min(bits_hi, math.floor((_exact(hi_phys) - offset) / scale))
    if lo > hi:
        raise ContractError(f"DBC signal {sig.name}: range [{sig.minimum}|{sig.maximum}] holds no raw value")
    return lo, hi
