"""The names both sides of the bus agree on, in the order arrays use them.

Channels are DBC signal names (the receive path checks each against the DBC); sensor
nodes are DBC node names; components and residuals are the columns and rows of the fault
signature matrix (``docs/method.md``). Corners follow the convention of
``docs/contract.md``: 1 FL, 2 FR, 3 RL, 4 RR.
"""

from __future__ import annotations

#: Corner suffixes of the DBC signals, in corner order 1..4.
CORNERS = ("FL", "FR", "RL", "RR")

#: Measured channels the core consumes, in array order (DBC signal names).
CHANNELS: tuple[str, ...] = (
    *(f"SpringForce_{c}" for c in CORNERS),  # 0..3   N, compression positive
    *(f"WheelSpeedZ_{c}" for c in CORNERS),  # 4..7   m/s, along body z, up positive
    "BodyVx",
    "BodyVy",
    "BodyVz",  # 8..10  m/s, body frame
    "BodyRateX",
    "BodyRateY",
    "BodyRateZ",  # 11..13 rad/s, body frame
    "BodyRoll",
    "BodyPitch",  # 14..15 rad
    *(f"MotorTorque_{c}" for c in CORNERS),  # 16..19 N m
)
CHANNEL_INDEX = {name: i for i, name in enumerate(CHANNELS)}

#: Sensor nodes whose loss the core reports (DBC node names).
SENSOR_NODES: tuple[str, ...] = ("CORNER_FL", "CORNER_FR", "CORNER_RL", "CORNER_RR", "BMU", "PTS")

#: Components in the order of the fault signature matrix columns.
COMPONENTS: tuple[str, ...] = ("Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4")

#: Residual names in the order of the fault signature matrix rows.
RESIDUALS: tuple[str, ...] = ("Res1", "Res2", "Res3", "Res4", "Res5", "Res6", "Res7")
