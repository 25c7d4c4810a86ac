#!/usr/bin/env python3
"""Fit the residuals' noise calibration from healthy drives, and print its calibration lines.

Replays each healthy TRACE through the ECU's receive path and residual generator (no
evaluation), collects every residual with its sensitivities, and measures what the
``[evaluation]`` table of a calibration wants: ``sigma`` (the floor of each residual's
noise) and ``corr_ticks`` (the variance inflation of the coloured noise). Fit ``sigma``
on noise-free runs and ``corr_ticks`` on noisy ones (``docs/calibration.md``)::

    plant-sim run scenarios/nominal.toml --no-realtime --noise none --log clean.log
    python tools/fit_noise.py clean.log            # paste the printed lines into CAL.toml
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ecu_fdi.contract.cli import guarded
from ecu_fdi.contract.logio import read_trace
from ecu_fdi.contract.names import COMPONENTS, RESIDUALS
from ecu_fdi.core.calibration import Calibration, load_calibration
from ecu_fdi.core.ecu import Ecu, FrameTicker
from ecu_fdi.core.evaluation import EvaluationError, Evaluator

N_RES, N_COMP = len(RESIDUALS), len(COMPONENTS)


@dataclass(frozen=True, slots=True)
class NoiseFit:
    """Healthy-residual noise measured on nominal runs (what ``[evaluation]`` wants)."""

    sigma: np.ndarray  # (7,) robust 1-sigma per residual
    corr_ticks: np.ndarray  # (7,) variance inflation gamma of the regressor-weighted sums
    windows: np.ndarray  # (7,) number of windows gamma was averaged over

    def toml(self) -> str:
        """The two ``[evaluation]`` lines to paste into a calibration."""
        sig = ", ".join(f"{v:.4g}" for v in self.sigma)
        gam = ", ".join(f"{max(1.0, v):.3g}" for v in self.corr_ticks)
        return f"sigma = [{sig}]\ncorr_ticks = [{gam}]"


def fit_noise(
    r: np.ndarray, S: np.ndarray, usable: np.ndarray, cal: Calibration, window_s: float | None = None
) -> NoiseFit:
    """Fit ``sigma`` and ``corr_ticks`` from a healthy run: ``r`` (T, 7), ``S`` (T, 7, 8), ``usable`` (T, 7).

    ``sigma_j`` is 1.4826 MAD of Res_j over its usable ticks. ``gamma_j`` is measured the
    way the test uses it: over non-overlapping windows (default: the longest test window)
    with every tick usable and a resolved regressor, ``q = b^T A^-1 b`` with weights
    ``1 / sigma_j^2`` has expectation ``gamma_j p`` under H0, so ``gamma_j = sum q / sum p``.
    Model mismatch correlated with the regressors raises gamma too, which is what the test
    must tolerate. Fit ``sigma`` on noise-free runs (it is the floor under the online noise
    estimate) and ``corr_ticks`` on noisy ones.
    """
    r = np.asarray(r, dtype=float)
    S = np.asarray(S, dtype=float)
    usable = np.asarray(usable, dtype=bool) & np.isfinite(r)
    if r.ndim != 2 or r.shape[1] != N_RES or S.shape != (r.shape[0], N_RES, N_COMP) or usable.shape != r.shape:
        raise EvaluationError(
            f"fit_noise: expected r (T, {N_RES}), S (T, {N_RES}, {N_COMP}), usable (T, {N_RES}), "
            f"got {r.shape}, {S.shape}, {usable.shape}"
        )
    ev = Evaluator(cal)
    sigma = np.empty(N_RES)
    for j in range(N_RES):
        x = r[usable[:, j], j]
        if x.size < 10:
            raise EvaluationError(f"fit_noise: Res{j + 1}: expected at least 10 usable ticks, got {x.size}")
        sigma[j] = 1.4826 * np.median(np.abs(x - np.median(x)))
    n = max(2, int((window_s if window_s is not None else max(cal.evaluation.windows_s)) / cal.ecu.dt))
    nb = r.shape[0] // n
    X = S.reshape(r.shape[0], -1)[:, ev.flat] * ev.slot_valid  # (T, 7, 2)
    q_sum, p_sum, count = np.zeros(N_RES), np.zeros(N_RES), np.zeros(N_RES)
    for blk in range(nb):
        sl = slice(blk * n, (blk + 1) * n)
        ok = usable[sl].all(axis=0)
        x, rr = X[sl], r[sl]
        e = (x * x * ev.inv_unit2).mean(axis=0)  # (7, 2) mean square compression speed
        res = ev.slot_valid & (e >= ev.vmin2)
        for j in np.flatnonzero(ok & res.any(axis=1)):
            xs = x[:, j, res[j]] / sigma[j]
            A = xs.T @ xs
            b = xs.T @ (rr[:, j] / sigma[j])
            if np.linalg.cond(A) > 1.0 / (1.0 - ev.cfg.max_collinearity) ** 2:
                continue
            q_sum[j] += b @ np.linalg.solve(A, b)  # GLR numerator: E = gamma p under H0
            p_sum[j] += res[j].sum()
            count[j] += 1
    gamma = np.where(p_sum > 0, q_sum / np.maximum(p_sum, 1), np.nan)
    return NoiseFit(sigma, gamma, count)


class _ResidualRecorder(Ecu):
    """The ECU up to its residuals: each tick records r, S and usable, and evaluates nothing."""

    def __init__(self, cal: Calibration) -> None:
        super().__init__(cal)
        self.r: list[np.ndarray] = []
        self.S: list[np.ndarray] = []
        self.usable: list[np.ndarray] = []

    def tick(self, t: float, overrun: bool = False, tx_failed: int = 0) -> None:  # type: ignore[override]
        inp = self.receiver.tick_input(t, overrun, tx_failed)
        s = self.core.residuals.step(inp.values, inp.fresh, inp.valid)
        self.r.append(np.array(s.r))
        self.S.append(np.array(s.S))
        self.usable.append(np.array(s.usable))


def collect(trace: Path, cal: Calibration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """r (T, 7), S (T, 7, 8), usable (T, 7) of one trace, tick by tick as the ECU forms them."""
    rec = _ResidualRecorder(cal)
    ticker = FrameTicker(rec)
    for frame in read_trace(trace):
        ticker.feed(frame)
    return np.array(rec.r), np.array(rec.S), np.array(rec.usable)


def _main(args: argparse.Namespace) -> int:
    cal = load_calibration(args.calibration)
    parts = [collect(Path(t), cal) for t in args.traces]
    r, S, u = (np.concatenate(x) for x in zip(*parts, strict=True))
    keep = u.any(axis=1)
    fit = fit_noise(r[keep], S[keep], u[keep], cal)
    print(
        f"# fitted on {len(args.traces)} trace(s), {int(keep.sum())} usable ticks; windows per residual: "
        + ", ".join(f"{int(n)}" for n in fit.windows)
    )
    print("[evaluation]")
    print(fit.toml())
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="fit_noise.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("traces", nargs="+", metavar="TRACE", help="healthy drives (any trace format ecu-fdi replay reads)")
    p.add_argument(
        "--calibration",
        metavar="CAL.toml",
        help="the calibration whose vehicle and filters to use (default: the shipped one)",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    args = p.parse_args(argv)
    try:
        return guarded(_main, args, "fit_noise")
    except EvaluationError as exc:  # an FdiError, but say which trace is too short
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
