"""Fleet campaigns: cars built with production tolerance, each learned once, then driven on trips.

A fleet spec is a campaign spec with a ``[fleet]`` table (``load_any_spec`` tells them
apart). It is validated strictly on load like every spec (an unknown key, a wrong type, an
empty range is a :class:`~ecu_fdi.contract.errors.ConfigError` naming the file and the key).
The schema (every table is optional; the values shown are the defaults)::

    name = "fleet"
    description = "free text"
    seed = 0                          # car c draws from SeedSequence([seed, 0, c]),
                                      # its trip t from SeedSequence([seed, 1, c, t])
    vehicle = "default"               # the plant's nominal vehicle (shipped name or path)
    calibration = "default"           # the ECU's calibration of that vehicle (what learning starts from)

    [fleet]
    cars = 4
    trips_per_car = 4
    healthy_fraction = 0.2            # share of healthy trips (spread evenly over the fleet)
    components = ["Ks1", ..., "Bs4"]  # components that receive faults, in turn

    [tolerance]                       # production tolerance: uniform +-, each corner drawn alone
    Ks = 0.05                         # springs
    Bs = 0.10                         # dampers
    mu = 0.05                         # unsprung masses
    Kt = 0.10                         # tyre vertical stiffness

    [learn]                           # phase 1: each car's own healthy drive, empty car
    method = "ecu"                    # "ecu": ecu_fdi.shell.learn.learn_frames on the drive;
                                      # "truth": the car's true Ks, Bs (a reference: perfect learning);
                                      # "nominal": no learning, the calibration as shipped
    duration_s = 600.0
    road_classes = ["B", "C"]         # ISO 8608, one drawn per drive
    speed_mps = [8.0, 30.0]           # cruise speeds, a new one drawn per segment
    segment_s = [30.0, 90.0]          # time between two events of the drive
    manoeuvres = ["speed_change", "lane_change", "braking"]
    lateral_accel_mps2 = [0.5, 2.5]

    [trip]                            # phase 2: each trip, diagnosed with the car's learned calibration
    duration_s = [60.0, 300.0]        # uniform
    road_classes = ["A", "B", "C", "D"]
    speed_mps = [5.0, 35.0]
    segment_s = [10.0, 40.0]
    manoeuvres = ["speed_change", "braking", "stop", "lane_change", "steady_turn"]
    lateral_accel_mps2 = [1.0, 4.0]

    [payload]                         # each trip's load: total uniform, then where it sits
    mass_kg = [0.0, 400.0]
    places = ["cabin", "boot", "both"]  # drawn uniformly; "both" splits the mass uniformly
    cabin_x_m = [-0.9, 0.3]           # positions in the unloaded body frame (ISO 8855,
    cabin_y_m = [-0.45, 0.45]         #   origin at the unloaded CoM), drawn uniformly
    cabin_z_m = -0.2
    cabin_box_m = [0.5, 0.5, 0.8]     # each load a uniform box of these sizes (x, y, z):
    boot_x_m = [-2.0, -1.6]           #   its own inertia m (ly^2 + lz^2) / 12 etc.
    boot_y_m = [-0.4, 0.4]
    boot_z_m = -0.1
    boot_box_m = [0.6, 1.0, 0.4]

    [fault]                           # relative to the car as built (its tolerance drawn)
    spring_size = [0.03, 0.30]        # |change|, log-uniform
    damper_size = [0.10, 0.60]
    spring_loss_fraction = 0.5        # share of losses (negative changes); the rest gains
    damper_loss_fraction = 0.85
    onset_s = [20.0, 120.0]           # uniform, then clipped so that >= min_duration_s remain
    min_duration_s = 30.0             # the fault lasts to the end of the trip
    persist_s = 0.0                   # > 0: the fault stays in the car's next drives (follow-ups,
                                      # draw_follow_up), the ECU's DTC memory and evidence carried
                                      # over, until its DTC is confirmed or this much driving has
                                      # passed since the onset (the operation-cycle targets)

    [sensors]
    noise = "default"                 # "default" | "none"

    [ecu]
    load_estimation = true            # the calibration's [load] enabled = true: the ECU estimates
                                      # each trip's load at its start (the shipped one has it off)

**Layout.** Trip ``g = car * trips_per_car + t`` (the index of ``--only`` and runs.jsonl) is
healthy when ``floor((g + 1) h) > floor(g h)`` (h = ``healthy_fraction``), else the j-th
faulty trip has a fault of ``components[j % n]``: every prefix of the fleet is balanced.

**Draws.** Every draw happens whether it is used or not, in a fixed order, so changing one
part of a spec never shifts the others. A car (:func:`draw_car`): one uniform factor per
corner for Ks, Bs, mu, Kt, then its learning drive. A trip (:func:`draw_trip`): duration,
payload, road (class, two track seeds), the drive (speed profile and manoeuvres), the fault
(size, sign, onset), the noise seed.

**Drives** (:func:`drive_profiles`). A target-speed profile for the plant's driver model
(``[inputs.speed_profile]``) and a steering profile: cruise segments of drawn length
separated by events drawn from ``manoeuvres``: ``speed_change`` (to a new drawn speed at
1..2 m/s^2), ``braking`` (3..6 m/s^2 down to 30..70 % of the speed, then back up at
1.5..2.5 m/s^2), ``stop`` (2..5 m/s^2 to standstill, 2..10 s stopped, away at 1.5..2.5
m/s^2), ``lane_change`` (one steering sine period of 2.5..4 s), ``steady_turn`` (ramp in
1 s, 5..15 s held, ramp out). Steering amplitudes from the drawn lateral acceleration
through ``delta = (a + b) a_y / V^2`` at the speed of that moment.

**Payload** (:func:`payload_truth`). Point masses with their own box inertia, composed with
the empty body (mass, CoM, inertias about the new CoM by the parallel-axis theorem; no
products of inertia): the truth the ECU's load estimate (``FDI_Load``) is judged against.

**Plant features.** The fleet uses the plant's ``Payload``/``with_payload``, per-corner
``mu``/``Kt``, ISO 8608 roads over distance and the driver's speed profile. Where the
installed plant lacks one (:data:`PLANT`; per-corner ``mu``/``Kt``: ``tolerance_applied`` of
the car), the campaign degrades (payload composed here, a constant speed, no tyre and
unsprung tolerance) and records which in every record's ``params["plant_features"]``; the
report says so.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ecu_fdi.contract.config import read_toml, require
from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.core.calibration import Calibration
from plant_sim import params as plant_params
from plant_sim import scenario as plant_scenario
from plant_sim.bench.campaign.sensor_score import SensorFaultDraw, draw_sensor_fault, scenario_fault
from plant_sim.bench.campaign.spec import SensorDraw, _key, _range, attach, check_components, parse_spec
from plant_sim.params import VehicleParams
from plant_sim.scenario import ISO8608_GD0, Scenario, scenario_from_table

MANOEUVRES = ("speed_change", "braking", "stop", "lane_change", "steady_turn")
LEARN_METHODS = ("ecu", "truth", "nominal")
PLACES = ("cabin", "boot", "both")
STEER_SAMPLES_HZ = 20.0
#: below this speed no steering manoeuvre is started (the kinematic amplitude grows as 1/V^2)
MIN_STEER_SPEED_MPS = 5.0
MAX_DELTA_RAD = 0.3


def _has_field(cls, name: str) -> bool:
    return dataclasses.is_dataclass(cls) and name in {f.name for f in dataclasses.fields(cls)}


#: what the installed plant offers (see the module docstring)
PLANT = {
    "payload": _has_field(Scenario, "payload") and hasattr(plant_params, "with_payload"),
    "speed_profile": _has_field(plant_scenario.InputsSpec, "speed_profile"),
    "roads_over_distance": "speed_mps"
    not in getattr(plant_scenario.RoadSpec, "_REQUIRED", {}).get("iso8608", ("speed_mps",)),
}


# ---- the spec ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FleetDraw:
    cars: int = 4
    trips_per_car: int = 4
    healthy_fraction: float = 0.2
    components: tuple[str, ...] = COMPONENTS

    def validate(self, where: str) -> None:
        require(1 <= self.cars <= 100_000, _key(where, "cars"), f"expected 1..100000, got {self.cars}")
        require(
            1 <= self.trips_per_car <= 1000,
            _key(where, "trips_per_car"),
            f"expected 1..1000, got {self.trips_per_car}",
        )
        require(
            0.0 <= self.healthy_fraction <= 1.0,
            _key(where, "healthy_fraction"),
            f"expected 0..1, got {self.healthy_fraction}",
        )
        require(
            len(self.components) >= 1 or self.healthy_fraction == 1.0,
            _key(where, "components"),
            "expected at least one component (or healthy_fraction = 1)",
        )
        check_components(self.components, _key(where, "components"))


@dataclass(frozen=True, slots=True)
class Tolerance:
    Ks: float = 0.05
    Bs: float = 0.10
    mu: float = 0.05
    Kt: float = 0.10

    def validate(self, where: str) -> None:
        for name in ("Ks", "Bs", "mu", "Kt"):
            v = getattr(self, name)
            require(0.0 <= v <= 0.3, _key(where, name), f"expected a relative tolerance 0..0.3, got {v}")


def _check_drive(obj, where: str, duration_lo: float) -> None:
    for c in obj.road_classes:
        require(
            c in ISO8608_GD0, _key(where, "road_classes"), f"expected classes among {', '.join(ISO8608_GD0)}, got {c!r}"
        )
    require(len(obj.road_classes) >= 1, _key(where, "road_classes"), "expected at least one class")
    _range(obj.speed_mps, _key(where, "speed_mps"), 1.0, 60.0)
    _range(obj.segment_s, _key(where, "segment_s"), 1.0, 3600.0)
    _range(obj.lateral_accel_mps2, _key(where, "lateral_accel_mps2"), 0.0, 8.0)
    for m in obj.manoeuvres:
        require(
            m in MANOEUVRES, _key(where, "manoeuvres"), f"expected manoeuvres among {', '.join(MANOEUVRES)}, got {m!r}"
        )
    require(duration_lo >= 10.0, _key(where, "duration_s"), f"expected drives of >= 10 s, got {duration_lo}")


@dataclass(frozen=True, slots=True)
class LearnDraw:
    method: Literal["ecu", "truth", "nominal"] = "ecu"
    duration_s: float = 600.0
    road_classes: tuple[str, ...] = ("B", "C")
    speed_mps: tuple[float, float] = (8.0, 30.0)
    segment_s: tuple[float, float] = (30.0, 90.0)
    manoeuvres: tuple[str, ...] = ("speed_change", "lane_change", "braking")
    lateral_accel_mps2: tuple[float, float] = (0.5, 2.5)

    def validate(self, where: str) -> None:
        require(self.duration_s <= 7200.0, _key(where, "duration_s"), f"expected <= 7200 s, got {self.duration_s}")
        _check_drive(self, where, self.duration_s)


@dataclass(frozen=True, slots=True)
class TripDraw:
    duration_s: tuple[float, float] = (60.0, 300.0)
    road_classes: tuple[str, ...] = ("A", "B", "C", "D")
    speed_mps: tuple[float, float] = (5.0, 35.0)
    segment_s: tuple[float, float] = (10.0, 40.0)
    manoeuvres: tuple[str, ...] = MANOEUVRES
    lateral_accel_mps2: tuple[float, float] = (1.0, 4.0)

    def validate(self, where: str) -> None:
        _range(self.duration_s, _key(where, "duration_s"), 10.0, 7200.0)
        _check_drive(self, where, self.duration_s[0])


@dataclass(frozen=True, slots=True)
class PayloadDraw:
    mass_kg: tuple[float, float] = (0.0, 400.0)
    places: tuple[str, ...] = PLACES
    cabin_x_m: tuple[float, float] = (-0.9, 0.3)
    cabin_y_m: tuple[float, float] = (-0.45, 0.45)
    cabin_z_m: float = -0.2
    cabin_box_m: tuple[float, float, float] = (0.5, 0.5, 0.8)
    boot_x_m: tuple[float, float] = (-2.0, -1.6)
    boot_y_m: tuple[float, float] = (-0.4, 0.4)
    boot_z_m: float = -0.1
    boot_box_m: tuple[float, float, float] = (0.6, 1.0, 0.4)

    def validate(self, where: str) -> None:
        _range(self.mass_kg, _key(where, "mass_kg"), 0.0, 2000.0)
        require(len(self.places) >= 1, _key(where, "places"), "expected at least one place")
        for p in self.places:
            require(p in PLACES, _key(where, "places"), f"expected places among {', '.join(PLACES)}, got {p!r}")
        for name in ("cabin_x_m", "cabin_y_m", "boot_x_m", "boot_y_m"):
            _range(getattr(self, name), _key(where, name), -5.0, 5.0)
        for name in ("cabin_z_m", "boot_z_m"):
            v = getattr(self, name)
            require(-2.0 <= v <= 2.0, _key(where, name), f"expected -2..2 m, got {v}")
        for name in ("cabin_box_m", "boot_box_m"):
            v = getattr(self, name)
            require(
                len(v) == 3 and all(0.0 <= e <= 5.0 for e in v),
                _key(where, name),
                f"expected 3 sizes 0..5 m, got {list(v)}",
            )


@dataclass(frozen=True, slots=True)
class FleetFault:
    spring_size: tuple[float, float] = (0.03, 0.30)
    damper_size: tuple[float, float] = (0.10, 0.60)
    spring_loss_fraction: float = 0.5
    damper_loss_fraction: float = 0.85
    onset_s: tuple[float, float] = (20.0, 120.0)
    min_duration_s: float = 30.0
    # the fault stays in the car's next drives (the ECU's memory carried over) until its DTC is
    # confirmed or this much driving has passed since its onset; 0: the trip alone
    persist_s: float = 0.0

    def validate(self, where: str) -> None:
        require(
            0.0 <= self.persist_s <= 36000.0, _key(where, "persist_s"), f"expected 0..36000 s, got {self.persist_s}"
        )
        for name in ("spring_size", "damper_size"):
            _range(getattr(self, name), _key(where, name), 1e-4, 0.9)
            require(getattr(self, name)[0] > 0.0, _key(where, name), "expected a size > 0 (log-uniform)")
        for name in ("spring_loss_fraction", "damper_loss_fraction"):
            v = getattr(self, name)
            require(0.0 <= v <= 1.0, _key(where, name), f"expected 0..1, got {v}")
        _range(self.onset_s, _key(where, "onset_s"), 0.0, 7200.0)
        require(
            self.min_duration_s >= 1.0, _key(where, "min_duration_s"), f"expected >= 1 s, got {self.min_duration_s}"
        )


@dataclass(frozen=True, slots=True)
class EcuOptions:
    load_estimation: bool = True


@dataclass(frozen=True, slots=True)
class FleetSpec:
    """A validated fleet spec, with its vehicle and calibration loaded (picklable: it travels
    to the workers as it is)."""

    name: str = "fleet"
    description: str = ""
    seed: int = 0
    vehicle: str = "default"
    calibration: str = "default"
    fleet: FleetDraw = field(default_factory=FleetDraw)
    tolerance: Tolerance = field(default_factory=Tolerance)
    learn: LearnDraw = field(default_factory=LearnDraw)
    trip: TripDraw = field(default_factory=TripDraw)
    payload: PayloadDraw = field(default_factory=PayloadDraw)
    fault: FleetFault = field(default_factory=FleetFault)
    sensors: SensorDraw = field(default_factory=SensorDraw)
    ecu: EcuOptions = field(default_factory=EcuOptions)
    sensor_fault: SensorFaultDraw = field(default_factory=SensorFaultDraw)  # sensor_score.py
    source: Path | None = field(default=None, init=False, compare=False)
    vehicle_params: VehicleParams | None = field(default=None, init=False, compare=False)
    cal: Calibration | None = field(default=None, init=False, compare=False)

    def validate(self, where: str) -> None:
        require(self.seed >= 0, _key(where, "seed"), f"expected an integer >= 0, got {self.seed}")
        require(
            self.fault.onset_s[0] + self.fault.min_duration_s <= self.trip.duration_s[0],
            _key(where, "fault.onset_s"),
            f"expected onset min + min_duration_s <= the shortest trip ({self.trip.duration_s[0]:g} s), got "
            f"{self.fault.onset_s[0]:g} + {self.fault.min_duration_s:g}",
        )

    # --- what the rest of the campaign asks of a spec ---
    @property
    def n_runs(self) -> int:
        """Trips in the fleet (the runs of runs.jsonl)."""
        return self.fleet.cars * self.fleet.trips_per_car

    @property
    def components(self) -> tuple[str, ...]:
        return self.fleet.components

    def car_of(self, index: int) -> tuple[int, int]:
        """(car, trip of that car) of trip ``index``."""
        return divmod(index, self.fleet.trips_per_car)

    def layout(self) -> list[str | None]:
        """The component of every trip, ``None`` for a healthy trip (module docstring)."""
        h, n_comp = self.fleet.healthy_fraction, len(self.fleet.components)
        out: list[str | None] = []
        j = 0
        for g in range(self.n_runs):
            if n_comp == 0 or math.floor((g + 1) * h) > math.floor(g * h):
                out.append(None)
            else:
                out.append(self.fleet.components[j % n_comp])
                j += 1
        return out


def fleet_from_table(table: dict, where: str = "", source: Path | None = None) -> FleetSpec:
    spec, vehicle, cal = parse_spec(FleetSpec, table, where, source)
    load = getattr(cal, "load", None)
    if load is not None and spec.ecu.load_estimation and not load.enabled:
        cal = dataclasses.replace(cal, load=dataclasses.replace(load, enabled=True))
    return attach(spec, source, vehicle, cal)


def is_fleet_table(table: dict) -> bool:
    return "fleet" in table


def load_any_spec(path: str | Path, calibration: str | Path | None = None):
    """A :class:`~plant_sim.bench.campaign.spec.CampaignSpec`, or a :class:`FleetSpec` when the
    file has a ``[fleet]`` table. ``calibration`` (``fdi-campaign --calibration``) replaces the
    spec's ``calibration`` (a path relative to the working directory, as on a command line)."""
    from plant_sim.bench.campaign.spec import spec_from_table

    path = Path(path)
    table = read_toml(path)
    if calibration is not None:
        table["calibration"] = str(Path(calibration).resolve())
    if is_fleet_table(table):
        return fleet_from_table(table, str(path), source=path.resolve())
    return spec_from_table(table, str(path), source=path.resolve())


# ---- draws ------------------------------------------------------------------------------------


def car_seed(spec_seed: int, car: int) -> int:
    return _seed63([spec_seed, 0, car])


def trip_seed(spec_seed: int, car: int, trip: int) -> int:
    return _seed63([spec_seed, 1, car, trip])


def _seed63(entropy: list[int]) -> int:
    """A 63-bit seed from ``SeedSequence(entropy)`` (as :func:`~plant_sim.bench.campaign.spec.run_seed`)."""
    return int(np.random.SeedSequence(entropy).generate_state(2, np.uint32).view(np.uint64)[0] >> np.uint64(1))


def _u(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(r[0] if r[0] == r[1] else rng.uniform(r[0], r[1]))


@dataclass(frozen=True, slots=True)
class Drive:
    """A drive's inputs: target speed and steering profiles, the events that made them."""

    duration_s: float
    speed_t: tuple[float, ...]
    speed_mps: tuple[float, ...]
    steer_t: tuple[float, ...]
    steer_rad: tuple[float, ...]
    events: tuple[dict, ...]

    @property
    def mean_speed(self) -> float:
        t = np.asarray((*self.speed_t, self.duration_s))
        v = np.asarray((*self.speed_mps, self.speed_mps[-1]))
        return float(np.trapezoid(v, t) / self.duration_s) if self.duration_s > 0 else float(v[0])


def drive_profiles(rng: np.random.Generator, cfg, duration_s: float, wheelbase: float) -> Drive:
    """A drive of ``duration_s`` from the drive table ``cfg`` (:class:`LearnDraw` or :class:`TripDraw`).

    Draws a fixed number of numbers per event whatever the event, so the sequence is stable.
    """
    v = _u(rng, cfg.speed_mps)
    st, sv = [0.0], [v]  # speed breakpoints
    events: list[dict] = []
    steer: list[tuple[float, float]] = [(0.0, 0.0)]
    t = 0.0
    while True:
        t += _u(rng, cfg.segment_s)
        kind_i = int(rng.integers(len(cfg.manoeuvres))) if cfg.manoeuvres else -1
        r = rng.uniform(size=6)  # every event draws six numbers
        if t >= duration_s or kind_i < 0:
            break
        kind = cfg.manoeuvres[kind_i]
        lo, hi = cfg.speed_mps
        ev: dict = {"kind": kind, "t_s": round(float(t), 3)}
        if kind == "speed_change":
            v_new = lo + (hi - lo) * r[0]
            acc = 1.0 + r[1]
            t_end = t + abs(v_new - v) / acc
            st += [t, t_end]
            sv += [v, v_new]
            ev.update(to_mps=v_new)
            v, t = v_new, t_end
        elif kind in ("braking", "stop"):
            dec = (3.0 + 3.0 * r[0]) if kind == "braking" else (2.0 + 3.0 * r[0])
            v_low = v * (0.3 + 0.4 * r[1]) if kind == "braking" else 0.0
            hold = 0.0 if kind == "braking" else 2.0 + 8.0 * r[2]
            acc = 1.5 + r[3]
            v_new = lo + (hi - lo) * r[4]
            t1 = t + (v - v_low) / dec
            t2 = t1 + hold
            t3 = t2 + abs(v_new - v_low) / acc
            st += [t, t1, *([t2] if hold > 0 else []), t3]
            sv += [v, v_low, *([v_low] if hold > 0 else []), v_new]
            ev.update(decel_mps2=dec, low_mps=v_low, stopped_s=hold, to_mps=v_new)
            v, t = v_new, t3
        else:  # steering at the current speed
            ay_lo, ay_hi = cfg.lateral_accel_mps2
            a_y = ay_lo + (ay_hi - ay_lo) * r[0]
            side = 1.0 if r[1] < 0.5 else -1.0
            if v < MIN_STEER_SPEED_MPS:
                continue
            delta = float(np.clip(side * wheelbase * a_y / v**2, -MAX_DELTA_RAD, MAX_DELTA_RAD))
            if kind == "lane_change":
                period = 2.5 + 1.5 * r[2]
                tt = np.arange(0.0, period + 1e-9, 1.0 / STEER_SAMPLES_HZ)
                steer += [(t + x, delta * math.sin(2 * math.pi * x / period)) for x in tt]
                ev.update(period_s=period)
                t_end = t + period
            else:  # steady_turn
                hold = 5.0 + 10.0 * r[2]
                steer += [(t, 0.0), (t + 1.0, delta), (t + 1.0 + hold, delta), (t + 2.0 + hold, 0.0)]
                ev.update(held_s=hold)
                t_end = t + 2.0 + hold
            ev.update(lateral_accel_mps2=a_y, delta_rad=delta, speed_mps=v)
            st += [t, t_end]
            sv += [v, v]
            t = t_end
        events.append(ev)
        if t >= duration_s:
            break
    speed_t, speed_v = _strict(st, sv, duration_s)
    steer_t, steer_v = _strict([p[0] for p in steer], [p[1] for p in steer], duration_s)
    return Drive(duration_s, speed_t, speed_v, steer_t, steer_v, tuple(events))


def _strict(t: list[float], v: list[float], t_end: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Breakpoints strictly increasing (a later duplicate wins), clipped to [0, t_end]."""
    ts: list[float] = []
    vs: list[float] = []
    for a, b in zip(t, v, strict=True):
        a = round(float(a), 6)
        if ts and a <= ts[-1]:
            if a == ts[-1]:
                vs[-1] = float(b)
            continue
        if a > t_end:
            # the value at t_end, interpolated
            if ts:
                frac = (t_end - ts[-1]) / (a - ts[-1])
                ts.append(round(t_end, 6))
                vs.append(float(vs[-1] + frac * (b - vs[-1])))
            break
        ts.append(a)
        vs.append(float(b))
    return tuple(ts), tuple(vs)


def _box_inertia(m: float, box: tuple[float, float, float]) -> tuple[float, float, float]:
    lx, ly, lz = box
    return (m * (ly**2 + lz**2) / 12.0, m * (lx**2 + lz**2) / 12.0, m * (lx**2 + ly**2) / 12.0)


def payload_truth(vehicle: VehicleParams, payloads: list[dict]) -> dict:
    """The loaded body: mass, CoM shift from the unloaded CoM (x, y, z, m) and inertias about
    the new CoM (parallel axes, body axes, no products of inertia)."""
    m0 = vehicle.m
    items = [(m0, 0.0, 0.0, 0.0, vehicle.Ixx, vehicle.Iyy, vehicle.Izz)] + [
        (p["mass_kg"], p["x_m"], p["y_m"], p["z_m"], p["Ixx"], p["Iyy"], p["Izz"]) for p in payloads
    ]
    M = sum(i[0] for i in items)
    x = sum(i[0] * i[1] for i in items) / M
    y = sum(i[0] * i[2] for i in items) / M
    z = sum(i[0] * i[3] for i in items) / M
    ixx = sum(i[4] + i[0] * ((i[2] - y) ** 2 + (i[3] - z) ** 2) for i in items)
    iyy = sum(i[5] + i[0] * ((i[1] - x) ** 2 + (i[3] - z) ** 2) for i in items)
    izz = sum(i[6] + i[0] * ((i[1] - x) ** 2 + (i[2] - y) ** 2) for i in items)
    return {"m": M, "x_cg": x, "y_cg": y, "z_cg": z, "Ixx": ixx, "Iyy": iyy, "Izz": izz, "payload_kg": M - m0}


def composed_vehicle(vehicle: VehicleParams, payloads: list[dict]) -> VehicleParams:
    """The car with its payload composed here from :func:`payload_truth` (the body frame moves to
    the new CoM), for a plant without scenario payloads (``PLANT["payload"]`` false)."""
    if not payloads:
        return vehicle
    t = payload_truth(vehicle, payloads)
    loaded = dataclasses.replace(
        vehicle,
        m=t["m"],
        Ixx=t["Ixx"],
        Iyy=t["Iyy"],
        Izz=t["Izz"],
        a=vehicle.a - t["x_cg"],
        b=vehicle.b + t["x_cg"],
        c=vehicle.c - t["y_cg"],
        d=vehicle.d + t["y_cg"],
        h=vehicle.h + t["z_cg"],
    )
    # the slip floors RK4 needs for the heavier corner loads (plant_sim.params.v_reg_min)
    return dataclasses.replace(
        loaded,
        v_reg=max(loaded.v_reg, 1.01 * plant_params.v_reg_min(loaded)),
        v_reg_lat=max(loaded.v_reg_lat, 1.01 * plant_params.v_reg_lat_min(loaded)),
    )


@dataclass(frozen=True, slots=True)
class CarDraw:
    """A car as built: its tolerance factors, its true vehicle and its learning drive."""

    car: int
    seed: int
    factors: dict  # Ks1..Ks4, Bs1..Bs4, mu1..mu4, Kt1..Kt4: true / nominal
    vehicle: VehicleParams
    scenario: Scenario
    params: dict


def _per_corner(value, factors) -> tuple[float, ...] | float:
    return tuple(float(v * f) for v, f in zip(value, factors, strict=True))


def built_vehicle(spec: FleetSpec, factors: np.ndarray, name: str) -> tuple[VehicleParams, dict]:
    """The nominal vehicle with the tolerance ``factors`` (16: Ks, Bs, mu, Kt per corner)."""
    nominal = spec.vehicle_params
    f_ks, f_bs, f_mu, f_kt = factors[0:4], factors[4:8], factors[8:12], factors[12:16]
    changes: dict = {
        "Ks": _per_corner(nominal.Ks, f_ks),
        "Bs": _per_corner(nominal.Bs, f_bs),
        "name": name,
    }
    applied = {"Ks": True, "Bs": True, "mu": False, "Kt": False}
    for key, f in (("mu", f_mu), ("Kt", f_kt)):
        value = getattr(nominal, key)
        if isinstance(value, tuple):
            changes[key] = _per_corner(value, f)
            applied[key] = True
    vehicle = dataclasses.replace(nominal, **changes)
    vehicle.validate(f"{name}: built vehicle")
    return vehicle, applied


def draw_car(spec: FleetSpec, car: int) -> CarDraw:
    """Car ``car`` of the fleet: deterministic in (spec seed, car)."""
    if not 0 <= car < spec.fleet.cars:
        raise ValueError(f"car: expected 0..{spec.fleet.cars - 1}, got {car}")
    seed = car_seed(spec.seed, car)
    rng = np.random.default_rng(seed)
    tol = spec.tolerance
    spread = np.repeat([tol.Ks, tol.Bs, tol.mu, tol.Kt], 4)
    factors = 1.0 + spread * rng.uniform(-1.0, 1.0, 16)
    road_class = spec.learn.road_classes[int(rng.integers(len(spec.learn.road_classes)))]
    track_seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=2)]
    noise_seed = int(rng.integers(0, 2**31 - 1))
    vehicle, applied = built_vehicle(spec, factors, f"{spec.name}-car{car}")
    drive = drive_profiles(rng, spec.learn, spec.learn.duration_s, vehicle.a + vehicle.b)
    names = [*(f"Ks{i}" for i in range(1, 5)), *(f"Bs{i}" for i in range(1, 5))]
    names += [*(f"mu{i}" for i in range(1, 5)), *(f"Kt{i}" for i in range(1, 5))]
    fac = {n: float(f) for n, f in zip(names, factors, strict=True)}
    scenario, drive_desc = build_scenario(
        spec, f"{spec.name}-car{car}-learn", vehicle, drive, road_class, track_seeds, noise_seed, ()
    )
    params = {
        "car": car,
        "tolerance_factors": fac,
        "tolerance_applied": applied,
        "true": {c: float(v) for c, v in zip(COMPONENTS, (*vehicle.Ks, *vehicle.Bs), strict=True)},
        "learn_drive": {"road": {"class": road_class, "seeds": track_seeds}, "noise_seed": noise_seed, **drive_desc},
        "plant_features": dict(PLANT),
    }
    return CarDraw(car, seed, fac, vehicle, scenario, params)


def build_scenario(
    spec: FleetSpec,
    name: str,
    vehicle: VehicleParams,
    drive: Drive,
    road_class: str,
    track_seeds: list[int],
    noise_seed: int,
    faults: tuple[dict, ...],
    payloads: list[dict] | None = None,
) -> tuple[Scenario, dict]:
    """The plant scenario of a drive (as a TOML table, through the scenario loader: the plant's
    own schema and validation), and the drive's description for the records."""
    wheelbase = vehicle.a + vehicle.b
    inputs: dict = {}
    if PLANT["speed_profile"]:
        inputs["speed_profile"] = {"t_s": list(drive.speed_t), "mps": list(drive.speed_mps)}
        v0 = drive.speed_mps[0]
        steer_t, steer_v = drive.steer_t, drive.steer_rad
        events = list(drive.events)
    else:
        # degraded: a constant speed (the drive's mean), drag-balancing torque, steering events only,
        # their amplitudes recomputed at that speed
        v0 = drive.mean_speed
        drag = 0.5 * vehicle.rho * vehicle.Cx * vehicle.A * v0**2
        torque = drag * vehicle.R / 2.0
        inputs["motor_torque_nm"] = [torque, torque, 0.0, 0.0]
        steer_t, steer_v, events = _steering_at(drive, v0, wheelbase)
    inputs["steering"] = {"t_s": list(steer_t), "delta_rad": list(steer_v)}
    left, right = track_seeds
    if PLANT["roads_over_distance"]:
        roads = [{"kind": "iso8608", "class": road_class, "seed": s} for s in (left, right, left, right)]
    else:
        kw = {"kind": "iso8608", "class": road_class, "speed_mps": v0}
        delay = wheelbase / v0
        roads = [
            {**kw, "seed": left},
            {**kw, "seed": right},
            {**kw, "seed": left, "delay_s": delay},
            {**kw, "seed": right, "delay_s": delay},
        ]
    inputs["road"] = roads
    table = {
        "name": name,
        "duration_s": drive.duration_s,
        "seed": noise_seed,
        "vehicle": spec.vehicle,
        "initial_speed_mps": v0,
        "inputs": inputs,
        "faults": [dict(f) for f in faults],
        "sensors": {"noise": spec.sensors.noise},
    }
    if payloads and PLANT["payload"]:
        keys = ("mass_kg", "x_m", "y_m", "z_m", "Ixx", "Iyy", "Izz")
        table["payload"] = [{k: p[k] for k in keys} for p in payloads]
    scenario = scenario_from_table(table, name)
    scenario.validate(name)
    desc = {
        "duration_s": drive.duration_s,
        "speed_mps": {"min": float(min(drive.speed_mps)), "max": float(max(drive.speed_mps)), "mean": drive.mean_speed},
        "initial_speed_mps": v0,
        "events": events,
        "constant_speed": not PLANT["speed_profile"],
    }
    return scenario, desc


def _steering_at(drive: Drive, v: float, wheelbase: float):
    """The drive's steering events only, at the constant speed ``v`` (degraded plant)."""
    steer: list[tuple[float, float]] = [(0.0, 0.0)]
    kept = []
    for ev in drive.events:
        if ev["kind"] not in ("lane_change", "steady_turn"):
            continue
        t = ev["t_s"]
        delta = float(np.clip(math.copysign(wheelbase * ev["lateral_accel_mps2"] / v**2, ev["delta_rad"]), -0.3, 0.3))
        if ev["kind"] == "lane_change":
            tt = np.arange(0.0, ev["period_s"] + 1e-9, 1.0 / STEER_SAMPLES_HZ)
            steer += [(t + x, delta * math.sin(2 * math.pi * x / ev["period_s"])) for x in tt]
        else:
            hold = ev["held_s"]
            steer += [(t, 0.0), (t + 1.0, delta), (t + 1.0 + hold, delta), (t + 2.0 + hold, 0.0)]
        kept.append({**ev, "delta_rad": delta, "speed_mps": v})
    t_s, d = _strict([p[0] for p in steer], [p[1] for p in steer], drive.duration_s)
    return t_s, d, kept


@dataclass(frozen=True, slots=True)
class TripRun:
    """One trip: its scenario (with its payloads), the car the plant starts from (as built; loaded
    already on a plant without scenario payloads), and the JSON-able params."""

    index: int
    car: int
    trip: int
    seed: int
    scenario: Scenario
    vehicle: VehicleParams
    params: dict


def draw_payload(rng: np.random.Generator, cfg: PayloadDraw) -> list[dict]:
    """Six numbers for the mass and place, three per load position (always drawn)."""
    total = _u(rng, cfg.mass_kg)
    place = cfg.places[int(rng.integers(len(cfg.places)))]
    split = float(rng.uniform())
    pos = rng.uniform(size=(2, 2))
    shares = {"cabin": (1.0, 0.0), "boot": (0.0, 1.0), "both": (split, 1.0 - split)}[place]
    out = []
    for where, share, (rx, ry) in zip(("cabin", "boot"), shares, pos, strict=True):
        m = total * share
        if m <= 0.0:
            continue
        xr, yr = getattr(cfg, f"{where}_x_m"), getattr(cfg, f"{where}_y_m")
        ixx, iyy, izz = _box_inertia(m, getattr(cfg, f"{where}_box_m"))
        out.append(
            {
                "place": where,
                "mass_kg": float(m),
                "x_m": float(xr[0] + (xr[1] - xr[0]) * rx),
                "y_m": float(yr[0] + (yr[1] - yr[0]) * ry),
                "z_m": float(getattr(cfg, f"{where}_z_m")),
                "Ixx": ixx,
                "Iyy": iyy,
                "Izz": izz,
            }
        )
    return out


def draw_trip(spec: FleetSpec, index: int, car_draw: CarDraw | None = None) -> TripRun:
    """Trip ``index`` of the fleet: deterministic in (spec seed, car, trip of the car)."""
    if not 0 <= index < spec.n_runs:
        raise ValueError(f"trip index: expected 0..{spec.n_runs - 1}, got {index}")
    car, trip = spec.car_of(index)
    built = car_draw if car_draw is not None else draw_car(spec, car)
    component = spec.layout()[index]
    return _drive_run(spec, index, car, trip, trip_seed(spec.seed, car, trip), built, component)


def draw_follow_up(spec: FleetSpec, index: int, k: int, fault: dict, max_s: float, car_draw: CarDraw | None = None):
    """The car's k-th drive (k >= 1) after trip ``index``, its fault (``{"component",
    "change"}``) still there from the start: a new drive of its own seed
    (``SeedSequence([seed, 2, car, trip, k])``, so no other draw moves), at most ``max_s``
    long (and at least ``fault.min_duration_s``)."""
    if not 0 <= index < spec.n_runs or k < 1:
        raise ValueError(f"follow-up: expected a trip index 0..{spec.n_runs - 1} and k >= 1, got {index}, {k}")
    car, trip = spec.car_of(index)
    built = car_draw if car_draw is not None else draw_car(spec, car)
    seed = _seed63([spec.seed, 2, car, trip, k])
    return _drive_run(spec, index, car, trip, seed, built, fault["component"], persist=(fault["change"], max_s), k=k)


def _drive_run(
    spec: FleetSpec,
    index: int,
    car: int,
    trip: int,
    seed: int,
    built: CarDraw,
    component: str | None,
    persist: tuple[float, float] | None = None,
    k: int = 0,
) -> TripRun:
    """A drive of the car: every draw in a fixed order (module docstring). ``persist``:
    ``(change, max_s)`` of a fault already there at the start (a follow-up drive)."""
    rng = np.random.default_rng(seed)
    duration = round(_u(rng, spec.trip.duration_s), 3)
    if persist is not None:
        duration = round(min(duration, max(persist[1], spec.fault.min_duration_s)), 3)
    payloads = draw_payload(rng, spec.payload)
    road_class = spec.trip.road_classes[int(rng.integers(len(spec.trip.road_classes)))]
    track_seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=2)]
    noise_seed = int(rng.integers(0, 2**31 - 1))
    spring_size = math.exp(_u(rng, tuple(math.log(x) for x in spec.fault.spring_size)))
    damper_size = math.exp(_u(rng, tuple(math.log(x) for x in spec.fault.damper_size)))
    sign_draw = float(rng.uniform())
    onset = _u(rng, spec.fault.onset_s)
    drive = drive_profiles(rng, spec.trip, duration, built.vehicle.a + built.vehicle.b)

    faults: tuple[dict, ...] = ()
    change = None
    if component is not None:
        spring = component.startswith("Ks")
        size = spring_size if spring else damper_size
        loss = spec.fault.spring_loss_fraction if spring else spec.fault.damper_loss_fraction
        change = -size if sign_draw < loss else size
        onset = round(min(onset, duration - spec.fault.min_duration_s), 3)
        if persist is not None:  # the trip's fault, still there: from the first instant
            change, onset = persist[0], 0.0
        faults = ({"component": component, "change": change, "start_s": onset, "end_s": duration},)
    # the plant loads the scenario's payloads onto the car as built (or, degraded, the car comes loaded)
    vehicle = built.vehicle if PLANT["payload"] else composed_vehicle(built.vehicle, payloads)
    vehicle.validate(f"trip {index}: vehicle")
    name = f"{spec.name}-trip{index}" + (f"-follow{k}" if k else "")
    scenario, drive_desc = build_scenario(
        spec, name, built.vehicle, drive, road_class, track_seeds, noise_seed, faults, payloads
    )
    # a sensor fault on some component-healthy trips, from its own random stream (sensor_score.py)
    sensor = draw_sensor_fault(spec.sensor_fault, spec.seed, car, trip, duration, component is None)
    if sensor is not None:
        scenario = dataclasses.replace(
            scenario, sensor_faults=(plant_scenario.SensorFaultSpec(**scenario_fault(sensor)),)
        )
        scenario.validate(scenario.name)
    truth = payload_truth(built.vehicle, payloads)
    params = {
        "car": car,
        "trip": trip,
        "component": component,
        "change": change,
        "onset_s": onset if component else None,
        "end_s": duration if component else None,
        "duration_s": duration,
        "road": {"kind": "iso8608", "class": road_class, "seeds": track_seeds},
        "noise": spec.sensors.noise,
        "noise_seed": noise_seed,
        "payload": payloads,
        "load_truth": truth,
        "drive": drive_desc,
        # the run's "steering" group of the report: the manoeuvres this trip has
        "steering": {"kind": "+".join(sorted({e["kind"] for e in drive_desc["events"]})) or "cruise"},
        "speed_mps": drive_desc["speed_mps"]["mean"],
        "plant_features": dict(PLANT),
        "sensor_fault": sensor,
    }
    return TripRun(index, car, trip, seed, scenario, vehicle, params)
