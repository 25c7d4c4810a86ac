"""The bus contract: what the plant, the ECU and any bench on the bus share.

Nothing here diagnoses anything. It is the DBC (``fdi_vehicle.dbc``, shipped as package
data) and the code that reads it (``dbc``), the E2E protection of its frames (``e2e``),
our frame type at the edge (``frame``), trace files (``logio``), opening a bus
(``bus``), the names both sides agree on (``names``), the meaning of the DTC status byte
(``uds``), strict TOML loading (``config``), and the errors and exit codes of every tool
(``errors``, ``cli``). ``plant_sim`` imports only this subpackage of ``ecu_fdi``; see
``docs/architecture.md``.
"""

from ecu_fdi.contract import lazymdf as _lazymdf

_lazymdf.defer()  # python-can's MF4 support (asammdf) at the first MF4 file, not at `import can`
