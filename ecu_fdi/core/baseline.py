"""The learned baseline of one car: what it is, where it came from, and when it may be used.

A *baseline* is the car's own spring rates, damper rates and body values (sprung mass,
roll and pitch inertia), learned from its healthy driving (``ecu_fdi.core.learning``),
with their relative 1-sigma uncertainties. It replaces the calibration's ``[vehicle]``
values and fills its ``[uncertainty]`` table (the thresholds then know what is still
uncertain). Pure: no file, no clock; the shell stores it (``ecu_fdi.shell.nvm``) and
writes learned calibrations (``ecu-fdi learn``).

A baseline carries the **calibration id** and the **software version** it was learned
with. It is used only with the same two: a calibration that changed (other thresholds,
another vehicle) or another software may read the same signals differently, so a stored
baseline that does not match is discarded at start-up, with DTC C1A41-56, never silently
(``docs/calibration.md#baseline-learning``).

The calibration id is ``NAME#HASH``: the calibration's name and the first 12 hex digits of
the SHA-256 of its canonical TOML text (:func:`ecu_fdi.contract.config.dump_toml` of every
table but ``[baseline]``, ``[uncertainty]`` and the learned ``[vehicle]`` values, which
learning itself changes). So the id does not depend on comments, key order or the float
spelling of the file, and a learned calibration has the id of the one it was learned from.

With a ``[vehicle.damper]`` shape the baseline also holds each damper's learned slopes
(``Baseline.shape``; the knees are the calibration's, part of its id). A stored record
without them (learned before dampers had shapes, or with a linear calibration) still
loads: the calibration's own shape is then kept.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

from ecu_fdi.contract.config import dump_toml, to_table
from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.core.calibration import SHAPE_SLOPES, BaselineInfo, BaselineNominal, Calibration, UncertaintyConfig

#: the vehicle values a baseline replaces (the rest of ``[vehicle]`` is geometry: not learned)
LEARNED_VEHICLE_KEYS = ("Ks", "Bs", "m", "Ixx", "Iyy")
#: the parameters of a baseline, in the order of the learning's progress and results
PARAMETERS = (*COMPONENTS, "m", "Ixx", "Iyy")


def calibration_id(cal: Calibration) -> str:
    """``NAME#HASH`` of a calibration, the same before and after learning (module docstring)."""
    if cal.baseline is not None:
        # a learned calibration: its id is the one it was learned from
        return cal.baseline.calibration_id
    table = to_table(cal)
    for key in ("baseline", "uncertainty"):
        table.pop(key, None)
    vehicle = dict(table.get("vehicle", {}))
    for key in LEARNED_VEHICLE_KEYS:
        vehicle.pop(key, None)
    if "damper" in vehicle:
        # the damper's knees are design data (in the id), its slopes are learned (not)
        vehicle["damper"] = {k: v for k, v in vehicle["damper"].items() if k not in SHAPE_SLOPES}
    table["vehicle"] = vehicle
    digest = hashlib.sha256(dump_toml(table).encode()).hexdigest()[:12]
    return f"{cal.name}#{digest}"


@dataclass(frozen=True, slots=True)
class Baseline:
    """A learned baseline: absolute values and relative 1-sigma of :data:`PARAMETERS`."""

    values: dict[str, float]  # Ks1..Ks4 (N/m), Bs1..Bs4 (N s/m), m (kg), Ixx, Iyy (kg m^2)
    sigma: dict[str, float]  # relative 1-sigma of each
    calibration_id: str
    software_version: str
    learned_from: tuple[str, ...] = ()  # the traces (offline) or "online" (the live ECU)
    # with a damper shape: slope name (calibration.SHAPE_SLOPES) -> 4 values, relative to the learned Bs
    shape: dict[str, tuple[float, float, float, float]] | None = None

    def to_record(self) -> dict:
        """A JSON-able record (what non-volatile memory holds)."""
        record = {
            "values": {k: float(self.values[k]) for k in PARAMETERS},
            "sigma": {k: float(self.sigma[k]) for k in PARAMETERS},
            "calibration_id": self.calibration_id,
            "software_version": self.software_version,
            "learned_from": list(self.learned_from),
        }
        if self.shape is not None:
            record["damper_shape"] = {k: [float(e) for e in self.shape[k]] for k in SHAPE_SLOPES}
        return record

    @classmethod
    def from_record(cls, record: dict) -> Baseline:
        """Inverse of :meth:`to_record`; a record that does not fit is a ConfigError saying what."""
        try:
            values = {k: float(record["values"][k]) for k in PARAMETERS}
            sigma = {k: float(record["sigma"][k]) for k in PARAMETERS}
            cid, version = str(record["calibration_id"]), str(record["software_version"])
            learned_from = tuple(str(s) for s in record.get("learned_from", ()))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(
                f"baseline record: expected values and sigma of {', '.join(PARAMETERS)}, "
                f"calibration_id and software_version, got a record without {exc}"
            ) from None
        bad = [k for k in PARAMETERS if not values[k] > 0.0 or not 0.0 <= sigma[k] < 0.5]
        if bad:
            raise ConfigError(f"baseline record: expected values > 0 and sigma 0..0.5, got {', '.join(bad)} outside")
        shape = None
        if record.get("damper_shape") is not None:  # absent in a record of a linear damper model
            try:
                shape = {k: tuple(float(e) for e in record["damper_shape"][k]) for k in SHAPE_SLOPES}
            except (KeyError, TypeError, ValueError) as exc:
                raise ConfigError(
                    f"baseline record: expected damper_shape with {', '.join(SHAPE_SLOPES)}, got one without {exc}"
                ) from None
            if any(len(v) != 4 or not all(0.0 < e <= 5.0 for e in v) for v in shape.values()):
                raise ConfigError("baseline record: expected damper_shape slopes of 4 corners in (0, 5]")
        return cls(values, sigma, cid, version, learned_from, shape)

    def mismatch(self, cal: Calibration, software_version: str) -> str | None:
        """Why this baseline may not be used with ``cal`` and this software, or None."""
        reasons = []
        cid = calibration_id(cal)
        if self.calibration_id != cid:
            reasons.append(f"learned with calibration {self.calibration_id}, running {cid}")
        if self.software_version != software_version:
            reasons.append(f"learned with software {self.software_version}, running {software_version}")
        return "; ".join(reasons) or None


def apply_baseline(cal: Calibration, baseline: Baseline) -> Calibration:
    """``cal`` with the baseline's values in ``[vehicle]``, its sigmas in ``[uncertainty]`` and
    its origin in ``[baseline]`` (the nominal values kept there, for a later discard)."""
    v = cal.vehicle
    nominal = (
        cal.baseline.nominal
        if cal.baseline is not None
        else BaselineNominal(Ks=tuple(v.Ks), Bs=tuple(v.Bs), m=v.m, Ixx=v.Ixx, Iyy=v.Iyy, damper=v.damper)
    )
    b = baseline.values
    damper = v.damper
    if baseline.shape is not None:
        if damper is None:
            raise ConfigError("baseline: it holds a damper shape, the calibration has no [vehicle.damper]")
        damper = dataclasses.replace(damper, **{k: tuple(baseline.shape[k]) for k in SHAPE_SLOPES})
    vehicle = dataclasses.replace(
        v,
        Ks=tuple(b[f"Ks{i}"] for i in range(1, 5)),
        Bs=tuple(b[f"Bs{i}"] for i in range(1, 5)),
        m=b["m"],
        Ixx=b["Ixx"],
        Iyy=b["Iyy"],
        damper=damper,
    )
    s = baseline.sigma
    uncertainty = dataclasses.replace(
        cal.uncertainty,
        Ks=tuple(s[f"Ks{i}"] for i in range(1, 5)),
        Bs=tuple(s[f"Bs{i}"] for i in range(1, 5)),
        m=s["m"],
        Ixx=s["Ixx"],
        Iyy=s["Iyy"],
    )
    info = BaselineInfo(
        calibration_id=baseline.calibration_id,
        software_version=baseline.software_version,
        nominal=nominal,
        learned_from=tuple(baseline.learned_from),
    )
    vehicle.validate("vehicle")
    uncertainty.validate("uncertainty")
    return dataclasses.replace(cal, vehicle=vehicle, uncertainty=uncertainty, baseline=info)


def discard_baseline(cal: Calibration) -> Calibration:
    """``cal`` back on its nominal vehicle values (a learned calibration whose baseline may not
    be used): ``[vehicle]`` from ``[baseline.nominal]``, no uncertainty table, no ``[baseline]``."""
    if cal.baseline is None:
        return cal
    n = cal.baseline.nominal
    damper = n.damper if n.damper is not None else cal.vehicle.damper
    vehicle = dataclasses.replace(
        cal.vehicle, Ks=tuple(n.Ks), Bs=tuple(n.Bs), m=n.m, Ixx=n.Ixx, Iyy=n.Iyy, damper=damper
    )
    return dataclasses.replace(cal, vehicle=vehicle, uncertainty=UncertaintyConfig(), baseline=None)


def baseline_of(cal: Calibration) -> Baseline | None:
    """The baseline a learned calibration holds (None for a calibration never learned)."""
    if cal.baseline is None:
        return None
    v, u = cal.vehicle, cal.uncertainty
    values = {**{f"Ks{i + 1}": k for i, k in enumerate(v.Ks)}, **{f"Bs{i + 1}": b for i, b in enumerate(v.Bs)}}
    values.update(m=v.m, Ixx=v.Ixx, Iyy=v.Iyy)
    sigma = {**{f"Ks{i + 1}": k for i, k in enumerate(u.Ks)}, **{f"Bs{i + 1}": b for i, b in enumerate(u.Bs)}}
    sigma.update(m=u.m, Ixx=u.Ixx, Iyy=u.Iyy)
    info = cal.baseline
    shape = None if v.damper is None else {k: tuple(getattr(v.damper, k)) for k in SHAPE_SLOPES}
    return Baseline(values, sigma, info.calibration_id, info.software_version, tuple(info.learned_from), shape)
