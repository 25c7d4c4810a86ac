"""ecu_fdi: model-based fault detection and isolation of passive suspensions.

The diagnoser side of the system, in three rooms (``docs/architecture.md``):
``contract`` (the bus contract both sides share), ``core`` (the pure fixed-step
diagnoser) and ``shell`` (replay, the live ECU, the command line). It never imports
``plant_sim``, so the same code runs against real sensors.

Exception tree (catch :class:`FdiError` for all of them)::

    FdiError                                   ecu_fdi.contract.errors
     +-- ConfigError        a TOML file (calibration, scenario, vehicle, campaign) is invalid
     +-- ContractError      the DBC does not follow the layout the code relies on
     +-- TraceError         a trace file cannot be read (bad line, unknown or corrupt format)
     +-- BusError           a CAN interface cannot be opened or used
     +-- DtcError           a DTC number or text that is malformed or not in the table
     +-- EvaluationError    evaluator inputs of the wrong shape (core.evaluation)
     +-- ReportError        a campaign report cannot be written (plant_sim.bench.campaign)
     +-- SchedulerError     a Dask scheduler cannot be reached or used (plant_sim.bench.campaign)
"""

from ecu_fdi.contract.errors import BusError, ConfigError, ContractError, FdiError, TraceError

__all__ = ["FdiError", "ConfigError", "ContractError", "TraceError", "BusError"]
__version__ = "0.2.0"
