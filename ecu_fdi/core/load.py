"""The load of each trip: sprung mass, CoG shift and inertias from the spring forces.

A payload changes m, the CoG, h and the inertias, and the damper residuals carry a wrong
body as a damper's signature (``docs/method.md#fault-signature-matrix``). So from each
start the :class:`LoadEstimator` measures the body over ``[load].window_s`` of data,
standing or driving, and hands the diagnoser a loaded :class:`VehicleNominal`.

The body's equations integrated over a sub-window need no derivative filter
(``docs/method.md#load-of-each-trip``): with the suspension forces F_i = Fs_i + Bs_i v_i
at the corners (x_i, y_i) of the base vehicle, relative to the base CoM, and the loaded
CoM at (dx, dy),

    int sum F_i             =  m [dvz + int (wx vy - wy vx + g cos(phi) cos(theta))]
    int sum (y_i - dy) F_i  =  int Tx'      (roll moment about the loaded CoM)
    -int sum (x_i - dx) F_i =  int Ty'      (pitch moment)

where ``d`` is the change over the sub-window and Tx', Ty' are the generalised forces of
``ecu_fdi.core.residuals.generalised_forces`` (their derivative terms integrate exactly
to changes of the measured rates and velocities). The first gives m, the others dy and
dx, with h and the inertias of the loaded body taken from the current estimate (three
passes). The inertias come from the parallel-axis theorem with the payload m - m_base
at the estimated CoG shift and an assumed height (``[load].payload_height_m``); its own
inertia is unknown and counted only in the 1-sigma. Each 1-sigma is the scatter of the
sub-windows' estimates over sqrt(n), with a floor for the sensors' calibration and the
effect of the assumed payload height added.

Pure: no I/O, no clock. Channels in ``ecu_fdi.contract.names.CHANNELS`` order.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ecu_fdi.core.calibration import Calibration, VehicleNominal

#: relative 1-sigma floor of the mass (spring-force sensor calibration, quantisation)
MASS_SIGMA_FLOOR = 0.001
#: 1-sigma floor of the CoG position, m (corner positions, sensor calibration)
COG_SIGMA_FLOOR = 0.002

# per-tick integrands (trapezoid over a sub-window) and states whose change is integrated exactly
_F, _YF, _XF, _AZT, _GZ, _AYT, _GY, _AXT, _GX, _WYWZ, _WZWX, _FA, _T = range(13)
_N_INT = 13
_VX, _VY, _VZ, _WX, _WY = range(5)


@dataclass(frozen=True, slots=True)
class LoadEstimate:
    """The loaded body of one trip and its 1-sigma (SI; CoG shift relative to the base CoM)."""

    m: float  # sprung mass, kg
    x_cg: float  # CoG shift forward of the base CoM, m
    y_cg: float  # CoG shift to the left, m
    h: float  # CoG height above the ground, m
    Ixx: float  # inertias about the loaded CoM, kg m^2
    Iyy: float
    Izz: float
    m_sigma: float
    x_sigma: float
    y_sigma: float
    h_sigma: float
    Ixx_sigma: float
    Iyy_sigma: float
    Izz_sigma: float
    payload: float  # m - m_base, kg
    samples: int  # sub-windows used

    def relative_body_sigma(self) -> np.ndarray:
        """(3,) relative 1-sigma of m, Ixx, Iyy (the residuals' body parameters)."""
        return np.array([self.m_sigma / self.m, self.Ixx_sigma / self.Ixx, self.Iyy_sigma / self.Iyy])


class LoadEstimator:
    """Each trip's load from the spring forces (see the module docstring).

    ``step(values, valid)`` once per tick from the start; ``ready`` once ``[load].window_s``
    of valid sub-windows are in; then ``estimate`` and :meth:`vehicle` hold for the trip
    (further steps are ignored until :meth:`reset`).
    """

    def __init__(self, cal: Calibration, base: VehicleNominal) -> None:
        self.cfg = cal.load
        self.base = base
        self.dt = cal.ecu.dt
        self.n_sub = max(2, int(round(self.cfg.sub_window_s / self.dt)))  # ticks per sub-window
        self.n_needed = max(2, int(math.ceil(self.cfg.window_s / self.cfg.sub_window_s - 1e-9)))
        self.max_bad = int(self.cfg.max_gap_s / self.dt + 1e-9)
        xy = np.array(base.corner_xy)
        self._x, self._y = xy[:, 0].copy(), xy[:, 1].copy()
        self._Bs = np.asarray(base.Bs, dtype=float)
        self._ka = 0.5 * base.rho * base.Cx * base.A
        self.reset()

    def reset(self) -> None:
        """Start afresh (a new trip: each power cycle)."""
        self._rows: list[np.ndarray] = []  # per closed sub-window: integrals (13) and changes (5)
        self._k = 0
        self._bad = 0
        self._acc = np.zeros(_N_INT)
        self._first: np.ndarray | None = None
        self._last_q = np.zeros(_N_INT)
        self._s0 = np.zeros(5)
        self._s_last = np.zeros(5)
        self.ready = False
        self.estimate: LoadEstimate | None = None

    # -- per tick ------------------------------------------------------------------------

    def step(self, values: np.ndarray, valid: np.ndarray) -> None:
        if self.ready:
            return
        vals = np.asarray(values, dtype=float)
        ok = bool(np.all(valid)) and bool(np.isfinite(vals).all())
        if not ok:
            self._bad += 1
            if self._bad > self.max_bad:
                self._restart_sub()
            return
        q, s = self._integrands(vals)
        if self._first is None:
            self._first = q
            self._s0 = s
            self._acc[:] = q
            self._k = 1
            return
        self._acc += q
        self._last_q = q
        self._s_last = s
        self._k += 1
        if self._k > self.n_sub:  # n_sub intervals: close the sub-window, the last sample opens the next
            trap = self.dt * (self._acc - 0.5 * (self._first + q))
            self._rows.append(np.concatenate([trap, s - self._s0]))
            self._first = q
            self._s0 = s
            self._acc = q.copy()
            self._k = 1
            self._bad = 0
            if len(self._rows) >= self.n_needed:
                self.estimate = self._solve()
                self.ready = True

    def _restart_sub(self) -> None:
        self._first = None
        self._k = 0
        self._bad = 0

    def _integrands(self, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (fs1, fs2, fs3, fs4, mu1, mu2, mu3, mu4, vx, vy, vz, wx, wy, wz, ph, th, t1, t2, t3, t4) = vals.tolist()
        x, y, Bs, g = self._x, self._y, self._Bs, self.base.g
        fs = np.array([fs1, fs2, fs3, fs4])
        mu = np.array([mu1, mu2, mu3, mu4])
        # suspension force per corner: the spring's, measured, and the damper's from the compression speed
        F = fs + Bs * (mu - (vz + y * wx - x * wy))
        cth = math.cos(th)
        q = np.array(
            [
                F.sum(),
                float(y @ F),
                float(x @ F),
                wx * vy - wy * vx,
                g * math.cos(ph) * cth,
                wz * vx - wx * vz,
                g * math.sin(ph) * cth,
                wy * vz - wz * vy,
                g * math.sin(th),
                wy * wz,
                wz * wx,
                self._ka * vx * abs(vx),
                t1 + t2 + t3 + t4,
            ]
        )
        return q, np.array([vx, vy, vz, wx, wy])

    # -- the estimate ----------------------------------------------------------------------

    def _body(self, m: float, dx: float, dy: float, z_p: float) -> tuple[float, float, float, float]:
        """h, Ixx, Iyy, Izz of the base body plus the payload m - m_base (a point at the height z_p)."""
        b = self.base
        mp = m - b.m
        if mp < self.cfg.min_payload_kg:
            return b.h, b.Ixx, b.Iyy, b.Izz
        # payload position relative to the base CoM: the CoG shift is its first moment over m
        px, py, pz = dx * m / mp, dy * m / mp, z_p - b.h
        dz = mp * pz / m
        Ixx = b.Ixx + b.m * (dy**2 + dz**2) + mp * ((py - dy) ** 2 + (pz - dz) ** 2)
        Iyy = b.Iyy + b.m * (dx**2 + dz**2) + mp * ((px - dx) ** 2 + (pz - dz) ** 2)
        Izz = b.Izz + b.m * (dx**2 + dy**2) + mp * ((px - dx) ** 2 + (py - dy) ** 2)
        return b.h + dz, Ixx, Iyy, Izz

    def _fit(self, rows: np.ndarray, z_p: float, passes: int = 3) -> tuple[float, float, float]:
        """m, dx, dy pooled over ``rows`` (sub-windows' integrals), h and inertias from the estimate."""
        b = self.base
        J, D = rows[:, :_N_INT].sum(axis=0), rows[:, _N_INT:].sum(axis=0)
        m = J[_F] / (D[_VZ] + J[_AZT] + J[_GZ])
        dx = dy = 0.0
        for _ in range(passes):
            h, Ixx, Iyy, Izz = self._body(m, dx, dy, z_p)
            # integrated roll and pitch generalised forces of the loaded body
            roll = Ixx * D[_WX] + (Izz - Iyy) * J[_WYWZ] - h * m * (D[_VY] + J[_AYT] + J[_GY])
            pitch = (
                Iyy * D[_WY] + (Ixx - Izz) * J[_WZWX] + (h - b.R) * (m * (D[_VX] + J[_AXT] - J[_GX]) + J[_FA]) + J[_T]
            )
            dy = (J[_YF] - roll) / J[_F]
            dx = (J[_XF] + pitch) / J[_F]
        return float(m), float(dx), float(dy)

    def _solve(self) -> LoadEstimate:
        cfg, b = self.cfg, self.base
        rows = np.array(self._rows)
        z_p = cfg.payload_height_m
        m, dx, dy = self._fit(rows, z_p)
        # scatter of the sub-windows' own estimates
        each = np.array([self._fit(r[None, :], z_p) for r in rows])
        n = len(rows)
        se = each.std(axis=0, ddof=1) / math.sqrt(n)
        # the assumed payload height moves h, and through it the moments (roll angle, acceleration)
        dz_h = cfg.payload_height_sigma_m
        alt = self._fit(rows, z_p + dz_h) if dz_h > 0 else (m, dx, dy)
        m_sig = math.hypot(se[0], MASS_SIGMA_FLOOR * m)
        x_sig = math.hypot(math.hypot(se[1], COG_SIGMA_FLOOR), alt[1] - dx)
        y_sig = math.hypot(math.hypot(se[2], COG_SIGMA_FLOOR), alt[2] - dy)
        h, Ixx, Iyy, Izz = self._body(m, dx, dy, z_p)
        # inertia 1-sigma: the payload height, the CoG's own sigma, the payload's own extent
        mp = max(m - b.m, 0.0)
        h2, Ixx2, Iyy2, Izz2 = self._body(m, dx, dy, z_p + dz_h)
        own = mp * cfg.payload_radius_m**2
        dIx = self._body(m, dx, dy + y_sig, z_p)[1] - Ixx
        dIy = self._body(m, dx + x_sig, dy, z_p)[2] - Iyy
        dIz = math.hypot(self._body(m, dx + x_sig, dy, z_p)[3] - Izz, self._body(m, dx, dy + y_sig, z_p)[3] - Izz)
        # the base inertias' own uncertainty is the calibration's ([uncertainty]); not added here
        return LoadEstimate(
            m=m,
            x_cg=dx,
            y_cg=dy,
            h=h,
            Ixx=Ixx,
            Iyy=Iyy,
            Izz=Izz,
            m_sigma=m_sig,
            x_sigma=x_sig,
            y_sigma=y_sig,
            h_sigma=abs(h2 - h),
            Ixx_sigma=math.sqrt((Ixx2 - Ixx) ** 2 + own**2 + dIx**2),
            Iyy_sigma=math.sqrt((Iyy2 - Iyy) ** 2 + own**2 + dIy**2),
            Izz_sigma=math.sqrt((Izz2 - Izz) ** 2 + own**2 + dIz**2),
            payload=m - b.m,
            samples=n,
        )

    def vehicle(self) -> VehicleNominal:
        """The loaded body for the residuals: m, inertias, h, and a, b, c, d moved by the CoG shift."""
        if self.estimate is None:
            raise RuntimeError("LoadEstimator.vehicle: no estimate yet (ready is False)")
        return loaded_vehicle(self.base, self.estimate)


def loaded_vehicle(base: VehicleNominal, est: LoadEstimate) -> VehicleNominal:
    """``base`` with the body of ``est`` (corners measured from the loaded CoM)."""
    return dataclasses.replace(
        base,
        m=est.m,
        Ixx=est.Ixx,
        Iyy=est.Iyy,
        Izz=est.Izz,
        h=est.h,
        a=base.a - est.x_cg,
        b=base.b + est.x_cg,
        c=base.c - est.y_cg,
        d=base.d + est.y_cg,
    )
