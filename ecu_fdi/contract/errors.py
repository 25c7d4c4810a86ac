"""The exception family of the project (see the tree in ``ecu_fdi/__init__.py``).

Messages name the object (file, line, key, message, signal) and say what was expected
and what came, so that a command-line tool can print them as ``error: ...`` unchanged.
"""


class FdiError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(FdiError):
    """A configuration file (calibration, scenario, vehicle parameters) is invalid."""


class ContractError(FdiError):
    """The DBC does not have the layout that the code relies on (E2E bytes, signals)."""


class TraceError(FdiError):
    """A trace or log file cannot be read (bad line, unknown format)."""


class BusError(FdiError):
    """A CAN bus cannot be opened or used."""


class DtcError(FdiError):
    """A DTC text or number that is malformed or not in the table."""
