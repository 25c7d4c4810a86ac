"""The diagnoser's calibration: its own data, separate from the plant's truth.

A calibration is a TOML file validated on load (``ecu_fdi/core/calibrations/default.toml``
describes the default vehicle, set A). Each table maps to one frozen dataclass below; the
module that uses a table owns its dataclass's fields and their meaning. How to calibrate
a new car: ``docs/calibration.md``.

===============  ======================  ==========================================
table            dataclass               used by
===============  ======================  ==========================================
``[ecu]``        :class:`EcuConfig`      core (rate), shell
``[vehicle]``    :class:`VehicleNominal` residuals (nominal body and suspension)
``[sensors]``    :class:`SensorConfig`   rx (the gradient check's noise band; the residuals' is ``[evaluation]``)
``[kalman]``     :class:`KalmanConfig`   kalman (derivative filter design)
``[rx]``         :class:`RxConfig`       rx (timeouts, E2E state machine)
``[evaluation]`` :class:`EvalConfig`     evaluation (tests, thresholds, identification)
``[dem]``        :class:`DemConfig`      dem (debouncing, DTC status handling)
``[uncertainty]`` :class:`UncertaintyConfig` evaluation (parameter uncertainty in the thresholds)
``[sequential]`` :class:`SequentialConfig` sequential (evidence over minutes: CUSUM bank, excitation)
``[load]``       :class:`LoadConfig`     load (each trip's payload), diagnoser
``[learning]``   :class:`LearningConfig` learning (per-car baseline: targets, plausibility)
``[baseline]``   :class:`BaselineInfo`   written by the learning; parsed and validated only
===============  ======================  ==========================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path

import numpy as np

from ecu_fdi.contract.config import load_file, require

#: The shipped calibration of the default vehicle (package data: a wheel carries it).
DEFAULT_CALIBRATION = Path(str(files("ecu_fdi.core").joinpath("calibrations", "default.toml")))


@dataclass(frozen=True, slots=True)
class EcuConfig:
    rate_hz: float = 200.0  # fixed step of the core

    def validate(self, where: str) -> None:
        require(10.0 <= self.rate_hz <= 10_000.0, f"{where}.rate_hz", f"expected 10..10000 Hz, got {self.rate_hz}")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


#: the damper shape's slopes, in the order of a learned baseline's record (relative to Bs)
SHAPE_SLOPES = ("compression", "rebound", "compression_high", "rebound_high")


@dataclass(frozen=True, slots=True)
class DamperShape:
    """``[vehicle.damper]``: the characteristic shape g_k of each damper, F_k = Bs_k g_k(v_k).

    v is the compression speed (> 0 compression, < 0 rebound). g_k is piecewise linear:
    slope ``compression`` up to the knee ``knee_compression_mps``, ``compression_high``
    beyond it; ``rebound`` down to -``knee_rebound_mps``, ``rebound_high`` beyond. The
    slopes are relative to Bs_k and normalised, (compression + rebound) / 2 = 1, so Bs_k is
    the damper's mean low-speed rate and a relative change theta of Bs_k is a uniform
    scaling of its curve. All slopes 1 is g(v) = v. The knees are the damper's design data
    (its valves' blow-off speeds, at the wheel); the slopes are learned per car with the
    baseline (``docs/method.md#nonlinear-dampers``). In the basis of hinge functions
    phi = (max(v, 0), min(v, 0), max(v - kc, 0), min(v + kr, 0)), g = w . phi with
    w = (compression, rebound, compression_high - compression, rebound_high - rebound).
    """

    knee_compression_mps: tuple[float, float, float, float]
    knee_rebound_mps: tuple[float, float, float, float]
    compression: tuple[float, float, float, float] = (1.0,) * 4
    rebound: tuple[float, float, float, float] = (1.0,) * 4
    compression_high: tuple[float, float, float, float] = (1.0,) * 4
    rebound_high: tuple[float, float, float, float] = (1.0,) * 4

    def validate(self, where: str) -> None:
        for name in ("knee_compression_mps", "knee_rebound_mps"):
            v = getattr(self, name)
            require(all(0.0 < e <= 2.0 for e in v), f"{where}.{name}", f"expected 4 knee speeds in (0, 2] m/s, got {v}")
        for name in SHAPE_SLOPES:
            v = getattr(self, name)
            require(
                all(0.0 < e <= 5.0 for e in v),
                f"{where}.{name}",
                f"expected 4 slopes relative to Bs in (0, 5] (a damper's force grows with its speed), got {v}",
            )
        mean = [0.5 * (c + r) for c, r in zip(self.compression, self.rebound, strict=True)]
        require(
            all(abs(e - 1.0) <= 1e-9 for e in mean),
            f"{where}.rebound",
            f"expected (compression + rebound) / 2 = 1 at every corner (Bs is the mean low-speed rate), got {mean}",
        )

    @property
    def is_linear(self) -> bool:
        """Every slope 1: g(v) = v."""
        return all(e == 1.0 for name in SHAPE_SLOPES for e in getattr(self, name))

    def weights(self) -> tuple[tuple[float, float, float, float], ...]:
        """Per corner, the weights of g over the hinge basis (:meth:`basis`)."""
        return tuple(
            (c, r, ch - c, rh - r)
            for c, r, ch, rh in zip(
                self.compression, self.rebound, self.compression_high, self.rebound_high, strict=True
            )
        )

    def slopes(self, corner: int) -> tuple[float, float, float, float]:
        """(compression, rebound, compression_high, rebound_high) of one corner."""
        return tuple(getattr(self, name)[corner] for name in SHAPE_SLOPES)

    def basis(self, v, corner: int):
        """The hinge functions of one corner, shape (..., 4), for a speed or an array of speeds."""
        v = np.asarray(v, dtype=float)
        kc, kr = self.knee_compression_mps[corner], self.knee_rebound_mps[corner]
        return np.stack(
            [np.maximum(v, 0.0), np.minimum(v, 0.0), np.maximum(v - kc, 0.0), np.minimum(v + kr, 0.0)], axis=-1
        )

    def g(self, v, corner: int):
        """g_k(v): the equivalent speed whose product with Bs_k is the damper force."""
        return self.basis(v, corner) @ np.asarray(self.weights()[corner])


@dataclass(frozen=True, slots=True)
class VehicleNominal:
    """Nominal body and suspension parameters (ISO 8855 body frame, corners FL FR RL RR)."""

    m: float  # sprung (body) mass, kg
    Ixx: float  # roll inertia, kg m^2
    Iyy: float  # pitch inertia, kg m^2
    Izz: float  # yaw inertia, kg m^2
    a: float  # CoM to front axle, m
    b: float  # CoM to rear axle, m
    c: float  # CoM to the left side (corners FL, RL), m
    d: float  # CoM to the right side (corners FR, RR), m
    h: float  # CoM height above ground, m
    R: float  # wheel radius, m
    Ks: tuple[float, float, float, float]  # spring stiffness per corner, N/m
    Bs: tuple[float, float, float, float]  # damper rate per corner, N s/m
    Cx: float = 0.3  # drag coefficient
    rho: float = 1.2  # air density, kg/m^3
    A: float = 2.2  # frontal area, m^2
    g: float = 9.81  # gravity, m/s^2
    # the dampers' characteristic shape (None: linear, F = Bs v, the paper's car)
    damper: DamperShape | None = None

    def validate(self, where: str) -> None:
        if self.damper is not None:
            self.damper.validate(f"{where}.damper")
        for name in ("m", "Ixx", "Iyy", "Izz", "a", "b", "c", "d", "h", "R", "g"):
            require(getattr(self, name) > 0.0, f"{where}.{name}", f"expected > 0, got {getattr(self, name)}")
        require(all(k > 0 for k in self.Ks), f"{where}.Ks", f"expected 4 values > 0, got {self.Ks}")
        require(all(k > 0 for k in self.Bs), f"{where}.Bs", f"expected 4 values > 0, got {self.Bs}")
        require(self.h > self.R, f"{where}.h", f"expected CoM height above the wheel radius {self.R}, got {self.h}")

    @property
    def corner_xy(self) -> tuple[tuple[float, float], ...]:
        """Corner positions (x_i, y_i) in the body frame, FL FR RL RR."""
        return ((self.a, self.c), (self.a, -self.d), (-self.b, self.c), (-self.b, -self.d))


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """1-sigma noise of each consumed channel (DBC signal name -> sigma in SI units)."""

    sigma: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class KalmanConfig:
    """Design of the constant-acceleration derivative filter (owned by ecu_fdi.core.kalman).

    One steady-state gain serves every channel (it depends on q/r only), so every
    residual term passes through the same LTI filter (matched delays,
    ``docs/method.md#every-term-through-the-same-filter``).
    """

    # rate-estimate bandwidth: |D[y]| / |dy/dt| = 1/sqrt(2) here (the design finds q/r for it);
    # the steady-state CA filter peaks at ~1.6 near bandwidth/2 (damping ~0.5), equally on all terms
    bandwidth_hz: float = 8.0
    # after a (re)initialisation a residual stays unusable this long; must cover the
    # filter's settling time (slowest mode decayed to 1e-3: 0.46 s at 8 Hz, 200 Hz)
    settle_s: float = 0.5

    def validate(self, where: str) -> None:
        require(
            0.1 <= self.bandwidth_hz <= 100.0, f"{where}.bandwidth_hz", f"expected 0.1..100 Hz, got {self.bandwidth_hz}"
        )
        require(0.0 < self.settle_s <= 30.0, f"{where}.settle_s", f"expected 0 < settle_s <= 30 s, got {self.settle_s}")


@dataclass(frozen=True, slots=True)
class RxConfig:
    """Receive path: timeouts and the AUTOSAR E2E state machine (owned by ecu_fdi.core.rx).

    The state machine fields are AUTOSAR's E2E_SMConfigType (classic, one window):
    WindowSize, MinOkStateInit, MaxErrorStateInit, MinOkStateValid, MaxErrorStateValid,
    MinOkStateInvalid, MaxErrorStateInvalid. Counts are per message over its last
    ``window_size`` frame statuses; semantics in ``docs/contract.md#the-e2e-state-machine``.
    """

    timeout_cycles: float = 4.0  # timeout after this many DBC cycle times without a valid frame
    first_timeout_s: float = 0.5  # never seen this long after the first tick: timeout (ComFirstTimeout); 0 = off
    window_size: int = 8  # WindowSize: frame statuses the OK/ERROR counts look back over
    min_ok_state_init: int = 3  # MinOkStateInit: OKs in the window for INIT -> VALID
    max_error_state_init: int = 1  # MaxErrorStateInit: more ERRORs than this: INIT -> INVALID
    min_ok_state_valid: int = 1  # MinOkStateValid: fewer OKs than this: VALID -> INVALID
    max_error_state_valid: int = 2  # MaxErrorStateValid: more ERRORs than this: VALID -> INVALID
    min_ok_state_invalid: int = 5  # MinOkStateInvalid: OKs needed for INVALID -> VALID
    max_error_state_invalid: int = 0  # MaxErrorStateInvalid: at most this many ERRORs for INVALID -> VALID
    # gradient plausibility (docs/contract.md#receive-checks): the most a consumed signal may move per
    # second between two accepted frames of its message, by signal-name prefix (SI units per second);
    # a frame beyond it is rejected like an out-of-range one. Empty: no gradient check.
    max_rate: dict[str, float] = field(default_factory=dict)
    rate_band_sigmas: float = 6.0  # plus this many [sensors.sigma] of the difference of two samples (noise)

    def validate(self, where: str) -> None:
        require(
            self.timeout_cycles > 1.0,
            f"{where}.timeout_cycles",
            f"expected > 1 (a shorter timeout fires between two on-time frames), got {self.timeout_cycles}",
        )
        require(self.first_timeout_s >= 0.0, f"{where}.first_timeout_s", f"expected >= 0 s, got {self.first_timeout_s}")
        require(1 <= self.window_size <= 64, f"{where}.window_size", f"expected 1..64, got {self.window_size}")
        for prefix, rate in self.max_rate.items():
            require(rate >= 0.0, f"{where}.max_rate.{prefix}", f"expected a rate >= 0 (0: not checked), got {rate}")
        require(
            self.rate_band_sigmas >= 0.0, f"{where}.rate_band_sigmas", f"expected >= 0, got {self.rate_band_sigmas}"
        )
        for name in (
            "min_ok_state_init",
            "max_error_state_init",
            "min_ok_state_valid",
            "max_error_state_valid",
            "min_ok_state_invalid",
            "max_error_state_invalid",
        ):
            require(getattr(self, name) >= 0, f"{where}.{name}", f"expected >= 0, got {getattr(self, name)}")
        # AUTOSAR E2E_SMConfigType constraints: leaving VALID is the hardest, re-entering it the hardest to earn.
        require(
            self.min_ok_state_valid >= 1, f"{where}.min_ok_state_valid", f"expected >= 1, got {self.min_ok_state_valid}"
        )
        require(
            self.min_ok_state_valid <= self.min_ok_state_init <= self.min_ok_state_invalid,
            f"{where}.min_ok_state_init",
            "expected min_ok_state_valid <= min_ok_state_init <= min_ok_state_invalid, got "
            f"{self.min_ok_state_valid}, {self.min_ok_state_init}, {self.min_ok_state_invalid}",
        )
        require(
            self.max_error_state_valid >= self.max_error_state_init >= self.max_error_state_invalid,
            f"{where}.max_error_state_init",
            "expected max_error_state_valid >= max_error_state_init >= max_error_state_invalid, got "
            f"{self.max_error_state_valid}, {self.max_error_state_init}, {self.max_error_state_invalid}",
        )
        for state in ("init", "valid", "invalid"):
            ok, err = getattr(self, f"min_ok_state_{state}"), getattr(self, f"max_error_state_{state}")
            require(
                ok + err <= self.window_size,
                f"{where}.min_ok_state_{state}",
                f"expected min_ok_state_{state} + max_error_state_{state} <= window_size {self.window_size}, "
                f"got {ok} + {err}",
            )


@dataclass(frozen=True, slots=True)
class EvalConfig:
    """Residual evaluation, isolation and identification (owned by ecu_fdi.core.evaluation).

    Residual order Res1..Res7 (Res1..4 in m/s, Res5..7 in N); component order Ks1..Ks4,
    Bs1..Bs4. ``sigma`` and ``corr_ticks`` describe the healthy residual noise; fit them
    from nominal runs with ``tools/fit_noise.py`` (``docs/calibration.md#noise-fit``).
    """

    # sliding windows of the residual tests (multi-window GLR: short = fast when the noise
    # is low, long = sensitive when it is high); a row alarms when any window's test fails
    windows_s: tuple[float, ...] = (0.2, 0.5, 1.0)
    # the tests use every tick's sample; their verdicts are refreshed every decision_s (block processing,
    # windows are rounded to whole blocks): 50 ms costs a fifth of per-tick decisions and ~0.03 s of latency
    decision_s: float = 0.05
    # false-alarm probability per tick and residual, split over the windows (Bonferroni)
    alpha: float = 1e-5
    # minimum relevant relative change per component (covers the nominal parameter tolerance)
    theta_min: tuple[float, float, float, float, float, float, float, float] = (0.02,) * 8
    # scales both limits of an alarm, the GLR critical value (T / crit > factor) and the relevance
    # (|theta_hat| / theta_min > factor): 1 is the design; campaigns sweep it for ROC curves
    threshold_factor: float = 1.0
    # an alarm is held while the statistic and the estimate stay above this fraction of their limits...
    release_ratio: float = 0.8
    # ...unless the short window no longer fires and favours "no change" over the identified change
    # by this log-likelihood ratio (the fault has gone; the long windows only hold old evidence)
    release_llr: float = 4.0
    # healthy residual noise floor (1 sigma per sample, residual units); the online estimate only raises it
    sigma: tuple[float, float, float, float, float, float, float] = (1e-4, 1e-4, 1e-4, 1e-4, 3.0, 3.0, 3.0)
    # noise colour: variance inflation of a regressor-weighted sum (1 = white; fit_noise measures it)
    corr_ticks: tuple[float, float, float, float, float, float, float] = (11.0,) * 4 + (8.0,) * 3
    # relative uncertainty of each residual's dominant nominal term (adds (k * scale)^2 to the variance)
    model_uncertainty: tuple[float, float, float, float, float, float, float] = (0.0,) * 7
    # a component's regressor counts in a window only if its corner's compression speed has this RMS, m/s
    min_speed_rms: float = 0.02
    # two regressors of a row with a squared correlation above this: the less excited one is dropped
    max_collinearity: float = 0.95
    # a window is complete when at least this fraction of its ticks had a usable residual
    min_fill: float = 0.9
    # online robust estimate of the noise level while healthy (raises sigma, never lowers it)
    sigma_online: bool = True
    sigma_tau_s: float = 2.0  # its memory
    sigma_warmup_s: float = 0.5  # tests stay not completed until it has seen this much usable data
    huber_k: float = 3.0  # squared normalised errors are clipped at huber_k^2 times the current level
    band_z: float = 3.0  # displayed threshold: z of the noise band and of the estimate's uncertainty
    # identification: least squares since the test started failing, growing, then capped
    id_window_max_s: float = 2.0
    id_min_s: float = 0.02  # isolation waits for this much identification data
    id_settle_s: float = (
        0.15  # this long after the alarm, the identification restarts if the latest data disagree; 0 = never
    )
    id_misfit: float = 4.0  # ...or if its fit error exceeds the noise model's this many times (an onset transient)
    id_hold_s: float = 1.0  # the estimate is kept (frozen) this long after the alarm falls, across alarm gaps
    id_prior: float = 0.3  # prior 1-sigma of a relative change (regularises unexcited dampers)
    id_z: float = 3.0  # a joint damper estimate is significant above id_z sigma and theta_min
    id_consistency_alpha: float = 1e-3  # latest data inconsistent with the estimate at this level are not fed to it
    id_stale_llr: float = (
        2.0  # ...nor, without a firing short window, data favouring "no change" by this log-likelihood
    )
    id_reanchor_s: float = 0.8  # inconsistent this long while the fault still shows: the estimate restarts
    # isolating one damper waits while another resolvable damper has |theta| + exclude_z sigma >= theta_min
    # (0: its estimate is not below the tolerance; -0.5: it is half a sigma beyond it; -1: a sigma beyond)
    exclude_z: float = -0.5
    exclude_sigma_ratio: float = 2.0  # ...and only an estimate with sigma <= this times theta_min can show it unchanged
    # a damper counts (can block) if its identification reaches sigma <= this times theta_min within id_window_max_s
    resolve_ratio: float = 0.75
    isolation_timeout_s: float = 1.0  # a conflicting signature becomes "not isolable" after this long
    # a damper may be isolated from part of its column when the joint estimate names it alone
    isolate_partial: bool = True

    def validate(self, where: str) -> None:
        require(
            len(self.windows_s) >= 1 and all(0.0 < w <= 30.0 for w in self.windows_s),
            f"{where}.windows_s",
            f"expected 1 or more windows of 0..30 s, got {self.windows_s}",
        )
        require(
            list(self.windows_s) == sorted(set(self.windows_s)),
            f"{where}.windows_s",
            f"expected strictly increasing windows, got {self.windows_s}",
        )
        require(
            0.0 < self.decision_s <= min(self.windows_s),
            f"{where}.decision_s",
            f"expected 0 < decision_s <= the shortest window {min(self.windows_s)} s, got {self.decision_s}",
        )
        require(0.0 < self.alpha < 0.5, f"{where}.alpha", f"expected 0 < alpha < 0.5, got {self.alpha}")
        require(
            all(0.0 <= t < 1.0 for t in self.theta_min), f"{where}.theta_min", f"expected 0..1, got {self.theta_min}"
        )
        require(
            0.0 < self.release_ratio <= 1.0, f"{where}.release_ratio", f"expected 0 < r <= 1, got {self.release_ratio}"
        )
        require(
            0.1 <= self.threshold_factor <= 10.0,
            f"{where}.threshold_factor",
            f"expected 0.1..10, got {self.threshold_factor}",
        )
        require(all(s > 0.0 for s in self.sigma), f"{where}.sigma", f"expected 7 values > 0, got {self.sigma}")
        require(
            all(g >= 1.0 for g in self.corr_ticks),
            f"{where}.corr_ticks",
            f"expected 7 values >= 1, got {self.corr_ticks}",
        )
        require(
            all(k >= 0.0 for k in self.model_uncertainty),
            f"{where}.model_uncertainty",
            f"expected 7 values >= 0, got {self.model_uncertainty}",
        )
        require(self.min_speed_rms > 0.0, f"{where}.min_speed_rms", f"expected > 0 m/s, got {self.min_speed_rms}")
        require(
            0.0 < self.max_collinearity < 1.0,
            f"{where}.max_collinearity",
            f"expected 0..1, got {self.max_collinearity}",
        )
        require(0.0 < self.min_fill <= 1.0, f"{where}.min_fill", f"expected 0 < f <= 1, got {self.min_fill}")
        require(
            -self.id_z < self.exclude_z <= self.id_z,
            f"{where}.exclude_z",
            f"expected -id_z < exclude_z <= id_z ({self.id_z}), got {self.exclude_z}",
        )
        require(self.resolve_ratio > 0.0, f"{where}.resolve_ratio", f"expected > 0, got {self.resolve_ratio}")
        require(
            self.exclude_sigma_ratio > 0.0,
            f"{where}.exclude_sigma_ratio",
            f"expected > 0, got {self.exclude_sigma_ratio}",
        )
        require(
            0.0 < self.id_consistency_alpha < 0.5,
            f"{where}.id_consistency_alpha",
            f"expected 0 < alpha < 0.5, got {self.id_consistency_alpha}",
        )
        for name in (
            "sigma_tau_s",
            "huber_k",
            "band_z",
            "id_window_max_s",
            "id_min_s",
            "id_prior",
            "id_z",
            "id_reanchor_s",
            "id_stale_llr",
            "release_llr",
            "id_misfit",
        ):
            require(getattr(self, name) > 0.0, f"{where}.{name}", f"expected > 0, got {getattr(self, name)}")
        for name in ("sigma_warmup_s", "id_hold_s", "isolation_timeout_s", "id_settle_s"):
            require(getattr(self, name) >= 0.0, f"{where}.{name}", f"expected >= 0 s, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class DemConfig:
    """Dem-style debouncing and DTC status handling (owned by ecu_fdi.core.dem).

    Debounce times are converted to tick counts once (``int(T / dt)``, at least 1): a test
    is qualified failed after ``*_fail_s`` of consecutive failed reports and qualified
    passed after ``*_pass_s`` of passed ones (from 0 with jump-down).
    """

    suspension_fail_s: float = 0.02  # component and not-isolable DTCs (the evaluation already decides per 50 ms block)
    suspension_pass_s: float = 0.5  # bridges a brief gap in the alarm (the onset transient of an abrupt spring change)
    comm_fail_s: float = 0.02  # lost communication: the receive path already waited for its timeout
    comm_pass_s: float = 0.1
    ecu_fail_s: float = 0.0  # overrun: a single overrun tick qualifies
    ecu_pass_s: float = 1.0
    jump_down: bool = True  # a passed report on a positive counter restarts it from 0 (fast healing)
    jump_up: bool = True  # a failed report on a negative counter restarts it from 0 (fast confirmation)
    confirm_cycles: int = 1  # operation cycles with a failure before confirmedDTC
    # ...when only the sequential tests (evidence over minutes) fail a component: pending in the
    # cycle it first fails, confirmed in the next cycle it fails again
    sequential_confirm_cycles: int = 2
    aging_cycles: int = 40  # passed operation cycles before a confirmed DTC ages out
    healing_cycles: int = 3  # passed operation cycles before the warning indicator goes off
    comm_startup_s: float = 0.5  # comm tests start when a node was once OK or after this long (a node never heard of)

    def validate(self, where: str) -> None:
        for name in (
            "suspension_fail_s",
            "suspension_pass_s",
            "comm_fail_s",
            "comm_pass_s",
            "ecu_fail_s",
            "ecu_pass_s",
            "comm_startup_s",
        ):
            require(
                0.0 <= getattr(self, name) <= 600.0, f"{where}.{name}", f"expected 0..600 s, got {getattr(self, name)}"
            )
        for name in ("confirm_cycles", "sequential_confirm_cycles", "aging_cycles", "healing_cycles"):
            require(1 <= getattr(self, name) <= 255, f"{where}.{name}", f"expected 1..255, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class SequentialConfig:
    """The sequential tests: evidence over minutes, beside the windows (owned by ecu_fdi.core.sequential).

    Per component a bank of CUSUMs on the whitened block log-likelihood ratios of a change
    ``theta`` in ``+-theta_min * grid``; a component is decided when one of its hypotheses
    crosses the detection threshold ``ln(n_hyp * ARL0)`` (``arl0_h`` in decision blocks) and
    beats every other component's hypotheses by the isolation threshold. A component's test is
    completed once the drive has given the information to decide a change of ``theta_min``.
    ``docs/method.md#sequential-tests``.
    """

    enabled: bool = True
    # the smallest change each component's sequential test is built for (Ks1..Ks4, Bs1..Bs4, relative)
    theta_min: tuple[float, float, float, float, float, float, float, float] = (0.05,) * 4 + (0.08,) * 4
    grid: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)  # the hypotheses: theta_min times these, both signs
    explain_grid: tuple[float, ...] = (0.25, 0.5, 0.75, 1.5, 3.0, 6.0)  # competitors only (never decide)
    arl0_h: float = 1000.0  # designed mean time between false decisions of the whole bank, hours
    isolation_llr: float = 9.2  # log-likelihood margin over every other component (ln 1e4)
    uncertainty_z: float = 1.5  # the bias of a learned part the tests allow for: this many of its 1-sigma
    release_ratio: float = 0.5  # a decided component stays failed while its CUSUM is above this share of the threshold
    horizon_s: float = 600.0  # how far back the estimate of a decided change may reach (its change point)
    hold_s: float = 1.0  # a released component gathers evidence again after this long (the end's transient)
    persist_s: float = 0.5  # a decision must hold this long (an onset transient can favour a wrong part briefly)
    id_prior: float = 0.3  # prior 1-sigma of the estimate (as the identification's)

    def validate(self, where: str) -> None:
        require(
            len(self.theta_min) == 8 and all(0.0 < t < 0.5 for t in self.theta_min),
            f"{where}.theta_min",
            f"expected 8 relative changes in 0..0.5, got {self.theta_min}",
        )
        require(
            1 <= len(self.grid) <= 8 and all(g >= 1.0 for g in self.grid) and list(self.grid) == sorted(set(self.grid)),
            f"{where}.grid",
            f"expected 1..8 increasing factors >= 1, got {self.grid}",
        )
        require(
            len(self.explain_grid) <= 16 and all(0.0 < g <= 16.0 for g in self.explain_grid),
            f"{where}.explain_grid",
            f"expected up to 16 factors in 0..16, got {self.explain_grid}",
        )
        require(0.01 <= self.arl0_h <= 1e7, f"{where}.arl0_h", f"expected 0.01..1e7 hours, got {self.arl0_h}")
        for name, lo, hi in (("isolation_llr", 0.0, 100.0), ("uncertainty_z", 0.0, 10.0)):
            v = getattr(self, name)
            require(lo <= v <= hi, f"{where}.{name}", f"expected {lo:g}..{hi:g}, got {v}")
        r = self.release_ratio
        require(0.0 < r <= 1.0, f"{where}.release_ratio", f"expected 0 < r <= 1, got {r}")
        for name in ("hold_s", "persist_s"):
            v = getattr(self, name)
            require(0.0 <= v <= 60.0, f"{where}.{name}", f"expected 0..60 s, got {v}")
        require(10.0 <= self.horizon_s <= 3600.0, f"{where}.horizon_s", f"expected 10..3600 s, got {self.horizon_s}")
        require(0.0 < self.id_prior <= 10.0, f"{where}.id_prior", f"expected 0 < prior <= 10, got {self.id_prior}")


@dataclass(frozen=True, slots=True)
class UncertaintyConfig:
    """Relative 1-sigma uncertainty of the vehicle's parameters (owned by ecu_fdi.core.evaluation).

    What a learned baseline still does not know (``BaselineLearner``'s ``uncertainty()``), 0 =
    exactly known. The evaluation widens each test by the bias ``z`` sigma of every parameter
    can cause (``docs/method.md#parameter-uncertainty-in-the-tests``). m, Ixx, Iyy are the
    empty car's; a trip's load estimate adds its own uncertainty to them.
    """

    Ks: tuple[float, float, float, float] = (0.0,) * 4
    Bs: tuple[float, float, float, float] = (0.0,) * 4
    m: float = 0.0
    Ixx: float = 0.0
    Iyy: float = 0.0
    z: float = 3.0  # the bound of a parameter is z times its 1-sigma

    def validate(self, where: str) -> None:
        for name in ("Ks", "Bs"):
            v = getattr(self, name)
            require(all(0.0 <= e < 0.5 for e in v), f"{where}.{name}", f"expected 4 values in 0..0.5, got {v}")
        for name in ("m", "Ixx", "Iyy"):
            v = getattr(self, name)
            require(0.0 <= v < 0.5, f"{where}.{name}", f"expected 0..0.5, got {v}")
        require(0.0 < self.z <= 10.0, f"{where}.z", f"expected 0 < z <= 10, got {self.z}")

    @property
    def components(self) -> tuple[float, ...]:
        """Ks1..Ks4, Bs1..Bs4 relative 1-sigma, in COMPONENTS order."""
        return (*self.Ks, *self.Bs)

    @property
    def body(self) -> tuple[float, float, float]:
        """m, Ixx, Iyy relative 1-sigma."""
        return (self.m, self.Ixx, self.Iyy)


@dataclass(frozen=True, slots=True)
class LoadConfig:
    """The load of each trip (owned by ecu_fdi.core.load; ``docs/calibration.md#load-of-each-trip``).

    Off by default: the residuals then use ``[vehicle]`` as it is (the paper's experiments).
    """

    enabled: bool = False  # estimate the load from each start; damper tests wait for it
    window_s: float = 4.0  # data (standstill or driving) the estimate is made from
    sub_window_s: float = 0.5  # the window is cut into these for the scatter-based 1-sigma
    max_gap_s: float = 0.1  # a sub-window with more invalid data than this is dropped
    payload_height_m: float = 0.6  # assumed height of the payload's CoM above the ground (seat, boot floor)
    payload_height_sigma_m: float = 0.2  # its 1-sigma (a passenger's CoM, luggage stacked)
    payload_radius_m: float = 0.4  # rms spread of a payload about its own CoM (inertia of its own)
    min_payload_kg: float = 10.0  # below this the base vehicle is kept (only the sigmas change)

    def validate(self, where: str) -> None:
        require(0.5 <= self.window_s <= 120.0, f"{where}.window_s", f"expected 0.5..120 s, got {self.window_s}")
        require(
            0.05 <= self.sub_window_s <= self.window_s / 2.0,
            f"{where}.sub_window_s",
            f"expected 0.05 s .. window_s / 2 (at least two sub-windows), got {self.sub_window_s}",
        )
        require(
            0.0 <= self.max_gap_s <= self.sub_window_s,
            f"{where}.max_gap_s",
            f"expected 0..sub_window_s, got {self.max_gap_s}",
        )
        require(
            0.0 <= self.payload_height_m <= 3.0,
            f"{where}.payload_height_m",
            f"expected 0..3 m, got {self.payload_height_m}",
        )
        for name in ("payload_height_sigma_m", "payload_radius_m", "min_payload_kg"):
            require(getattr(self, name) >= 0.0, f"{where}.{name}", f"expected >= 0, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class LearningConfig:
    """The per-car baseline (owned by ecu_fdi.core.learning; ``docs/calibration.md#baseline-learning``).

    Targets are relative 1-sigma; a parameter is identified once its information reaches
    1 / target^2. Plausibility: a learned value further than ``plausible_*`` (relative)
    from the nominal one is beyond the production tolerance (``learning.implausible``).
    """

    target_sigma_Ks: float = 0.0015  # 3 sigma = 0.45 % (the campaign's check: 0.5 %)
    target_sigma_Bs: float = 0.006  # 3 sigma = 1.8 % (2 %)
    target_sigma_body: float = 0.01  # m, Ixx, Iyy
    noise_tau_s: float = 5.0  # memory of the online noise level that weights the samples
    plausible_Ks: float = 0.08  # production tolerance of a spring around the nominal rate
    plausible_Bs: float = 0.15  # of a damper
    plausible_m: float = 0.10  # of the sprung mass (empty car, options)
    plausible_Ixx: float = 0.20
    plausible_Iyy: float = 0.20
    # the least relative 1-sigma a learned damper is written with: the damper estimates come out
    # 0.3..1.5 % low (errors in the regressors: the compression speeds are measured with noise), up
    # to 6 of their own statistical sigmas; the thresholds must not trust them more than that
    sigma_floor_Bs: float = 0.01

    def validate(self, where: str) -> None:
        for name in ("target_sigma_Ks", "target_sigma_Bs", "target_sigma_body", "noise_tau_s"):
            require(getattr(self, name) > 0.0, f"{where}.{name}", f"expected > 0, got {getattr(self, name)}")
        require(
            0.0 <= self.sigma_floor_Bs < 0.5, f"{where}.sigma_floor_Bs", f"expected 0..0.5, got {self.sigma_floor_Bs}"
        )
        for name in ("plausible_Ks", "plausible_Bs", "plausible_m", "plausible_Ixx", "plausible_Iyy"):
            require(0.0 < getattr(self, name) < 1.0, f"{where}.{name}", f"expected 0..1, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class BaselineNominal:
    """The base vehicle's values before learning (what the learned ones were derived from)."""

    Ks: tuple[float, float, float, float]
    Bs: tuple[float, float, float, float]
    m: float
    Ixx: float
    Iyy: float
    damper: DamperShape | None = None  # the damper shape before learning (with a [vehicle.damper] table)

    def validate(self, where: str) -> None:
        if self.damper is not None:
            self.damper.validate(f"{where}.damper")
        require(all(k > 0 for k in self.Ks), f"{where}.Ks", f"expected 4 values > 0, got {self.Ks}")
        require(all(k > 0 for k in self.Bs), f"{where}.Bs", f"expected 4 values > 0, got {self.Bs}")
        for name in ("m", "Ixx", "Iyy"):
            require(getattr(self, name) > 0.0, f"{where}.{name}", f"expected > 0, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class BaselineInfo:
    """``[baseline]``: where a learned calibration comes from (written by the learning, used by the shell)."""

    calibration_id: str
    software_version: str
    nominal: BaselineNominal
    learned_from: tuple[str, ...] = ()

    def validate(self, where: str) -> None:
        require(bool(self.calibration_id.strip()), f"{where}.calibration_id", "expected a non-empty string")
        require(bool(self.software_version.strip()), f"{where}.software_version", "expected a non-empty string")
        require(
            all(bool(s.strip()) for s in self.learned_from),
            f"{where}.learned_from",
            f"expected non-empty strings, got {list(self.learned_from)}",
        )


@dataclass(frozen=True, slots=True)
class Calibration:
    ecu: EcuConfig
    vehicle: VehicleNominal
    sensors: SensorConfig = field(default_factory=SensorConfig)
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    rx: RxConfig = field(default_factory=RxConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    dem: DemConfig = field(default_factory=DemConfig)
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    sequential: SequentialConfig = field(default_factory=SequentialConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    baseline: BaselineInfo | None = None
    name: str = "calibration"


def load_calibration(path: str | Path | None = None) -> Calibration:
    """Load and validate a calibration TOML (default: the shipped one)."""
    path = Path(path) if path is not None else DEFAULT_CALIBRATION
    return load_file(Calibration, path)
