"""The simulator loop: schedule → motion → ledger, one step at a time. The only code that deposits.

    k = 0:      deposit the starts; the schedule picks the first hole
    k → k+1:    the schedule says stay or leave (reading ρ_k), the motion gives positions[k+1],
                the ledger deposits them and returns V_{k+1}
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
from contextlib import contextmanager

import numpy as np

from .density import DensityLedger, Grid
from .errors import FlagError, ResourceError, SolverError
from .problem import Problem
from .schedule.visits import VisitTracker
from .trace import Trace

SCHEDULES = ("greedy", "planned", "none")
MOTIONS = ("paper", "mpc", "smc")
LAWS = ("nearest", "gradient", "combined")

#: Default guard: refuse grids above this many cells (raise with ``max_cells`` / ``--max-cells``).
MAX_CELLS = 20_000_000
#: Measured peak memory of the grid and ledger per cell (bytes; 77 at 2·10⁷ cells, 98 at 4·10⁶).
BYTES_PER_CELL = 100
#: Share of the machine's memory a run may plan to use.
MEMORY_SHARE = 0.8


def physical_memory() -> int:
    """Bytes of RAM on this machine (0 if unknown)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 0


def trace_bytes(steps: int, agents: int) -> int:
    """Memory of a trace: positions (K+1)·N·2 float64, V, target, phase."""
    return (steps + 1) * (agents * 16 + 8 + 8 + 1)


def check_resources(problem: Problem, steps: int, agents: int, *, max_cells: int = MAX_CELLS,
                    memory: int | None = None) -> None:
    """Refuse, before allocating, a grid above ``max_cells`` or a run (grid, ledger and trace) that
    would need more than 80 % of the machine's memory — with the size it would need."""
    nx, ny = problem.domain.shape
    cells = nx * ny
    if cells > max_cells:
        raise ResourceError(f"{problem.source}: domain.resolution: grid of {nx} x {ny} = {cells:,} cells "
                            f"(~{cells * BYTES_PER_CELL / 2**30:.1f} GiB) exceeds the limit of {max_cells:,} "
                            f"cells; coarsen the resolution or raise --max-cells")
    memory = physical_memory() if memory is None else memory
    grid_need, trace_need = cells * BYTES_PER_CELL, trace_bytes(steps, agents)
    if memory and grid_need + trace_need > MEMORY_SHARE * memory:
        field = "run.steps" if trace_need > grid_need else "domain.resolution"
        raise ResourceError(f"{problem.source}: {field}: this run needs ~{(grid_need + trace_need) / 2**30:.1f} GiB "
                            f"(grid {grid_need / 2**30:.1f} GiB for {cells:,} cells, trace {trace_need / 2**30:.1f} GiB "
                            f"for {steps:,} steps x {agents} agents), over {MEMORY_SHARE:.0%} of this machine's "
                            f"{memory / 2**30:.0f} GiB")


def resolve_agents(problem: Problem, agents: int | None) -> int:
    n = problem.team_size if agents is None else agents
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise FlagError("--agents", f"found {agents!r}, expected an integer >= 1")
    if n > len(problem.agents.start):
        raise FlagError("--agents", f"found {n}, but {problem.source} lists only "
                                    f"{len(problem.agents.start)} starts in agents.start")
    return int(n)


def resolve_steps(problem: Problem, steps: int | None) -> int:
    k = problem.run.steps if steps is None else steps
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise FlagError("--steps", f"found {steps!r}, expected an integer >= 1")
    return int(k)


def make_schedule(name: str, problem: Problem, grid: Grid, n_agents: int, steps: int, **options):
    if name == "greedy":
        from .schedule.greedy import GreedySchedule
        return GreedySchedule.from_problem(problem, grid)
    if name == "planned":
        from .schedule.planned import PlannedSchedule
        return PlannedSchedule.from_problem(problem, grid, n_agents, steps, **options)
    if name == "none":
        return None
    raise FlagError("--schedule", f"found {name!r}, expected one of {', '.join(SCHEDULES)}")


def make_motion(name: str, problem: Problem, grid: Grid, n_agents: int, law: str, **options):
    if law not in LAWS:
        raise FlagError("--law", f"found {law!r}, expected one of {', '.join(LAWS)}")
    if name == "paper":
        from .motion.paper import PaperMotion
        return PaperMotion(grid, problem.agents.v_max, law)
    if name == "mpc":
        from .motion.mpc import MPCMotion
        return MPCMotion(problem, grid, n_agents, law=law, **options)
    if name == "smc":
        from .motion.smc import SMCMotion
        return SMCMotion(problem, grid, n_agents)
    raise FlagError("--motion", f"found {name!r}, expected one of {', '.join(MOTIONS)}")


def simulate(problem: Problem, *, schedule: str = "greedy", motion: str = "paper", law: str = "combined",
             steps: int | None = None, agents: int | None = None, progress: bool | None = None,
             schedule_options: dict | None = None, motion_options: dict | None = None,
             max_cells: int = MAX_CELLS, ledger_class=DensityLedger) -> Trace:
    """Run one mission on ``problem`` and return its Trace.

    ``steps`` (K) and ``agents`` (N, the first N starts) default to the problem file's (run.steps,
    agents.team). The SMC peer
    (``motion="smc"``) has no schedule; ``schedule`` is then ignored and reported as "none".
    ``progress``: a tqdm bar on stderr (default: when stderr is a terminal). ``ledger_class`` swaps
    the density core for a drop-in reimplementation (the benchmark's numpy baseline).
    """
    t0 = time.perf_counter()
    K = resolve_steps(problem, steps)
    N = resolve_agents(problem, agents)
    if motion == "smc":
        schedule, law = "none", None
    elif schedule == "none":
        raise FlagError("--schedule", f"found 'none', expected one of greedy, planned with --motion {motion}")
    check_resources(problem, K, N, max_cells=max_cells)
    grid = Grid.from_problem(problem)
    ledger = ledger_class(grid, N, max_steps=K)
    sched = make_schedule(schedule, problem, grid, N, K, **(schedule_options or {}))
    mover = make_motion(motion, problem, grid, N, law or "combined", **(motion_options or {}))

    V = np.empty(K + 1)
    positions = np.empty((K + 1, N, 2))
    target = np.zeros(K + 1, dtype=np.int64)
    phase = np.zeros(K + 1, dtype=np.int8)
    bar = None
    try:
        with interrupts_deferred() as interrupt:
            mission = Mission.begin(problem, grid, ledger, sched, mover, N)
            mission.interrupt = interrupt
            if sched is not None and hasattr(sched, "attach"):
                sched.attach(mission)   # a schedule that looks ahead simulates clones of this mission
            tracker = mission.tracker
            positions[0], V[0] = mission.pos, mission.V
            first = tracker.target if sched is not None else None
            target[0], phase[0] = tracker.target, tracker.all_arrived
            bar = progress_bar(K, progress)
            for k in range(K):
                mission.check_interrupt()   # Ctrl-C, taken between steps (never inside a kernel)
                try:
                    V[k + 1] = mission.advance(sched.decide(k, ledger, tracker) if sched is not None else None)
                except FloatingPointError as exc:
                    raise SolverError(f"motion {motion!r} gave a non-finite position at step {k + 1} "
                                      f"({exc}); nothing was written") from None
                positions[k + 1] = mission.pos
                target[k + 1], phase[k + 1] = tracker.target, tracker.all_arrived
                if bar is not None and (k + 1) % 100 == 0:
                    bar.update(100)
    finally:
        if bar is not None:
            bar.close()
    if sched is not None:
        tracker.close(K, complete=False)

    extra = {}
    for part in (sched, mover):
        if part is not None and hasattr(part, "stats"):
            extra.update(part.stats())
    lower, upper = problem.domain.lower, problem.domain.upper
    return Trace(problem=problem.name, schedule=schedule, motion=motion, law=law, V=V, positions=positions,
                 target=target, phase=phase, visits=tracker.visits, first_hole=first,
                 grid={"lower": list(lower), "upper": list(upper), "resolution": problem.domain.resolution,
                       "shape": list(grid.shape)},
                 wall_seconds=time.perf_counter() - t0, extra=extra)


class Mission:
    """The state one step of the flow changes: the ledger, the positions and the visit tracker.

    ``advance(leave)`` is the whole step k → k+1 (apply the schedule's departure, move, deposit,
    classify); ``simulate`` drives it and records the trace, and a schedule that looks ahead runs
    ``clone()``s of it — so a look-ahead is the very same computation as the run it predicts.
    """

    __slots__ = ("ledger", "mover", "tracker", "pos", "k", "V", "V_sum", "scheduled", "interrupt")

    def __init__(self, ledger, mover, tracker, pos, k, V, V_sum, scheduled, interrupt=None):
        self.ledger, self.mover, self.tracker, self.pos = ledger, mover, tracker, pos
        self.k, self.V, self.V_sum, self.scheduled = k, V, V_sum, scheduled
        self.interrupt = interrupt   # the run's Ctrl-C flag, for loops that simulate clones

    def check_interrupt(self) -> None:
        if self.interrupt is not None and self.interrupt.requested:
            raise KeyboardInterrupt

    @classmethod
    def begin(cls, problem: Problem, grid: Grid, ledger, sched, mover, n_agents: int) -> "Mission":
        """Step 0: deposit the starts; the schedule (if any) picks the first hole."""
        pos = problem.starts(n_agents).copy()
        V0 = ledger.deposit(pos)
        mission = cls(ledger, mover, VisitTracker(grid, n_agents), pos, 0, V0, V0, sched is not None)
        if sched is not None:
            mission.first_visit(sched.first_hole(ledger, pos))
        return mission

    def first_visit(self, hole: int) -> None:
        """(Re)start the mission's first visit, at step 0, for ``hole``."""
        self.tracker.begin(0, hole, 0, self.ledger.omega2_mass(), self.pos)

    def advance(self, leave) -> float:
        """One step: leave for ``leave.hole`` first if given, move, deposit; returns V_{k+1}."""
        tracker = self.tracker
        if leave is not None:
            tracker.close(self.k, capped=leave.capped)
            tracker.begin(self.k, leave.hole, leave.cycle, self.ledger.omega2_mass(), self.pos)
        self.pos = self.mover.step(self.ledger, self.pos, tracker.in_hole, tracker.target)
        self.V = self.ledger.deposit(self.pos)
        self.k += 1
        self.V_sum += self.V
        if self.scheduled:
            tracker.observe(self.k, self.pos)
        return self.V

    def clone(self) -> "Mission":
        """An independent copy (the grid and the motion model are shared; a stateful motion cannot
        be cloned and says so)."""
        if getattr(self.mover, "stateful", False):
            raise TypeError(f"motion {self.mover.name!r} keeps state between steps and cannot be cloned")
        return Mission(self.ledger.copy(), self.mover, self.tracker.copy(), self.pos.copy(), self.k,
                       self.V, self.V_sum, self.scheduled, self.interrupt)


class _Interrupt:
    requested = False


@contextmanager
def interrupts_deferred():
    """While the loop runs, SIGINT only sets a flag that the loop reads between steps: a
    KeyboardInterrupt raised inside a compiled kernel would surface as a SystemError."""
    flag = _Interrupt()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        flag.requested = True

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # the caller ignores Ctrl-C: keep it so
        yield flag
        return
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


# -- running independent simulations on the machine's cores -------------------------------------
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


def progress_bar(total: int, progress: bool | None, unit: str = "step", **options):
    """A tqdm bar on stderr, or None: ``progress`` None means 'when stderr is a terminal'."""
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm
    tqdm.monitor_interval = 0   # no monitor thread: a run's look-ahead may fork workers (see fork_workers)
    return tqdm(total=total, unit=unit, file=sys.stderr, leave=False, **options)
