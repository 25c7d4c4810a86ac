"""plant_sim: a 14-DoF four-wheel vehicle with injectable suspension faults.

It is the ground truth of the project: it integrates the vehicle dynamics at a fixed
step and emits the sensor frames of ``dbc/fdi_vehicle.dbc`` on a CAN bus.
"""

import ecu_fdi.contract  # noqa: F401  (first: it defers python-can's MF4 support, see ecu_fdi/contract/lazymdf.py)
