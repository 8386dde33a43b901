"""The paper's greedy Algorithm 1.

First hole by eq. 15, then the nearest-neighbour cycle. The team leaves the target hole at
max(h̄', h̄''): h̄' the first step at which Theorem 1 (eq. 9) holds, h̄'' the first step at which the
hole's signed deficit ∫_{X(target)} (ρ* − ρ_k) dx ≤ c_N = β·e^{−γ·cycle} (eq. 16, DESIGN's reading).
A visit whose conditions are not both met within ``max_dwell`` steps of the team's arrival leaves
then and is flagged ``capped`` — a hole that can never be left does not stall the mission.
"""
from __future__ import annotations

import math

import numpy as np

from .base import Departure, first_hole_eq15, nearest_neighbour_tour


class GreedySchedule:
    name = "greedy"

    def __init__(self, grid, weights, beta: float = 0.05, gamma: float = 0.3, max_dwell: int = 2000):
        self.grid = grid
        self.weights = np.asarray(weights, dtype=float)
        self.beta, self.gamma, self.max_dwell = float(beta), float(gamma), int(max_dwell)
        self.tour: list[int] = []
        self._theorem_met = False
        self._deficit_met = False
        self._visit_start = -1

    @classmethod
    def from_problem(cls, problem, grid) -> "GreedySchedule":
        g = problem.greedy
        return cls(grid, problem.weights, g.beta, g.gamma, g.max_dwell)

    def c_N(self, cycle: int) -> float:
        """Departure threshold of eq. 16 (mass)."""
        return self.beta * math.exp(-self.gamma * cycle)

    def first_hole(self, ledger, positions: np.ndarray) -> int:
        first = first_hole_eq15(self.grid.means, self.weights, positions)
        self.tour = nearest_neighbour_tour(self.grid.means, first)
        return first

    def decide(self, k: int, ledger, tracker) -> Departure | None:
        if tracker.start != self._visit_start:  # a new visit: h̄', h̄'' not reached yet
            self._visit_start = tracker.start
            self._theorem_met = self._deficit_met = False
        if not tracker.all_arrived or len(self.tour) == 1:  # a single hole is never left
            return None
        hole = tracker.target
        self._theorem_met = self._theorem_met or tracker.theorem1_holds(k)
        self._deficit_met = self._deficit_met or (
            ledger.hole_deficit(hole) <= self.c_N(tracker.cycle))
        capped = k - tracker.team_arrive + 1 >= self.max_dwell
        if (self._theorem_met and self._deficit_met) or capped:
            i = self.tour.index(hole) + 1
            cycle = tracker.cycle + (i == len(self.tour))
            return Departure(self.tour[i % len(self.tour)], cycle,
                             capped=capped and not (self._theorem_met and self._deficit_met))
        return None
