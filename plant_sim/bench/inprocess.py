"""Plant, ECU and bench in one process on python-can's virtual bus, in the plant's time.

Frames really cross the bus (three virtual bus ends: plant, ECU, bench), as fast as the
plant goes. The ECU runs the same :class:`~ecu_fdi.core.ecu.FrameTicker` as offline replay,
so replaying the plant's log gives the same DTCs. The verdict comes from the ECU's frames
as the bench end of the bus saw them (``ecu_fdi.shell.verdict``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from ecu_fdi.contract.bus import open_bus
from ecu_fdi.contract.dbc import default_database
from ecu_fdi.contract.e2e import Protector
from ecu_fdi.contract.frame import Frame, from_message, to_message
from ecu_fdi.contract.logio import CandumpWriter
from ecu_fdi.core.ecu import Ecu, FrameTicker
from ecu_fdi.shell.verdict import DtcMonitor, ResidualMonitor
from plant_sim.bench.plant import Plant
from plant_sim.cli import LOG_START, stamped


@dataclasses.dataclass
class HilResult:
    dtcs: object
    residuals: object
    frames: dict
    ticks: int
    wall_s: float
    bus_frames: int = 0
    processes: dict | None = None  # separate-process runs: the plant's summary, the ECU's overruns


def run_virtual(
    scenario,
    *,
    cal=None,
    db=None,
    noise=None,
    seed=None,
    channel="vcan0",
    bench_faults=False,
    log=None,
    progress=None,
    on_frame=None,
    at=None,
) -> HilResult:
    """A scenario's plant, the ECU and the bench in one process on the virtual bus, in simulated
    time. ``bench_faults``: the scenario's faults are injected by the bench over the bus
    (``HIL_FaultInject`` at the window edges) instead of inside the plant. ``on_frame``, ``at``:
    see :func:`run_plant`."""
    from plant_sim.runner import PlantSession

    db = db if db is not None else default_database()
    edges: list[tuple[float, int, float, bool]] = []
    if bench_faults:
        for idx, change, start, end in scenario.fault_windows():
            edges += [(start, idx, change, True), (end, idx, change, False)]
        edges.sort()
        scenario = dataclasses.replace(scenario, faults=())
    plant = PlantSession(scenario, db=db, noise=noise, seed=seed)
    return run_plant(
        plant, cal=cal, db=db, channel=channel, fault_edges=edges, log=log, progress=progress, on_frame=on_frame, at=at
    )


def run_plant(
    plant: Plant,
    *,
    cal=None,
    db=None,
    channel="vcan0",
    fault_edges=(),
    log=None,
    progress=None,
    on_frame: Callable[[Frame], None] | None = None,
    at: Callable[[float], None] | None = None,
) -> HilResult:
    """Any :class:`~plant_sim.bench.plant.Plant`, the ECU and the bench in one process on the
    virtual bus, in the plant's time. ``fault_edges``: (t, component index, change, active)
    commands the bench sends as ``HIL_FaultInject`` frames when the plant reaches t.
    ``on_frame`` sees every frame on the bus (what the bench receives, and what it sends);
    ``at(t)`` is called once the frames of plant time t are through (a live view paces and
    redraws there: ``fdi-hil --monitor``)."""
    db = db if db is not None else default_database()
    edges = sorted(fault_edges)
    ecu = Ecu(cal, db)
    ticker = FrameTicker(ecu)
    dtcs, resmon = DtcMonitor(db), ResidualMonitor(db)
    bench_tx = Protector(db, "HIL_FaultInject")
    kw = {"preserve_timestamps": True}
    buses = [open_bus("virtual", channel, **kw) for _ in range(3)]
    plant_bus, ecu_bus, bench_bus = buses
    writer = CandumpWriter(log, channel) if log else None
    started = time.perf_counter()
    try:
        last_t = 0.0
        while not plant.done:
            for f in plant.advance():
                plant_bus.send(to_message(f))
            # ECU: frames in arrival order, ticks on the frame clock
            while (msg := ecu_bus.recv(0)) is not None:
                for out in ticker.feed(from_message(msg)):
                    for out_f in out.frames:
                        ecu_bus.send(to_message(out_f))
            # Bench: records everything, injects faults at the window edges
            while (msg := bench_bus.recv(0)) is not None:
                fr = from_message(msg)
                dtcs.on_frame(fr)
                resmon.on_frame(fr)
                if on_frame is not None:
                    on_frame(fr)
                if writer:
                    writer.write(stamped(fr, LOG_START))
            while edges and edges[0][0] <= plant.t:
                _, idx, change, active = edges.pop(0)
                data = bench_tx.encode({"FI_Component": idx + 1, "FI_Change": change, "FI_Active": int(active)})
                cmd = Frame(plant.t, bench_tx.message.frame_id, data)
                bench_bus.send(to_message(cmd))
                if on_frame is not None:
                    on_frame(cmd)
                if writer:
                    writer.write(stamped(cmd, LOG_START))
            # Plant: bench commands (and the ECU's frames, which it ignores)
            while (msg := plant_bus.recv(0)) is not None:
                plant.handle_frame(from_message(msg))
            if at is not None:
                at(plant.t)
            if progress is not None and plant.t - last_t >= 0.5:
                progress(plant.t - last_t)
                last_t = plant.t
    finally:
        for bus in buses:
            bus.shutdown()
        if writer:
            writer.close()
    return HilResult(dtcs, resmon, ecu.receiver.report(), ticker.ticks, time.perf_counter() - started)
