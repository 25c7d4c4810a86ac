"""The ground-truth file of a plant run (``plant-sim run ... --truth PATH``, numpy ``.npz``).

One row per sample instant of the sensor grid (every 5 ms with the shipped DBC, i.e. the
timestamps of the emitted frames), N rows in all. Units SI; body frame ISO 8855 at the
sprung-mass CoM (x forward, y left, z up); corners 1..4 = FL FR RL RR.

=====================  ===========  =======================================================
array                  shape        meaning
=====================  ===========  =======================================================
``t``                  (N,)         sample time, s (= frame timestamps)
``state``              (N, 26)      plant state, columns ``state_names``
                                    (``plant_sim.model.STATE_NAMES``: X Y Z m, phi theta
                                    psi rad, vx vy vz m/s, wx wy wz rad/s, s_1..4 m,
                                    sd_1..4 m/s, om_1..4 rad/s, s_path m, e_int m)
``state_names``        (26,)        str
``input``              (N, 21)      plant input at t, columns ``input_names``: T_1..4 N m
                                    (scheduled motor torque; what the wheels got is
                                    out_MotorTorque_*), delta rad, zr_1..4 road height m
                                    (distance roads included), ks_change_1..4,
                                    bs_change_1..4 (relative, 0 = nominal), driver,
                                    v_target m/s, a_target m/s^2, drive_front
``input_names``        (21,)        str
``out_<NAME>``         (N,)|(N, 3)  exact output of ``plant_sim.model.outputs``; NAME is a
                                    DBC signal (SpringForce_FL N, WheelSpeedZ_FL m/s,
                                    BodyVx m/s, BodyRateX rad/s, BodyRoll rad,
                                    MotorTorque_FL N m, SteerAngle rad, ...) or an extra:
                                    SpringForceRate_* (exact dFs/dt, N/s),
                                    CompressionSpeed_* (exact sd = WheelSpeedZ - CornerSpeedZ,
                                    m/s), CornerSpeedZ_* (vz + y_i wx - x_i wy, m/s),
                                    DamperForce_* N, TyreLoad_* N, TyreForceLong_*/Lat_* N,
                                    WheelSpin_* rad/s, BodyYaw rad, AeroForceX N,
                                    BodyAccel (N, 3) = d/dt (vx, vy, vz) m/s^2,
                                    BodyAngAccel (N, 3) = d/dt (wx, wy, wz) rad/s^2,
                                    GravityBody (N, 3) body-frame gravity m/s^2
``output_names``       (n,)         the NAMEs above
``road_speed``         (N, 4)       vertical road speed under each wheel, m/s (a distance
                                    road: its slope times the path speed)
``fault_change``       (N, 8)       active relative change per component (scenario + bench),
                                    columns ``components`` = Ks1..Ks4, Bs1..Bs4
``components``         (8,)         str
``measured``           (N, 21)      what the frames carried (noise, bias, clipping,
                                    quantisation applied), columns ``measured_names``; a
                                    10 ms message carries every other row only
``measured_names``     (21,)        DBC signal names
``sigma``, ``bias``    (21,)        sensor noise 1-sigma and bias per ``measured_names``, SI
``bench_events``       (M, 4)       applied bench commands: t s, FI_Component (1..8, 0 =
                                    clear all), FI_Change, FI_Active
``params_array``       (57,)        ``VehicleParams.to_array()`` (layout ``plant_sim.params.P_*``)
``vehicle_json``       ()           the vehicle parameters as JSON (``VehicleParams`` fields)
``scenario_name``,     ()           str
``noise``
``dt``                 ()           integrator step, s
``sample_period``      ()           sensor grid period, s
``seed``               ()           sensor-noise seed
``format_version``     ()           1
=====================  ===========  =======================================================

:func:`load_truth` returns a :class:`Truth` with these as attributes plus helpers
(``state_of(name)``, ``input_of(name)``, ``output(name)``, ``measured_of(name)``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ecu_fdi.contract.config import from_table
from ecu_fdi.contract.errors import ConfigError, TraceError
from plant_sim.params import VehicleParams

FORMAT_VERSION = 1


@dataclass
class Truth:
    """Ground truth of one run (see the module docstring for every array and its unit)."""

    t: np.ndarray
    state: np.ndarray
    state_names: tuple[str, ...]
    input: np.ndarray
    input_names: tuple[str, ...]
    outputs: dict[str, np.ndarray]
    road_speed: np.ndarray
    fault_change: np.ndarray
    components: tuple[str, ...]
    measured: np.ndarray
    measured_names: tuple[str, ...]
    bench_events: np.ndarray
    scenario_name: str
    vehicle: VehicleParams
    params_array: np.ndarray
    dt: float
    sample_period: float
    seed: int
    noise: str
    sigma: dict[str, float] = field(default_factory=dict)
    bias: dict[str, float] = field(default_factory=dict)

    # ---- access by name --------------------------------------------------------------------
    def state_of(self, name: str) -> np.ndarray:
        return self.state[:, _index(self.state_names, name, "state")]

    def input_of(self, name: str) -> np.ndarray:
        return self.input[:, _index(self.input_names, name, "input")]

    def output(self, name: str) -> np.ndarray:
        try:
            return self.outputs[name]
        except KeyError:
            raise KeyError(f"truth: no output {name!r} (expected one of {', '.join(self.outputs)})") from None

    def measured_of(self, name: str) -> np.ndarray:
        return self.measured[:, _index(self.measured_names, name, "measured signal")]

    def fault_of(self, component: str) -> np.ndarray:
        """Active relative change of ``component`` (Ks1..Bs4) over time."""
        return self.fault_change[:, _index(self.components, component, "component")]

    def __len__(self) -> int:
        return len(self.t)

    # ---- file ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` file (uncompressed; ``path`` is used as given)."""
        path = Path(path)
        arrays = {
            "format_version": np.array(FORMAT_VERSION),
            "t": self.t,
            "state": self.state,
            "state_names": np.array(self.state_names),
            "input": self.input,
            "input_names": np.array(self.input_names),
            "output_names": np.array(list(self.outputs)),
            "road_speed": self.road_speed,
            "fault_change": self.fault_change,
            "components": np.array(self.components),
            "measured": self.measured,
            "measured_names": np.array(self.measured_names),
            "sigma": np.array([self.sigma.get(n, 0.0) for n in self.measured_names]),
            "bias": np.array([self.bias.get(n, 0.0) for n in self.measured_names]),
            "bench_events": self.bench_events,
            "params_array": self.params_array,
            "vehicle_json": np.array(json.dumps(dataclasses.asdict(self.vehicle))),
            "scenario_name": np.array(self.scenario_name),
            "noise": np.array(self.noise),
            "dt": np.array(self.dt),
            "sample_period": np.array(self.sample_period),
            "seed": np.array(self.seed),
        }
        arrays.update({f"out_{k}": v for k, v in self.outputs.items()})
        try:
            with open(path, "wb") as fh:
                np.savez(fh, **arrays)
        except OSError as exc:
            raise TraceError(f"{path}: cannot write truth file: {exc.strerror}") from None
        return path


def _index(names: tuple[str, ...], name: str, what: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"truth: no {what} {name!r} (expected one of {', '.join(names)})") from None


def load_truth(path: str | Path) -> Truth:
    """Read a truth file written by :meth:`Truth.save` (``plant-sim run --truth``)."""
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise TraceError(f"{path}: no such truth file") from None
    except (OSError, ValueError) as exc:
        raise TraceError(f"{path}: not a truth file (.npz): {exc}") from None
    with data:
        version = int(data["format_version"]) if "format_version" in data else None
        if version != FORMAT_VERSION:
            raise TraceError(f"{path}: expected truth format_version {FORMAT_VERSION}, got {version}")
        names = tuple(str(n) for n in data["measured_names"])
        vehicle_table = json.loads(str(data["vehicle_json"]))
        try:
            vehicle = from_table(VehicleParams, vehicle_table, f"{path}: vehicle_json")
        except ConfigError as exc:
            raise TraceError(str(exc)) from None
        return Truth(
            t=data["t"],
            state=data["state"],
            state_names=tuple(str(n) for n in data["state_names"]),
            input=data["input"],
            input_names=tuple(str(n) for n in data["input_names"]),
            outputs={str(n): data[f"out_{n}"] for n in data["output_names"]},
            road_speed=data["road_speed"],
            fault_change=data["fault_change"],
            components=tuple(str(n) for n in data["components"]),
            measured=data["measured"],
            measured_names=names,
            bench_events=data["bench_events"],
            scenario_name=str(data["scenario_name"]),
            vehicle=vehicle,
            params_array=data["params_array"],
            dt=float(data["dt"]),
            sample_period=float(data["sample_period"]),
            seed=int(data["seed"]),
            noise=str(data["noise"]),
            sigma=dict(zip(names, data["sigma"].tolist(), strict=True)),
            bias=dict(zip(names, data["bias"].tolist(), strict=True)),
        )
