"""Residual evaluation: the windowed test of each residual, its noise level, identification.

Per tick, from ``ecu_fdi.core.residuals``: ``r`` (7,) Res1..Res7, ``S`` (7, 8) with
``r ~ S theta`` for relative changes theta of Ks1..Ks4, Bs1..Bs4, ``usable`` (7,) and
``scale`` (7,). Each residual is tested over several sliding windows by least squares on
its faults' regressors and a GLR statistic; it alarms only when the change is both
significant and relevant (``theta_min``), and a residual without enough excitation is
*not completed*, never passed. The noise level is estimated online above the calibrated
floor. Identification is least squares of the implicated changes since the test started
failing, the four dampers jointly. The reasons and every rule: ``docs/method.md#evaluation``
and ``docs/method.md#identification``. One tick of Evaluator + Isolator + Dem with the
monitor rules is :class:`ecu_fdi.core.diagnostics.Diagnostics`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri, ndtr

from ecu_fdi.contract.errors import FdiError
from ecu_fdi.contract.names import COMPONENTS, RESIDUALS
from ecu_fdi.core.calibration import Calibration
from ecu_fdi.core.sequential import SequentialTests
from ecu_fdi.core.signature import FSM

N_RES, N_COMP = len(RESIDUALS), len(COMPONENTS)
N_BODY = 3  # m, Ixx, Iyy (ecu_fdi.core.residuals.BODY_PARAMS)
_NAN7 = np.full(N_RES, np.nan)


class EvaluationError(FdiError):
    """Inputs of the evaluator with the wrong shape."""


@dataclass(frozen=True, slots=True)
class EvalResult:
    """The evaluation of one tick."""

    alarms: np.ndarray  # (7,) bool: the residual's test fails
    completed: np.ndarray  # (7,) bool: False = not completed (no verdict this tick)
    thresholds: np.ndarray  # (7,) displayed adaptive threshold, residual units
    stat: (
        np.ndarray
    )  # (7,) T / critical value of the most significant complete window (>1: significant), NaN if not completed
    estimates: np.ndarray  # (8,) identified relative change, NaN outside an identification
    est_sigma: np.ndarray  # (8,) its standard deviation, NaN outside an identification
    id_ready: np.ndarray  # (8,) bool: the identification has at least id_min_s of data
    component_completed: np.ndarray  # (8,) bool: every residual of the component completed with it excited
    sigma_reach: np.ndarray | None = (
        None  # (8,) the sigma the identification reaches over id_window_max_s at this excitation
    )
    version: int = 0  # changes whenever any field other than the thresholds changes (cheap change detection)
    seq: SequentialTests | None = None  # the sequential tests (evidence over minutes), None when disabled


def _chi2_isf(alpha: float, dof: int) -> float:
    """The chi-square critical value exceeded with probability ``alpha``, as ``scipy.stats``'s
    ``chi2`` gives it: it computes it with ``scipy.special.chdtri``, so the value is the same bit
    for bit without importing ``scipy.stats`` (about 0.8 s of every start-up, 13 s in the
    emulated kernel)."""
    return float(chdtri(dof, alpha))


def _huber_consistency(k: float) -> float:
    """E[min(Z^2, k^2)] for a standard normal Z: the bias of the clipped variance mean.

    The standard normal's cdf, sf and pdf as ``scipy.stats`` computes them (``ndtr``, and the
    pdf over an array, whose exp can differ from the scalar one in the last bit)."""
    pdf = float((np.exp(-(np.array([k]) ** 2) / 2.0) / np.sqrt(2 * np.pi))[0])
    return float((2.0 * ndtr(k) - 1.0) - 2.0 * k * pdf + 2.0 * k * k * ndtr(-k))


class Evaluator:
    """Residual tests, noise estimation and identification (``docs/method.md#evaluation``).

    Block processing keeps the per-tick cost to a few array writes: every tick's sample
    is stored, and every ``decision_s`` (B ticks) the block is folded into the window sums
    and the tests, the noise estimate and the identification are updated at once. Between
    two updates the verdicts are held, except that a residual that stops being usable is
    not completed (and not alarmed) from that very tick on.

    Parameter uncertainty (``docs/method.md#parameter-uncertainty-in-the-tests``):
    :meth:`set_uncertainty` gives the bound of each parameter's relative error (Ks1..Bs4,
    and m, Ixx, Iyy); a window's relevance limit of each estimated change then grows by the
    bias those errors can cause in that window. The body-parameter part needs the matched
    sensitivities ``Z`` of the residuals, which :meth:`feed_body` hands over before
    :meth:`step` at each tick. Zero by default: the verdicts are then bit for bit those
    without it.
    """

    def __init__(self, cal: Calibration, fsm: np.ndarray = FSM) -> None:
        cfg = self.cfg = cal.evaluation
        dt = self.dt = cal.ecu.dt
        fsm = self.fsm = np.asarray(fsm, dtype=bool)
        if fsm.shape != (N_RES, N_COMP) or fsm.sum(axis=1).max() > 2:
            raise EvaluationError(
                f"fault signature matrix: expected ({N_RES}, {N_COMP}) with at most 2 faults per "
                f"residual, got shape {fsm.shape}"
            )
        # -- row structure: the (up to 2) components of each residual, in slots 0 and 1
        self.comp_idx = np.zeros((N_RES, 2), dtype=np.intp)
        self.slot_valid = np.zeros((N_RES, 2), dtype=bool)
        for j in range(N_RES):
            ks = np.flatnonzero(fsm[j])
            self.comp_idx[j, : len(ks)] = ks
            self.slot_valid[j, : len(ks)] = True
        self.flat = np.arange(N_RES)[:, None] * N_COMP + self.comp_idx  # into S.ravel()
        # dampers: the components of the residuals that hold two faults (identified jointly)
        shared = fsm[fsm.sum(axis=1) > 1].any(axis=0)
        # regressor -> compression speed: x = v for a spring, x = Bs_k v for a damper (docs/method.md#sensitivities)
        unit_comp = np.array([cal.vehicle.Bs[int(c[2:]) - 1] if c.startswith("Bs") else 1.0 for c in COMPONENTS])
        self.inv_unit2 = np.where(self.slot_valid, 1.0 / unit_comp[self.comp_idx] ** 2, 0.0)
        self.vmin2 = cfg.min_speed_rms**2
        self.theta_min = np.asarray(cfg.theta_min, dtype=float)
        self.tmin_slot = np.where(self.slot_valid, self.theta_min[self.comp_idx], 0.0)
        self.inv_tmin_slot = np.where(self.slot_valid, 1.0 / np.maximum(self.tmin_slot, 1e-12), 0.0)
        # -- blocks, windows (in blocks) and critical values (Bonferroni over the windows)
        self.B = max(1, int(cfg.decision_s / dt + 1e-9))
        self.Nb = np.array([max(1, int(round(w / (dt * self.B)))) for w in cfg.windows_s], dtype=np.intp)
        self.N = self.Nb * self.B  # window lengths in ticks
        self.n_win = len(self.Nb)
        self.NBmax = int(self.Nb.max())
        a = cfg.alpha / self.n_win
        self.crit = np.array([[np.inf, _chi2_isf(a, 1), _chi2_isf(a, 2)]] * self.n_win)
        self.fill = cfg.min_fill * self.N.astype(float)
        self._win_rows = np.arange(self.n_win)[:, None]
        self._cols = np.arange(N_RES)
        # -- noise model
        self.sigma2 = np.asarray(cfg.sigma, dtype=float) ** 2
        self.kappa2 = np.asarray(cfg.model_uncertainty, dtype=float) ** 2
        self._kappa = bool(self.kappa2.any())
        self.gamma = np.asarray(cfg.corr_ticks, dtype=float)
        self.n_tau = max(1, int(cfg.sigma_tau_s / dt))
        self.n_warm = int(cfg.sigma_warmup_s / dt + 1e-9) if cfg.sigma_online else 0
        self.inv_huber_bias = 1.0 / _huber_consistency(cfg.huber_k)
        self.huber_clip = cfg.huber_k**2  # w e^2 is clipped at huber_k^2 times the current level
        # -- identification: one group per spring residual, one group for the dampers (joint)
        self.damper_rows = np.flatnonzero((fsm & shared).any(axis=1))
        self.damper_comp = np.flatnonzero(shared)
        self.spring_rows = np.flatnonzero(~(fsm & shared).any(axis=1))
        self.spring_comp = self.comp_idx[self.spring_rows, 0]
        if (fsm[self.spring_rows].sum(axis=1) != 1).any():
            raise EvaluationError("fault signature matrix: expected one fault per residual outside the damper group")
        self._damper_block = np.ix_(np.arange(self.B), self.damper_rows, self.damper_comp)
        self.n_groups = len(self.spring_rows) + 1
        self.id_cap = max(1, int(cfg.id_window_max_s / dt))
        self.id_lam_block = (1.0 - 1.0 / self.id_cap) ** self.B  # exponential memory once capped
        self.id_min = max(1, int(cfg.id_min_s / dt + 1e-9))
        self.id_hold = int(cfg.id_hold_s / dt + 1e-9)
        self.id_settle = int(cfg.id_settle_s / dt + 1e-9)
        self.id_reanchor = max(1, int(cfg.id_reanchor_s / dt + 1e-9))
        # consistency of the latest data with the estimate: chi-square critical value per dof
        self.cons_crit = np.array([1.0, _chi2_isf(cfg.id_consistency_alpha, 1), _chi2_isf(cfg.id_consistency_alpha, 2)])
        self.prior_info = 1.0 / cfg.id_prior**2
        self.prior_eye = self.prior_info * np.eye(len(self.damper_comp))
        self.gamma_d = float(self.gamma[self.damper_rows].mean())
        # component -> its (row, slot) pairs, padded with a pointer to a constant True
        pairs = [
            [j * 2 + s for j in range(N_RES) for s in range(2) if self.slot_valid[j, s] and self.comp_idx[j, s] == k]
            for k in range(N_COMP)
        ]
        width = max(len(p) for p in pairs)
        self.comp_pairs = np.array([p + [N_RES * 2] * (width - len(p)) for p in pairs], dtype=np.intp)
        self.comp_rows = fsm.T.copy()  # (8, 7) residuals of each component
        self._vr, self._vs = np.nonzero(self.slot_valid)  # valid (row, slot) pairs and their component
        self._vc = self.comp_idx[self._vr, self._vs]
        self.delta_comp = np.zeros(N_COMP)
        self.delta_body = np.zeros(N_BODY)
        self._unc_comp = self._unc_body = False
        self.dslot = np.zeros((N_RES, 2))  # delta of each row's slot components
        self.body_rows = np.zeros(N_RES, dtype=bool)
        self.body_rows[self.damper_rows] = True  # the rows Z reaches
        # the sequential tests (ecu_fdi.core.sequential) fed from the same blocks
        scfg = cal.sequential
        self.seq = (
            SequentialTests(scfg, dt * self.B, self.comp_pairs, N_RES * 2, self.damper_comp, self.comp_rows)
            if scfg.enabled
            else None
        )
        self.reset()

    def set_uncertainty(self, delta_components, delta_body, z: float | None = None) -> None:
        """Bounds of the relative parameter errors: ``delta_components`` (8,) Ks1..Bs4,
        ``delta_body`` (3,) m, Ixx, Iyy. Takes effect at the next block; all zero switches it off.
        ``z``: the bounds are ``z`` sigma; the sequential tests then get the 1-sigma (they
        allow for their own ``uncertainty_z``). Without it they allow for the bounds themselves."""
        dc = np.asarray(delta_components, dtype=float)
        db = np.asarray(delta_body, dtype=float)
        if dc.shape != (N_COMP,) or db.shape != (N_BODY,):
            raise EvaluationError(
                f"uncertainty: expected ({N_COMP},) and ({N_BODY},) bounds, got shapes {dc.shape}, {db.shape}"
            )
        if not (np.isfinite(dc).all() and np.isfinite(db).all() and (dc >= 0).all() and (db >= 0).all()):
            raise EvaluationError(f"uncertainty: expected finite bounds >= 0, got {dc.tolist()}, {db.tolist()}")
        self.delta_comp, self.delta_body = dc, db
        self._unc_comp = bool(dc.any())
        self._unc_body = bool(db.any())
        self.dslot = np.where(self.slot_valid, dc[self.comp_idx], 0.0)
        self.thr_coef[self._vr, self._vc] = (self.tmin_slot + self.dslot + self.cfg.band_z * self._sd)[
            self._vr, self._vs
        ]
        if self.seq is not None:
            self.seq.set_uncertainty(dc / z, db / z) if z is not None else self.seq.set_bounds(dc, db)

    def feed_body(self, Z: np.ndarray) -> None:
        """This tick's body-parameter sensitivities Z (7, 3), before :meth:`step` (needed while
        a body bound is set)."""
        try:
            self.Zb[self.bi] = Z
        except (ValueError, TypeError) as exc:
            raise EvaluationError(
                f"evaluator input: expected Z ({N_RES}, {N_BODY}), got {np.shape(Z)}: {exc}"
            ) from None
        self._zfed[self.bi] = True

    def reset(self) -> None:
        """Forget everything (windows, noise estimates, identifications, alarms)."""
        B = self.B
        self.Rb = np.zeros((B, N_RES))
        self.Sb = np.zeros((B, N_RES, N_COMP))
        self.Ub = np.zeros((B, N_RES), dtype=bool)
        self.Cb = np.zeros((B, N_RES))
        self.Zb = np.zeros((B, N_RES, N_BODY))
        self._zfed = np.zeros(B, dtype=bool)
        self.bufz = np.zeros((self.NBmax, 2 * N_BODY + 1, N_RES))  # w x_s z_i sums and the count with Z
        self.sumsz = np.zeros((2 * N_BODY + 1, self.n_win, N_RES))
        self.bi = 0
        self.version = 0
        self.buf = np.zeros((self.NBmax, 8, N_RES))  # block features (feature-major), ring
        self.sums = np.zeros((8, self.n_win, N_RES))  # window sums: sums[k] is feature k, (n_win, 7)
        self.pos = 0
        self.since_exact = 0
        self.nu_est = np.ones(N_RES)
        self.nu = np.ones(N_RES)
        self.n_sig = np.zeros(N_RES)
        self._noise_warm = False  # every residual's noise estimate past its expanding phase
        self.theta_prev = np.zeros((N_RES, 2))
        self._sd = np.zeros((N_RES, 2))
        # held verdicts
        self.alarm = np.zeros(N_RES, dtype=bool)
        self.released = np.zeros(N_RES, dtype=bool)  # alarm released because the fault has gone
        self._row_active = np.zeros(N_RES, dtype=bool)  # the residual's identification episode is open
        self.completed = np.zeros(N_RES, dtype=bool)
        self.stat = _NAN7.copy()
        self.comp_completed = np.zeros(N_COMP, dtype=bool)
        self.thr_coef = np.zeros((N_RES, N_COMP))  # tau = sum_k coef_jk |S_jk| + thr0_j
        self.thr_coef[self._vr, self._vc] = (self.tmin_slot + self.dslot)[self._vr, self._vs]
        self.thr0 = self.cfg.band_z * np.sqrt(self.sigma2)
        # identification
        self.id_active = np.zeros(self.n_groups, dtype=bool)
        self.id_n = np.zeros(self.n_groups, dtype=np.intp)
        self.id_off = np.zeros(self.n_groups, dtype=np.intp)
        self.id_age = np.zeros(self.n_groups, dtype=np.intp)  # ticks since the test started failing
        self.id_incons = [0] * self.n_groups  # ticks of data inconsistent with the estimate, in a row
        self.As = np.zeros(len(self.spring_rows))
        self.bs = np.zeros(len(self.spring_rows))
        nd = len(self.damper_comp)
        self.Ad = np.zeros((nd, nd))
        self.bd = np.zeros(nd)
        self.rss_c = np.zeros(self.n_groups)  # sum wi r^2 of each identification (fit error)
        self.id_s2 = np.ones(self.n_groups)  # its fit error over the noise model's (>= 1)
        self.n_eq = np.zeros(self.n_groups)  # equations in it
        self.est = np.full(N_COMP, np.nan)
        self.est_sig = np.full(N_COMP, np.nan)
        self.sig_reach = np.full(N_COMP, np.nan)
        self.id_ready = np.zeros(N_COMP, dtype=bool)
        if self.seq is not None:
            self.seq.reset()
        self._freeze()

    def _freeze(self) -> None:
        """Read-only snapshots of the held verdicts (returned unchanged until the next block)."""
        held = [
            self.alarm,
            self.completed,
            self.stat,
            self.est.copy(),
            self.est_sig.copy(),
            self.id_ready.copy(),
            self.comp_completed,
            self.sig_reach.copy(),
        ]
        for a in held:
            a.flags.writeable = False
        self._held = held
        self._last_mask = None
        self.version += 1

    # -- the tick ---------------------------------------------------------------------

    def step(self, r: np.ndarray, S: np.ndarray, usable: np.ndarray, scale: np.ndarray | None = None) -> EvalResult:
        i = self.bi
        try:
            self.Rb[i] = r
            self.Sb[i] = S
            self.Ub[i] = usable
            if scale is not None:
                self.Cb[i] = scale
        except (ValueError, TypeError) as exc:
            raise EvaluationError(
                f"evaluator input: expected r ({N_RES},), S ({N_RES}, {N_COMP}), usable ({N_RES},) and "
                f"scale ({N_RES},), got shapes {np.shape(r)}, {np.shape(S)}, {np.shape(usable)}, "
                f"{np.shape(scale)}: {exc}"
            ) from None
        # tau_j = sum_k (theta_min_k + z sigma_theta_k) |x_k(t)| + z sigma_j sqrt(nu_j): the adaptive threshold
        thresholds = np.einsum("jk,jk->j", self.thr_coef, np.abs(self.Sb[i])) + self.thr0
        if self._unc_body:  # + sum_i delta_i |Z_ji(t)|: what the uncertain body can produce now
            thresholds += np.abs(self.Zb[i]) @ self.delta_body
        self.bi = i + 1
        if self.bi == self.B:
            self.bi = 0
            self._block(scale is not None)
        alarm, completed, stat, est, est_sig, id_ready, comp_completed, reach = self._held
        u = self.Ub[i]
        if not u.all():  # a residual that stops being usable has no verdict from this tick on
            mask = u.tobytes()
            if mask != self._last_mask:
                self._last_mask = mask
                self.version += 1
                lost = (self.comp_rows & ~u).any(axis=1)
                self._masked = [alarm & u, completed & u, np.where(u, stat, np.nan), comp_completed & ~lost]
            alarm, completed, stat, comp_completed = self._masked
            thresholds = np.where(u, thresholds, self.thr0)  # no regressor without inputs: the noise band
        return EvalResult(
            alarm, completed, thresholds, stat, est, est_sig, id_ready, comp_completed, reach, self.version, self.seq
        )

    def _block(self, with_scale: bool) -> None:
        """Fold the block into the windows; update tests, noise level and identification."""
        cfg = self.cfg
        R, U = self.Rb, self.Ub
        X = (
            self.Sb.reshape(self.B, -1)[:, self.flat] * self.slot_valid
        )  # (B, 7, 2) regressors of each residual's faults
        u = U & np.isfinite(R) & np.isfinite(X).all(axis=2)
        if not u.all():
            R = np.where(u, R, 0.0)
            X = np.where(u[..., None], X, 0.0)
        var = self.sigma2 + self.kappa2 * np.nan_to_num(self.Cb) ** 2 if with_scale and self._kappa else self.sigma2
        w = u / var  # inverse variance per sample, 0 when unusable
        gnu = self.gamma * self.nu

        # -- block features into the ring and the window sums (feature-major: f[k] is (7,))
        wx = w[..., None] * X
        f = np.empty((8, N_RES))
        AA = np.einsum("bjs,bjt->stj", wx, X)  # sum w x x^T
        f[0], f[1], f[2] = AA[0, 0], AA[0, 1], AA[1, 1]
        f[3:5] = np.einsum("bjs,bj->sj", wx, R)  # sum w x r
        f[5] = u.sum(axis=0)
        f[6:8] = np.einsum("bjs,bjs->sj", X, X) * self.inv_unit2.T  # sum of squared compression speeds
        old = self.buf[(self.pos - self.Nb) % self.NBmax]  # (n_win, 8, 7): the block leaving each window
        self.sums += f[:, None, :] - old.transpose(1, 0, 2)
        self.buf[self.pos] = f
        self.pos = (self.pos + 1) % self.NBmax
        self.since_exact += 1
        if self.since_exact >= self.NBmax:  # re-sum exactly now and then: no drift of the running sums
            self.since_exact = 0
            for k, n in enumerate(self.Nb):
                self.sums[:, k] = self.buf[(self.pos - 1 - np.arange(n)) % self.NBmax].sum(axis=0)
        if self._unc_body:  # sum w x_s z_i per slot and body parameter, and the samples they cover
            fz = np.empty((2 * N_BODY + 1, N_RES))
            Zb = np.where(u[..., None] & self._zfed[:, None, None], self.Zb, 0.0)
            fz[: 2 * N_BODY] = np.einsum("bjs,bji->sij", wx, Zb).reshape(2 * N_BODY, N_RES)
            fz[-1] = (u & self._zfed[:, None]).sum(axis=0)
        else:
            fz = np.zeros((2 * N_BODY + 1, N_RES))
        self._zfed[:] = False
        oldz = self.bufz[(self.pos - 1 - self.Nb) % self.NBmax]
        self.sumsz += fz[:, None, :] - oldz.transpose(1, 0, 2)
        self.bufz[(self.pos - 1) % self.NBmax] = fz
        if self.since_exact == 0:
            for k, n in enumerate(self.Nb):
                self.sumsz[:, k] = self.bufz[(self.pos - 1 - np.arange(n)) % self.NBmax].sum(axis=0)
        lost = ~u[-1]
        if lost.any():  # a residual without valid inputs starts its windows afresh: the last samples
            self.buf[:, :, lost] = 0.0  # before the loss was noticed must never count
            self.sums[:, :, lost] = 0.0
            self.bufz[:, :, lost] = 0.0
            self.sumsz[:, :, lost] = 0.0

        # -- per window and residual: resolved regressors, 2x2 least squares, GLR
        a00, a01, a11, b0, b1, cnt, q0, q1 = self.sums
        ncnt = np.maximum(cnt, 1.0)
        e0, e1 = q0 / ncnt, q1 / ncnt  # mean square compression speed of each slot (0 for an empty slot)
        res0 = e0 >= self.vmin2  # the regressor counts: its corner moves enough
        res1 = e1 >= self.vmin2
        both = res0 & res1
        if both.any():
            collinear = both & (a01 * a01 > cfg.max_collinearity * a00 * a11)
            if collinear.any():  # of two collinear regressors keep the better excited one
                first = e0 >= e1
                res0 = res0 & ~(collinear & ~first)
                res1 = res1 & ~(collinear & first)
                both = res0 & res1
        A00 = np.where(res0, a00, 1.0)
        A11 = np.where(res1, a11, 1.0)
        A01 = a01 * both
        B0, B1 = b0 * res0, b1 * res1
        det = A00 * A11 - A01 * A01
        i00, i11, i01 = A11 / det, A00 / det, -A01 / det  # A^-1
        th0 = i00 * B0 + i01 * B1  # theta_hat = A^-1 b
        th1 = i01 * B0 + i11 * B1
        T = (th0 * B0 + th1 * B1) / gnu  # GLR: b^T A^-1 b / (gamma nu), chi-square with p dof under H0
        p = res0.view(np.int8) + res1.view(np.int8)  # regressors that count, per window and residual
        crit = self.crit[self._win_rows, p]
        complete = (u[-1] & (self.n_sig >= self.n_warm)) & (cnt >= self.fill[:, None]) & (res0 | res1)
        # |theta_hat_k| / theta_min_k of the resolved regressors: the change is relevant above 1
        if self._unc_comp or self._unc_body:
            # the uncertain parameters can bias each estimate by delta_k (the row's own components) plus
            # sum_i delta_i |(A^-1 sum w x z_i)_k| (the body parameters): only the part of the estimate
            # beyond that bias counts, for the significance (GLR) and for the relevance (theta_min)
            bias0 = np.broadcast_to(self.dslot[:, 0], th0.shape)
            bias1 = np.broadcast_to(self.dslot[:, 1], th1.shape)
            if self._unc_body:
                c = self.sumsz[: 2 * N_BODY].reshape(2, N_BODY, self.n_win, N_RES)
                c0, c1 = c[0] * res0, c[1] * res1  # (3, n_win, 7)
                db = self.delta_body[:, None, None]
                bias0 = bias0 + (db * np.abs(i00 * c0 + i01 * c1)).sum(axis=0) * res0
                bias1 = bias1 + (db * np.abs(i01 * c0 + i11 * c1)).sum(axis=0) * res1
                complete &= ~self.body_rows | (self.sumsz[-1] >= cnt)  # the body sums must cover the window
            s0 = np.sign(th0) * np.maximum(np.abs(th0) - bias0, 0.0) * res0
            s1 = np.sign(th1) * np.maximum(np.abs(th1) - bias1, 0.0) * res1
            T = (s0 * (A00 * s0 + A01 * s1) + s1 * (A01 * s0 + A11 * s1)) / gnu
            ratio = T / crit
            mag = np.maximum(np.abs(s0) * self.inv_tmin_slot[:, 0], np.abs(s1) * self.inv_tmin_slot[:, 1])
        else:
            mag = np.maximum(
                np.abs(th0) * self.inv_tmin_slot[:, 0] * res0, np.abs(th1) * self.inv_tmin_slot[:, 1] * res1
            )
            ratio = None
        # consistency of the latest data with the identified change: on the shortest window, the
        # distance of its estimate from the identified one, d2 = D^T (C_window + C_id)^-1 D (chi-square, p)
        d2 = llr = None
        if self.id_active.any():
            tid = np.nan_to_num(self.est)[self.comp_idx]
            vid = np.nan_to_num(self.est_sig, nan=1e3)[self.comp_idx] ** 2
            r00, r10 = res0[0], res1[0]
            D0 = (th0[0] - tid[:, 0]) * r00
            D1 = (th1[0] - tid[:, 1]) * r10
            C00 = gnu * i00[0] + vid[:, 0]
            C11 = gnu * i11[0] + vid[:, 1]
            C01 = gnu * i01[0] * (r00 & r10)
            d2 = (C11 * D0 * D0 - 2.0 * C01 * D0 * D1 + C00 * D1 * D1) / (C00 * C11 - C01 * C01)
            d2 = np.where(complete[0], d2 / self.cons_crit[p[0]], 0.0)
            # and which the latest data favour, the identified (significant) change or none:
            # log-likelihood ratio (b . theta - theta^T A theta / 2) / (gamma nu)
            known = np.abs(self.est) > cfg.id_z * self.est_sig  # False where NaN: no estimate yet
            th = np.where(known, self.est, 0.0)[self.comp_idx]
            t0, t1 = th[:, 0] * r00, th[:, 1] * r10
            llr = (B0[0] * t0 + B1[0] * t1 - 0.5 * (A00[0] * t0 * t0 + 2.0 * A01[0] * t0 * t1 + A11[0] * t1 * t1)) / gnu
            llr *= complete[0]
        h = np.where(self.alarm, cfg.release_ratio, 1.0) * cfg.threshold_factor  # hysteresis once alarmed
        if ratio is None:
            ratio = T / crit
        fire = complete & (ratio > h) & (mag > h)
        alarm = fire.any(axis=0)
        if llr is not None:
            # the fault has gone: the short window no longer fires and its data favour "no change" over
            # the identified change by release_llr; the long windows only hold old evidence, so until
            # the short window fires again (or the identification ends) they cannot raise the alarm
            self.released |= self.alarm & ~fire[0] & (llr < -cfg.release_llr)
        self.released &= ~fire[0]
        if self.released.any():
            alarm &= ~self.released
        completed = complete.any(axis=0)
        ratio *= complete
        stat = np.where(completed, ratio.max(axis=0), np.nan)

        # -- reference window per residual: the longest complete one (most precise)
        ref = self.n_win - 1 - np.argmax(complete[::-1], axis=0)
        cols = self._cols
        r0, r1 = res0[ref, cols] & completed, res1[ref, cols] & completed
        sd = self._sd
        sd[:, 0] = i00[ref, cols]
        sd[:, 1] = i11[ref, cols]
        sd *= gnu[:, None]
        np.sqrt(sd, out=sd)
        sd[:, 0] *= r0
        sd[:, 1] *= r1
        z = cfg.band_z
        self.thr_coef[self._vr, self._vc] = (self.tmin_slot + self.dslot + z * sd)[self._vr, self._vs]

        # -- online noise level: clipped mean of the normalised fit error while healthy
        if cfg.sigma_online:
            err = R - np.einsum("bjs,js->bj", X, self.theta_prev)
            z2 = w * err * err  # squared normalised fit error, 0 where unusable (w = 0)
            np.minimum(z2, self.huber_clip * self.nu_est, out=z2)  # Huber-clipped (consistency factor below)
            busy = self.alarm | self._row_active  # frozen while alarmed or a fault episode is still open
            if busy.any():
                upd = u & ~busy
                z2 *= upd
                n_upd = upd.sum(axis=0)
            else:
                n_upd = f[5]
            if self._noise_warm:
                n_eff = self.n_tau
            else:
                self.n_sig += n_upd
                n_eff = np.clip(self.n_sig, 1.0, self.n_tau)  # expanding mean first...
                self._noise_warm = bool((self.n_sig >= max(self.n_tau, self.n_warm)).all())
            # ...then an exponential memory of sigma_tau_s: nu += (sum z2 / bias - n nu) / n_eff
            self.nu_est += (z2.sum(axis=0) * self.inv_huber_bias - n_upd * self.nu_est) / n_eff
            np.maximum(self.nu_est, 1.0, out=self.nu)
            self.thr0 = z * np.sqrt(self.sigma2 * self.nu)
        self.theta_prev[:, 0] = th0[ref, cols] * r0
        self.theta_prev[:, 1] = th1[ref, cols] * r1
        self.alarm, self.completed, self.stat = alarm, completed, stat

        # -- per component: every residual of it completed with it excited
        resolved = np.empty(N_RES * 2 + 1, dtype=bool)
        resolved[0:-1:2], resolved[1:-1:2], resolved[-1] = r0, r1, True
        self.comp_completed = resolved[self.comp_pairs].all(axis=1)

        self._identify(alarm, d2, llr, fire[0], u, w, X, R, gnu)
        if self.seq is not None:
            self._sequential(f, fz, u, w, R, gnu)
        self._freeze()

    def _sequential(self, f, fz, u, w, R, gnu) -> None:
        """This block's whitened information and scores into the sequential tests."""
        # a row counts once its noise level is known (the filters' start-up is behind it)
        inv = np.where(self.n_sig >= self.n_warm, 1.0 / gnu, 0.0)
        I_slot = np.stack([f[0] * inv, f[2] * inv], axis=1)  # (7, 2)
        U_slot = np.stack([f[3] * inv, f[4] * inv], axis=1)
        dr = self.damper_rows
        D = self.Sb[self._damper_block]  # (B, 3, 4)
        ud = u[:, dr]
        if not ud.all():
            D = np.where(ud[..., None], D, 0.0)
        WD = (w[:, dr] * inv[dr])[..., None] * D
        A_d = np.einsum("bjk,bjl->kl", WD, D)
        b_d = np.einsum("bjk,bj->k", WD, R[:, dr])
        c_body = fz[: 2 * N_BODY].reshape(2, N_BODY, N_RES) * inv if self._unc_body else None
        self.seq.update(I_slot, U_slot, A_d, b_d, c_body)

    def _identify(self, alarm, d2, llr, fire_short, u, w, X, R, gnu) -> None:
        """Least squares of the implicated changes since the test started failing (growing, capped).

        Each block is checked on the shortest window before it is fed to the estimate:

        * while that window's test fires, its estimate must be consistent with the identified
          one (``d2``: their distance with both uncertainties, over its chi-square critical
          value; a young, uncertain estimate is consistent with almost anything, so it cannot
          lock itself in). Inconsistent, it is a transient (the filters' response to an abrupt
          change at the onset or at the end of a fault): not fed; inconsistent for
          ``id_reanchor_s`` in a row, the fault is there with another size: the estimate restarts;
        * while it does not fire, the data must not favour "no change" over the identified
          (significant) change by more than ``id_stale_llr`` (log-likelihood ratio): otherwise
          the fault has gone while the long windows still hold the alarm, and their healthy
          data must not drag the estimate towards 0 (or, for the dampers, onto other corners).
        """
        g_alarm = [bool(a) for a in alarm[self.spring_rows]]
        g_alarm.append(bool(alarm[self.damper_rows].any()))
        active, n_acc, off = self.id_active, self.id_n, self.id_off
        if not (any(g_alarm) or active.any()):
            return
        if d2 is None:
            g_ok = [True] * self.n_groups
            g_fire = [False] * self.n_groups
            g_llr = [0.0] * self.n_groups
        else:
            g_ok = (d2[self.spring_rows] <= 1.0).tolist()
            g_ok.append(bool((d2[self.damper_rows] <= 1.0).all()))
            g_fire = fire_short[self.spring_rows].tolist()
            g_fire.append(bool(fire_short[self.damper_rows].any()))
            g_llr = llr[self.spring_rows].tolist()
            g_llr.append(float(llr[self.damper_rows].sum()))
        B, changed = self.B, False
        wi = None
        for g, a in enumerate(g_alarm):
            if a and not active[g]:  # the test started failing: a new identification window
                active[g], off[g], self.id_age[g] = True, 0, 0
                self._restart(g)
            if not active[g]:
                continue
            changed = True
            self.id_age[g] += B
            if (
                self.id_settle
                and self.id_settle <= self.id_age[g] < self.id_settle + B
                and (not g_ok[g] or self.id_s2[g] > self.cfg.id_misfit)
            ):
                self._restart(g)  # once: the early data were the filters' response to the onset
            if not a:  # frozen while the alarm is off, dropped id_hold_s later
                off[g] += B
                if off[g] > self.id_hold:
                    active[g] = False
                continue
            off[g] = 0
            if n_acc[g] >= self.id_min and g_fire[g] and not g_ok[g]:
                self.id_incons[g] += B
                if self.id_incons[g] >= self.id_reanchor:  # the fault is there, with another size
                    self._restart(g)
                else:
                    continue  # a transient: held, not fed
            else:
                self.id_incons[g] = 0
                if n_acc[g] >= self.id_min and not g_fire[g] and g_llr[g] < -self.cfg.id_stale_llr:
                    continue  # the fault has gone: held, not fed
            lam = self.id_lam_block if n_acc[g] >= self.id_cap else 1.0  # growing window, then exponential memory
            n_acc[g] += B
            if wi is None:
                wi = w / gnu  # information weight of each sample: 1 / (sigma^2 gamma nu)
            if g < len(self.spring_rows):
                j = self.spring_rows[g]
                x = X[:, j, 0]
                wr = wi[:, j] * R[:, j]
                self.As[g] = lam * self.As[g] + float((wi[:, j] * x) @ x)
                self.bs[g] = lam * self.bs[g] + float(wr @ x)
                self.rss_c[g] = lam * self.rss_c[g] + float(wr @ R[:, j])  # sum wi r^2, for the fit error
                self.n_eq[g] = lam * self.n_eq[g] + float(u[:, j].sum())
            else:
                dr = self.damper_rows
                D = self.Sb[self._damper_block]  # (B, 3, 4): Res5..7 on Bs1..Bs4
                wd = wi[:, dr] * u[:, dr]
                if not u[:, dr].all():
                    D = np.where(u[:, dr, None], D, 0.0)
                WD = wd[..., None] * D
                Rd = R[:, dr]
                self.Ad = lam * self.Ad + np.einsum("bjk,bjl->kl", WD, D)
                self.bd = lam * self.bd + np.einsum("bjk,bj->k", WD, Rd)
                self.rss_c[g] = lam * self.rss_c[g] + float((wd * Rd * Rd).sum())
                self.n_eq[g] = lam * self.n_eq[g] + float(u[:, dr].sum())
                cov = np.linalg.inv(self.Ad + self.prior_eye)  # posterior covariance
                th = cov @ self.bd  # joint damper estimate (MAP under the prior)
                self.est[self.damper_comp] = th
                var = np.diag(cov)
                # residual variance of the fit: model mismatch and transients widen sigma (never narrow it)
                rss = self.rss_c[g] - 2.0 * th @ self.bd + th @ self.Ad @ th
                s2 = max(1.0, self.gamma_d * rss / max(self.n_eq[g] - len(th), 1.0))
                self.id_s2[g] = s2
                self.est_sig[self.damper_comp] = np.sqrt(var * s2)
                # information of the data alone, scaled to the capped window: the sigma it would reach
                grow = self.id_cap / max(int(n_acc[g]), 1) if n_acc[g] < self.id_cap else 1.0
                self.sig_reach[self.damper_comp] = np.sqrt(
                    s2 / (np.maximum(1.0 / var - self.prior_info, 0.0) * grow + self.prior_info)
                )
        if not changed:
            return
        est, sig = self.est, self.est_sig
        act = active[:-1]
        P = self.As + self.prior_info  # posterior information of a spring change
        th = self.bs / P
        ns = len(self.spring_rows)
        rss = self.rss_c[:ns] - 2.0 * th * self.bs + th * th * self.As
        s2 = np.maximum(1.0, self.gamma[self.spring_rows] * rss / np.maximum(self.n_eq[:ns] - 1.0, 1.0))
        self.id_s2[:ns] = s2
        est[self.spring_comp] = np.where(act, th, np.nan)
        sig[self.spring_comp] = np.where(act, np.sqrt(s2 / P), np.nan)
        grow = self.id_cap / np.maximum(n_acc[:-1], 1).clip(max=self.id_cap)
        self.sig_reach[self.spring_comp] = np.where(act, np.sqrt(s2 / (self.As * grow + self.prior_info)), np.nan)
        if not active[-1]:
            est[self.damper_comp] = np.nan
            sig[self.damper_comp] = np.nan
            self.sig_reach[self.damper_comp] = np.nan
        self.released[self.spring_rows] &= active[:-1]  # the episode is over: the long windows may alarm again
        self.released[self.damper_rows] &= active[-1]
        self._row_active[self.spring_rows] = active[:-1]
        self._row_active[self.damper_rows] = active[-1]
        ready = active & (n_acc >= self.id_min)
        self.id_ready[self.spring_comp] = ready[:-1]
        # the joint damper estimate decides the isolation, so it must be past the onset transient
        self.id_ready[self.damper_comp] = ready[-1] and self.id_age[-1] >= self.id_settle

    def _restart(self, g: int) -> None:
        """Empty identification group ``g`` (springs 0..3, dampers 4)."""
        self.id_n[g] = 0
        self.id_incons[g] = 0
        self.id_s2[g] = 1.0
        self.rss_c[g] = self.n_eq[g] = 0.0
        if g < len(self.spring_rows):
            self.As[g] = self.bs[g] = 0.0
        else:
            self.Ad[:] = 0.0
            self.bd[:] = 0.0
