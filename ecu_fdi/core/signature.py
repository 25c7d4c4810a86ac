"""The residuals as data, and the fault signature matrix derived from them.

Each residual Res1..Res7 is described by a :class:`ResidualDef`: the nominal parameters
that enter its analytical redundancy relation, the measured channels it reads and the
channels it differentiates. Nothing below is a hand-written table: the fault signature
matrix is read off the definitions (a component's fault shows in a residual exactly when
the component's parameter enters that residual), and detectability and isolability are
read off the matrix. ``tests/test_signature.py`` checks the result against the paper's
corrected Table 2. How the definitions arise (spring residuals, the body DBG, the warp):
``docs/method.md#residuals``; the matrix and its double-damper ambiguity:
``docs/method.md#fault-signature-matrix``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS, RESIDUALS

#: The warp null space of the corner-force map: diagonal pairs in opposition
#: (docs/method.md#the-warp-and-the-damper-residuals).
WARP = (1.0, -1.0, -1.0, 1.0)

#: Damper residuals as combinations of the corner-force residuals ResA..ResD, each orthogonal to WARP.
WARP_COMBINATIONS: dict[str, tuple[float, float, float, float]] = {
    "Res5": (1.0, 1.0, 0.0, 0.0),  # ResA + ResB: front axle
    "Res6": (1.0, 0.0, 1.0, 0.0),  # ResA + ResC: left side
    "Res7": (-1.0, 0.0, 0.0, 1.0),  # -ResA + ResD: the FL-RR diagonal
}

#: Corner position symbols (x_i, y_i) in the body frame: FL (a, c), FR (a, -d), RL (-b, c), RR (-b, -d).
CORNER_GEOMETRY = (("a", "c"), ("a", "d"), ("b", "c"), ("b", "d"))

#: Body parameters the body DBG uses (Euler equations, weight, drag, force heights).
BODY_PARAMETERS = ("m", "Ixx", "Iyy", "Izz", "h", "R", "Cx", "rho", "A", "g")

#: Channels of the body DBG; the first five are differentiated (momenta m v, I w).
BODY_DERIVATIVE_CHANNELS = ("BodyVx", "BodyVy", "BodyVz", "BodyRateX", "BodyRateY")
BODY_VALUE_CHANNELS = ("BodyRateZ", "BodyRoll", "BodyPitch", *(f"MotorTorque_{c}" for c in CORNERS))

#: Channels of the corner speed Z_i = vz + y_i wx - x_i wy.
CORNER_SPEED_CHANNELS = ("BodyVz", "BodyRateX", "BodyRateY")


@dataclass(frozen=True, slots=True)
class ResidualDef:
    """One residual as data: what it is made of."""

    name: str  # Res1..Res7
    kind: str  # "spring" or "damper"
    corners: tuple[int, ...]  # corners (0..3 = FL FR RL RR) whose suspension enters
    coefficients: tuple[float, float, float, float]  # weight of each corner's term
    parameters: tuple[str, ...]  # nominal parameters in the relation (components and body)
    channels: tuple[str, ...]  # measured channels read (DBC names)
    derivative_channels: tuple[str, ...]  # channels whose time derivative it needs
    derivative_only: tuple[str, ...] = ()  # channels it uses only through their time derivative

    @property
    def components(self) -> tuple[str, ...]:
        """Suspension components (Ks_i, Bs_i) among the parameters."""
        return tuple(p for p in self.parameters if p in COMPONENTS)

    @property
    def value_channels(self) -> tuple[str, ...]:
        """Channels whose value enters (not only their derivative): a constant offset on them shows."""
        return tuple(ch for ch in self.channels if ch not in self.derivative_only)


def _unique(items) -> tuple[str, ...]:
    return tuple(dict.fromkeys(items))


def _spring_def(i: int) -> ResidualDef:
    c = CORNERS[i]
    coeff = tuple(1.0 if k == i else 0.0 for k in range(4))
    return ResidualDef(
        name=RESIDUALS[i],
        kind="spring",
        corners=(i,),
        coefficients=coeff,  # type: ignore[arg-type]
        parameters=(f"Ks{i + 1}", *CORNER_GEOMETRY[i]),
        channels=(f"SpringForce_{c}", f"WheelSpeedZ_{c}", *CORNER_SPEED_CHANNELS),
        derivative_channels=(f"SpringForce_{c}",),
        derivative_only=(f"SpringForce_{c}",),  # (1/Ks_i) dFs_i/dt: the force's value never enters
    )


def _damper_def(name: str, coeff: tuple[float, float, float, float]) -> ResidualDef:
    corners = tuple(k for k in range(4) if coeff[k] != 0.0)
    # F' from the body DBG uses every body parameter and the whole geometry (pinv of M)
    geometry = _unique(itertools.chain.from_iterable(CORNER_GEOMETRY))
    return ResidualDef(
        name=name,
        kind="damper",
        corners=corners,
        coefficients=coeff,
        parameters=_unique((*(f"Bs{k + 1}" for k in corners), *BODY_PARAMETERS, *geometry)),
        channels=_unique(
            (
                *(f"SpringForce_{CORNERS[k]}" for k in corners),
                *(f"WheelSpeedZ_{CORNERS[k]}" for k in corners),
                *BODY_DERIVATIVE_CHANNELS,
                *BODY_VALUE_CHANNELS,
            )
        ),
        derivative_channels=BODY_DERIVATIVE_CHANNELS,
    )


#: Res1..Res7 in order.
RESIDUAL_DEFS: tuple[ResidualDef, ...] = (
    *(_spring_def(i) for i in range(4)),
    *(_damper_def(name, coeff) for name, coeff in WARP_COMBINATIONS.items()),
)


def fault_signature_matrix(columns: tuple[str, ...] = COMPONENTS) -> np.ndarray:
    """Binary matrix (residuals x columns): parameter ``columns[k]`` enters residual ``j``."""
    out = np.zeros((len(RESIDUAL_DEFS), len(columns)), dtype=bool)
    for j, rd in enumerate(RESIDUAL_DEFS):
        for k, col in enumerate(columns):
            out[j, k] = col in rd.parameters
    out.flags.writeable = False
    return out


#: Fault signature matrix, 7 residuals x 8 components (COMPONENTS order), bool.
FSM: np.ndarray = fault_signature_matrix()

#: Mb: a single fault of the component fires at least one residual.
DETECTABLE: np.ndarray = FSM.any(axis=0)

#: Ib: a single fault of the component has a signature no other single fault has.
ISOLABLE: np.ndarray = np.array(
    [
        DETECTABLE[k] and not any(np.array_equal(FSM[:, k], FSM[:, m]) for m in range(FSM.shape[1]) if m != k)
        for k in range(FSM.shape[1])
    ]
)
DETECTABLE.flags.writeable = False
ISOLABLE.flags.writeable = False


def _as_signature(signature) -> np.ndarray:
    sig = np.asarray(signature, dtype=bool).reshape(-1)
    if sig.shape != (len(RESIDUALS),):
        raise ValueError(f"signature: expected {len(RESIDUALS)} residual flags, got shape {np.shape(signature)}")
    return sig


def signature_of(components) -> np.ndarray:
    """Residuals fired by the simultaneous faults ``components`` (OR of their columns)."""
    sig = np.zeros(len(RESIDUALS), dtype=bool)
    for comp in components:
        if comp not in COMPONENTS:
            raise ValueError(f"signature_of: expected a component of {', '.join(COMPONENTS)}, got {comp!r}")
        sig |= FSM[:, COMPONENTS.index(comp)]
    return sig


def columns_matching(signature) -> list[str]:
    """Components whose single-fault column equals ``signature`` exactly (7 flags)."""
    sig = _as_signature(signature)
    return [comp for k, comp in enumerate(COMPONENTS) if np.array_equal(FSM[:, k], sig)]


def candidate_sets(signature, max_faults: int = 2) -> list[tuple[str, ...]]:
    """Every set of up to ``max_faults`` simultaneous faults whose signature equals ``signature``.

    Sets are listed smallest first. Bs1 alone and {Bs1, Bs2} (or {Bs1, Bs3}, ...) both
    fire Res5..Res7, so that signature returns several candidate sets; the evaluator must
    report the union as candidates and never pick one.
    """
    sig = _as_signature(signature)
    out: list[tuple[str, ...]] = []
    for n in range(1, max_faults + 1):
        for combo in itertools.combinations(COMPONENTS, n):
            if np.array_equal(signature_of(combo), sig):
                out.append(combo)
    return out


def inputs_of(name: str) -> ResidualDef:
    """The definition of residual ``name`` (Res1..Res7)."""
    for rd in RESIDUAL_DEFS:
        if rd.name == name:
            return rd
    raise ValueError(f"inputs_of: expected one of {', '.join(RESIDUALS)}, got {name!r}")


def channel_mask(names: tuple[str, ...]) -> np.ndarray:
    """Boolean mask over :data:`ecu_fdi.contract.names.CHANNELS` selecting ``names``."""
    mask = np.zeros(len(CHANNELS), dtype=bool)
    for n in names:
        mask[CHANNELS.index(n)] = True
    return mask
