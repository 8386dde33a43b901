"""Running independent simulations on the machine's cores: a fork pool whose tasks are inherited
(nothing pickled but the results)."""
from __future__ import annotations

import os
import signal
import threading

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


