"""Campaign specs: a TOML file that draws many varied runs from seeded distributions.

A spec is validated strictly on load, like a scenario (``ecu_fdi.contract.config``): an unknown
key, a wrong type, an empty range or a fault window that does not fit the run is a
:class:`~ecu_fdi.contract.errors.ConfigError` naming the file and the key. The schema (every
table is optional; the values shown are the defaults)::

    name = "smoke"
    description = "free text"
    seed = 0                          # campaign seed: run i draws from SeedSequence([seed, i])
    duration_s = 10.0                 # simulated time of every run, s
    vehicle = "default"               # the plant's nominal vehicle (shipped name or path)
    calibration = "default"           # the ECU's calibration ("default" or a path)
    components = ["Ks1", ..., "Bs4"]  # components that receive faults
    runs_per_component = 4            # faulty runs per component
    healthy_runs = 16                 # runs without a fault (false alarms per hour)

    [fault]
    size = [0.01, 0.20]               # |relative change|, drawn log-uniformly
    sign = "both"                     # "both" | "negative" | "positive"
    onset_s = [3.0, 4.0]              # fault start, uniform
    duration_s = [3.0, 5.0]           # fault length, uniform; must end inside the run

    [road]
    classes = ["A", "B", "C", "D"]    # ISO 8608 classes, drawn uniformly
    sine_fraction = 0.2               # share of runs on the paper's sine inputs instead
    n_waves = 200                     # cosines per ISO 8608 track

    [manoeuvre]
    speed_mps = [8.0, 25.0]           # constant speed (the run starts rolling), uniform
    steering = ["straight", "sine_steer", "steady_turn", "lane_change"]   # drawn uniformly
    lateral_accel_mps2 = [1.0, 4.0]   # steering amplitude, as the lateral acceleration it asks for

    [sensors]
    noise = "default"                 # "default" (plant_sim.scenario.DEFAULT_SIGMA) | "none"

    [dispersion]                      # 1-sigma relative spread of the plant's truth around the
    m = 0.0                           # nominal vehicle (the ECU keeps its calibration):
    inertia = 0.0                     # sprung mass; Ixx, Iyy, Izz (one factor each);
    Ks = 0.0                          # each corner's spring and damper, drawn independently
    Bs = 0.0                          # (Gaussian, truncated at 3 sigma)

Run ``i`` is healthy for ``i % (n_comp + 1) == n_comp`` while healthy runs remain, and
otherwise a fault of component ``components[j % n_comp]`` for the j-th faulty run, so
every component gets its share early and a truncated campaign stays balanced; the
exact layout is :meth:`CampaignSpec.layout`. Everything a run needs is drawn by
:func:`draw_run` from ``numpy.random.default_rng(SeedSequence([seed, i]))``: the same spec
gives the same runs on any machine, in any order, on any number of workers.

Manoeuvres. The vehicle starts rolling straight ahead at the drawn speed, held by a
constant front-wheel torque that balances the aerodynamic drag at that speed (the model
has no rolling resistance). The steering amplitude comes from the drawn lateral
acceleration through the kinematic relation ``delta = (a + b) a_y / V^2``:

* ``straight``: no steering;
* ``sine_steer``: ``delta_max sin(2 pi 0.5 Hz (t - 1 s))`` from 1 s to the end (a weave);
* ``steady_turn``: ramp to ``delta_max`` over 1 s from a drawn start in 1..3 s, then held;
* ``lane_change``: one steering sine period of 2.5 s (left, then right) from a drawn
  start in 1 s .. ``duration_s - 3.5 s``.

Roads. ISO 8608: two tracks (left, right) of the drawn class at the drawn speed, the rear
wheels on the front wheels' tracks delayed by the wheelbase over the speed. Sine: the
paper's inputs (``docs/method.md#the-papers-experiments``: wheel 1 ``sin(20 t)``, wheel 2
``0.25 sin(30 t)``, wheel 3 ``0.3 sin(25 t)`` m/s, wheel 4 none).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ecu_fdi.contract.config import from_table, read_toml, require
from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.core.calibration import Calibration, load_calibration
from plant_sim.params import VehicleParams, load_vehicle
from plant_sim.scenario import (
    ISO8608_GD0,
    FaultSpec,
    InputsSpec,
    RoadSpec,
    Scenario,
    SensorSpec,
    SteeringProfile,
)

STEERING_KINDS = ("straight", "sine_steer", "steady_turn", "lane_change")
#: the paper's road vertical speeds (docs/method.md#the-papers-experiments), per wheel: (amplitude m/s, omega rad/s)
PAPER_SINES = ((1.0, 20.0), (0.25, 30.0), (0.3, 25.0), None)
SINE_STEER_HZ = 0.5
LANE_CHANGE_S = 2.5
#: breakpoints per second of the sampled sine steering profiles (piecewise linear)
STEER_SAMPLES_HZ = 50.0


def _key(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def check_components(components: tuple[str, ...], where: str) -> None:
    """Each of ``components`` a component of ``COMPONENTS``, each once (campaign and fleet specs)."""
    for c in components:
        require(c in COMPONENTS, where, f"expected components among {', '.join(COMPONENTS)}, got {c!r}")
    require(len(set(components)) == len(components), where, f"expected each component once, got {list(components)}")


def _range(value: tuple[float, float], where: str, lo: float, hi: float) -> None:
    require(len(value) == 2, where, f"expected [min, max], got {list(value)}")
    require(lo <= value[0] <= value[1] <= hi, where, f"expected {lo} <= min <= max <= {hi}, got {list(value)}")


@dataclass(frozen=True, slots=True)
class FaultDraw:
    size: tuple[float, float] = (0.01, 0.20)
    sign: Literal["both", "negative", "positive"] = "both"
    onset_s: tuple[float, float] = (3.0, 4.0)
    duration_s: tuple[float, float] = (3.0, 5.0)

    def validate(self, where: str) -> None:
        _range(self.size, _key(where, "size"), 1e-4, 0.9)
        require(self.size[0] > 0.0, _key(where, "size"), f"expected a size > 0 (log-uniform), got {list(self.size)}")
        _range(self.onset_s, _key(where, "onset_s"), 0.0, 1e4)
        _range(self.duration_s, _key(where, "duration_s"), 1e-3, 1e4)


@dataclass(frozen=True, slots=True)
class RoadDraw:
    classes: tuple[str, ...] = ("A", "B", "C", "D")
    sine_fraction: float = 0.2
    n_waves: int = 200

    def validate(self, where: str) -> None:
        require(
            len(self.classes) >= 1 or self.sine_fraction == 1.0,
            _key(where, "classes"),
            "expected at least one class (or sine_fraction = 1)",
        )
        for c in self.classes:
            require(
                c in ISO8608_GD0, _key(where, "classes"), f"expected classes among {', '.join(ISO8608_GD0)}, got {c!r}"
            )
        require(
            0.0 <= self.sine_fraction <= 1.0, _key(where, "sine_fraction"), f"expected 0..1, got {self.sine_fraction}"
        )
        require(1 <= self.n_waves <= 5000, _key(where, "n_waves"), f"expected 1..5000, got {self.n_waves}")


@dataclass(frozen=True, slots=True)
class ManoeuvreDraw:
    speed_mps: tuple[float, float] = (8.0, 25.0)
    steering: tuple[str, ...] = STEERING_KINDS
    lateral_accel_mps2: tuple[float, float] = (1.0, 4.0)

    def validate(self, where: str) -> None:
        _range(self.speed_mps, _key(where, "speed_mps"), 1.0, 60.0)
        require(len(self.steering) >= 1, _key(where, "steering"), "expected at least one steering kind")
        for s in self.steering:
            require(
                s in STEERING_KINDS,
                _key(where, "steering"),
                f"expected kinds among {', '.join(STEERING_KINDS)}, got {s!r}",
            )
        _range(self.lateral_accel_mps2, _key(where, "lateral_accel_mps2"), 0.0, 8.0)


@dataclass(frozen=True, slots=True)
class SensorDraw:
    noise: Literal["default", "none"] = "default"


@dataclass(frozen=True, slots=True)
class Dispersion:
    m: float = 0.0
    inertia: float = 0.0
    Ks: float = 0.0
    Bs: float = 0.0

    def validate(self, where: str) -> None:
        for name in ("m", "inertia", "Ks", "Bs"):
            v = getattr(self, name)
            require(0.0 <= v <= 0.2, _key(where, name), f"expected a relative 1-sigma spread 0..0.2, got {v}")


@dataclass(frozen=True, slots=True)
class CampaignSpec:
    """A validated campaign spec, with its vehicle and calibration loaded (picklable: it
    travels to the workers as it is, so they read no file)."""

    name: str = "campaign"
    description: str = ""
    seed: int = 0
    duration_s: float = 10.0
    vehicle: str = "default"
    calibration: str = "default"
    components: tuple[str, ...] = COMPONENTS
    runs_per_component: int = 4
    healthy_runs: int = 16
    fault: FaultDraw = field(default_factory=FaultDraw)
    road: RoadDraw = field(default_factory=RoadDraw)
    manoeuvre: ManoeuvreDraw = field(default_factory=ManoeuvreDraw)
    sensors: SensorDraw = field(default_factory=SensorDraw)
    dispersion: Dispersion = field(default_factory=Dispersion)
    # set by load_spec (not TOML keys)
    source: Path | None = field(default=None, init=False, compare=False)
    vehicle_params: VehicleParams | None = field(default=None, init=False, compare=False)
    cal: Calibration | None = field(default=None, init=False, compare=False)

    def validate(self, where: str) -> None:
        require(self.seed >= 0, _key(where, "seed"), f"expected an integer >= 0, got {self.seed}")
        require(
            1.0 <= self.duration_s <= 3600.0, _key(where, "duration_s"), f"expected 1..3600 s, got {self.duration_s}"
        )
        require(
            len(self.components) >= 1 or self.runs_per_component == 0,
            _key(where, "components"),
            "expected at least one component",
        )
        check_components(self.components, _key(where, "components"))
        require(
            self.runs_per_component >= 0,
            _key(where, "runs_per_component"),
            f"expected >= 0, got {self.runs_per_component}",
        )
        require(self.healthy_runs >= 0, _key(where, "healthy_runs"), f"expected >= 0, got {self.healthy_runs}")
        require(self.n_runs >= 1, _key(where, "runs_per_component"), "expected at least one run (faulty or healthy)")
        end_max = self.fault.onset_s[1] + self.fault.duration_s[1]
        require(
            end_max <= self.duration_s,
            _key(where, "fault.duration_s"),
            f"expected every fault to end inside the run: onset max + duration max = {end_max:g} s "
            f"> duration_s = {self.duration_s:g} s",
        )
        if "lane_change" in self.manoeuvre.steering:
            require(
                self.duration_s >= 4.5,
                _key(where, "manoeuvre.steering"),
                f"lane_change needs duration_s >= 4.5 s, got {self.duration_s}",
            )

    @property
    def n_runs(self) -> int:
        return self.runs_per_component * len(self.components) + self.healthy_runs

    def layout(self) -> list[str | None]:
        """The component of every run, ``None`` for a healthy run (see the module docstring)."""
        n_comp = len(self.components)
        faulty_left, healthy_left = self.runs_per_component * n_comp, self.healthy_runs
        out: list[str | None] = []
        j = 0
        for i in range(self.n_runs):
            healthy = healthy_left > 0 and (faulty_left == 0 or i % (n_comp + 1) == n_comp)
            if healthy:
                out.append(None)
                healthy_left -= 1
            else:
                out.append(self.components[j % n_comp])
                j += 1
                faulty_left -= 1
        return out


def parse_spec(cls: type, table: dict, where: str = "", source: Path | None = None):
    """``(spec, vehicle, calibration)``: a spec dataclass ``cls`` from ``table``, validated, with
    its vehicle and calibration loaded (paths relative to the spec's folder). Errors name the
    file and the key. Shared by campaign and fleet specs."""
    try:
        spec = from_table(cls, table, "")
    except ConfigError as exc:
        message = str(exc)
        message = message[2:] if message.startswith(": ") else message
        raise ConfigError(f"{where}: {message}" if where else message) from None
    base = source.parent if source is not None else Path.cwd()

    def resolve(ref: str) -> str:
        looks_like_path = ref.endswith(".toml") or "/" in ref
        return str(base / ref) if looks_like_path and not Path(ref).is_absolute() else ref

    vehicle_ref, cal_ref = resolve(spec.vehicle), resolve(spec.calibration)
    try:
        vehicle = load_vehicle(vehicle_ref)
    except ConfigError as exc:
        raise ConfigError(f"{where}: vehicle: cannot load {spec.vehicle!r}: {exc}") from None
    try:
        cal = load_calibration(None if cal_ref == "default" else cal_ref)
    except ConfigError as exc:
        raise ConfigError(f"{where}: calibration: cannot load {spec.calibration!r}: {exc}") from None
    return spec, vehicle, cal


def attach(spec, source: Path | None, vehicle: VehicleParams, cal: Calibration):
    """Set the loaded parts on a (frozen) spec; returns it."""
    object.__setattr__(spec, "source", source)
    object.__setattr__(spec, "vehicle_params", vehicle)
    object.__setattr__(spec, "cal", cal)
    return spec


def spec_from_table(table: dict, where: str = "", source: Path | None = None) -> CampaignSpec:
    spec, vehicle, cal = parse_spec(CampaignSpec, table, where, source)
    return attach(spec, source, vehicle, cal)


def load_spec(path: str | Path) -> CampaignSpec:
    """Load and validate a campaign spec; its vehicle and calibration are loaded with it."""
    path = Path(path)
    return spec_from_table(read_toml(path), str(path), source=path.resolve())


# ---- one run's draw ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RunDraw:
    """Everything one run is made of: its scenario, the plant's (dispersed) vehicle and a
    JSON-able description (``params``) for runs.jsonl."""

    index: int
    seed: int  # the run's own seed (entropy of SeedSequence([spec seed, index]) folded to 63 bits)
    scenario: Scenario
    vehicle: VehicleParams
    params: dict


def run_seed(spec_seed: int, index: int) -> int:
    """The run's seed: a 63-bit integer drawn from ``SeedSequence([spec_seed, index])``."""
    return int(
        np.random.SeedSequence([spec_seed, index]).generate_state(2, np.uint32).view(np.uint64)[0] >> np.uint64(1)
    )


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(r[0] if r[0] == r[1] else rng.uniform(r[0], r[1]))


def _disperse(rng: np.random.Generator, sigma: float, n: int) -> np.ndarray:
    """Factors 1 + sigma z, z standard normal truncated at 3."""
    z = np.clip(rng.standard_normal(n), -3.0, 3.0)
    return 1.0 + sigma * z


def draw_run(spec: CampaignSpec, index: int) -> RunDraw:
    """Draw run ``index`` of ``spec`` (deterministic: depends only on the spec and the index)."""
    if not 0 <= index < spec.n_runs:
        raise ValueError(f"run index: expected 0..{spec.n_runs - 1}, got {index}")
    assert spec.vehicle_params is not None, "load the spec with load_spec / spec_from_table"
    component = spec.layout()[index]
    seed = run_seed(spec.seed, index)
    rng = np.random.default_rng(seed)
    nominal = spec.vehicle_params
    wheelbase = nominal.a + nominal.b
    # Every draw happens whether or not it is used, in a fixed order: changing one part of a
    # spec (a healthy run, no dispersion) never shifts the other draws of the same run.
    size = math.exp(_uniform(rng, (math.log(spec.fault.size[0]), math.log(spec.fault.size[1]))))
    sign_draw = rng.uniform()
    onset = _uniform(rng, spec.fault.onset_s)
    length = _uniform(rng, spec.fault.duration_s)
    use_sine = bool(rng.uniform() < spec.road.sine_fraction)
    road_class = spec.road.classes[int(rng.integers(len(spec.road.classes)))] if spec.road.classes else "A"
    track_seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=2)]
    speed = _uniform(rng, spec.manoeuvre.speed_mps)
    steering = spec.manoeuvre.steering[int(rng.integers(len(spec.manoeuvre.steering)))]
    a_y = _uniform(rng, spec.manoeuvre.lateral_accel_mps2)
    steer_side = 1.0 if rng.uniform() < 0.5 else -1.0
    steer_start = rng.uniform()
    noise_seed = int(rng.integers(0, 2**31 - 1))
    f_m = _disperse(rng, spec.dispersion.m, 1)[0]
    f_inertia = _disperse(rng, spec.dispersion.inertia, 3)
    f_ks = _disperse(rng, spec.dispersion.Ks, 4)
    f_bs = _disperse(rng, spec.dispersion.Bs, 4)

    if spec.fault.sign == "negative" or (spec.fault.sign == "both" and sign_draw < 0.5):
        change = -size
    else:
        change = size
    faults: tuple[FaultSpec, ...] = ()
    if component is not None:
        faults = (FaultSpec(component, change, onset, onset + length),)

    if use_sine:
        roads = tuple(
            RoadSpec("zero") if s is None else RoadSpec("sine", amplitude_mps=s[0], omega_radps=s[1])
            for s in PAPER_SINES
        )
        road_desc = {"kind": "sine", "inputs": "paper"}
    else:
        # roads over travelled distance: the rear wheels ride the front wheels' tracks one wheelbase behind
        left, right = track_seeds
        kw = {"road_class": road_class, "n_waves": spec.road.n_waves}
        roads = (
            RoadSpec("iso8608", seed=left, **kw),
            RoadSpec("iso8608", seed=right, **kw),
            RoadSpec("iso8608", seed=left, **kw),
            RoadSpec("iso8608", seed=right, **kw),
        )
        road_desc = {"kind": "iso8608", "class": road_class, "seeds": track_seeds}

    delta_max = steer_side * wheelbase * a_y / speed**2
    t_end = spec.duration_s
    if steering == "straight":
        profile, start = SteeringProfile((0.0,), (0.0,)), None
    elif steering == "sine_steer":
        start = 1.0
        t = np.arange(start, t_end + 1e-9, 1.0 / STEER_SAMPLES_HZ)
        profile = SteeringProfile(
            (0.0, *t.tolist()), (0.0, *(delta_max * np.sin(2 * math.pi * SINE_STEER_HZ * (t - start))).tolist())
        )
    elif steering == "steady_turn":
        start = 1.0 + 2.0 * steer_start
        profile = SteeringProfile((0.0, start, start + 1.0), (0.0, 0.0, delta_max))
    else:  # lane_change
        start = 1.0 + (t_end - 4.5) * steer_start
        t = np.arange(0.0, LANE_CHANGE_S + 1e-9, 1.0 / STEER_SAMPLES_HZ)
        profile = SteeringProfile(
            (0.0, *(start + t).tolist()), (0.0, *(delta_max * np.sin(2 * math.pi * t / LANE_CHANGE_S)).tolist())
        )
    # constant front-wheel torque that balances the drag at the drawn speed
    drag = 0.5 * nominal.rho * nominal.Cx * nominal.A * speed**2
    torque = drag * nominal.R / 2.0

    vehicle = dataclasses.replace(
        nominal,
        m=nominal.m * f_m,
        Ixx=nominal.Ixx * f_inertia[0],
        Iyy=nominal.Iyy * f_inertia[1],
        Izz=nominal.Izz * f_inertia[2],
        Ks=tuple(float(k * f) for k, f in zip(nominal.Ks, f_ks, strict=True)),
        Bs=tuple(float(b * f) for b, f in zip(nominal.Bs, f_bs, strict=True)),
        name=f"{nominal.name or spec.vehicle}-run{index}",
    )
    vehicle.validate(f"run {index}: dispersed vehicle")

    scenario = Scenario(
        duration_s=spec.duration_s,
        name=f"{spec.name}-run{index}",
        description=f"campaign {spec.name!r}, run {index}",
        seed=noise_seed,
        vehicle=spec.vehicle,
        initial_speed_mps=speed,
        inputs=InputsSpec(motor_torque_nm=(torque, torque, 0.0, 0.0), steering=profile, road=roads),
        faults=faults,
        sensors=SensorSpec(noise=spec.sensors.noise),
    )
    scenario.validate(f"run {index}")

    factors = {
        "m": float(f_m),
        "Ixx": float(f_inertia[0]),
        "Iyy": float(f_inertia[1]),
        "Izz": float(f_inertia[2]),
        **{f"Ks{i + 1}": float(f) for i, f in enumerate(f_ks)},
        **{f"Bs{i + 1}": float(f) for i, f in enumerate(f_bs)},
    }
    params: dict = {
        "component": component,
        "change": change if component else None,
        "onset_s": onset if component else None,
        "end_s": onset + length if component else None,
        # the change relative to the ECU's calibration (dispersion included): what the ECU can see
        "change_vs_calibration": _vs_calibration(spec, vehicle, component, change) if component else None,
        "road": road_desc,
        "speed_mps": speed,
        "steering": {
            "kind": steering,
            "delta_max_rad": 0.0 if steering == "straight" else delta_max,
            "lateral_accel_mps2": 0.0 if steering == "straight" else a_y,
            "start_s": start,
        },
        "noise": spec.sensors.noise,
        "noise_seed": noise_seed,
        "dispersion": factors,
        # each part of the plant (before the fault) relative to the ECU's calibration, minus 1
        "deviation_vs_calibration": {c: _vs_calibration(spec, vehicle, c, 0.0) for c in COMPONENTS},
    }
    return RunDraw(index, seed, scenario, vehicle, params)


def _vs_calibration(spec: CampaignSpec, vehicle: VehicleParams, component: str, change: float) -> float:
    """The plant's faulty value relative to the ECU's calibrated one, minus 1."""
    i = COMPONENTS.index(component)
    truth = (vehicle.Ks + vehicle.Bs)[i] * (1.0 + change)
    calibrated = (spec.cal.vehicle.Ks + spec.cal.vehicle.Bs)[i]
    return truth / calibrated - 1.0
