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


class PlannedSplitSchedule:
    """Placeholder until the planned split lands."""

    @classmethod
    def from_problem(cls, problem, grid, n_agents, steps, mode="theorem1", **options):
        from ..errors import FlagError
        raise FlagError("--schedule", "planned with --split on is not available yet")
