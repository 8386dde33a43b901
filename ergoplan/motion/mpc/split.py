"""The MPC for a split team: agents in different holes do not interact (their deposits and costs are far
apart), so each group of agents sharing a target hole is steered by its own team MPC (``MPCMotion`` for
that group's size, made once per (hole, size) and kept with its warm starts). The NLP depends on the
group's size only: the groups of one size share one build, each solving it in its own solver memory
(``TeamNLP.fork``), so that each group's solves go exactly as with a build of its own.

The groups of a step are steered side by side in threads (``threads``, default ``parallel.thread_workers``:
the cores, 1 inside a report's or sweep's worker): CasADi's solves and the numba cost kernels release the
GIL, each group reads the ledger and writes only its own MPC's state, so the positions are the serial
ones whatever the threads' order."""
from __future__ import annotations

import numpy as np

from .motion import MPCMotion


class SplitMPCMotion:
    """``step(ledger, positions, in_hole, target)`` with ``target`` (N,): one MPC per group sharing a hole."""

    name = "mpc"
    stateful = True

    def __init__(self, problem, grid, n_agents: int, law: str = "combined", *, threads: int | None = None,
                 **options):
        from ...parallel import thread_workers

        self.problem, self.grid, self.N, self.law, self.options = problem, grid, int(n_agents), law, options
        self.groups: dict[tuple[int, int], MPCMotion] = {}
        self.nlps: dict[int, object] = {}   # TeamNLP per group size: each group solves it in its own memory
        self.threads = min(thread_workers(threads), self.N)
        self._pool = None

    def step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target) -> np.ndarray:
        target = np.broadcast_to(np.asarray(target), (len(positions),))
        jobs = []
        for hole in np.unique(target):
            idx = np.flatnonzero(target == hole)
            key = (int(hole), len(idx))
            mover = self.groups.get(key)
            if mover is None:
                mover = self.groups[key] = MPCMotion(self.problem, self.grid, len(idx), self.law, nlps=self.nlps,
                                                      **self.options)
            jobs.append((mover, idx, int(hole)))

        def move(job):
            mover, idx, hole = job
            return mover.step(ledger, np.ascontiguousarray(positions[idx]), in_hole[idx], hole)

        if self.threads > 1 and len(jobs) > 1:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="ergoplan-mpc")
            moved = list(self._pool.map(move, jobs))
        else:
            moved = [move(job) for job in jobs]
        out = np.empty_like(positions)
        for (_, idx, _), new in zip(jobs, moved):
            out[idx] = new
        return out

    def close(self) -> None:
        """End the threads (the run is over)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def stats(self) -> dict:
        """The groups' MPC figures summed (counts) or pooled (solve times); ``mpc_groups`` MPCs were made,
        ``mpc_builds`` NLPs built (one per group size)."""
        movers = list(self.groups.values())
        if not movers:
            return {"mpc_groups": 0}
        out = {"mpc_groups": len(movers)}
        ms = np.concatenate([np.array(m.solve_ms) for m in movers if m.solve_ms] or [np.array([np.nan])])
        out["mpc_solve_ms_median"] = float(np.median(ms))
        out["mpc_solve_ms_p95"] = float(np.percentile(ms, 95))
        for name in ("fallbacks", "builds", "solves", "resolves", "transit_steps", "clipped", "zone_clips"):
            out[f"mpc_{name}"] = int(sum(getattr(m, name) for m in movers))
        statuses: dict[str, int] = {}
        for m in movers:
            for k, v in m.statuses.items():
                statuses[k] = statuses.get(k, 0) + v
        out["mpc_statuses"] = statuses
        out["mpc_horizon"], out["mpc_solver"] = movers[0].cfg.horizon, movers[0].cfg.solver
        return out
