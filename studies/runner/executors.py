"""Where runs execute: in process, in a process pool, or on a dask cluster.

Every executor calls ``on_outcome`` in the parent as each run finishes. A run that kills
its worker process is retried once, alone, then recorded as failed; ``run_one`` itself
never raises, so any error from a future means the worker was lost.

* ``"serial"``: in this process;
* ``"process"``: a spawn-context process pool, restarted after a worker crash;
* ``"dask"``: a ``dask.distributed`` client on a ``LocalCluster`` or an existing scheduler.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from studies.runner.checks import SchedulerUnreachable
from studies.runner.config import DASK_INSTALL_HINT, EXECUTORS
from studies.runner.tasks import RunOutcome, RunTask, failed_outcome, run_one

SCHEDULER_CONNECT_TIMEOUT_S = 10.0
"""How long a client waits for an existing scheduler before the study gives up."""

OutcomeCallback = Callable[[RunOutcome], None]


def _lost_message(task: RunTask, attempts: int, why: str) -> str:
    return f"WorkerLost: {why} running {task.label()} ({attempts} attempt(s))"


def execute_serial(tasks: Sequence[RunTask], on_outcome: OutcomeCallback) -> None:
    for task in tasks:
        on_outcome(run_one(task))


def _ignore_interrupts() -> None:
    # Ctrl-C goes to the whole process group: the parent alone handles it (it records
    # what finished and stops the workers), so workers print no traceback of their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _process_pool(jobs: int) -> ProcessPoolExecutor:
    # spawn: workers start clean (no forked solver or thread state) and see only what the
    # task carries, the same contract as dask workers.
    return ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_ignore_interrupts,
    )


def _stop(pool: ProcessPoolExecutor) -> None:
    """Shut ``pool`` down without waiting for the runs in flight (after an interrupt)."""
    processes = list(getattr(pool, "_processes", {}).values())  # no public handle
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(timeout=5)


def _run_isolated(task: RunTask, attempts: int, retries: int) -> RunOutcome:
    """Re-run a task whose pool broke, alone in a fresh one-worker pool, up to ``retries``."""
    for attempt in range(attempts + 1, attempts + retries + 1):
        pool = _process_pool(1)
        try:
            outcome = pool.submit(run_one, task).result()
        except BrokenProcessPool:
            attempts = attempt
            pool.shutdown(wait=True, cancel_futures=True)
            continue
        except BaseException:
            _stop(pool)
            raise
        pool.shutdown(wait=True)
        outcome.row["attempts"] = attempt
        return outcome
    return failed_outcome(
        task,
        _lost_message(task, attempts, "the worker process died (BrokenProcessPool)"),
        attempts=attempts,
    )


def execute_process(
    tasks: Sequence[RunTask], on_outcome: OutcomeCallback, jobs: int, retries: int = 1
) -> None:
    """A process pool with at most ``jobs`` runs in flight.

    Keeping the in-flight set small means that when a worker dies only the runs in flight
    are suspects; each is then re-run alone (so an innocent run is not blamed) and the pool
    restarted for the rest."""
    queue = list(reversed(tasks))
    pool = _process_pool(jobs)
    in_flight: dict[Future[RunOutcome], RunTask] = {}
    try:
        while queue or in_flight:
            while queue and len(in_flight) < jobs:
                task = queue.pop()
                try:
                    in_flight[pool.submit(run_one, task)] = task
                except BrokenProcessPool:
                    queue.append(task)
                    break
            done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
            broken: list[RunTask] = []
            for future in done:
                task = in_flight.pop(future)
                try:
                    on_outcome(future.result())
                except BrokenProcessPool:
                    broken.append(task)
            if broken or getattr(pool, "_broken", False):
                broken.extend(in_flight.values())
                in_flight.clear()
                pool.shutdown(wait=True, cancel_futures=True)
                for task in broken:
                    if retries > 0:
                        on_outcome(_run_isolated(task, 1, retries))
                    else:
                        on_outcome(
                            failed_outcome(
                                task,
                                _lost_message(task, 1, "the worker process died"),
                                attempts=1,
                            )
                        )
                pool = _process_pool(jobs)
    except BaseException:  # KeyboardInterrupt, or on_outcome failing: no run is waited for
        _stop(pool)
        raise
    pool.shutdown(wait=True)


def import_distributed() -> Any:
    """``dask.distributed``, or a clear ImportError naming the extra to install."""
    try:
        import distributed
    except ImportError as exc:
        raise ImportError(
            f"the dask executor needs dask.distributed; install it with `{DASK_INSTALL_HINT}`"
        ) from exc
    return distributed


def dask_available() -> bool:
    try:
        import_distributed()
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def _workers_ignore_interrupts() -> Iterator[None]:
    """Processes started inside ignore SIGINT, as the process pool's workers do.

    An ignored SIGINT survives exec, and neither Python nor asyncio installs a handler
    over it, so dask's worker processes never raise KeyboardInterrupt and print no
    traceback when Ctrl-C reaches the whole process group. The parent ignores Ctrl-C
    only while the cluster starts; outside the main thread there is nothing to change."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def dask_client(
    scheduler: str | None, jobs: int, connect_timeout_s: float = SCHEDULER_CONNECT_TIMEOUT_S
) -> Iterator[Any]:
    """A client on ``scheduler``, or on a LocalCluster of ``jobs`` one-thread processes.

    A scheduler that does not answer within ``connect_timeout_s`` is a
    :class:`~studies.runner.checks.SchedulerUnreachable` with a one-line message."""
    import dask

    distributed = import_distributed()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise SchedulerUnreachable(
                f"--dask-scheduler {scheduler}: no scheduler answered within "
                f"{connect_timeout_s:g} s ({type(exc).__name__})"
            ) from None
        try:
            yield client
        finally:
            client.close()
        return
    # Our own retry rule applies (retry once, then a failed row): the scheduler must not
    # quietly reschedule a task that killed its worker three times first.
    # worker-saturation 1.0: a worker holds only the runs it is running, so a worker that
    # dies takes no queued innocent runs with it.
    local_config = {
        "distributed.scheduler.allowed-failures": 0,
        "distributed.scheduler.worker-saturation": 1.0,
    }
    with dask.config.set(local_config):
        with _workers_ignore_interrupts():
            cluster = distributed.LocalCluster(
                n_workers=jobs,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                # Worker losses become failed rows with their reason; dask's own ERROR
                # logs (a worker's shutdown, for example) would only print tracebacks.
                silence_logs=logging.CRITICAL,
            )
        client = distributed.Client(cluster, timeout=connect_timeout_s)
        try:
            yield client
        except BaseException:  # KeyboardInterrupt: no run in flight is waited for
            _kill_local_workers(cluster)
            raise
        finally:
            client.close()
            cluster.close()


def _kill_local_workers(cluster: Any) -> None:
    """Kill a LocalCluster's worker processes now, as ``_stop`` does the pool's.

    Its workers ignore SIGINT, so without this ``cluster.close`` would wait for the runs
    in flight to finish. The nanny is told first not to start a replacement."""
    for nanny in list(getattr(cluster, "workers", {}).values()):
        if hasattr(nanny, "auto_restart"):
            nanny.auto_restart = False
        process = getattr(getattr(nanny, "process", None), "process", None)  # no public handle
        pid = getattr(process, "pid", None)
        if pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def execute_dask(
    tasks: Sequence[RunTask],
    on_outcome: OutcomeCallback,
    client: Any,
    retries: int = 1,
    run_timeout_s: float | None = None,
    poll_s: float = 0.05,
) -> None:
    """Stream ``tasks`` through a dask client with ``as_completed``.

    In flight are at most as many runs as the cluster has worker threads, so a run's time
    since submission is its running time and ``run_timeout_s`` can be enforced without
    counting queueing (a run past it is cancelled and recorded failed). A run whose worker
    died (any error from the future: ``run_one`` itself never raises) is submitted again,
    alone, up to ``retries`` times, then recorded failed."""
    distributed = import_distributed()
    queue = list(reversed(tasks))
    attempts: dict[int, int] = {}
    submitted_at: dict[Any, float] = {}
    owner: dict[Any, tuple[int, RunTask]] = {}
    slots = max(1, sum(client.nthreads().values()) or 1)
    completed = distributed.as_completed()
    index = 0
    pending_index: list[tuple[int, RunTask]] = []

    def submit(position: int, task: RunTask) -> None:
        attempts[position] = attempts.get(position, 0) + 1
        future = client.submit(run_one, task, pure=False)
        owner[future] = (position, task)
        submitted_at[future] = time.monotonic()
        completed.add(future)

    def lost(position: int, task: RunTask, why: str) -> None:
        if attempts[position] <= retries:
            pending_index.append((position, task))
        else:
            on_outcome(
                failed_outcome(
                    task, _lost_message(task, attempts[position], why), attempts=attempts[position]
                )
            )

    while queue or pending_index or owner:
        if pending_index:
            # A retry runs alone, once everything else has finished: a worker that dies
            # takes every run queued on it, so only alone does a run's fate say whether it
            # was the one that killed it (the process executor's rule too).
            if not owner:
                submit(*pending_index.pop(0))
        else:
            while queue and len(owner) < slots:
                submit(index, queue.pop())
                index += 1
        batch = completed.next_batch(block=False)
        if not batch:
            if run_timeout_s is not None:
                now = time.monotonic()
                for future in [f for f, t0 in submitted_at.items() if now - t0 > run_timeout_s]:
                    position, task = owner.pop(future)
                    submitted_at.pop(future)
                    future.cancel()
                    # a timed-out run is not retried: it would most likely time out again
                    on_outcome(
                        failed_outcome(
                            task,
                            f"Timeout: {task.label()} ran longer than {run_timeout_s:g} s",
                            run_timeout_s,
                            attempts=attempts[position],
                        )
                    )
            time.sleep(poll_s)
            continue
        for future in batch:
            if future not in owner:  # already recorded (timed out and cancelled)
                continue
            position, task = owner.pop(future)
            submitted_at.pop(future)
            try:
                outcome = future.result()
            except Exception as exc:  # KilledWorker, CommClosedError, CancelledError, ...
                lost(position, task, f"{type(exc).__name__}: {exc}")
                continue
            outcome.row["attempts"] = attempts[position]
            on_outcome(outcome)


def execute(
    tasks: Sequence[RunTask],
    on_outcome: OutcomeCallback,
    executor: str = "serial",
    jobs: int = 1,
    retries: int = 1,
    run_timeout_s: float | None = None,
    dask_scheduler: str | None = None,
) -> None:
    """Run ``tasks`` on ``executor``, calling ``on_outcome`` in the parent as each finishes."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if not tasks:
        return
    if executor == "serial":
        execute_serial(tasks, on_outcome)
    elif executor == "process":
        execute_process(tasks, on_outcome, jobs=jobs, retries=retries)
    else:
        with dask_client(dask_scheduler, jobs) as client:
            execute_dask(tasks, on_outcome, client, retries=retries, run_timeout_s=run_timeout_s)
