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
"""

from __future__ import annotations

import functools
import math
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
P_MU, P_KT, P_R, P_IW = 17, 18, 19, 20
P_CX, P_RHO, P_AREA, P_G = 21, 22, 23, 24
P_MF_BX, P_MF_CX, P_MF_DX, P_MF_EX = 25, 26, 27, 28
P_MF_BY, P_MF_CY, P_MF_DY, P_MF_EY = 29, 30, 31, 32
P_MU_ROAD, P_V_REG, P_V_REG_LAT = 33, 34, 35
P_SFREE = 36  # 36..39 free spring position s_free_i (derived)
P_XC = 40  # 40..43 corner x_i (derived)
P_YC = 44  # 44..47 corner y_i (derived)
N_PARAMS = 48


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
    mu: float  # unsprung mass per corner, kg
    Kt: float  # tyre vertical stiffness, N/m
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
    name: str = ""
    description: str = ""

    def validate(self, where: str) -> None:
        """Range and relation checks (called by ``from_table``); messages say expected/got."""
        key = (lambda k: f"{where}.{k}") if where else (lambda k: k)
        for k in ("m", "Ixx", "Iyy", "Izz", "a", "b", "c", "d", "h", "mu", "Kt", "R", "Iw", "g", "mu_road"):
            v = getattr(self, k)
            require(math.isfinite(v) and v > 0.0, key(k), f"expected a finite value > 0, got {v}")
        for k in ("Cx", "rho", "A"):
            v = getattr(self, k)
            require(math.isfinite(v) and v >= 0.0, key(k), f"expected a finite value >= 0, got {v}")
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
        # the static wheel must hang below the body and the tyre must stay compressed
        for i, load in enumerate(self.sprung_corner_loads()):
            defl = (load + self.mu * self.g) / self.Kt
            require(
                defl < self.R,
                key("Kt"),
                f"expected a static tyre deflection below R = {self.R} m at corner {i + 1}, got {defl:.3f} m",
            )
        vmin = v_reg_min(self, DEFAULT_DT)
        require(
            math.isfinite(self.v_reg) and self.v_reg >= vmin,
            key("v_reg"),
            f"expected >= {vmin:.2f} m/s (RK4 stable at {DEFAULT_DT * 1e3:g} ms up to {STABLE_LOAD_FACTOR}x static "
            f"tyre load), got {self.v_reg}",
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
        return tuple(f + self.mu * self.g for f in self.sprung_corner_loads())

    def static_s(self) -> tuple[float, ...]:
        """Static wheel-centre positions along body z (negative = below the body corner point).

        The body is level with its CoM at height h; the wheel centre sits at R minus the
        static tyre deflection above the road, i.e. s_i = R - Fz_i/Kt - h.
        """
        return tuple(self.R - fz / self.Kt - self.h for fz in self.static_tyre_loads())

    def s_free(self) -> tuple[float, ...]:
        """Free spring positions: Ks_i (s_i - s_free_i) equals the static sprung corner load."""
        return tuple(s - f / k for s, f, k in zip(self.static_s(), self.sprung_corner_loads(), self.Ks, strict=True))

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
    arr[[P_MU, P_KT, P_R, P_IW]] = p.mu, p.Kt, p.R, p.Iw
    arr[[P_CX, P_RHO, P_AREA, P_G]] = p.Cx, p.rho, p.A, p.g
    arr[[P_MF_BX, P_MF_CX, P_MF_DX, P_MF_EX]] = p.mf_Bx, p.mf_Cx, p.mf_Dx, p.mf_Ex
    arr[[P_MF_BY, P_MF_CY, P_MF_DY, P_MF_EY]] = p.mf_By, p.mf_Cy, p.mf_Dy, p.mf_Ey
    arr[[P_MU_ROAD, P_V_REG, P_V_REG_LAT]] = p.mu_road, p.v_reg, p.v_reg_lat
    arr[P_SFREE : P_SFREE + 4] = p.s_free()
    xy = p.corner_xy
    arr[P_XC : P_XC + 4] = [q[0] for q in xy]
    arr[P_YC : P_YC + 4] = [q[1] for q in xy]
    arr.flags.writeable = False
    return arr


def v_reg_min(p: VehicleParams, dt: float = DEFAULT_DT, load_factor: float = STABLE_LOAD_FACTOR) -> float:
    """Smallest longitudinal slip floor for which RK4 at step ``dt`` is stable.

    Below the floor the slip ratio is kappa = (R om - Vx)/v_reg, so near zero slip the tyre
    is a viscous damper of rate C_kappa/v_reg on the slip velocity, with C_kappa = B C D Fz
    the slip stiffness (the slope of the Magic Formula at zero). The slip velocity
    sigma = R om - Vx then obeys sigma' = -(R^2/Iw) F - (sum F)/m_eff, an eigenvalue of
    lambda = (R^2 C_kappa/Iw + sum_j C_kappa_j/m_eff)/v_reg: the wheel spin term dominates.
    RK4 is stable while lambda dt <= 2.785 (the real eigenvalue), so
    v_reg >= dt (R^2 C_kappa,max/Iw + sum C_kappa/m_eff)/2.785, with the heaviest corner at
    ``load_factor`` times its static load and m_eff the body mass seen at hub height.
    """
    loads = p.static_tyre_loads()
    c_unit = p.mf_Bx * p.mf_Cx * p.mf_Dx * p.mu_road  # slip stiffness per newton of load
    m_inv = 1.0 / p.m + (p.h - p.R) ** 2 / p.Iyy  # body seen at hub height (translation + pitch)
    lam_v = (p.R**2 / p.Iw) * c_unit * load_factor * max(loads) + m_inv * c_unit * (
        sum(loads) + (load_factor - 1.0) * max(loads)
    )
    return lam_v * dt / RK4_REAL_LIMIT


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
