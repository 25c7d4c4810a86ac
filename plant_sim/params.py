"""Vehicle parameters of the 14-DoF plant: a strict TOML file -> frozen dataclass -> float array.

A vehicle is a TOML file in ``plant_sim/vehicles/`` (``default`` = set A, ``bmw320i`` =
set B, see ``docs/calibration.md#set-a-and-set-b``) or any path. It is validated on load
with :func:`ecu_fdi.contract.config.from_table`: an unknown key, a wrong type or a
non-physical value is a :class:`~ecu_fdi.contract.errors.ConfigError` naming the file and
the key.

The compiled plant (``plant_sim.model``) takes the flat float64 array of
:meth:`VehicleParams.to_array`, whose layout is given by the ``P_*`` index constants
below. The array also carries derived values: the corner positions (x_i, y_i) and the
free (unloaded) spring positions ``s_free_i`` of the static equilibrium, so the compiled
code never recomputes them.

Frame and corners are the project's (ISO 8855 body frame at the sprung-mass CoM, x
forward, y left, z up; corners 1 FL (+a, +c), 2 FR (+a, -d), 3 RL (-b, +c), 4 RR (-b, -d)).

Per-corner wheels. ``Ks``, ``Bs``, ``mu`` (unsprung mass) and ``Kt`` (tyre vertical
stiffness) are 4-tuples FL FR RL RR. A vehicle file may give ``mu`` and ``Kt`` as one
number, which then applies to all four corners (the shipped files do).

Payloads. :func:`with_payload` turns a vehicle and its :class:`Payload` items into the
loaded vehicle: one rigid sprung body of mass m + sum(m_p), with its CoM, its a, b, c, d,
h and its inertias about the *loaded* CoM (parallel-axis theorem; products of inertia are
ignored, because the plant's body has a diagonal inertia tensor). A payload's position is
that of its own CoM in the *unloaded* body frame (origin at the unloaded sprung-mass CoM,
ISO 8855), its inertias are about its own CoM. The corners stay where they are on the
body, so a payload behind the CoM makes a larger and b smaller. The plant's body signals
(BodyV*, BodyRate*, attitude, and the diagnoser's body equations) stay referred to the
body frame at the (loaded) sprung-mass CoM, as for an unloaded car. The loaded car stands
level at CoM height h + z_c (its spring seats are those that carry the load level, see
``s_free``), the sag of a real car under load is not modelled (docs/plant.md#payloads).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ecu_fdi.contract.config import load_file, require

VEHICLES_DIR = Path(__file__).resolve().parent / "vehicles"

#: RK4 step the shipped vehicles are validated for (the plant's default step, 1 kHz).
DEFAULT_DT = 1.0e-3
#: Largest tyre load, as a multiple of the static load, for which RK4 must stay stable.
STABLE_LOAD_FACTOR = 2.5
#: RK4's stability limit on the negative real axis: |1 + z + z^2/2 + z^3/6 + z^4/24| = 1 at z = -2.785.
RK4_REAL_LIMIT = 2.785

# ---- layout of VehicleParams.to_array() -------------------------------------------------
P_M, P_IXX, P_IYY, P_IZZ = 0, 1, 2, 3
P_A, P_B, P_C, P_D, P_H = 4, 5, 6, 7, 8
P_KS = 9  # 9..12 spring rate per corner
P_BS = 13  # 13..16 damper rate per corner
P_MU = 17  # 17..20 unsprung mass per corner
P_KT = 21  # 21..24 tyre vertical stiffness per corner
P_R, P_IW = 25, 26
P_CX, P_RHO, P_AREA, P_G = 27, 28, 29, 30
P_MF_BX, P_MF_CX, P_MF_DX, P_MF_EX = 31, 32, 33, 34
P_MF_BY, P_MF_CY, P_MF_DY, P_MF_EY = 35, 36, 37, 38
P_MU_ROAD, P_V_REG, P_V_REG_LAT = 39, 40, 41
P_SFREE = 42  # 42..45 free spring position s_free_i (derived)
P_XC = 46  # 46..49 corner x_i (derived)
P_YC = 50  # 50..53 corner y_i (derived)
P_MTOT = 54  # total mass m + sum(mu) (derived; the driver model's feed-forward)
P_CBRAKE = 55  # viscous rate of a brake near standstill, N m s/rad (derived, see brake_rate())
P_VREG_N = 56  # longitudinal slip floor per newton of tyre load, m/s/N (derived, see v_reg_per_newton())
# damper characteristic (DamperCurve; docs/plant.md#dampers): 1 = the curve below, 0 = linear Bs v
P_DNL = 57
P_DC = 58  # 58..61 low-speed compression slope / Bs per corner
P_DR = 62  # 62..65 low-speed rebound slope / Bs
P_DHC = 66  # 66..69 compression slope beyond the knee / Bs
P_DHR = 70  # 70..73 rebound slope beyond the knee / Bs
P_DKC = 74  # 74..77 compression knee speed, m/s
P_DKR = 78  # 78..81 rebound knee speed, m/s
P_DTEMP = 82  # 82..85 temperature factor 1 + coeff (T - T_ref) (derived)
N_PARAMS = 86

Corners = tuple[float, float, float, float]


#: names of DamperCurve's per-corner fields (a number applies to all four corners)
def _per_corner(obj, keys) -> None:
    """A frozen dataclass's per-corner fields ``keys`` as 4-tuples of floats (a scalar applies to all four)."""
    for k in keys:
        v = getattr(obj, k)
        object.__setattr__(obj, k, (float(v),) * 4 if isinstance(v, int | float) else tuple(float(e) for e in v))


_DAMPER_CORNER_KEYS = (
    "compression",
    "rebound",
    "compression_high",
    "rebound_high",
    "knee_compression_mps",
    "knee_rebound_mps",
    "temperature_C",
)


@dataclass(frozen=True)
class DamperCurve:
    """A real damper's force-velocity characteristic, per corner FL FR RL RR (``docs/plant.md#dampers``).

    The damper force of corner i is, with v the compression speed (v > 0: compression,
    v < 0: rebound, i.e. extension),

        F_i = Bs_i (1 + theta_i) k_T,i g_i(v),     k_T,i = 1 + temperature_coeff_per_K (T_i - T_ref)

    with g_i piecewise linear and digressive: slope ``compression`` up to the knee
    ``knee_compression_mps``, then ``compression_high``; in rebound slope ``rebound`` down to
    -``knee_rebound_mps``, then ``rebound_high`` (all slopes relative to Bs_i, so Bs_i keeps its
    meaning of a scale and theta_i, a fault or a production spread of Bs_i, scales the whole
    curve). Every slope > 0, so F v >= 0: the damper only dissipates. ``temperature_C`` is
    the oil temperature per corner (a parameter of the drive: a damper's thermal time
    constant is minutes), the force drifts with it by ``temperature_coeff_per_K`` relative
    to ``reference_temperature_C``.
    """

    compression: tuple[float, ...] | float = 0.6
    rebound: tuple[float, ...] | float = 1.4
    compression_high: tuple[float, ...] | float = 0.25
    rebound_high: tuple[float, ...] | float = 0.55
    knee_compression_mps: tuple[float, ...] | float = 0.08
    knee_rebound_mps: tuple[float, ...] | float = 0.12
    temperature_C: tuple[float, ...] | float = 20.0
    reference_temperature_C: float = 20.0
    temperature_coeff_per_K: float = -0.003

    def __post_init__(self) -> None:
        _per_corner(self, _DAMPER_CORNER_KEYS)

    def validate(self, where: str) -> None:
        key = (lambda k: f"{where}.{k}") if where else (lambda k: k)
        for k in _DAMPER_CORNER_KEYS:
            v = getattr(self, k)
            require(len(v) == 4, key(k), f"expected a number or an array of 4 values (FL FR RL RR), got {len(v)}")
            require(all(math.isfinite(e) for e in v), key(k), f"expected finite values, got {list(v)}")
        for k in ("compression", "rebound", "compression_high", "rebound_high"):
            v = getattr(self, k)
            require(
                all(0.0 < e <= 5.0 for e in v),
                key(k),
                f"expected slopes relative to Bs in (0, 5] (a damper force grows with the speed), got {list(v)}",
            )
        for k in ("knee_compression_mps", "knee_rebound_mps"):
            v = getattr(self, k)
            require(all(0.0 < e <= 2.0 for e in v), key(k), f"expected knee speeds in (0, 2] m/s, got {list(v)}")
        require(
            all(-40.0 <= e <= 200.0 for e in self.temperature_C),
            key("temperature_C"),
            f"expected oil temperatures of -40..200 C, got {list(self.temperature_C)}",
        )
        require(
            math.isfinite(self.reference_temperature_C) and -40.0 <= self.reference_temperature_C <= 200.0,
            key("reference_temperature_C"),
            f"expected -40..200 C, got {self.reference_temperature_C}",
        )
        require(
            math.isfinite(self.temperature_coeff_per_K) and abs(self.temperature_coeff_per_K) <= 0.02,
            key("temperature_coeff_per_K"),
            f"expected a relative drift within +-0.02 per K, got {self.temperature_coeff_per_K}",
        )
        f = self.temperature_factor()
        require(
            all(e >= 0.2 for e in f),
            key("temperature_C"),
            f"expected the temperature factor 1 + coeff (T - T_ref) >= 0.2, got {[round(e, 3) for e in f]}",
        )

    def temperature_factor(self) -> tuple[float, ...]:
        """k_T,i = 1 + temperature_coeff_per_K (T_i - T_ref) per corner."""
        return tuple(
            1.0 + self.temperature_coeff_per_K * (t - self.reference_temperature_C) for t in self.temperature_C
        )

    def shape(self, v, corner: int):
        """g_i(v) of corner ``corner`` (0..3) for a speed or an array of speeds (the compiled plant's formula)."""
        v = np.asarray(v, dtype=float)
        c, r = self.compression[corner], self.rebound[corner]
        ch, rh = self.compression_high[corner], self.rebound_high[corner]
        kc, kr = self.knee_compression_mps[corner], self.knee_rebound_mps[corner]
        comp = np.where(v <= kc, c * v, c * kc + ch * (v - kc))
        reb = np.where(v >= -kr, r * v, -r * kr + rh * (v + kr))
        return np.where(v >= 0.0, comp, reb)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the plant (SI units; per-corner tuples in the order FL FR RL RR).

    ``mu`` is the unsprung mass of one corner (wheel, hub, brake, half the links), not a
    friction coefficient; the road friction coefficient is ``mu_road``. Tyre forces follow
    the Magic Formula F = D sin(C atan(B s - E (B s - atan(B s)))) with peak D = mf_D *
    mu_road * Fz; ``mf_*x`` is the longitudinal set (slip ratio), ``mf_*y`` the lateral set
    (slip angle in rad).
    """

    # body (sprung mass)
    m: float  # sprung mass, kg
    Ixx: float  # roll inertia about the CoM, kg m^2
    Iyy: float  # pitch inertia, kg m^2
    Izz: float  # yaw inertia, kg m^2
    # geometry
    a: float  # CoM to front axle, m
    b: float  # CoM to rear axle, m
    c: float  # CoM to the left wheels (FL, RL), m
    d: float  # CoM to the right wheels (FR, RR), m
    h: float  # sprung-mass CoM height above the ground at static equilibrium, m
    # suspension
    Ks: tuple[float, float, float, float]  # spring rate per corner, N/m
    Bs: tuple[float, float, float, float]  # damper rate per corner, N s/m
    # wheels and tyres
    mu: tuple[float, ...] | float  # unsprung mass per corner, kg (a number: the same at every corner)
    Kt: tuple[float, ...] | float  # tyre vertical stiffness per corner, N/m (a number: the same at every corner)
    R: float  # wheel (rolling) radius, m
    Iw: float  # wheel spin inertia, kg m^2
    # aerodynamics and environment
    Cx: float = 0.3  # drag coefficient
    rho: float = 1.2  # air density, kg/m^3
    A: float = 2.2  # frontal area, m^2
    g: float = 9.81  # gravity, m/s^2
    # Magic Formula (set A's dry-tarmac defaults, docs/calibration.md#set-a-and-set-b)
    mf_Bx: float = 10.0
    mf_Cx: float = 1.9
    mf_Dx: float = 1.0
    mf_Ex: float = 0.97
    mf_By: float = 10.0
    mf_Cy: float = 1.9
    mf_Dy: float = 1.0
    mf_Ey: float = 0.97
    mu_road: float = 1.0  # road friction coefficient
    # low-speed regularisation of the slips (docs/method.md#model and v_reg_min())
    v_reg: float = 7.5  # m/s, floor of the longitudinal slip denominator
    v_reg_lat: float = 1.0  # m/s, floor of the slip-angle denominator
    # the dampers' force-velocity characteristic (None: linear, F = Bs v, the paper's car)
    damper: DamperCurve | None = None
    name: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        # a scalar unsprung mass or tyre stiffness applies to all four corners
        _per_corner(self, ("mu", "Kt"))

    def validate(self, where: str) -> None:
        """Range and relation checks (called by ``from_table``); messages say expected/got."""
        key = (lambda k: f"{where}.{k}") if where else (lambda k: k)
        for k in ("m", "Ixx", "Iyy", "Izz", "a", "b", "c", "d", "h", "R", "Iw", "g", "mu_road"):
            v = getattr(self, k)
            require(math.isfinite(v) and v > 0.0, key(k), f"expected a finite value > 0, got {v}")
        for k in ("Cx", "rho", "A"):
            v = getattr(self, k)
            require(math.isfinite(v) and v >= 0.0, key(k), f"expected a finite value >= 0, got {v}")
        for k in ("mu", "Kt"):
            v = getattr(self, k)
            require(
                len(v) == 4, key(k), f"expected a number or an array of 4 values (FL FR RL RR), got {len(v)} values"
            )
            require(
                all(math.isfinite(e) and e > 0.0 for e in v),
                key(k),
                f"expected a finite value > 0 at every corner, got {list(v)}",
            )
        for k in ("Ks", "Bs"):
            v = getattr(self, k)
            require(
                all(math.isfinite(e) and e > 0.0 for e in v), key(k), f"expected 4 finite values > 0, got {list(v)}"
            )
        for k in ("mf_Bx", "mf_Cx", "mf_Dx", "mf_By", "mf_Cy", "mf_Dy"):
            v = getattr(self, k)
            require(math.isfinite(v) and v > 0.0, key(k), f"expected a finite value > 0, got {v}")
        for k in ("mf_Cx", "mf_Cy"):
            v = getattr(self, k)
            require(
                v < 2.0, key(k), f"expected a shape factor < 2 (force must not reverse within 90 deg of slip), got {v}"
            )
        for k in ("mf_Ex", "mf_Ey"):
            v = getattr(self, k)
            require(math.isfinite(v) and v <= 1.0, key(k), f"expected a curvature factor <= 1, got {v}")
        require(self.h > self.R, key("h"), f"expected a CoM height above the wheel radius {self.R} m, got {self.h}")
        if self.damper is not None:
            self.damper.validate(key("damper"))
        # the static wheel must hang below the body and the tyre must stay compressed
        for i, load in enumerate(self.sprung_corner_loads()):
            defl = (load + self.mu[i] * self.g) / self.Kt[i]
            require(
                defl < self.R,
                key("Kt"),
                f"expected a static tyre deflection below R = {self.R} m at corner {i + 1}, got {defl:.3f} m",
            )
        # the fixed floor must carry the car at rest; dynamic peaks above the static loads raise the
        # floor with the load (v_reg_per_newton), so a heavy (loaded) corner is no reason to refuse
        vmin = v_reg_min(self, DEFAULT_DT, load_factor=1.0)
        require(
            math.isfinite(self.v_reg) and self.v_reg >= vmin,
            key("v_reg"),
            f"expected >= {vmin:.2f} m/s (RK4 stable at {DEFAULT_DT * 1e3:g} ms at the static tyre loads; above them "
            f"the floor rises with the load), got {self.v_reg}",
        )
        vmin_lat = v_reg_lat_min(self, DEFAULT_DT)
        require(
            math.isfinite(self.v_reg_lat) and self.v_reg_lat >= vmin_lat,
            key("v_reg_lat"),
            f"expected >= {vmin_lat:.2f} m/s (RK4 stable at {DEFAULT_DT * 1e3:g} ms up to {STABLE_LOAD_FACTOR}x "
            f"static tyre load), got {self.v_reg_lat}",
        )

    # ---- derived quantities --------------------------------------------------------------
    @property
    def wheelbase(self) -> float:
        return self.a + self.b

    @property
    def corner_xy(self) -> tuple[tuple[float, float], ...]:
        """Corner positions (x_i, y_i) in the body frame, FL FR RL RR."""
        return ((self.a, self.c), (self.a, -self.d), (-self.b, self.c), (-self.b, -self.d))

    def sprung_corner_loads(self) -> tuple[float, float, float, float]:
        """Static spring forces with the body level: m g (b/L)(d/(c+d)) at FL etc. (force and moment balance)."""
        L, W, w = self.a + self.b, self.c + self.d, self.m * self.g
        return (
            w * (self.b / L) * (self.d / W),
            w * (self.b / L) * (self.c / W),
            w * (self.a / L) * (self.d / W),
            w * (self.a / L) * (self.c / W),
        )

    def static_tyre_loads(self) -> tuple[float, ...]:
        """Static tyre normal loads: sprung corner load plus the corner's unsprung weight."""
        return tuple(f + mu * self.g for f, mu in zip(self.sprung_corner_loads(), self.mu, strict=True))

    def static_s(self) -> tuple[float, ...]:
        """Static wheel-centre positions along body z (negative = below the body corner point).

        The body is level with its CoM at height h; the wheel centre sits at R minus the
        static tyre deflection above the road, i.e. s_i = R - Fz_i/Kt - h.
        """
        return tuple(self.R - fz / kt - self.h for fz, kt in zip(self.static_tyre_loads(), self.Kt, strict=True))

    def s_free(self) -> tuple[float, ...]:
        """Free spring positions: Ks_i (s_i - s_free_i) equals the static sprung corner load."""
        return tuple(s - f / k for s, f, k in zip(self.static_s(), self.sprung_corner_loads(), self.Ks, strict=True))

    @property
    def total_mass(self) -> float:
        """Sprung plus the four unsprung masses, kg."""
        return self.m + sum(self.mu)

    def to_array(self) -> np.ndarray:
        """The float64 parameter array of the compiled plant (layout: the ``P_*`` constants); read-only, cached."""
        return _array_of(self)


@functools.lru_cache(maxsize=64)
def _array_of(p: VehicleParams) -> np.ndarray:
    arr = np.zeros(N_PARAMS, dtype=np.float64)
    arr[[P_M, P_IXX, P_IYY, P_IZZ]] = p.m, p.Ixx, p.Iyy, p.Izz
    arr[[P_A, P_B, P_C, P_D, P_H]] = p.a, p.b, p.c, p.d, p.h
    arr[P_KS : P_KS + 4] = p.Ks
    arr[P_BS : P_BS + 4] = p.Bs
    arr[P_MU : P_MU + 4] = p.mu
    arr[P_KT : P_KT + 4] = p.Kt
    arr[[P_R, P_IW]] = p.R, p.Iw
    arr[[P_CX, P_RHO, P_AREA, P_G]] = p.Cx, p.rho, p.A, p.g
    arr[[P_MF_BX, P_MF_CX, P_MF_DX, P_MF_EX]] = p.mf_Bx, p.mf_Cx, p.mf_Dx, p.mf_Ex
    arr[[P_MF_BY, P_MF_CY, P_MF_DY, P_MF_EY]] = p.mf_By, p.mf_Cy, p.mf_Dy, p.mf_Ey
    arr[[P_MU_ROAD, P_V_REG, P_V_REG_LAT]] = p.mu_road, p.v_reg, p.v_reg_lat
    arr[P_SFREE : P_SFREE + 4] = p.s_free()
    xy = p.corner_xy
    arr[P_XC : P_XC + 4] = [q[0] for q in xy]
    arr[P_YC : P_YC + 4] = [q[1] for q in xy]
    arr[P_MTOT] = p.total_mass
    arr[P_CBRAKE] = brake_rate(p)
    arr[P_VREG_N] = v_reg_per_newton(p)
    d = p.damper
    if d is not None:
        arr[P_DNL] = 1.0
        arr[P_DC : P_DC + 4] = d.compression
        arr[P_DR : P_DR + 4] = d.rebound
        arr[P_DHC : P_DHC + 4] = d.compression_high
        arr[P_DHR : P_DHR + 4] = d.rebound_high
        arr[P_DKC : P_DKC + 4] = d.knee_compression_mps
        arr[P_DKR : P_DKR + 4] = d.knee_rebound_mps
        arr[P_DTEMP : P_DTEMP + 4] = d.temperature_factor()
    arr.flags.writeable = False
    return arr


#: Share of RK4's real-axis limit given to the brakes' viscous regularisation at standstill (brake_rate()).
BRAKE_RATE_SHARE = 0.05


def brake_rate(p: VehicleParams, dt: float = DEFAULT_DT) -> float:
    """Viscous rate of a brake near standstill, N m s/rad.

    A brake torque opposes the wheel spin, T = -B tanh(C_b om / B) for a demand B > 0: the
    full demand while the wheel turns, fading to a viscous C_b om as the wheel stops, so a
    brake never turns a wheel backwards and a stopped wheel stays stopped. On the wheel
    spin mode the viscous part adds C_b/Iw to the eigenvalue; it takes ``BRAKE_RATE_SHARE``
    of RK4's stability limit, and :func:`v_reg_min` leaves it that room.
    """
    return BRAKE_RATE_SHARE * RK4_REAL_LIMIT * p.Iw / dt


def v_reg_min(p: VehicleParams, dt: float = DEFAULT_DT, load_factor: float = STABLE_LOAD_FACTOR) -> float:
    """Smallest longitudinal slip floor for which RK4 at step ``dt`` is stable.

    Below the floor the slip ratio is kappa = (R om - Vx)/v_reg, so near zero slip the tyre
    is a viscous damper of rate C_kappa/v_reg on the slip velocity, with C_kappa = B C D Fz
    the slip stiffness (the slope of the Magic Formula at zero). The slip velocity
    sigma = R om - Vx then obeys sigma' = -(R^2/Iw) F - (sum F)/m_eff, an eigenvalue of
    lambda = (R^2 C_kappa/Iw + sum_j C_kappa_j/m_eff)/v_reg: the wheel spin term dominates.
    A brake at standstill adds its viscous rate C_b/Iw (:func:`brake_rate`). RK4 is stable
    while lambda dt <= 2.785 (the real eigenvalue), so
    v_reg >= dt (R^2 C_kappa,max/Iw + sum C_kappa/m_eff)/(2.785 - C_b dt/Iw), with the
    heaviest corner at ``load_factor`` times its static load and m_eff the body mass seen
    at hub height.
    """
    loads = p.static_tyre_loads()
    c_unit = p.mf_Bx * p.mf_Cx * p.mf_Dx * p.mu_road  # slip stiffness per newton of load
    m_inv = 1.0 / p.m + (p.h - p.R) ** 2 / p.Iyy  # body seen at hub height (translation + pitch)
    lam_v = (p.R**2 / p.Iw) * c_unit * load_factor * max(loads) + m_inv * c_unit * (
        sum(loads) + (load_factor - 1.0) * max(loads)
    )
    return lam_v * dt / (RK4_REAL_LIMIT - brake_rate(p) * dt / p.Iw)


def v_reg_per_newton(p: VehicleParams, dt: float = DEFAULT_DT) -> float:
    """The longitudinal slip floor per newton of tyre load, q: the plant's floor is max(v_reg, q Fz).

    Below the floor the tyre is a viscous slip damper of rate C_kappa/v_floor, and
    C_kappa = B C D Fz grows with the load: a fixed floor that is stable for the loads of
    one car is unstable for a heavier corner of the same car with a boot load. Physically,
    the low-speed tyre is its carcass: the force builds over the relaxation length
    sigma = C_kappa/k_x, which grows with the load while the carcass stiffness k_x hardly
    does. A floor proportional to the load, v_floor = q Fz, keeps the damper rate below it
    at c_unit/q whatever the load, as the carcass does, and keeps RK4 stable at any load.
    q is the bound of :func:`v_reg_min` per newton of the heaviest design load, so with a
    floor v_reg that passes that check, the load term only takes over for tyre loads above
    ``STABLE_LOAD_FACTOR`` times the static ones (the shipped vehicles' runs never reach it).
    """
    return v_reg_min(p, dt) / (STABLE_LOAD_FACTOR * max(p.static_tyre_loads()))


def v_reg_lat_min(p: VehicleParams, dt: float = DEFAULT_DT, load_factor: float = STABLE_LOAD_FACTOR) -> float:
    """Smallest slip-angle floor for which RK4 at step ``dt`` is stable.

    Below the floor alpha = -atan(Vy/v_reg_lat), so each tyre is a lateral damper of rate
    C_alpha/v_reg_lat (C_alpha = B C D Fz) at the ground point, which moves with the body
    (translation, roll about the CoM at lever h, yaw at lever x_i). The largest eigenvalue is
    bounded by sum_i C_alpha_i (1/m + h^2/Ixx + x_i^2/Izz)/v_reg_lat; RK4 needs it <= 2.785/dt.
    """
    loads = list(p.static_tyre_loads())
    k = loads.index(max(loads))
    loads[k] *= load_factor
    c_unit = p.mf_By * p.mf_Cy * p.mf_Dy * p.mu_road
    lam_v = 0.0
    for (x, _), fz in zip(p.corner_xy, loads, strict=True):
        lam_v += c_unit * fz * (1.0 / p.m + p.h**2 / p.Ixx + x**2 / p.Izz)
    return lam_v * dt / RK4_REAL_LIMIT


@dataclass(frozen=True)
class Payload:
    """A rigid load carried by the sprung body (a passenger, luggage, a test mass).

    ``x_m, y_m, z_m``: position of the payload's own CoM in the *unloaded* body frame (origin
    at the unloaded sprung-mass CoM, ISO 8855: x forward, y left, z up), m. ``Ixx, Iyy,
    Izz``: its own inertias about its CoM, kg m^2 (0: a point mass). Products of inertia
    are not modelled.
    """

    mass_kg: float
    x_m: float
    y_m: float
    z_m: float
    Ixx: float = 0.0
    Iyy: float = 0.0
    Izz: float = 0.0

    def validate(self, where: str) -> None:
        key = (lambda k: f"{where}.{k}") if where else (lambda k: k)
        require(
            math.isfinite(self.mass_kg) and 0.0 <= self.mass_kg <= 5000.0,
            key("mass_kg"),
            f"expected a mass of 0..5000 kg, got {self.mass_kg}",
        )
        for k, lim in (("x_m", 5.0), ("y_m", 2.0), ("z_m", 2.0)):
            v = getattr(self, k)
            require(
                math.isfinite(v) and abs(v) <= lim,
                key(k),
                f"expected a position within +-{lim:g} m of the unloaded CoM, got {v}",
            )
        for k in ("Ixx", "Iyy", "Izz"):
            v = getattr(self, k)
            require(math.isfinite(v) and v >= 0.0, key(k), f"expected a finite inertia >= 0, got {v}")


def with_payload(vehicle: VehicleParams, payloads: Sequence[Payload]) -> VehicleParams:
    """The vehicle carrying ``payloads``: one sprung body with the loaded mass, CoM and inertias.

    Total sprung mass M = m + sum m_p; CoM r_c = sum m_p r_p / M in the unloaded body frame
    (the unloaded body's own CoM is its origin). The corners stay on the body, so
    a' = a - x_c, b' = b + x_c, c' = c - y_c, d' = d + y_c, and the CoM height is
    h' = h + z_c. Inertias about the loaded CoM by the parallel-axis theorem, e.g.
    Ixx' = Ixx + m (y_c^2 + z_c^2) + sum [Ixx_p + m_p ((y_p - y_c)^2 + (z_p - z_c)^2)];
    products of inertia are ignored (the plant's inertia tensor is diagonal).

    The slip floors ``v_reg``, ``v_reg_lat`` are kept: the plant raises the longitudinal floor
    of a tyre with its load (:func:`v_reg_per_newton`), so a heavy corner stays stable.

    Raises ConfigError (key ``payload``) if the loaded vehicle is not physical (its CoM
    outside the wheels, below the wheel centres, a static tyre deflection beyond R).
    """
    items = tuple(payloads)
    if not items or sum(q.mass_kg for q in items) == 0.0:
        return vehicle
    for i, q in enumerate(items):
        q.validate(f"payload[{i}]")
    m0 = vehicle.m
    mass = m0 + sum(q.mass_kg for q in items)
    xc = sum(q.mass_kg * q.x_m for q in items) / mass
    yc = sum(q.mass_kg * q.y_m for q in items) / mass
    zc = sum(q.mass_kg * q.z_m for q in items) / mass
    ixx = vehicle.Ixx + m0 * (yc**2 + zc**2)
    iyy = vehicle.Iyy + m0 * (xc**2 + zc**2)
    izz = vehicle.Izz + m0 * (xc**2 + yc**2)
    for q in items:
        dx, dy, dz = q.x_m - xc, q.y_m - yc, q.z_m - zc
        ixx += q.Ixx + q.mass_kg * (dy**2 + dz**2)
        iyy += q.Iyy + q.mass_kg * (dx**2 + dz**2)
        izz += q.Izz + q.mass_kg * (dx**2 + dy**2)
    kg = sum(q.mass_kg for q in items)
    loaded = dataclasses.replace(
        vehicle,
        m=mass,
        Ixx=ixx,
        Iyy=iyy,
        Izz=izz,
        a=vehicle.a - xc,
        b=vehicle.b + xc,
        c=vehicle.c - yc,
        d=vehicle.d + yc,
        h=vehicle.h + zc,
        description=(vehicle.description + "; " if vehicle.description else "") + f"payload {kg:g} kg",
    )
    require(
        loaded.a > 0.0 and loaded.b > 0.0 and loaded.c > 0.0 and loaded.d > 0.0,
        "payload",
        f"expected the loaded CoM between the wheels, got a {loaded.a:.3f} b {loaded.b:.3f} c {loaded.c:.3f} "
        f"d {loaded.d:.3f} m",
    )
    require(
        loaded.h > loaded.R,
        "payload",
        f"expected the loaded CoM above the wheel centres (R = {loaded.R} m), got h = {loaded.h:.3f} m",
    )
    loaded.validate("payload")
    return loaded


def vehicle_path(name_or_path: str | Path) -> Path:
    """Resolve a shipped vehicle name (``default``, ``bmw320i``) or a path to its TOML file."""
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or "\\" in text:
        return Path(text)
    return VEHICLES_DIR / f"{text}.toml"


def load_vehicle(name_or_path: str | Path = "default") -> VehicleParams:
    """Load and validate a vehicle: a shipped name (``default``, ``bmw320i``) or a TOML path.

    A missing name lists the shipped vehicles; every other problem is a ConfigError naming
    the file and the key.
    """
    path = vehicle_path(name_or_path)
    if not path.exists() and path.parent == VEHICLES_DIR:
        shipped = ", ".join(sorted(q.stem for q in VEHICLES_DIR.glob("*.toml")))
        require(False, str(path), f"no such vehicle {str(name_or_path)!r} (expected one of: {shipped}, or a path)")
    return load_file(VehicleParams, path)
