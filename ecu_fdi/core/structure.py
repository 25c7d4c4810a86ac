"""Structural analysis: the fault signature matrix extended with sensor faults.

The component columns are :data:`ecu_fdi.core.signature.FSM` (Ks1..Bs4). Each channel a
residual reads adds a sensor column: a fault of that sensor (offset, gain, drift, stuck)
enters every residual that reads or differentiates the channel, read off
``ResidualDef.channels``. A *constant offset* is the one exception the data record: it
vanishes in a residual that uses the channel only through its time derivative
(``ResidualDef.derivative_only``: the spring residual's dFs_i/dt), so :data:`OFFSET_FSM`
has its own sensor columns. Nothing here is typed: change a residual definition and
every matrix below follows.

Detectability and isolability are single-fault and structural (a 1 is "may respond", a 0
"cannot respond"). :func:`isolability` gives both readings of a signature:

* without exoneration (the toolbox's, and the default): fault i is isolable from fault j
  when some residual responds to i and not to j; a fired residual rejects the faults it
  cannot see, a quiet one rejects nothing;
* with exoneration (the isolator's column matching): a quiet completed residual also
  rejects the faults it would see, so i is isolable from j when their columns differ.

Everything is computed once, at import (a 7 x 28 matrix), never per tick. The isolator
(``isolation.SensorIsolator``) reads the sensor columns of :data:`ISOLATION_FSM` and
:data:`ISOLATION_OFFSET_FSM`: the structural ones without the entries whose weight in the
code is exactly zero (:data:`NUMERICAL_ZEROS`), for a quiet residual that cannot see a
channel must not exonerate it. ``tests/test_structure.py`` checks it against the residual code
and against the Fault Diagnosis Toolbox; ``docs/method.md#structural-analysis-and-sensor-faults``
gives the tables.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.names import CHANNELS, COMPONENTS
from ecu_fdi.core.signature import RESIDUAL_DEFS, fault_signature_matrix

#: Sensor channels some residual reads, in CHANNELS order: the sensor columns.
SENSORS: tuple[str, ...] = tuple(ch for ch in CHANNELS if any(ch in rd.channels for rd in RESIDUAL_DEFS))

#: Columns of the extended matrices: the components, then the sensors.
FAULTS: tuple[str, ...] = (*COMPONENTS, *SENSORS)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def extended_signature_matrix(sensor_fault: str = "any") -> np.ndarray:
    """Binary matrix (residuals x FAULTS): fault ``FAULTS[k]`` enters residual ``j``.

    ``sensor_fault`` is ``"any"`` (a sensor fault enters every residual that reads the
    channel) or ``"offset"`` (a constant offset: only where the channel's value enters).
    """
    if sensor_fault not in ("any", "offset"):
        raise ValueError(f"extended_signature_matrix: expected 'any' or 'offset', got {sensor_fault!r}")
    sensors = np.array(
        [
            [ch in (rd.channels if sensor_fault == "any" else rd.value_channels) for ch in SENSORS]
            for rd in RESIDUAL_DEFS
        ],
        dtype=bool,
    )
    return _readonly(np.hstack([fault_signature_matrix(COMPONENTS), sensors]))


#: 7 residuals x 28 faults (FAULTS order), any sensor fault.
EXTENDED_FSM: np.ndarray = extended_signature_matrix("any")

#: The same with the sensor faults constant offsets.
OFFSET_FSM: np.ndarray = extended_signature_matrix("offset")


def detectable(fsm: np.ndarray) -> np.ndarray:
    """Per column: a single fault fires at least one residual."""
    return _readonly(np.asarray(fsm, dtype=bool).any(axis=0))


def isolability(fsm: np.ndarray, exoneration: bool = False) -> np.ndarray:
    """``I[i, j]``: a single fault i is isolable from a single fault j (the diagonal is False).

    Without exoneration: some residual responds to i and not to j (column i is not within
    column j). With exoneration: columns i and j differ and i is detectable (an
    undetectable fault is never isolated: it looks like no fault).
    """
    s = np.asarray(fsm, dtype=bool)
    if exoneration:
        out = (s[:, :, None] != s[:, None, :]).any(axis=0) & s.any(axis=0)[:, None]
    else:
        out = (s[:, :, None] & ~s[:, None, :]).any(axis=0)
    np.fill_diagonal(out, False)
    return _readonly(out)


def isolable(fsm: np.ndarray, exoneration: bool = False) -> np.ndarray:
    """Per column: the single fault is detectable and isolable from every other fault of ``fsm``."""
    iso = isolability(fsm, exoneration).copy()
    np.fill_diagonal(iso, True)
    return _readonly(detectable(fsm) & iso.all(axis=1))


def candidates_of(fault: str, fsm: np.ndarray = EXTENDED_FSM, exoneration: bool = False) -> tuple[str, ...]:
    """The other single faults a single ``fault`` is not isolable from (they stay candidates)."""
    k = FAULTS.index(fault)
    iso = isolability(fsm, exoneration)
    return tuple(f for j, f in enumerate(FAULTS) if j != k and not iso[k, j])


@dataclass(frozen=True, slots=True)
class SensorAmbiguity:
    """A sensor whose fault shares a candidate set with component faults."""

    sensor: str
    mistaken_for: tuple[str, ...]  # components a fault of the sensor leaves as candidates
    suspected_with: tuple[str, ...]  # components whose fault leaves the sensor a candidate


def sensor_ambiguities(fsm: np.ndarray = EXTENDED_FSM, exoneration: bool = False) -> tuple[SensorAmbiguity, ...]:
    """Every sensor fault not isolable from some component fault, or the other way round (SENSORS order)."""
    iso = isolability(fsm, exoneration)
    n = len(COMPONENTS)
    out = []
    for s, sensor in enumerate(SENSORS, start=n):
        mistaken = tuple(c for k, c in enumerate(COMPONENTS) if not iso[s, k])
        suspected = tuple(c for k, c in enumerate(COMPONENTS) if not iso[k, s])
        if mistaken or suspected:
            out.append(SensorAmbiguity(sensor, mistaken, suspected))
    return tuple(out)


#: (residual, channel) entries the structure says "may respond" and the code weighs with exactly 0:
#: Res6 declares the motor torques but gets none of them (checked in tests/test_structure.py).
NUMERICAL_ZEROS: tuple[tuple[str, str], ...] = tuple(("Res6", ch) for ch in SENSORS if ch.startswith("MotorTorque_"))


def _without_zeros(fsm: np.ndarray) -> np.ndarray:
    from ecu_fdi.contract.names import RESIDUALS

    out = np.array(fsm, dtype=bool)
    for res, ch in NUMERICAL_ZEROS:
        out[RESIDUALS.index(res), FAULTS.index(ch)] = False
    return _readonly(out)


#: The matrices the isolator matches with: the structural ones without :data:`NUMERICAL_ZEROS`.
ISOLATION_FSM: np.ndarray = _without_zeros(EXTENDED_FSM)
ISOLATION_OFFSET_FSM: np.ndarray = _without_zeros(OFFSET_FSM)

#: Without exoneration (the structural reading) and with it (the isolator's column matching).
SENSOR_AMBIGUITIES: tuple[SensorAmbiguity, ...] = sensor_ambiguities(EXTENDED_FSM)
SENSOR_AMBIGUITIES_EXONERATED: tuple[SensorAmbiguity, ...] = sensor_ambiguities(EXTENDED_FSM, exoneration=True)
#: Constant offsets, with exoneration: each spring-force offset has its corner's damper signature.
OFFSET_AMBIGUITIES_EXONERATED: tuple[SensorAmbiguity, ...] = sensor_ambiguities(OFFSET_FSM, exoneration=True)
#: What the isolator can tell apart (with exoneration, the numerical zeros removed): any fault and offsets.
ISOLATION_AMBIGUITIES: tuple[SensorAmbiguity, ...] = sensor_ambiguities(ISOLATION_FSM, exoneration=True)
ISOLATION_OFFSET_AMBIGUITIES: tuple[SensorAmbiguity, ...] = sensor_ambiguities(ISOLATION_OFFSET_FSM, exoneration=True)
