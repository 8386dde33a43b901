"""What a schedule is: it picks the first hole, and at every step says stay or leave (and for where).
It reads the ledger and the visit tracker; it never deposits."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Departure:
    """Leave the current hole now, for ``hole`` (1-based), counting tour ``cycle``."""

    hole: int
    cycle: int
    capped: bool = False


class Schedule(Protocol):
    name: str

    def first_hole(self, ledger, positions: np.ndarray) -> int: ...

    def decide(self, k: int, ledger, tracker) -> Departure | None: ...


def first_hole_eq15(means: np.ndarray, weights: np.ndarray, starts: np.ndarray) -> int:
    """Eq. 15: i* = argmin_i Σ_j d_ji / α_i (1-based), d_ji = |μ_i − μ_0^j|."""
    d = np.linalg.norm(starts[:, None, :] - means[None, :, :], axis=2)  # (N, m)
    return int(np.argmin(d.sum(axis=0) / weights)) + 1


def nearest_tour(cost: np.ndarray, first: int = 1) -> tuple[int, ...]:
    """Cyclic tour (1-based holes) from ``first``, always on to the unvisited hole of least ``cost``
    (an (m, m) matrix); ties go to the lower hole number."""
    m = len(cost)
    tour, left = [first], set(range(1, m + 1)) - {first}
    while left:
        nxt = min(sorted(left), key=lambda j: cost[tour[-1] - 1, j - 1])
        tour.append(nxt)
        left.remove(nxt)
    return tuple(tour)


def nearest_neighbour_tour(means: np.ndarray, first: int) -> list[int]:
    """Cyclic tour (1-based holes) from ``first``, always on to the nearest unvisited hole mean (eq. 15's
    tour for Algorithm 1)."""
    m = len(means)
    dist = np.array([[float(np.linalg.norm(means[j] - means[i])) for j in range(m)] for i in range(m)])
    return list(nearest_tour(dist, first))
