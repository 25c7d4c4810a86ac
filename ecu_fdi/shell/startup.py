"""Start-up of the diagnoser: which vehicle values it runs on, and what it remembers.

Order of precedence (``docs/calibration.md#baseline-learning``):

1. a baseline stored in non-volatile memory (``--nvm DIR``) that was learned with the
   running calibration and software: its values replace the calibration's ``[vehicle]``
   values (LS_Baseline = LEARNED);
2. else a learned calibration (``ecu-fdi learn --out CAL.toml``, given as
   ``--calibration``) whose ``[baseline]`` software version is the running one: its
   learned values (LEARNED);
3. else the calibration's own values (CALIBRATION).

A stored baseline that does not match (another calibration id or software version) or
that cannot be read, and a learned calibration of another software version, are
*discarded*, never silently: LS_Baseline = DISCARDED and DTC C1A41-56 fails, and the
diagnosis runs on the calibration's values. A baseline the ECU adopts while running is
written to ``--nvm`` at once (``TickOutput.store_baseline``: the live ECU's NvM keeper
thread, ``ecu_fdi.shell.memory``; replay through :func:`persist`); a cleared one is erased
there.

With ``--nvm``, :func:`make_ecu` also loads the DTC memory (statuses, counters, snapshots)
and the operator's settings into the new ECU (``ecu_fdi.shell.memory.restore``): a DTC
memory that cannot be read leaves the memory empty and fails DTC U3000-44.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from cantools.database.can import Database

from ecu_fdi.contract.cli import version as software_version
from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.core.baseline import Baseline, apply_baseline, discard_baseline
from ecu_fdi.core.calibration import Calibration
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.core.learnctl import BaselineControl
from ecu_fdi.core.tick import TickOutput
from ecu_fdi.shell.nvm import Nvm

#: the NvM block of the learned baseline
BASELINE_BLOCK = "baseline"


@dataclass(frozen=True, slots=True)
class Startup:
    """What the start-up decided: the calibration to run, where its values come from, why a
    baseline was discarded (None if none was), and the NvM (None without ``--nvm``)."""

    cal: Calibration
    source: str  # CALIBRATION | LEARNED | DISCARDED
    discarded: str | None
    nvm: Nvm | None
    checked: bool  # a stored or learned baseline was looked at (C1A41-56 completed)
    restored: object | None = None  # ecu_fdi.shell.memory.Restored: what the DTC memory and settings gave


def resolve(cal: Calibration, nvm_dir: str | Path | None = None, version: str | None = None) -> Startup:
    """Apply the precedence of the module docstring to ``cal`` and the NvM in ``nvm_dir``."""
    version = version or software_version()
    source, discarded, checked = "CALIBRATION", None, False
    if cal.baseline is not None:
        checked = True
        if cal.baseline.software_version != version:
            discarded = (
                f"the calibration's learned baseline was learned with software {cal.baseline.software_version}, "
                f"running {version}: discarded, its nominal values are used"
            )
            cal = discard_baseline(cal)
        else:
            source = "LEARNED"
    nvm = Nvm(nvm_dir) if nvm_dir is not None else None
    if nvm is not None:
        checked = True
        read = nvm.read(BASELINE_BLOCK)
        if read.problem is not None:
            discarded = f"stored baseline unreadable ({read.problem}): discarded"
        elif read.record is not None:
            try:
                stored = Baseline.from_record(read.record)
            except ConfigError as exc:
                stored, discarded = None, f"stored baseline invalid ({exc}): discarded"
            if stored is not None:
                why = stored.mismatch(cal, version)
                if why is None:
                    cal = apply_baseline(discard_baseline(cal), stored)
                    source, discarded = "LEARNED", None
                else:
                    discarded = f"stored baseline {why}: discarded"
    if discarded is not None and source != "LEARNED":
        source = "DISCARDED"
    return Startup(cal, source, discarded, nvm, checked)


def make_ecu(cal: Calibration, db: Database, nvm_dir: str | Path | None = None) -> tuple[Ecu, Startup]:
    """An :class:`Ecu` started as :func:`resolve` decides."""
    st = resolve(cal, nvm_dir)
    control = BaselineControl(
        st.cal,
        db,
        source=st.source if st.source != "DISCARDED" else "CALIBRATION",
        discarded=st.discarded,
        checked=st.checked,
    )
    ecu = Ecu(st.cal, db, control)
    if st.nvm is not None:
        from ecu_fdi.shell.memory import restore

        st = dataclasses.replace(st, restored=restore(ecu, st.nvm))
    return ecu, st


def persist(out: TickOutput, nvm: Nvm | None) -> None:
    """Write what the tick adopted (or erase what it cleared) to the NvM, if there is one."""
    if nvm is None:
        return
    if out.store_baseline is not None:
        nvm.write(BASELINE_BLOCK, out.store_baseline.to_record())
    if out.erase_baseline:
        nvm.erase(BASELINE_BLOCK)
