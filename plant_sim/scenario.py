"""Scenario files: what the plant is asked to drive, and which faults it carries when.

A scenario is a TOML file, validated strictly on load (``ecu_fdi.contract.config``): an unknown
key, a wrong type, an unknown component, a fault window outside the duration or two
overlapping windows of one component is a :class:`ConfigError` that names the file, the
key and the problem. The schema (every key but ``duration_s`` is optional)::

    name = "paper-fig16"
    description = "free text"
    duration_s = 25.0                 # simulated time, s
    seed = 7                          # sensor-noise seed (numpy Generator)
    vehicle = "default"               # a shipped vehicle: "default" (set A), "bmw320i" (set B);
                                      # or a TOML path (ends in .toml or has a /), relative to
                                      # this scenario file
    step_s = 0.001                    # integrator step (RK4); divides the frame period
    initial_speed_mps = 0.0           # start rolling straight ahead at this speed (0: at rest)

    [[payload]]                       # any number of rigid loads on the sprung body
    mass_kg = 80.0                    # 0..5000 kg
    x_m = -0.3                        # its CoM in the UNLOADED body frame (origin at the unloaded
    y_m = 0.35                        # sprung-mass CoM, x forward, y left, z up), m
    z_m = 0.0
    Ixx = 0.0                         # optional: its own inertias about its CoM, kg m^2 (default 0)

    [inputs]
    motor_torque_nm = [95.0, 95.0, 0.0, 0.0]          # constant torque, FL FR RL RR, N m
    # or, instead, a piecewise-linear profile (held at the ends):
    # motor_torque = { t_s = [0, 10, 12], nm = [[95, 95, 0, 0], [95, 95, 0, 0], [0, 0, 0, 0]] }
    # or, instead of motor torques, a target speed for the driver model (piecewise linear,
    # held at the ends; docs/plant.md#driver-model):
    # speed_profile = { t_s = [0, 5, 8, 10, 12], mps = [0, 15, 0, 0, 10], drive_front = 1.0 }
    steering = { t_s = [0, 6, 7.5], delta_rad = [0, 0, 0.04] }   # piecewise linear, held
    road = [                                           # per wheel FL FR RL RR
      { kind = "sine", amplitude_mps = 1.0, omega_radps = 20.0, phase_rad = 0.0 },
      { kind = "zero" },
      { kind = "iso8608", class = "C", seed = 1 },
      { kind = "zero" },
    ]

    [[faults]]                        # any number; one component's windows must not overlap
    component = "Ks1"                 # Ks1..Ks4 (springs), Bs1..Bs4 (dampers)
    change = -0.05                    # relative change of the nominal value (> -1)
    start_s = 5.0                     # active on [start_s, end_s)
    end_s = 11.5

    [[sensor_faults]]                 # any number; one signal's windows must not overlap
    signal = "SpringForce_FL"         # a signal the ECU reads (ecu_fdi.contract.names.CHANNELS)
    kind = "offset"                   # offset | drift | gain | stuck | dropout (plant_sim.sensors)
    size = 300.0                      # offset: unit; drift: unit/s; gain: relative; stuck, dropout: 0
    onset_s = 8.0                     # active on [onset_s, end_s)
    end_s = 20.0                      # optional: default the end of the scenario

    [sensors]
    noise = "default"                 # "default" (DEFAULT_SIGMA below) | "none"
    sigma = { BodyVx = 0.02 }         # per-signal 1-sigma overrides, SI (DBC signal names)
    bias = { SpringForce_FL = 25.0 }  # per-signal constant bias, SI (applies with noise "none" too)

Road kinds (every road starts at height 0):

* ``"zero"``: flat road.
* ``"sine"``: a test-rig excitation in *time*: vertical road speed ``A sin(w t + p)``,
  height ``A/w (cos p - cos(w t + p))`` (the paper's inputs), whatever the car does.
* ``"iso8608"``: a random road of an ISO 8608 class (A..H) over *travelled distance*: a
  track z(x) = sum of ``n_waves`` cosines over 0.011..2.83 cycles/m with displacement PSD
  ``Gd(n) = Gd(n0) (n/n0)^-2`` (n0 = 0.1 cycles/m, Gd(n0) = 16e-6 m^3 for class A, x4 per
  class), random phases from ``seed`` (default: scenario seed for the left wheels, + 1 for
  the right ones). A front wheel is at x = s, a rear wheel at x = s - (a + b), with s the
  car's travelled distance, so a rear wheel with the front wheel's class, seed and
  n_waves rides on its track one wheelbase behind; before x = 0 the ground is flat. A
  stopped car sees a constant road, a braking one a slowing profile. ``speed_mps`` and
  ``delay_s`` (the old time roads) are deprecated: accepted with a FutureWarning and
  ignored (the distance road needs neither; docs/plant.md#roads-over-distance).

Precedence of faults: a scenario fault applies over its window; a fault injected at run
time by the bench frame (``HIL_FaultInject``) adds to it (see ``plant_sim.runner``). A
sensor fault of the bench frame ``HIL_SensorFaultInject`` replaces the bench's earlier
fault of that signal and combines with the scenario's as two faults of one signal do
(``plant_sim.sensors``).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ecu_fdi.contract.config import from_table, read_toml, require
from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS
from plant_sim.params import Payload, VehicleParams

#: Default 1-sigma sensor noise per DBC signal, SI units (docs/calibration.md#the-plants-sensor-noise).
DEFAULT_SIGMA: dict[str, float] = {
    **{f"SpringForce_{c}": 10.0 for c in CORNERS},  # N
    **{f"WheelSpeedZ_{c}": 0.005 for c in CORNERS},  # m/s
    "BodyVx": 0.01,  # m/s
    "BodyVy": 0.01,  # m/s
    "BodyVz": 0.005,  # m/s
    "BodyRateX": 0.002,  # rad/s
    "BodyRateY": 0.002,  # rad/s
    "BodyRateZ": 0.002,  # rad/s
    "BodyRoll": 0.001,  # rad (INS-grade attitude)
    "BodyPitch": 0.001,  # rad
    **{f"MotorTorque_{c}": 1.0 for c in CORNERS},  # N m
    "SteerAngle": 0.0005,  # rad
}

#: ISO 8608 displacement PSD Gd(n0) at n0 = 0.1 cycles/m, geometric mean of each class, m^3.
ISO8608_GD0: dict[str, float] = {cls: 16e-6 * 4.0**i for i, cls in enumerate("ABCDEFGH")}
ISO8608_N0 = 0.1  # reference spatial frequency, cycles/m
ISO8608_BAND = (0.011, 2.83)  # spatial frequency band of the standard, cycles/m


def _key(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


@dataclass(frozen=True, slots=True)
class RoadSpec:
    """The vertical road speed under one wheel (see the module docstring for the kinds)."""

    kind: Literal["zero", "sine", "iso8608"]
    amplitude_mps: float | None = None  # sine: speed amplitude, m/s
    omega_radps: float | None = None  # sine: angular frequency, rad/s
    phase_rad: float | None = None  # sine: phase at t = 0, rad
    # ``class`` is a Python keyword; the TOML key ``class`` is mapped onto this field.
    road_class: str | None = None  # iso8608: class letter A..H
    speed_mps: float | None = None  # iso8608: deprecated (time roads), ignored
    seed: int | None = None  # iso8608: phase seed (default: scenario seed, + 1 on the right wheels)
    n_waves: int | None = None  # iso8608: number of cosines (default 200)
    delay_s: float | None = None  # iso8608: deprecated (time roads), ignored

    _KEYS = {
        "zero": (),
        "sine": ("amplitude_mps", "omega_radps", "phase_rad"),
        "iso8608": ("road_class", "speed_mps", "seed", "n_waves", "delay_s"),
    }
    _REQUIRED = {"zero": (), "sine": ("amplitude_mps", "omega_radps"), "iso8608": ("road_class",)}
    _DEPRECATED = {"speed_mps": "speed", "delay_s": "time shift"}

    def validate(self, where: str) -> None:
        allowed = self._KEYS[self.kind]
        for name in (
            "amplitude_mps",
            "omega_radps",
            "phase_rad",
            "road_class",
            "speed_mps",
            "seed",
            "n_waves",
            "delay_s",
        ):
            toml_name = "class" if name == "road_class" else name
            if getattr(self, name) is not None and name not in allowed:
                raise ConfigError(
                    f"{_key(where, toml_name)}: not a key of road kind {self.kind!r} (its keys: "
                    f"{', '.join('class' if k == 'road_class' else k for k in allowed) or 'none'})"
                )
        for name in self._REQUIRED[self.kind]:
            toml_name = "class" if name == "road_class" else name
            require(getattr(self, name) is not None, where, f"road kind {self.kind!r} needs key {toml_name!r}")
        if self.kind == "sine":
            require(self.omega_radps > 0.0, _key(where, "omega_radps"), f"expected > 0, got {self.omega_radps}")
        if self.kind == "iso8608":
            require(
                self.road_class in ISO8608_GD0,
                _key(where, "class"),
                f"expected one of {', '.join(ISO8608_GD0)}, got {self.road_class!r}",
            )
            for name, what in self._DEPRECATED.items():
                if getattr(self, name) is not None:
                    warnings.warn(
                        f"{_key(where, name)}: deprecated and ignored: an iso8608 road is a function of travelled "
                        f"distance and needs no {what} (a rear wheel with the front wheel's class and seed follows "
                        "its track one wheelbase behind); remove the key",
                        FutureWarning,
                        stacklevel=2,
                    )
            require(
                self.n_waves is None or 1 <= self.n_waves <= 5000,
                _key(where, "n_waves"),
                f"expected 1..5000, got {self.n_waves}",
            )
            require(
                self.delay_s is None or self.delay_s >= 0.0,
                _key(where, "delay_s"),
                f"expected >= 0, got {self.delay_s}",
            )


@dataclass(frozen=True, slots=True)
class SteeringProfile:
    """Front road-wheel steering angle, piecewise linear in time, held beyond the ends."""

    t_s: tuple[float, ...]
    delta_rad: tuple[float, ...]

    def validate(self, where: str) -> None:
        _check_breakpoints(self.t_s, len(self.delta_rad), where, "delta_rad")
        require(
            all(abs(d) < 1.0 for d in self.delta_rad),
            _key(where, "delta_rad"),
            f"expected |delta| < 1 rad, got {self.delta_rad}",
        )


@dataclass(frozen=True, slots=True)
class TorqueProfile:
    """Motor torque per wheel (FL FR RL RR), piecewise linear in time, held beyond the ends."""

    t_s: tuple[float, ...]
    nm: tuple[tuple[float, float, float, float], ...]

    def validate(self, where: str) -> None:
        _check_breakpoints(self.t_s, len(self.nm), where, "nm")


def _check_breakpoints(t_s: tuple[float, ...], n_values: int, where: str, values_key: str) -> None:
    require(len(t_s) >= 1, _key(where, "t_s"), "expected at least one breakpoint, got none")
    require(n_values == len(t_s), _key(where, values_key), f"expected {len(t_s)} values (one per t_s), got {n_values}")
    require(all(t >= 0.0 for t in t_s), _key(where, "t_s"), f"expected times >= 0, got {t_s}")
    require(
        all(b > a for a, b in zip(t_s, t_s[1:])), _key(where, "t_s"), f"expected strictly increasing times, got {t_s}"
    )


@dataclass(frozen=True, slots=True)
class SpeedProfile:
    """Target speed of the driver model, piecewise linear in time, held beyond the ends.

    ``drive_front``: share of the drive torque on the front wheels (1 front-wheel drive,
    0 rear, 0.5 all four); braking always uses all four wheels (docs/plant.md#driver-model).
    """

    t_s: tuple[float, ...]
    mps: tuple[float, ...]
    drive_front: float = 1.0

    #: steepest slope of a profile, m/s^2 (a dry-tarmac tyre gives about 1 g)
    MAX_SLOPE = 9.0

    def validate(self, where: str) -> None:
        _check_breakpoints(self.t_s, len(self.mps), where, "mps")
        require(
            all(math.isfinite(v) and 0.0 <= v <= 70.0 for v in self.mps),
            _key(where, "mps"),
            f"expected speeds of 0..70 m/s (the driver never reverses), got {list(self.mps)}",
        )
        for i in range(len(self.t_s) - 1):
            slope = (self.mps[i + 1] - self.mps[i]) / (self.t_s[i + 1] - self.t_s[i])
            require(
                abs(slope) <= self.MAX_SLOPE,
                _key(where, "mps"),
                f"expected accelerations within +-{self.MAX_SLOPE:g} m/s^2, got {slope:.3g} m/s^2 between "
                f"t = {self.t_s[i]:g} and {self.t_s[i + 1]:g} s",
            )
        require(0.0 <= self.drive_front <= 1.0, _key(where, "drive_front"), f"expected 0..1, got {self.drive_front}")


@dataclass(frozen=True, slots=True)
class InputsSpec:
    """Driver and road inputs (the ``[inputs]`` table)."""

    motor_torque_nm: tuple[float, float, float, float] | None = None
    motor_torque: TorqueProfile | None = None
    steering: SteeringProfile | None = None
    speed_profile: SpeedProfile | None = None
    road: tuple[RoadSpec, RoadSpec, RoadSpec, RoadSpec] = (
        RoadSpec("zero"),
        RoadSpec("zero"),
        RoadSpec("zero"),
        RoadSpec("zero"),
    )

    def validate(self, where: str) -> None:
        require(
            self.motor_torque_nm is None or self.motor_torque is None,
            _key(where, "motor_torque"),
            "expected either motor_torque_nm (constant) or motor_torque (profile), got both",
        )
        require(
            self.speed_profile is None or (self.motor_torque_nm is None and self.motor_torque is None),
            _key(where, "speed_profile"),
            "expected either a speed_profile (the driver model sets the torques) or motor torques, got both",
        )

    @property
    def torque_profile(self) -> TorqueProfile:
        """The motor torque as a profile (a constant is one breakpoint)."""
        if self.motor_torque is not None:
            return self.motor_torque
        return TorqueProfile((0.0,), (self.motor_torque_nm or (0.0, 0.0, 0.0, 0.0),))

    @property
    def steering_profile(self) -> SteeringProfile:
        return self.steering if self.steering is not None else SteeringProfile((0.0,), (0.0,))


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """A relative change of one suspension component over a time window ``[start_s, end_s)``."""

    component: str
    change: float
    start_s: float
    end_s: float

    def validate(self, where: str) -> None:
        require(
            self.component in COMPONENTS,
            _key(where, "component"),
            f"expected one of {', '.join(COMPONENTS)}, got {self.component!r}",
        )
        require(
            -1.0 < self.change <= 10.0,
            _key(where, "change"),
            f"expected a relative change in (-1, 10], got {self.change}",
        )
        require(self.start_s >= 0.0, _key(where, "start_s"), f"expected >= 0, got {self.start_s}")
        require(
            self.end_s > self.start_s, _key(where, "end_s"), f"expected > start_s = {self.start_s}, got {self.end_s}"
        )

    @property
    def index(self) -> int:
        """Column of the component in :data:`ecu_fdi.contract.names.COMPONENTS` (Ks1..Ks4, Bs1..Bs4)."""
        return COMPONENTS.index(self.component)


#: Kinds of sensor fault (``plant_sim.sensors.SENSOR_FAULT_KINDS``; kept here so the schema needs no DBC).
SENSOR_FAULT_KINDS: tuple[str, ...] = ("gain", "offset", "drift", "stuck", "dropout")


@dataclass(frozen=True, slots=True)
class SensorFaultSpec:
    """A fault of one sensor signal the ECU reads over ``[onset_s, end_s)`` (``plant_sim.sensors``)."""

    signal: str
    kind: str
    size: float = 0.0
    onset_s: float = 0.0
    end_s: float | None = None  # None: to the end of the scenario

    def validate(self, where: str) -> None:
        require(
            self.signal in CHANNELS,
            _key(where, "signal"),
            f"expected a signal the ECU reads ({', '.join(CHANNELS)}), got {self.signal!r}",
        )
        require(
            self.kind in SENSOR_FAULT_KINDS,
            _key(where, "kind"),
            f"expected one of {', '.join(SENSOR_FAULT_KINDS)}, got {self.kind!r}",
        )
        require(math.isfinite(self.size), _key(where, "size"), f"expected a finite number, got {self.size}")
        if self.kind == "gain":
            require(self.size > -1.0, _key(where, "size"), f"expected a relative gain error > -1, got {self.size}")
        require(self.onset_s >= 0.0, _key(where, "onset_s"), f"expected >= 0, got {self.onset_s}")
        if self.end_s is not None:
            require(
                self.end_s > self.onset_s,
                _key(where, "end_s"),
                f"expected > onset_s = {self.onset_s}, got {self.end_s}",
            )


@dataclass(frozen=True, slots=True)
class SensorSpec:
    """Sensor model options (the ``[sensors]`` table)."""

    noise: Literal["default", "none"] = "default"
    sigma: dict[str, float] = field(default_factory=dict)
    bias: dict[str, float] = field(default_factory=dict)

    def validate(self, where: str) -> None:
        for table in ("sigma", "bias"):
            for name, value in getattr(self, table).items():
                require(
                    name in DEFAULT_SIGMA,
                    _key(_key(where, table), name),
                    f"expected a sensor signal ({', '.join(DEFAULT_SIGMA)}), got {name!r}",
                )
                if table == "sigma":
                    require(value >= 0.0, _key(_key(where, table), name), f"expected sigma >= 0, got {value}")

    def sigmas(self, noise: str | None = None) -> dict[str, float]:
        """1-sigma noise per signal: defaults with the overrides, or all zero for noise ``"none"``."""
        mode = noise if noise is not None else self.noise
        if mode == "none":
            return {name: 0.0 for name in DEFAULT_SIGMA}
        if mode != "default":
            raise ConfigError(f"sensor noise: expected 'default' or 'none', got {mode!r}")
        return {**DEFAULT_SIGMA, **self.sigma}


@dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario file."""

    duration_s: float
    name: str = "scenario"
    description: str = ""
    seed: int = 0
    vehicle: str = "default"
    step_s: float = 0.001
    initial_speed_mps: float = 0.0
    payload: tuple[Payload, ...] = ()
    inputs: InputsSpec = field(default_factory=InputsSpec)
    faults: tuple[FaultSpec, ...] = ()
    sensor_faults: tuple[SensorFaultSpec, ...] = ()
    sensors: SensorSpec = field(default_factory=SensorSpec)
    #: the file it came from (None when built in code); informational, not a TOML key
    source: Path | None = field(default=None, init=False, compare=False)

    def validate(self, where: str) -> None:
        require(self.duration_s > 0.0, _key(where, "duration_s"), f"expected > 0, got {self.duration_s}")
        require(1e-5 <= self.step_s <= 0.005, _key(where, "step_s"), f"expected 1e-5..0.005 s, got {self.step_s}")
        require(self.seed >= 0, _key(where, "seed"), f"expected an integer >= 0, got {self.seed}")
        require(
            0.0 <= self.initial_speed_mps <= 70.0,
            _key(where, "initial_speed_mps"),
            f"expected 0..70 m/s, got {self.initial_speed_mps}",
        )
        for i, fault in enumerate(self.faults):
            require(
                fault.end_s <= self.duration_s + 1e-9,
                _key(where, f"faults[{i}].end_s"),
                f"expected a window inside the duration 0..{self.duration_s} s, got end_s = {fault.end_s}",
            )
        by_component: dict[str, list[tuple[int, FaultSpec]]] = {}
        for i, fault in enumerate(self.faults):
            by_component.setdefault(fault.component, []).append((i, fault))
        for component, windows in by_component.items():
            windows.sort(key=lambda item: item[1].start_s)
            for (i, a), (j, b) in zip(windows, windows[1:]):
                require(
                    b.start_s >= a.end_s,
                    _key(where, f"faults[{j}]"),
                    f"window {b.start_s}..{b.end_s} s of {component} overlaps faults[{i}] "
                    f"({a.start_s}..{a.end_s} s); expected disjoint windows per component",
                )

        by_signal: dict[str, list[tuple[int, SensorFaultSpec]]] = {}
        for i, sf in enumerate(self.sensor_faults):
            require(
                sf.onset_s < self.duration_s,
                _key(where, f"sensor_faults[{i}].onset_s"),
                f"expected an onset inside the duration 0..{self.duration_s} s, got {sf.onset_s}",
            )
            by_signal.setdefault(sf.signal, []).append((i, sf))
        for signal, windows in by_signal.items():
            windows.sort(key=lambda item: item[1].onset_s)
            for (i, a), (j, b) in zip(windows, windows[1:]):
                require(
                    a.end_s is not None and b.onset_s >= a.end_s,
                    _key(where, f"sensor_faults[{j}]"),
                    f"window from {b.onset_s} s of {signal} overlaps sensor_faults[{i}] (from {a.onset_s} s to "
                    f"{'the end' if a.end_s is None else f'{a.end_s} s'}); expected disjoint windows per signal",
                )

    def vehicle_ref(self) -> str:
        """What to pass to ``plant_sim.params.load_vehicle``: a shipped name or a path.

        A relative path was already resolved against the scenario's folder on load.
        """
        return self.vehicle

    def loaded_vehicle(self, vehicle: VehicleParams | None = None) -> VehicleParams:
        """The plant's vehicle: ``vehicle`` (default: this scenario's, loaded) carrying the scenario's payloads.

        ConfigError (key ``payload``) if the loaded vehicle is not physical.
        """
        from plant_sim.params import load_vehicle, with_payload

        base = vehicle if vehicle is not None else load_vehicle(self.vehicle_ref())
        return with_payload(base, self.payload)

    def fault_windows(self) -> list[tuple[int, float, float, float]]:
        """``(component index, change, start_s, end_s)`` of every scenario fault."""
        return [(f.index, f.change, f.start_s, f.end_s) for f in self.faults]


def _normalise_road_keys(raw: dict) -> dict:
    """Map the TOML key ``class`` of road tables onto the field ``road_class`` (a Python keyword)."""
    inputs = raw.get("inputs")
    if isinstance(inputs, dict) and isinstance(inputs.get("road"), list):
        roads = []
        for road in inputs["road"]:
            if isinstance(road, dict) and "class" in road and "road_class" not in road:
                road = dict(road)
                road["road_class"] = road.pop("class")
            roads.append(road)
        inputs = dict(inputs)
        inputs["road"] = roads
        raw = dict(raw)
        raw["inputs"] = inputs
    return raw


def scenario_from_table(table: dict, where: str = "", source: Path | None = None) -> Scenario:
    """Build a :class:`Scenario` from an already parsed TOML table.

    ``where`` prefixes every error (the file name); keys are named as in the file, e.g.
    ``"s.toml: faults[1].component: expected one of Ks1, ..., got 'Ks9'"``.
    """
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            scenario = from_table(Scenario, _normalise_road_keys(table), "")
        for w in caught:  # re-issued with the file's name
            message = str(w.message).replace("road_class", "class")
            warnings.warn(f"{where}: {message}" if where else message, w.category, stacklevel=3)
    except ConfigError as exc:
        message = str(exc).replace("road_class", "class")  # the TOML spelling of RoadSpec.road_class
        message = message[2:] if message.startswith(": ") else message
        raise ConfigError(f"{where}: {message}" if where else message) from None
    if source is not None and _is_path(scenario.vehicle) and not Path(scenario.vehicle).is_absolute():
        # a relative vehicle path is relative to the scenario file, not to the working directory
        scenario = dataclasses.replace(scenario, vehicle=str(source.parent / scenario.vehicle))
    object.__setattr__(scenario, "source", source)  # not a TOML key: set after validation
    return scenario


def _is_path(vehicle: str) -> bool:
    """A vehicle entry is a path if it looks like one (as ``plant_sim.params.vehicle_path`` decides)."""
    return vehicle.endswith(".toml") or "/" in vehicle or "\\" in vehicle


def load_scenario(path: str | Path, check_vehicle: bool = True) -> Scenario:
    """Load and validate a scenario TOML file.

    With ``check_vehicle``, the vehicle parameter set is loaded too, so that a bad
    ``vehicle`` entry is reported now, naming this file.
    """
    path = Path(path)
    scenario = scenario_from_table(read_toml(path), str(path), source=path.resolve())
    if check_vehicle:
        from plant_sim.params import load_vehicle

        try:
            vehicle = load_vehicle(scenario.vehicle_ref())
        except ConfigError as exc:
            raise ConfigError(f"{path}: vehicle: cannot load {scenario.vehicle!r}: {exc}") from None
        try:
            scenario.loaded_vehicle(vehicle)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    return scenario


def iso8608_waves(spec: RoadSpec, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Amplitudes (m), spatial angular frequencies (rad/m) and phases (rad) of an ISO 8608 track.

    Height h(x) = sum_i sqrt(2 Gd(n_i) dn) cos(2 pi n_i x + phi_i) over travelled distance
    x: each spatial band dn of the displacement PSD Gd carries variance Gd(n_i) dn.
    """
    n_waves = spec.n_waves or 200
    n_lo, n_hi = ISO8608_BAND
    edges = np.geomspace(n_lo, n_hi, n_waves + 1)  # log-spaced bands over the standard's range
    n = np.sqrt(edges[:-1] * edges[1:])  # band centre, cycles/m
    dn = np.diff(edges)
    gd = ISO8608_GD0[spec.road_class] * (n / ISO8608_N0) ** -2.0  # Gd(n) = Gd(n0) (n/n0)^-2, m^3
    amplitude = np.sqrt(2.0 * gd * dn)
    wavenumber = 2.0 * math.pi * n  # rad/m
    rng = np.random.default_rng(spec.seed if spec.seed is not None else seed)
    phase = rng.uniform(0.0, 2.0 * math.pi, n_waves)
    return amplitude, wavenumber, phase
