"""Running independent simulations side by side.

``run_tasks``: a fork pool on this machine's cores whose tasks are inherited (nothing pickled but the
results), for the look-ahead's candidate simulations. ``run_jobs``: whole runs, serially in-process, on
a local Dask cluster (loopback, single-threaded worker processes) or on an existing scheduler — the one
runner of sweeps and ensembles, so either can go to a cluster unchanged.
"""
from __future__ import annotations

import logging
import os
import signal
import threading
import uuid
from contextlib import ExitStack
from dataclasses import dataclass

from .errors import FlagError, one_line

_FORKED: list = []   # the tasks of the current run_tasks call, inherited by its forked workers


def _forked_task(i: int):
    return _FORKED[i]()


def _worker_ignores_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to take


def fork_workers(requested: int | None = None) -> int:
    """How many forked worker processes ``run_tasks`` may use here: ``requested`` (None: every core this
    process may run on), but 1 where forking is unsafe or unwelcome — no fork on this platform, a
    daemonic process (the report's and sweep's workers: the cores are already taken), or another
    thread alive (a fork copies only the calling thread, and any lock another one held)."""
    if requested is None:
        requested = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    import multiprocessing as mp
    if (requested <= 1 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon
            or threading.current_thread() is not threading.main_thread() or threading.active_count() > 1):
        return 1
    return int(requested)


def run_tasks(tasks: list, workers: int = 1, interrupt=None) -> list:
    """Call each of ``tasks`` (callables without arguments, deterministic) and return their results in
    order. With ``workers`` > 1 they run in that many forked processes, which inherit the tasks and the
    state they read (copy-on-write: nothing is pickled but the results), so the results are the serial
    ones. A Ctrl-C noted on ``interrupt`` ends the workers and raises KeyboardInterrupt; a task's
    exception is raised here."""
    global _FORKED
    if workers <= 1 or len(tasks) < 2:
        return [task() for task in tasks]
    import multiprocessing as mp
    _FORKED = tasks
    try:
        with mp.get_context("fork").Pool(min(workers, len(tasks)), initializer=_worker_ignores_sigint) as pool:
            pending = pool.map_async(_forked_task, range(len(tasks)), chunksize=1)
            while not pending.ready():
                pending.wait(0.05)
                if interrupt is not None and interrupt.requested:
                    raise KeyboardInterrupt   # leaving the with-block terminates the workers
            return pending.get()
    finally:
        _FORKED = []


@dataclass(frozen=True)
class Job:
    """One call ``fn(*args)`` of ``run_jobs``: ``name`` labels it, higher ``priority`` starts first."""

    args: tuple
    name: str
    priority: float = 0.0


def run_jobs(fn, jobs: list[Job], done, *, workers: int | None = None, scheduler: str | None = None) -> None:
    """Call ``fn(*job.args)`` for every job and hand each result to ``done(i, result)`` as it arrives.

    ``fn`` must not raise (return the failure instead: one bad run cannot stop the others); a job whose
    result is lost on the way (a dead worker, a result that cannot travel) gives ``done(i, exc)``.
    ``workers``: a local Dask cluster of that many single-threaded worker processes on loopback;
    ``scheduler``: the address of an existing Dask scheduler; neither: serial, in this process.
    """
    if workers is not None and scheduler is not None:
        raise FlagError("--workers", "cannot be combined with --scheduler")
    if workers is None and scheduler is None:
        for i, job in enumerate(jobs):
            done(i, fn(*job.args))
        return
    from distributed import Client, LocalCluster, as_completed

    with ExitStack() as stack:
        if workers is not None:
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout=10))
            except (OSError, ValueError, TypeError) as exc:
                raise FlagError("--scheduler", f"cannot connect to {scheduler!r} ({one_line(exc, kind=True)})") from None
        tag = uuid.uuid4().hex[:8]
        futures = {client.submit(fn, *job.args, pure=False, key=f"ergoplan-{tag}-{i}-{job.name}",
                                 priority=job.priority): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker, a result that could not travel
                result = exc
            done(futures[fut], result)
            fut.release()
