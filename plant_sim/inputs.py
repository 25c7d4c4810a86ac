"""The scenario's inputs as functions of time, evaluated vectorised to fill ``u_table`` blocks.

The plant's input vector (``plant_sim.model.INPUT_NAMES``) holds, by name:

* ``T_1..T_4``: motor torque at wheels FL FR RL RR, N m (piecewise linear in time);
* ``delta``: front road-wheel steering angle, rad (piecewise linear);
* ``zr_1..zr_4``: road height under each wheel, m: the integral from 0 of the scenario's
  vertical road speed, so every road starts at height 0;
* ``ks_change_1..4``, ``bs_change_1..4``: relative change of each spring and damper
  (scenario windows, plus the bench's run-time faults passed in by the caller).

Columns are looked up by name once, so the code follows the model's order, whatever it is.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ecu_fdi.contract.names import COMPONENTS
from plant_sim.scenario import RoadSpec, Scenario, iso8608_waves

TORQUE_INPUTS = ("T_1", "T_2", "T_3", "T_4")
STEER_INPUT = "delta"
ROAD_INPUTS = ("zr_1", "zr_2", "zr_3", "zr_4")
#: fault-change inputs in the order of ecu_fdi.contract.names.COMPONENTS (Ks1..Ks4, Bs1..Bs4)
FAULT_INPUTS = (
    "ks_change_1",
    "ks_change_2",
    "ks_change_3",
    "ks_change_4",
    "bs_change_1",
    "bs_change_2",
    "bs_change_3",
    "bs_change_4",
)


class _Road:
    """One wheel's road: vertical speed and its integral (height from 0), vectorised over time.

    Sums over the waves use ``np.einsum`` rather than ``@``: a matrix-vector product goes
    to multithreaded BLAS, which on a busy 2-core machine was measured 1000x slower.
    """

    __slots__ = ("kind", "amp", "omega", "phase", "delay", "_coef", "_offset", "_grids")

    def __init__(self, spec: RoadSpec, seed: int) -> None:
        self.kind = spec.kind
        self.delay = 0.0
        if spec.kind == "sine":
            self.amp = np.array([spec.amplitude_mps])  # speed amplitude, m/s
            self.omega = np.array([spec.omega_radps])
            self.phase = np.array([spec.phase_rad or 0.0])
        elif spec.kind == "iso8608":
            height_amp, self.omega, self.phase = iso8608_waves(spec, seed)
            # height sum A cos(w t + p) has speed -sum A w sin(w t + p); store as speed amplitude
            self.amp = -height_amp * self.omega
            self.delay = spec.delay_s or 0.0
        else:
            self.amp = self.omega = self.phase = np.zeros(0)
        self._coef = self.amp / self.omega if len(self.omega) else np.zeros(0)  # height amplitudes A/w
        self._offset = float(np.sum(self._coef * np.cos(self.phase)))  # sum A/w cos p: height 0 at the start
        self._grids: dict[tuple[float, int], np.ndarray] = {}

    def speed(self, t: np.ndarray) -> np.ndarray:
        """Vertical road speed, m/s: sum A sin(w t + p) (zero before a delayed road starts)."""
        if self.kind == "zero":
            return np.zeros_like(t)
        tau = np.maximum(t - self.delay, 0.0)
        v = np.einsum("kw,w->k", np.sin(np.multiply.outer(tau, self.omega) + self.phase), self.amp)
        return np.where(t >= self.delay, v, 0.0)

    def height_uniform(self, t0: float, h: float, n: int) -> np.ndarray:
        """``height(t0 + h * arange(n))``, fast for many waves on a uniform grid.

        With z0_i = exp(i (w_i (t0 - delay) + p_i)) and the cached E_ki = exp(i w_i h k),
        cos(w_i t_k + p_i) = Re(E_ki z0_i), so the sum over waves is one complex
        matrix-vector product instead of n x n_waves cosines.
        """
        if self.kind == "zero":
            return np.zeros(n)
        if len(self.omega) < 8 or t0 < self.delay:
            return self.height(t0 + h * np.arange(n))
        grid = self._grids.get((h, n))
        if grid is None:
            if len(self._grids) >= 8:
                self._grids.clear()
            grid = np.exp(1j * np.multiply.outer(h * np.arange(n), self.omega))
            self._grids[(h, n)] = grid
        z0 = np.exp(1j * (self.omega * (t0 - self.delay) + self.phase))
        return self._offset - np.einsum("kw,w->k", grid, self._coef * z0).real

    def height(self, t: np.ndarray) -> np.ndarray:
        """Road height, m: integral of the speed from 0, sum A/w (cos p - cos(w t + p))."""
        if self.kind == "zero":
            return np.zeros_like(t)
        tau = np.maximum(t - self.delay, 0.0)
        cos = np.cos(np.multiply.outer(tau, self.omega) + self.phase)
        h = self._offset - np.einsum("kw,w->k", cos, self._coef)
        return np.where(t > self.delay, h, 0.0) if self.delay > 0.0 else h


class InputSchedule:
    """Evaluates a scenario's inputs at arbitrary times: ``evaluate(t) -> (len(t), n_u)``.

    ``bench`` (8 relative changes, Ks1..Bs4) is the run-time fault of the bench frame; it
    adds to the scenario's windows (precedence: sum of both).
    """

    def __init__(self, scenario: Scenario, input_names: Sequence[str]) -> None:
        names = list(input_names)
        missing = [n for n in (*TORQUE_INPUTS, STEER_INPUT, *ROAD_INPUTS, *FAULT_INPUTS) if n not in names]
        if missing:
            raise ValueError(f"plant model inputs: expected {missing} among INPUT_NAMES, got {names}")
        self.n_u = len(names)
        self.col_torque = np.array([names.index(n) for n in TORQUE_INPUTS])
        self.col_steer = names.index(STEER_INPUT)
        self.col_road = np.array([names.index(n) for n in ROAD_INPUTS])
        self.col_fault = np.array([names.index(n) for n in FAULT_INPUTS])

        torque = scenario.inputs.torque_profile
        self.torque_t = np.asarray(torque.t_s, dtype=float)
        self.torque_nm = np.asarray(torque.nm, dtype=float).reshape(-1, 4)
        steer = scenario.inputs.steering_profile
        self.steer_t = np.asarray(steer.t_s, dtype=float)
        self.steer_rad = np.asarray(steer.delta_rad, dtype=float)
        self.roads = [_Road(spec, scenario.seed + i) for i, spec in enumerate(scenario.inputs.road)]
        windows = scenario.fault_windows()
        self.fault_comp = np.array([w[0] for w in windows], dtype=np.int64)
        self.fault_change = np.array([w[1] for w in windows], dtype=float)
        self.fault_start = np.array([w[2] for w in windows], dtype=float)
        self.fault_end = np.array([w[3] for w in windows], dtype=float)

    def torque(self, t: np.ndarray) -> np.ndarray:
        """Motor torque (len(t), 4), N m: piecewise-linear interpolation, held at the ends."""
        if len(self.torque_t) == 1:
            return np.broadcast_to(self.torque_nm[0], (len(t), 4)).copy()
        return np.stack([np.interp(t, self.torque_t, self.torque_nm[:, k]) for k in range(4)], axis=1)

    def steering(self, t: np.ndarray) -> np.ndarray:
        """Steering angle (len(t),), rad: piecewise linear, held at the ends."""
        return np.interp(t, self.steer_t, self.steer_rad)

    def road_height(self, t: np.ndarray) -> np.ndarray:
        """Road height under each wheel (len(t), 4), m."""
        return np.stack([road.height(t) for road in self.roads], axis=1)

    def road_speed(self, t: np.ndarray) -> np.ndarray:
        """Vertical road speed under each wheel (len(t), 4), m/s."""
        return np.stack([road.speed(t) for road in self.roads], axis=1)

    def scenario_faults(self, t: np.ndarray) -> np.ndarray:
        """Relative change per component (len(t), 8) from the scenario windows [start, end)."""
        out = np.zeros((len(t), len(COMPONENTS)))
        for comp, change, start, end in zip(self.fault_comp, self.fault_change, self.fault_start, self.fault_end):
            out[:, comp] += np.where((t >= start) & (t < end), change, 0.0)
        return out

    def evaluate(
        self, t: np.ndarray, bench: np.ndarray | None = None, uniform: tuple[float, float] | None = None
    ) -> np.ndarray:
        """The plant input vector at each time of ``t``: array (len(t), n_u).

        ``uniform = (t0, h)`` tells that ``t`` is the grid ``t0 + h k`` (as the RK4 tables
        are), which lets random roads use their fast grid evaluation.
        """
        t = np.asarray(t, dtype=float)
        u = np.zeros((len(t), self.n_u))
        u[:, self.col_torque] = self.torque(t)
        u[:, self.col_steer] = self.steering(t)
        if uniform is None:
            u[:, self.col_road] = self.road_height(t)
        else:
            for col, road in zip(self.col_road, self.roads, strict=True):
                u[:, col] = road.height_uniform(uniform[0], uniform[1], len(t))
        faults = self.scenario_faults(t)
        if bench is not None:
            faults += bench  # run-time bench faults add to the scenario's (documented precedence)
        u[:, self.col_fault] = faults
        return u

    def fault_changes(self, u: np.ndarray) -> np.ndarray:
        """The 8 relative changes (Ks1..Bs4) held in input rows ``u``."""
        return u[..., self.col_fault]


def half_step_times(step0: int, dt: float, n_steps: int) -> np.ndarray:
    """The ``2 n + 1`` times of an RK4 ``u_table`` starting at step ``step0``.

    t = step0 dt, step0 dt + dt/2, ..., (step0 + n) dt, computed from integer half-step
    counts so that times stay exact multiples of the step (no accumulated rounding).
    """
    return (2 * step0 + np.arange(2 * n_steps + 1)) * (0.5 * dt)
