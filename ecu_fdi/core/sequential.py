"""Sequential tests: evidence of a component change accumulated over minutes of driving.

The windowed tests of ``evaluation.py`` look at the last 0.2..1 s: right for a spring that
breaks, too short for a damper that lost 10 % (on a class-C road a window of 1 s holds a
fraction of the information such a change needs). These tests keep every decision block's
evidence for as long as the drive provides it, with the same whitened noise model.

Per block b (``decision_s``) and component k, from the evaluator's block features (residual
j, regressor ``x_jk = S_jk``, inverse variance ``w_j``, noise colour and level ``gamma_j nu_j``)::

    I_k(b) = sum_{j in k} sum_t w_j x_jk^2 / (gamma_j nu_j)       information of a change of k
    U_k(b) = sum_{j in k} sum_t w_j x_jk r_j / (gamma_j nu_j)      its score

For the hypothesis "component k changed by theta" against "no change" the block's
log-likelihood ratio is ``theta U_k - theta^2 I_k / 2`` (exact for Gaussian whitened residuals:
the rows without k do not depend on it). A learned part is only known to within its
uncertainty ``delta_k`` (``uncertainty_z`` times its 1-sigma); the ratio is lowered by the
largest bias that can cause, ``|theta| delta_k I_k``, so that a part inside its uncertainty
drifts every CUSUM down. The uncertain body (mass and inertias of the trip, bounds
``delta_i``) enters the damper rows through ``C_ki = sum w x_k z_i / (gamma nu)``, whose sign
changes with the manoeuvre: a decision must hold against the worst constant body error,
``|theta| sum_i delta_i |C_ki|`` over the blocks since the change point.

The bank: for each component the hypotheses ``theta = +-theta_min_k * grid`` (4 sizes, both
signs: 64 hypotheses for 8 components) that may decide, and as competitors only the sizes of
``explain_grid`` (a change smaller than ``theta_min`` or between two sizes of the grid must not
be explained better by another component's nearest size than by its own). Each hypothesis h runs Page's CUSUM
``S_h = max(0, S_h + llr_h)`` and, against every hypothesis l of another component, the
pairwise CUSUM ``P_hl = max(0, P_hl + llr_h - llr_l)`` (which of the two explains the data
better, since the change began). Component k is **decided** when one of its hypotheses has
``S_h >= ln(n_hyp ARL0)`` (ARL0 in decision blocks: the bank's mean time between false
decisions is at least ``arl0_h``, Lorden's bound with a union over the hypotheses) and
``P_hl >= isolation_llr`` against every other component's hypotheses, both holding for
``persist_s`` (the filters' transient at the onset of an abrupt change is a misfit of a block
or two that can favour a wrong part for a moment). It stays failed while
that CUSUM stays above ``release_ratio`` of the threshold and the data since the decision do
not favour "no change" over the decided change by ``isolation_llr`` (a reverse CUSUM: a
fault that ends is released within a few blocks of its end); a release starts the
component's evidence afresh after ``hold_s`` (the filters' transient at the end of an abrupt
change is no evidence of a new one).

**Excitation.** ``progress_k`` is the information of component k gathered since the start of
the operation cycle over the information needed to decide a change of ``theta_min_k``
(``ln(n_hyp ARL0) / (theta_min^2 / 2 - theta_min delta_k)``); the test is *completed* at 1.
Until then a component without a decision is *not completed*: the drive has not yet shown
whether it changed by ``theta_min``. With an uncertainty of ``theta_min / 2`` or more it never
completes (no amount of driving tells such a change from the uncertainty).

**Estimate.** A decided change is sized by least squares over the blocks since its change
point (the last block at which the deciding CUSUM was 0), at most ``horizon_s`` back, with
the identification's prior: the four dampers jointly (their rows share Bs1), a spring alone.
While the latest data favour "no change" (the reverse CUSUM is above 0) it is held: the end
of a fault must not drag it.

Everything is a pure function of the block features: the same trace gives the same
decisions, bit for bit. ``docs/method.md#sequential-tests`` gives the reasons.
"""

from __future__ import annotations

import math

import numpy as np

from ecu_fdi.core.calibration import SequentialConfig
from ecu_fdi.core.jit import BACKEND, kernel


class SequentialTests:
    """The CUSUM bank, the excitation monitor and the estimate of a decided change.

    ``comp_pairs`` (8, W) holds each component's (row * 2 + slot) entries into the
    evaluator's (7, 2) slot layout, padded with ``pad`` (an entry that reads 0);
    ``damper_rows`` / ``damper_comp`` the rows and components of the joint damper group;
    ``spring_rows`` / ``spring_comp`` one row per spring. ``block_s`` is the decision period.
    """

    def __init__(
        self,
        cfg: SequentialConfig,
        block_s: float,
        comp_pairs: np.ndarray,
        pad: int,
        damper_comp: np.ndarray,
        comp_rows: np.ndarray,
    ) -> None:
        self.cfg = cfg
        comp_rows = np.asarray(comp_rows, dtype=bool)  # (8, 7): the residuals of each component
        n_comp = comp_rows.shape[0]
        self.block_s = block_s
        self.n_comp = n_comp
        self.comp_pairs = np.asarray(comp_pairs, dtype=np.intp)
        self.pad = pad
        self.damper_comp = np.asarray(damper_comp, dtype=np.intp)
        # hypotheses: component-major, then sign, then size; the decision grid (sizes >= theta_min)
        # and, as competitors only, the explanation grid (smaller and in-between sizes): another
        # component's data must be explained as well by no size of its own before k is named
        grid = np.asarray(sorted(set(cfg.grid) | set(cfg.explain_grid)), dtype=float)
        tmin = np.asarray(cfg.theta_min, dtype=float)
        signs = np.array([1.0, -1.0])
        self.h_comp = np.repeat(np.arange(n_comp), 2 * len(grid))
        self.h_theta = (tmin[:, None, None] * signs[None, :, None] * grid[None, None, :]).reshape(-1)
        self.h_decide = np.tile(np.isin(grid, cfg.grid), 2 * n_comp)  # may decide (a designed size)
        self.n_hyp = int(self.h_decide.sum())
        # (h, l): l is a competitor of h, a hypothesis of another component that shares a residual
        # with h's (a spring and a damper explain different residuals: both can be decided)
        share = (comp_rows[:, None, :] & comp_rows[None, :, :]).any(axis=2)
        np.fill_diagonal(share, False)
        self.other = share[self.h_comp][:, self.h_comp]
        self._rivals = np.flatnonzero(self.other.any(axis=1))  # hypotheses with competitors (the dampers')
        # The pairwise CUSUMs are kept among the rivals only: no other pair is ever read (a
        # margin looks at the pairs of `other`, which are all among them, and the record keeps them)
        self._other_r = self.other[np.ix_(self._rivals, self._rivals)]
        self._rival_pos = np.full(len(self.h_theta), -1, dtype=np.intp)
        self._rival_pos[self._rivals] = np.arange(len(self._rivals))
        self.arl0_blocks = cfg.arl0_h * 3600.0 / block_s
        self.h_det = math.log(self.n_hyp * self.arl0_blocks)
        self.h_iso = cfg.isolation_llr
        self.h_rel = cfg.release_ratio * self.h_det
        self.theta_min = tmin
        self.horizon = max(1, int(round(cfg.horizon_s / block_s)))
        self.n_hold = int(round(cfg.hold_s / block_s))
        self.n_persist = int(round(cfg.persist_s / block_s))
        nd = len(self.damper_comp)
        self.prior_eye = np.eye(nd) / cfg.id_prior**2
        self.prior_info = 1.0 / cfg.id_prior**2
        self.delta = np.zeros(n_comp)  # allowed bias of each component (uncertainty_z sigma)
        self.delta_body = np.zeros(3)
        self._set_needed()
        self.reset()
        warm(self)  # the kernels compiled (or loaded from their cache) now, not at a live tick

    # -- configuration -----------------------------------------------------------------

    def set_uncertainty(self, sigma_components: np.ndarray, sigma_body: np.ndarray) -> None:
        """The 1-sigma relative uncertainty of Ks1..Bs4 and of m, Ixx, Iyy (0: exactly known)."""
        z = self.cfg.uncertainty_z
        self.delta = z * np.asarray(sigma_components, dtype=float)
        self.delta_body = z * np.asarray(sigma_body, dtype=float)
        self._set_needed()

    def set_bounds(self, delta_components: np.ndarray, delta_body: np.ndarray) -> None:
        """The allowed biases themselves (relative bounds of Ks1..Bs4 and of m, Ixx, Iyy)."""
        self.delta = np.array(delta_components, dtype=float)
        self.delta_body = np.array(delta_body, dtype=float)
        self._set_needed()

    def _set_needed(self) -> None:
        """The information each component needs to decide a change of theta_min (inf: never)."""
        t = self.theta_min
        kl = 0.5 * t * t - t * self.delta  # the drift of the smallest hypothesis at theta = theta_min
        with np.errstate(divide="ignore"):
            self.needed = np.where(kl > 0.0, self.h_det / np.maximum(kl, 1e-300), np.inf)

    def reset(self) -> None:
        """A new operation cycle: no evidence, no information, no decision."""
        n = self.n_comp
        n_all = len(self.h_theta)
        self.S = np.zeros(n_all)
        self.P = np.zeros((len(self._rivals), len(self._rivals)))  # P[a, b]: rival a over rival b
        self.cp = np.zeros(n_all, dtype=np.int64)  # change point: block after S was last 0
        self.block = 0
        self.info = np.zeros(n)  # information since the cycle started
        self.info_total = np.zeros(n)  # the same, never reset by a decision (the bench's bound)
        self.progress = np.zeros(n)
        self.completed = np.zeros(n, dtype=bool)
        self.failed = np.zeros(n, dtype=bool)
        self.decided_h = np.full(n, -1, dtype=np.intp)  # the deciding hypothesis of a failed component
        self.gone = np.zeros(n)  # CUSUM of "no change" against the decided change, since the decision
        self.hold_until = np.zeros(n, dtype=np.int64)  # a released component gathers no evidence before this block
        self.since = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)  # block since which its decision holds
        self.stat = np.zeros(n)  # max_h S_h / threshold per component
        self._llr = np.zeros(n_all)  # this block's log-likelihood ratio of each hypothesis
        self._best = np.zeros(n, dtype=np.intp)  # each component's best deciding hypothesis
        self._margin = np.zeros(n)  # its margin over the other components' hypotheses
        self._decide = np.zeros(n, dtype=bool)
        self.est = np.full(n, np.nan)
        self.est_sigma = np.full(n, np.nan)
        # cumulative sums for the estimate since a change point (ring of horizon + 1 blocks)
        nd = len(self.damper_comp)
        L = self.horizon + 1
        self._cum_I = np.zeros((L, n))
        self._cum_U = np.zeros((L, n))
        self._cum_A = np.zeros((L, nd, nd))
        self._cum_b = np.zeros((L, nd))
        self._cum_C = np.zeros((L, n, 3))
        self._I = np.zeros(n)
        self._U = np.zeros(n)
        self._C = np.zeros((n, 3))
        self._A = np.zeros((nd, nd))
        self._b = np.zeros(nd)

    # -- one block ---------------------------------------------------------------------

    def update(
        self,
        I_slot: np.ndarray,
        U_slot: np.ndarray,
        A_d: np.ndarray,
        b_d: np.ndarray,
        c_body: np.ndarray | None = None,
    ) -> bool:
        """Fold one decision block in. ``I_slot`` / ``U_slot`` (7, 2): the whitened information
        and score of each row's slot components; ``A_d`` (4, 4) / ``b_d`` (4,): the joint damper
        information and score; ``c_body`` (2, 3, 7) or None: the whitened ``sum w x_s z_i`` of
        the body parameters per slot. Returns True when a decision or a release happened."""
        flat_I = np.append(I_slot.reshape(-1), 0.0)
        flat_U = np.append(U_slot.reshape(-1), 0.0)
        info = flat_I[self.comp_pairs].sum(axis=1)  # (8,)
        U = flat_U[self.comp_pairs].sum(axis=1)
        bias = self.delta * info
        if c_body is not None:
            # sum w x_k z_i / (gamma nu) of each component and body parameter: their sum since a
            # change point times the body's bound is the largest bias a constant body error makes
            cz = np.concatenate([c_body.transpose(2, 0, 1).reshape(-1, 3), np.zeros((1, 3))])  # (7*2+1, 3)
            self._C += cz[self.comp_pairs].sum(axis=1)
        self.block += 1
        llr, S, P = self._llr, self.S, self.P
        # the CUSUMs, the pairwise ones among the rivals, the held components' reset, the change points
        _cusums(info, U, bias, self.h_theta, self.h_comp, self._rivals, self.hold_until, self.block, S, P, self.cp, llr)
        self.info += info
        self.info_total += info
        # cumulative sums for the estimate (slot b % L holds the sums after block b)
        self._I += info
        self._U += U
        self._A += A_d
        self._b += b_d
        k = self.block % (self.horizon + 1)
        self._cum_I[k] = self._I
        self._cum_U[k] = self._U
        self._cum_A[k] = self._A
        self._cum_b[k] = self._b
        self._cum_C[k] = self._C
        with np.errstate(invalid="ignore"):
            self.progress = self.info / self.needed
        self.completed = self.progress >= 1.0
        # per component: its best hypothesis and that one's margin over every other component
        best, margin, decide = self._best, self._margin, self._decide
        _margins(
            S, P, self.h_decide, self._rival_pos, self._other_r, self.h_det, self.h_iso, best, self.stat, margin, decide
        )
        if decide.any() and self.delta_body.any():
            # the uncertain body: a constant error of m, Ixx, Iyy within its bound biases the
            # evidence since the change point by |theta| sum_i delta_i |C_ki|; the decision must
            # hold against the worst such error, for the statistic and the margin alike
            for k in np.flatnonzero(decide):
                pen = abs(self.h_theta[best[k]]) * (np.abs(self._since_C(self.cp[best[k]])[k]) @ self.delta_body)
                decide[k] = S[best[k]] - pen >= self.h_det and margin[k] - pen >= self.h_iso
        # a decision must hold for persist_s: the filters' transient at the onset of an abrupt
        # change (a model misfit of a block or two) can favour a wrong part for a moment
        self.since = np.where(decide, np.minimum(self.since, self.block), np.iinfo(np.int64).max)
        decide &= self.block - self.since >= self.n_persist
        changed = False
        for k in np.flatnonzero(decide & ~self.failed):
            self.failed[k] = True
            self.decided_h[k] = best[k]
            changed = True
        for k in np.flatnonzero(self.failed):
            h = self.decided_h[k]
            if decide[k] and best[k] != h:
                self.decided_h[k] = h = best[k]
            # the data since favour "no change" over the decided change: the fault has gone
            self.gone[k] = max(0.0, self.gone[k] - llr[h])
            if S[h] < self.h_rel or self.gone[k] >= self.h_iso:  # released: its evidence starts afresh
                self.failed[k] = False
                self.decided_h[k] = -1
                self.gone[k] = 0.0
                self.est[k] = self.est_sigma[k] = np.nan
                own = self.h_comp == k
                S[own] = 0.0
                P[own[self._rivals]] = 0.0
                self.cp[own] = self.block
                self.hold_until[k] = self.block + self.n_hold
                changed = True
        if self.failed.any():
            self._estimate()
        return changed

    def _since(self, cp: int):
        """The sums over the blocks after change point ``cp`` (clamped to the horizon)."""
        start = max(int(cp), self.block - self.horizon, 0)
        k0 = start % (self.horizon + 1)
        if start == 0:
            return self._I, self._U, self._A, self._b
        return (
            self._I - self._cum_I[k0],
            self._U - self._cum_U[k0],
            self._A - self._cum_A[k0],
            self._b - self._cum_b[k0],
        )

    def _since_C(self, cp: int) -> np.ndarray:
        """The body sums C (8, 3) over the blocks after change point ``cp`` (clamped to the horizon)."""
        start = max(int(cp), self.block - self.horizon, 0)
        return self._C if start == 0 else self._C - self._cum_C[start % (self.horizon + 1)]

    def _estimate(self) -> None:
        """Least squares of each failed component's change since its change point."""
        dampers = set(self.damper_comp.tolist())
        for k in np.flatnonzero(self.failed):
            if self.gone[k] > 0.0 and self.est[k] == self.est[k]:
                continue  # the latest data favour "no change" (the fault may have gone): the estimate is held
            h = self.decided_h[k]
            info, U, A, b = self._since(self.cp[h])
            if int(k) in dampers:
                cov = np.linalg.inv(A + self.prior_eye)
                th = cov @ b
                pos = int(np.flatnonzero(self.damper_comp == k)[0])
                self.est[k] = th[pos]
                self.est_sigma[k] = math.sqrt(cov[pos, pos])
            else:
                P = info[k] + self.prior_info
                self.est[k] = U[k] / P
                self.est_sigma[k] = math.sqrt(1.0 / P)

    # -- across operation cycles -----------------------------------------------------------

    def to_record(self) -> dict:
        """The evidence that outlives an operation cycle (JSON-able): every CUSUM, and the
        pairwise CUSUMs of the hypotheses that have competitors (the dampers')."""
        return {
            "version": 1,
            "hypotheses": [float(x) for x in self.h_theta],
            "S": [float(x) for x in self.S],
            "P": [float(x) for x in self.P.ravel()],
        }

    def restore(self, record: dict) -> None:
        """Carry the evidence of an earlier operation cycle into this one (after :meth:`reset`).

        The fault that built it is still there, or the new cycle's data drive it down. A
        component that was decided must fail *again*: its CUSUMs are capped at the threshold
        minus ``isolation_llr``, so the new cycle must add a likelihood ratio of 10^4 before
        it is decided again (and confirmed, by the Dem's cycle rule). The estimate of a new
        decision uses this cycle's data. A record of other hypotheses (another calibration)
        is refused with ``ValueError``: the caller starts afresh.
        """
        try:
            hyps = np.asarray(record["hypotheses"], dtype=float)
            S = np.asarray(record["S"], dtype=float)
            P = np.asarray(record["P"], dtype=float)
            version = record["version"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"sequential evidence: expected a record of to_record(), got {exc!r}") from None
        r = self._rivals
        if (
            version != 1
            or hyps.shape != self.h_theta.shape
            or not np.array_equal(hyps, self.h_theta)
            or S.shape != self.S.shape
            or P.size != len(r) * len(r)
            or not (np.isfinite(S).all() and np.isfinite(P).all() and (S >= 0).all() and (P >= 0).all())
        ):
            raise ValueError("sequential evidence: the record is of other hypotheses or damaged")
        self.S = np.minimum(S, max(self.h_det - self.h_iso, 0.0))
        self.P[:] = P.reshape(len(r), len(r))

    # -- what the bench's bound needs ----------------------------------------------------

    def lorden_delay_info(self, theta: float) -> float:
        """The information at which ``theta^2 I / 2 = ln ARL0`` (ARL0 in decision blocks): the
        least any detector with this false-alarm rate needs for a change of ``theta``
        (Lorden's bound, without the bank's union over hypotheses)."""
        if theta == 0.0:
            return math.inf
        return 2.0 * math.log(self.arl0_blocks) / (theta * theta)


# -- kernels (ecu_fdi.core.jit: compiled by numba where it is there, the same Python elsewhere) --


@kernel
def _max0(x):
    """np.maximum(x, 0.0) of one number (a NaN stays NaN, -0.0 stays -0.0)."""
    return x if (x >= 0.0 or x != x) else 0.0


@kernel
def _cusums(info, U, bias, h_theta, h_comp, rivals, hold_until, block, S, P, cp, llr):
    """One block of the bank, in place: each hypothesis' log-likelihood ratio (``llr``), Page's
    CUSUM ``S``, the rivals' pairwise CUSUMs ``P``; a held component's CUSUMs restart at 0; the
    change points ``cp`` (the block after S was last 0). Element by element as numpy did."""
    for h in range(S.shape[0]):
        th, c = h_theta[h], h_comp[h]
        llr[h] = th * U[c] - 0.5 * th * th * info[c] - abs(th) * bias[c]
        S[h] = _max0(S[h] + llr[h])
    nr = rivals.shape[0]
    for a in range(nr):
        la = llr[rivals[a]]
        for b in range(nr):
            P[a, b] = _max0(P[a, b] + (la - llr[rivals[b]]))
    for h in range(S.shape[0]):
        if hold_until[h_comp[h]] > block:  # just released: the end of a fault is no evidence
            S[h] = 0.0
    for a in range(nr):
        if hold_until[h_comp[rivals[a]]] > block:
            for b in range(nr):
                P[a, b] = 0.0
    for h in range(S.shape[0]):
        if S[h] <= 0.0:
            cp[h] = block


@kernel
def _margins(S, P, h_decide, rival_pos, other_r, h_det, h_iso, best, stat, margin, decide):
    """Per component k (its hypotheses contiguous, as many each): ``best`` its deciding hypothesis
    with the largest CUSUM (the first, as argmax), ``stat`` that CUSUM over the threshold,
    ``margin`` its smallest pairwise CUSUM over another component's rivals (inf without any),
    ``decide`` both beyond their thresholds."""
    n_comp = best.shape[0]
    n_per = S.shape[0] // n_comp
    for k in range(n_comp):
        bh, bv = -1, 0.0
        for i in range(n_per):
            h = k * n_per + i
            v = S[h] if h_decide[h] else -1.0
            if bh < 0 or v > bv or (v != v and bv == bv):
                bh, bv = h, v
        best[k] = bh
        stat[k] = bv / h_det
        m = math.inf
        pos = rival_pos[bh]
        if pos >= 0:
            for b in range(other_r.shape[1]):
                if other_r[pos, b]:
                    x = P[pos, b]
                    if x < m or x != x:
                        m = x
                        if x != x:
                            break
        margin[k] = m
        decide[k] = S[bh] >= h_det and m >= h_iso


_warm = False


def warm(seq: SequentialTests) -> None:
    """Compile (or load from the cache) this module's kernels once per process, on copies of
    ``seq``'s arrays (the types ``update`` passes): a live ECU builds its tests before its
    schedule starts, and a first call can take seconds."""
    global _warm
    if _warm or BACKEND != "numba":  # as Python there is nothing to prepare
        return
    _warm = True
    n = seq.n_comp
    z = np.zeros(n)
    S, P, cp, llr = seq.S.copy(), seq.P.copy(), seq.cp.copy(), seq._llr.copy()
    _cusums(z, z, z, seq.h_theta, seq.h_comp, seq._rivals, seq.hold_until.copy(), 1, S, P, cp, llr)
    best, stat, margin, decide = seq._best.copy(), z.copy(), z.copy(), seq._decide.copy()
    _margins(S, P, seq.h_decide, seq._rival_pos, seq._other_r, seq.h_det, seq.h_iso, best, stat, margin, decide)
