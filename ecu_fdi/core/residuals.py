"""Residuals Res1..Res7 of the Diagnostic Bond Graph, exact and streaming, with their sensitivities.

Convention: ISO 8855 body frame at the sprung-mass CoM (x forward, y left, z up); corners
FL (a, c), FR (a, -d), RL (-b, c), RR (-b, -d); spring force Fs_i positive in compression;
v_i = mu_i - (vz + y_i wx - x_i wy) the compression speed. Res1..4 are the spring C
elements in derivative causality, ``(1/Ks_i) dFs_i/dt - v_i``; Res5..7 are the warp-free
combinations of the body DBG's corner-force residuals ``F'_i - Fs_i - Bs_i v_i``
(``ecu_fdi.core.signature.WARP_COMBINATIONS``). The streaming generator forms every
residual as ``D[p + integral(q)]``, so that all its terms pass through the same Kalman
filter and arrive with the same delay. Derivations: ``docs/method.md#residuals``; matched
delays: ``docs/method.md#matched-delay-kalman-derivatives``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS, RESIDUALS
from ecu_fdi.core.calibration import Calibration, VehicleNominal
from ecu_fdi.core.kalman import KalmanBank, SteadyState, design
from ecu_fdi.core.signature import BODY_DERIVATIVE_CHANNELS, BODY_VALUE_CHANNELS, RESIDUAL_DEFS, channel_mask

N_RES = len(RESIDUALS)
N_COMP = len(COMPONENTS)
#: Body parameters whose relative errors the damper residuals are sensitive to (columns of Z).
BODY_PARAMS = ("m", "Ixx", "Iyy")
N_BODY = len(BODY_PARAMS)
#: Fault hypotheses of the body channels whose column in the signature matrix is Bs1's (every
#: damper residual, no spring residual): a gain error or an offset of each. Columns of ``H``.
#: ``docs/method.md#bs1-against-the-body-channels``.
BODY_HYPOTHESES = tuple(
    (ch, kind) for ch in ("BodyVx", "BodyVy", "BodyRateZ", "BodyRoll", "BodyPitch") for kind in ("gain", "offset")
)
N_HYP = len(BODY_HYPOTHESES)
#: Corner frequency (Hz) of the low-pass that gives a gain hypothesis its channel's value: a gain
#: error scales the true value, not the sensor's noise, and the noise of the raw value would let
#: the hypothesis fit the residual's own noise (docs/method.md#bs1-against-the-body-channels).
HYPOTHESIS_LOWPASS_HZ = 3.0

#: Derivative keys accepted by :func:`residuals_exact` (d/dt of these channels).
DERIVATIVE_KEYS = (*(f"SpringForce_{c}" for c in CORNERS), "BodyVx", "BodyVy", "BodyVz", "BodyRateX", "BodyRateY")


# -- the model ---------------------------------------------------------------------------


def corner_force_map(nominal: VehicleNominal) -> tuple[np.ndarray, np.ndarray]:
    """``(M, P)``: M (3x4) maps corner forces to [Fz', Tx', Ty'], P = pinv(M) (4x3)."""
    xy = np.array(nominal.corner_xy)
    # rows: vertical force sum F_i, roll moment sum y_i F_i, pitch moment -sum x_i F_i
    M = np.vstack([np.ones(4), xy[:, 1], -xy[:, 0]])
    return M, np.linalg.pinv(M)


def damper_combinations() -> np.ndarray:
    """(3x4) coefficients of Res5..Res7 over ResA..ResD (from the residual definitions)."""
    return np.array([rd.coefficients for rd in RESIDUAL_DEFS if rd.kind == "damper"])


def _get(d: dict, key: str, what: str) -> np.ndarray:
    try:
        return np.asarray(d[key], dtype=float)
    except KeyError:
        raise KeyError(f"{what}: expected key {key!r}, got keys {sorted(d)}") from None


def compression_speeds(sig: dict, nominal: VehicleNominal) -> np.ndarray:
    """v_i = mu_i - (vz + y_i wx - x_i wy), shape (..., 4)."""
    vz, wx, wy = (_get(sig, k, "sig") for k in ("BodyVz", "BodyRateX", "BodyRateY"))
    out = []
    for i, (x, y) in enumerate(nominal.corner_xy):
        # Z_i: body corner speed along body z; v_i > 0 when the wheel approaches the body
        out.append(_get(sig, f"WheelSpeedZ_{CORNERS[i]}", "sig") - (vz + y * wx - x * wy))
    return np.stack(out, axis=-1)


def damper_speeds(sig: dict, nominal: VehicleNominal) -> np.ndarray:
    """g_k(v_k), the dampers' equivalent speeds (F_k = Bs_k g_k(v_k)), shape (..., 4); v_k without a shape."""
    v = compression_speeds(sig, nominal)
    d = nominal.damper
    if d is None:
        return v
    return np.stack([d.g(v[..., k], k) for k in range(4)], axis=-1)


def generalised_forces(sig: dict, deriv: dict, nominal: VehicleNominal) -> np.ndarray:
    """[Fz', Tx', Ty'] that the body motion requires from the suspension, shape (..., 3)."""
    n = nominal
    vx, vy, vz, wx, wy, wz, ph, th = (
        _get(sig, k, "sig")
        for k in ("BodyVx", "BodyVy", "BodyVz", "BodyRateX", "BodyRateY", "BodyRateZ", "BodyRoll", "BodyPitch")
    )
    dvx, dvy, dvz, dwx, dwy = (
        _get(deriv, k, "deriv") for k in ("BodyVx", "BodyVy", "BodyVz", "BodyRateX", "BodyRateY")
    )
    torque = sum(_get(sig, f"MotorTorque_{c}", "sig") for c in CORNERS)
    # Euler's equations in the body frame (total force and moment on the sprung mass)
    Fx = n.m * (dvx + wy * vz - wz * vy)
    Fy = n.m * (dvy + wz * vx - wx * vz)
    Fz = n.m * (dvz + wx * vy - wy * vx)
    Tx = n.Ixx * dwx + (n.Izz - n.Iyy) * wy * wz
    Ty = n.Iyy * dwy + (n.Ixx - n.Izz) * wz * wx
    # body-frame weight (ISO 8855, z up) and aerodynamic drag along -x
    Wx = n.m * n.g * np.sin(th)
    Wy = -n.m * n.g * np.sin(ph) * np.cos(th)
    Wz = -n.m * n.g * np.cos(ph) * np.cos(th)
    Fa = 0.5 * n.rho * n.Cx * n.A * vx * np.abs(vx)
    # suspension share: vertical force, roll moment without the lateral tyre forces at -h,
    # pitch moment without the longitudinal tyre forces at -(h-R) and the motor reactions
    Fz_s = Fz - Wz
    Tx_s = Tx - n.h * (Fy - Wy)
    Ty_s = Ty + (n.h - n.R) * (Fx - Wx + Fa) + torque
    return np.stack(np.broadcast_arrays(Fz_s, Tx_s, Ty_s), axis=-1)


def corner_force_residuals(sig: dict, deriv: dict, nominal: VehicleNominal) -> np.ndarray:
    """ResA..ResD = F'_i - Fs_i - Bs_i g_i(v_i) with exact derivatives, shape (..., 4) (g_i(v) = v: linear).

    Healthy, these equal -K(t) [1, -1, -1, 1] (the warp), not zero.
    """
    _, P = corner_force_map(nominal)
    Fp = generalised_forces(sig, deriv, nominal) @ P.T
    v = damper_speeds(sig, nominal)
    Fs = np.stack([_get(sig, f"SpringForce_{c}", "sig") for c in CORNERS], axis=-1)
    # F'_i minus the suspension force the nominal spring and damper transmit
    return Fp - Fs - np.asarray(nominal.Bs) * v


def residuals_exact(sig: dict, deriv: dict, nominal: VehicleNominal) -> np.ndarray:
    """Res1..Res7 from signals and given (exact) derivatives; (7,) or (N, 7).

    ``sig`` maps channel names (``ecu_fdi.contract.names.CHANNELS``) to scalars or (N,) arrays;
    ``deriv`` maps :data:`DERIVATIVE_KEYS` to the time derivatives of those channels.
    """
    v = compression_speeds(sig, nominal)
    dFs = np.stack([_get(deriv, f"SpringForce_{c}", "deriv") for c in CORNERS], axis=-1)
    # spring ARRs: spring deflection rate from its force derivative minus the compression speed
    res_spring = dFs / np.asarray(nominal.Ks) - v
    # damper ARRs: warp-free combinations of the corner-force residuals
    res_damper = corner_force_residuals(sig, deriv, nominal) @ damper_combinations().T
    return np.concatenate([res_spring, res_damper], axis=-1)


def sensitivities_exact(sig: dict, nominal: VehicleNominal) -> np.ndarray:
    """S (7x8) or (N, 7, 8): d Res / d theta for relative changes of Ks1..4, Bs1..4.

    A true stiffness Ks_i (1 + theta) gives dFs_i/dt = Ks_i (1 + theta) v_i, so Res_i = theta v_i;
    a true damper Bs_i (1 + theta) adds Bs_i theta g_i(v_i) to ResX_i (theta scales its whole curve;
    g_i(v) = v when linear) and enters Res5..7 with the combination coefficients
    (``docs/method.md#sensitivities``, ``#nonlinear-dampers``).
    """
    v = compression_speeds(sig, nominal)
    gv = damper_speeds(sig, nominal)
    C = damper_combinations()
    S = np.zeros(v.shape[:-1] + (N_RES, N_COMP))
    for i in range(4):
        S[..., i, i] = v[..., i]
        S[..., 4:, 4 + i] = C[:, i] * nominal.Bs[i] * gv[..., i, None]
    return S


def shape_sensitivities_exact(sig: dict, nominal: VehicleNominal) -> np.ndarray:
    """(..., 7, 4, 4): d Res / d delta_kb, delta_kb the change of damper k's weight on hinge function b.

    A true characteristic Bs_k (w_k + delta_k) . phi(v_k) (``DamperShape.basis``) adds
    Bs_k delta_k . phi(v_k) to ResX_k; Res5..7 get it with the combination coefficients.
    Needs a ``[vehicle.damper]`` shape (its knees define phi)."""
    d = nominal.damper
    if d is None:
        raise ValueError("shape_sensitivities_exact: the vehicle has no damper shape ([vehicle.damper])")
    v = compression_speeds(sig, nominal)
    C = damper_combinations()
    out = np.zeros(v.shape[:-1] + (N_RES, 4, 4))
    for k in range(4):
        phi = d.basis(v[..., k], k)  # (..., 4)
        out[..., 4:, k, :] = C[:, k, None] * nominal.Bs[k] * phi[..., None, :]
    return out


def generalised_force_parts(sig: dict, deriv: dict, nominal: VehicleNominal) -> np.ndarray:
    """The m-, Ixx- and Iyy-proportional parts of [Fz', Tx', Ty'], shape (..., 3, 3) (force, parameter).

    ``generalised_forces`` is linear in m, Ixx and Iyy; column p holds ``p dG/dp``, so that a
    true body parameter p (1 + theta_p) adds theta_p times that column to the true generalised
    forces (``docs/method.md#body-parameter-sensitivities``).
    """
    n = nominal
    vx, vy, vz, wx, wy, wz, ph, th = (
        _get(sig, k, "sig")
        for k in ("BodyVx", "BodyVy", "BodyVz", "BodyRateX", "BodyRateY", "BodyRateZ", "BodyRoll", "BodyPitch")
    )
    dvx, dvy, dvz, dwx, dwy = (
        _get(deriv, k, "deriv") for k in ("BodyVx", "BodyVy", "BodyVz", "BodyRateX", "BodyRateY")
    )
    zero = 0.0 * vx
    # mass: m (a - g_b) at the CoM, and its lateral / longitudinal parts at the tyre force heights
    fz = n.m * (dvz + wx * vy - wy * vx + n.g * np.cos(ph) * np.cos(th))
    tx = -n.h * n.m * (dvy + wz * vx - wx * vz + n.g * np.sin(ph) * np.cos(th))
    ty = (n.h - n.R) * n.m * (dvx + wy * vz - wz * vy - n.g * np.sin(th))
    # roll inertia: Ixx wx' in Tx, Ixx wz wx in Ty; pitch inertia: -Iyy wy wz in Tx, Iyy wy' in Ty
    cols = [
        (fz, tx, ty),
        (zero, n.Ixx * dwx, n.Ixx * wz * wx),
        (zero, -n.Iyy * wy * wz, n.Iyy * dwy),
    ]
    return np.stack([np.stack(np.broadcast_arrays(*c), axis=-1) for c in cols], axis=-1)


def body_sensitivities_exact(sig: dict, deriv: dict, nominal: VehicleNominal) -> np.ndarray:
    """Z (7x3) or (N, 7, 3): d Res / d theta for relative errors of m, Ixx, Iyy (rows Res1..4 zero).

    The residual uses the nominal body; a true parameter p (1 + theta) needs the extra
    generalised force theta p dG/dp, which the residual then lacks: Res5..7 = -c P (p dG/dp) theta.
    """
    parts = generalised_force_parts(sig, deriv, nominal)
    _, P = corner_force_map(nominal)
    CP = damper_combinations() @ P
    Z = np.zeros(parts.shape[:-2] + (N_RES, N_BODY))
    Z[..., 4:, :] = -np.einsum("jr,...rp->...jp", CP, parts)
    return Z


# -- the streaming generator -----------------------------------------------------------------


def _biquad_lowpass(fc_hz: float, fs_hz: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of a 2nd-order Butterworth low-pass (bilinear transform, prewarped)."""
    k = math.tan(math.pi * fc_hz / fs_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm


@dataclass(frozen=True, slots=True)
class ResidualSample:
    """One tick of the generator. The arrays are the generator's buffers (read-only views),
    overwritten by the next ``step``; use :meth:`copy` to keep them.

    ``r``: matched residuals (m/s for Res1..4, N for Res5..7). ``S``: matched sensitivity,
    r ~ S theta for relative changes theta of (Ks1..4, Bs1..4). ``usable``: inputs valid
    and filters settled. ``scale``: magnitude of the residual's dominant nominal term
    (|v_i| for springs; sum over its corners of |c_k| (|Bs_k v_k| + |F'_k|) for dampers).
    ``Z``: matched sensitivity to relative errors of the body parameters m, Ixx, Iyy
    (:data:`BODY_PARAMS`): r ~ S theta + Z theta_body; rows Res1..4 are zero. ``G`` (only with
    a ``[vehicle.damper]`` shape, else None): (3, 4, 4) matched sensitivity of Res5..7 to the
    changes delta_kb of damper k's weights on its hinge functions b (the baseline learning's
    regressors, :func:`shape_sensitivities_exact`); zero where corner k is not in the residual
    or the residual is not usable. ``H``: (3, N_HYP) matched sensitivity of Res5..7 to the
    body-channel fault hypotheses :data:`BODY_HYPOTHESES` (a relative gain error, an offset in
    the channel's unit); zero while the generalised forces are not usable.
    """

    r: np.ndarray  # (7,)
    S: np.ndarray  # (7, 8)
    usable: np.ndarray  # (7,) bool
    scale: np.ndarray  # (7,)
    Z: np.ndarray  # (7, 3)
    G: np.ndarray | None = None  # (3, 4, 4)
    H: np.ndarray | None = None  # (3, N_HYP)

    def copy(self) -> ResidualSample:
        G = None if self.G is None else self.G.copy()
        H = None if self.H is None else self.H.copy()
        return ResidualSample(self.r.copy(), self.S.copy(), self.usable.copy(), self.scale.copy(), self.Z.copy(), G, H)


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


#: Adams-Moulton 3-step weights (4th order) of the running integral, newest sample first:
#: int_{t_k-dt}^{t_k} q dt ~ dt (9 q_k + 19 q_k-1 - 5 q_k-2 + q_k-3) / 24. See ResidualGenerator.
AM3_WEIGHTS = (9.0 / 24.0, 19.0 / 24.0, -5.0 / 24.0, 1.0 / 24.0)


class ResidualGenerator:
    """Streaming Res1..Res7 with matched delays, their sensitivities and usability.

    ``step(values, fresh, valid)`` takes one tick's latest valid samples in
    ``ecu_fdi.contract.names.CHANNELS`` order (the receive path holds each value, zero-order hold),
    which samples are new this tick and which channels are valid. No I/O, no clock.

    * A filter channel whose derivative-type inputs have no fresh sample this tick only
      predicts; its value-type terms still integrate, with the held values.
    * A channel is down while any input of its residual is invalid (or not finite); when
      all are back it re-initialises (filter state [p, rate0, 0], integral history = the
      current q) and its residual stays unusable for ``[kalman].settle_s``; likewise at
      start-up. rate0 is q for the pure-integral regressor channels (their rate is known)
      and 0 for the others (a healthy residual's y is constant).
    * Channels of one residual share inputs, update mask and (re)initialisation, so the
      residual and its regressors stay filter-matched.

    The running integral uses the 4th-order Adams-Moulton rule (:data:`AM3_WEIGHTS`), not
    the trapezoid. Quadrature error, the cost of missed samples and the cost per step:
    ``docs/method.md#quadrature-and-missing-samples``.

    Channel order in the bank: y of Res1..Res7 (0..6), spring regressors int v_i (7..10),
    damper regressors int v_k per damper residual and corner (11..16), the generalised
    forces g + int b (17..19). A second bank of the same filter holds the m-, Ixx- and
    Iyy-proportional parts of the generalised forces (7 channels: m on Fz', Tx', Ty'; Ixx on
    Tx', Ty'; Iyy on Tx', Ty'), which give ``Z``. They depend on the body inputs only, exactly
    like channels 17..19, and share their update mask and (re)initialisation, so ``Z`` is
    matched to the damper residuals. Kept apart, they leave the first bank's arithmetic, and
    so r, S, usable and scale, bit for bit as they were. A fourth bank, kept apart likewise,
    holds the body-channel fault hypotheses (:data:`BODY_HYPOTHESES`): per hypothesis the
    derivative of the generalised forces' g and b parts along the fault (the channel's
    partial derivatives, times its low-passed value for a gain), 3 channels each with the
    mask of channel 17, which give ``H``.

    :meth:`set_vehicle` rebuilds the maps for another body (a trip's load) and restarts the
    filters, as a signal loss does.
    """

    def __init__(self, cal: Calibration):
        self.cal = cal
        self.dt = cal.ecu.dt
        self.design: SteadyState = design(self.dt, cal.kalman.bandwidth_hz)
        need = self.design.settling_time(1e-3)
        if cal.kalman.settle_s < need:
            raise ConfigError(
                f"[kalman].settle_s: expected >= {need:.3f} s (settling of the {cal.kalman.bandwidth_hz} Hz "
                f"filter at {cal.ecu.rate_hz} Hz to 1e-3), got {cal.kalman.settle_s}"
            )
        self.settle_ticks = int(math.ceil(cal.kalman.settle_s / self.dt - 1e-9))
        self.vehicle = cal.vehicle
        self._build(cal.vehicle)
        nc = self.n_channels
        self.bank = KalmanBank(self.design, nc)
        self.bank_b = KalmanBank(self.design, self._n_body_ch)
        # preallocated work buffers
        self._vals = np.zeros(len(CHANNELS))
        self._ok_in = np.zeros(len(CHANNELS), dtype=bool)
        self._notin = np.zeros(len(CHANNELS), dtype=bool)
        self._bad = np.zeros(nc, dtype=bool)
        self._ok = np.zeros(nc, dtype=bool)
        self._upd = np.zeros(nc, dtype=bool)
        self._new = np.zeros(nc, dtype=bool)
        self._was_ok = np.zeros(nc, dtype=bool)
        self._age = np.zeros(nc, dtype=np.int64)
        self._settled = np.zeros(nc, dtype=bool)
        self._u = np.zeros(self._A.shape[1])
        self._pq = np.zeros(2 * nc)
        self._p = self._pq[:nc]
        self._q = self._pq[nc:]
        self._qhist = np.zeros((4, nc))
        self._u_int = np.zeros(nc)
        self._rate0 = np.zeros(nc)
        self._absw = np.zeros(nc + 4)
        self._r = np.zeros(N_RES)
        self._S = np.zeros((N_RES, N_COMP))
        self._S_flat = self._S.reshape(-1)
        self._usable = np.zeros(N_RES, dtype=bool)
        self._scale = np.zeros(N_RES)
        nb = self._n_body_ch
        self._ub = np.zeros(2 * nb)  # [g parts, b parts] of the body-parameter channels
        self._pb = self._ub[:nb]
        self._qb = self._ub[nb:]
        self._qhist_b = np.zeros((4, nb))
        self._u_int_b = np.zeros(nb)
        self._Z = np.zeros((N_RES, N_BODY))
        self._Z_damp = self._Z[4:].reshape(-1)  # rows Res5..7 (a contiguous view)
        # the hypothesis bank: channel 3 h + r is force row r of hypothesis h
        nh = 3 * N_HYP
        self.bank_h = KalmanBank(self.design, nh)
        self._uh = np.zeros(2 * nh)  # [g parts, b parts]
        self._ph = self._uh[:nh]
        self._qh = self._uh[nh:]
        self._qhist_h = np.zeros((4, nh))
        self._u_int_h = np.zeros(nh)
        self._H = np.zeros((3, N_HYP))
        # the body channels the hypotheses' regressors read (low-passed): vx, vy, wx, wy, wz, roll, pitch
        read = ("BodyVx", "BodyVy", "BodyRateX", "BodyRateY", "BodyRateZ", "BodyRoll", "BodyPitch")
        self._hyp_ch = np.array([CHANNELS.index(ch) for ch in read], dtype=np.intp)
        self._lp = _biquad_lowpass(HYPOTHESIS_LOWPASS_HZ, cal.ecu.rate_hz)
        self._lp_z = np.zeros((2, len(self._hyp_ch)))  # the low-passes' state (transposed direct form II)
        self._lp_on = np.zeros(len(self._hyp_ch), dtype=bool)
        self._lp_y = np.zeros(len(self._hyp_ch))
        self._sample = ResidualSample(
            _readonly(self._r),
            _readonly(self._S),
            _readonly(self._usable),
            _readonly(self._scale),
            _readonly(self._Z),
            None,
            _readonly(self._H),
        )
        self._init_shape()
        self.reset()

    def _init_shape(self) -> None:
        """The damper-shape bank (a third bank, only with a ``[vehicle.damper]`` shape): the hinge
        functions phi_b(v_k) of every damper regressor channel (j, k), as D[int phi], each with the
        update mask and (re)initialisation of its channel (j, k), so G is matched to S."""
        self._G = None
        self.bank_g = None
        if self._shape is None:
            return
        ng = len(self._g_src)
        self.bank_g = KalmanBank(self.design, ng)
        self._phi = np.zeros(16)  # phi_b(v_k), corner-major
        self._qg = np.zeros(ng)
        self._pg = np.zeros(ng)  # regressors: no derivative-type part
        self._qhist_g = np.zeros((4, ng))
        self._u_int_g = np.zeros(ng)
        self._G = np.zeros((3, 4, 4))
        self._G_flat = self._G.reshape(-1)
        self._sample = ResidualSample(
            self._sample.r,
            self._sample.S,
            self._sample.usable,
            self._sample.scale,
            self._sample.Z,
            _readonly(self._G),
            self._sample.H,
        )

    # -- construction ---------------------------------------------------------------------

    def _build(self, n: VehicleNominal) -> None:
        """Channel layout, the linear maps to p and q, input dependencies and output maps."""
        M, P = corner_force_map(n)
        self.M, self.P = M, P
        C = damper_combinations()
        Ks, Bs = np.asarray(n.Ks), np.asarray(n.Bs)
        self._xy = tuple((float(x), float(y)) for x, y in n.corner_xy)
        # with a damper shape the q rows act on u_q = [v(4), b(3), Fs(4), g(v)(4)], the damper terms on g(v);
        # without one, on [v(4), b(3), Fs(4)] exactly as before (bit for bit)
        d = self._shape = n.damper
        if d is not None:
            self._knees = tuple((float(kc), float(kr)) for kc, kr in zip(d.knee_compression_mps, d.knee_rebound_mps))
            self._w = tuple(tuple(float(e) for e in w) for w in d.weights())
        zg = np.zeros(4) if d is not None else np.zeros(0)
        self._par = (n.m, n.Ixx, n.Iyy, n.Izz, n.h, n.R, n.g, 0.5 * n.rho * n.Cx * n.A)

        springs = [rd for rd in RESIDUAL_DEFS if rd.kind == "spring"]
        dampers = [rd for rd in RESIDUAL_DEFS if rd.kind == "damper"]
        body_inputs = BODY_DERIVATIVE_CHANNELS + BODY_VALUE_CHANNELS
        # per channel: residual row (-1: none), inputs, derivative-type inputs, p row, q row, rate known
        chans: list[tuple[int, tuple[str, ...], tuple[str, ...], np.ndarray, np.ndarray, bool]] = []
        e4, e3, z4, z3, z7 = np.eye(4), np.eye(3), np.zeros(4), np.zeros(3), np.zeros(7)
        # p rows act on u_p = [Fs(4), g(3)], q rows on u_q = [v(4), b(3), Fs(4)]
        for i, rd in enumerate(springs):
            # y_i = Fs_i / Ks_i + int(-v_i)
            chans.append(
                (i, rd.channels, rd.derivative_channels, np.r_[e4[i] / Ks[i], z3], np.r_[-e4[i], z3, z4, zg], False)
            )
        for j, rd in enumerate(dampers):
            cP = C[j] @ P
            # y_j = c.P g + int(c.P b - c.Fs - c.(Bs g(v)))  (c: the warp-free combination of ResA..D)
            if d is None:
                q_row = np.r_[-C[j] * Bs, cP, -C[j]]
            else:
                q_row = np.r_[z4, cP, -C[j], -C[j] * Bs]
            chans.append((4 + j, rd.channels, rd.derivative_channels, np.r_[z4, cP], q_row, False))
        s_map: list[tuple[int, int, float, int]] = []  # (S row, S column, coefficient, channel)
        for i, rd in enumerate(springs):
            # regressor int v_i: dRes_i/dtheta(Ks_i) = v_i
            s_map.append((i, i, 1.0, len(chans)))
            chans.append((i, rd.channels, rd.derivative_channels, z7, np.r_[e4[i], z3, z4, zg], True))
        g_src: list[tuple[int, int, int]] = []  # shape bank: (damper row j, corner k, first-bank channel)
        for j, rd in enumerate(dampers):
            for k in rd.corners:
                # regressor int g_k(v_k) (v_k when linear): dRes_j/dtheta(Bs_k) = c_k Bs_k g_k(v_k)
                s_map.append((4 + j, 4 + k, float(C[j, k] * Bs[k]), len(chans)))
                g_src.append((j, k, len(chans)))
                q_row = np.r_[e4[k], z3, z4] if d is None else np.r_[z4, z3, z4, e4[k]]
                chans.append((4 + j, rd.channels, rd.derivative_channels, z7, q_row, True))
        self._ch_force = len(chans)
        for m in range(3):
            # matched generalised forces [Fz', Tx', Ty'] = D[g + int(b)], for the damper scales
            chans.append((-1, body_inputs, BODY_DERIVATIVE_CHANNELS, np.r_[z4, e3[m]], np.r_[z4, e3[m], z4, zg], False))
        self.n_channels = nc = len(chans)
        # one block map [p; q] = [[Ap, 0], [0, Aq]] [u_p; u_q]
        Ap = np.vstack([c[3] for c in chans])
        Aq = np.vstack([c[4] for c in chans])
        self._A = np.block([[Ap, np.zeros((nc, Aq.shape[1]))], [np.zeros((nc, Ap.shape[1])), Aq]])
        self._rate_known = np.array([c[5] for c in chans], dtype=float)
        self._dep = np.vstack([channel_mask(c[1]) for c in chans])  # (nc, 20) inputs
        self._ddep = np.vstack([channel_mask(c[2]) for c in chans])  # (nc, 20) derivative-type inputs
        self._need = np.zeros((N_RES, nc), dtype=bool)  # residual j needs these channels settled
        for ch, c in enumerate(chans):
            if c[0] >= 0:
                self._need[c[0], ch] = True
        # S.flat = Smap @ rate
        self._Smap = np.zeros((N_RES * N_COMP, nc))
        for row, col, coef, ch in s_map:
            self._Smap[row * N_COMP + col, ch] = coef
        # scale = Gscale @ [|rate| (nc), |F'| (4)]: springs |v_i|; dampers sum |c_k| (Bs_k |v_k| + |F'_k|)
        G = np.zeros((N_RES, nc + 4))
        for row, _col, coef, ch in s_map:
            G[row, ch] = abs(coef)
        G[4:, nc:] = np.abs(C)
        self._Gscale = G
        # body-parameter channels (second bank): parts of [Fz', Tx', Ty'] proportional to m, Ixx, Iyy,
        # as (force row, parameter column); Z[4 + j, p] = -sum_r (C P)[j, r] D[part(r, p)]
        self._body_ch = ((0, 0), (1, 0), (2, 0), (1, 1), (2, 1), (1, 2), (2, 2))
        self._n_body_ch = len(self._body_ch)
        CP = self._CP = C @ P
        Zmap = np.zeros((3 * N_BODY, self._n_body_ch))
        for ch, (r, par) in enumerate(self._body_ch):
            Zmap[np.arange(3) * N_BODY + par, ch] = -CP[:, r]
        self._Zmap = Zmap
        # shape bank: channel (j, k, b) integrates phi_b(v_k) with the mask of first-bank channel (j, k);
        # G[j, k, b] = c_jk Bs_k D[int phi_b(v_k)]
        self._g_src = [(j, k, b, ch) for j, k, ch in g_src for b in range(4)]
        self._g_ch = np.array([ch for _, _, _, ch in self._g_src], dtype=np.intp)
        self._g_phi = np.array([4 * k + b for _, k, b, _ in self._g_src], dtype=np.intp)
        self._g_out = np.array([16 * j + 4 * k + b for j, k, b, _ in self._g_src], dtype=np.intp)
        self._g_coef = np.array([C[j, k] * Bs[k] for j, k, _, _ in self._g_src])
        # Adams-Moulton weights per ring position, scaled by -dt: u = -(increment of int q)
        w = -self.dt * np.asarray(AM3_WEIGHTS)
        # row s: the weights when the newest q sits in ring slot s (q_k-i in slot s - i mod 4)
        self._w_ring = np.array([[w[(s - i) % 4] for i in range(4)] for s in range(4)])

    def set_vehicle(self, v: VehicleNominal) -> None:
        """Use the body ``v`` from now on (a trip's load: m, inertias, h, corners a, b, c, d).

        Rebuilds every map and restarts every channel: the residuals are unusable for
        ``[kalman].settle_s``, as after a signal loss (the filters' history was made with
        the old maps).
        """
        v.validate("vehicle")
        if (v.damper is None) != (self._shape is None):
            # a damper shape where there was none (or the reverse): other inputs and banks, built afresh
            self.__init__(dataclasses.replace(self.cal, vehicle=v))
            return
        self.vehicle = v
        self._build(v)
        self.reset()

    # -- runtime --------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget everything: every channel re-initialises at its next valid tick."""
        self.bank_b.reset(0.0)
        self._qhist_b[:] = 0.0
        self._Z[:] = 0.0
        if self.bank_g is not None:
            self.bank_g.reset(0.0)
            self._qhist_g[:] = 0.0
            self._G[:] = 0.0
        self.bank_h.reset(0.0)
        self._qhist_h[:] = 0.0
        self._H[:] = 0.0
        self._lp_on[:] = False
        self.bank.reset(0.0)
        self._was_ok[:] = False
        self._age[:] = 0
        self._qhist[:] = 0.0
        self._slot = 0
        self._steady = False  # every channel up and settled at the previous tick
        self._r[:] = 0.0
        self._S[:] = 0.0
        self._usable[:] = False
        self._scale[:] = 0.0

    def _terms(self, vals: np.ndarray) -> None:
        """Fill u = [Fs(4), g(3), v(4), b(3), Fs(4)] from one tick's values."""
        # positionally, in the order of ecu_fdi.contract.names.CHANNELS (its index comments)
        (fs1, fs2, fs3, fs4, mu1, mu2, mu3, mu4, vx, vy, vz, wx, wy, wz, ph, th, t1, t2, t3, t4) = vals.tolist()
        m, Ixx, Iyy, Izz, h, R, g, ka = self._par
        (x1, y1), (x2, y2), (x3, y3), (x4, y4) = self._xy
        # compression speeds v_i = mu_i - (vz + y_i wx - x_i wy)
        v1 = mu1 - (vz + y1 * wx - x1 * wy)
        v2 = mu2 - (vz + y2 * wx - x2 * wy)
        v3 = mu3 - (vz + y3 * wx - x3 * wy)
        v4 = mu4 - (vz + y4 * wx - x4 * wy)
        # body-frame weight (ISO 8855, z up)
        cth = math.cos(th)
        Wx = m * g * math.sin(th)
        Wy = -m * g * math.sin(ph) * cth
        Wz = -m * g * math.cos(ph) * cth
        # derivative-type momenta: Fz' ~ d(m vz), Tx' ~ d(Ixx wx - h m vy), Ty' ~ d(Iyy wy + (h-R) m vx)
        g1 = m * vz
        g2 = Ixx * wx - h * m * vy
        g3 = Iyy * wy + (h - R) * m * vx
        # value-type parts of Fz', Tx', Ty': transport/gyroscopic terms, weight, drag, motor reaction
        b1 = m * (wx * vy - wy * vx) - Wz
        b2 = (Izz - Iyy) * wy * wz - h * (m * (wz * vx - wx * vz) - Wy)
        b3 = (Ixx - Izz) * wz * wx + (h - R) * (m * (wy * vz - wz * vy) - Wx + ka * vx * abs(vx)) + (t1 + t2 + t3 + t4)
        if self._shape is None:
            self._u[:] = (fs1, fs2, fs3, fs4, g1, g2, g3, v1, v2, v3, v4, b1, b2, b3, fs1, fs2, fs3, fs4)
        else:
            phi = self._phi
            gv = []
            for k, v in enumerate((v1, v2, v3, v4)):
                # hinge functions of the damper shape (calibration.DamperShape.basis) and g_k(v) = w_k . phi
                kc, kr = self._knees[k]
                f0 = v if v > 0.0 else 0.0
                f1 = v if v < 0.0 else 0.0
                f2 = v - kc if v > kc else 0.0
                f3 = v + kr if v < -kr else 0.0
                phi[4 * k : 4 * k + 4] = (f0, f1, f2, f3)
                w = self._w[k]
                gv.append(w[0] * f0 + w[1] * f1 + w[2] * f2 + w[3] * f3)
            self._u[:] = (fs1, fs2, fs3, fs4, g1, g2, g3, v1, v2, v3, v4, b1, b2, b3, fs1, fs2, fs3, fs4, *gv)
        self._hyp_terms(vals)
        # body-parameter parts (p dG/dp): derivative-type g, value-type b, per channel of _body_ch
        wxwz, wywz = wx * wz, wy * wz
        self._ub[:] = (
            g1,
            -h * m * vy,
            (h - R) * m * vx,
            Ixx * wx,
            0.0,
            0.0,
            Iyy * wy,
            m * (wx * vy - wy * vx) - Wz,
            -h * (m * (wz * vx - wx * vz) - Wy),
            (h - R) * (m * (wy * vz - wz * vy) - Wx),
            0.0,
            Ixx * wxwz,
            -Iyy * wywz,
            0.0,
        )

    def _hyp_terms(self, vals: np.ndarray) -> None:
        """Fill the hypothesis bank's u = [g parts, b parts] (docs/method.md#bs1-against-the-body-channels).

        Per hypothesis: the partial derivatives of (g1, g2, g3) and (b1, b2, b3) of
        :meth:`_terms` by the channel, times the channel's value for a gain, times 1 for an
        offset, all evaluated on the low-passed body channels: a sensor fault acts on the true
        values, and the raw values' noise, which is in the residuals too, would let a
        hypothesis fit the residuals' own noise. The low-passes run on the held values; one
        restarts in its steady state at its channel's value on the first tick the channel
        counts again (valid and finite)."""
        m, Ixx, Iyy, Izz, h, R, g, ka = self._par
        x = vals[self._hyp_ch]
        ok = self._ok_in[self._hyp_ch]
        b0, b1, b2, a1, a2 = self._lp
        z, y, on = self._lp_z, self._lp_y, self._lp_on
        if ok.all() and on.all():  # the common tick: the same arithmetic, element by element
            np.multiply(b0, x, out=y)
            y += z[0]
            z[0] = b1 * x - a1 * y + z[1]
            z[1] = b2 * x - a2 * y
        else:
            for i in range(len(x)):
                xi = float(x[i])
                if not ok[i]:
                    on[i] = False
                    y[i] = 0.0
                    continue
                if not on[i]:
                    on[i] = True
                    z[1, i] = (b2 - a2) * xi
                    z[0, i] = (b1 - a1) * xi + z[1, i]
                yi = b0 * xi + z[0, i]
                z[0, i] = b1 * xi - a1 * yi + z[1, i]
                z[1, i] = b2 * xi - a2 * yi
                y[i] = yi
        vx, vy, wx, wy, wz, ph, th = y.tolist()
        hr = h - R
        sph_, cph = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        # partials of (g1, g2, g3, b1, b2, b3) by each channel
        d_vx = (0.0, 0.0, hr * m, -m * wy, -h * m * wz, hr * 2.0 * ka * abs(vx))
        d_vy = (0.0, -h * m, 0.0, m * wx, 0.0, -hr * m * wz)
        d_wz = (0.0, 0.0, 0.0, 0.0, (Izz - Iyy) * wy - h * m * vx, (Ixx - Izz) * wx - hr * m * vy)
        Wy_ph, Wz_ph = -m * g * cph * cth, m * g * sph_ * cth
        d_ph = (0.0, 0.0, 0.0, -Wz_ph, h * Wy_ph, 0.0)
        Wx_th, Wy_th, Wz_th = m * g * cth, m * g * sph_ * sth, m * g * cph * sth
        d_th = (0.0, 0.0, 0.0, -Wz_th, h * Wy_th, -hr * Wx_th)
        p_parts: list[float] = []
        q_parts: list[float] = []
        for d, sc in ((d_vx, vx), (d_vy, vy), (d_wz, wz), (d_ph, ph), (d_th, th)):
            # gain, then offset (the order of BODY_HYPOTHESES), 3 force rows each
            p_parts += (d[0] * sc, d[1] * sc, d[2] * sc, d[0], d[1], d[2])
            q_parts += (d[3] * sc, d[4] * sc, d[5] * sc, d[3], d[4], d[5])
        self._uh[:] = p_parts + q_parts

    def step(self, values: np.ndarray, fresh: np.ndarray, valid: np.ndarray) -> ResidualSample:
        """One tick: values (20,) latest valid samples, fresh (20,) new this tick, valid (20,) bool."""
        ok_in = self._ok_in
        # an input counts only if valid and finite
        np.isfinite(values, out=ok_in)
        ok_in &= valid
        all_in = bool(ok_in.all())
        if all_in:
            self._terms(values)
        else:
            # inputs that do not count read as 0; every channel using them is down
            np.copyto(self._vals, 0.0)
            np.copyto(self._vals, values, where=ok_in)
            self._terms(self._vals)
        pq, p, q = self._pq, self._p, self._q
        np.matmul(self._A, self._u, out=pq)
        # increment of the value-type integral (Adams-Moulton), entering as known input -dI
        slot = self._slot = (self._slot + 1) & 3
        self._qhist[slot] = q
        np.matmul(self._w_ring[slot], self._qhist, out=self._u_int)
        bank = self.bank
        # the filter on y = p + int(q): predict with the known input, update with z = p where fresh
        bank.predict(self._u_int)
        if all_in and fresh.all():
            bank.update(p)
        else:
            np.logical_or(~fresh, ~ok_in, out=self._notin)
            np.matmul(self._ddep, self._notin, out=self._upd)
            np.logical_not(self._upd, out=self._upd)
            bank.update(p, self._upd)
        if all_in and self._steady:
            pass  # every channel stays up and settled
        else:
            self._status(ok_in, all_in)
        rate = bank.x[1]
        np.copyto(self._r, rate[:N_RES])
        np.matmul(self._Smap, rate, out=self._S_flat)
        absw = self._absw
        np.abs(rate, out=absw[: self.n_channels])
        # corner forces F' = pinv(M) [Fz', Tx', Ty'] (matched)
        np.matmul(self.P, rate[self._ch_force :], out=absw[self.n_channels :])
        np.abs(absw, out=absw)
        np.matmul(self._Gscale, absw, out=self._scale)
        self._hyp_step(all_in, fresh)
        self._body_step(all_in, fresh)
        if self.bank_g is not None:
            self._shape_step(all_in, fresh)
        return self._sample

    def _shape_step(self, all_in: bool, fresh: np.ndarray) -> None:
        """The damper-shape channels: each with its regressor channel's mask, state and settling."""
        slot = self._slot
        np.take(self._phi, self._g_phi, out=self._qg)
        self._qhist_g[slot] = self._qg
        np.matmul(self._w_ring[slot], self._qhist_g, out=self._u_int_g)
        bg = self.bank_g
        bg.predict(self._u_int_g)
        src = self._g_ch
        if all_in and fresh.all():
            bg.update(self._pg)
        else:
            bg.update(self._pg, self._upd[src])
        new = self._new[src]
        if new.any():  # their regressor channel came back up this tick: so do these (rate known: q)
            bg.reset(self._pg, where=new)
            np.copyto(bg.x[1], self._qg, where=new)
            np.copyto(self._qhist_g, self._qg, where=new)
        G = self._G_flat
        G[:] = 0.0
        ok = self._settled[src] & self._was_ok[src]
        G[self._g_out] = np.where(ok, self._g_coef * bg.x[1], 0.0)

    def _follow_forces(self, bank: KalmanBank, qhist, p, q, u_int, all_in: bool, fresh: np.ndarray) -> bool:
        """One tick of a bank whose channels follow the generalised forces' channel 17: its
        update mask and restarts. True while channel 17 is up and settled."""
        slot = self._slot
        qhist[slot] = q
        np.matmul(self._w_ring[slot], qhist, out=u_int)
        bank.predict(u_int)
        ch = self._ch_force
        if (all_in and fresh.all()) or self._upd[ch]:
            bank.update(p)
        if self._new[ch]:  # channel 17 came back up this tick: so do these
            bank.reset(p)
            qhist[:] = q
        return bool(self._settled[ch] and self._was_ok[ch])

    def _hyp_step(self, all_in: bool, fresh: np.ndarray) -> None:
        """The hypothesis channels (before :meth:`_body_step`, which clears channel 17's restart flag)."""
        bh = self.bank_h
        if self._follow_forces(bh, self._qhist_h, self._ph, self._qh, self._u_int_h, all_in, fresh):
            np.matmul(self._CP, bh.x[1].reshape(N_HYP, 3).T, out=self._H)
        else:
            self._H[:] = 0.0

    def _body_step(self, all_in: bool, fresh: np.ndarray) -> None:
        """The body-parameter channels."""
        bb = self.bank_b
        settled = self._follow_forces(bb, self._qhist_b, self._pb, self._qb, self._u_int_b, all_in, fresh)
        self._new[self._ch_force] = False
        if settled:
            np.matmul(self._Zmap, bb.x[1], out=self._Z_damp)
        else:
            self._Z[4:] = 0.0

    def _status(self, ok_in: np.ndarray, all_in: bool) -> None:
        """Channel up/down, re-initialisation, settling and residual usability."""
        ok = self._ok
        if all_in:
            ok[:] = True
        else:
            np.logical_not(ok_in, out=self._notin)
            np.matmul(self._dep, self._notin, out=self._bad)
            np.logical_not(self._bad, out=ok)
        # channels back up this tick: re-initialise at [p, rate0, 0] and fill the integral history
        np.logical_and(ok, ~self._was_ok, out=self._new)
        new = self._new
        if new.any():
            bank = self.bank
            bank.reset(self._p, where=new)
            np.multiply(self._q, self._rate_known, out=self._rate0)
            np.copyto(bank.x[1], self._rate0, where=new)
            np.copyto(self._qhist, self._q, where=new)
            self._age[new] = 0
        np.copyto(self._was_ok, ok)
        self._age += 1
        self._age[~ok] = 0
        np.greater(self._age, self.settle_ticks, out=self._settled)
        # residual j usable: all its channels up and settled
        np.logical_not(self._settled, out=self._bad)
        np.matmul(self._need, self._bad, out=self._usable)
        np.logical_not(self._usable, out=self._usable)
        self._steady = bool(self._settled.all())
