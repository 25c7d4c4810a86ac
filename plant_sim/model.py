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
``outputs(x, u, params)`` (exact signals named as the DBC, single state or (N, N_STATES)),
``integrate(x0, t0, dt, n_steps, u_table, params_array)`` (compiled fixed-step RK4, road
heights from ``u_table``), ``integrate_road(..., road)`` (the same with roads over
travelled distance, see :class:`RoadTracks`) and ``rk4_step`` (the plain Python reference).

Beyond the 14 mechanical degrees of freedom the state holds two bookkeeping states that
feed nothing back into the mechanics: ``s_path``, the CoM's travelled distance along its
heading (s' = cos psi X' + sin psi Y', the body's forward ground speed; roads over
distance are functions of it), and ``e_int``, the integral of the driver model's speed
error. The driver model (inputs ``driver``, ``v_target``, ``a_target``, ``drive_front``;
``docs/plant.md#driver-model``) turns a target speed into wheel torques inside the
right-hand side; the torque each wheel gets is reported as its ``MotorTorque_*`` and
reacts on the body about y exactly like a motor torque.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from ecu_fdi.contract.names import CHANNELS, CORNERS
from plant_sim.params import (
    N_PARAMS,
    P_A,
    P_AREA,
    P_B,
    P_BS,
    P_CBRAKE,
    P_CX,
    P_DC,
    P_DHC,
    P_DHR,
    P_DKC,
    P_DKR,
    P_DNL,
    P_DR,
    P_DTEMP,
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
    P_MTOT,
    P_MU,
    P_MU_ROAD,
    P_R,
    P_RHO,
    P_SFREE,
    P_V_REG,
    P_V_REG_LAT,
    P_VREG_N,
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
    "s_path",  # travelled distance of the CoM along its heading, m (roads over distance)
    "e_int",  # driver model: integral of the speed error v_target - vx, m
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
IPATH = 24
IEINT = 25

# ---- inputs -------------------------------------------------------------------------
INPUT_NAMES: tuple[str, ...] = (
    "T_1", "T_2", "T_3", "T_4",  # motor torque per wheel, N m
    "delta",  # front road-wheel steer angle, rad (left positive)
    "zr_1", "zr_2", "zr_3", "zr_4",  # road height under each wheel, m
    "ks_change_1", "ks_change_2", "ks_change_3", "ks_change_4",  # relative spring change (0 nominal)
    "bs_change_1", "bs_change_2", "bs_change_3", "bs_change_4",  # relative damper change (0 nominal)
    "driver",  # 1: the driver model adds its torques to T_i (0: T_i only)
    "v_target",  # driver model: target speed, m/s
    "a_target",  # driver model: target acceleration (the slope of the speed profile), m/s^2
    "drive_front",  # driver model: share of the drive torque on the front axle (0..1)
)  # fmt: skip
N_INPUTS = len(INPUT_NAMES)
INPUT_INDEX = {name: i for i, name in enumerate(INPUT_NAMES)}
IU_T = 0  # 0..3
IU_DELTA = 4
IU_ZR = 5  # 5..8
IU_KS = 9  # 9..12
IU_BS = 13  # 13..16
IU_DRIVER, IU_VT, IU_AT, IU_DFRONT = 17, 18, 19, 20

# ---- auxiliary values filled by the right-hand side (per corner blocks of 4) -----------
A_FS, A_FD, A_FZ, A_FLONG, A_FLAT = 0, 4, 8, 12, 16
A_GB = 20  # 20..22 body-frame gravity g_b (per unit mass)
A_FAERO = 23
A_T = 24  # 24..27 wheel torque applied (motor + driver model), N m
N_AUX = 28

#: driver model: speed-error gains of the PI loop (per unit of effective mass) and its reset time
DRIVER_KP = 1.0  # 1/s
DRIVER_KI = 0.25  # 1/s^2
DRIVER_RESET_S = 0.5  # s, the integral decays at a standstill target
#: driver model: holding brake demand at a standstill target, as a deceleration, m/s^2
DRIVER_HOLD_MPS2 = 2.0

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
def _damper_shape(v, p, i):
    """g_i(v) of the damper characteristic (params.DamperCurve): piecewise linear, digressive, asymmetric."""
    if v >= 0.0:
        kc = p[P_DKC + i]
        if v <= kc:
            return p[P_DC + i] * v
        return p[P_DC + i] * kc + p[P_DHC + i] * (v - kc)
    kr = p[P_DKR + i]
    if v >= -kr:
        return p[P_DR + i] * v
    return -p[P_DR + i] * kr + p[P_DHR + i] * (v + kr)


@njit(cache=True, nogil=True)
def _rhs(x, u, p, xd, aux):
    """xd = f(x, u) for one state; aux receives the corner forces (layout A_*)."""
    m = p[P_M]
    Ixx = p[P_IXX]
    Iyy = p[P_IYY]
    Izz = p[P_IZZ]
    h = p[P_H]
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

    # travelled distance: the body's forward ground speed (world velocity along the heading)
    xd[IPATH] = cpsi * xd[IX] + spsi * xd[IY]

    # driver model: a target speed becomes wheel torques (zero unless u[IU_DRIVER] is set)
    drv_T0 = 0.0
    drv_T1 = 0.0
    drv_T2 = 0.0
    drv_T3 = 0.0
    xd[IEINT] = 0.0
    if u[IU_DRIVER] > 0.5:
        m_eff = p[P_MTOT] + 4.0 * Iw / (Rw * Rw)
        v_t = u[IU_VT]
        err = v_t - vx
        drag = 0.5 * p[P_RHO] * p[P_CX] * p[P_AREA] * vx * abs(vx)
        F = m_eff * (u[IU_AT] + DRIVER_KP * err + DRIVER_KI * x[IEINT]) + drag
        f_max = p[P_MF_DX] * p[P_MU_ROAD] * g * m_eff
        sat = F > f_max or F < -f_max
        F = min(max(F, -f_max), f_max)
        if v_t <= 0.0:
            # standstill target: never drive, hold the brakes; the integral resets
            F = min(F, -DRIVER_HOLD_MPS2 * m_eff)
            xd[IEINT] = -x[IEINT] / DRIVER_RESET_S
        elif not sat:
            xd[IEINT] = err
        T_tot = F * Rw
        if T_tot >= 0.0:
            fr = u[IU_DFRONT]
            drv_T0 = 0.5 * fr * T_tot
            drv_T1 = drv_T0
            drv_T2 = 0.5 * (1.0 - fr) * T_tot
            drv_T3 = drv_T2
        else:
            # brake balance by the axle loads under the demanded deceleration; a brake opposes
            # the wheel spin and fades to a viscous C_b om as the wheel stops (params.brake_rate)
            L = p[P_A] + p[P_B]
            ff = (p[P_B] + h * (-F / m_eff) / g) / L
            ff = min(max(ff, 0.0), 1.0)
            cb = p[P_CBRAKE]
            B = -0.5 * ff * T_tot
            if B > 0.0:
                drv_T0 = -B * math.tanh(cb * x[IOM] / B)
                drv_T1 = -B * math.tanh(cb * x[IOM + 1] / B)
            B = -0.5 * (1.0 - ff) * T_tot
            if B > 0.0:
                drv_T2 = -B * math.tanh(cb * x[IOM + 2] / B)
                drv_T3 = -B * math.tanh(cb * x[IOM + 3] / B)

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
        mu = p[P_MU + i]
        if i == 0:
            T = u[IU_T] + drv_T0
        elif i == 1:
            T = u[IU_T + 1] + drv_T1
        elif i == 2:
            T = u[IU_T + 2] + drv_T2
        else:
            T = u[IU_T + 3] + drv_T3
        # suspension: spring (compression positive) and damper in parallel along body z
        Fs = p[P_KS + i] * (1.0 + u[IU_KS + i]) * (s - p[P_SFREE + i])
        if p[P_DNL] > 0.5:
            # a real damper: Bs (1 + change) k_T g(sd), the fault and the temperature scale the curve
            Fd = p[P_BS + i] * (1.0 + u[IU_BS + i]) * p[P_DTEMP + i] * _damper_shape(sd, p, i)
        else:
            Fd = p[P_BS + i] * (1.0 + u[IU_BS + i]) * sd
        Fsus = Fs + Fd
        # tyre normal load from the world height of the wheel centre (zero at lift-off)
        zwheel = Zw + R20 * xi + R21 * yi + R22 * s
        pen = u[IU_ZR + i] + Rw - zwheel
        Fz = p[P_KT + i] * pen if pen > 0.0 else 0.0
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
        # regularised slip ratio; the floor rises with the load above the design loads (params.v_reg_per_newton)
        den = max(abs(Rom), abs(Vxw), v_reg, p[P_VREG_N] * Fz)
        kappa = (Rom - Vxw) / den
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
        aux[A_T + i] = T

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
        mu = p[P_MU + i]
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


# ---- roads over travelled distance ----------------------------------------------------
#: nodes of a road track per block; blocks start at multiples of TRACK_BLOCK nodes (track_block)
TRACK_BLOCK = 64


@njit(cache=True, nogil=True)
def track_block(wk, wa, wp, c0, block, h, out_z, out_dz):
    """Heights and slopes of one track at its nodes x_j = j h, j = block * TRACK_BLOCK + 0..TRACK_BLOCK-1.

    The track is z(x) = sum_w a_w cos(k_w x + p_w) - c0 for x >= 0 (c0 = sum a_w cos p_w, so
    z(0) = 0) and flat (0) before its start; z'(x) = -sum a_w k_w sin(k_w x + p_w). The first
    node of the block is the exact sum; the next ones rotate each wave by exp(i k_w h), which
    is exact to rounding (1e-15 relative over a block) and 20x cheaper than the cosines.
    Every node depends only on its block, so a track is the same however it is windowed.
    """
    n_w = wk.shape[0]
    j0 = block * TRACK_BLOCK
    for q in range(TRACK_BLOCK):
        out_z[q] = 0.0
        out_dz[q] = 0.0
    re = np.empty(n_w)
    im = np.empty(n_w)
    cr = np.empty(n_w)
    ci = np.empty(n_w)
    x0 = j0 * h
    for w in range(n_w):
        ph = wk[w] * x0 + wp[w]
        re[w] = math.cos(ph)
        im[w] = math.sin(ph)
        cr[w] = math.cos(wk[w] * h)
        ci[w] = math.sin(wk[w] * h)
    for q in range(TRACK_BLOCK):
        if j0 + q >= 0:
            z = 0.0
            dz = 0.0
            for w in range(n_w):
                z += wa[w] * re[w]
                dz -= wa[w] * wk[w] * im[w]
            out_z[q] = z - c0
            out_dz[q] = dz
        for w in range(n_w):
            r = re[w] * cr[w] - im[w] * ci[w]
            im[w] = re[w] * ci[w] + im[w] * cr[w]
            re[w] = r


@njit(cache=True, nogil=True)
def _track_eval(tr, xq, j_lo, gh, gz, gdz, wk, wa, wp, c0):
    """Height and slope of track ``tr`` at distance ``xq``: cubic Hermite on the node window
    (global nodes j_lo[tr] ..), the exact wave sum outside it, 0 before the track starts."""
    if xq <= 0.0:
        return 0.0, 0.0
    r = xq / gh
    j = int(math.floor(r))
    loc = j - j_lo[tr]
    if loc >= 0 and loc + 1 < gz.shape[1]:
        t = r - j
        t2 = t * t
        t3 = t2 * t
        z0 = gz[tr, loc]
        z1 = gz[tr, loc + 1]
        m0 = gdz[tr, loc] * gh
        m1 = gdz[tr, loc + 1] * gh
        z = (2.0 * t3 - 3.0 * t2 + 1.0) * z0 + (t3 - 2.0 * t2 + t) * m0 + (-2.0 * t3 + 3.0 * t2) * z1 + (t3 - t2) * m1
        dz = (
            (6.0 * t2 - 6.0 * t) * z0
            + (3.0 * t2 - 4.0 * t + 1.0) * m0
            + (6.0 * t - 6.0 * t2) * z1
            + (3.0 * t2 - 2.0 * t) * m1
        ) / gh
        return z, dz
    z = 0.0
    dz = 0.0
    for w in range(wk.shape[1]):
        ph = wk[tr, w] * xq + wp[tr, w]
        z += wa[tr, w] * math.cos(ph)
        dz -= wa[tr, w] * wk[tr, w] * math.sin(ph)
    return z - c0[tr], dz


@njit(cache=True, nogil=True)
def track_eval(path, wheel_track, wheel_offset, j_lo, gh, gz, gdz, wk, wa, wp, c0):
    """Road height and slope (dz/ds) under each wheel for travelled distances ``path`` (N,): two (N, 4) arrays.

    Wheels whose ``wheel_track`` is -1 (time roads) get 0 in both."""
    n = path.shape[0]
    z = np.zeros((n, 4))
    dz = np.zeros((n, 4))
    for k in range(n):
        for i in range(4):
            tr = wheel_track[i]
            if tr >= 0:
                z[k, i], dz[k, i] = _track_eval(tr, path[k] - wheel_offset[i], j_lo, gh, gz, gdz, wk, wa, wp, c0)
    return z, dz


@njit(cache=True, nogil=True)
def _stage_input(u, xs, ut, wheel_track, wheel_offset, j_lo, gh, gz, gdz, wk, wa, wp, c0):
    for j in range(u.shape[0]):
        ut[j] = u[j]
    for i in range(4):
        tr = wheel_track[i]
        if tr >= 0:
            ut[IU_ZR + i] = _track_eval(tr, xs[IPATH] - wheel_offset[i], j_lo, gh, gz, gdz, wk, wa, wp, c0)[0]


@njit(cache=True, nogil=True)
def integrate_road(
    x0, t0, dt, n_steps, u_table, params_array, wheel_track, wheel_offset, j_lo, gh, gz, gdz, wk, wa, wp, c0
):
    """:func:`integrate` with roads over travelled distance (the arrays of :class:`RoadTracks`).

    A wheel i with ``wheel_track[i] = tr >= 0`` ignores its ``zr_i`` column: at every RK4
    stage its road height is track ``tr`` at the stage's s_path - wheel_offset[i].
    """
    if x0.shape[0] != N_STATES:
        raise ValueError("integrate: x0 must have N_STATES states")
    if u_table.shape[0] < 2 * n_steps + 1 or u_table.shape[1] != N_INPUTS:
        raise ValueError("integrate: u_table must have shape (2 n_steps + 1, N_INPUTS)")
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
    ut = np.empty(u_table.shape[1])
    aux = np.empty(N_AUX)
    h2 = 0.5 * dt
    h6 = dt / 6.0
    road = False
    for i in range(4):
        if wheel_track[i] >= 0:
            road = True
    for k in range(n_steps):
        u0 = u_table[2 * k]
        uh = u_table[2 * k + 1]
        u1 = u_table[2 * k + 2]
        if road:
            _stage_input(u0, x, ut, wheel_track, wheel_offset, j_lo, gh, gz, gdz, wk, wa, wp, c0)
            _rhs(x, ut, params_array, k1, aux)
        else:
            _rhs(x, u0, params_array, k1, aux)
        for j in range(n):
            xt[j] = x[j] + h2 * k1[j]
        if road:
            _stage_input(uh, xt, ut, wheel_track, wheel_offset, j_lo, gh, gz, gdz, wk, wa, wp, c0)
            _rhs(xt, ut, params_array, k2, aux)
        else:
            _rhs(xt, uh, params_array, k2, aux)
        for j in range(n):
            xt[j] = x[j] + h2 * k2[j]
        if road:
            _stage_input(uh, xt, ut, wheel_track, wheel_offset, j_lo, gh, gz, gdz, wk, wa, wp, c0)
            _rhs(xt, ut, params_array, k3, aux)
        else:
            _rhs(xt, uh, params_array, k3, aux)
        for j in range(n):
            xt[j] = x[j] + dt * k3[j]
        if road:
            _stage_input(u1, xt, ut, wheel_track, wheel_offset, j_lo, gh, gz, gdz, wk, wa, wp, c0)
            _rhs(xt, ut, params_array, k4, aux)
        else:
            _rhs(xt, u1, params_array, k4, aux)
        for j in range(n):
            x[j] += h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            traj[k, j] = x[j]
    return x, traj


_NO_TRACK = np.full(4, -1, dtype=np.int64)
_ZERO4 = np.zeros(4)
_NO_I = np.zeros(1, dtype=np.int64)
_NO_2D = np.zeros((1, 2))
_NO_1D = np.zeros(1)


@njit(cache=True, nogil=True)
def _integrate_plain(x0, t0, dt, n_steps, u_table, params_array, wt, wo, jl, g2, g1):
    return integrate_road(x0, t0, dt, n_steps, u_table, params_array, wt, wo, jl, 1.0, g2, g2, g2, g2, g2, g1)


def integrate(x0, t0, dt, n_steps, u_table, params_array):
    """Fixed-step RK4 from (t0, x0) over ``n_steps`` steps of ``dt`` (road heights from ``u_table``).

    ``u_table`` (2 n_steps + 1, N_INPUTS) holds the inputs at t0, t0 + dt/2, t0 + dt, ...
    (row 2k at the start of step k, 2k+1 its midpoint, 2k+2 its end). Returns
    (x_end, traj) with traj[k] the state after step k. The model is time-invariant, so t0
    only documents where the table starts. Pass float64 C-contiguous arrays and
    ``params_array`` as returned by ``VehicleParams.to_array()`` (read-only): each new
    combination of array flags compiles another specialisation.
    """
    return _integrate_plain(x0, t0, dt, n_steps, u_table, params_array, _NO_TRACK, _ZERO4, _NO_I, _NO_2D, _NO_1D)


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
    few tenths of a second (what a scenario's first seconds are for). Travelled distance
    and the driver's integral start at 0. Per-corner unsprung masses and tyre stiffnesses
    give per-corner tyre loads and deflections; a loaded vehicle (``params.with_payload``)
    stands level at its loaded CoM height.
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
    v_target: float | None = None,
    a_target: float = 0.0,
    drive_front: float = 1.0,
) -> np.ndarray:
    """One input vector in the order of INPUT_NAMES; ``v_target`` (not None) switches the driver model on."""
    u = np.zeros(N_INPUTS)
    if v_target is not None:
        u[IU_DRIVER] = 1.0
        u[IU_VT] = v_target
        u[IU_AT] = a_target
        u[IU_DFRONT] = drive_front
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
    *(f"DamperForce_{c}" for c in CORNERS),  # Bs_eff sd, or Bs_eff k_T g(sd) with a DamperCurve, N
    *(f"TyreLoad_{c}" for c in CORNERS),  # tyre normal load, N
    *(f"TyreForceLong_{c}" for c in CORNERS),  # wheel-frame longitudinal tyre force, N
    *(f"TyreForceLat_{c}" for c in CORNERS),  # wheel-frame lateral tyre force, N
    *(f"WheelSpin_{c}" for c in CORNERS),  # om_i, rad/s
    "BodyYaw",  # psi, rad
    "AeroForceX",  # drag along body x, N
    "BodyAccel",  # (vx', vy', vz'), m/s^2 (time derivative of the body-frame components)
    "BodyAngAccel",  # (wx', wy', wz'), rad/s^2
    "GravityBody",  # g_b = R^T [0, 0, -g], m/s^2
    "PathLength",  # s_path, travelled distance, m
    "PathSpeed",  # s_path', forward ground speed, m/s
)


#: where each output comes from, in the order of ``outputs``: (name, source, column). Sources:
#: "X" state, "XD" its derivative, "AUX" the RHS auxiliaries, "U" input (columns), "XD3"/"AUX3"
#: 3-vectors from the column on, "corner" Z_i, "wheelz" Z_i + sd_i, "ksrate" Ks_eff_i sd_i.
_OUTPUT_SOURCES: tuple[tuple[str, str, int], ...] = (
    *((f"SpringForce_{c}", "AUX", A_FS + i) for i, c in enumerate(CORNERS)),
    *((f"WheelSpeedZ_{c}", "wheelz", i) for i, c in enumerate(CORNERS)),
    ("BodyVx", "X", IVX),
    ("BodyVy", "X", IVY),
    ("BodyVz", "X", IVZ),
    ("BodyRateX", "X", IWX),
    ("BodyRateY", "X", IWY),
    ("BodyRateZ", "X", IWZ),
    ("BodyRoll", "X", IPHI),
    ("BodyPitch", "X", ITHETA),
    *((f"MotorTorque_{c}", "AUX", A_T + i) for i, c in enumerate(CORNERS)),  # motor plus driver model
    ("SteerAngle", "U", IU_DELTA),
    *((f"SpringForceRate_{c}", "ksrate", i) for i, c in enumerate(CORNERS)),
    *((f"CompressionSpeed_{c}", "X", ISD + i) for i, c in enumerate(CORNERS)),
    *((f"CornerSpeedZ_{c}", "corner", i) for i, c in enumerate(CORNERS)),
    *((f"DamperForce_{c}", "AUX", A_FD + i) for i, c in enumerate(CORNERS)),
    *((f"TyreLoad_{c}", "AUX", A_FZ + i) for i, c in enumerate(CORNERS)),
    *((f"TyreForceLong_{c}", "AUX", A_FLONG + i) for i, c in enumerate(CORNERS)),
    *((f"TyreForceLat_{c}", "AUX", A_FLAT + i) for i, c in enumerate(CORNERS)),
    *((f"WheelSpin_{c}", "X", IOM + i) for i, c in enumerate(CORNERS)),
    ("BodyYaw", "X", IPSI),
    ("AeroForceX", "AUX", A_FAERO),
    ("BodyAccel", "XD3", IVX),  # (vx', vy', vz'), time derivative of the body-frame components
    ("BodyAngAccel", "XD3", IWX),
    ("GravityBody", "AUX3", A_GB),
    ("PathLength", "X", IPATH),
    ("PathSpeed", "XD", IPATH),
)


def outputs(
    x: np.ndarray, u: np.ndarray, params: VehicleParams | np.ndarray, names: Sequence[str] | None = None
) -> dict[str, np.ndarray | float]:
    """Exact (noise-free) measured signals and extras, named as the DBC signals.

    ``x`` (24,) with ``u`` (17,) gives floats (3-vectors for BodyAccel, BodyAngAccel,
    GravityBody); ``x`` (N, 24) with ``u`` (N, 17) (or one (17,) input for all rows) gives
    (N,) arrays ((N, 3) for the vectors). WheelSpeedZ_i = vz + wx y_i - wy x_i + sd_i (wheel centre along body z);
    CornerSpeedZ_i = vz + wx y_i - wy x_i; SpringForceRate_i = Ks_i (1 + ks_change_i) sd_i;
    MotorTorque_i is the torque the wheel gets (T_i plus the driver model's), as the RHS applies it.
    ``names``: only these outputs (the same values; the plant's sensors need only the DBC signals).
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

    if names is None:
        wanted = _OUTPUT_SOURCES
    else:
        keep = set(names)
        wanted = [e for e in _OUTPUT_SOURCES if e[0] in keep]
    kinds = {e[1] for e in wanted}
    # the columns, transposed once: each output is then a contiguous row of these
    cols = {k: a.T.copy() for k, a in (("X", X), ("XD", XD), ("AUX", AUX), ("U", U)) if k in kinds}
    sd = X[:, ISD : ISD + 4]
    if kinds & {"corner", "wheelz"}:
        xc = p[P_XC : P_XC + 4]
        yc = p[P_YC : P_YC + 4]
        vz, wx, wy = X[:, IVZ], X[:, IWX], X[:, IWY]
        corner = vz[:, None] + wx[:, None] * yc[None, :] - wy[:, None] * xc[None, :]  # Z_i
        cols["corner"] = corner.T.copy()
        cols["wheelz"] = (corner + sd).T.copy()
    if "ksrate" in kinds:
        ks_eff = p[P_KS : P_KS + 4][None, :] * (1.0 + U[:, IU_KS : IU_KS + 4])
        cols["ksrate"] = (ks_eff * sd).T.copy()
    vectors = {"XD3": XD, "AUX3": AUX}
    out: dict[str, np.ndarray] = {}
    for name, kind, j in wanted:
        if kind in vectors:
            out[name] = np.ascontiguousarray(vectors[kind][:, j : j + 3])
        else:
            out[name] = cols[kind][j]
    if single:
        return {k: (v[0].copy() if v.ndim == 2 else float(v[0])) for k, v in out.items()}
    return out
