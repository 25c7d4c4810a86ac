"""The 14-DoF vehicle: sprung body (6 DoF), four unsprung struts (4) and four wheel spins (4).

Convention (ISO 8855; every sign below is derived in it): body frame at the sprung-mass
CoM, x forward, y left, z up; Z-Y-X Euler angles, body -> world R = Rz(psi) Ry(theta)
Rx(phi). Corners 1 FL (+a, +c), 2 FR (+a, -d), 3 RL (-b, +c), 4 RR (-b, -d). s_i is the
wheel centre along body z from the corner point, sd_i > 0 is compression; spring and
damper forces are positive in compression and push the body up. The tyre and strut
forces reach the body so that the diagnoser's reduced body equations hold exactly. The
model, the tyres, the low-speed regularisation and the force transmission:
``docs/method.md#the-plant``.

API
---
``f(t, x, u, params)`` (python-control style), ``initial_state(params)``,
``outputs(x, u, params)`` (exact signals named as the DBC, single state or (N, 24)),
``integrate(x0, t0, dt, n_steps, u_table, params_array)`` (compiled fixed-step RK4) and
``rk4_step`` (the plain Python reference).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ecu_fdi.contract.names import CHANNELS, CORNERS
from plant_sim.params import (
    N_PARAMS,
    P_AREA,
    P_BS,
    P_CX,
    P_G,
    P_H,
    P_IW,
    P_IXX,
    P_IYY,
    P_IZZ,
    P_KS,
    P_KT,
    P_M,
    P_MF_BX,
    P_MF_BY,
    P_MF_CX,
    P_MF_CY,
    P_MF_DX,
    P_MF_DY,
    P_MF_EX,
    P_MF_EY,
    P_MU,
    P_MU_ROAD,
    P_R,
    P_RHO,
    P_SFREE,
    P_V_REG,
    P_V_REG_LAT,
    P_XC,
    P_YC,
    VehicleParams,
)

# ---- states -------------------------------------------------------------------------
STATE_NAMES: tuple[str, ...] = (
    "X", "Y", "Z",  # world CoM position, m (Z up)
    "phi", "theta", "psi",  # Z-Y-X Euler angles, rad
    "vx", "vy", "vz",  # body-frame CoM velocity, m/s
    "wx", "wy", "wz",  # body rates, rad/s
    "s_1", "s_2", "s_3", "s_4",  # wheel centre along body z below the corner point, m
    "sd_1", "sd_2", "sd_3", "sd_4",  # its rate (compression speed), m/s
    "om_1", "om_2", "om_3", "om_4",  # wheel spin, rad/s, forward rolling positive
)  # fmt: skip
N_STATES = len(STATE_NAMES)
STATE_INDEX = {name: i for i, name in enumerate(STATE_NAMES)}
IX, IY, IZ = 0, 1, 2
IPHI, ITHETA, IPSI = 3, 4, 5
IVX, IVY, IVZ = 6, 7, 8
IWX, IWY, IWZ = 9, 10, 11
IS = 12  # 12..15 s_i
ISD = 16  # 16..19 sd_i
IOM = 20  # 20..23 om_i

# ---- inputs -------------------------------------------------------------------------
INPUT_NAMES: tuple[str, ...] = (
    "T_1", "T_2", "T_3", "T_4",  # motor torque per wheel, N m
    "delta",  # front road-wheel steer angle, rad (left positive)
    "zr_1", "zr_2", "zr_3", "zr_4",  # road height under each wheel, m
    "ks_change_1", "ks_change_2", "ks_change_3", "ks_change_4",  # relative spring change (0 nominal)
    "bs_change_1", "bs_change_2", "bs_change_3", "bs_change_4",  # relative damper change (0 nominal)
)  # fmt: skip
N_INPUTS = len(INPUT_NAMES)
INPUT_INDEX = {name: i for i, name in enumerate(INPUT_NAMES)}
IU_T = 0  # 0..3
IU_DELTA = 4
IU_ZR = 5  # 5..8
IU_KS = 9  # 9..12
IU_BS = 13  # 13..16

# ---- auxiliary values filled by the right-hand side (per corner blocks of 4) -----------
A_FS, A_FD, A_FZ, A_FLONG, A_FLAT = 0, 4, 8, 12, 16
A_GB = 20  # 20..22 body-frame gravity g_b (per unit mass)
A_FAERO = 23
N_AUX = 24

DEFAULT_DT = 1.0e-3


# =========================================================================================
# compiled core
# =========================================================================================
@njit(cache=True, nogil=True)
def _mf(s, B, C, E, D):
    """Magic Formula D sin(C atan(B s - E (B s - atan(B s))))."""
    bs = B * s
    return D * math.sin(C * math.atan(bs - E * (bs - math.atan(bs))))


@njit(cache=True, nogil=True)
def _rhs(x, u, p, xd, aux):
    """xd = f(x, u) for one state; aux receives the corner forces (layout A_*)."""
    m = p[P_M]
    Ixx = p[P_IXX]
    Iyy = p[P_IYY]
    Izz = p[P_IZZ]
    h = p[P_H]
    mu = p[P_MU]
    Kt = p[P_KT]
    Rw = p[P_R]
    Iw = p[P_IW]
    g = p[P_G]
    v_reg = p[P_V_REG]
    v_reg_lat = p[P_V_REG_LAT]
    hub = h - Rw  # depth of the hub-height point below the CoM

    phi = x[IPHI]
    th = x[ITHETA]
    psi = x[IPSI]
    vx = x[IVX]
    vy = x[IVY]
    vz = x[IVZ]
    wx = x[IWX]
    wy = x[IWY]
    wz = x[IWZ]
    sphi = math.sin(phi)
    cphi = math.cos(phi)
    sth = math.sin(th)
    cth = math.cos(th)
    spsi = math.sin(psi)
    cpsi = math.cos(psi)

    # R = Rz(psi) Ry(theta) Rx(phi), body -> world; its last row is world-up seen in the body frame
    R00 = cpsi * cth
    R01 = cpsi * sth * sphi - spsi * cphi
    R02 = cpsi * sth * cphi + spsi * sphi
    R10 = spsi * cth
    R11 = spsi * sth * sphi + cpsi * cphi
    R12 = spsi * sth * cphi - cpsi * sphi
    R20 = -sth
    R21 = cth * sphi
    R22 = cth * cphi

    # world position: X' = R v
    xd[IX] = R00 * vx + R01 * vy + R02 * vz
    xd[IY] = R10 * vx + R11 * vy + R12 * vz
    xd[IZ] = R20 * vx + R21 * vy + R22 * vz
    # Z-Y-X Euler-angle kinematics
    q = wy * sphi + wz * cphi
    xd[IPHI] = wx + q * sth / cth
    xd[ITHETA] = wy * cphi - wz * sphi
    xd[IPSI] = q / cth

    # body-frame gravity g_b = R^T [0, 0, -g]
    gbx = -g * R20
    gby = -g * R21
    gbz = -g * R22

    delta = u[IU_DELTA]
    cdl = math.cos(delta)
    sdl = math.sin(delta)
    Zw = x[IZ]

    FX = 0.0
    FY = 0.0
    FZ = 0.0
    TX = 0.0
    TY = 0.0
    TZ = 0.0
    for i in range(4):
        xi = p[P_XC + i]
        yi = p[P_YC + i]
        s = x[IS + i]
        sd = x[ISD + i]
        om = x[IOM + i]
        T = u[IU_T + i]
        # suspension: spring (compression positive) and damper in parallel along body z
        Fs = p[P_KS + i] * (1.0 + u[IU_KS + i]) * (s - p[P_SFREE + i])
        Fd = p[P_BS + i] * (1.0 + u[IU_BS + i]) * sd
        Fsus = Fs + Fd
        # tyre normal load from the world height of the wheel centre (zero at lift-off)
        zwheel = Zw + R20 * xi + R21 * yi + R22 * s
        pen = u[IU_ZR + i] + Rw - zwheel
        Fz = Kt * pen if pen > 0.0 else 0.0
        # velocities of the application points: body-x at hub height, body-y at the ground
        Vx = vx - wy * hub - wz * yi
        Vy = vy + wz * xi + wx * h
        if i < 2:
            c_ = cdl
            s_ = sdl
        else:
            c_ = 1.0
            s_ = 0.0
        Vxw = c_ * Vx + s_ * Vy  # wheel heading frame
        Vyw = -s_ * Vx + c_ * Vy
        Rom = Rw * om
        den = max(abs(Rom), abs(Vxw), v_reg)
        kappa = (Rom - Vxw) / den  # regularised slip ratio
        alpha = -math.atan2(Vyw, max(abs(Vxw), v_reg_lat))  # regularised slip angle
        Dx = p[P_MF_DX] * p[P_MU_ROAD] * Fz
        Dy = p[P_MF_DY] * p[P_MU_ROAD] * Fz
        Flong = _mf(kappa, p[P_MF_BX], p[P_MF_CX], p[P_MF_EX], Dx)
        Flat = _mf(alpha, p[P_MF_BY], p[P_MF_CY], p[P_MF_EY], Dy)
        if Fz > 0.0:
            # friction ellipse: clip the resultant onto (Fx/Dx)^2 + (Fy/Dy)^2 = 1
            lam2 = (Flong / Dx) ** 2 + (Flat / Dy) ** 2
            if lam2 > 1.0:
                sc = 1.0 / math.sqrt(lam2)
                Flong *= sc
                Flat *= sc
        # horizontal force passed to the body: tyre force in body axes + x-y parts of (Fz - mu g) e_Z
        Fn = Fz - mu * g
        Fxi = c_ * Flong - s_ * Flat + Fn * R20
        Fyi = s_ * Flong + c_ * Flat + Fn * R21
        FX += Fxi
        FY += Fyi
        FZ += Fsus
        TX += yi * Fsus + h * Fyi  # (x_i, y_i, 0) x Fsus e_z + (x_i, y_i, -h) x Fyi e_y
        TY += -xi * Fsus - hub * Fxi - T  # ... + (x_i, y_i, -(h-R)) x Fxi e_x, motor reaction
        TZ += xi * Fyi - yi * Fxi
        # wheel spin: Iw om' = T - R Flong
        xd[IOM + i] = (T - Rw * Flong) / Iw
        # corner forces, reused by the strut equations below and by outputs()
        aux[A_FS + i] = Fs
        aux[A_FD + i] = Fd
        aux[A_FZ + i] = Fz
        aux[A_FLONG + i] = Flong
        aux[A_FLAT + i] = Flat

    Faero = -0.5 * p[P_RHO] * p[P_CX] * p[P_AREA] * vx * abs(vx)
    # Newton in the rotating body frame: m (v' + w x v) = F
    vxd = (FX + Faero) / m + gbx - (wy * vz - wz * vy)
    vyd = FY / m + gby - (wz * vx - wx * vz)
    vzd = FZ / m + gbz - (wx * vy - wy * vx)
    # Euler: I w' + w x (I w) = T
    wxd = (TX - (Izz - Iyy) * wy * wz) / Ixx
    wyd = (TY - (Ixx - Izz) * wz * wx) / Iyy
    wzd = (TZ - (Iyy - Ixx) * wx * wy) / Izz
    xd[IVX] = vxd
    xd[IVY] = vyd
    xd[IVZ] = vzd
    xd[IWX] = wxd
    xd[IWY] = wyd
    xd[IWZ] = wzd

    aOz = vzd + wx * vy - wy * vx  # CoM absolute acceleration, body z
    w2 = wx * wx + wy * wy + wz * wz
    for i in range(4):
        xi = p[P_XC + i]
        yi = p[P_YC + i]
        s = x[IS + i]
        xd[IS + i] = x[ISD + i]
        # strut: mu A_z = (Fz - mu g) e_Z.e_z - (Fs + Fd), A_z = aOz + (w' x p)_z + (w x (w x p))_z + sd'
        Fnet = (aux[A_FZ + i] - mu * g) * R22 - (aux[A_FS + i] + aux[A_FD + i])
        ang = wxd * yi - wyd * xi
        cen = wz * (wx * xi + wy * yi + wz * s) - s * w2
        xd[ISD + i] = Fnet / mu - aOz - ang - cen

    aux[A_GB] = gbx
    aux[A_GB + 1] = gby
    aux[A_GB + 2] = gbz
    aux[A_FAERO] = Faero


@njit(cache=True, nogil=True)
def integrate(x0, t0, dt, n_steps, u_table, params_array):
    """Fixed-step RK4 from (t0, x0) over ``n_steps`` steps of ``dt``.

    ``u_table`` (2 n_steps + 1, N_INPUTS) holds the inputs at t0, t0 + dt/2, t0 + dt, ...
    (row 2k at the start of step k, 2k+1 its midpoint, 2k+2 its end). Returns
    (x_end, traj) with traj[k] the state after step k. The model is time-invariant, so t0
    only documents where the table starts. Pass float64 C-contiguous arrays and
    ``params_array`` as returned by ``VehicleParams.to_array()`` (read-only): each new
    combination of array flags compiles another specialisation.
    """
    if x0.shape[0] != N_STATES:
        raise ValueError("integrate: x0 must have 24 states")
    if u_table.shape[0] < 2 * n_steps + 1 or u_table.shape[1] != N_INPUTS:
        raise ValueError("integrate: u_table must have shape (2 n_steps + 1, 17)")
    if params_array.shape[0] != N_PARAMS:
        raise ValueError("integrate: params_array has the wrong length (use VehicleParams.to_array())")
    n = x0.shape[0]
    x = x0.copy()
    traj = np.empty((n_steps, n))
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    xt = np.empty(n)
    aux = np.empty(N_AUX)
    h2 = 0.5 * dt
    h6 = dt / 6.0
    for k in range(n_steps):
        u0 = u_table[2 * k]
        uh = u_table[2 * k + 1]
        u1 = u_table[2 * k + 2]
        _rhs(x, u0, params_array, k1, aux)
        for j in range(n):
            xt[j] = x[j] + h2 * k1[j]
        _rhs(xt, uh, params_array, k2, aux)
        for j in range(n):
            xt[j] = x[j] + h2 * k2[j]
        _rhs(xt, uh, params_array, k3, aux)
        for j in range(n):
            xt[j] = x[j] + dt * k3[j]
        _rhs(xt, u1, params_array, k4, aux)
        for j in range(n):
            x[j] += h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            traj[k, j] = x[j]
    return x, traj


@njit(cache=True, nogil=True)
def _batch(X, U, p, XD, AUX):
    """Right-hand side and auxiliaries for every row of a trajectory."""
    for k in range(X.shape[0]):
        _rhs(X[k], U[k], p, XD[k], AUX[k])


# =========================================================================================
# Python API
# =========================================================================================
def _params_array(params: VehicleParams | np.ndarray) -> np.ndarray:
    if isinstance(params, VehicleParams):
        return params.to_array()
    return np.ascontiguousarray(params, dtype=np.float64)


def f(t: float, x: np.ndarray, u: np.ndarray, params: VehicleParams | np.ndarray) -> np.ndarray:
    """State derivative xdot = f(t, x, u) (python-control style; the model is time-invariant)."""
    xd = np.empty(N_STATES)
    aux = np.empty(N_AUX)
    _rhs(
        np.ascontiguousarray(x, dtype=np.float64),
        np.ascontiguousarray(u, dtype=np.float64),
        _params_array(params),
        xd,
        aux,
    )
    return xd


def rk4_step(fun, t: float, x: np.ndarray, dt: float, u0, uh, u1, params) -> np.ndarray:
    """One classical RK4 step of ``fun(t, x, u, params)`` with inputs at t, t + dt/2, t + dt."""
    k1 = fun(t, x, u0, params)
    k2 = fun(t + 0.5 * dt, x + 0.5 * dt * k1, uh, params)
    k3 = fun(t + 0.5 * dt, x + 0.5 * dt * k2, uh, params)
    k4 = fun(t + dt, x + dt * k3, u1, params)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def initial_state(params: VehicleParams, speed_mps: float = 0.0) -> np.ndarray:
    """Static equilibrium on a flat road (z_road = 0): body level, CoM at height h.

    The springs carry the sprung corner loads (s_i - s_free_i = load_i/Ks_i) and the tyres
    the sprung plus unsprung loads; see ``VehicleParams.static_s`` and ``s_free``.
    ``speed_mps``: already rolling straight ahead at that speed, every wheel at zero slip
    (``om_i = V / R``); the drag's pitch moment and load transfer then settle within a
    few tenths of a second (what a scenario's first seconds are for).
    """
    x0 = np.zeros(N_STATES)
    x0[IZ] = params.h
    x0[IS : IS + 4] = params.static_s()
    if speed_mps:
        x0[IVX] = speed_mps
        x0[IOM : IOM + 4] = speed_mps / params.R
    return x0


def make_input(
    T=(0.0, 0.0, 0.0, 0.0),
    delta: float = 0.0,
    zr=(0.0, 0.0, 0.0, 0.0),
    ks_change=(0.0, 0.0, 0.0, 0.0),
    bs_change=(0.0, 0.0, 0.0, 0.0),
) -> np.ndarray:
    """One input vector in the order of INPUT_NAMES."""
    u = np.zeros(N_INPUTS)
    u[IU_T : IU_T + 4] = T
    u[IU_DELTA] = delta
    u[IU_ZR : IU_ZR + 4] = zr
    u[IU_KS : IU_KS + 4] = ks_change
    u[IU_BS : IU_BS + 4] = bs_change
    return u


#: Names of ``outputs``: the DBC signals first, then the exact extras.
DBC_OUTPUTS: tuple[str, ...] = (*CHANNELS, "SteerAngle")
EXTRA_OUTPUTS: tuple[str, ...] = (
    *(f"SpringForceRate_{c}" for c in CORNERS),  # dFs/dt = Ks_eff sd, N/s
    *(f"CompressionSpeed_{c}" for c in CORNERS),  # sd_i = WheelSpeedZ_i - CornerSpeedZ_i, m/s
    *(f"CornerSpeedZ_{c}" for c in CORNERS),  # Z_i = vz + y_i wx - x_i wy, m/s
    *(f"DamperForce_{c}" for c in CORNERS),  # Bs_eff sd, N
    *(f"TyreLoad_{c}" for c in CORNERS),  # tyre normal load, N
    *(f"TyreForceLong_{c}" for c in CORNERS),  # wheel-frame longitudinal tyre force, N
    *(f"TyreForceLat_{c}" for c in CORNERS),  # wheel-frame lateral tyre force, N
    *(f"WheelSpin_{c}" for c in CORNERS),  # om_i, rad/s
    "BodyYaw",  # psi, rad
    "AeroForceX",  # drag along body x, N
    "BodyAccel",  # (vx', vy', vz'), m/s^2 (time derivative of the body-frame components)
    "BodyAngAccel",  # (wx', wy', wz'), rad/s^2
    "GravityBody",  # g_b = R^T [0, 0, -g], m/s^2
)


def outputs(x: np.ndarray, u: np.ndarray, params: VehicleParams | np.ndarray) -> dict[str, np.ndarray | float]:
    """Exact (noise-free) measured signals and extras, named as the DBC signals.

    ``x`` (24,) with ``u`` (17,) gives floats (3-vectors for BodyAccel, BodyAngAccel,
    GravityBody); ``x`` (N, 24) with ``u`` (N, 17) (or one (17,) input for all rows) gives
    (N,) arrays ((N, 3) for the vectors). WheelSpeedZ_i = vz + wx y_i - wy x_i + sd_i (wheel centre along body z);
    CornerSpeedZ_i = vz + wx y_i - wy x_i; SpringForceRate_i = Ks_i (1 + ks_change_i) sd_i.
    """
    p = _params_array(params)
    X = np.asarray(x, dtype=np.float64)
    U = np.asarray(u, dtype=np.float64)
    single = X.ndim == 1
    X = np.ascontiguousarray(np.atleast_2d(X))
    U = np.atleast_2d(U)
    if U.shape[0] == 1 and X.shape[0] > 1:
        U = np.broadcast_to(U, (X.shape[0], U.shape[1]))  # one input vector for the whole trajectory
    U = np.ascontiguousarray(U)
    if X.shape[1] != N_STATES or U.shape[1] != N_INPUTS or U.shape[0] != X.shape[0]:
        raise ValueError(f"outputs: expected x (N, {N_STATES}) and u (N, {N_INPUTS}), got {X.shape} and {U.shape}")
    n = X.shape[0]
    XD = np.empty((n, N_STATES))
    AUX = np.empty((n, N_AUX))
    _batch(X, U, p, XD, AUX)

    xc = p[P_XC : P_XC + 4]
    yc = p[P_YC : P_YC + 4]
    vz, wx, wy = X[:, IVZ], X[:, IWX], X[:, IWY]
    sd = X[:, ISD : ISD + 4]
    corner = vz[:, None] + wx[:, None] * yc[None, :] - wy[:, None] * xc[None, :]  # Z_i
    ks_eff = p[P_KS : P_KS + 4][None, :] * (1.0 + U[:, IU_KS : IU_KS + 4])
    out: dict[str, np.ndarray] = {}
    for i, c in enumerate(CORNERS):
        out[f"SpringForce_{c}"] = AUX[:, A_FS + i]
    for i, c in enumerate(CORNERS):
        out[f"WheelSpeedZ_{c}"] = corner[:, i] + sd[:, i]
    for name, j in (
        ("BodyVx", IVX),
        ("BodyVy", IVY),
        ("BodyVz", IVZ),
        ("BodyRateX", IWX),
        ("BodyRateY", IWY),
        ("BodyRateZ", IWZ),
    ):
        out[name] = X[:, j]
    out["BodyRoll"] = X[:, IPHI]
    out["BodyPitch"] = X[:, ITHETA]
    for i, c in enumerate(CORNERS):
        out[f"MotorTorque_{c}"] = U[:, IU_T + i]
    out["SteerAngle"] = U[:, IU_DELTA]
    for i, c in enumerate(CORNERS):
        out[f"SpringForceRate_{c}"] = ks_eff[:, i] * sd[:, i]
    for i, c in enumerate(CORNERS):
        out[f"CompressionSpeed_{c}"] = sd[:, i]
    for i, c in enumerate(CORNERS):
        out[f"CornerSpeedZ_{c}"] = corner[:, i]
    for i, c in enumerate(CORNERS):
        out[f"DamperForce_{c}"] = AUX[:, A_FD + i]
    for i, c in enumerate(CORNERS):
        out[f"TyreLoad_{c}"] = AUX[:, A_FZ + i]
    for i, c in enumerate(CORNERS):
        out[f"TyreForceLong_{c}"] = AUX[:, A_FLONG + i]
    for i, c in enumerate(CORNERS):
        out[f"TyreForceLat_{c}"] = AUX[:, A_FLAT + i]
    for i, c in enumerate(CORNERS):
        out[f"WheelSpin_{c}"] = X[:, IOM + i]
    out["BodyYaw"] = X[:, IPSI]
    out["AeroForceX"] = AUX[:, A_FAERO]
    out["BodyAccel"] = XD[:, IVX : IVX + 3]
    out["BodyAngAccel"] = XD[:, IWX : IWX + 3]
    out["GravityBody"] = AUX[:, A_GB : A_GB + 3]
    if single:
        return {k: (v[0].copy() if v.ndim == 2 else float(v[0])) for k, v in out.items()}
    return {k: np.ascontiguousarray(v) for k, v in out.items()}
