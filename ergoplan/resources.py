"""Sizes of a run: the horizon K and team N a request resolves to, and the one memory guard that
refuses, before anything is allocated, whatever grows with the input beyond this machine: the grid and
ledger, the trace, the SMC peer's mode arrays, the MPC's NLP, a report's runs and a sweep's runs."""
from __future__ import annotations

import math
import os

import numpy as np

from .errors import FlagError, ResourceError
from .problem import MAX_CELLS, Problem, SMCSettings

#: Measured peak memory of the grid and ledger per cell (bytes; 77 at 2·10⁷ cells, 98 at 4·10⁶ with the
#: threshold heap; the thresholds' calendar takes about as much: examples/bench_big_map.py --n 2000's run
#: peaked at 529 MiB against the heap's 533).
BYTES_PER_CELL = 100
#: Share of the machine's memory a run may plan to use.
MEMORY_SHARE = 0.8
#: SMC peer: (modes, modes) float64 arrays alive at once (h, 1/h, Λ, φ, C and a step's temporaries).
SMC_ARRAYS = 12
#: MPC: bytes of CasADi expression graph and solver workspace per pair of (horizon point, agent)
#: positions (the NLP's overlap terms grow as (H·N)²; see ergoplan/motion/mpc/nlp.py).
MPC_BYTES_PER_PAIR = 4096
#: No-go zones: peak bytes per node of the free-space graph while it is built (8 neighbour slots of
#: float64 length, int32 index and the int64 temporaries of its assembly: tracemalloc saw ~230 per node on
#: a 360,000-node graph, tests/test_hardening.py), per node and hole the cached shortest-path tree (float64
#: distance, int32 predecessor), and per grid cell the blocked masks and their temporaries.
ZONE_BYTES_PER_NODE = 256
ZONE_BYTES_PER_NODE_AND_HOLE = 12
ZONE_BYTES_PER_CELL = 8
#: Most runs one sweep file may expand to (each writes a folder and a row).
MAX_SWEEP_RUNS = 100_000


#: glibc mallopt parameter, and the size from which allocations are mapped pages of their own.
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 1 << 20


def map_large_allocations() -> bool:
    """Have glibc serve every allocation of at least 1 MiB from pages of its own (mmap), so that a
    grid-sized array freed while a map loads goes back to the system, and a zeroed one (the ledger's)
    takes memory only where it is written. By default the threshold rises with each such free up to
    32 MiB, above a float64 array of 4·10⁶ cells, which is then served from retained heap and cleared
    page by page. Returns whether the setting took (False off glibc)."""
    import ctypes
    try:
        return bool(ctypes.CDLL(None).mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    except (OSError, AttributeError, TypeError):  # pragma: no cover - not glibc
        return False


def physical_memory() -> int:
    """Bytes of RAM on this machine (0 if unknown)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 0


def trace_bytes(steps: int, agents: int) -> int:
    """Memory of a trace: positions (K+1)·N·2 float64, V, target, phase."""
    return (steps + 1) * (agents * 16 + 8 + 8 + 1)


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB"


def motion_bytes(problem: Problem, motion: str | None, agents: int) -> tuple[int, str]:
    """Memory the motion model allocates beyond the grid and trace, and the field that sets it."""
    if motion == "smc":
        return SMC_ARRAYS * 8 * problem.smc.modes ** 2, "smc.modes"
    if motion == "mpc":
        points = problem.mpc.horizon * agents
        return MPC_BYTES_PER_PAIR * points * (points - 1) // 2, "mpc.horizon"
    return 0, ""


def zone_bytes(problem: Problem) -> int:
    """Memory of the no-go zones' free space: the shortest-path graph over the (coarsened) cells and one
    cached path tree per hole (bytes; 0 without zones)."""
    if not problem.nogo:
        return 0
    from .maps.nogo import MAX_GRAPH_NODES
    nx, ny = problem.domain.shape
    f = max(1, math.ceil(math.sqrt(nx * ny / MAX_GRAPH_NODES)))
    nodes = -(-nx // f) * -(-ny // f)
    return nodes * (ZONE_BYTES_PER_NODE + ZONE_BYTES_PER_NODE_AND_HOLE * problem.n_holes) + nx * ny * ZONE_BYTES_PER_CELL


def grid_bytes(problem: Problem) -> int:
    """Memory of the grid and ledger and of the zones' free space (bytes)."""
    nx, ny = problem.domain.shape
    return nx * ny * BYTES_PER_CELL + zone_bytes(problem)


def run_bytes(problem: Problem, steps: int, agents: int, motion: str | None = None) -> int:
    """Planned peak memory of one run: grid and ledger (with the zones' paths), trace, the motion's own
    arrays (bytes)."""
    return grid_bytes(problem) + trace_bytes(steps, agents) + motion_bytes(problem, motion, agents)[0]


def check_resources(problem: Problem, steps: int, agents: int, *, max_cells: int = MAX_CELLS,
                    memory: int | None = None, motion: str | None = None, copies: int = 1,
                    what: str = "this run") -> None:
    """Refuse (ResourceError, exit 2), before allocating, a grid above ``max_cells`` or a run (grid,
    ledger, trace and the ``motion``'s own arrays: SMC modes², MPC (horizon·agents)²) that would need more
    than 80 % of the machine's memory — naming the field that makes it large and the size it would need.
    ``copies``: runs held at once (parallel workers)."""
    nx, ny = problem.domain.shape
    cells = nx * ny
    if cells > max_cells:
        raise ResourceError(f"{problem.source}: domain.resolution: grid of {nx} x {ny} = {cells:,} cells "
                            f"(~{cells * BYTES_PER_CELL / 2**30:.1f} GiB) exceeds the limit of {max_cells:,} "
                            f"cells; coarsen the resolution or raise --max-cells")
    if motion == "smc" and problem.smc.modes > max(nx, ny):
        default = " (the default)" if problem.smc.modes == SMCSettings.modes else ""
        raise ResourceError(f"{problem.source}: smc.modes: found {problem.smc.modes}{default}, expected at most "
                            f"{max(nx, ny)} (the cells along the grid's longer axis: finer cosines alias on "
                            f"the cell centres)")
    memory = physical_memory() if memory is None else memory
    grid_need, trace_need = grid_bytes(problem), trace_bytes(steps, agents)
    motion_need, motion_field = motion_bytes(problem, motion, agents)
    parts = {"domain.resolution": grid_need, "run.steps": trace_need}
    if motion_field:
        parts[motion_field] = motion_need
    need = copies * sum(parts.values())
    if memory and need > MEMORY_SHARE * memory:
        field = max(parts, key=parts.get)
        zones = f" (no-go paths {_gib(zone_bytes(problem))} of it)" if problem.nogo else ""
        detail = (f"grid {_gib(grid_need)} for {cells:,} cells{zones}, trace {_gib(trace_need)} for {steps:,} steps "
                  f"x {agents} agents")
        if motion == "smc":
            detail += f", SMC {_gib(motion_need)} for {problem.smc.modes} modes per axis"
        elif motion == "mpc":
            detail += f", MPC {_gib(motion_need)} for horizon {problem.mpc.horizon} x {agents} agents"
        if copies > 1:
            detail += f"; {copies} at once"
        detail = (f"{what} needs ~{_gib(need)} ({detail}), over {MEMORY_SHARE:.0%} of this machine's "
                  f"{memory / 2**30:.0f} GiB")
        raise ResourceError(f"{problem.source}: {field}: {detail}", field=field, detail=detail)


def check_runs(problem: Problem, specs, workers: int, *, memory: int | None = None, kept: int | None = None,
               what: str = "these runs") -> None:
    """Refuse a set of runs (RunSpec with agents and steps resolved) that would not fit at once:
    each alone (check_resources), ``workers`` of the largest at the same time, plus the traces of
    ``kept`` of them held in memory afterwards (a report reads them all back; default all)."""
    specs = list(specs)
    if not specs:
        return
    for spec in specs:
        check_resources(problem, spec.steps, spec.agents, memory=memory, motion=spec.motion)
    sizes = sorted((run_bytes(problem, s.steps, s.agents, s.motion) for s in specs), reverse=True)
    traces = sorted((trace_bytes(s.steps, s.agents) for s in specs), reverse=True)
    need = sum(sizes[:max(1, workers)]) + sum(traces[:len(traces) if kept is None else kept])
    memory = physical_memory() if memory is None else memory
    if memory and need > MEMORY_SHARE * memory:
        K = max(s.steps for s in specs)
        detail = (f"{what} need ~{_gib(need)} ({len(specs)} runs of up to {K:,} steps, "
                  f"{min(workers, len(specs))} at once, every trace kept), over {MEMORY_SHARE:.0%} of this "
                  f"machine's {memory / 2**30:.0f} GiB")
        raise ResourceError(f"{problem.source}: run.steps: {detail}", field="run.steps", detail=detail)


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


