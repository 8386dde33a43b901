"""Sizes of a run: the horizon K and team N a request resolves to, and the memory guard that refuses,
before anything is allocated, a grid or trace too large for this machine."""
from __future__ import annotations

import os

import numpy as np

from .errors import FlagError, ResourceError
from .problem import Problem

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


