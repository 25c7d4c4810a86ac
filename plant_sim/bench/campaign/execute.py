"""Where a campaign's runs execute: in this process, a local process pool, or a Dask cluster.

Every run is :func:`plant_sim.bench.campaign.run.execute` ``(spec, index, factors)``: a pure
function of the spec and the index (the run draws from its own seed, reads no file and
no clock), so the records are the same wherever and in whatever order the runs execute.
Records come back in completion order through ``on_record``; the returned list is sorted
by index.

* ``workers == 1`` and no scheduler: in this process, one run after the other.
* ``workers > 1``: that many worker processes, forked from this one after
  :func:`warm_up` (the compiled plant loaded from numba's cache, every lazy import done),
  so they start ready to run (spawn or forkserver would import and load the compiled code
  again in every worker, about 1 s each); see :func:`_run_pool`.
* ``scheduler = "tcp://host:8786"``: the runs are tasks of a Dask ``distributed`` cluster
  (``pip install '.[cluster]'``). The spec travels to the workers once (scattered, with
  its vehicle and calibration already loaded: workers read no file of ours), the tasks
  are impure (a rerun really reruns) and the cluster's workers must have this project
  installed. ``workers`` is ignored: the cluster has the workers it has.

A run that raises is a record with ``status = "error"`` (``execute`` catches it). A run
whose process dies (a segfault, the OOM killer) or whose Dask task fails (a lost worker)
is such a record too, with the reason; the campaign goes on with the rest.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import signal
import uuid
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as connection_wait
from typing import Any

from ecu_fdi.contract.errors import FdiError
from plant_sim.bench.campaign.run import execute
from plant_sim.bench.campaign.spec import CampaignSpec

_warm = False


def warm_up() -> None:
    """Load everything a run needs (numba's compiled plant, the DBC, scipy) with one healthy
    run of 1 s (about 0.1 s once warm), once per process."""
    global _warm
    if _warm:
        return
    from plant_sim.bench.campaign.spec import spec_from_table

    spec = spec_from_table(
        {
            "name": "warm-up",
            "duration_s": 1.0,
            "runs_per_component": 0,
            "healthy_runs": 1,
            "fault": {"onset_s": [0.0, 0.0], "duration_s": [0.5, 0.5]},
            "manoeuvre": {"steering": ["straight"]},
        },
        "warm-up",
    )
    record = execute(spec, 0)
    if record["status"] != "ok":
        raise RuntimeError(f"campaign warm-up run failed: {record['error']}\n{record['traceback']}")
    _warm = True


class SchedulerError(FdiError):
    """The Dask scheduler cannot be used (not installed, not reachable)."""


def default_workers() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _error_record(index: int, reason: str) -> dict:
    return {
        "index": index,
        "seed": None,
        "kind": None,
        "params": None,
        "status": "error",
        "error": reason,
        "traceback": "",
    }


def run_campaign(
    spec: CampaignSpec,
    indices: Sequence[int] | None = None,
    factors: Sequence[float] = (1.0,),
    workers: int | None = None,
    scheduler: str | None = None,
    on_record: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Execute runs ``indices`` (default: all) of ``spec``; returns their records by index.

    ``on_record(record)`` is called as each run finishes (progress, incremental output).
    KeyboardInterrupt stops the campaign: pending runs are cancelled and the exception
    propagates after the pool is shut down (the records delivered so far stay delivered).
    """
    indices = list(range(spec.n_runs)) if indices is None else list(indices)
    factors = tuple(float(f) for f in factors)
    emit = on_record or (lambda record: None)
    records: list[dict] = []

    def deliver(record: dict) -> None:
        records.append(record)
        emit(record)

    run_tasks(
        functools.partial(execute, spec, factors=factors),
        indices,
        workers=workers,
        scheduler=scheduler,
        deliver=deliver,
        on_lost=lambda i, reason: deliver(_error_record(i, reason)),
        scatter=spec,
        key=lambda i: f"fdi-run-{spec.name}-{i}",
        dask_fn=execute,
        dask_args=lambda spec_future, i: (spec_future, i, factors),
    )
    return sorted(records, key=lambda r: r["index"])


def run_tasks(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    workers: int | None,
    scheduler: str | None,
    deliver: Callable[[Any], None],
    on_lost: Callable[[Any, str], None],
    scatter: Any = None,
    key: Callable[[Any], str] = str,
    dask_fn: Callable | None = None,
    dask_args: Callable[..., tuple] | None = None,
) -> None:
    """``fn(item)`` for every item, in this process, a local pool or on a Dask cluster; each
    result goes to ``deliver`` as it comes. ``fn`` must never raise (it reports its own
    errors); an item whose process dies, or whose Dask task fails, goes to
    ``on_lost(item, reason)``. On Dask, ``dask_fn(*dask_args(scattered, item))`` runs instead,
    with ``scatter`` sent to the workers once (``fn`` may be a closure; a task must name a
    module-level function)."""
    items = list(items)
    if scheduler:
        _run_dask(items, scheduler, deliver, on_lost, scatter, key, dask_fn, dask_args)
    elif (workers or default_workers()) <= 1 or len(items) <= 1:
        for item in items:
            deliver(fn(item))
    else:
        _run_pool(fn, items, workers or default_workers(), deliver, on_lost)


def _run_pool(
    fn: Callable[[Any], Any],
    items: list,
    workers: int,
    deliver: Callable[[Any], None],
    on_lost: Callable[[Any, str], None],
) -> None:
    """``workers`` long-lived processes forked from this warm one, each given one item at a time.

    Not a ``ProcessPoolExecutor``: when one of its workers dies, the whole pool breaks and
    cannot say which run killed it. Here every worker runs exactly the item it was handed,
    so a worker that dies is reported as that item (with its exit status), a fresh worker
    takes its place, and every other item completes. Items and results are pickled through
    the pipes; ``fn`` is inherited by the fork.
    """
    warm_up()
    ctx = multiprocessing.get_context("fork")
    queue = list(items)
    busy: dict[Connection, tuple[multiprocessing.process.BaseProcess, Any]] = {}  # worker pipe -> (process, item)
    idle: list[tuple[multiprocessing.process.BaseProcess, Connection]] = []

    def start_worker() -> tuple[multiprocessing.process.BaseProcess, Connection]:
        parent_end, child_end = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker, args=(fn, child_end), name="fdi-campaign-worker", daemon=True)
        proc.start()
        child_end.close()  # the worker's end: EOF here once the worker is gone
        return proc, parent_end

    try:
        for _ in range(min(workers, len(queue))):
            idle.append(start_worker())
        while queue or busy:
            while queue and idle:
                proc, conn = idle.pop()
                item = queue.pop(0)
                conn.send(item)
                busy[conn] = (proc, item)
            for conn in connection_wait(list(busy)):
                proc, item = busy.pop(conn)
                try:
                    result = conn.recv()
                except (EOFError, OSError):  # the worker ended without a result
                    proc.join()
                    conn.close()
                    on_lost(item, f"worker process died while running it ({_exit_text(proc.exitcode)})")
                    if queue:
                        idle.append(start_worker())
                    continue
                idle.append((proc, conn))
                deliver(result)
    finally:
        for _proc, conn in idle:
            try:
                conn.send(None)  # done: the worker exits
            except OSError:
                pass
        for proc, _ in busy.values():  # interrupted in the middle of a run
            proc.terminate()
        for proc, conn in [*idle, *((p, c) for c, (p, _) in busy.items())]:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()


def _worker(fn: Callable[[Any], Any], conn: Connection) -> None:
    """A pool worker: runs the items it receives until it receives None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops us
    while (item := conn.recv()) is not None:
        conn.send(fn(item))
    conn.close()


def _exit_text(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _run_dask(
    items: list,
    address: str,
    deliver: Callable[[Any], None],
    on_lost: Callable[[Any, str], None],
    scatter: Any,
    key: Callable[[Any], str],
    dask_fn: Callable | None,
    dask_args: Callable[..., tuple] | None,
) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise SchedulerError("--scheduler needs Dask's distributed package: pip install '.[cluster]'") from None
    if dask_fn is None or dask_args is None:
        raise SchedulerError("this campaign cannot run on a Dask cluster (no task function)")
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise SchedulerError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    try:
        campaign_id = uuid.uuid4().hex[:12]  # task keys unique on a cluster that others share
        scattered = client.scatter(scatter, broadcast=True, hash=False) if scatter is not None else None
        futures = [
            client.submit(dask_fn, *dask_args(scattered, item), key=f"{key(item)}-{campaign_id}", pure=False)
            for item in items
        ]
        item_of = {fut.key: item for fut, item in zip(futures, items, strict=True)}
        try:
            for fut in as_completed(futures):
                try:
                    deliver(fut.result())
                except Exception as exc:  # a lost worker (KilledWorker), a failed deserialisation
                    on_lost(item_of[fut.key], f"Dask task failed: {type(exc).__name__}: {exc}")
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        client.close()


def run_fleet(
    spec,
    indices: Sequence[int] | None = None,
    factors: Sequence[float] = (1.0,),
    workers: int | None = None,
    scheduler: str | None = None,
    on_car: Callable[[dict], None] | None = None,
    on_record: Callable[[dict], None] | None = None,
    calibrations: dict | None = None,
) -> tuple[list[dict], list[dict]]:
    """A fleet (:class:`~plant_sim.bench.campaign.fleet.FleetSpec`) in its two phases: every car
    that trips ``indices`` (default: all) belong to is learned once (phase 1, the cars in
    parallel), then the trips run with their car's learned calibration, which travels to the
    worker with the trip (phase 2). Returns (car records by car, trip records by index);
    ``on_car`` and ``on_record`` are called as each finishes; ``calibrations`` (a dict) gets
    every car's learned calibration (None: not learned). See
    :mod:`plant_sim.bench.campaign.fleet_run`."""
    from plant_sim.bench.campaign.fleet_run import execute_trip, learn_car

    indices = list(range(spec.n_runs)) if indices is None else list(indices)
    factors = tuple(float(f) for f in factors)
    cars = sorted({spec.car_of(i)[0] for i in indices})
    if spec.learn.method == "ecu":
        try:  # imported once here, before the workers fork
            import ecu_fdi.shell.learn  # noqa: F401
        except ImportError:
            pass
    car_records: list[dict] = []
    cals: dict = {} if calibrations is None else calibrations
    emit_car = on_car or (lambda record: None)

    def deliver_car(result) -> None:
        record, cal = result
        cals[record["car"]] = cal
        car_records.append(record)
        emit_car(record)

    def lost_car(car: int, reason: str) -> None:
        deliver_car(({"car": car, "seed": None, "status": "error", "params": None, "error": reason}, None))

    run_tasks(
        functools.partial(learn_car, spec),
        cars,
        workers=workers,
        scheduler=scheduler,
        deliver=deliver_car,
        on_lost=lost_car,
        scatter=spec,
        key=lambda car: f"fdi-learn-{spec.name}-{car}",
        dask_fn=learn_car,
        dask_args=lambda s, car: (s, car),
    )

    records: list[dict] = []
    emit = on_record or (lambda record: None)

    def deliver(record: dict) -> None:
        records.append(record)
        emit(record)

    def lost_trip(item, reason: str) -> None:
        record = _error_record(item[0], reason)
        record["car"], record["trip"] = spec.car_of(item[0])
        deliver(record)

    def trip(item):
        return execute_trip(spec, item[0], item[1], factors)

    run_tasks(
        trip,
        [(i, cals.get(spec.car_of(i)[0])) for i in indices],
        workers=workers,
        scheduler=scheduler,
        deliver=deliver,
        on_lost=lost_trip,
        scatter=spec,
        key=lambda item: f"fdi-trip-{spec.name}-{item[0]}",
        dask_fn=execute_trip,
        dask_args=lambda s, item: (s, item[0], item[1], factors),
    )
    return sorted(car_records, key=lambda r: r["car"]), sorted(records, key=lambda r: r["index"])
