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

import multiprocessing
import os
import signal
import uuid
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as connection_wait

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

    if scheduler:
        _run_dask(spec, indices, factors, scheduler, deliver)
    elif (workers or default_workers()) <= 1 or len(indices) <= 1:
        for i in indices:
            deliver(execute(spec, i, factors))
    else:
        _run_pool(spec, indices, factors, workers or default_workers(), deliver)
    return sorted(records, key=lambda r: r["index"])


def _run_pool(
    spec: CampaignSpec, indices: list[int], factors: tuple[float, ...], workers: int, deliver: Callable[[dict], None]
) -> None:
    """``workers`` long-lived processes forked from this warm one, each given one run at a time.

    Not a ``ProcessPoolExecutor``: when one of its workers dies, the whole pool breaks and
    cannot say which run killed it. Here every worker runs exactly the run it was handed,
    so a worker that dies is reported as that run (with its exit status), a fresh worker
    takes its place, and every other run completes.
    """
    warm_up()
    ctx = multiprocessing.get_context("fork")
    queue = list(indices)
    busy: dict[Connection, tuple[multiprocessing.process.BaseProcess, int]] = {}  # worker pipe -> (process, run)
    idle: list[tuple[multiprocessing.process.BaseProcess, Connection]] = []

    def start_worker() -> tuple[multiprocessing.process.BaseProcess, Connection]:
        parent_end, child_end = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker, args=(spec, factors, child_end), name="fdi-campaign-worker", daemon=True)
        proc.start()
        child_end.close()  # the worker's end: EOF here once the worker is gone
        return proc, parent_end

    try:
        for _ in range(min(workers, len(queue))):
            idle.append(start_worker())
        while queue or busy:
            while queue and idle:
                proc, conn = idle.pop()
                i = queue.pop(0)
                conn.send(i)
                busy[conn] = (proc, i)
            for conn in connection_wait(list(busy)):
                proc, i = busy.pop(conn)
                try:
                    record = conn.recv()
                except (EOFError, OSError):  # the worker ended without a result
                    proc.join()
                    conn.close()
                    deliver(_error_record(i, f"worker process died while running it ({_exit_text(proc.exitcode)})"))
                    if queue:
                        idle.append(start_worker())
                    continue
                idle.append((proc, conn))
                deliver(record)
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


def _worker(spec: CampaignSpec, factors: tuple[float, ...], conn: Connection) -> None:
    """A pool worker: runs the indices it receives until it receives None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops us
    while (index := conn.recv()) is not None:
        conn.send(execute(spec, index, factors))
    conn.close()


def _exit_text(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _run_dask(
    spec: CampaignSpec, indices: list[int], factors: tuple[float, ...], address: str, deliver: Callable[[dict], None]
) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise SchedulerError("--scheduler needs Dask's distributed package: pip install '.[cluster]'") from None
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise SchedulerError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    try:
        campaign_id = uuid.uuid4().hex[:12]  # task keys unique on a cluster that others share
        spec_future = client.scatter(spec, broadcast=True, hash=False)
        futures = client.map(
            execute,
            [spec_future] * len(indices),
            indices,
            [factors] * len(indices),
            key=[f"fdi-run-{spec.name}-{i}-{campaign_id}" for i in indices],
            pure=False,
        )
        index_of = {fut.key: i for fut, i in zip(futures, indices, strict=True)}
        try:
            for fut in as_completed(futures):
                try:
                    deliver(fut.result())
                except Exception as exc:  # a lost worker (KilledWorker), a failed deserialisation
                    deliver(_error_record(index_of[fut.key], f"Dask task failed: {type(exc).__name__}: {exc}"))
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        client.close()
