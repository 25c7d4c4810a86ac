"""The life cycle of the car's baseline inside the core: commands, decisions, what the bus hears.

``FDI_LearnRequest`` (the bench's command frame; a UDS routine later) drives it, one
command per frame, acted on at the next tick:

=================  ===============================================================
``Start``          learn from now on (forgets a learning in progress): LEARNING
``Stop``           finish: every spring and damper identified and every learned value
                   within the production tolerance of the nominal one -> the baseline is
                   *adopted* (the diagnosis uses it from the next tick, the shell stores
                   it): DONE; some parameter short of information -> INSUFFICIENT
                   (nothing adopted; :attr:`message` says what driving is missing); a
                   value beyond the tolerance -> IMPLAUSIBLE (nothing adopted, DTC
                   C1A40-64 fails: the car is worn, it is not its own reference)
``Abort``          drop what was gathered: ABORTED
``ClearBaseline``  forget the learned baseline: back to the calibration's values, the
                   shell erases the stored one
=================  ===============================================================

``LS_Baseline`` says which values are in use: CALIBRATION, LEARNED (adopted now or
loaded from non-volatile memory at start-up) or DISCARDED (a stored baseline did not
match the running calibration or software: DTC C1A41-56 fails until a baseline is adopted
or cleared; its test is completed only where the shell checked a stored baseline: with
``--nvm`` or a learned calibration). The decisions are pure; :attr:`BaselineControl.to_store` and
:attr:`to_erase` tell the shell what to write (``ecu_fdi.shell.nvm``).
"""

from __future__ import annotations

import numpy as np
from cantools.database.can import Database

from ecu_fdi.contract.cli import version as software_version
from ecu_fdi.core.baseline import PARAMETERS, Baseline, apply_baseline, calibration_id, discard_baseline
from ecu_fdi.core.calibration import SHAPE_SLOPES, Calibration
from ecu_fdi.core.dem import TestResult
from ecu_fdi.core.learning import LearnResult, implausible
from ecu_fdi.core.tx import LearnView, value_table

#: the command message and its signal (``FDI_LearnRequest.LR_Command``)
COMMAND_MESSAGE, COMMAND_SIGNAL = "FDI_LearnRequest", "LR_Command"


def baseline_from_result(result: LearnResult, cal: Calibration, version: str, learned_from=("online",)) -> Baseline:
    """The :class:`Baseline` a complete learning gives, learned against ``cal``."""
    v = result.vehicle(cal.vehicle)
    values = {
        **{f"Ks{i + 1}": float(k) for i, k in enumerate(v.Ks)},
        **{f"Bs{i + 1}": float(b) for i, b in enumerate(v.Bs)},
    }
    values.update(m=float(v.m), Ixx=float(v.Ixx), Iyy=float(v.Iyy))
    unc = result.uncertainty()
    sigma = {**{f"Ks{i + 1}": s for i, s in enumerate(unc["Ks"])}, **{f"Bs{i + 1}": s for i, s in enumerate(unc["Bs"])}}
    sigma.update({k: float(unc[k]) for k in ("m", "Ixx", "Iyy")})
    shape = None
    if result.shape is not None and v.damper is not None:  # the learned characteristic of each damper
        shape = {k: tuple(float(e) for e in getattr(v.damper, k)) for k in SHAPE_SLOPES}
    return Baseline(values, sigma, calibration_id(cal), version, tuple(learned_from), shape)


class BaselineControl:
    """Learning commands and decisions for a :class:`~ecu_fdi.core.diagnoser.DiagnoserCore`.

    ``source`` and ``discarded`` describe the start-up (the shell resolved the stored
    baseline: ``ecu_fdi.shell.startup``).
    """

    def __init__(
        self,
        cal: Calibration,
        db: Database,
        source: str = "CALIBRATION",
        discarded: str | None = None,
        version: str | None = None,
        checked: bool = False,
    ) -> None:
        self.cal = cal  # what the diagnosis runs on (the adopted baseline's values once adopted)
        self.nominal = discard_baseline(cal)  # the calibration's own values: the tolerance's reference
        self.version = version or software_version()
        # the DBC's value tables: LS_State and LS_Baseline values by name, LR_Command names by value
        self._choices = value_table(db, "FDI_LearnStatus", "LS_State")
        self._sources = value_table(db, "FDI_LearnStatus", "LS_Baseline")
        self._commands = {v: k for k, v in value_table(db, COMMAND_MESSAGE, COMMAND_SIGNAL).items()}
        self.state = "IDLE"
        self.source = "DISCARDED" if discarded else source
        self.discarded_reason = discarded
        self.message = discarded or ""
        self.result: LearnResult | None = None  # of the last finished learning
        self.refused: list[str] = []  # its implausible values, if it was refused
        self.to_store: Baseline | None = None  # adopted this tick: the shell stores it
        self.to_erase = False  # cleared this tick: the shell erases the stored one
        self._progress = np.zeros(len(PARAMETERS))
        # DTC results: C1A40-64 not completed until a learning finishes; C1A41-56 completed when the
        # shell checked a stored (or a learned calibration's) baseline: failed if it discarded it
        self.implausible_result = int(TestResult.NOT_COMPLETED)
        if discarded:
            self.discarded_result = int(TestResult.FAILED)
        else:
            self.discarded_result = int(TestResult.PASSED if checked else TestResult.NOT_COMPLETED)

    # -- the commands ------------------------------------------------------------------

    def command(self, core, raw: int) -> None:
        """Act on one ``LR_Command`` value (``core``: the DiagnoserCore it runs in)."""
        what = self._commands.get(int(raw), "None")
        if what == "Start":
            core.start_learning()
            self.state = "LEARNING"
            self.message = "learning"
        elif what == "Stop" and core.learner is not None:
            self._decide(core, core.stop_learning())
        elif what == "Abort" and core.learner is not None:
            core.abort_learning()
            self.state, self.message = "ABORTED", "learning aborted: nothing adopted"
        elif what == "ClearBaseline":
            if core.learner is not None:
                core.abort_learning()
            self.cal = self.nominal
            core.adopt(self.nominal)
            self.source, self.state, self.to_erase = "CALIBRATION", "IDLE", True
            self.discarded_result = int(TestResult.PASSED)
            self.message = "baseline cleared: the calibration's values are used"

    def _decide(self, core, result: LearnResult) -> None:
        self.result = result
        self._progress = np.asarray(result.progress, dtype=float)
        if not result.complete:
            self.state, self.message = "INSUFFICIENT", result.message
            return
        refused = implausible(result, self.nominal.vehicle)
        if refused:
            self.refused = refused
            self.state = "IMPLAUSIBLE"
            self.message = "baseline implausible: " + ", ".join(refused)
            self.implausible_result = int(TestResult.FAILED)
            return
        baseline = baseline_from_result(result, self.nominal, self.version)
        self.cal = apply_baseline(self.nominal, baseline)
        core.adopt(self.cal)
        self.refused = []
        self.state, self.source, self.to_store = "DONE", "LEARNED", baseline
        self.message = "baseline learned and adopted"
        self.implausible_result = int(TestResult.PASSED)
        self.discarded_result = int(TestResult.PASSED)

    @property
    def progress(self) -> np.ndarray:
        """(11,) progress per parameter of the last finished learning (0 before any)."""
        return self._progress

    # -- what the bus is told --------------------------------------------------------

    def view(self, progress: np.ndarray | None) -> LearnView:
        """FDI_LearnStatus of this tick (``progress``: the learner's, None if not learning)."""
        p = self._progress if progress is None else np.asarray(progress, dtype=float)
        return LearnView(
            self._choices[self.state],
            self._sources[self.source],
            tuple(float(x) for x in p[:8]),
            float(np.min(p[8:])) if len(p) > 8 else 0.0,
        )
