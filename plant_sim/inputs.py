"""The scenario's inputs as functions of time, evaluated vectorised to fill ``u_table`` blocks.

The plant's input vector (``plant_sim.model.INPUT_NAMES``) holds, by name:

* ``T_1..T_4``: motor torque at wheels FL FR RL RR, N m (piecewise linear in time);
* ``delta``: front road-wheel steering angle, rad (piecewise linear);
* ``zr_1..zr_4``: road height under each wheel, m. A time road (``sine``, ``zero``) is the
  integral from 0 of the scenario's vertical road speed, so it starts at height 0. A
  distance road (``iso8608``) is a track over travelled distance: its column stays 0 in
  the RK4 table and the compiled step reads the track at the state's ``s_path``
  (:class:`RoadTracks`, ``plant_sim.model.integrate_road``); :meth:`RoadTracks.heights`
  gives the same heights for the output rows;
* ``ks_change_1..4``, ``bs_change_1..4``: relative change of each spring and damper
  (scenario windows, plus the bench's run-time faults passed in by the caller);
* ``driver``, ``v_target``, ``a_target``, ``drive_front``: the driver model's switch, target
  speed (piecewise linear), its slope and the front axle's share of the drive torque.

Columns are looked up by name once, so the code follows the model's order, whatever it is.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ecu_fdi.contract.names import COMPONENTS
from plant_sim import model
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
DRIVER_INPUTS = ("driver", "v_target", "a_target", "drive_front")
#: the driver's target acceleration ramps over this long at a corner of the speed profile, s
DRIVER_RAMP_S = 0.4
#: node spacing of the distance-road tracks, m: cubic Hermite with exact slopes on 1 cm is
#: within 3e-9 m of the exact wave sum on a class C track (4.5e-8 m on 2 cm)
TRACK_STEP_M = 0.01


class _Road:
    """One wheel's time road: vertical speed and its integral (height from 0), vectorised over time."""

    __slots__ = ("kind", "amp", "omega", "phase", "_coef", "_offset")

    def __init__(self, spec: RoadSpec) -> None:
        self.kind = spec.kind
        if spec.kind == "sine":
            self.amp = np.array([spec.amplitude_mps])  # speed amplitude, m/s
            self.omega = np.array([spec.omega_radps])
            self.phase = np.array([spec.phase_rad or 0.0])
        else:
            self.kind = "zero"  # a distance road has no time function: its column is filled from s_path
            self.amp = self.omega = self.phase = np.zeros(0)
        self._coef = self.amp / self.omega if len(self.omega) else np.zeros(0)  # height amplitudes A/w
        self._offset = float(np.sum(self._coef * np.cos(self.phase)))  # sum A/w cos p: height 0 at the start

    def speed(self, t: np.ndarray) -> np.ndarray:
        """Vertical road speed, m/s: sum A sin(w t + p)."""
        if self.kind == "zero":
            return np.zeros_like(t)
        return np.einsum("kw,w->k", np.sin(np.multiply.outer(t, self.omega) + self.phase), self.amp)

    def height_uniform(self, t0: float, h: float, n: int) -> np.ndarray:
        """``height(t0 + h * arange(n))``: the grid the RK4 tables use."""
        if self.kind == "zero":
            return np.zeros(n)
        return self.height(t0 + h * np.arange(n))

    def height(self, t: np.ndarray) -> np.ndarray:
        """Road height, m: integral of the speed from 0, sum A/w (cos p - cos(w t + p))."""
        if self.kind == "zero":
            return np.zeros_like(t)
        return self._offset - np.einsum("kw,w->k", np.cos(np.multiply.outer(t, self.omega) + self.phase), self._coef)


class Track:
    """An ISO 8608 track over travelled distance x: z(x) = sum a cos(k x + p) - sum a cos p, flat before x = 0.

    Sums over the waves use ``np.einsum`` rather than ``@``: a matrix-vector product goes
    to multithreaded BLAS, which on a busy 2-core machine was measured 1000x slower.
    """

    __slots__ = ("key", "amp", "k", "phase", "c0")

    def __init__(self, spec: RoadSpec, seed: int) -> None:
        self.amp, self.k, self.phase = iso8608_waves(spec, seed)
        self.c0 = float(np.sum(self.amp * np.cos(self.phase)))
        self.key = (spec.road_class, spec.seed if spec.seed is not None else seed, spec.n_waves or 200)

    def height(self, x: np.ndarray) -> np.ndarray:
        """Exact height at distances ``x``, m."""
        x = np.asarray(x, dtype=float)
        z = np.einsum("kw,w->k", np.cos(np.multiply.outer(x, self.k) + self.phase), self.amp) - self.c0
        return np.where(x > 0.0, z, 0.0)

    def slope(self, x: np.ndarray) -> np.ndarray:
        """Exact slope dz/dx at distances ``x``."""
        x = np.asarray(x, dtype=float)
        dz = -np.einsum("kw,w->k", np.sin(np.multiply.outer(x, self.k) + self.phase), self.amp * self.k)
        return np.where(x > 0.0, dz, 0.0)


class RoadTracks:
    """The distance roads of a scenario in the form the compiled step reads them.

    ``wheel_track[i]``: the track of wheel i (-1: a time road, read from ``u_table``);
    ``wheel_offset[i]``: how far behind the car's travelled distance the wheel is (0 front,
    the wheelbase a + b rear). Each track is precomputed on the global node grid
    x_j = j TRACK_STEP_M (heights and exact slopes, blocks of ``model.TRACK_BLOCK`` nodes,
    each computed once and cached) over the window a chunk can reach (:meth:`cover`); the
    step interpolates with cubic Hermite and falls back to the exact sum outside it.
    """

    def __init__(self, tracks: Sequence[Track], wheel_track: Sequence[int], wheel_offset: Sequence[float]) -> None:
        self.tracks = list(tracks)
        n_tr = max(len(self.tracks), 1)
        n_w = max((len(t.k) for t in self.tracks), default=1)
        self.wheel_track = np.asarray(wheel_track, dtype=np.int64)
        self.wheel_offset = np.asarray(wheel_offset, dtype=np.float64)
        self.h = TRACK_STEP_M
        self.wk = np.zeros((n_tr, n_w))
        self.wa = np.zeros((n_tr, n_w))
        self.wp = np.zeros((n_tr, n_w))
        self.c0 = np.zeros(n_tr)
        for i, t in enumerate(self.tracks):
            n = len(t.k)
            self.wk[i, :n], self.wa[i, :n], self.wp[i, :n], self.c0[i] = t.k, t.amp, t.phase, t.c0
        self.j_lo = np.zeros(n_tr, dtype=np.int64)
        self.gz = np.zeros((n_tr, 2))
        self.gdz = np.zeros((n_tr, 2))
        self._blocks: list[dict[int, tuple[np.ndarray, np.ndarray]]] = [{} for _ in range(n_tr)]
        self._window = (0, 0)  # blocks [b_lo, b_hi) in gz

    @property
    def active(self) -> bool:
        return bool(np.any(self.wheel_track >= 0))

    def _block(self, tr: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        cache = self._blocks[tr]
        got = cache.get(b)
        if got is None:
            n = len(self.tracks[tr].k)
            z = np.empty(model.TRACK_BLOCK)
            dz = np.empty(model.TRACK_BLOCK)
            model.track_block(self.wk[tr, :n].copy(), self.wa[tr, :n].copy(), self.wp[tr, :n].copy(), self.c0[tr],
                              b, self.h, z, dz)  # fmt: skip
            got = cache[b] = (z, dz)
        return got

    def cover(self, x_lo: float, x_hi: float) -> None:
        """Make the node window hold every wheel's distance in [x_lo - max offset, x_hi]."""
        if not self.active:
            return
        lo = x_lo - float(self.wheel_offset.max())
        nb = model.TRACK_BLOCK
        b_lo = int(np.floor(lo / self.h)) // nb - 1
        b_hi = int(np.ceil(x_hi / self.h)) // nb + 2
        if (b_lo, b_hi) == self._window:
            return
        for tr in range(len(self.tracks)):
            cache = self._blocks[tr]
            for b in [b for b in cache if b < b_lo - 4]:  # forget the road far behind the rear wheels
                del cache[b]
        n_tr = len(self.tracks)
        gz = np.empty((n_tr, (b_hi - b_lo) * nb))
        gdz = np.empty_like(gz)
        for tr in range(n_tr):
            for b in range(b_lo, b_hi):
                z, dz = self._block(tr, b)
                gz[tr, (b - b_lo) * nb : (b - b_lo + 1) * nb] = z
                gdz[tr, (b - b_lo) * nb : (b - b_lo + 1) * nb] = dz
        self.gz, self.gdz = gz, gdz
        self.j_lo = np.full(n_tr, b_lo * nb, dtype=np.int64)
        self._window = (b_lo, b_hi)

    def args(self) -> tuple:
        """The road arguments of ``model.integrate_road`` / ``model.track_eval`` after the state's inputs."""
        return (self.wheel_track, self.wheel_offset, self.j_lo, self.h, self.gz, self.gdz, self.wk, self.wa,
                self.wp, self.c0)  # fmt: skip

    def heights(self, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road height (N, 4) and slope dz/dx (N, 4) under each wheel at travelled distances ``path``.

        The same interpolation as the compiled step (0 for time-road wheels)."""
        path = np.ascontiguousarray(path, dtype=np.float64)
        return model.track_eval(path, *self.args())


class InputSchedule:
    """Evaluates a scenario's inputs at arbitrary times: ``evaluate(t) -> (len(t), n_u)``.

    ``bench`` (8 relative changes, Ks1..Bs4) is the run-time fault of the bench frame; it
    adds to the scenario's windows (precedence: sum of both). ``wheelbase``: a + b of the
    plant's vehicle, the distance of the rear wheels behind the front ones on a distance
    road (default: the scenario's vehicle). The distance roads are in :attr:`tracks`
    (:class:`RoadTracks`); their ``zr`` columns are 0 here.
    """

    def __init__(self, scenario: Scenario, input_names: Sequence[str], wheelbase: float | None = None) -> None:
        names = list(input_names)
        needed = (*TORQUE_INPUTS, STEER_INPUT, *ROAD_INPUTS, *FAULT_INPUTS, *DRIVER_INPUTS)
        missing = [n for n in needed if n not in names]
        if missing:
            raise ValueError(f"plant model inputs: expected {missing} among INPUT_NAMES, got {names}")
        self.n_u = len(names)
        self.col_torque = np.array([names.index(n) for n in TORQUE_INPUTS])
        self.col_steer = names.index(STEER_INPUT)
        self.col_road = np.array([names.index(n) for n in ROAD_INPUTS])
        self.col_fault = np.array([names.index(n) for n in FAULT_INPUTS])
        self.col_driver = np.array([names.index(n) for n in DRIVER_INPUTS])

        torque = scenario.inputs.torque_profile
        self.torque_t = np.asarray(torque.t_s, dtype=float)
        self.torque_nm = np.asarray(torque.nm, dtype=float).reshape(-1, 4)
        steer = scenario.inputs.steering_profile
        self.steer_t = np.asarray(steer.t_s, dtype=float)
        self.steer_rad = np.asarray(steer.delta_rad, dtype=float)
        speed = scenario.inputs.speed_profile
        self.speed_profile = speed
        if speed is not None:
            self.speed_t = np.asarray(speed.t_s, dtype=float)
            self.speed_v = np.asarray(speed.mps, dtype=float)
        self.roads = [_Road(spec) for spec in scenario.inputs.road]
        # distance roads: one track per distinct (class, seed, n_waves); the default seed is the
        # scenario's on the left wheels (FL, RL) and + 1 on the right ones, so rear follows front
        if any(spec.kind == "iso8608" for spec in scenario.inputs.road) and wheelbase is None:
            wheelbase = scenario.loaded_vehicle().wheelbase
        tracks: dict[tuple, int] = {}
        track_list: list[Track] = []
        wheel_track = [-1, -1, -1, -1]
        for i, spec in enumerate(scenario.inputs.road):
            if spec.kind != "iso8608":
                continue
            track = Track(spec, scenario.seed + (i % 2))
            if track.key not in tracks:
                tracks[track.key] = len(track_list)
                track_list.append(track)
            wheel_track[i] = tracks[track.key]
        offsets = [0.0, 0.0, wheelbase or 0.0, wheelbase or 0.0]
        self.tracks = RoadTracks(track_list, wheel_track, offsets)
        windows = scenario.fault_windows()
        self.fault_comp = np.array([w[0] for w in windows], dtype=np.int64)
        self.fault_change = np.array([w[1] for w in windows], dtype=float)
        self.fault_start = np.array([w[2] for w in windows], dtype=float)
        self.fault_end = np.array([w[3] for w in windows], dtype=float)
        self._windows = list(
            zip(
                self.fault_comp.tolist(),
                self.fault_change.tolist(),
                self.fault_start.tolist(),
                self.fault_end.tolist(),
                strict=True,
            )
        )

    def torque(self, t: np.ndarray) -> np.ndarray:
        """Motor torque (len(t), 4), N m: piecewise-linear interpolation, held at the ends."""
        if len(self.torque_t) == 1:
            return np.broadcast_to(self.torque_nm[0], (len(t), 4)).copy()
        return np.stack([np.interp(t, self.torque_t, self.torque_nm[:, k]) for k in range(4)], axis=1)

    def steering(self, t: np.ndarray) -> np.ndarray:
        """Steering angle (len(t),), rad: piecewise linear, held at the ends."""
        return np.interp(t, self.steer_t, self.steer_rad)

    def driver(self, t: np.ndarray) -> np.ndarray:
        """Driver-model inputs (len(t), 4): switch, target speed (piecewise linear, held), its slope, front share."""
        out = np.zeros((len(t), 4))
        if self.speed_profile is None:
            return out
        out[:, 0] = 1.0
        out[:, 1] = np.interp(t, self.speed_t, self.speed_v)
        # the profile's slope averaged over DRIVER_RAMP_S around t: at a breakpoint the target
        # acceleration ramps over DRIVER_RAMP_S instead of stepping (a driver's pedal, a brake's
        # pressure build-up), so the wheel torques rise at a few kN m/s, not in one step; the
        # receive path's gradient check on MotorTorque_* ([rx.max_rate], 50 kN m/s) is physical
        half = 0.5 * DRIVER_RAMP_S
        out[:, 2] = (
            np.interp(t + half, self.speed_t, self.speed_v) - np.interp(t - half, self.speed_t, self.speed_v)
        ) / (2.0 * half)
        out[:, 3] = self.speed_profile.drive_front
        return out

    def road_height(self, t: np.ndarray) -> np.ndarray:
        """Road height under each wheel (len(t), 4), m (0 for distance roads, see :attr:`tracks`)."""
        return np.stack([road.height(t) for road in self.roads], axis=1)

    def road_speed(self, t: np.ndarray) -> np.ndarray:
        """Vertical road speed under each wheel (len(t), 4), m/s (0 for distance roads)."""
        return np.stack([road.speed(t) for road in self.roads], axis=1)

    def scenario_faults(self, t: np.ndarray) -> np.ndarray:
        """Relative change per component (len(t), 8) from the scenario windows [start, end)."""
        out = np.zeros((len(t), len(COMPONENTS)))
        if not len(t) or not self._windows:
            return out
        t_lo, t_hi = float(t.min()), float(t.max())
        for comp, change, start, end in self._windows:
            if t_hi < start or t_lo >= end:
                continue  # no time of t in the window: it would add 0.0 everywhere
            out[:, comp] += np.where((t >= start) & (t < end), change, 0.0)
        return out

    def evaluate(
        self, t: np.ndarray, bench: np.ndarray | None = None, uniform: tuple[float, float] | None = None
    ) -> np.ndarray:
        """The plant input vector at each time of ``t``: array (len(t), n_u).

        ``uniform = (t0, h)`` tells that ``t`` is the grid ``t0 + h k`` (as the RK4 tables
        are), evaluated on exactly that grid. Distance-road columns stay 0 (:meth:`fill_roads`).
        """
        t = np.asarray(t, dtype=float)
        u = np.zeros((len(t), self.n_u))
        if len(self.torque_t) == 1:
            u[:, self.col_torque] = self.torque_nm[0]  # held: torque(t)'s rows, without building them
        else:
            u[:, self.col_torque] = self.torque(t)
        u[:, self.col_steer] = self.steering(t)
        if uniform is None:
            u[:, self.col_road] = self.road_height(t)
        else:
            self._time_roads(u, uniform, len(t))
        faults = self.scenario_faults(t)
        if bench is not None:
            faults += bench  # run-time bench faults add to the scenario's (documented precedence)
        u[:, self.col_fault] = faults
        if self.speed_profile is not None:
            u[:, self.col_driver] = self.driver(t)
        return u

    def resample(self, u_rows: np.ndarray, uniform: tuple[float, float]) -> np.ndarray:
        """``evaluate(t, bench, uniform)`` from rows ``u_rows`` that :meth:`evaluate` gave at the same times ``t``
        with the same ``bench`` (a subset of an RK4 table's rows, on another grid).

        Every column but the time roads is an elementwise function of t, so it is taken over;
        the time roads are evaluated on ``uniform = (t0, h)``, as :meth:`evaluate` does.
        """
        u = np.array(u_rows, dtype=float)
        self._time_roads(u, uniform, len(u))
        return u

    def _time_roads(self, u: np.ndarray, uniform: tuple[float, float], n: int) -> None:
        """Write the time roads' heights on the grid ``uniform = (t0, h)`` into ``u``; a zero road's
        column is left as it is (0 in :meth:`evaluate`'s rows)."""
        grid = None
        for col, road in zip(self.col_road, self.roads, strict=True):
            if road.kind != "zero":
                if grid is None:
                    grid = uniform[0] + uniform[1] * np.arange(n)  # _Road.height_uniform's grid, built once
                u[:, col] = road.height(grid)

    def fill_roads(self, u: np.ndarray, path: np.ndarray) -> np.ndarray:
        """Road speed of every wheel (len(path), 4) after writing the distance roads' heights into ``u``.

        ``path``: the states' travelled distances; ``u`` (N, n_u) the input rows of those states.
        The returned slopes dz/dx still have to be multiplied by the path speed.
        """
        z, dz = self.tracks.heights(path)
        for i, col in enumerate(self.col_road):
            if self.tracks.wheel_track[i] >= 0:
                u[:, col] = z[:, i]
        return dz

    def fault_changes(self, u: np.ndarray) -> np.ndarray:
        """The 8 relative changes (Ks1..Bs4) held in input rows ``u``."""
        return u[..., self.col_fault]


def half_step_times(step0: int, dt: float, n_steps: int) -> np.ndarray:
    """The ``2 n + 1`` times of an RK4 ``u_table`` starting at step ``step0``.

    t = step0 dt, step0 dt + dt/2, ..., (step0 + n) dt, computed from integer half-step
    counts so that times stay exact multiples of the step (no accumulated rounding).
    """
    return (2 * step0 + np.arange(2 * n_steps + 1)) * (0.5 * dt)
