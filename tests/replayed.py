"""An ECU that has driven one of the stored input traces (``tests/golden/inputs``): the tests'
one way to have a real diagnosed fault (``bs2.log.gz``: Bs2 +5 % from 3 s, C1A21-92 confirmed
at 3.8 s) or a healthy drive (``nominal.log.gz``) in its memory."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ecu_fdi.contract.logio import read_trace
from ecu_fdi.core.ecu import Ecu, FrameTicker
from ecu_fdi.core.tick import TickOutput

INPUTS = Path(__file__).resolve().parent / "golden" / "inputs"


def replay_input(
    name: str, ecu: Ecu | None = None, on_tick: Callable[[TickOutput], None] | None = None
) -> tuple[Ecu, TickOutput | None]:
    """``ecu`` (a new default one if None) driven through the stored trace ``name`` by the
    frame-clock rule; ``on_tick`` sees every tick's output. Returns the ECU and its last output."""
    ecu = ecu if ecu is not None else Ecu()
    ticker = FrameTicker(ecu)
    last = None
    for frame in read_trace(INPUTS / name):  # read_trace reads the .gz itself
        for out in ticker.feed(frame):
            if on_tick is not None:
                on_tick(out)
            last = out
    return ecu, ticker.finish() or last
