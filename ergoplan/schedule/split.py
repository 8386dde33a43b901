"""Split teams: each agent its own hole schedule (``--split on``), Theorem 1 per agent.

Greedy split (Algorithm 1 per agent):
- first holes by eq. 15 as an assignment: agent j's cost for hole i is d_ji/α_i, and every hole gets an
  agent before any gets a second (holes are offered in rounds; scipy's linear_sum_assignment);
- agent j leaves its hole once the hole's signed deficit ∫_X (ρ* − ρ_k) ≤ c_N = β·e^{−γ·cycle_j} and its
  own Theorem 1 bound holds (its dwell h′ > a/(1−a)·h, a = ∫_{Ω2} ρ at the start of its transit), or
  at ``max_dwell`` steps after its arrival (``capped``); cycle_j counts its passes through the m holes;
- it goes to the hole of largest value D_i·M/(1 + n_i) − t_ji: the deposits the hole still lacks
  (deficit D_i times the deposit count M = N(k+1)) shared with the n_i other agents there or on the way,
  less the t_i steps (distance between the hole means / v_max) agent j spends in transit to it from the
  hole it leaves, which is never chosen.

The planned split (``PlannedSplitSchedule``) allocates agent-time to holes with OSQP, see its docstring.
"""
from __future__ import annotations

import math

import numpy as np

from .base import Departure


def assign_first_holes(means: np.ndarray, weights: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(N,) 1-based first holes: eq. 15's cost d_ji/α_i minimised as an assignment in which no hole gets a
    second agent while another has none (unless N > m)."""
    from scipy.optimize import linear_sum_assignment

    cost = np.linalg.norm(starts[:, None, :] - means[None, :, :], axis=2) / weights[None, :]   # (N, m)
    n, m = cost.shape
    rounds = math.ceil(n / m)
    big = 1.0 + cost.max() * n   # any assignment with one round less costs less than this
    offered = np.concatenate([cost + r * big for r in range(rounds)], axis=1)   # hole i of round r at r·m + i
    rows, cols = linear_sum_assignment(offered)
    holes = np.empty(n, dtype=np.int64)
    holes[rows] = cols % m + 1
    return holes


def next_hole(deficits: np.ndarray, M: float, others: np.ndarray, transit: np.ndarray, leaving: int) -> int:
    """The hole an agent leaving ``leaving`` goes to: the largest D_i·M/(1 + n_i) − t_i over the other holes
    (``deficits`` D (m,) mass, ``M`` deposits so far, ``others`` n (m,) agents there or on the way,
    ``transit`` t (m,) steps from ``leaving``)."""
    value = deficits * M / (1.0 + others) - transit
    value[leaving - 1] = -np.inf
    return int(np.argmax(value)) + 1


class GreedySplitSchedule:
    """Algorithm 1 per agent (see the module docstring). ``decide`` returns ``{agent: Departure}``."""

    name = "greedy"
    split = True

    def __init__(self, grid, weights, v_max: float, beta: float = 0.05, gamma: float = 0.3, max_dwell: int = 2000):
        self.grid = grid
        self.weights = np.asarray(weights, dtype=float)
        self.v_max = float(v_max)
        self.beta, self.gamma, self.max_dwell = float(beta), float(gamma), int(max_dwell)
        self.passes: list[int] = []      # visits each agent has begun (its cycle is passes // m)
        d = np.linalg.norm(grid.means[:, None, :] - grid.means[None, :, :], axis=2)
        self.transit = d / self.v_max    # (m, m) steps between hole means

    @classmethod
    def from_problem(cls, problem, grid) -> "GreedySplitSchedule":
        g = problem.greedy
        return cls(grid, problem.weights, problem.agents.v_max, g.beta, g.gamma, g.max_dwell)

    def c_N(self, cycle: int) -> float:
        """Departure threshold of eq. 16 (mass)."""
        return self.beta * math.exp(-self.gamma * cycle)

    def first_hole(self, ledger, positions: np.ndarray) -> np.ndarray:
        self.passes = [1] * len(positions)
        return assign_first_holes(self.grid.means, self.weights, positions)

    def attach(self, mission) -> None:
        pass

    def decide(self, k: int, ledger, tracker) -> dict[int, Departure]:
        leaves: dict[int, Departure] = {}
        if self.grid.n_holes == 1:   # a single hole is never left
            return leaves
        targets = tracker.target
        m = self.grid.n_holes
        for j, t in enumerate(tracker.agents):
            if not t.all_arrived:
                continue
            capped = k - t.team_arrive + 1 >= self.max_dwell
            rule = ledger.hole_deficit(t.target) <= self.c_N(t.cycle) and t.theorem1_holds(k)
            if rule or capped:
                others = np.bincount(np.delete(targets, j), minlength=m + 1)[1:]
                hole = next_hole(ledger.hole_deficits(), ledger.M, others, self.transit[t.target - 1], t.target)
                leaves[j] = Departure(hole, self.passes[j] // m, capped=capped and not rule)
                self.passes[j] += 1
                targets[j] = hole
        return leaves

    def stats(self) -> dict:
        return {}


def make_split_schedule(name: str, problem, grid, n_agents: int, steps: int, *, mode: str = "theorem1", **options):
    """The split team's schedule ``name`` (greedy | planned)."""
    if name == "greedy":
        return GreedySplitSchedule.from_problem(problem, grid)
    if name == "planned":
        return PlannedSplitSchedule.from_problem(problem, grid, n_agents, steps, mode=mode, **options)
    from ..errors import FlagError
    raise FlagError("--schedule", f"found {name!r}, expected greedy or planned with --split on")


class AllocationQP:
    """The planned split's allocation of agent-time to holes over a window of T steps, an OSQP problem of
    m variables set up once and then updated:

        min_r  Σ_i (Z_i + η_i·T·r_i − t_i·M_T)² / (t_i·M_T)     s.t.  Σ_i r_i = N,  0 ≤ r_i ≤ N

    r_i is the number of agents (agent-equivalents, relaxed from integers) hole i should hold over the
    window, Z_i the deposits it holds now, t_i its share of ρ*, η_i the share of an in-hole deposit that
    lands in it, M_T = N(k+T+1) the deposit count at the window's end: the holes' masses at the end of the
    window as close to their shares as the team can bring them. ``counts`` rounds r to integers summing to
    N (largest remainders)."""

    def __init__(self, targets: np.ndarray, eta: np.ndarray, n_agents: int):
        import osqp
        import scipy.sparse as sp

        self.t = np.asarray(targets, dtype=float)
        self.eta = np.asarray(eta, dtype=float)
        self.N = int(n_agents)
        m = len(self.t)
        self.A = sp.csc_matrix(np.vstack([np.ones((1, m)), np.eye(m)]))
        self.l = np.concatenate([[self.N], np.zeros(m)])
        self.u = np.concatenate([[self.N], np.full(m, float(self.N))])
        self.solver = osqp.OSQP()
        P, q = self._objective(np.zeros(m), 1.0, float(self.N))
        self.solver.setup(P, q, self.A, self.l, self.u, verbose=False, eps_abs=1e-7, eps_rel=1e-7,
                          polishing=True, warm_starting=True)
        self.solves = 0

    def _objective(self, Z: np.ndarray, T: float, M_T: float):
        import scipy.sparse as sp

        a, s = self.eta * T, np.maximum(self.t * M_T, 1e-12)
        b = self.t * M_T - Z
        return sp.diags(2.0 * a * a / s, format="csc"), -2.0 * a * b / s

    def solve(self, Z: np.ndarray, T: float, M_T: float) -> np.ndarray:
        """r (m,): the relaxed allocation for deposits ``Z`` now, window ``T`` steps, ``M_T`` deposits at its end."""
        P, q = self._objective(np.asarray(Z, dtype=float), float(T), float(M_T))
        self.solver.update(Px=P.data, q=q)
        res = self.solver.solve(raise_error=False)
        self.solves += 1
        r = res.x if res.x is not None and np.all(np.isfinite(res.x)) else np.full(len(self.t), self.N / len(self.t))
        return np.clip(r, 0.0, self.N)

    def counts(self, r: np.ndarray) -> np.ndarray:
        """(m,) integer agents per hole summing to N: floor(r) plus the largest remainders."""
        n = np.floor(r + 1e-9).astype(np.int64)
        short = self.N - int(n.sum())
        if short > 0:
            n[np.argsort(-(r - n), kind="stable")[:short]] += 1
        while n.sum() > self.N:   # rounding noise pushed one over
            n[np.argmax(n - r)] -= 1
        return n


class PlannedSplitSchedule:
    """The planned split: at every event (an agent's arrival or departure) and every ``replan_every``
    steps, the allocation QP (``AllocationQP``) is re-solved from the measured ledger over a window of
    ``window`` steps (or what is left of the horizon), rounded to integer agents per hole, and the agents
    are re-assigned to match: agents of a hole that holds more than its count and may leave — arrived, and
    in ``theorem1`` mode past their own Theorem 1 bound — go to the holes that hold fewer, matched by the
    transit steps between the hole means (linear_sum_assignment). Agents in transit keep their target.
    The first holes are the rounded allocation matched to the starts."""

    name = "planned"
    split = True

    def __init__(self, grid, n_agents: int, steps: int, v_max: float, mass_cov, mode: str = "theorem1", *,
                 window: int = 400, replan_every: int = 10, max_dwell: int = 2000):
        from ..options import MODES, check_choice
        from .plan.calibration import fill_efficiency_prior

        check_choice("--mode", mode, MODES)
        self.grid, self.N, self.K, self.mode = grid, int(n_agents), int(steps), mode
        self.v_max, self.window, self.replan_every, self.max_dwell = float(v_max), int(window), int(replan_every), int(max_dwell)
        self.qp = AllocationQP(grid.hole_target, fill_efficiency_prior(grid, mass_cov), n_agents)
        d = np.linalg.norm(grid.means[:, None, :] - grid.means[None, :, :], axis=2)
        self.transit = d / self.v_max
        self.passes: list[int] = []
        self._events = None      # (targets, in_hole) at the last solve
        self._last = -1
        self.allocations: list[dict] = []

    @classmethod
    def from_problem(cls, problem, grid, n_agents: int, steps: int, mode: str = "theorem1", **options):
        return cls(grid, n_agents, steps, problem.agents.v_max, problem.agents.mass_cov, mode,
                   max_dwell=problem.greedy.max_dwell, **options)

    def attach(self, mission) -> None:
        pass

    def allocation(self, ledger, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(r, counts) of the allocation QP at step k on the measured ledger."""
        T = max(1, min(self.window, self.K - k))
        Z = ledger.hole_masses() * ledger.M            # deposits each hole holds
        r = self.qp.solve(Z, T, self.N * (k + T + 1))
        return r, self.qp.counts(r)

    def first_hole(self, ledger, positions: np.ndarray) -> np.ndarray:
        from scipy.optimize import linear_sum_assignment

        _, n = self.allocation(ledger, 0)
        slots = np.repeat(np.arange(1, self.grid.n_holes + 1), n)
        cost = np.linalg.norm(positions[:, None, :] - self.grid.means[slots - 1][None, :, :], axis=2)
        rows, cols = linear_sum_assignment(cost)
        holes = np.empty(self.N, dtype=np.int64)
        holes[rows] = slots[cols]
        self.passes = [1] * self.N
        return holes

    def decide(self, k: int, ledger, tracker) -> dict[int, Departure]:
        from scipy.optimize import linear_sum_assignment

        targets, in_hole = tracker.target, tracker.in_hole
        event = (tuple(targets), tuple(in_hole))
        if event == self._events and k - self._last < self.replan_every:
            return {}
        self._events, self._last = event, k
        r, n = self.allocation(ledger, k)
        m = self.grid.n_holes
        have = np.bincount(targets, minlength=m + 1)[1:]
        movable = []
        for j, t in enumerate(tracker.agents):
            if not t.all_arrived or have[t.target - 1] <= n[t.target - 1]:
                continue
            capped = k - t.team_arrive + 1 >= self.max_dwell
            if self.mode == "free" or t.theorem1_holds(k) or capped:
                movable.append(j)
        want = np.repeat(np.arange(1, m + 1), np.maximum(n - have, 0))
        if not movable or not len(want):
            return {}
        cost = np.array([[self.transit[targets[j] - 1, h - 1] for h in want] for j in movable])
        rows, cols = linear_sum_assignment(cost)
        leaves = {}
        for a, b in zip(rows, cols):
            j, t = movable[a], tracker.agents[movable[a]]
            capped = k - t.team_arrive + 1 >= self.max_dwell and not (self.mode == "free" or t.theorem1_holds(k))
            leaves[j] = Departure(int(want[b]), self.passes[j] // m, capped=capped)
            self.passes[j] += 1
        if leaves:
            self.allocations.append({"k": k, "r": [float(x) for x in r], "counts": [int(x) for x in n]})
        return leaves

    def stats(self) -> dict:
        return {"plan_split_window": self.window, "plan_split_solves": self.qp.solves,
                "plan_split_reassignments": len(self.allocations), "plan_mode": self.mode}
