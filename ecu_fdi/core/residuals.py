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
from ecu_fdi.core.jit import kernel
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
        self._fresh_ok = np.zeros(len(CHANNELS), dtype=bool)  # new this tick and counts
        self._ok = np.zeros(nc, dtype=bool)
        self._upd = np.zeros(nc, dtype=bool)
        self._new = np.zeros(nc, dtype=bool)
        self._was_ok = np.zeros(nc, dtype=bool)
        self._age = np.zeros(nc, dtype=np.int64)
        self._settled = np.zeros(nc, dtype=bool)
        self._u = np.zeros(self._A.shape[1])
        self._pq = np.zeros(2 * nc)
        self._qhist = np.zeros((4, nc))
        self._u_int = np.zeros(nc)
        self._absw = np.zeros(nc + 4)
        self._r = np.zeros(N_RES)
        self._S = np.zeros((N_RES, N_COMP))
        self._S_flat = self._S.reshape(-1)
        self._usable = np.zeros(N_RES, dtype=bool)
        self._scale = np.zeros(N_RES)
        nb = self._n_body_ch
        self._ub = np.zeros(2 * nb)  # [g parts, b parts] of the body-parameter channels
        self._qhist_b = np.zeros((4, nb))
        self._u_int_b = np.zeros(nb)
        self._Z = np.zeros((N_RES, N_BODY))
        # the hypothesis bank: channel 3 h + r is force row r of hypothesis h
        nh = 3 * N_HYP
        self.bank_h = KalmanBank(self.design, nh)
        self._uh = np.zeros(2 * nh)  # [g parts, b parts]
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
        self._ints = np.zeros(4, dtype=np.int64)  # [ring slot, settle ticks, channel 17, damper shape on]
        self._init_shape()
        self._bind()
        # the kernel compiled (or loaded from its cache) now, not at a live ECU's first tick
        n_in = len(CHANNELS)
        self.step(np.zeros(n_in), np.zeros(n_in, dtype=bool), np.zeros(n_in, dtype=bool))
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
        self._bind()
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
        self._ints[0] = 0  # the integral's ring slot
        self._r[:] = 0.0
        self._S[:] = 0.0
        self._usable[:] = False
        self._scale[:] = 0.0

    def step(self, values: np.ndarray, fresh: np.ndarray, valid: np.ndarray) -> ResidualSample:
        """One tick: values (20,) latest valid samples, fresh (20,) new this tick, valid (20,) bool.

        One compiled call (:func:`_generator_tick`) on the generator's arrays."""
        _generator_tick(values, fresh, valid, *self._kargs)
        return self._sample

    def _bind(self) -> None:
        """The arguments of :func:`_generator_tick` after ``values, fresh, valid``: the maps of
        :meth:`_build` and the state buffers (rebound whenever the maps are rebuilt)."""
        shape = self._shape is not None
        self._ints[1] = self.settle_ticks
        self._ints[2] = self._ch_force
        self._ints[3] = int(shape)
        knees = np.array(self._knees if shape else np.zeros((4, 2)), dtype=float)
        wts = np.array(self._w if shape else np.zeros((4, 4)), dtype=float)
        d = self.design
        z0, z2 = np.zeros(0), np.zeros((4, 0))
        self._kargs = (
            np.array(self._par, dtype=float),
            np.array(self._xy, dtype=float),
            knees,
            wts,
            np.array(self._lp, dtype=float),
            self._hyp_ch,
            np.ascontiguousarray(self._A),
            self._w_ring,
            np.ascontiguousarray(d.F, dtype=float),
            np.ascontiguousarray(d.K, dtype=float),
            self._ddep,
            self._dep,
            self._need,
            self._rate_known,
            self._Smap,
            np.ascontiguousarray(self.P),
            self._Gscale,
            np.ascontiguousarray(self._CP),
            self._Zmap,
            self._g_ch,
            self._g_phi,
            self._g_out,
            self._g_coef,
            self._ints,
            self._ok_in,
            self._fresh_ok,
            self._vals,
            self._u,
            self._pq,
            self._qhist,
            self._u_int,
            self.bank.x,
            self._upd,
            self._ok,
            self._new,
            self._was_ok,
            self._age,
            self._settled,
            self._absw,
            self._ub,
            self._qhist_b,
            self._u_int_b,
            self.bank_b.x,
            self._uh,
            self._qhist_h,
            self._u_int_h,
            self.bank_h.x,
            self._lp_z,
            self._lp_on,
            self._lp_y,
            self._phi if shape else z0,
            self._qg if shape else z0,
            self._pg if shape else z0,
            self._qhist_g if shape else z2,
            self._u_int_g if shape else z0,
            self.bank_g.x if shape else np.zeros((3, 0)),
            self._r,
            self._S_flat,
            self._usable,
            self._scale,
            self._Z,
            self._H,
            self._G_flat if shape else z0,
        )


# -- the compiled tick (ecu_fdi.core.jit: numba where it is there, the same Python elsewhere) ----


@kernel
def _kalman_channel(x, c, F, K, u, z, update):
    """Channel ``c`` of the steady-state filter ``x`` (3, n): x = F x + [u, 0, 0], then, when
    ``update``, x += K (z - x0). The same operations in the same order for every bank."""
    a, b, d = x[0, c], x[1, c], x[2, c]
    a1 = F[0, 0] * a + F[0, 1] * b + F[0, 2] * d + u
    b1 = F[1, 0] * a + F[1, 1] * b + F[1, 2] * d
    d1 = F[2, 0] * a + F[2, 1] * b + F[2, 2] * d
    if update:
        e = z - a1
        a1 = a1 + K[0] * e
        b1 = b1 + K[1] * e
        d1 = d1 + K[2] * e
    x[0, c] = a1
    x[1, c] = b1
    x[2, c] = d1


@kernel
def _integrate(slot, w_ring, q, qhist, u_int):
    """The running integral's increment (Adams-Moulton, :data:`AM3_WEIGHTS`), with the newest q in ring ``slot``."""
    for c in range(q.shape[0]):
        qhist[slot, c] = q[c]
    for c in range(q.shape[0]):
        u_int[c] = (
            w_ring[slot, 0] * qhist[0, c]
            + w_ring[slot, 1] * qhist[1, c]
            + w_ring[slot, 2] * qhist[2, c]
            + (w_ring[slot, 3] * qhist[3, c])
        )


@kernel
def _follow(ch, slot, w_ring, F, K, pf, qf, qhist, u_int, x, upd, new, settled, was_ok):
    """One tick of a bank that follows the generalised forces' channel ``ch`` (its update mask
    and restarts), in place; True while channel ``ch`` is up and settled."""
    _integrate(slot, w_ring, qf, qhist, u_int)
    for c in range(x.shape[1]):
        _kalman_channel(x, c, F, K, u_int[c], pf[c], upd[ch])
    if new[ch]:  # channel ch came back up this tick: so do these
        for c in range(x.shape[1]):
            x[0, c] = pf[c]
            x[1, c] = 0.0
            x[2, c] = 0.0
            for i in range(4):
                qhist[i, c] = qf[c]
    return settled[ch] and was_ok[ch]


@kernel
def _none_missing(mask, row, ok):
    """True unless some column i with mask[row, i] has ok[i] false (0)."""
    for i in range(mask.shape[1]):
        if mask[row, i] and not ok[i]:
            return False
    return True


@kernel
def _matvec(M, v, out):
    """out = M v, summed left to right."""
    for i in range(M.shape[0]):
        s = 0.0
        for j in range(M.shape[1]):
            s += M[i, j] * v[j]
        out[i] = s


@kernel
def _generator_tick(
    values, fresh, valid,
    par, xy, knees, wts, lp, hyp_ch, A, w_ring, F, K, ddep, dep, need, rate_known, Smap, P, Gscale, CP, Zmap,
    g_ch, g_phi, g_out, g_coef, ints,
    ok_in, fresh_ok, vals, u, pq, qhist, u_int, x, upd, ok, new, was_ok, age, settled, absw,
    ub, qhist_b, u_int_b, xb, uh, qhist_h, u_int_h, xh, lp_z, lp_on, lp_y,
    phi, qg, pg, qhist_g, u_int_g, xg,
    r, S, usable, scale, Z, H, G,
):  # fmt: skip
    """ResidualGenerator.step on arrays, in place (its docstring says what; ``ints`` holds
    [slot, settle_ticks, channel 17's index, damper shape on]). Every sum runs left to right."""
    n_in = values.shape[0]
    nc = x.shape[1]
    all_in = True
    for i in range(n_in):
        ok_in[i] = valid[i] and math.isfinite(values[i])
        vals[i] = values[i] if ok_in[i] else 0.0  # inputs that do not count read as 0
        all_in = all_in and ok_in[i]
    # -- the terms u = [Fs(4), g(3), v(4), b(3), Fs(4) (, g(v)(4))], in CHANNELS order
    fs1, fs2, fs3, fs4 = vals[0], vals[1], vals[2], vals[3]
    mu1, mu2, mu3, mu4 = vals[4], vals[5], vals[6], vals[7]
    vx, vy, vz, wx, wy, wz, ph, th = vals[8], vals[9], vals[10], vals[11], vals[12], vals[13], vals[14], vals[15]
    m, Ixx, Iyy, Izz, h, R, g, ka = par[0], par[1], par[2], par[3], par[4], par[5], par[6], par[7]
    # compression speeds v_i = mu_i - (vz + y_i wx - x_i wy)
    v1 = mu1 - (vz + xy[0, 1] * wx - xy[0, 0] * wy)
    v2 = mu2 - (vz + xy[1, 1] * wx - xy[1, 0] * wy)
    v3 = mu3 - (vz + xy[2, 1] * wx - xy[2, 0] * wy)
    v4 = mu4 - (vz + xy[3, 1] * wx - xy[3, 0] * wy)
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
    b3 = (
        (Ixx - Izz) * wz * wx
        + (h - R) * (m * (wy * vz - wz * vy) - Wx + ka * vx * abs(vx))
        + (vals[16] + vals[17] + vals[18] + vals[19])
    )
    u[0], u[1], u[2], u[3] = fs1, fs2, fs3, fs4
    u[4], u[5], u[6] = g1, g2, g3
    u[7], u[8], u[9], u[10] = v1, v2, v3, v4
    u[11], u[12], u[13] = b1, b2, b3
    u[14], u[15], u[16], u[17] = fs1, fs2, fs3, fs4
    if ints[3]:
        # hinge functions of the damper shape (calibration.DamperShape.basis) and g_k(v) = w_k . phi
        for k in range(4):
            v = u[7 + k]
            kc, kr = knees[k, 0], knees[k, 1]
            f0 = v if v > 0.0 else 0.0
            f1 = v if v < 0.0 else 0.0
            f2 = v - kc if v > kc else 0.0
            f3 = v + kr if v < -kr else 0.0
            phi[4 * k], phi[4 * k + 1], phi[4 * k + 2], phi[4 * k + 3] = f0, f1, f2, f3
            u[18 + k] = wts[k, 0] * f0 + wts[k, 1] * f1 + wts[k, 2] * f2 + wts[k, 3] * f3
    # -- body-parameter parts (p dG/dp): derivative-type g, value-type b (ResidualGenerator._body_ch)
    ub[0], ub[1], ub[2], ub[3], ub[4], ub[5], ub[6] = g1, -h * m * vy, (h - R) * m * vx, Ixx * wx, 0.0, 0.0, Iyy * wy
    ub[7] = m * (wx * vy - wy * vx) - Wz
    ub[8] = -h * (m * (wz * vx - wx * vz) - Wy)
    ub[9] = (h - R) * (m * (wy * vz - wz * vy) - Wx)
    ub[10], ub[11], ub[12], ub[13] = 0.0, Ixx * (wx * wz), -Iyy * (wy * wz), 0.0
    # -- the hypotheses' regressors (docs/method.md#bs1-against-the-body-channels): per hypothesis the
    # partials of (g1, g2, g3) and (b1, b2, b3) above by its channel, times the channel's value for a
    # gain, 1 for an offset, all on the low-passed body channels: a sensor fault acts on the true
    # values, and the raw values' noise, which is in the residuals too, would let a hypothesis fit
    # the residuals' own noise. The low-passes run on the held values; one restarts in its steady
    # state at its channel's value on the first tick the channel counts again (valid and finite)
    b0, lb1, lb2, a1, a2 = lp[0], lp[1], lp[2], lp[3], lp[4]
    for i in range(hyp_ch.shape[0]):
        c = hyp_ch[i]
        if not ok_in[c]:
            lp_on[i] = False
            lp_y[i] = 0.0
            continue
        xi = vals[c]
        if not lp_on[i]:  # restart in the steady state at the channel's value
            lp_on[i] = True
            lp_z[1, i] = (lb2 - a2) * xi
            lp_z[0, i] = (lb1 - a1) * xi + lp_z[1, i]
        yi = b0 * xi + lp_z[0, i]
        lp_z[0, i] = lb1 * xi - a1 * yi + lp_z[1, i]
        lp_z[1, i] = lb2 * xi - a2 * yi
        lp_y[i] = yi
    lvx, lvy, lwx, lwy, lwz, lph, lth = lp_y[0], lp_y[1], lp_y[2], lp_y[3], lp_y[4], lp_y[5], lp_y[6]
    hr = h - R
    sph_, cph = math.sin(lph), math.cos(lph)
    sth, cth_ = math.sin(lth), math.cos(lth)
    nh3 = uh.shape[0] // 2
    for k in range(5):
        # partials of (g1, g2, g3, b1, b2, b3) by channel k (vx, vy, wz, roll, pitch), and its value
        if k == 0:
            d0, d1, d2, d3, d4, d5, sc = 0.0, 0.0, hr * m, -m * lwy, -h * m * lwz, hr * 2.0 * ka * abs(lvx), lvx
        elif k == 1:
            d0, d1, d2, d3, d4, d5, sc = 0.0, -h * m, 0.0, m * lwx, 0.0, -hr * m * lwz, lvy
        elif k == 2:
            d0, d1, d2, d3 = 0.0, 0.0, 0.0, 0.0
            d4, d5, sc = (Izz - Iyy) * lwy - h * m * lvx, (Ixx - Izz) * lwx - hr * m * lvy, lwz
        elif k == 3:
            d0, d1, d2, d3, d4, d5, sc = 0.0, 0.0, 0.0, -(m * g * sph_ * cth_), h * (-m * g * cph * cth_), 0.0, lph
        else:
            d0, d1, d2 = 0.0, 0.0, 0.0
            d3, d4, d5, sc = -(m * g * cph * sth), h * (m * g * sph_ * sth), -hr * (m * g * cth_), lth
        # gain, then offset (the order of BODY_HYPOTHESES), 3 force rows each
        o = 6 * k
        uh[o], uh[o + 1], uh[o + 2], uh[o + 3], uh[o + 4], uh[o + 5] = d0 * sc, d1 * sc, d2 * sc, d0, d1, d2
        o += nh3
        uh[o], uh[o + 1], uh[o + 2], uh[o + 3], uh[o + 4], uh[o + 5] = d3 * sc, d4 * sc, d5 * sc, d3, d4, d5
    # -- the first bank: [p; q] = A u, the integral, predict, update where the derivative inputs are fresh
    _matvec(A, u, pq)
    slot = ints[0] = (ints[0] + 1) & 3
    _integrate(slot, w_ring, pq[nc:], qhist, u_int)
    for i in range(n_in):
        fresh_ok[i] = fresh[i] and ok_in[i]
    for c in range(nc):
        upd[c] = _none_missing(ddep, c, fresh_ok)
        _kalman_channel(x, c, F, K, u_int[c], pq[c], upd[c])
    # -- channel status: up while every input counts; back up: restart at [p, rate0, 0]
    settle_ticks = ints[1]
    for c in range(nc):
        okc = _none_missing(dep, c, ok_in)
        ok[c] = okc
        new[c] = okc and not was_ok[c]
        if new[c]:
            q = pq[nc + c]
            x[0, c] = pq[c]
            x[1, c] = q * rate_known[c]
            x[2, c] = 0.0
            for i in range(4):
                qhist[i, c] = q
            age[c] = 0
        was_ok[c] = okc
        age[c] = age[c] + 1 if okc else 0
        settled[c] = age[c] > settle_ticks
    for j in range(need.shape[0]):
        usable[j] = _none_missing(need, j, settled)
    # -- outputs: r, S = Smap rate, scale = Gscale [|rate|, |P F'|]
    for j in range(r.shape[0]):
        r[j] = x[1, j]
    for i in range(Smap.shape[0]):
        s = 0.0
        for c in range(nc):
            s += Smap[i, c] * x[1, c]
        S[i] = s
    ch = ints[2]
    for c in range(nc):
        absw[c] = abs(x[1, c])
    for k in range(4):
        absw[nc + k] = abs(P[k, 0] * x[1, ch] + P[k, 1] * x[1, ch + 1] + P[k, 2] * x[1, ch + 2])
    _matvec(Gscale, absw, scale)
    # -- the followers of channel 17: hypotheses (H), body parameters (Z)
    if _follow(ch, slot, w_ring, F, K, uh[:nh3], uh[nh3:], qhist_h, u_int_h, xh, upd, new, settled, was_ok):
        for j in range(3):
            for k in range(H.shape[1]):
                H[j, k] = CP[j, 0] * xh[1, 3 * k] + CP[j, 1] * xh[1, 3 * k + 1] + CP[j, 2] * xh[1, 3 * k + 2]
    else:
        H[:, :] = 0.0
    nb = xb.shape[1]
    if _follow(ch, slot, w_ring, F, K, ub[:nb], ub[nb:], qhist_b, u_int_b, xb, upd, new, settled, was_ok):
        for i in range(Zmap.shape[0]):
            s = 0.0
            for c in range(nb):
                s += Zmap[i, c] * xb[1, c]
            Z[4 + i // 3, i % 3] = s
    else:
        Z[4:, :] = 0.0
    # -- the damper-shape bank: each channel with its regressor channel's mask, state and settling
    if ints[3]:
        for c in range(g_ch.shape[0]):
            qg[c] = phi[g_phi[c]]
        _integrate(slot, w_ring, qg, qhist_g, u_int_g)
        for c in range(g_ch.shape[0]):
            src = g_ch[c]
            _kalman_channel(xg, c, F, K, u_int_g[c], pg[c], upd[src])
            if new[src]:  # its regressor channel came back up this tick: so does it (rate known: q)
                xg[0, c] = pg[c]
                xg[1, c] = qg[c]
                xg[2, c] = 0.0
                for i in range(4):
                    qhist_g[i, c] = qg[c]
        G[:] = 0.0
        for c in range(g_ch.shape[0]):
            src = g_ch[c]
            if settled[src] and was_ok[src]:
                G[g_out[c]] = g_coef[c] * xg[1, c]
