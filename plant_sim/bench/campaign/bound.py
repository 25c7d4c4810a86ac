"""The bound a run's detection delay is measured against: Lorden's, from the run's own information.

For a faulty run the bench knows what the ECU cannot: the component, its true change
``theta`` relative to the ECU's calibration, and the onset. The Fisher information of that
component's relative change, gathered since the onset from this run's regressors and the
residuals' whitened noise model, is what the ECU's sequential tests accumulate
(``ecu_fdi.core.sequential.SequentialTests.info_total``: ``sum w x^2 / (gamma nu)`` over
the component's residuals). No detector with the ECU's false-alarm rate can, in the worst
case over change times, detect a change of ``theta`` before the information reaches

    theta^2 I(t) / 2 >= ln ARL0            (Lorden 1971; ARL0 in decision blocks)

so ``bound_s``, the first time after onset at which it does, is the shortest delay the data
allowed, and ``ECU delay / bound_s`` the ECU's efficiency (1 = optimal). The ECU pays on top
of the bound for its union over 64 hypotheses (``ln 64`` in the threshold), for isolating as
well as detecting, for a change between two sizes of its grid and for the uncertainty it
allows for, and its decisions come once per block. ``docs/campaigns.md#the-bound``.

:class:`InfoProbe` reads the information off the ECU's evaluator at every tick (the
in-process campaign runs have the ECU object; a bench on a bus would not), as a side
channel of the bench, not of the ECU's outputs.
"""

from __future__ import annotations

import math

from ecu_fdi.contract.names import COMPONENTS
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.core.tick import TickOutput


class InfoProbe:
    """The information about ``component``'s change since ``onset_s``, and Lorden's bound for
    a change of ``theta``. Pass :meth:`on_tick` to ``replay(..., on_tick=)``."""

    def __init__(self, ecu: Ecu, component: str, theta: float, onset_s: float) -> None:
        self.ecu = ecu
        self.k = COMPONENTS.index(component)
        self.theta = float(theta)
        self.onset_s = float(onset_s)
        self.total = 0.0  # information since the start of the run (across evaluator rebuilds)
        self._last: float | None = None
        self._last_seq = None
        self.at_onset: float | None = None
        self.bound_s: float | None = None
        self.level: float | None = None  # ln ARL0 of the ECU's design (decision blocks)
        self.info_since: float = 0.0

    def on_tick(self, out: TickOutput) -> None:
        seq = self.ecu.core.diagnostics.evaluator.seq
        if seq is None:
            return
        if self.level is None:
            self.level = math.log(seq.arl0_blocks)
        value = float(seq.info_total[self.k])
        if seq is not self._last_seq or self._last is None or value < self._last:
            self._last = 0.0  # a new evaluator (an adopted calibration, a power cycle): it starts from 0
            self._last_seq = seq
        self.total += value - self._last
        self._last = value
        if out.t < self.onset_s:
            return
        if self.at_onset is None:
            self.at_onset = self.total
        self.info_since = self.total - self.at_onset
        if self.bound_s is None and 0.5 * self.theta * self.theta * self.info_since >= self.level:
            self.bound_s = out.t - self.onset_s

    def result(self, delay_s: float | None) -> dict:
        """The run's bound and, if the ECU detected it (``delay_s``), its efficiency."""
        eff = None
        if delay_s is not None and self.bound_s is not None and self.bound_s > 0.0:
            eff = delay_s / self.bound_s
        return {
            "theta": self.theta,
            "ln_arl0": self.level,
            "info_since_onset": self.info_since,
            "bound_s": self.bound_s,
            "efficiency": eff,
        }
