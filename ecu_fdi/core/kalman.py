"""Derivative estimation: a steady-state constant-acceleration Kalman filter, vectorised.

Model, per channel (``docs/method.md#the-filter``), state ``x = [y, y', y'']`` sampled every ``dt``::

    x_k = F x_{k-1} + B u_k + w_k,   F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],  B = [1, 0, 0]^T
    z_k = H x_k + v_k,               H = [1, 0, 0]

with ``Q = Q_discrete_white_noise(3, dt, var=q)`` (filterpy's, :func:`white_noise_q` here)
and ``R = r``. The optional known input ``u`` shifts the value state; the residual
generator uses it to fold running integrals into the filter without letting them grow
(``docs/method.md#every-term-through-the-same-filter``).

Design. The steady-state gain depends on ``q/r`` only, so every channel shares ONE gain
and every channel is the same LTI filter: terms filtered this way arrive with the same
delay (the matched-delay requirement). The calibration gives the bandwidth of the rate
estimate (``[kalman].bandwidth_hz``): the frequency where the rate estimate's gain falls
to 1/sqrt(2) of an ideal differentiator's. :func:`q_over_r_for_bandwidth` finds the
``q/r`` that gives it; :func:`steady_state` solves the filter Riccati equation with
``scipy.linalg.solve_discrete_are`` (identical to running filterpy's ``KalmanFilter`` to
convergence, checked in ``tests/test_kalman.py``).

Runtime. :class:`KalmanBank` runs N channels in one numpy update with the fixed gain,
state stored as a (3, N) array so each state component is a contiguous row. ``predict``
runs on all channels; ``update`` only where a fresh sample exists (mask). Functional
forms :func:`predict` and :func:`update` sit next to it, filterpy style.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import solve_discrete_are

from ecu_fdi.contract.errors import ConfigError

#: Bounds of the normalised process noise q/r searched by the bandwidth design (log10).
_LOG_QR_RANGE = (-24.0, 12.0)


#: scipy.optimize.brentq's default tolerances and iteration cap (:func:`brent_root`).
_BRENT_XTOL, _BRENT_RTOL, _BRENT_MAXITER = 2e-12, 4 * float(np.finfo(float).eps), 100


def brent_root(
    f: Callable[[float], float],
    a: float,
    b: float,
    xtol: float = _BRENT_XTOL,
    rtol: float = _BRENT_RTOL,
    maxiter: int = _BRENT_MAXITER,
) -> float:
    """A root of ``f`` in ``[a, b]`` by Brent's method, step for step as ``scipy.optimize.brentq``.

    The filter design searches twice with it at every start. scipy's is the reference: the
    same steps in the same IEEE arithmetic give the same root to the last bit (compared over
    many functions and over the design in ``tests/test_kalman.py``), without importing
    ``scipy.optimize`` (about 0.2 s of a start-up, 4 s in the emulated kernel). Each step keeps
    the root bracketed between the newest estimate ``x`` and a point ``xb`` of opposite sign,
    and tries inverse interpolation (secant, or inverse quadratic through the last three
    points) before falling back on bisection, Brent's rule for a step that is too long."""
    x_old, x = float(a), float(b)
    f_old, fx = float(f(x_old)), float(f(x))
    if f_old * fx > 0:
        raise ValueError("f(a) and f(b) must have different signs")
    if f_old == 0:
        return x_old
    if fx == 0:
        return x
    xb = fb = 0.0  # the bracket's other end and f there
    step_before = step = 0.0
    for _ in range(maxiter):
        if f_old != 0 and fx != 0 and (math.copysign(1.0, f_old) != math.copysign(1.0, fx)):
            xb, fb = x_old, f_old  # the sign changed: the previous point closes the bracket
            step_before = step = x - x_old
        if abs(fb) < abs(fx):  # keep the smaller |f| as the estimate
            x_old, x, xb = x, xb, x
            f_old, fx, fb = fx, fb, fx
        tol = (xtol + rtol * abs(x)) / 2
        half = (xb - x) / 2
        if fx == 0 or abs(half) < tol:
            return x
        if abs(step_before) > tol and abs(fx) < abs(f_old):
            if x_old == xb:  # two points: secant
                trial = -fx * (x - x_old) / (fx - f_old)
            else:  # three points: inverse quadratic
                s_old = (f_old - fx) / (x_old - x)
                s_b = (fb - fx) / (xb - x)
                trial = -fx * (fb * s_b - f_old * s_old) / (s_b * s_old * (fb - f_old))
            if 2 * abs(trial) < min(abs(step_before), 3 * abs(half) - tol):
                step_before, step = step, trial
            else:
                step_before = step = half
        else:
            step_before = step = half
        x_old, f_old = x, fx
        x += step if abs(step) > tol else (tol if half > 0 else -tol)
        fx = float(f(x))
    raise RuntimeError(f"Brent's method did not converge in {maxiter} iterations (last estimate {x!r})")


def white_noise_q(dt: float, var: float) -> np.ndarray:
    """The process noise of a constant-acceleration model driven by discrete white noise.

    filterpy's ``Q_discrete_white_noise(dim=3, dt, var)``, written out (the same expressions in
    the same order, so the same bits, ``tests/test_kalman.py``): importing ``filterpy`` imports
    all of it, ``scipy.stats`` included, about 0.9 s of every start-up."""
    q = [[0.25 * dt**4, 0.5 * dt**3, 0.5 * dt**2], [0.5 * dt**3, dt**2, dt], [0.5 * dt**2, dt, 1]]
    return np.array(q, dtype=float) * var


def ca_matrices(dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant-acceleration model matrices ``(F, H, B)`` for step ``dt``."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    H = np.array([[1.0, 0.0, 0.0]])
    B = np.array([[1.0], [0.0], [0.0]])
    return F, H, B


@dataclass(frozen=True, slots=True)
class SteadyState:
    """A steady-state filter design: model, noise and the converged gain and covariances."""

    dt: float
    q_over_r: float  # normalised process noise (R = 1)
    F: np.ndarray  # (3, 3) state transition
    H: np.ndarray  # (1, 3) measurement
    B: np.ndarray  # (3, 1) known-input map (value state)
    Q: np.ndarray  # (3, 3) Q_discrete_white_noise(3, dt, q/r)
    R: np.ndarray  # (1, 1) = 1
    K: np.ndarray  # (3,) steady-state gain
    P_prior: np.ndarray  # (3, 3) a-priori covariance (Riccati solution)
    P_post: np.ndarray  # (3, 3) a-posteriori covariance

    @property
    def closed_loop(self) -> np.ndarray:
        """A = (I - K H) F: the posterior recursion x_k = A x_{k-1} + K z_k."""
        return (np.eye(3) - np.outer(self.K, self.H[0])) @ self.F

    def response(self, freq_hz: np.ndarray | float) -> np.ndarray:
        """Complex frequency response from the measurement to the posterior state.

        Returns shape (..., 3): value, rate and acceleration estimate per unit input
        ``z = exp(j w t)``, i.e. ``(I - A e^{-j w dt})^{-1} K``.
        """
        f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
        zinv = np.exp(-2j * np.pi * f * self.dt)
        # One batched 3x3 solve per frequency: (I - A z^-1) x = K
        lhs = np.eye(3) - self.closed_loop[None, :, :] * zinv[:, None, None]
        rhs = np.broadcast_to(self.K.astype(complex), (f.size, 3))[..., None]
        out = np.linalg.solve(lhs, rhs)[..., 0]
        return out.reshape(np.shape(freq_hz) + (3,))

    def rate_gain(self, freq_hz: np.ndarray | float) -> np.ndarray:
        """|rate estimate| / |ideal derivative| at ``freq_hz`` (1 at low frequency)."""
        f = np.asarray(freq_hz, dtype=float)
        return np.abs(self.response(f)[..., 1]) / (2.0 * np.pi * f)

    def rate_delay(self, freq_hz: float) -> float:
        """Delay (s) of the rate estimate relative to the true derivative at ``freq_hz``."""
        w = 2.0 * np.pi * freq_hz
        phase = np.angle(self.response(freq_hz)[1] / (1j * w))
        return float(-phase / w)

    def bandwidth_hz(self) -> float:
        """Frequency where the rate estimate falls to 1/sqrt(2) of the ideal derivative."""
        nyq = 0.5 / self.dt
        f = np.geomspace(nyq * 1e-6, nyq * 0.999, 4000)
        g = self.rate_gain(f)
        below = np.nonzero(g < 1.0 / math.sqrt(2.0))[0]
        if below.size == 0:
            return nyq
        i = int(below[0])
        if i == 0:
            return float(f[0])
        return brent_root(lambda x: float(self.rate_gain(x)) - 1.0 / math.sqrt(2.0), f[i - 1], f[i])

    def settling_time(self, tol: float = 1e-3) -> float:
        """Time (s) for the slowest closed-loop mode to decay by the factor ``tol``.

        An initial-state error decays like ``rho^k`` with ``rho`` the spectral radius of
        ``A = (I - K H) F``; this is the time the residual generator must wait after a
        (re)initialisation before trusting a rate estimate.
        """
        rho = float(np.max(np.abs(np.linalg.eigvals(self.closed_loop))))
        return math.log(tol) / math.log(rho) * self.dt


def steady_state(dt: float, q_over_r: float) -> SteadyState:
    """Steady-state Kalman design for the constant-acceleration model.

    The a-priori covariance solves the filter DARE
    ``P = F P F' - F P H' (H P H' + R)^-1 H P F' + Q``.
    """
    F, H, B = ca_matrices(dt)
    Q = white_noise_q(dt, q_over_r)
    R = np.array([[1.0]])
    # P = F P F' + Q - F P H' (H P H' + R)^-1 H P F'  (prior covariance of the converged filter)
    P_prior = solve_discrete_are(F.T, H.T, Q, R)
    # K = P H' (H P H' + R)^-1  (steady-state Kalman gain)
    S = H @ P_prior @ H.T + R
    K = (P_prior @ H.T / S[0, 0])[:, 0]
    # P+ = (I - K H) P-  (posterior covariance)
    P_post = (np.eye(3) - np.outer(K, H[0])) @ P_prior
    return SteadyState(dt, q_over_r, F, H, B, Q, R, K, P_prior, 0.5 * (P_post + P_post.T))


@lru_cache(maxsize=32)
def q_over_r_for_bandwidth(dt: float, bandwidth_hz: float) -> float:
    """The q/r whose steady-state filter has the rate bandwidth ``bandwidth_hz`` (cached: a
    pure function of two numbers, and a root search over frequency responses)."""
    nyq = 0.5 / dt
    if not 0.0 < bandwidth_hz < 0.25 * nyq:
        raise ConfigError(
            f"[kalman].bandwidth_hz: expected 0 < bandwidth < {0.25 * nyq:g} Hz (a quarter of the "
            f"Nyquist frequency at {1.0 / dt:g} Hz), got {bandwidth_hz}"
        )

    def err(log_qr: float) -> float:
        return math.log(steady_state(dt, 10.0**log_qr).bandwidth_hz() / bandwidth_hz)

    lo, hi = _LOG_QR_RANGE
    return 10.0 ** brent_root(err, lo, hi, xtol=1e-10)


def design(dt: float, bandwidth_hz: float) -> SteadyState:
    """Steady-state design for a rate bandwidth in Hz at step ``dt`` (``[kalman]`` table)."""
    return steady_state(dt, q_over_r_for_bandwidth(dt, bandwidth_hz))


# -- functional forms (one channel or many; state shape (3,) or (3, N)) -------------------


def predict(x: np.ndarray, F: np.ndarray, u: np.ndarray | float | None = None) -> np.ndarray:
    """Prior state: ``x = F x + B u`` with ``B = [1, 0, 0]'`` (u shifts the value)."""
    # x- = F x+ (+ B u): constant-acceleration propagation over dt
    x = F @ x
    if u is not None:
        x[0] = x[0] + u
    return x


def update(x: np.ndarray, z: np.ndarray | float, K: np.ndarray) -> np.ndarray:
    """Posterior state with the fixed gain: ``x = x + K (z - H x)``."""
    # x+ = x- + K (z - H x-): correct value, rate and acceleration by the innovation
    return x + np.multiply.outer(K, z - x[0])


# -- runtime -----------------------------------------------------------------------------


class KalmanBank:
    """N channels of the same steady-state filter, one in-place numpy update per step.

    ``x`` is (3, N): rows value, rate, acceleration. All calls work in place on
    preallocated buffers (a few numpy calls per step, whatever N).
    """

    __slots__ = ("design", "n", "x", "_F", "_k", "_tmp", "_innov", "_stale")

    def __init__(self, design: SteadyState, n: int):
        self.design = design
        self.n = n
        self.x = np.zeros((3, n))
        self._F = np.ascontiguousarray(design.F)
        self._k = design.K.reshape(3, 1).copy()
        self._tmp = np.empty((3, n))
        self._innov = np.empty(n)
        self._stale = np.empty(n, dtype=bool)

    @property
    def value(self) -> np.ndarray:
        return self.x[0]

    @property
    def rate(self) -> np.ndarray:
        return self.x[1]

    def reset(self, value: np.ndarray | float = 0.0, where: np.ndarray | None = None) -> None:
        """Re-initialise to ``[value, 0, 0]`` (all channels, or those selected by ``where``)."""
        if where is None:
            self.x[0] = value
            self.x[1:] = 0.0
        else:
            np.copyto(self.x[0], value, where=where)
            self.x[1, where] = 0.0
            self.x[2, where] = 0.0

    def predict(self, u: np.ndarray | None = None) -> None:
        """All channels: ``x = F x + B u`` (u (N,) adds to the value, or None)."""
        # x- = F x+ : value += dt rate + dt^2/2 acc, rate += dt acc (constant acceleration)
        np.matmul(self._F, self.x, out=self._tmp)
        np.copyto(self.x, self._tmp)
        if u is not None:
            # y- += u  (known input on the value state)
            self.x[0] += u

    def update(self, z: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Channels with a fresh sample: ``x = x + K (z - H x)``; others keep the prior."""
        e = self._innov
        # e = z - H x-  (innovation)
        np.subtract(z, self.x[0], out=e)
        if mask is not None:
            # no fresh sample: zero innovation, the channel keeps its prediction
            np.logical_not(mask, out=self._stale)
            np.copyto(e, 0.0, where=self._stale)
        # x+ = x- + K e
        np.multiply(self._k, e, out=self._tmp)
        self.x += self._tmp
