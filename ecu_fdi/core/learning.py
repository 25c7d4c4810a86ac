"""Per-car baseline: learn Ks1..Ks4, Bs1..Bs4 and, where the drive identifies them, m, Ixx, Iyy.

A production car differs from its model's calibration (springs a few %, dampers up to
10 %, the body by its options), and those differences are far beyond ``theta_min``. So
each car is learned once, over healthy driving, from the same residuals the diagnoser
tests (``docs/method.md#baseline-learning``):

    Res_i   = S_ii theta_Ks_i + e_i                              i = 1..4 (each spring alone)
    Res5..7 = S_Bs theta_Bs + Z theta_body + e                   (dampers and body jointly)

where theta are the relative deviations of the car from the calibration's ``[vehicle]``.
The residuals are exactly linear in them, so least squares on the matched residuals is
unbiased. The samples are weighted by the residual noise model: 1 / (sigma_j^2 nu_j) with
the calibration's ``[evaluation].sigma`` floor and an online noise level nu_j (the
Huber-clipped mean square of the fit error, as the evaluator's), and the information is
divided by ``corr_ticks`` (the coloured noise). A weak prior (``[evaluation].id_prior``)
keeps unexcited parameters at the nominal value; it does not count as information.

``progress()`` is the information gathered over the information needed for the target
1-sigma (``[learning]``); a parameter is *identified* when it reaches 1. :func:`implausible`
lists learned values beyond the production tolerance. Pure: no I/O, no clock.

**Nonlinear dampers.** With a ``[vehicle.damper]`` shape in the calibration the damper
force is Bs_k g_k(v) = Bs_k w_k . phi(v), phi the shape's hinge functions
(``DamperShape.basis``), and the learning fits the characteristic itself: the unknowns of
the damper group are the changes delta_kb of the 16 weights (plus the body), with the
generator's matched regressors ``ResidualSample.G``:

    Res5..7 = sum_kb G_kb delta_kb + Z theta_body + e

The learned curve Bs_k (w_k + delta_k) . phi is then normalised again (Bs_k: the mean
low-speed rate, ``DamperShape``): theta_Bs_k = (delta_k0 + delta_k1) / 2, whose information
is that of this combination; the learned slopes are reported in ``LearnResult.shape``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ecu_fdi.core.calibration import SHAPE_SLOPES, Calibration, DamperShape, VehicleNominal
from ecu_fdi.core.residuals import BODY_PARAMS, ResidualSample

#: Learned parameters, in array order.
PARAMS: tuple[str, ...] = ("Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4", *BODY_PARAMS)
N_PARAMS = len(PARAMS)
_HUBER_K = 3.0

#: what each parameter needs the drive to contain (for the "not enough excitation" message)
_EXCITATION = {
    "Ks": "on a class B-C road",
    "Bs": "on a class B-C road with cornering",
    "m": "on a class B-C road",
    "Ixx": "on a class B-C road with cornering",
    "Iyy": "on a class B-C road with braking and accelerating",
}


def _kind(name: str) -> str:
    return name[:2] if name[:2] in ("Ks", "Bs") else name


@dataclass(frozen=True, slots=True)
class LearnResult:
    """What the learning found: per parameter (``PARAMS`` order) the learned absolute value,
    its relative 1-sigma, whether it is identified, and the fraction of the information
    needed that the drive gave."""

    names: tuple[str, ...]
    value: np.ndarray  # (11,) learned absolute value (the nominal one where not identified)
    rel_sigma: np.ndarray  # (11,) relative 1-sigma of the learned value (of the estimate, identified or not)
    identified: np.ndarray  # (11,) bool
    progress: np.ndarray  # (11,) information gathered / needed, in [0, 1]
    theta: np.ndarray  # (11,) estimated relative deviation from the nominal value
    nominal: np.ndarray  # (11,) the calibration's values the deviations refer to
    driven_s: float  # seconds of usable data
    minutes_left: np.ndarray  # (11,) about how many more minutes of such driving each needs (0 when identified)
    tolerance: np.ndarray  # (11,) production tolerance (relative) of each parameter ([learning].plausible_*)
    z: float = 3.0  # [uncertainty].z: a parameter not identified is known to its tolerance / z (1-sigma)
    floor: np.ndarray | None = None  # (11,) least relative 1-sigma written to [uncertainty] ([learning].sigma_floor_Bs)
    # with a [vehicle.damper] shape: per corner the learned slopes (compression, rebound, compression_high,
    # rebound_high) relative to the learned Bs (normalised: (compression + rebound) / 2 = 1), and their 1-sigma
    shape: np.ndarray | None = None  # (4, 4)
    shape_sigma: np.ndarray | None = None  # (4, 4)

    @property
    def complete(self) -> bool:
        """Springs and dampers all identified (the body parameters are optional)."""
        return bool(self.identified[:8].all())

    def vehicle(self, base: VehicleNominal) -> VehicleNominal:
        """``base`` with the identified parameters learned (the others keep their ``base`` values)."""
        val = dict(zip(self.names, self.value, strict=True))
        ok = dict(zip(self.names, self.identified, strict=True))

        def pick(name: str, old: float) -> float:
            return float(val[name]) if ok[name] else float(old)

        return dataclasses.replace(
            base,
            Ks=tuple(pick(f"Ks{i + 1}", base.Ks[i]) for i in range(4)),
            Bs=tuple(pick(f"Bs{i + 1}", base.Bs[i]) for i in range(4)),
            m=pick("m", base.m),
            Ixx=pick("Ixx", base.Ixx),
            Iyy=pick("Iyy", base.Iyy),
            damper=self.damper(base.damper),
        )

    def damper(self, base: DamperShape | None) -> DamperShape | None:
        """``base`` with the learned slopes of every identified damper (the others keep ``base``'s)."""
        if self.shape is None or base is None:
            return base
        slopes = {name: list(getattr(base, name)) for name in SHAPE_SLOPES}
        for k in range(4):
            if not self.identified[4 + k]:
                continue
            for b, name in enumerate(SHAPE_SLOPES):
                slopes[name][k] = float(self.shape[k, b])
            slopes["rebound"][k] = 2.0 - slopes["compression"][k]  # the normalisation, exactly
        return dataclasses.replace(base, **{name: tuple(v) for name, v in slopes.items()})

    def uncertainty(self) -> dict[str, float | list[float]]:
        """Relative 1-sigma per parameter for the calibration's ``[uncertainty]`` table: the learned
        sigma where identified, else the production tolerance over z (the value stays nominal)."""
        sig = np.where(self.identified, self.rel_sigma, np.maximum(self.rel_sigma, self.tolerance / self.z))
        if self.floor is not None:
            sig = np.maximum(sig, self.floor)  # [learning].sigma_floor_Bs: the dampers' known bias
        sig = np.minimum(sig, 0.49)
        return {
            "Ks": [float(s) for s in sig[0:4]],
            "Bs": [float(s) for s in sig[4:8]],
            **{name: float(sig[8 + i]) for i, name in enumerate(BODY_PARAMS)},
        }

    def messages(self) -> list[str]:
        """One line per parameter that lacks information (empty when all are identified)."""
        out = []
        for k, name in enumerate(self.names):
            if self.identified[k]:
                continue
            pct = 100.0 * float(self.progress[k])
            how = _EXCITATION[_kind(name)]
            left = self.minutes_left[k]
            if math.isfinite(left):
                out.append(
                    f"{name}: {pct:.0f} % of the information needed; drive about {max(1, math.ceil(left))} "
                    f"more minutes {how}"
                )
            else:
                out.append(f"{name}: {pct:.0f} % of the information needed; no excitation yet: drive {how}")
        return out

    @property
    def message(self) -> str:
        """The human message: what is still missing, or that every spring and damper is learned."""
        lines = self.messages()
        if not lines:
            return "baseline complete: every parameter identified"
        return "not enough excitation: " + "; ".join(lines)


def implausible(result: LearnResult, base: VehicleNominal) -> list[str]:
    """Learned (identified) parameters beyond the production tolerance of ``base``'s nominal ones,
    as texts like ``"Ks2 -18 %"``."""
    nominal = {
        **{f"Ks{i + 1}": base.Ks[i] for i in range(4)},
        **{f"Bs{i + 1}": base.Bs[i] for i in range(4)},
        "m": base.m,
        "Ixx": base.Ixx,
        "Iyy": base.Iyy,
    }
    out = []
    for k, name in enumerate(result.names):
        if not result.identified[k]:
            continue
        dev = float(result.value[k]) / nominal[name] - 1.0
        if abs(dev) > result.tolerance[k]:
            out.append(f"{name} {100.0 * dev:+.0f} %")
    if result.shape is not None:
        # a learned characteristic must stay a damper: every slope positive (F v >= 0)
        for k in range(4):
            if not result.identified[4 + k]:
                continue
            for b, slope in enumerate(SHAPE_SLOPES):
                if not 0.0 < result.shape[k, b] <= 5.0:
                    out.append(f"Bs{k + 1} {slope} slope {result.shape[k, b]:+.2f}")
    return out


class BaselineLearner:
    """Least squares of the car's deviations from the calibration over healthy driving.

    ``step(sample)`` once per tick with the residual generator's sample (computed with the
    calibration's ``[vehicle]``); the samples are folded in blocks of ``[evaluation].decision_s``.
    """

    def __init__(self, cal: Calibration) -> None:
        self.cal = cal
        ev, lc = cal.evaluation, cal.learning
        self.dt = cal.ecu.dt
        self.B = max(1, int(ev.decision_s / self.dt + 1e-9))
        self.sigma2 = np.asarray(ev.sigma, dtype=float) ** 2
        self.gamma = np.asarray(ev.corr_ticks, dtype=float)
        self.prior_info = 1.0 / ev.id_prior**2
        self.n_tau = max(1.0, lc.noise_tau_s / self.dt)
        self.n_warm = max(1.0, ev.sigma_warmup_s / self.dt)  # the noise level must have seen this much first
        v = cal.vehicle
        self.nominal = np.array([*v.Ks, *v.Bs, v.m, v.Ixx, v.Iyy], dtype=float)
        self.target = np.array([lc.target_sigma_Ks] * 4 + [lc.target_sigma_Bs] * 4 + [lc.target_sigma_body] * 3)
        self.floor = np.array([0.0] * 4 + [lc.sigma_floor_Bs] * 4 + [0.0] * 3)
        self.tolerance = np.array(
            [lc.plausible_Ks] * 4 + [lc.plausible_Bs] * 4 + [lc.plausible_m, lc.plausible_Ixx, lc.plausible_Iyy]
        )
        self.z = cal.uncertainty.z
        B = self.B
        self._r = np.zeros((B, 7))
        self._S = np.zeros((B, 7, 8))
        self._Z = np.zeros((B, 7, 3))
        self._u = np.zeros((B, 7), dtype=bool)
        # a damper shape: the damper group learns its 16 weights (corner-major) instead of 4 scales
        d = self.shape = v.damper
        if d is not None:
            self.w = np.array(d.weights(), dtype=float)  # (4, 4)
            self._G = np.zeros((B, 3, 16))
            # theta_Bs_k = (delta_k0 + delta_k1) / 2: the rows of this map
            self._bs_map = np.zeros((4, 16 + 3))
            for k in range(4):
                self._bs_map[k, 4 * k : 4 * k + 2] = 0.5
            self._scale_map = np.zeros((19, 7))
            self._scale_map[16:, 4:] = np.eye(3)
        self.n_d = 19 if d is not None else 7
        self.reset()

    def reset(self) -> None:
        """Forget everything learned."""
        self.i = 0
        self.ticks = 0  # ticks with a usable residual
        self.As = np.zeros(4)  # spring information sum w x^2 (before / gamma)
        self.bs = np.zeros(4)
        self.Ad = np.zeros((self.n_d, self.n_d))  # dampers + body: [Bs1..Bs4 or delta (16), m, Ixx, Iyy]
        self.bd = np.zeros(self.n_d)
        self.theta_d = np.zeros(self.n_d)  # the damper group's unknowns
        self.cov_d = np.eye(self.n_d) / self.prior_info
        self.nu_est = np.ones(7)
        self.n_seen = np.zeros(7)
        self.theta = np.zeros(N_PARAMS)
        self._info = np.zeros(N_PARAMS)

    def step(self, sample: ResidualSample) -> None:
        i = self.i
        self._r[i] = sample.r
        self._S[i] = sample.S
        self._Z[i] = sample.Z
        self._u[i] = sample.usable
        if self.shape is not None:
            if sample.G is None:
                raise ValueError("BaselineLearner: the calibration has a damper shape, the sample no G")
            self._G[i] = sample.G.reshape(3, 16)
        self.i = i + 1
        if self.i == self.B:
            self.i = 0
            self._block()

    def _block(self) -> None:
        u = self._u & np.isfinite(self._r)
        if not u.any():
            return
        self.ticks += int(u.any(axis=1).sum())
        R = np.where(u, self._r, 0.0)
        xs = np.where(u[:, :4], np.diagonal(self._S[:, :4, :4], axis1=1, axis2=2), 0.0)  # (B, 4) spring regressors
        if self.shape is None:
            X = np.concatenate([self._S[:, 4:, 4:], self._Z[:, 4:, :]], axis=2)  # (B, 3, 7)
        else:
            X = np.concatenate([self._G, self._Z[:, 4:, :]], axis=2)  # (B, 3, 19)
        X = np.where(u[:, 4:, None], X, 0.0)
        # fit error with the current estimate, normalised by the noise floor: the online noise level.
        # The weights depend on it per block only, never on a sample's own error (that would bias
        # the estimate towards the current one)
        pred = np.concatenate([xs * self.theta[:4], np.einsum("bjk,k->bj", X, self.theta_d)], axis=1)
        e2 = (R - pred) ** 2 / self.sigma2
        nu = np.maximum(self.nu_est, 1.0)
        w = u / (self.sigma2 * nu * self.gamma)  # information weight of each sample
        # online noise level (clipped mean of the normalised square error, exponential memory)
        n = u.sum(axis=0)
        clip = np.minimum(e2, _HUBER_K**2 * nu) * u
        self.n_seen += n
        n_eff = np.clip(self.n_seen, 1.0, self.n_tau)
        self.nu_est += (clip.sum(axis=0) / _HUBER_CONSISTENCY - n * self.nu_est) / n_eff
        warm = (self.n_seen - n) >= self.n_warm  # before that, the level that weights them is not yet known
        w = w * warm
        # springs: one regressor each
        ws = w[:, :4]
        self.As += (ws * xs * xs).sum(axis=0)
        self.bs += (ws * xs * R[:, :4]).sum(axis=0)
        # dampers and body jointly
        wd = w[:, 4:, None] * X
        self.Ad += np.einsum("bjk,bjl->kl", wd, X)
        self.bd += np.einsum("bjk,bj->k", wd, R[:, 4:])
        self._solve()

    def _solve(self) -> None:
        P = self.As + self.prior_info
        self.theta[:4] = self.bs / P
        self._info[:4] = self.As
        cov = self.cov_d = np.linalg.inv(self.Ad + self.prior_info * np.eye(self.n_d))
        self.theta_d = cov @ self.bd
        if self.shape is None:
            self.theta[4:] = self.theta_d
            # information of the data alone: 1/var of the marginal, less the prior's share
            self._info[4:] = np.maximum(1.0 / np.diag(cov) - self.prior_info, 0.0)
            return
        # the dampers' values: the normalisation theta_Bs_k = (delta_k0 + delta_k1) / 2; the body as it is
        self.theta[4:8] = self._bs_map @ self.theta_d
        self.theta[8:] = self.theta_d[16:]
        # information: that of a uniform scaling of each damper's learned curve (what theta means in the
        # tests) and of the body, jointly, the shape held at its estimate: T maps (scales, body) to the
        # 19 unknowns, delta_k = s_k (w_k + delta_k)
        T = self._scale_map
        T[:16, :4] = 0.0
        wl = self.w + self.theta_d[:16].reshape(4, 4)
        for k in range(4):
            T[4 * k : 4 * k + 4, k] = wl[k]
        cov_s = np.linalg.inv(T.T @ self.Ad @ T + self.prior_info * np.eye(7))
        self._info[4:] = np.maximum(1.0 / np.diag(cov_s) - self.prior_info, 0.0)

    def progress(self) -> np.ndarray:
        """(11,) per parameter in [0, 1]: information gathered over the information needed
        to reach its target 1-sigma."""
        return np.clip(self._info * self.target**2, 0.0, 1.0)

    def result(self) -> LearnResult:
        info = self._info
        prog = self.progress()
        identified = prog >= 1.0
        sig_theta = 1.0 / np.sqrt(info + self.prior_info)
        value_all = self.nominal * (1.0 + self.theta)
        value = np.where(identified, value_all, self.nominal)
        rel_sigma = sig_theta / np.maximum(1.0 + self.theta, 1e-6)
        shape, shape_sigma = self._shape_result()
        driven = self.ticks * self.dt
        rate = info / driven if driven > 0 else np.zeros(N_PARAMS)  # information per second
        need = 1.0 / self.target**2
        with np.errstate(divide="ignore", invalid="ignore"):
            left = np.where(identified, 0.0, np.where(rate > 0, (need - info) / rate / 60.0, np.inf))
        return LearnResult(
            names=PARAMS,
            value=value,
            rel_sigma=rel_sigma,
            identified=identified,
            progress=prog,
            theta=self.theta.copy(),
            nominal=self.nominal.copy(),
            driven_s=driven,
            minutes_left=left,
            tolerance=self.tolerance.copy(),
            floor=self.floor.copy(),
            z=self.z,
            shape=shape,
            shape_sigma=shape_sigma,
        )

    def _shape_result(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The learned slopes relative to the learned Bs, per corner, and their 1-sigma (None without a shape)."""
        if self.shape is None:
            return None, None
        # weights of the learned curve relative to the nominal Bs: w + delta; as slopes (c, r, c_high, r_high)
        wl = self.w + self.theta_d[:16].reshape(4, 4)
        to_slopes = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [1.0, 0, 1.0, 0], [0, 1.0, 0, 1.0]])
        scale = 1.0 + self.theta[4:8]  # the learned Bs over the nominal one
        shape = (wl @ to_slopes.T) / np.maximum(scale, 1e-6)[:, None]
        cov = self.cov_d[:16, :16]
        sigma = np.zeros((4, 4))
        for k in range(4):
            ck = cov[4 * k : 4 * k + 4, 4 * k : 4 * k + 4]
            sigma[k] = np.sqrt(np.maximum(np.einsum("bi,ij,bj->b", to_slopes, ck, to_slopes), 0.0)) / max(
                scale[k], 1e-6
            )
        return shape, sigma


def _huber_consistency(k: float) -> float:
    """E[min(Z^2, k^2)] for a standard normal Z."""
    from math import erf, exp, pi, sqrt

    cdf = 0.5 * (1.0 + erf(k / sqrt(2.0)))
    pdf = exp(-0.5 * k * k) / sqrt(2.0 * pi)
    return (2.0 * cdf - 1.0) - 2.0 * k * pdf + 2.0 * k * k * (1.0 - cdf)


_HUBER_CONSISTENCY = _huber_consistency(_HUBER_K)
