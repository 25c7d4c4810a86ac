"""The diagnoser's calibration: its own data, separate from the plant's truth.

A calibration is a TOML file validated on load (``ecu_fdi/calibrations/default.toml``
describes the default vehicle, READING set A). Each table maps to one frozen dataclass
below; the module that uses a table owns its dataclass's fields and their meaning:

===============  ======================  ==========================================
table            dataclass               used by
===============  ======================  ==========================================
``[ecu]``        :class:`EcuConfig`      core (rate), shell
``[vehicle]``    :class:`VehicleNominal` residuals (nominal body and suspension)
``[sensors]``    :class:`SensorConfig`   residuals/evaluation (noise for thresholds)
``[kalman]``     :class:`KalmanConfig`   kalman (derivative filter design)
``[rx]``         :class:`RxConfig`       rx (timeouts, E2E state machine)
``[evaluation]`` :class:`EvalConfig`     evaluation (tests, thresholds, identification)
``[dem]``        :class:`DemConfig`      dem (debouncing, DTC status handling)
===============  ======================  ==========================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ecu_fdi.config import from_table, read_toml, require

DEFAULT_CALIBRATION = Path(__file__).resolve().parent / "calibrations" / "default.toml"


@dataclass(frozen=True, slots=True)
class EcuConfig:
    rate_hz: float = 200.0  # fixed step of the core

    def validate(self, where: str) -> None:
        require(10.0 <= self.rate_hz <= 10_000.0, f"{where}.rate_hz", f"expected 10..10000 Hz, got {self.rate_hz}")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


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

    def validate(self, where: str) -> None:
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
    """Design of the constant-acceleration derivative filter (owned by ecu_fdi.kalman)."""

    # Placeholder fields, refined by the kalman module's owner.
    bandwidth_hz: float = 8.0


@dataclass(frozen=True, slots=True)
class RxConfig:
    """Receive path: timeouts and the AUTOSAR E2E state machine (owned by ecu_fdi.rx)."""

    timeout_cycles: float = 4.0  # a message times out after this many DBC cycle times


@dataclass(frozen=True, slots=True)
class EvalConfig:
    """Residual evaluation, isolation and identification (owned by ecu_fdi.evaluation)."""

    window_s: float = 0.25


@dataclass(frozen=True, slots=True)
class DemConfig:
    """Dem-style debouncing and DTC status handling (owned by ecu_fdi.dem)."""

    confirm_ticks: int = 10


@dataclass(frozen=True, slots=True)
class Calibration:
    ecu: EcuConfig
    vehicle: VehicleNominal
    sensors: SensorConfig = field(default_factory=SensorConfig)
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    rx: RxConfig = field(default_factory=RxConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    dem: DemConfig = field(default_factory=DemConfig)
    name: str = "calibration"


def load_calibration(path: str | Path | None = None) -> Calibration:
    """Load and validate a calibration TOML (default: the shipped one)."""
    path = Path(path) if path is not None else DEFAULT_CALIBRATION
    return from_table(Calibration, read_toml(path), f"{path}:")
