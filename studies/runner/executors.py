"""Where runs execute: in process, in a process pool, or on a dask cluster.

Every executor calls ``on_outcome`` in the parent as each run finishes. A run that kills
its worker process is retried once, alone, then recorded as failed; ``run_one`` itself
never raises, so any error from a future means the worker was lost.

* ``"serial"``: in this process;
* ``"process"``: a spawn-context process pool, restarted after a worker crash;
* ``"dask"``: a ``dask.distributed`` client on a ``LocalCluster`` or an existing scheduler.

Before the first run, a pool or cluster of more than one worker builds each distinct
controller configuration once (:func:`prepare_controller`, spread over the workers):
what a build compiles or stores goes into the mpc_zoo cache then, so that no two
workers compile the same code and no run's time holds a compiler's. Each row records
whether its run was *cold* (:func:`run_marked`): the first run of its controller in the
process that ran it, whose time holds that process's one-off costs (imports, loading
compiled code, a solver's first calls).

Pool workers die with the study's process: on Linux through the parent-death signal,
elsewhere through a thread that watches the parent, so a study killed with ``kill -9``
leaves no worker running (nor the multiprocessing resource tracker, which exits once
the last process holding its pipe has).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import mpc_zoo.controllers as controllers
from studies.runner.checks import SchedulerUnreachable
from studies.runner.config import DASK_INSTALL_HINT, EXECUTORS
from studies.runner.tasks import RunOutcome, RunTask, failed_outcome, run_one

SCHEDULER_CONNECT_TIMEOUT_S = 10.0
"""How long a client waits for an existing scheduler before the study gives up."""

OutcomeCallback = Callable[[RunOutcome], None]


def _lost_message(task: RunTask, attempts: int, why: str) -> str:
    return f"WorkerLost: {why} running {task.label()} ({attempts} attempt(s))"


_RAN_HERE: set[str] = set()
"""The controllers that have run in this process (what :func:`run_marked` reads)."""

PARENT_POLL_S = 1.0
"""How often a worker without the parent-death signal checks that its parent lives."""

_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def run_marked(task: RunTask) -> RunOutcome:
    """:func:`~studies.runner.tasks.run_one`, with the row's ``cold`` flag: whether this
    is the first run of its controller in this process (a worker's first runs pay the
    imports and first calls that later runs find done)."""
    cold = task.controller not in _RAN_HERE
    outcome = run_one(task)
    _RAN_HERE.add(task.controller)
    outcome.row["cold"] = cold
    return outcome


def _configuration(task: RunTask) -> tuple[str, str, int]:
    """What makes two tasks build the same controller (their seeds aside)."""
    return (task.controller, repr(task.settings), id(task.problem))


def distinct_configurations(tasks: Sequence[RunTask]) -> list[RunTask]:
    """One task per distinct (controller, settings, problem) of ``tasks``, in order."""
    first: dict[tuple[str, str, int], RunTask] = {}
    for task in tasks:
        first.setdefault(_configuration(task), task)
    return list(first.values())


def prepare_controller(task: RunTask) -> None:
    """Build ``task``'s controller and drop it, so that what the build compiles or stores
    (a compiled NLP, the compiled QP fill) is in the cache before the runs start.

    Never raises: a controller that cannot be built fails each of its runs with its own
    message; a build compiles under the cache's lock, so workers preparing the same
    artefact compile it once."""
    try:
        for module in task.plugins:
            controllers.load_plugin(module)
        if task.controller not in controllers.registered() or (
            controllers.spec(task.controller) != task.spec
        ):
            controllers.register(task.spec, overwrite=True)
        controllers.make(task.controller, problem=task.problem, **dict(task.settings))
    except BaseException:
        pass  # each run of this controller fails with the message, in its own row


def execute_serial(tasks: Sequence[RunTask], on_outcome: OutcomeCallback) -> None:
    for task in tasks:
        on_outcome(run_marked(task))


def _ignore_interrupts() -> None:
    # Ctrl-C goes to the whole process group: the parent alone handles it (it records
    # what finished and stops the workers), so workers print no traceback of their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _parent_death_signal() -> bool:
    """Ask Linux to SIGKILL this process when its parent dies; whether it took."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return bool(libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int) -> None:
    """Exit this process as soon as ``parent_pid`` is no longer its parent."""
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(1)


def _init_worker(parent_pid: int) -> None:
    """A pool worker's set-up: Ctrl-C left to the parent, and death with the parent.

    The parent-death signal follows the thread that started the worker: the one running
    :func:`execute_process`, which outlives its pool. A parent that died before the
    signal was set is seen by the check after it (the worker has been re-parented)."""
    _ignore_interrupts()
    if not _parent_death_signal():
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    if os.getppid() != parent_pid:
        os._exit(1)


def _process_pool(jobs: int) -> ProcessPoolExecutor:
    # spawn: workers start clean (no forked solver or thread state) and see only what the
    # task carries, the same contract as dask workers.
    return ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(os.getpid(),),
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
            outcome = pool.submit(run_marked, task).result()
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
    return _lost(
        task, _lost_message(task, attempts, "the worker process died (BrokenProcessPool)"), attempts
    )


def _lost(
    task: RunTask, message: str, attempts: int, wall_time: float = float("nan")
) -> RunOutcome:
    """The failed row of a run whose worker never returned it (not cold: it never ran)."""
    outcome = failed_outcome(task, message, wall_time, attempts=attempts)
    outcome.row["cold"] = False
    return outcome


def _prepare_in_pool(
    pool: ProcessPoolExecutor, tasks: Sequence[RunTask], jobs: int
) -> ProcessPoolExecutor:
    """Build each distinct controller configuration of ``tasks`` once, spread over the
    pool's workers, and wait for all; the pool to run on (a fresh one if a build killed
    its worker: the runs find such a controller out by themselves)."""
    if jobs < 2:
        return pool  # one worker compiles nothing twice: its first run builds it
    futures = [pool.submit(prepare_controller, t) for t in distinct_configurations(tasks)]
    wait(futures)
    if any(f.exception() is not None for f in futures) or getattr(pool, "_broken", False):
        pool.shutdown(wait=True, cancel_futures=True)
        return _process_pool(jobs)
    return pool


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
        pool = _prepare_in_pool(pool, tasks, jobs)
        while queue or in_flight:
            while queue and len(in_flight) < jobs:
                task = queue.pop()
                try:
                    in_flight[pool.submit(run_marked, task)] = task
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
                            _lost(task, _lost_message(task, 1, "the worker process died"), 1)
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


def _prepare_on_cluster(
    client: Any, tasks: Sequence[RunTask], slots: int, timeout_s: float | None
) -> None:
    """:func:`prepare_controller` for each distinct configuration of ``tasks`` on the
    cluster's workers, waited for (at most ``timeout_s``: a build that hangs is the runs'
    to time out); a worker lost meanwhile is the runs' to find out."""
    if slots < 2:
        return
    distributed = import_distributed()
    futures = [
        client.submit(prepare_controller, t, pure=False) for t in distinct_configurations(tasks)
    ]
    with contextlib.suppress(Exception):  # a timeout, a lost worker: no run depends on it
        distributed.wait(futures, timeout=timeout_s)
    for future in futures:
        future.cancel()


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

    _prepare_on_cluster(client, tasks, slots, run_timeout_s)

    def submit(position: int, task: RunTask) -> None:
        attempts[position] = attempts.get(position, 0) + 1
        future = client.submit(run_marked, task, pure=False)
        owner[future] = (position, task)
        submitted_at[future] = time.monotonic()
        completed.add(future)

    def lost(position: int, task: RunTask, why: str) -> None:
        if attempts[position] <= retries:
            pending_index.append((position, task))
        else:
            message = _lost_message(task, attempts[position], why)
            on_outcome(_lost(task, message, attempts[position]))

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
                    message = f"Timeout: {task.label()} ran longer than {run_timeout_s:g} s"
                    on_outcome(_lost(task, message, attempts[position], run_timeout_s))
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
