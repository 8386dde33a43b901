"""Running independent simulations side by side.

``run_tasks``: forked workers on this machine's cores whose tasks are inherited (nothing pickled but
the results), a pool of its own that no lock held at the fork can hang, for the look-ahead's candidate
simulations. ``run_jobs``: whole runs, serially in-process, on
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
from .io import HELD, LEFT_TO_PARENT, child_signals, signals_deferred

_FORKED: list = []   # the tasks of the current run_tasks call, inherited by its forked workers


class _Interrupted:
    """A forked task's result when it raised KeyboardInterrupt: the interrupt flag it read was set in
    the parent before the fork (a signal between the parent's last look at it and the workers' start)."""


def _death(exitcode: int) -> str:
    """How a process ended, from its exit code: "died of SIGKILL", "exited with code 1"."""
    if exitcode < 0:
        try:
            return f"died of {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"died of signal {-exitcode}"
    return f"exited with code {exitcode}"


def _serve_tasks(conn, parent: int) -> None:
    """A worker's loop: run the inherited task whose index it is sent, send back its result, until told
    to stop. It shares no lock with anyone (its own pipe, no queue), and it ends by ``os._exit``: no
    interpreter teardown, no flush of the stdio buffers it inherited (another thread of the parent may
    have held their locks at the fork)."""
    # Ctrl-C is the parent's to take; the parent ends workers with SIGTERM, which must kill them quietly
    # (not raise inside a task); and a worker dies with its parent, even by SIGKILL
    child_signals(parent)
    while True:
        try:
            i = conn.recv()
        except (EOFError, OSError):
            break
        if i is None:
            break
        try:
            answer = ("ok", i, _FORKED[i]())
        except KeyboardInterrupt:
            # not raised here: the parent raises it (the flag it read was set before the fork)
            answer = ("ok", i, _Interrupted())
        except BaseException as exc:  # noqa: BLE001 - the parent raises it as the call's error
            answer = ("error", i, exc)
        try:
            conn.send(answer)
        except Exception:  # noqa: BLE001 - a result or an exception that does not pickle
            conn.send(("error", i, RuntimeError(f"{type(answer[2]).__name__}: {answer[2]}")))
    os._exit(0)


def _cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def fork_workers(requested: int | None = None) -> int:
    """How many forked worker processes ``run_tasks`` or the split MPC may use here: ``requested`` (None:
    every core this process may run on), but 1 where forking is unsafe or unwelcome — no fork on this
    platform, a daemonic process (the report's and sweep's workers: the cores are already taken), or a
    thread other than the main one (a worker's PR_SET_PDEATHSIG follows the thread that forked it), or
    other threads alive while OpenBLAS runs a pool of threads (``_blas_fork_may_hang``). Other threads alive
    are otherwise no reason (a Dask client, threads holding the stdio or logging locks): the workers share
    no lock with them or with each other, and touch nothing of theirs (see ``run_tasks``)."""
    if requested is None:
        requested = _cores()
    import multiprocessing as mp
    if (requested <= 1 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon
            or threading.current_thread() is not threading.main_thread() or _blas_fork_may_hang()):
        return 1
    return int(requested)


def _blas_fork_may_hang() -> bool:
    """Whether ``os.fork`` may wait for ever in OpenBLAS's own fork handler: other threads are alive and an
    OpenBLAS library loaded here (numpy's, CasADi's) runs more than one thread. The handler (a
    ``pthread_atfork`` prepare hook) shuts the BLAS pool down and joins its threads, and when another thread
    is in a multithreaded BLAS call at that moment the join can wait for ever — seen: ``blas_thread_shutdown_``
    in ``pthread_join`` under ``os.fork``, the look-ahead beside a thread of matrix products, 1 fork in ~4.
    With one BLAS thread there is no pool (the executable runs so: ``cli.console`` sets
    OPENBLAS_NUM_THREADS=1), and with no other thread no BLAS call can be under way at the fork.
    ``threadpoolctl`` finds the BLAS libraries loaded."""
    if threading.active_count() <= 1:
        return False
    from threadpoolctl import threadpool_info

    return any(lib.get("internal_api") == "openblas" and (lib.get("num_threads") or 1) > 1
               for lib in threadpool_info())


def run_tasks(tasks: list, workers: int = 1, interrupt=None) -> list:
    """Call each of ``tasks`` (callables without arguments, deterministic) and return their results in
    order. With ``workers`` > 1 they run in that many forked processes, which inherit the tasks and the
    state they read (copy-on-write: nothing is pickled but the task indices and the results), so the
    results are the serial ones. A Ctrl-C or SIGTERM noted on ``interrupt`` ends the workers and raises
    KeyboardInterrupt — also one noted just before the fork, which the workers inherit and their tasks
    report; a task's exception is raised here, and a worker that dies (the OOM killer's SIGKILL, say) is
    a RuntimeError within a poll, not a wait for its lost task. Workers ignore SIGINT, die of SIGTERM,
    and die with this process.

    A pool of its own, not multiprocessing's: each worker has its own pipe, on which it is handed the
    next task index as it returns a result. There is no task queue whose lock a worker could die holding,
    no pool thread that forks replacements while other threads run, and a worker never runs the
    interpreter's exit (it ends by ``os._exit``); so no worker can wait on a lock that was held when it
    was forked, whatever other threads this process has."""
    global _FORKED
    if workers <= 1 or len(tasks) < 2:
        return [task() for task in tasks]
    if interrupt is not None and interrupt.requested:   # noted already: fork no workers for it
        raise KeyboardInterrupt
    import warnings
    from multiprocessing.connection import wait

    _FORKED = tasks
    procs: list[_Forked] = []
    finished = False
    try:
        # the workers start with SIGINT/SIGTERM held until their child_signals; one held here is taken
        # as the block ends, with every worker listed (the finally below ends them)
        with signals_deferred(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)   # Python ≥ 3.12: "multi-threaded … fork()"
            for _ in range(min(workers, len(tasks))):
                procs.append(_Forked())
        results: list = [None] * len(tasks)
        busy = {}                          # connection → its worker
        following = iter(range(len(tasks)))
        for proc in procs:
            proc.conn.send(next(following))
            busy[proc.conn] = proc
        left = len(tasks)
        while left:
            for conn in wait(list(busy), timeout=0.05):
                try:
                    kind, i, value = conn.recv()
                except (EOFError, OSError):
                    raise RuntimeError(f"a worker process of the look-ahead {busy[conn].death()} before its "
                                       f"simulation ended (out of memory?)") from None
                if kind == "error":
                    raise value
                results[i] = value
                left -= 1
                nxt = next(following, None)
                if nxt is None:
                    conn.send(None)
                    del busy[conn]
                else:
                    conn.send(nxt)
            if interrupt is not None and interrupt.requested:
                raise KeyboardInterrupt
            dead = [proc for proc in busy.values() if proc.exitcode() is not None]
            if dead and left:
                raise RuntimeError(f"a worker process of the look-ahead {dead[0].death()} before its "
                                   f"simulation ended (out of memory?)")
        if any(isinstance(r, _Interrupted) for r in results):
            raise KeyboardInterrupt
        finished = True                    # every worker was told to stop
        return results
    finally:
        _FORKED = []
        for proc in procs:
            proc.end(gently=finished)


class _Forked:
    """One worker of ``run_tasks``: forked here by ``os.fork`` (not multiprocessing's Process, whose
    start flushes this process's stdio first — a wait for ever when another thread holds their lock),
    serving ``_serve_tasks`` on its end of a pipe."""

    def __init__(self):
        from multiprocessing.connection import Pipe

        parent = os.getpid()
        self.conn, theirs = Pipe()
        self.pid = os.fork()
        if self.pid == 0:                  # the worker
            try:
                self.conn.close()
                _serve_tasks(theirs, parent)
            finally:
                os._exit(1)
        theirs.close()
        self._status: int | None = None

    def exitcode(self) -> int | None:
        """The worker's exit code (−signal when a signal ended it), None while it runs."""
        if self._status is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self._status = os.waitstatus_to_exitcode(status)
        return self._status

    def death(self) -> str:
        deadline = time.monotonic() + 1.0
        while self.exitcode() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        code = self.exitcode()
        return "ended" if code is None else _death(code)

    def end(self, gently: bool) -> None:
        """Reap the worker: told to stop already (``gently``), else SIGTERM — its default, it dies at once,
        even mid-task — and SIGKILL if it has not died within 5 s."""
        if not gently and self.exitcode() is None:
            try:
                os.kill(self.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 5.0
        while self.exitcode() is None:
            if time.monotonic() > deadline:
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
                self._status = -signal.SIGKILL
                break
            time.sleep(0.005)
        self.conn.close()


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
        shared = _scatter_shared(client, jobs)
        futures = {client.submit(fn, *(shared.get(id(a), a) for a in job.args), pure=False,
                                 key=f"ergoplan-{tag}-{i}-{job.name}", priority=job.priority): i
                   for i, job in enumerate(jobs)}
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


def _scatter_shared(client, jobs: list[Job]) -> dict:
    """id → Future of each argument object that several jobs pass (the problem, with a map's raster: MiB),
    sent to the cluster once instead of inside every job's task (Dask warns of such large graphs).
    Scalars and strings travel in the task as before."""
    seen: dict[int, list] = {}
    for job in jobs:
        for a in job.args:
            if not isinstance(a, (int, float, str, bytes, bool, type(None))):
                seen.setdefault(id(a), [a, 0])[1] += 1
    objects = [a for a, uses in seen.values() if uses > 1]
    if not objects:
        return {}
    # a list of the objects: each one object of the cluster (scatter splits a list or dict given alone)
    return {id(a): f for a, f in zip(objects, client.scatter(objects, hash=False))}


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
