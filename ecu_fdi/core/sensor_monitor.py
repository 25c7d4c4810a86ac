"""Signal-level sensor monitors: one tick on the decoded values of ``TickInput``.

Pure and fixed-step, like the rest of the core (``docs/method.md#sensor-faults``). What a
single signal shows about its own sensor, without the model:

* **stuck in range** (DTC C1Bxx-2A): the decoded value stays within ``stuck_band_lsb``
  LSB (its DBC scale) of where the run started for ``stuck_window_s`` while the car moves
  (``|BodyVx| >= moving_speed_mps``, BodyVx valid). Every channel watched carries noise of
  several LSB (``docs/calibration.md``) and moves with the road and the driving, so a live
  sensor leaves that band within a few samples; one that holds it has frozen. The motor
  torques are not watched (:data:`ecu_fdi.core.dtc.STUCK_CHANNELS`): a coasting wheel's
  torque may hold still as long as it coasts. Result per channel: FAILED once the band
  held for the window; PASSED while the channel left its band within the last window;
  NOT_COMPLETED otherwise (not moving, the channel invalid, or not yet a window since the
  monitor was enabled). A failed channel is *convicted*: the residuals that read it are
  suspended and it is the isolation's candidate. It stays convicted (``stuck``) until it is
  seen to leave its band while the car moves: at a stop the test cannot run, and a stuck
  spring-force sensor whose conviction lapsed there fired its spring residual as the car
  pulled away, 0.45 s before the monitor could convict it again (a Ks2 blamed alone in the
  fleet campaign).
* **means of the residuals** (:class:`BiasMonitor`, DTC C1B0x-28 for the spring-force
  offsets): no component fault gives a residual a mean, a sensor offset does. A constant
  offset delta on ``SpringForce_i`` shifts the corner's ResX_i by -delta, so Res5..Res7 by
  -delta times the corner's combination coefficients (FL (1, 1, -1), FR (1, 0, 0),
  RL (0, 1, 0), RR (0, 0, 1)), and a gain error's static part g Fs_i the same way. An
  offset already there at the trip's start is not seen: the load estimate takes it for
  payload (``docs/method.md#sensor-faults``).
* **invalid / out of range**: a raw value outside the DBC range (a sensor's
  signal-not-available value) never reaches the core: the receive path rejects its frame,
  so it shows as the node's invalid-data DTC (U...-81) and suspends the residuals reading
  the node (``docs/contract.md``). Nothing is repeated here.

Channels in ``ecu_fdi.contract.names.CHANNELS`` order; no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ecu_fdi.contract.names import CHANNEL_INDEX, CHANNELS
from ecu_fdi.core.jit import BACKEND, kernel

_NC, _PASSED, _FAILED = 0, 1, 2  # ecu_fdi.core.dem.TestResult values


@dataclass(frozen=True, slots=True)
class SensorMonitorConfig:
    """Parameters of the signal-level monitors (defaults documented in docs/method.md#sensor-faults)."""

    stuck_window_s: float = 0.45  # a band held this long while moving is a stuck sensor (< confirm_wait_s)
    stuck_band_lsb: float = 1.0  # a change of at most this many LSB is no change (one LSB of dither)
    moving_speed_mps: float = 2.0  # the enable condition: the car moves at least this fast
    bias_tau_s: float = 0.5  # time constant of each of the two cascaded exponential means of the residuals
    bias_threshold_n: float = 100.0  # a damper residual's mean beyond this (N): a sensor fault
    spring_bias_threshold_mps: float = 0.008  # a spring residual's mean beyond this (m/s): a sensor fault
    confirm_wait_s: float = 0.5  # a component whose column a sensor's strictly contains is named after this
    # Bs1 against the body channels (core.body_test.BodyTest, docs/method.md#bs1-against-the-body-channels)
    body_llr: float = 10.0  # Bs1 is named alone once it fits better than every rival by this log likelihood ratio
    body_memory_s: float = 120.0  # the exponential memory of the test's normal equations
    body_cov_tau_s: float = 5.0  # the memory of the damper residuals' noise covariance
    body_warmup_s: float = 2.0  # the covariance's data before the test decides

    def __post_init__(self) -> None:
        if not 0.05 <= self.stuck_window_s <= 60.0:
            raise ValueError(f"stuck_window_s: expected 0.05..60 s, got {self.stuck_window_s}")
        if not 0.0 <= self.stuck_band_lsb <= 100.0:
            raise ValueError(f"stuck_band_lsb: expected 0..100 LSB, got {self.stuck_band_lsb}")
        if not self.moving_speed_mps > 0.0:
            raise ValueError(f"moving_speed_mps: expected > 0, got {self.moving_speed_mps}")
        if not 0.01 <= self.bias_tau_s <= 60.0:
            raise ValueError(f"bias_tau_s: expected 0.01..60 s, got {self.bias_tau_s}")
        if not self.bias_threshold_n > 0.0:
            raise ValueError(f"bias_threshold_n: expected > 0 N, got {self.bias_threshold_n}")
        if not self.spring_bias_threshold_mps > 0.0:
            raise ValueError(f"spring_bias_threshold_mps: expected > 0 m/s, got {self.spring_bias_threshold_mps}")
        if not 0.0 <= self.confirm_wait_s <= 60.0:
            raise ValueError(f"confirm_wait_s: expected 0..60 s, got {self.confirm_wait_s}")
        if not self.body_llr > 0.0:
            raise ValueError(f"body_llr: expected > 0, got {self.body_llr}")
        for name in ("body_memory_s", "body_cov_tau_s", "body_warmup_s"):
            if not 0.0 < getattr(self, name) <= 3600.0:
                raise ValueError(f"{name}: expected 0..3600 s, got {getattr(self, name)}")


class SensorMonitor:
    """The stuck monitor of the watched channels (see the module docstring).

    ``lsb``: (n_channels,) the DBC scale of each channel; ``watched``: channel names the
    stuck monitor runs on; ``dt``: the tick period.
    """

    def __init__(
        self, lsb: np.ndarray, watched: tuple[str, ...], dt: float, cfg: SensorMonitorConfig | None = None
    ) -> None:
        self.cfg = cfg or SensorMonitorConfig()
        lsb = np.asarray(lsb, dtype=float)
        if lsb.shape != (len(CHANNELS),) or not (lsb > 0).all():
            raise ValueError(f"lsb: expected {len(CHANNELS)} DBC scales > 0, got {lsb}")
        unknown = [w for w in watched if w not in CHANNEL_INDEX]
        if unknown:
            raise ValueError(f"watched: expected channels of {', '.join(CHANNELS)}, got {unknown}")
        self.watched = np.zeros(len(CHANNELS), dtype=bool)
        self.watched[[CHANNEL_INDEX[w] for w in watched]] = True
        self.band = self.cfg.stuck_band_lsb * lsb + 1e-9 * lsb  # decoded values are multiples of the LSB
        self.window = max(1, int(round(self.cfg.stuck_window_s / dt)))
        self.still_ticks = max(1, int(round(0.03 / dt)))  # 30 ms
        self._vx = CHANNEL_INDEX["BodyVx"]
        self.reset()
        warm()  # the kernels compiled (or loaded from their cache) now, not at a live tick

    def reset(self) -> None:
        n = len(CHANNELS)
        self.tick = 0
        self._lo = np.full(n, np.nan)
        self._hi = np.full(n, np.nan)
        self._start = np.zeros(n, dtype=np.int64)  # tick at which the current run began
        self._moved = np.zeros(n, dtype=bool)  # the run began with a move (not with the enable)
        self._enabled = np.zeros(n, dtype=bool)
        self._latched = np.zeros(n, dtype=bool)  # convicted, not seen to move since
        #: per channel: ecu_fdi.core.dem.TestResult of the stuck test this tick
        self.result = np.zeros(n, dtype=np.int8)
        #: per channel: convicted (the test failed, and the channel has not moved while enabled since)
        self.stuck = np.zeros(n, dtype=bool)
        #: per channel: no change beyond the band for 50 ms while enabled (suspicious, not convicted)
        self.still = np.zeros(n, dtype=bool)

    def step(self, values: np.ndarray, fresh: np.ndarray, valid: np.ndarray) -> None:
        n = len(CHANNELS)
        self.result = np.empty(n, dtype=np.int8)
        self.stuck = np.empty(n, dtype=bool)
        self.still = np.empty(n, dtype=bool)
        _stuck_step(
            np.asarray(values, dtype=float),
            np.asarray(fresh, dtype=bool),
            np.asarray(valid, dtype=bool),
            self.watched,
            self.band,
            self._vx,
            self.cfg.moving_speed_mps,
            self.tick,
            self.window,
            self.still_ticks,
            self._lo,
            self._hi,
            self._start,
            self._moved,
            self._enabled,
            self._latched,
            self.result,
            self.stuck,
            self.still,
        )
        self.tick += 1


#: Res5..Res7 per unit offset (+1 N) of SpringForce_FL, _FR, _RL, _RR (columns): ResX_i = F'_i - Fs_i - Bs_i v_i
#: combined as Res5 = ResA + ResB, Res6 = ResA + ResC, Res7 = -ResA + ResD.
OFFSET_DIRECTIONS: np.ndarray = -np.array([[1.0, 1.0, 0.0, 0.0], [1.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 1.0]])


class BiasMonitor:
    """The means of the residuals: a sensor fault's signature that no component fault has.

    A spring change shows in Res_i as theta v_i, a damper change in Res5..Res7 as
    c Bs_k theta v_k: both have no mean. A sensor offset (or a gain's static part, or a
    drift) leaves one: WheelSpeedZ_i or BodyVz offsets shift Res_i, a spring-force offset
    the damper residuals. ``step(r, usable)`` once per tick keeps a mean of each residual
    while it is usable: two cascaded exponential means of time constant ``bias_tau_s``
    (a second-order low-pass: a component fault's theta v at the body's 1.5 Hz passes at
    4 %, at the wheel's 10 Hz at 0.1 %). Settled after 3 ``bias_tau_s`` of usable ticks.
    After it:

    * ``biased`` (7,): the mean is beyond its threshold (``spring_bias_threshold_mps`` for
      Res1..Res4, ``bias_threshold_n`` for Res5..Res7) after a full time constant;
    * ``clear``: every mean within half its threshold after a full time constant (no
      offset anywhere);
    * ``convicted`` (4,): the damper residuals' means are one corner's spring-force offset
      (least squares on :data:`OFFSET_DIRECTIONS`, the rest within half the threshold) and
      that corner's spring residual has no mean (a WheelSpeedZ_i offset would);
      ``estimate`` (4,) each corner's fitted offset, N; ``result`` (4,) the TestResult of
      each corner's bias DTC (C1B0x-28).
    """

    def __init__(self, dt: float, cfg: SensorMonitorConfig | None = None) -> None:
        self.cfg = cfg or SensorMonitorConfig()
        self.alpha = min(1.0, dt / self.cfg.bias_tau_s)
        self.settle = max(1, int(round(3.0 * self.cfg.bias_tau_s / dt)))  # the cascade's step reaches 80 %
        self.rise_ticks = max(1, int(round(0.03 / dt)))
        self.thr = np.array([self.cfg.spring_bias_threshold_mps] * 4 + [self.cfg.bias_threshold_n] * 3)
        d = OFFSET_DIRECTIONS
        self._pinv = d / (d * d).sum(axis=0)  # column-wise least squares: delta_i = d_i . b / |d_i|^2
        self.reset()
        warm()  # the kernels compiled (or loaded from their cache) now, not at a live tick

    def reset(self) -> None:
        self.mean = np.zeros(7)
        self._stage = np.zeros(7)  # the first of the two cascaded exponential means
        self.n = np.zeros(7, dtype=np.int64)  # consecutive usable ticks per residual
        self.biased = np.zeros(7, dtype=bool)
        self.rising = np.zeros(7, dtype=bool)
        self.result = np.zeros(4, dtype=np.int8)
        self.convicted = np.zeros(4, dtype=bool)
        self.clear = False
        self.estimate = np.full(4, np.nan)

    def step(self, r: np.ndarray, usable: np.ndarray) -> None:
        self.biased = np.empty(7, dtype=bool)
        self.rising = np.empty(7, dtype=bool)
        small = np.empty(7, dtype=bool)
        settled = np.empty(7, dtype=bool)
        self.clear = bool(  # the two exponential means move on in place
            _bias_step(
                np.asarray(r, dtype=float),
                np.asarray(usable, dtype=bool),
                self.alpha,
                self.settle,
                self.rise_ticks,
                self.thr,
                self._stage,
                self.mean,
                self.n,
                self.biased,
                self.rising,
                small,
                settled,
            )
        )
        if settled[4:].all():
            dm = self.mean[4:]
            delta = dm @ self._pinv  # (4,) the offset of each corner that best explains the damper means
            self.estimate = delta
            self.convicted = np.empty(4, dtype=bool)
            self.result = np.empty(4, dtype=np.int8)
            _bias_fit(dm, delta, OFFSET_DIRECTIONS, float(self.thr[4]), small, self.convicted, self.result)
        else:
            self.estimate = np.full(4, np.nan)
            self.convicted = np.zeros(4, dtype=bool)
            self.result = np.zeros(4, dtype=np.int8)


# -- kernels (ecu_fdi.core.jit: compiled by numba where it is there, the same Python elsewhere) --


@kernel
def _stuck_step(
    v, fresh, valid, watched, band, vx, moving_speed, tick, window, still_ticks, lo, hi, start, moved, enabled,
    latched, result, stuck, still,
):  # fmt: skip
    """SensorMonitor.step on arrays: lo, hi, start, moved, enabled, latched in place; result, stuck, still out."""
    moving = valid[vx] and math.isfinite(v[vx]) and abs(v[vx]) >= moving_speed
    for i in range(v.shape[0]):
        x = v[i]
        en = watched[i] and valid[i] and math.isfinite(x) and moving
        start_run = en and not enabled[i]  # enabled this tick: a run starts here
        upd = en and fresh[i] and not start_run
        lo_i, hi_i = lo[i], hi[i]
        if upd:  # fmin / fmax: a NaN bound (no run yet) takes the value
            lo_i = lo_i if lo_i <= x else x
            hi_i = hi_i if hi_i >= x else x
        moved_now = upd and hi_i - lo_i > band[i]
        if start_run or moved_now:
            lo[i] = x
            hi[i] = x
            start[i] = tick
            moved[i] = moved_now
        else:
            lo[i] = lo_i
            hi[i] = hi_i
            moved[i] = moved[i] and en
        enabled[i] = en
        held = en and tick - start[i] >= window
        # a convicted channel stays stuck until it is seen to move while the car moves: a stop
        # (the test cannot run) or a dropout is no evidence that it works again
        if held:
            latched[i] = True
        elif moved_now:
            latched[i] = False
        stuck[i] = held or latched[i]
        result[i] = _FAILED if held else (_PASSED if en and moved[i] else _NC)
        # still for a few samples: a live channel moves every sample or two, so this is the
        # first sign of a stuck sensor (the isolation waits on it), long before the window
        still[i] = en and tick - start[i] >= still_ticks


@kernel
def _bias_step(x, ok, a, settle, rise_ticks, thr, stage, mean, n, biased, rising, small, settled):
    """BiasMonitor.step's two exponential means and flags, in place; returns ``clear``."""
    clear = True
    for i in range(x.shape[0]):
        if ok[i]:
            if n[i] == 0:
                stage[i] = x[i]
                mean[i] = x[i]
            else:
                stage[i] = stage[i] + a * (x[i] - stage[i])
                mean[i] = mean[i] + a * (stage[i] - mean[i])
            n[i] += 1
        else:
            n[i] = 0
        s = n[i] >= settle
        m = abs(mean[i])
        settled[i] = s
        biased[i] = s and m > thr[i]
        # the first stage (one exponential mean) rising beyond a sixth of the threshold: the
        # first sign of a new offset or gain step, long before the cascade settles
        rising[i] = n[i] >= rise_ticks and abs(stage[i]) > thr[i] / 6.0
        small[i] = s and m < 0.5 * thr[i]
        clear = clear and small[i]
    return clear


@kernel
def _bias_fit(dm, delta, directions, thr, small, convicted, result):
    """Which corner's spring-force offset the damper means are (BiasMonitor.step, once settled)."""
    damper_clear = small[4] and small[5] and small[6]
    for c in range(delta.shape[0]):
        # the largest misfit |dm_j - d_jc delta_c| over the damper residuals (NaN: no fit)
        rest = 0.0
        for j in range(dm.shape[0]):
            e = abs(dm[j] - directions[j, c] * delta[c])
            if e > rest or e != e:
                rest = e
        fits = abs(delta[c]) > thr and rest < 0.5 * thr and small[c]
        convicted[c] = fits
        result[c] = _FAILED if fits else (_PASSED if damper_clear else _NC)


_warm = False


def warm() -> None:
    """Compile (or load from the cache) this module's kernels once per process, on throwaway
    arrays of the types the monitors pass: a live ECU builds its monitors before its schedule
    starts, and the first call of a numba kernel can take seconds (much more in an emulator)."""
    global _warm
    if _warm or BACKEND != "numba":  # as Python there is nothing to prepare
        return
    _warm = True
    n = len(CHANNELS)
    f, b, i = np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=np.int64)
    _stuck_step(
        f,
        b,
        b,
        b,
        f,
        0,
        1.0,
        0,
        1,
        1,
        f.copy(),
        f.copy(),
        i,
        b.copy(),
        b.copy(),
        b.copy(),
        np.zeros(n, np.int8),
        b.copy(),
        b.copy(),
    )
    x, m, k = np.zeros(7), np.zeros(7, dtype=bool), np.zeros(7, dtype=np.int64)
    xr, mr = x.view(), m.view()  # the residual sample's read-only views (r, and usable when nothing masks it)
    xr.flags.writeable = mr.flags.writeable = False
    for xs, ms in ((x, m), (xr, m), (xr, mr)):
        _bias_step(xs, ms, 0.1, 1, 1, np.ones(7), x.copy(), x.copy(), k, m.copy(), m.copy(), m.copy(), m.copy())
    _bias_fit(np.zeros(3), np.zeros(4), OFFSET_DIRECTIONS, 1.0, m, np.zeros(4, dtype=bool), np.zeros(4, dtype=np.int8))
