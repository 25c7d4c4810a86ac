"""The pure fixed-step core of the diagnoser (``docs/architecture.md#pure-core``).

``DiagnoserCore.step(TickInput) -> TickOutput`` is one tick at the calibration's fixed
rate (default 200 Hz). It does no I/O, reads no clock and starts no thread; live
operation, offline replay and the tests all drive this same object.

One tick, in order::

    TickInput (latest valid samples, fresh/valid masks, node status)
      -> ResidualGenerator   matched-delay Kalman derivatives, Res1..Res7, sensitivities S
      -> Diagnostics         evaluation (adaptive thresholds, evidence over time),
                             isolation (signature matrix + identification), Dem (debounce,
                             UDS status bits), comm-loss and overrun monitors
      -> Transmitter         FDI_Status / FDI_DTC / FDI_Residual / FDI_BusStats frames,
                             counter and CRC
      -> TickOutput
"""

from __future__ import annotations

import numpy as np
from cantools.database.can import Database

from ecu_fdi.core.calibration import Calibration
from ecu_fdi.core.diagnostics import Diagnostics
from ecu_fdi.core.residuals import ResidualGenerator
from ecu_fdi.core.tick import TickInput, TickOutput
from ecu_fdi.core.tx import Transmitter


class DiagnoserCore:
    """Residuals, evaluation, DTC handling and output frames, one tick at a time."""

    def __init__(self, cal: Calibration, db: Database) -> None:
        self.cal = cal
        self.residuals = ResidualGenerator(cal)
        self.diagnostics = Diagnostics(cal)
        self.tx = Transmitter(db, cal.ecu.dt)
        self.states = self.tx.states  # EcuState values, from the DBC's value table
        self.tick = 0
        self.overruns = 0
        self._overrun_unreported = False
        self._pending: tuple = ()  # DTC events of a power cycle, sent with the next tick

    def power_cycle(self) -> None:
        """Power off and on (a gap in the trace): the operation cycle ends and the next
        starts, the filters and the evaluation restart; the Dem keeps its memory."""
        self.residuals.reset()
        self.diagnostics.reset()
        self._pending = self.diagnostics.dem.restart_operation_cycle()
        self.tick = 0

    def step(self, inp: TickInput) -> TickOutput:
        if inp.overrun:
            # Ticks were skipped: the running integrals and the filters assume one dt since
            # the previous tick, so their state no longer matches the signals. Restart them;
            # every residual is then unusable (its tests not completed) for [kalman].settle_s.
            self.residuals.reset()
        rs = self.residuals.step(inp.values, inp.fresh, inp.valid)
        d = self.diagnostics.step(rs.r, rs.S, rs.usable, rs.scale, inp.node_status, inp.overrun)
        events = d.events
        if self._pending:
            events, self._pending = self._pending + events, ()
        if inp.overrun:
            self.overruns += 1
            self._overrun_unreported = True  # shown in the next status frame, whichever tick it is
        states = self.states
        if self._overrun_unreported:
            state = states.OVERRUN
        elif not rs.usable.any():
            state = states.INIT if self.tick * self.cal.ecu.dt < self.cal.kalman.settle_s else states.DEGRADED
        elif not rs.usable.all():
            state = states.DEGRADED
        else:
            state = states.RUN
        active = self.diagnostics.active()
        frames = self.tx.step(
            self.tick,
            inp.t,
            residuals=rs.r,
            thresholds=d.thresholds,
            alarms=d.alarms,
            completed=d.completed,
            stats=d.stat,
            component_flags=self.diagnostics.component_flags(active),
            node_status=inp.node_status,
            ecu_state=state,
            overrun_count=self.overruns,
            events=events,
            active=active,
            rx_counts=inp.rx_counts,
            tx_failed=inp.tx_failed,
        )
        out = TickOutput(
            tick=self.tick,
            t=inp.t,
            residuals=np.array(rs.r),
            thresholds=np.array(d.thresholds),
            alarms=np.array(d.alarms),
            completed=np.array(d.completed),
            estimates=np.array(d.estimates),
            events=events,
            frames=tuple(frames),
        )
        if self.tx.status_due(self.tick):
            self._overrun_unreported = False
        self.tick += 1
        return out
