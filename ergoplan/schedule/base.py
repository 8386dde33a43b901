"""What every schedule shares: the departure it returns (leave now, for which hole), how long it
promises to stay (``Stay``), eq. 15's first hole, the step to the next hole of a cyclic order, and
which holes each agent can reach (no-go zones may cut a start off from some holes).
Schedules read the ledger and the visit tracker; they never deposit (the protocol is
``ergoplan.sim.protocols.Schedule``)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Departure:
    """Leave the current hole now, for ``hole`` (1-based), counting tour ``cycle``. ``via``: a route
    flown first, step by step — (L, 2) positions, or a function (ledger, the agent's position) → them or
    None, called when the departure is made (a sweep of Ω1, ``schedule.sweeps``; each step at most the
    agent's v_max, free of the zones); the transit to ``hole`` begins where the route ends."""

    hole: int
    cycle: int
    capped: bool = False
    via: object = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class Stay:
    """A whole-team schedule's promise at step k: its ``decide`` returns None (stay) at steps k … k+steps−1
    as long as no agent arrives in its target hole and, if ``deficit_above`` is given, the hole's signed
    deficit ∫_{X(target)} (ρ* − ρ_k) dx at each of those steps stays above it (mass). It lets the
    simulator advance those steps without asking (``Mission.advance_decided``); ``steps`` = 0 promises
    nothing. ``FOREVER`` (``options``) steps: until an arrival."""

    steps: int
    deficit_above: float | None = None


def first_hole_eq15(means: np.ndarray, weights: np.ndarray, starts: np.ndarray, holes=None) -> int:
    """Eq. 15: i* = argmin_i Σ_j d_ji / α_i (1-based), d_ji = |μ_i − μ_0^j|; over ``holes`` (1-based)
    only if given (the holes the whole team can reach)."""
    d = np.linalg.norm(starts[:, None, :] - means[None, :, :], axis=2)  # (N, m)
    cost = d.sum(axis=0) / weights
    if holes is not None:
        cost = np.where(np.isin(np.arange(1, len(cost) + 1), holes), cost, np.inf)
    return int(np.argmin(cost)) + 1


def reachable_holes(grid, positions) -> np.ndarray:
    """(N, m) bool: ``[j, i]`` whether agent j at ``positions[j]`` can reach hole i+1 along a free path
    (every hole without no-go zones). An agent stays in its start's part of the free space, so this
    is read once, at the starts."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 2)
    zones = getattr(grid, "zones", None)
    m = grid.n_holes
    if zones is None:
        return np.ones((len(positions), m), dtype=bool)
    return zones.reachable(positions, [grid.hole_mask_2d(i) for i in range(1, m + 1)])


def agent_holes(grid, positions) -> np.ndarray:
    """``reachable_holes`` for a split team: an agent that reaches no hole at all (a start the zones
    enclose with none, which the problem check refuses for listed starts but a random start of an
    ensemble may draw) may be given any: it never arrives, and the allocation stays feasible."""
    reach = np.array(reachable_holes(grid, positions), dtype=bool)
    reach[~reach.any(axis=1)] = True
    return reach


def team_holes(grid, positions, source: str = "") -> tuple[int, ...]:
    """The holes (1-based, increasing) every agent of a whole team at ``positions`` can reach — the
    only holes Algorithm 1's team, which moves as one, can visit. ProblemError naming
    ``agents.start[j]`` when there is none: start j is the first whose holes share none with those
    of starts 1..j−1 (the split team, ``--split on``, sends each agent to its own holes)."""
    from ..errors import ProblemError

    reach = reachable_holes(grid, positions)
    common = np.ones(reach.shape[1], dtype=bool)
    for j, row in enumerate(reach):
        if not (common & row).any():
            p = np.asarray(positions, dtype=float).reshape(-1, 2)[j]
            which = "every hole" if j == 0 else f"every hole start{'s 1-' if j > 1 else ' '}{j} can reach"
            raise ProblemError(source, f"agents.start[{j + 1}]",
                               f"found the start ({p[0]:g}, {p[1]:g}) cut off by the no-go zones from {which}, "
                               f"expected a hole the whole team can reach (or --split on)")
        common &= row
    return tuple(int(i) + 1 for i in np.flatnonzero(common))


def next_departure(tour, hole: int, cycle: int) -> Departure:
    """Leave ``hole`` for the next hole of the cyclic ``tour``; the cycle count rises on the way back
    to the tour's first hole."""
    i = tour.index(hole)
    nxt = tour[(i + 1) % len(tour)]
    return Departure(nxt, cycle + (nxt == tour[0]))
