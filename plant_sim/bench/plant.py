"""The seam the bench drives: any plant that puts frames on the bus in its own time.

:class:`Plant` is what ``fdi-hil`` (in one process) and the campaign need of a plant:
advance to its next instant and give the frames due there, take a frame from the bus
(bench commands such as ``HIL_FaultInject``), say when it is done and what time it is.
:class:`plant_sim.runner.PlantSession` (the 14-DoF simulator) is one; :class:`TracePlayer`
(a recorded drive, with a truth file saying which faults it holds) is another, so a
recorded fleet is judged by the same bench and the same scoring as a simulated one.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol, runtime_checkable

from ecu_fdi.contract.config import from_table, read_toml, require
from ecu_fdi.contract.errors import ConfigError
from ecu_fdi.contract.frame import Frame
from ecu_fdi.contract.logio import read_trace
from plant_sim.scenario import FaultSpec


@runtime_checkable
class Plant(Protocol):
    """A source of bus frames in its own time (seconds from 0)."""

    @property
    def t(self) -> float:
        """Time of the frames the last :meth:`advance` returned (0 before the first)."""

    @property
    def done(self) -> bool:
        """Nothing more to advance to."""

    def advance(self) -> Sequence[Frame]:
        """Advance to the next instant; the frames due there, stamped with its time."""

    def handle_frame(self, frame: Frame) -> None:
        """A frame from the bus (bench commands); a plant ignores what is not for it."""


class TracePlayer:
    """A recorded drive as a :class:`Plant`: its frames instant by instant, stamps from 0.

    Frames with equal stamps come out together, as the plant's of one sample instant do.
    A recording cannot take bench commands: they are counted in ``ignored_commands``.
    """

    def __init__(self, frames: Iterable[Frame] | str | Path, time_scale: float = 1.0) -> None:
        if not time_scale > 0:
            raise ValueError(f"time_scale: expected a positive number, got {time_scale}")
        source = read_trace(frames) if isinstance(frames, str | Path) else iter(frames)
        self._frames: Iterator[Frame] = iter(source)
        self._scale = time_scale
        self._t0: float | None = None
        self._next: Frame | None = self._pull()
        self.t = 0.0
        self.ignored_commands = 0
        self.frames_out = 0

    def _pull(self) -> Frame | None:
        f = next(self._frames, None)
        if f is None:
            return None
        if self._t0 is None:
            self._t0 = f.timestamp
        return replace(f, timestamp=(f.timestamp - self._t0) / self._scale)

    @property
    def done(self) -> bool:
        return self._next is None

    def advance(self) -> list[Frame]:
        first = self._next
        if first is None:
            return []
        out = [first]
        while (nxt := self._pull()) is not None and nxt.timestamp == first.timestamp:
            out.append(nxt)
        self._next = nxt
        self.t = first.timestamp
        self.frames_out += len(out)
        return out

    def handle_frame(self, frame: Frame) -> None:
        self.ignored_commands += 1


@dataclass(frozen=True, slots=True)
class Truth:
    """What a recorded drive holds: its name and the faults the car had (a truth file)."""

    name: str
    faults: tuple[FaultSpec, ...] = ()
    description: str = ""


def load_truth(path: str | Path) -> Truth:
    """A truth TOML: ``name``, optional ``description``, and ``[[faults]]`` tables as in a
    scenario (component, change, start_s, end_s; times from the trace's first frame)."""
    table = read_toml(path)
    try:
        truth = from_table(Truth, table, "")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    for i, f in enumerate(truth.faults):
        for g in truth.faults[i + 1 :]:
            require(
                f.component != g.component or f.end_s <= g.start_s or g.end_s <= f.start_s,
                f"{path}: faults",
                f"expected windows of one component not to overlap, got two of {f.component}",
            )
    return truth
