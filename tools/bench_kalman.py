#!/usr/bin/env python3
"""Benchmark: the ECU's vectorised Kalman bank against filterpy's KalmanFilter, same channels.

Ours: :class:`ecu_fdi.core.kalman.KalmanBank` with the design and channel count of the ECU's
residual generator under the shipped calibration (20 channels, 200 Hz, 8 Hz rate
bandwidth), driven by the call path of ``ResidualGenerator.step`` on a tick with every
input fresh and valid: ``bank.predict(u)`` then ``bank.update(z)``.

Peer, in the same run, on the same seeded signals: one filterpy ``KalmanFilter`` per
channel with the same ``F``, ``H``, ``B``, ``Q`` and ``R``, each doing
``predict(u=...)`` + ``update(z)`` per step (the full filter: covariance propagation and
gain at every step). Also timed: filterpy's ``predict_steadystate`` +
``update_steadystate`` with our gain, the same fixed-gain arithmetic as ours.

Signals: per channel, two sines (seeded frequencies 0.2..5 Hz, amplitudes, phases) plus
white noise, and a known input ``u`` of the size of the ECU's integral increments.

Initialisation (``--init``): ``steady`` (default) starts filterpy at the steady-state
posterior covariance, so its gain equals ours from the first step and the comparison is
steady state against steady state; ``cold`` starts it at ``P = 1e3 I`` and lets the
covariance converge. Either way, agreement is checked after convergence: from the first
step after which every filterpy gain stays within 1e-9 of ours, plus the filter's
settling time to 1e-12 (the early-gain transient of a cold start has died out by then).
The check is per state row (value, rate, acceleration): max |ours - filterpy| over that
window, relative to max |state|; it must be <= 1e-9.

Timing: best of ``--repeat`` runs of ``--steps`` steps each, in us per step for all
channels; ratio = filterpy's time / ours (> 1: ours faster). Verification runs in a
separate, untimed pass. Prints figures; asserts nothing.

    .venv/bin/python tools/bench_kalman.py [--steps K] [--repeat N] [--init steady|cold] [--json PATH]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

SEED = 20240611
#: agreement required after convergence, relative to the largest |state| of the row
REL_TOL = 1e-9
COLD_P0 = 1e3


def make_signals(n_ch: int, n_steps: int, dt: float, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """Seeded measurements z (K, N) and known inputs u (K, N)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps)[:, None] * dt
    f = rng.uniform(0.2, 5.0, (2, n_ch))
    a = rng.uniform(0.1, 3.0, (2, n_ch))
    ph = rng.uniform(0.0, 2.0 * np.pi, (2, n_ch))
    clean = a[0] * np.sin(2 * np.pi * f[0] * t + ph[0]) + a[1] * np.sin(2 * np.pi * f[1] * t + ph[1])
    z = clean + rng.normal(0.0, 0.02, (n_steps, n_ch)) * a.sum(axis=0)
    # u = -dI: a running integral's increment per tick (dt times a bounded value-type term)
    u = -dt * rng.uniform(0.5, 2.0, n_ch) * np.cos(2 * np.pi * rng.uniform(0.1, 2.0, n_ch) * t)
    return np.ascontiguousarray(z), np.ascontiguousarray(u)


def ecu_design():
    """The steady-state design and channel count the ECU's residual generator uses."""
    from ecu_fdi.core.calibration import load_calibration
    from ecu_fdi.core.residuals import ResidualGenerator

    gen = ResidualGenerator(load_calibration())
    return gen.design, gen.n_channels


def filterpy_bank(des, z0: np.ndarray, init: str) -> list:
    from filterpy.kalman import KalmanFilter

    filters = []
    for z in z0.tolist():
        kf = KalmanFilter(dim_x=3, dim_z=1)
        kf.F, kf.H, kf.B = des.F.copy(), des.H.copy(), des.B.copy()
        kf.Q, kf.R = des.Q.copy(), des.R.copy()
        kf.x = np.array([[z], [0.0], [0.0]])
        kf.P = des.P_post.copy() if init == "steady" else np.eye(3) * COLD_P0
        kf.K = des.K.reshape(3, 1).copy()  # used by the *_steadystate forms only
        filters.append(kf)
    return filters


def run_ours(des, n_ch: int, z: np.ndarray, u: np.ndarray, record: bool = False):
    from ecu_fdi.core.kalman import KalmanBank

    bank = KalmanBank(des, n_ch)
    bank.reset(z[0])
    predict, update = bank.predict, bank.update
    if record:
        out = np.empty((len(z), 3, n_ch))
        out[0] = bank.x
        for k in range(1, len(z)):
            predict(u[k])
            update(z[k])
            out[k] = bank.x
        return out
    t0 = time.perf_counter()
    for k in range(1, len(z)):
        # the per-tick path of ResidualGenerator.step: predict with the known input, update all
        predict(u[k])
        update(z[k])
    return time.perf_counter() - t0


def run_filterpy(des, z: np.ndarray, u: np.ndarray, init: str, steadystate: bool = False, record: bool = False):
    filters = filterpy_bank(des, z[0], init)
    zl, ul = z.tolist(), u.tolist()  # plain floats: filterpy's cheapest scalar inputs
    if record:
        n_ch = z.shape[1]
        out = np.empty((len(z), 3, n_ch))
        gains = np.empty((len(z), 3, n_ch))
        out[0] = np.array([kf.x[:, 0] for kf in filters]).T
        gains[0] = np.nan
        for k in range(1, len(z)):
            for c, kf in enumerate(filters):
                kf.predict(u=ul[k][c])
                kf.update(zl[k][c])
                out[k, :, c] = kf.x[:, 0]
                gains[k, :, c] = kf.K[:, 0]
        return out, gains
    pairs = [
        (kf.predict_steadystate, kf.update_steadystate) if steadystate else (kf.predict, kf.update) for kf in filters
    ]
    t0 = time.perf_counter()
    for k in range(1, len(z)):
        zk, uk = zl[k], ul[k]
        for c, (predict, update) in enumerate(pairs):
            predict(u=uk[c])
            update(zk[c])
    return time.perf_counter() - t0


def best_of(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        gc.collect()
        best = min(best, fn())
    return best


def verify(des, n_ch: int, z: np.ndarray, u: np.ndarray, init: str) -> dict:
    """Max |ours - filterpy| per state row after convergence (see the module docstring)."""
    ours = run_ours(des, n_ch, z, u, record=True)
    theirs, gains = run_filterpy(des, z, u, init, record=True)
    gain_err = np.max(np.abs(gains - des.K[None, :, None]) / np.abs(des.K)[None, :, None], axis=(1, 2))
    off = np.nonzero(~(gain_err[1:] <= 1e-9))[0]  # steps 1.. whose gain is not yet converged
    k_gain = 1 if off.size == 0 else int(off[-1]) + 2
    settle = int(math.ceil(des.settling_time(1e-12) / des.dt))
    start = k_gain + settle
    if start >= len(z) - 1:
        raise SystemExit(
            f"error: --steps {len(z)} is too short to verify: filterpy's gain converges at step "
            f"{k_gain} and the filter settles in {settle} more steps; use --steps >= {start + 100}"
        )
    diff = np.abs(ours[start:] - theirs[start:]).max(axis=(0, 2))
    scale = np.abs(theirs[start:]).max(axis=(0, 2))
    rel = diff / scale
    return {
        "gain_converged_step": k_gain,
        "settle_steps": settle,
        "window_start": start,
        "max_abs_diff": diff.tolist(),
        "max_abs_state": scale.tolist(),
        "max_rel_diff": rel.tolist(),
        "max_abs_diff_whole_run": np.abs(ours - theirs).max(axis=(0, 2)).tolist(),
        "agree": bool(np.all(rel <= REL_TOL)),
    }


def bench(steps: int, repeat: int, init: str) -> dict:
    des, n_ch = ecu_design()
    z, u = make_signals(n_ch, steps, des.dt)
    check = verify(des, n_ch, z, u, init)
    ours_s = best_of(lambda: run_ours(des, n_ch, z, u), repeat)
    fp_s = best_of(lambda: run_filterpy(des, z, u, init), repeat)
    fp_ss_s = best_of(lambda: run_filterpy(des, z, u, init, steadystate=True), repeat)
    per = 1e6 / (steps - 1)
    return {
        "n_channels": n_ch,
        "steps": steps,
        "dt": des.dt,
        "init": init,
        "repeat": repeat,
        "ours_us": ours_s * per,
        "filterpy_us": fp_s * per,
        "filterpy_steadystate_us": fp_ss_s * per,
        "check": check,
    }


def rows(r: dict) -> tuple[list[dict], list[dict]]:
    """Table rows and checks for tools/bench_all.py."""
    n = r["n_channels"]
    table = [
        {
            "figure": f"Kalman step, {n} ch, vs filterpy predict+update",
            "unit": "us/step",
            "ours": r["ours_us"],
            "peer": r["filterpy_us"],
            "ratio": r["filterpy_us"] / r["ours_us"],
            "target": "none set (~100x expected, docs/method.md#the-filter)",
            "met": None,
        },
        {
            "figure": f"Kalman step, {n} ch, vs filterpy *_steadystate",
            "unit": "us/step",
            "ours": r["ours_us"],
            "peer": r["filterpy_steadystate_us"],
            "ratio": r["filterpy_steadystate_us"] / r["ours_us"],
            "target": "none set",
            "met": None,
        },
    ]
    c = r["check"]
    checks = [
        {
            "check": f"Kalman estimates = filterpy's (from step {c['window_start']}, init {r['init']})",
            "value": "max rel |diff| value/rate/acc " + " / ".join(f"{v:.1e}" for v in c["max_rel_diff"]),
            "ok": c["agree"],
        }
    ]
    return table, checks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3000, help="filter steps per run (default 3000 = 15 s at 200 Hz)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each; the best is reported (default 3)")
    ap.add_argument(
        "--init",
        choices=("steady", "cold"),
        default="steady",
        help="filterpy's initial covariance: the steady state (default) or 1e3 I",
    )
    ap.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON to PATH")
    args = ap.parse_args(argv)
    if args.steps < 2 or args.repeat < 1:
        ap.error(f"expected --steps >= 2 and --repeat >= 1, got {args.steps} and {args.repeat}")

    r = bench(args.steps, args.repeat, args.init)
    c = r["check"]
    n = r["n_channels"]
    print(
        f"channels: {n} (the ECU's residual bank), {r['steps']} steps at {1 / r['dt']:g} Hz, "
        f"seeded signals (seed {SEED}), best of {r['repeat']}"
    )
    print(f"ours    : KalmanBank predict(u) + update(z)             : {r['ours_us']:9.2f} us/step")
    print(
        f"peer    : {n} x filterpy KalmanFilter predict + update    : {r['filterpy_us']:9.2f} us/step  "
        f"(ours {r['filterpy_us'] / r['ours_us']:.1f}x faster)"
    )
    print(
        f"also    : {n} x filterpy predict/update_steadystate       : {r['filterpy_steadystate_us']:9.2f} us/step  "
        f"(ours {r['filterpy_steadystate_us'] / r['ours_us']:.1f}x faster)"
    )
    print(
        f"filterpy init: {'steady-state covariance' if r['init'] == 'steady' else f'P = {COLD_P0:g} I (cold)'}; "
        f"its gains within 1e-9 of ours from step {c['gain_converged_step']}, "
        f"+ {c['settle_steps']} steps to settle: compared from step {c['window_start']}"
    )
    for name, d, s, w in zip(
        ("value", "rate", "acc"), c["max_abs_diff"], c["max_abs_state"], c["max_abs_diff_whole_run"], strict=True
    ):
        print(
            f"  {name:5s}: max |ours - filterpy| {d:.2e} (max |state| {s:.3g}, relative {d / s:.1e}); whole run {w:.2e}"
        )
    print(f"estimates agree (relative <= {REL_TOL:g}): {'yes' if c['agree'] else 'NO'}")
    if args.json:
        table, checks = rows(r)
        args.json.write_text(json.dumps({"bench": "kalman", "rows": table, "checks": checks, "raw": r}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
