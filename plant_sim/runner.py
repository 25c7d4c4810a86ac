"""The plant as a library: a session that integrates the vehicle and emits its sensor frames.

:class:`PlantSession` is a pure, clock-free core (``docs/architecture.md#pure-core``): it
advances in simulated time, one sample instant of the sensor grid per
:meth:`PlantSession.advance`, and returns the frames due there, timestamped with simulated
time. It does no I/O; the ``plant-sim`` command and the bench (``plant_sim.bench``) own
the bus and the clock.

How it stays fast. The numba RK4 (``plant_sim.model.integrate``) runs over *chunks* of
several sample instants at once (``chunk_samples``, 20 x 5 ms by default), the
outputs, noise and quantisation of a chunk are computed vectorised, and every frame of the
chunk is packed in one compiled call (``plant_sim.packing``, E2E counter and CRC
included); per sample :meth:`PlantSession.advance` only hands out the chunk's frames
(``docs/plant.md#speed-the-frame-path``). A bench command received
through :meth:`PlantSession.handle_frame` discards the rest of the chunk and the next
chunk restarts from the state of the last emitted sample, so a run-time fault takes
effect at the instant it is received, exactly as if the plant stepped one sample at a
time. The sensor noise stream is indexed by sample, so chunking never changes it.

Faults and their precedence. The relative change of component j (Ks1..Ks4, Bs1..Bs4) at
time t is ``scenario_j(t) + bench_j``: a scenario window applies over [start_s, end_s);
a bench fault (``HIL_FaultInject`` with FI_Active = 1) sets ``bench_j = FI_Change`` from
the instant it is received until FI_Active = 0 for that component (or FI_Component = 0
with FI_Active = 0, which clears every bench fault). Bench faults add to, and never
cancel, the scenario's.

Sensor faults (``plant_sim.sensors``). The scenario's ``[[sensor_faults]]`` apply over
their windows. A bench ``HIL_SensorFaultInject`` with SFI_Active = 1 gives SFI_Signal the
fault SFI_Kind of size SFI_Size from the next sample on (the first one not yet emitted),
until SFI_Active = 0 for that signal (or SFI_Signal = 0 with SFI_Active = 0, which clears
every bench sensor fault); a new command for a signal replaces the bench's earlier fault
of it. The rest of the chunk is discarded as for a component fault, and a stuck holds
the value of its first faulty sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cantools.database.can import Database

from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import E2EStatus, check, counter_of, e2e_spec
from ecu_fdi.contract.errors import ConfigError, ContractError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.names import COMPONENTS
from plant_sim import model
from plant_sim.inputs import InputSchedule, half_step_times
from plant_sim.params import DEFAULT_DT, VehicleParams, load_vehicle
from plant_sim.scenario import Scenario, load_scenario
from plant_sim.sensors import SensorFault, SensorModel
from plant_sim.truth import Truth

#: DBC name of the bench's fault-injection command.
FAULT_INJECT_MESSAGE = "HIL_FaultInject"
#: DBC name of the bench's sensor-fault injection command.
SENSOR_FAULT_MESSAGE = "HIL_SensorFaultInject"
#: E2E statuses under which a bench command is applied.
_ACCEPTED = (E2EStatus.OK, E2EStatus.OK_SOME_LOST)


@dataclass(frozen=True, slots=True)
class BenchEvent:
    """One received bench command and what the plant did with it."""

    t: float  # simulated time at which it took effect (or was rejected), s
    component: int  # FI_Component: 0 none/all, 1..8 Ks1..Ks4, Bs1..Bs4
    change: float  # FI_Change, relative
    active: bool  # FI_Active
    status: str  # E2E status, or "rejected: reason"
    applied: bool


@dataclass(frozen=True, slots=True)
class SensorBenchEvent:
    """One received ``HIL_SensorFaultInject`` and what the plant did with it."""

    t: float  # simulated time of the last emitted sample when it was received, s
    signal: str  # SFI_Signal's name ("None" for 0)
    kind: str  # SFI_Kind's name
    size: float
    active: bool
    status: str  # E2E status, or "rejected: reason"
    applied: bool


class PlantSession:
    """One simulated run of a scenario, advanced sample instant by sample instant.

    Parameters
    ----------
    scenario : a :class:`Scenario` or the path of a scenario TOML file.
    db : the bus contract (default: the shipped DBC).
    noise : ``"default"`` or ``"none"``; overrides the scenario's ``[sensors] noise``.
    seed : noise seed; overrides the scenario's ``seed``.
    record_truth : keep the ground truth of every emitted sample (see :mod:`plant_sim.truth`).
    chunk_samples : sample instants integrated per call of the compiled RK4.
    vehicle : the plant's parameters, instead of the scenario's ``vehicle`` (a campaign's
        dispersed vehicle: the plant's truth differs from the ECU's calibration). The
        scenario's ``[[payload]]`` items are loaded onto it (``params.with_payload``), as
        onto the scenario's own vehicle: pass the unloaded vehicle.

    Attributes: ``dt`` (integrator step, s), ``sample_period`` (sensor grid, s), ``t``
    (time of the last emitted sample, s; 0 before the first), ``k`` (its index, -1 before
    the first), ``n_samples``, ``done``, ``frames_sent`` (per message), ``bench_events``.
    """

    def __init__(
        self,
        scenario: Scenario | str | Path,
        db: Database | None = None,
        noise: str | None = None,
        seed: int | None = None,
        record_truth: bool = False,
        chunk_samples: int = 20,
        vehicle: VehicleParams | None = None,
    ) -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        sc = self.scenario
        where = str(sc.source) if sc.source is not None else sc.name
        self.db = db if db is not None else default_database()
        try:
            self.vehicle = sc.loaded_vehicle(vehicle if vehicle is not None else load_vehicle(sc.vehicle_ref()))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        self._p = self.vehicle.to_array()
        if noise is not None and noise not in ("default", "none"):
            raise ConfigError(f"noise: expected 'default' or 'none', got {noise!r}")
        self.noise = noise if noise is not None else sc.sensors.noise
        self.seed = sc.seed if seed is None else int(seed)
        self._scenario_sensor_faults = tuple(
            SensorFault(f.signal, f.kind, f.size, f.onset_s, math.inf if f.end_s is None else f.end_s)
            for f in sc.sensor_faults
        )
        try:
            self.sensors = SensorModel(
                self.db, sc.sensors.sigmas(self.noise), sc.sensors.bias, self.seed, self._scenario_sensor_faults
            )
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        self.sample_period = self.sensors.base_period_s
        self.dt = sc.step_s
        steps = self.sample_period / self.dt
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ConfigError(
                f"{where}: step_s: expected a divisor of the sensor period "
                f"{self.sample_period * 1e3:g} ms, got {self.dt * 1e3:g} ms"
            )
        if self.dt > DEFAULT_DT * (1 + 1e-9):
            raise ConfigError(
                f"{where}: step_s: expected <= {DEFAULT_DT} s (the step the vehicle parameters "
                f"are validated for), got {self.dt}"
            )
        self.steps_per_sample = int(round(steps))
        #: samples at t = 0, T, 2T, ... up to the duration
        self.n_samples = int(math.floor(sc.duration_s / self.sample_period + 1e-9)) + 1
        if chunk_samples < 1:
            raise ValueError(f"chunk_samples: expected >= 1, got {chunk_samples}")
        self.chunk_samples = int(chunk_samples)
        self.inputs = InputSchedule(sc, model.INPUT_NAMES, wheelbase=self.vehicle.wheelbase)
        self._tracks_active = self.inputs.tracks.active  # distance roads (fixed by the scenario)
        self.record_truth = record_truth

        # bench side
        self._fi_msg = self.db.get_message_by_name(FAULT_INJECT_MESSAGE)
        spec = e2e_spec(self.db, self._fi_msg)
        if spec is None:
            raise ContractError(f"DBC message {FAULT_INJECT_MESSAGE}: expected E2E protection, got no E2E_DataID")
        self._fi_spec = spec
        self._fi_counter: int | None = None
        self.bench = np.zeros(len(COMPONENTS))  # run-time relative changes, Ks1..Bs4
        self.bench_events: list[BenchEvent] = []
        self._sfi_msg = self.db.get_message_by_name(SENSOR_FAULT_MESSAGE)
        sfi_spec = e2e_spec(self.db, self._sfi_msg)
        if sfi_spec is None:
            raise ContractError(f"DBC message {SENSOR_FAULT_MESSAGE}: expected E2E protection, got no E2E_DataID")
        self._sfi_spec = sfi_spec
        self._sfi_counter: int | None = None
        self._sfi_signals = dict(self._sfi_msg.get_signal_by_name("SFI_Signal").choices or {})
        self._sfi_kinds = dict(self._sfi_msg.get_signal_by_name("SFI_Kind").choices or {})
        self.bench_sensor: dict[str, SensorFault] = {}  # run-time sensor faults per signal
        self.sensor_events: list[SensorBenchEvent] = []

        # simulation state
        self.k = -1
        self._x_last = model.initial_state(
            self.vehicle, sc.initial_speed_mps
        )  # state at sample self.k (x0 before the first)
        self._chunk: dict[str, np.ndarray] | None = None
        self._chunk_k0 = 0  # sample index of chunk row 0
        self._chunk_frames: list[list[Frame]] = []  # the frames of each row of the chunk
        self._pos = 0  # next row of the chunk to emit
        self._sent = 0  # rows of the chunk counted as sent by the sensor model (mark_sent)
        self._truth_parts: list[dict[str, np.ndarray]] = []
        self._bench_log: list[tuple[float, int, float, bool]] = []

    # ---- public state ---------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Simulated time of the last emitted sample, s (0.0 before the first)."""
        return self.time_of(max(self.k, 0))

    def time_of(self, k: int) -> float:
        """Time of sample ``k``, s (from the integer index: no accumulated rounding)."""
        return k * self.sensors.base_period_ms / 1000.0

    @property
    def done(self) -> bool:
        return self.k >= self.n_samples - 1

    @property
    def frames_sent(self) -> dict[str, int]:
        self._mark_sent()
        return dict(self.sensors.frames_sent)

    @property
    def state(self) -> np.ndarray:
        """Plant state at the last emitted sample (copy)."""
        return np.array(self._x_last)

    def stats(self) -> dict[str, object]:
        """Counts for a summary: frames per message, total, bench commands applied/rejected."""
        sent = self.frames_sent
        return {
            "t": self.t,
            "samples": self.k + 1,
            "frames_total": sum(sent.values()),
            "frames": sent,
            "bench_applied": sum(e.applied for e in self.bench_events),
            "bench_rejected": sum(not e.applied for e in self.bench_events),
            "sensor_bench_applied": sum(e.applied for e in self.sensor_events),
            "sensor_bench_rejected": sum(not e.applied for e in self.sensor_events),
        }

    # ---- stepping -------------------------------------------------------------------------
    def advance(self) -> list[Frame]:
        """Advance to the next sample instant and return the frames emitted there.

        The first call returns the frames of t = 0 (the initial state); once :attr:`done`
        it returns an empty list.
        """
        if self.done:
            return []
        if self._chunk is None or self._pos >= len(self._chunk_frames):
            self._commit_truth()
            self._compute_chunk()
        j = self._pos
        self._pos += 1
        self.k = self._chunk_k0 + j
        self._x_last = self._chunk["x"][j]
        return self._chunk_frames[j]

    def run(self) -> int:
        """Advance to the end without a bus; returns the number of frames emitted."""
        n = 0
        while not self.done:
            n += len(self.advance())
        return n

    def _compute_chunk(self) -> None:
        """Integrate from the last emitted sample over the next chunk and measure it."""
        k_first = self.k + 1
        n = min(self.chunk_samples, self.n_samples - k_first)
        sps = self.steps_per_sample
        if k_first == 0:
            # the first sample is the initial state itself; the chunk then starts integrating
            n_int = n - 1
            x_rows = [self._x_last[None, :]]
        else:
            n_int = n
            x_rows = []
        step0 = max(k_first - 1, 0) * sps
        if n_int > 0:
            n_steps = n_int * sps
            u_table = self.inputs.evaluate(
                half_step_times(step0, self.dt, n_steps), self.bench, uniform=(step0 * self.dt, 0.5 * self.dt)
            )
            tracks = self.inputs.tracks
            if self._tracks_active:
                # the distance the chunk can reach: at most 15 m/s^2 of acceleration (1.5 g), plus a margin;
                # beyond the window the compiled step sums the waves exactly, so the bound only costs speed
                span = n_steps * self.dt
                v = abs(float(self._x_last[model.IVX]))
                s = float(self._x_last[model.IPATH])
                reach = v * span + 7.5 * span * span + 0.5
                tracks.cover(s - reach, s + reach)
                _, traj = model.integrate_road(
                    self._x_last, step0 * self.dt, self.dt, n_steps, u_table, self._p, *tracks.args()
                )
            else:
                _, traj = model.integrate(self._x_last, step0 * self.dt, self.dt, n_steps, u_table, self._p)
            x_rows.append(traj[sps - 1 :: sps])  # traj[k] is the state after step k
        x = np.concatenate(x_rows) if len(x_rows) > 1 else np.ascontiguousarray(x_rows[0])
        k_idx = np.arange(k_first, k_first + n)
        t = k_idx * self.sensors.base_period_ms / 1000.0  # frame timestamps, as time_of(k)
        # inputs at the sample instants, on the same half-step grid as the u_table rows (they are its
        # rows 2 sps k - 2 step0; only the time roads are evaluated again, on the sample grid)
        uniform = (k_first * sps * self.dt, sps * self.dt)
        if n_int > 0:
            u = self.inputs.resample(u_table[2 * sps * k_idx - 2 * step0], uniform)
        else:
            u = self.inputs.evaluate((2 * sps * k_idx) * (0.5 * self.dt), self.bench, uniform=uniform)
        if self._tracks_active:
            slope = self.inputs.fill_roads(u, x[:, model.IPATH])
        if self.record_truth:
            out = model.outputs(x, u, self._p)
            road_speed = self.inputs.road_speed(t)
            if self._tracks_active:
                on_track = self.inputs.tracks.wheel_track >= 0
                road_speed[:, on_track] = slope[:, on_track] * out["PathSpeed"][:, None]
        else:  # the sensors' signals only; the road speeds and the extras are for the truth record
            out = model.outputs(x, u, self._p, self.sensors.signal_names)
            road_speed = None
        exact = self.sensors.exact_matrix(out, n)
        measured = self.sensors.measure(exact, k_first)
        self._chunk = {"t": t, "x": x, "u": u, "out": out, "measured": measured, "road_speed": road_speed}
        self._chunk_frames = self.sensors.chunk_frames(k_first, measured)
        self._chunk_k0 = k_first
        self._pos = 0
        self._sent = 0

    def _mark_sent(self) -> None:
        """Tell the sensor model which of the chunk's frames went out (its alive counters move on)."""
        if self._pos > self._sent:
            self.sensors.mark_sent(self._chunk_k0 + self._sent, self._pos - self._sent)
            self._sent = self._pos

    # ---- bench commands -------------------------------------------------------------------
    def handle_frame(self, frame: Frame) -> bool:
        """Apply a bench ``HIL_FaultInject`` or ``HIL_SensorFaultInject`` command; other frames are ignored.

        The command is checked with E2E (CRC and alive counter; statuses OK and
        OK_SOME_LOST are applied, a repeated counter, a wrong sequence or a bad CRC is
        rejected), then takes effect at the current simulated time :attr:`t`. Returns
        True if it changed the plant's faults.
        """
        sfi = self._sfi_msg
        if frame.arbitration_id == sfi.frame_id and frame.is_extended_id == sfi.is_extended_frame:
            return self._handle_sensor_fault(frame)
        if frame.arbitration_id != self._fi_msg.frame_id or frame.is_extended_id != self._fi_msg.is_extended_frame:
            return False
        t = self.t
        if frame.is_remote_frame or frame.is_error_frame or len(frame.data) != self._fi_msg.length:
            self.bench_events.append(
                BenchEvent(
                    t,
                    0,
                    0.0,
                    False,
                    f"rejected: expected {self._fi_msg.length} data bytes, got {len(frame.data)}",
                    False,
                )
            )
            return False
        status = check(self._fi_spec, frame.data, self._fi_counter)
        if status is not E2EStatus.ERROR:
            self._fi_counter = counter_of(frame.data)
        sig = self._fi_msg.decode(frame.data, decode_choices=False)
        comp, change, active = int(sig["FI_Component"]), float(sig["FI_Change"]), bool(sig["FI_Active"])
        if status not in _ACCEPTED:
            self.bench_events.append(BenchEvent(t, comp, change, active, f"rejected: E2E {status.value}", False))
            return False
        if not 0 <= comp <= len(COMPONENTS) or (comp == 0 and active):
            self.bench_events.append(
                BenchEvent(
                    t,
                    comp,
                    change,
                    active,
                    f"rejected: expected FI_Component 1..{len(COMPONENTS)} (or 0 with FI_Active=0), got {comp}",
                    False,
                )
            )
            return False
        new = self.bench.copy()
        if comp == 0:
            new[:] = 0.0  # FI_Component 0, FI_Active 0: clear every bench fault
        else:
            new[comp - 1] = change if active else 0.0
        self.bench_events.append(BenchEvent(t, comp, change, active, status.value, True))
        if np.array_equal(new, self.bench):
            return False
        self.bench = new
        self._bench_log.append((t, comp, change, active))
        self._discard_chunk_ahead()
        return True

    def _handle_sensor_fault(self, frame: Frame) -> bool:
        """``HIL_SensorFaultInject``: checked like ``HIL_FaultInject`` (E2E, length, values)."""
        t = self.t
        msg = self._sfi_msg

        def event(signal: str, kind: str, size: float, active: bool, status: str, applied: bool) -> bool:
            self.sensor_events.append(SensorBenchEvent(t, signal, kind, size, active, status, applied))
            return applied

        if frame.is_remote_frame or frame.is_error_frame or len(frame.data) != msg.length:
            return event(
                "None", "None", 0.0, False, f"rejected: expected {msg.length} data bytes, got {len(frame.data)}", False
            )
        status = check(self._sfi_spec, frame.data, self._sfi_counter)
        if status is not E2EStatus.ERROR:
            self._sfi_counter = counter_of(frame.data)
        sig = msg.decode(frame.data, decode_choices=False)
        index, kind_index = int(sig["SFI_Signal"]), int(sig["SFI_Kind"])
        size, active = float(sig["SFI_Size"]), bool(sig["SFI_Active"])
        signal = str(self._sfi_signals.get(index, index))
        kind = str(self._sfi_kinds.get(kind_index, kind_index))
        if status not in _ACCEPTED:
            return event(signal, kind, size, active, f"rejected: E2E {status.value}", False)
        if index not in self._sfi_signals or (index == 0 and active):
            return event(
                signal,
                kind,
                size,
                active,
                f"rejected: expected SFI_Signal 1..{len(self._sfi_signals) - 1} (or 0 with SFI_Active=0), got {index}",
                False,
            )
        new = dict(self.bench_sensor)
        if index == 0:
            new.clear()
        elif not active:
            new.pop(signal, None)
        else:
            onset = self.time_of(self.k + 1)  # the first sample not yet emitted
            try:
                if kind_index == 0 or kind_index not in self._sfi_kinds:
                    raise ConfigError(f"expected SFI_Kind 1..{len(self._sfi_kinds) - 1}, got {kind_index}")
                new[signal] = SensorFault(signal, kind, size, onset)
            except ConfigError as exc:
                return event(signal, kind, size, active, f"rejected: {exc}", False)
        event(signal, kind, size, active, status.value, True)
        if new == self.bench_sensor:
            return False
        self.bench_sensor = new
        self.sensors.set_faults(self._scenario_sensor_faults + tuple(new.values()))
        self._discard_chunk_ahead()
        return True

    def _discard_chunk_ahead(self) -> None:
        """Forget the precomputed samples after the last emitted one (inputs changed)."""
        if self._chunk is not None:
            self._commit_truth()
            self._mark_sent()
            self._chunk = None
            self._chunk_frames = []
            self._pos = 0
            self._sent = 0

    # ---- truth ----------------------------------------------------------------------------
    def _commit_truth(self) -> None:
        """Keep the emitted rows of the current chunk for the truth record."""
        self._mark_sent()
        if not self.record_truth or self._chunk is None or self._pos == 0:
            return
        n = self._pos
        c = self._chunk
        part = {
            "t": c["t"][:n],
            "x": c["x"][:n],
            "u": c["u"][:n],
            "measured": c["measured"][:n],
            "road_speed": c["road_speed"][:n],
        }
        part.update({f"out_{k}": v[:n] for k, v in c["out"].items()})
        self._truth_parts.append(part)
        # mark as committed: a later commit of the same chunk adds only newer rows
        self._chunk = {
            **c,
            **{key: c[key][n:] for key in ("t", "x", "u", "measured", "road_speed")},
            "out": {k: v[n:] for k, v in c["out"].items()},
        }
        self._chunk_frames = self._chunk_frames[n:]
        self._chunk_k0 += n
        self._pos = 0
        self._sent = 0

    def truth(self) -> Truth:
        """The ground truth of every sample emitted so far (needs ``record_truth=True``)."""
        if not self.record_truth:
            raise ValueError("PlantSession.truth(): the session was created with record_truth=False")
        self._commit_truth()
        parts = self._truth_parts
        if not parts:
            raise ValueError("PlantSession.truth(): no sample emitted yet")
        cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        t = cat.pop("t")
        u = cat.pop("u")
        road_speed = cat.pop("road_speed")
        outputs = {key[4:]: cat.pop(key) for key in list(cat) if key.startswith("out_")}
        return Truth(
            t=t,
            state=cat.pop("x"),
            state_names=tuple(model.STATE_NAMES),
            input=u,
            input_names=tuple(model.INPUT_NAMES),
            outputs=outputs,
            road_speed=road_speed,
            fault_change=self.inputs.fault_changes(u),
            components=COMPONENTS,
            measured=cat.pop("measured"),
            measured_names=self.sensors.signal_names,
            bench_events=np.array(self._bench_log, dtype=float).reshape(-1, 4),
            scenario_name=self.scenario.name,
            vehicle=self.vehicle,
            params_array=np.array(self._p),
            dt=self.dt,
            sample_period=self.sample_period,
            seed=self.seed,
            noise=self.noise,
            sigma=dict(zip(self.sensors.signal_names, self.sensors.sigma.tolist(), strict=True)),
            bias=dict(zip(self.sensors.signal_names, self.sensors.bias.tolist(), strict=True)),
        )

    def write_truth(self, path: str | Path) -> Path:
        """Write :meth:`truth` to ``path`` (.npz); returns the path."""
        return self.truth().save(path)
