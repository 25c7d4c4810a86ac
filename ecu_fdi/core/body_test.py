"""Bs1 against the body channels: a likelihood-ratio test between fault hypotheses.

Five body channels (``BodyVx``, ``BodyVy``, ``BodyRateZ``, ``BodyRoll``, ``BodyPitch``) enter
every damper residual and no spring residual: their column of the signature matrix is Bs1's,
so the binary signature can never name Bs1 alone (``SensorIsolator`` keeps them candidates).
Their faults differ from a Bs1 change in *time* and *direction*, though: a Bs1 change
shows in Res5..7 as ``theta * x_Bs1(t)``, always along (1, 1, -1), while a gain error or an
offset of a body channel shows as ``g * H_h(t)``, with the matched regressors
``ResidualSample.H`` of :data:`ecu_fdi.core.residuals.BODY_HYPOTHESES`; a wrong body mass or
inertia as ``Z theta_body``.

:class:`BodyTest` accumulates, with the residuals' 3x3 noise covariance, the normal
equations of every model on Res5..7 (over a damper alarm episode, or with the exponential
memory ``memory_s``) and compares, once per block, the fit of Bs1 alone with the best fit
of each rival model: each channel's gain and offset together (2 parameters), the body
parameters m, Ixx, Iyy together (3). With
``red = b' A^-1 b`` the reduction of the whitened squared error a model achieves, the log
likelihood ratio of Bs1 against rival k is

    LLR_k = (red_Bs1 - red_k) / (2 gamma)

(gamma: the damper residuals' noise correlation, ``[evaluation].corr_ticks``). Bs1 is
*favoured* when every LLR_k reaches ``llr``: the data fit a Bs1 change better than any fault
of those channels (or a body-parameter error) by that margin, though each rival has more
parameters. Only then does the isolation name Bs1 alone (``SensorIsolator``'s
``exonerated``); a monitor's conviction still overrides it. The derivation, the measured
margins and the limits: ``docs/method.md#bs1-against-the-body-channels``.
"""

from __future__ import annotations

import math

import numpy as np

from ecu_fdi.contract.names import CHANNELS
from ecu_fdi.core.jit import BACKEND, kernel
from ecu_fdi.core.residuals import BODY_HYPOTHESES, N_BODY, N_HYP

#: the channels the test exonerates: those of the hypotheses (CHANNELS order mask)
BODY_TEST_CHANNELS = tuple(dict.fromkeys(ch for ch, _ in BODY_HYPOTHESES))
EXONERATED = np.isin(np.array(CHANNELS), BODY_TEST_CHANNELS)

# regressor columns: 0 Bs1, 1..N_HYP the hypotheses (BODY_HYPOTHESES order), then m, Ixx, Iyy
_N_X = 1 + N_HYP + N_BODY
#: rival models as column sets: each channel's gain and offset, then the body parameters
RIVALS: tuple[tuple[str, np.ndarray], ...] = (
    *(
        (ch, np.array([1 + i for i, (c, _) in enumerate(BODY_HYPOTHESES) if c == ch], dtype=np.intp))
        for ch in BODY_TEST_CHANNELS
    ),
    ("body parameters", np.arange(1 + N_HYP, _N_X, dtype=np.intp)),
)
# the rivals' columns as one padded table for the kernel: row k, its first _RIVAL_N[k] entries
_RIVAL_N = np.array([len(cols) for _, cols in RIVALS], dtype=np.intp)
_RIVAL_COLS = np.zeros((len(RIVALS), int(_RIVAL_N.max())), dtype=np.intp)
for _k, (_, _cols) in enumerate(RIVALS):
    _RIVAL_COLS[_k, : len(_cols)] = _cols


class BodyTest:
    """The test of the module docstring; ``step`` per tick, the decision refreshed per block.

    Two accumulations of the normal equations, both per block:

    * the *episode's*: from a damper alarm episode's start (``hold`` rising), seeded with the
      blocks of the ``lookback_s`` before it (the windows need that long to alarm), until the
      alarms have been off for ``lookback_s``. Evidence of another fault before the episode
      (a Bs2 change a minute earlier, which a rival partly fits and Bs1 does not) does not
      weigh on it. While an episode lasts the decision is the episode's alone;
    * the *long* one, with the exponential memory ``memory_s``, for the sequential tests'
      decisions, which come without a window alarm.

    ``dt``: tick (s); ``gamma``: noise correlation of the damper residuals (ticks);
    ``llr``: the margin; ``cov_tau_s``: the noise covariance's memory (frozen while a damper
    residual alarms); ``warmup_s``: data the covariance needs before the test decides;
    ``block``: ticks per decision.
    """

    def __init__(
        self,
        dt: float,
        gamma: float,
        llr: float = 10.0,
        memory_s: float = 120.0,
        cov_tau_s: float = 5.0,
        warmup_s: float = 2.0,
        block: int = 10,
        lookback_s: float = 1.0,
    ) -> None:
        if not gamma >= 1.0:
            raise ValueError(f"gamma: expected >= 1 tick, got {gamma}")
        if not llr > 0.0:
            raise ValueError(f"llr: expected > 0, got {llr}")
        if not memory_s > 0.0 or not cov_tau_s > 0.0 or not lookback_s > 0.0:
            raise ValueError(
                f"memory_s, cov_tau_s, lookback_s: expected > 0 s, got {memory_s}, {cov_tau_s}, {lookback_s}"
            )
        if block < 1:
            raise ValueError(f"block: expected >= 1 tick, got {block}")
        self.gamma = float(gamma)
        self.llr_min = float(llr)
        self.block = int(block)
        self.decay = math.exp(-dt * block / memory_s)  # per block
        self.cov_n = max(1, int(round(cov_tau_s / dt)))  # the expanding mean's length, then exponential
        self.warmup = int(math.ceil(warmup_s / dt))
        self.lookback = max(1, int(math.ceil(lookback_s / (dt * block) - 1e-9)))  # blocks
        # this block's regressors and residuals per tick: whitened and summed at its end
        self._Xb = np.zeros((block, 3, _N_X))
        self._rb = np.zeros((block, 3))
        self._quiet_tick = np.zeros(block, dtype=bool)  # no damper alarm: the tick enters the covariance
        warm()  # the kernels compiled (or loaded from their cache) now, not at a live tick
        self.reset()

    def reset(self) -> None:
        self.cov = np.zeros((3, 3))
        self.cov_count = 0
        self._W: np.ndarray | None = None
        self._ticks = 0
        self._n = 0  # ticks of this block in the buffers
        self._ring_A = np.zeros((self.lookback, _N_X, _N_X))  # the last blocks' increments
        self._ring_b = np.zeros((self.lookback, _N_X))
        self._slot = 0
        self.A = np.zeros((_N_X, _N_X))  # the long accumulation
        self.b = np.zeros(_N_X)
        self.A_ep = np.zeros((_N_X, _N_X))  # the episode's
        self.b_ep = np.zeros(_N_X)
        self.episode = False
        self._quiet = 0  # blocks without a damper alarm in the episode
        self._hold_block = False  # a damper residual alarmed in this block
        self.llr = np.full(len(RIVALS), math.nan)  # LLR of Bs1 against each rival (RIVALS order)
        self.favours_bs1 = False
        self.open = True  # neither Bs1 nor a rival favoured by the margin yet

    def step(self, r: np.ndarray, S: np.ndarray, usable: np.ndarray, H: np.ndarray, Z: np.ndarray, hold: bool) -> None:
        """One tick: r (7,), S (7, 8), usable (7,), H (3, N_HYP), Z (7, 3); ``hold``: a damper
        residual alarms (the covariance keeps what it learnt before; an episode starts). The
        tick is stored; the block is whitened, summed and decided at its end."""
        self._hold_block |= hold
        if usable[4] and usable[5] and usable[6]:
            i = self._n
            _store(i, r, S, H, Z, self._Xb, self._rb)
            self._quiet_tick[i] = not hold
            self._n = i + 1
        self._ticks += 1
        if self._ticks % self.block == 0:
            self._fold()
            self._decide()

    def _fold(self) -> None:
        """The block into the ring, the long and the episode's accumulations (whitened with the
        covariance of the blocks before it), then its quiet ticks into the covariance."""
        n = self._n
        X, rr = self._Xb[:n], self._rb[:n]
        dA, db = np.zeros((_N_X, _N_X)), np.zeros(_N_X)
        if self._W is not None and n:
            _whitened_sums(self._W, X, rr, dA, db)
        self._n = 0
        m = _covariance_fold(rr, self._quiet_tick, self.cov, self.cov_count, self.cov_n)
        if m:
            self.cov_count += m
            if self.cov_count >= self.warmup:
                if self._W is None:
                    self._W = np.zeros((3, 3))
                _inverse3(self.cov, self._W)
        s = self._slot = (self._slot + 1) % self.lookback
        self._ring_A[s] = dA
        self._ring_b[s] = db
        self.A *= self.decay
        self.b *= self.decay
        self.A += dA
        self.b += db
        if self._hold_block:
            self._quiet = 0
            if not self.episode:  # an episode starts, with the blocks before it
                self.episode = True
                self.A_ep[:] = self._ring_A.sum(axis=0)
                self.b_ep[:] = self._ring_b.sum(axis=0)
            else:
                self.A_ep += dA
                self.b_ep += db
        elif self.episode:
            self._quiet += 1
            self.A_ep += dA
            self.b_ep += db
            if self._quiet >= self.lookback:
                self.episode = False
        self._hold_block = False

    def _decide(self) -> None:
        A, b = (self.A_ep, self.b_ep) if self.episode else (self.A, self.b)
        if self._W is None or not A[0, 0] > 0.0:
            self.favours_bs1 = False
            self.open = True
            return
        llr = self.llr
        _rival_llr(A, b, _RIVAL_COLS, _RIVAL_N, self.gamma, llr)
        self.favours_bs1 = bool((llr >= self.llr_min).all())
        self.open = not self.favours_bs1 and not bool((llr <= -self.llr_min).any())


# -- kernels (ecu_fdi.core.jit: compiled by numba where it is there, the same Python elsewhere) --


@kernel
def _store(i, r, S, H, Z, Xb, rb):
    """Tick ``i`` of the block: the regressors [Bs1's, the hypotheses', m, Ixx, Iyy] of Res5..7 and Res5..7."""
    nh = H.shape[1]
    for j in range(3):
        Xb[i, j, 0] = S[4 + j, 4]
        for k in range(nh):
            Xb[i, j, 1 + k] = H[j, k]
        for k in range(Z.shape[1]):
            Xb[i, j, 1 + nh + k] = Z[4 + j, k]
        rb[i, j] = r[4 + j]


@kernel
def _whitened_sums(W, X, rr, dA, db):
    """dA += sum_t X_t' W X_t, db += sum_t X_t' W r_t over the block's ticks (X (n, 3, p), W (3, 3))."""
    n, m, p = X.shape
    XW = np.zeros((m, p))
    for t in range(n):
        for a in range(m):  # XW = W X_t
            for i in range(p):
                s = 0.0
                for c in range(m):
                    s += W[a, c] * X[t, c, i]
                XW[a, i] = s
        for i in range(p):
            s = 0.0
            for a in range(m):
                s += XW[a, i] * rr[t, a]
            db[i] += s
            for j in range(p):
                s = 0.0
                for a in range(m):
                    s += X[t, a, i] * XW[a, j]
                dA[i, j] += s


@kernel
def _reduction(A, b, cols, n):
    """b_J' A_JJ^+ b_J for the columns J = cols[:n]: the reduction of the whitened squared error a
    least-squares fit on them achieves. Cholesky with the largest remaining diagonal as pivot; a
    pivot below eps n of the first ends it (the rest of A_JJ is rank-deficient: with b in its range,
    as normal equations always are, that part explains nothing more, as in a pseudo-inverse)."""
    M = np.empty((n, n))
    v = np.empty(n)
    done = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        v[i] = b[cols[i]]
        for j in range(n):
            M[i, j] = A[cols[i], cols[j]]
    red = 0.0
    first = 0.0
    for step in range(n):
        p = -1
        for i in range(n):
            if not done[i] and (p < 0 or M[i, i] > M[p, p]):
                p = i
        d = M[p, p]
        if step == 0:
            first = d
        if not d > 2.220446049250313e-16 * n * first or not d > 0.0:
            break
        done[p] = True
        red += v[p] * v[p] / d
        for i in range(n):
            if not done[i]:
                f = M[i, p] / d
                v[i] -= f * v[p]
                for j in range(n):
                    if not done[j]:
                        M[i, j] -= f * M[p, j]
    return red


@kernel
def _rival_llr(A, b, cols, ncols, gamma, llr):
    """LLR of Bs1 alone (column 0) against each rival k (its columns cols[k, :ncols[k]]), into ``llr``."""
    red_b = b[0] * b[0] / A[0, 0]
    for k in range(cols.shape[0]):
        llr[k] = (red_b - _reduction(A, b, cols[k], ncols[k])) / (2.0 * gamma)


@kernel
def _covariance_fold(rr, quiet, cov, n0, cov_n):
    """The block's quiet ticks (rows of ``rr`` where ``quiet``) into the noise covariance ``cov``
    (in place): the expanding mean while n0 + m <= cov_n, then the exponential one (weight
    1/cov_n per tick, the newest tick last). Returns m, the ticks taken."""
    m = 0
    for t in range(rr.shape[0]):
        if quiet[t]:
            m += 1
    if m == 0:
        return 0
    if n0 + m <= cov_n:
        for i in range(3):
            for j in range(3):
                s = 0.0
                for t in range(rr.shape[0]):
                    if quiet[t]:
                        s += rr[t, i] * rr[t, j]
                cov[i, j] = (cov[i, j] * n0 + s) / (n0 + m)
    else:
        a = 1.0 - 1.0 / cov_n
        am = a**m
        for i in range(3):
            for j in range(3):
                s = 0.0
                k = m
                for t in range(rr.shape[0]):
                    if quiet[t]:
                        k -= 1
                        s += a**k / cov_n * rr[t, i] * rr[t, j]
                cov[i, j] = am * cov[i, j] + s
    return m


@kernel
def _inverse3(c, W):
    """W = (c + (1e-12 trace(c) + 1e-300) I)^-1 for a 3x3 covariance, by cofactors."""
    e = 1e-12 * (c[0, 0] + c[1, 1] + c[2, 2]) + 1e-300
    a00, a01, a02 = c[0, 0] + e, c[0, 1], c[0, 2]
    a10, a11, a12 = c[1, 0], c[1, 1] + e, c[1, 2]
    a20, a21, a22 = c[2, 0], c[2, 1], c[2, 2] + e
    k00 = a11 * a22 - a12 * a21
    k01 = a02 * a21 - a01 * a22
    k02 = a01 * a12 - a02 * a11
    det = a00 * k00 + a10 * k01 + a20 * k02
    W[0, 0], W[0, 1], W[0, 2] = k00 / det, k01 / det, k02 / det
    W[1, 0] = (a12 * a20 - a10 * a22) / det
    W[1, 1] = (a00 * a22 - a02 * a20) / det
    W[1, 2] = (a02 * a10 - a00 * a12) / det
    W[2, 0] = (a10 * a21 - a11 * a20) / det
    W[2, 1] = (a01 * a20 - a00 * a21) / det
    W[2, 2] = (a00 * a11 - a01 * a10) / det


_warm = False


def warm() -> None:
    """Compile (or load from the cache) this module's kernels once per process, on throwaway
    arrays of the types :class:`BodyTest` passes (the sample's read-only views included): a
    live ECU builds its test before its schedule starts, and a first call can take seconds."""
    global _warm
    if _warm or BACKEND != "numba":  # as Python there is nothing to prepare
        return
    _warm = True

    def ro(a: np.ndarray) -> np.ndarray:
        v = a.view()
        v.flags.writeable = False
        return v

    Xb, rb = np.zeros((2, 3, _N_X)), np.zeros((2, 3))
    _store(0, ro(np.zeros(7)), ro(np.zeros((7, 8))), ro(np.zeros((3, N_HYP))), ro(np.zeros((7, N_BODY))), Xb, rb)
    W, A, b = np.eye(3), np.zeros((_N_X, _N_X)), np.zeros(_N_X)
    _whitened_sums(W, Xb[:1], rb[:1], A, b)
    _covariance_fold(rb[:1], np.ones(2, dtype=bool), np.eye(3), 0, 10)
    _inverse3(np.eye(3), W)
    A[0, 0] = 1.0
    _rival_llr(A, b, _RIVAL_COLS, _RIVAL_N, 8.0, np.zeros(len(RIVALS)))
