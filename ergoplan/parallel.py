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
import time
import uuid
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

from .errors import FlagError, one_line
# at import, in the main thread: io keeps that thread to tell a worker forked off another thread
from .io import HELD, LEFT_TO_PARENT, child_signals, forked_off_main_thread, signals_deferred

_FORKED: list = []   # the tasks of the current run_tasks call, inherited by its forked workers


class _Interrupted:
    """A forked task's result when it raised KeyboardInterrupt: the interrupt flag it read was set in
    the parent before the fork (a signal between the parent's last look at it and the pool's start)."""


def _forked_task(i: int):
    try:
        return _FORKED[i]()
    except KeyboardInterrupt:
        # not raised here: a KeyboardInterrupt escaping a pool worker prints its traceback and kills the
        # worker; the parent raises it instead
        return _Interrupted()


def _death(exitcode: int) -> str:
    """How a process ended, from its exit code: "died of SIGKILL", "exited with code 1"."""
    if exitcode < 0:
        try:
            return f"died of {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"died of signal {-exitcode}"
    return f"exited with code {exitcode}"


def _worker_init(parent: int) -> None:
    # Ctrl-C is the parent's to take; the pool ends workers with SIGTERM, which must kill them
    # quietly (not raise inside a task); and a worker dies with its parent, even by SIGKILL
    child_signals(parent)
    if forked_off_main_thread():
        # forked by the pool's worker-handler thread to replace a worker that died: run_tasks ends the
        # pool as it sees the death, so this one takes no task (nor the task queue's lock) and only waits
        # for the pool's SIGTERM — or for its parent's death, which sends it no signal (see child_signals)
        while os.getppid() == parent:
            time.sleep(0.1)
        os._exit(0)


def _cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def fork_workers(requested: int | None = None) -> int:
    """How many forked worker processes ``run_tasks`` or the split MPC may use here: ``requested`` (None:
    every core this process may run on), but 1 where forking is unsafe or unwelcome — no fork on this
    platform, a daemonic process (the report's and sweep's workers: the cores are already taken), or
    another thread alive (a fork copies only the calling thread, and any lock another one held)."""
    if requested is None:
        requested = _cores()
    import multiprocessing as mp
    if (requested <= 1 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon
            or threading.current_thread() is not threading.main_thread() or threading.active_count() > 1):
        return 1
    return int(requested)


def run_tasks(tasks: list, workers: int = 1, interrupt=None) -> list:
    """Call each of ``tasks`` (callables without arguments, deterministic) and return their results in
    order. With ``workers`` > 1 they run in that many forked processes, which inherit the tasks and the
    state they read (copy-on-write: nothing is pickled but the results), so the results are the serial
    ones. A Ctrl-C or SIGTERM noted on ``interrupt`` ends the workers and raises KeyboardInterrupt — also
    one noted just before the fork, which the workers inherit and their tasks report; a task's
    exception is raised here, and a worker that dies (the OOM killer's SIGKILL, say) is a RuntimeError
    within a poll, not a wait for its lost task. Workers ignore SIGINT, die of SIGTERM, and die with this
    process."""
    global _FORKED
    if workers <= 1 or len(tasks) < 2:
        return [task() for task in tasks]
    if interrupt is not None and interrupt.requested:   # noted already: fork no workers for it
        raise KeyboardInterrupt
    import multiprocessing as mp

    _FORKED = tasks
    try:
        with ExitStack() as stack:
            # the workers start with SIGINT/SIGTERM held until their _worker_init (so do the pool's
            # threads, which fork any replacement); one held here is taken as the block ends, the pool
            # entered (its exit terminates it)
            with signals_deferred():
                pool = stack.enter_context(mp.get_context("fork").Pool(
                    min(workers, len(tasks)), initializer=_worker_init, initargs=(os.getpid(),)))
            # the pool's own list of its workers (private, no public accessor): until the pool ends a worker
            # exits only by dying, and the task it held is lost with it — the pool would wait for it for ever
            started = list(pool._pool)
            try:
                pending = pool.map_async(_forked_task, range(len(tasks)), chunksize=1)
                while not pending.ready():
                    pending.wait(0.05)
                    if interrupt is not None and interrupt.requested:
                        raise KeyboardInterrupt
                    dead = [p.exitcode for p in started if p.exitcode is not None]
                    if dead and not pending.ready():
                        raise RuntimeError(f"a worker process of the look-ahead {_death(dead[0])} before its "
                                           f"simulation ended (out of memory?)")
                results = pending.get()
                if any(isinstance(r, _Interrupted) for r in results):
                    raise KeyboardInterrupt
                return results
            except BaseException:
                # terminate, never kill: a worker waiting for its next task holds the task queue's lock,
                # and a killed one never gives it back, so the pool's own terminate (the with-block's
                # exit) would wait for that lock for ever. terminate() sends the waiting workers their
                # stop sentinel and ends the busy ones with SIGTERM (their default: they die at once)
                pool.terminate()
                raise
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
    import dask
    from distributed import LocalCluster, as_completed

    with ExitStack() as stack:
        # the local cluster's workers come from a fork server started with SIGINT ignored (_starting_workers)
        stack.enter_context(dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"}))
        if workers is not None:
            with _starting_workers() as started:
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       # ":0": a free port (None does not disable it, and a busy 8787 warns)
                                       dashboard_address=":0", silence_logs=logging.ERROR)
                started.append(cluster)
            stack.callback(_close, cluster)
            client = _connect(cluster, CONNECT_SECONDS)
        else:
            client = _connect(scheduler, CONNECT_SECONDS)
        stack.callback(_close, client)
        tag = uuid.uuid4().hex[:8]
        futures = {client.submit(fn, *job.args, pure=False, key=f"ergoplan-{tag}-{i}-{job.name}",
                                 priority=job.priority): i for i, job in enumerate(jobs)}
        try:
            for fut in as_completed(futures):
                try:
                    result = fut.result()
                except Exception as exc:  # noqa: BLE001 - a lost worker, a result that could not travel
                    result = exc
                done(futures[fut], result)
                fut.release()
        except BaseException:
            # an interrupt or a failure: no graceful shutdown (seconds, and tracebacks from the
            # workers); end the local cluster's processes now, then close quietly
            logging.disable(logging.CRITICAL)
            _kill_children()
            raise


#: Seconds the connection to a scheduler (TCP connect and Dask's handshake) may take.
CONNECT_SECONDS = 15.0


def _connect(address, seconds: float):
    """A distributed Client of ``address`` (a scheduler address or a LocalCluster), or FlagError
    naming --scheduler if none answers within ``seconds``: Client's own timeout does not cover the
    handshake with something that accepts the connection and then says nothing, so the whole
    connection runs on a thread with a hard deadline (a hung thread is a daemon, left behind)."""
    from distributed import Client

    box: dict = {}

    def target():
        try:
            box["client"] = Client(address, timeout=seconds)
        except BaseException as exc:  # noqa: BLE001 - reported below
            box["error"] = exc

    thread = threading.Thread(target=target, name="ergoplan-connect", daemon=True)
    thread.start()
    thread.join(seconds + 1.0)
    if "client" in box:
        return box["client"]
    where = "the local cluster" if not isinstance(address, str) else repr(_shorten(address))
    if thread.is_alive():
        raise FlagError("--scheduler", f"cannot connect to {where}: no Dask scheduler answered within "
                                       f"{seconds:g} s (is something else listening there?)")
    exc = box.get("error")
    if isinstance(exc, KeyboardInterrupt):
        raise exc
    raise FlagError("--scheduler", f"cannot connect to {where} ({one_line(exc, kind=True)[:200]}): "
                                   f"expected the address of a Dask scheduler") from None


def _shorten(text: str, width: int = 80) -> str:
    return text if len(text) <= width else text[:width - 1] + "…"


def _close(thing) -> None:
    """Close a Client or LocalCluster within a second or two, quietly, whatever state it is in."""
    try:
        thing.close(timeout=2)
    except BaseException:  # noqa: BLE001 - shutting down after a failure or an interrupt
        pass
    # distributed closes every cluster again at exit, and complains about one it could not close
    instances = getattr(type(thing), "_instances", None)
    if instances is not None and hasattr(instances, "discard"):
        instances.discard(thing)


def _kill_children() -> None:
    """SIGKILL every process this process started through multiprocessing (a local Dask cluster's
    workers): they hold no output of ours."""
    import multiprocessing as mp
    for child in mp.active_children():
        try:
            child.kill()
        except (OSError, AttributeError):
            pass


@contextmanager
def _starting_workers():
    """While a local cluster starts: SIGINT, SIGTERM and SIGHUP (``io.HELD``) only noted; a noted one then
    kills the cluster (appended by the caller to the yielded list) and is raised as the command's interrupt.

    Its worker processes must ignore SIGINT and SIGHUP (``io.LEFT_TO_PARENT``), so that a Ctrl-C or a
    hangup to the process group is the parent's alone (a worker would print a KeyboardInterrupt
    traceback, or die and be taken for a failure). They are forked by multiprocessing's fork server
    (run_jobs sets Dask's multiprocessing-method), which is started here first with those ignored; it and
    every process it forks then ignore them, whatever this process does meanwhile — so a Ctrl-C while
    the cluster starts is noted, not lost (with spawned workers SIGINT had to stay ignored for the whole
    start, a second or two, and that Ctrl-C was lost). A Ctrl-C during the fork server's own start, a
    fork and exec, is lost."""
    started: list = []
    if threading.current_thread() is not threading.main_thread():
        yield started
        return
    noted = []

    def note(signum, frame):
        noted.append(signum)

    previous = {s: signal.getsignal(s) for s in HELD}
    for s in HELD:
        signal.signal(s, signal.SIG_IGN if s in LEFT_TO_PARENT else note)
    try:
        _start_fork_server()
        for s in LEFT_TO_PARENT:
            if previous[s] is not signal.SIG_IGN:
                signal.signal(s, note)
        yield started
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        if noted:
            logging.disable(logging.CRITICAL)
            _kill_children()
            for cluster in started:
                _close(cluster)
            handler = previous[noted[0]]
            if callable(handler):
                handler(noted[0], None)
            elif handler is not signal.SIG_IGN:
                raise KeyboardInterrupt


def _start_fork_server() -> None:
    """Start multiprocessing's fork server now, if Dask's context uses one and it is not running: it
    inherits this moment's signal dispositions (SIGINT and SIGHUP ignored, in ``_starting_workers``)."""
    from distributed.utils import get_mp_context

    if get_mp_context().get_start_method() == "forkserver":
        from multiprocessing import forkserver
        forkserver.ensure_running()
