"""ecu_fdi: model-based fault detection and isolation of passive suspensions.

The diagnoser side of the system. It only knows the bus contract (``dbc/``) and its own
calibration; it never imports ``plant_sim``, so the same code runs against real sensors.

Exception tree (catch :class:`FdiError` for all of them)::

    FdiError
     +-- ConfigError        a TOML file (calibration, scenario, vehicle) is invalid
     +-- ContractError      the DBC does not follow the layout the code relies on
     +-- TraceError         a log/trace line cannot be read
     +-- BusError           a CAN interface cannot be opened or used
"""

from ecu_fdi.errors import BusError, ConfigError, ContractError, FdiError, TraceError

__all__ = ["FdiError", "ConfigError", "ContractError", "TraceError", "BusError"]
__version__ = "0.1.0"
