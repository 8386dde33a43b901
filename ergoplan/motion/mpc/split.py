"""The MPC for a split team: agents in different holes do not interact (their deposits and costs are far
apart), so each group of agents sharing a target hole is steered by its own team MPC (``MPCMotion`` for
that group's size, made once per (hole, size) — a mixed team's per (hole, size, its agents' speeds) —
and kept with its warm starts). The NLP depends on the
group's size only: the groups of one size share one build, each solving it in its own solver memory
(``TeamNLP.fork``), so that each group's solves go exactly as with a build of its own.

The groups of a step are steered side by side in forked worker processes (``workers``, default
``parallel.fork_workers``: the cores, this process one of them; 1 — all here — inside a report's or
sweep's worker, or wherever forking is unsafe). Each group lives in one process for the whole run (its
warm starts and solver memory cannot move), placed when it first appears on the process with the
fewest agents to steer that step. A worker reads the ledger's deposits where this process makes them
(``DensityLedger.share_deposits``: S in shared memory, no copy per step) and writes only its own groups'
state, so the positions are the serial ones whatever the placement. (Two threads were tried first: the
Python around the solves holds the GIL, and two processes were faster; the README's measured figures.)"""
from __future__ import annotations

import os

import numpy as np

from ...density.ledger import KernelView
from .motion import MPCMotion

#: the counters of one group's MPCMotion that ``stats`` sums over the groups
_COUNTS = ("fallbacks", "builds", "solves", "resolves", "open_loop_steps", "transit_steps", "clipped", "zone_clips",
           "leash_walks", "leash_steps")


class SplitMPCMotion:
    """``step(ledger, positions, in_hole, target)`` with ``target`` (N,): one MPC per group sharing a hole."""

    name = "mpc"
    stateful = True

    def __init__(self, problem, grid, n_agents: int, law: str = "combined", *, workers: int | None = None,
                 **options):
        from ...parallel import fork_workers

        self.problem, self.grid, self.N, self.law, self.options = problem, grid, int(n_agents), law, options
        self.groups: dict[tuple[int, int], MPCMotion] = {}   # the groups steered in this process
        self.nlps: dict[int, object] = {}   # TeamNLP per group size: each group solves it in its own memory
        self.workers = min(fork_workers(workers), self.N)
        self._home: dict[tuple[int, int], int] = {}   # group → its process (0: this one)
        self._pool: _Workers | None = None
        self._gathered: dict = {}                      # the workers' group figures, taken at close()

    def step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target) -> np.ndarray:
        target = np.broadcast_to(np.asarray(target), (len(positions),))
        jobs = []
        mixed = self.problem.agents.mixed_speed(self.N)
        speeds = self.problem.agents.v_max_of(self.N) if mixed else None
        for hole in np.unique(target):
            idx = np.flatnonzero(target == hole)
            # a mixed team: a group's MPC is also its agents' speeds (hole, size, speeds)
            jobs.append(((int(hole), len(idx)) + ((tuple(speeds[idx].tolist()),) if mixed else ()), idx))
        if self.workers > 1 and len(jobs) > 1 and self._pool is None and hasattr(ledger, "share_deposits"):
            self._pool = _Workers(self, ledger, self.workers - 1)
        load = [0] * (self.workers if self._pool is not None else 1)
        for key, idx in sorted(jobs, key=lambda job: -len(job[1])):   # the larger groups placed first
            home = self._home.get(key)
            if home is None:
                home = self._home[key] = int(np.argmin(load))
            load[home] += len(idx)
        out = np.empty_like(positions)
        sent = {}
        for key, idx in jobs:
            if self._home[key]:
                sent.setdefault(self._home[key], []).append((key, idx))
        if sent:
            self._pool.send(ledger, {w: [(key, np.ascontiguousarray(positions[idx]), in_hole[idx])
                                         for key, idx in mine] for w, mine in sent.items()})
        for key, idx in jobs:
            if not self._home[key]:
                out[idx] = self.move(ledger, key, np.ascontiguousarray(positions[idx]), in_hole[idx])
        for w, mine in sent.items():
            for (_, idx), new in zip(mine, self._pool.receive(w)):
                out[idx] = new
        return out

    def move(self, ledger, key: tuple[int, int], positions: np.ndarray, in_hole: np.ndarray) -> np.ndarray:
        """One step of the group ``key`` = (hole, size), made here (its MPC made at its first step)."""
        mover = self.groups.get(key)
        if mover is None:
            speeds = None if len(key) < 3 else np.array(key[2], dtype=float)   # a mixed team's group
            mover = self.groups[key] = MPCMotion(self.problem, self.grid, key[1], self.law, nlps=self.nlps,
                                                  v_max=speeds, **self.options)
        return mover.step(ledger, positions, in_hole, key[0])

    def close(self) -> None:
        """Take the workers' figures and end them (the run is over)."""
        if self._pool is not None:
            try:
                self._gathered = self._pool.gather()
            finally:
                self._pool.close()
                self._pool = None

    def stats(self) -> dict:
        """The groups' MPC figures summed (counts) or pooled (solve times); ``mpc_groups`` MPCs were made,
        ``mpc_builds`` NLPs built (one per group size and process)."""
        figures = {key: _figures(m) for key, m in self.groups.items()}   # the workers' groups are not here
        figures.update(self._gathered)
        if not figures:
            return {"mpc_groups": 0}
        parts = [figures[key] for key in sorted(figures)]
        out = {"mpc_groups": len(parts)}
        ms = np.concatenate([np.array(p["solve_ms"]) for p in parts if p["solve_ms"]] or [np.zeros(0)])
        out["mpc_solve_ms_median"] = float(np.median(ms)) if ms.size else None   # no solve: null
        out["mpc_solve_ms_p95"] = float(np.percentile(ms, 95)) if ms.size else None
        for name in _COUNTS:
            out[f"mpc_{name}"] = int(sum(p[name] for p in parts))
        statuses: dict[str, int] = {}
        for p in parts:
            for k, v in p["statuses"].items():
                statuses[k] = statuses.get(k, 0) + v
        out["mpc_statuses"] = statuses
        out.update(parts[0]["settings"])
        # the interpreter's reason if any group's NLP ran interpreted, else how the first built one ran
        jits = [p["jit"] for p in parts if p["jit"] is not None]
        out["mpc_jit"] = next((j for j in jits if j.startswith("interpreted")), jits[0] if jits else None)
        return out


def _figures(m: MPCMotion) -> dict:
    """One group's MPC figures, as plain values (they travel from a worker)."""
    return {**{name: getattr(m, name) for name in _COUNTS}, "solve_ms": list(m.solve_ms),
            "statuses": dict(m.statuses), "settings": m.settings(),
            "jit": None if m._nlp is None else m._nlp.jit}


# ---------------------------------------------------------------------------------------------
class _LedgerView:
    """What ``MPCMotion`` reads of the ledger, in a worker: k, M (as sent), n_agents, grid,
    ``kernel_view()``, whose S is the parent's, shared (``DensityLedger.share_deposits``), and
    ``search_miss()``, the parent's search q_c, shared likewise (the POS objective)."""

    def __init__(self, ledger):
        self.grid, self.n_agents = ledger.grid, ledger.n_agents
        view = ledger.kernel_view()
        self._S, self._rs = view.S, view.rho_star
        self._miss = ledger.search_miss() if hasattr(ledger, "search_miss") else None
        self.k, self.M = ledger.k, ledger.M

    def kernel_view(self) -> KernelView:
        return KernelView(self._S, self._rs, self.M)

    def search_miss(self):
        return self._miss


class _Workers:
    """``count`` forked processes, each steering the groups placed on it; one pipe each. They read the
    ledger's deposits S where the parent writes them: S is moved into shared memory before the fork."""

    def __init__(self, motion: SplitMPCMotion, ledger, count: int):
        import multiprocessing as mp

        from ...io import signals_deferred

        ledger.share_deposits()
        ctx = mp.get_context("fork")
        self.conns, self.procs = [None], [None]                  # worker w at index w (0 is this process)
        for _ in range(count):
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(motion, ledger, theirs, os.getpid()),
                               daemon=True, name="ergoplan-split-mpc")
            with signals_deferred():   # held in the worker until its child_signals; here until it is listed
                proc.start()
                self.conns.append(mine)
                self.procs.append(proc)
            theirs.close()

    def send(self, ledger, work: dict) -> None:
        """Hand each worker w its groups' (key, positions, in_hole) of this step."""
        for w, jobs in work.items():
            self.conns[w].send(("step", ledger.k, ledger.M, jobs))

    def gather(self) -> dict:
        for conn in self.conns[1:]:
            conn.send(("figures",))
        out = {}
        for w in range(1, len(self.conns)):
            out.update(self.receive(w))
        return out

    def receive(self, w: int):
        """Worker w's answer: its groups' new positions, or its figures; its error raised here."""
        try:
            kind, value = self.conns[w].recv()
        except EOFError:
            raise RuntimeError(f"split MPC worker {w} died (exit code {self.procs[w].exitcode})") from None
        if kind == "error":
            raise value
        return value

    def close(self) -> None:
        for conn, proc in zip(self.conns[1:], self.procs[1:]):
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()


def _serve(motion: SplitMPCMotion, ledger, conn, parent: int) -> None:
    """A worker's loop: step the groups it is sent (made at their first step), until told to stop."""
    from ...io import child_signals

    child_signals(parent)
    view = _LedgerView(ledger)
    mine: set = set()
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        if msg is None:
            break
        try:
            if msg[0] == "step":
                _, view.k, view.M, jobs = msg
                answer = []
                for key, positions, in_hole in jobs:
                    mine.add(key)
                    answer.append(motion.move(view, key, positions, in_hole))
            else:
                answer = {key: _figures(motion.groups[key]) for key in mine}
            conn.send(("ok", answer))
        except Exception as exc:                      # the parent raises it as the run's error
            try:
                conn.send(("error", exc))
            except Exception:
                conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
    conn.close()
    os._exit(0)
