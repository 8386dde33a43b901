"""What every schedule shares: the departure it returns (leave now, for which hole), how long it
promises to stay (``Stay``), eq. 15's first hole, and the step to the next hole of a cyclic order.
Schedules read the ledger and the visit tracker; they never deposit (the protocol is
``ergoplan.sim.protocols.Schedule``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Departure:
    """Leave the current hole now, for ``hole`` (1-based), counting tour ``cycle``."""

    hole: int
    cycle: int
    capped: bool = False


@dataclass(frozen=True)
class Stay:
    """A whole-team schedule's promise at step k: its ``decide`` returns None (stay) at steps k … k+steps−1
    as long as no agent arrives in its target hole and, if ``deficit_above`` is given, the hole's signed
    deficit ∫_{X(target)} (ρ* − ρ_k) dx at each of those steps stays above it (mass). It lets the
    simulator advance those steps without asking (``Mission.advance_decided``); ``steps`` = 0 promises
    nothing. ``FOREVER`` (``options``) steps: until an arrival."""

    steps: int
    deficit_above: float | None = None


def first_hole_eq15(means: np.ndarray, weights: np.ndarray, starts: np.ndarray) -> int:
    """Eq. 15: i* = argmin_i Σ_j d_ji / α_i (1-based), d_ji = |μ_i − μ_0^j|."""
    d = np.linalg.norm(starts[:, None, :] - means[None, :, :], axis=2)  # (N, m)
    return int(np.argmin(d.sum(axis=0) / weights)) + 1


def next_departure(tour, hole: int, cycle: int) -> Departure:
    """Leave ``hole`` for the next hole of the cyclic ``tour``; the cycle count rises on the way back
    to the tour's first hole."""
    i = tour.index(hole)
    nxt = tour[(i + 1) % len(tour)]
    return Departure(nxt, cycle + (nxt == tour[0]))
