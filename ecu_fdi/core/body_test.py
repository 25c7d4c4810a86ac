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
            X = self._Xb[i]
            X[:, 0] = S[4:, 4]
            X[:, 1 : 1 + N_HYP] = H
            X[:, 1 + N_HYP :] = Z[4:]
            self._rb[i] = r[4:]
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
        if self._W is not None and n:
            XW = np.matmul(self._W, X)
            dA = np.einsum("tki,tkj->ij", X, XW)
            db = np.einsum("tki,tk->i", XW, rr)
        else:
            dA, db = np.zeros((_N_X, _N_X)), np.zeros(_N_X)
        q = rr[self._quiet_tick[:n]]
        self._n = 0
        if len(q):
            n0, m = self.cov_count, len(q)
            if n0 + m <= self.cov_n:  # first the expanding mean
                self.cov = (self.cov * n0 + q.T @ q) / (n0 + m)
            else:  # then the exponential one, weight 1/cov_n per tick, the newest tick last
                a = 1.0 - 1.0 / self.cov_n
                w = a ** np.arange(m - 1, -1, -1) / self.cov_n
                self.cov = a**m * self.cov + (q.T * w) @ q
            self.cov_count = n0 + m
            if self.cov_count >= self.warmup:
                c = self.cov
                self._W = np.linalg.inv(c + (1e-12 * np.trace(c) + 1e-300) * np.eye(3))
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
        red_b = b[0] * b[0] / A[0, 0]
        llr = self.llr
        for k, (_name, cols) in enumerate(RIVALS):
            bk = b[cols]
            # least squares (a rival not excited at all, its regressors zero, explains nothing)
            red = float(bk @ np.linalg.lstsq(A[np.ix_(cols, cols)], bk, rcond=None)[0])
            llr[k] = (red_b - red) / (2.0 * self.gamma)
        self.favours_bs1 = bool((llr >= self.llr_min).all())
        self.open = not self.favours_bs1 and not bool((llr <= -self.llr_min).any())
