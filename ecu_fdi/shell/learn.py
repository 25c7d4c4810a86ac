"""``ecu-fdi learn``: the car's own baseline from healthy drives, written as a calibration.

Offline learning is the live ECU's online learning over the same frames, by
construction: the drives are fed to an :class:`~ecu_fdi.core.ecu.Ecu` exactly as
``ecu-fdi replay`` feeds them, with an ``FDI_LearnRequest`` Start frame stamped with the
first frame's stamp in front of the first drive and a Stop frame stamped with the last
frame's stamp behind the last one. The core's :class:`~ecu_fdi.core.learnctl.BaselineControl`
then decides as it does on the bus (adopted, not enough excitation, implausible), and the
baseline written here is, number for number, the one a live ECU stores in its ``--nvm``
after the same Start and Stop around the same drive (``tests/test_learn.py`` shows it).

Several drives are one learning: each drive is a trip of its own (the ECU powers off and
on between them, as between two recordings), the learning goes on across them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from cantools.database.can import Database

from ecu_fdi.contract.config import dump_toml, to_table
from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import Protector
from ecu_fdi.contract.errors import FdiError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.core.baseline import Baseline, apply_baseline, discard_baseline
from ecu_fdi.core.calibration import Calibration
from ecu_fdi.core.ecu import Ecu, FrameTicker
from ecu_fdi.core.learnctl import COMMAND_MESSAGE, COMMAND_SIGNAL, baseline_from_result
from ecu_fdi.core.learning import LearnResult
from ecu_fdi.core.tx import value_table


class LearnError(FdiError):
    """A learning that ended without a baseline: not enough excitation, or implausible values."""


@dataclass(frozen=True)
class LearnOutcome:
    """The end of a learning: ``ok`` when a baseline was adopted.

    ``calibration``: the base calibration with the learned values, their uncertainties and
    their origin (None unless ``ok``); ``result``: what the learner found (per parameter:
    value, relative sigma, identified); ``state``: the control's LS_State name (DONE,
    INSUFFICIENT, IMPLAUSIBLE); ``message``: what a person reads.
    """

    ok: bool
    state: str
    message: str
    result: LearnResult | None
    calibration: Calibration | None
    baseline: Baseline | None
    refused: tuple[str, ...]

    @property
    def values(self) -> dict[str, float]:
        """Learned absolute value per parameter (Ks1..Bs4, m, Ixx, Iyy)."""
        r = self.result
        return {} if r is None else {n: float(v) for n, v in zip(r.names, r.value, strict=True)}

    @property
    def sigma(self) -> dict[str, float]:
        """Relative 1-sigma per parameter."""
        r = self.result
        return {} if r is None else {n: float(s) for n, s in zip(r.names, r.rel_sigma, strict=True)}


def command_frame(db: Database, protector: Protector, t: float, name: str) -> Frame:
    """An ``FDI_LearnRequest`` frame carrying command ``name`` (Start, Stop, ...) at stamp ``t``."""
    raw = value_table(db, COMMAND_MESSAGE, COMMAND_SIGNAL)[name]
    return Frame(t, protector.message.frame_id, protector.encode({COMMAND_SIGNAL: raw}))


def _framed(drives: Sequence[Iterable[Frame]], db: Database) -> Iterator[tuple[int, Iterator[Frame]]]:
    """Each drive's frames, the first preceded by Start and the last followed by Stop."""
    protector = Protector(db, COMMAND_MESSAGE)
    last = len(drives) - 1

    for k, drive in enumerate(drives):

        def frames(drive=drive, k=k) -> Iterator[Frame]:
            t = None
            for f in drive:
                if t is None and k == 0:
                    yield command_frame(db, protector, f.timestamp, "Start")
                t = f.timestamp
                yield f
            if t is not None and k == last:
                yield command_frame(db, protector, t, "Stop")

        yield k, frames()


def learn_drives(
    drives: Sequence[Iterable[Frame]],
    cal: Calibration,
    db: Database | None = None,
    progress: Callable[[int], None] | None = None,
    learned_from: Sequence[str] = (),
) -> LearnOutcome:
    """Learn one baseline from ``drives`` (each an iterable of frames, in file order)."""
    db = db if db is not None else default_database()
    nominal = discard_baseline(cal)  # learn against the calibration's own values
    ecu = Ecu(nominal, db)
    n = 0
    for k, frames in _framed(drives, db):
        if k > 0:
            ecu.power_cycle()
        ticker = FrameTicker(ecu)
        for f in frames:
            ticker.feed(f)
            n += 1
            if progress is not None and n % 4096 == 0:
                progress(4096)
        ticker.finish()
    control = ecu.core.control
    if control.result is None:
        raise LearnError("no learning took place: the drives hold no frames")
    result = control.result
    baseline = None
    calibration = None
    if control.state == "DONE":
        baseline = baseline_from_result(result, nominal, control.version, learned_from=tuple(learned_from))
        calibration = apply_baseline(nominal, baseline)
    return LearnOutcome(
        control.state == "DONE", control.state, control.message, result, calibration, baseline, tuple(control.refused)
    )


def learn_frames(frames: Iterable[Frame], cal: Calibration, db: Database | None = None) -> LearnOutcome:
    """Learn one baseline from one drive (``learn_drives`` of a single drive)."""
    return learn_drives([frames], cal, db)


def calibration_text(cal: Calibration, outcome: LearnOutcome) -> str:
    """The learned calibration as TOML, with a header saying what was learned from what."""
    r = outcome.result
    lines = [
        f"Learned calibration ({cal.name}): written by ecu-fdi learn; schema: docs/calibration.md.",
        f"Baseline learned with calibration {cal.baseline.calibration_id}, software {cal.baseline.software_version}",
        f"from {', '.join(cal.baseline.learned_from) or 'frames'} ({r.driven_s / 60.0:.1f} min of usable driving).",
        "Parameter   learned       1-sigma   vs nominal",
    ]
    for name, value, sig, theta in zip(r.names, r.value, r.rel_sigma, r.theta, strict=True):
        lines.append(f"  {name:<5} {value:>12.2f}   {100 * sig:6.3f} %   {100 * theta:+7.3f} %")
    if r.shape is not None:
        lines.append("Damper characteristic, slopes relative to Bs (1-sigma): compression, rebound, beyond the knees")
        for k in range(4):
            slopes = "  ".join(f"{s:5.3f} ({e:5.3f})" for s, e in zip(r.shape[k], r.shape_sigma[k], strict=True))
            lines.append(f"  Bs{k + 1}   {slopes}")
    lines.append("[vehicle] holds the learned values, [uncertainty] their relative 1-sigma, [baseline] their origin.")
    return dump_toml(to_table(cal), "\n".join(lines))


def write_calibration(path: str | Path, cal: Calibration, outcome: LearnOutcome) -> None:
    """Write the learned calibration to ``path`` (a temporary file renamed over it: never half written)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(calibration_text(cal, outcome))
        tmp.replace(path)
    except OSError as exc:
        raise FdiError(f"{path}: cannot write the calibration: {exc.strerror}") from None
