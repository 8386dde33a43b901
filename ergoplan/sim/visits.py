"""Visit bookkeeping shared by every schedule: transit and dwell steps per agent, arrival, and
Theorem 1 (eq. 9) measured on the ledger.

Counting (deposit steps, unit time step): a visit starts at the step k_s at which the team decides to
leave the previous hole (k_s = 0 for the first visit). Agent j's deposits at k_s+1 … arrive^j−1 are its
transit steps h^j (outside the target hole), those from arrive^j (first step inside the target ellipse)
to the departure step are its dwell steps h'^j. Theorem 1 uses the team means h = (1/N)Σh^j,
h' = (1/N)Σh'^j and a = ∫_{Ω2} ρ_{k_s} dx: it holds when h' > a/(1−a)·h.

A split team (``SplitTracker``) keeps one such tracker per agent: agent j's visit starts when it leaves
its previous hole, h and h' are its own steps and a = ∫_{Ω2} ρ_k at the start of its transit.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..options import FOREVER


def _first_step(holds, k: int, guess: float) -> int:
    """Steps from k to the first step at which ``holds`` (false, then true for good) is true, searched
    from ``guess`` (a step at or near it) by testing ``holds`` itself; ``FOREVER`` if that is beyond reach."""
    if guess >= k + FOREVER:
        return FOREVER
    step = max(k, math.ceil(guess))
    while step > k and holds(step - 1):
        step -= 1
    while not holds(step):
        step += 1
    return step - k


def theorem1_bound(a: float, h: float) -> float:
    """a/(1−a)·h (eq. 9), steps: 0 without transit (nothing to make up for), infinite when a ≥ 1."""
    if h <= 0:
        return 0.0
    return float("inf") if a >= 1.0 else a / (1.0 - a) * h


@dataclass
class Visit:
    """One visit of the team to a hole (steps are deposit indices k)."""

    hole: int                     # 1-based
    cycle: int                    # 0 for the first pass through the tour
    start: int                    # step at which the team left for this hole
    arrive: int | None            # step at which the last agent entered the hole
    depart: int | None            # step at which the team decided to leave (None while visiting)
    transit_steps: float          # h, team mean (steps)
    dwell_steps: float            # h', team mean (steps)
    a: float                      # ∫_{Ω2} ρ_k at the start (mass)
    theorem1_bound: float         # a/(1−a)·h (steps)
    theorem1_ok: bool             # h' > bound
    capped: bool = False          # left at the dwell cap before its departure rule held
    complete: bool = True         # False for the visit the horizon cut short
    agent: int | list[int] | None = None   # 0-based: one agent (split team) or the list (whole team)
    kind: str = "hole"            # "return": a flight home to land (sorties), not a hole visit

    def to_json(self) -> dict:
        d = asdict(self)
        if d["kind"] == "hole":   # a hole visit's record as before sorties
            del d["kind"]
        if not np.isfinite(d["theorem1_bound"]):
            d["theorem1_bound"] = None
        return d


class VisitTracker:
    """Per-agent phase (transit → in hole) and the visit list for one run."""

    def __init__(self, grid, n_agents: int, agent: int | None = None):
        self.grid = grid
        self.n = n_agents
        self.agent = list(range(n_agents)) if agent is None else int(agent)   # what the visits record
        self.visits: list[Visit] = []
        self.target = 0
        self.cycle = 0
        self.start = 0
        self.a = 0.0
        self.in_hole = np.zeros(n_agents, dtype=bool)
        self.arrive_j = np.full(n_agents, -1, dtype=np.int64)
        self._all = False
        self._arrived_sum = 0      # Σ_j arrive^j once every agent has arrived (integer)
        self._team_arrive = -1     # max_j arrive^j then
        self._h = 0.0              # h, fixed from then on

    def begin(self, k: int, hole: int, cycle: int, a: float, positions: np.ndarray) -> None:
        """Start a visit to ``hole`` at step k (the team's decision step), with Theorem 1's a."""
        self.target, self.cycle, self.start, self.a = hole, cycle, k, float(a)
        self.in_hole[:] = False
        self.arrive_j[:] = -1
        self._all = False
        if k == 0:  # starts already inside the first hole count as arrived at step 0
            self.observe(0, positions)

    def observe(self, k: int, positions: np.ndarray) -> None:
        """Classify the deposits of step k: agents first found inside the target hole arrive now."""
        if self._all:
            return
        new = ~self.in_hole & self.grid.in_hole(positions, self.target)
        if new.any():
            self.in_hole |= new
            self.arrive_j[new] = k
            if self.in_hole.all():   # from now on h and the arrival steps are constants
                self._h = self.transit_steps(k)
                self._arrived_sum = int(self.arrive_j.sum())
                self._team_arrive = int(self.arrive_j.max())
                self._all = True

    def copy(self) -> "VisitTracker":
        """An independent copy (visits recorded so far are shared: they are never mutated)."""
        new = object.__new__(VisitTracker)
        new.__dict__.update(self.__dict__)
        new.visits = list(self.visits)
        new.in_hole, new.arrive_j = self.in_hole.copy(), self.arrive_j.copy()
        return new

    @property
    def all_arrived(self) -> bool:
        return self._all

    @property
    def team_arrive(self) -> int | None:
        return self._team_arrive if self._all else None

    def transit_steps(self, k: int) -> float:
        """h at step k: mean transit deposits so far (final once every agent has arrived)."""
        if self._all:
            return self._h
        h = np.where(self.in_hole, self.arrive_j - self.start - 1, k - self.start)
        return float(np.maximum(h, 0).mean())

    def dwell_steps(self, k: int) -> float:
        """h' at step k: mean in-hole deposits so far, the arrival step included."""
        if self._all:   # Σ_j (k − arrive^j + 1) / N, the same integer sum and division as below
            return (self.n * (k + 1) - self._arrived_sum) / self.n
        return float(np.where(self.in_hole, k - self.arrive_j + 1, 0).mean())

    def bound(self, k: int) -> float:
        return theorem1_bound(self.a, self.transit_steps(k))

    # -- how long a rule stays: the steps until a monotone condition first holds ------------------------
    # With the tracker unchanged (no agent arrives) the dwell h' only grows with k and h is fixed, so
    # "h' ≥ d" and Theorem 1 are false, then true for good: the step they first hold is found from a
    # guess by testing the conditions themselves (``dwell_steps``, ``theorem1_holds``), so it is exact.

    def steps_until_dwell(self, k: int, dwell: float) -> int:
        """Steps from k until h' ≥ ``dwell`` (steps) first holds (0: it holds at k), while no agent
        arrives; ``FOREVER`` if it never can (no agent in the hole, or an infinite dwell)."""
        inside = int(self.in_hole.sum())
        if inside == 0 or not math.isfinite(dwell):
            return 0 if self.dwell_steps(k) >= dwell else FOREVER
        # Σ_{j inside} (k' − arrive^j + 1) ≥ N·dwell
        guess = (self.n * dwell + float(self.arrive_j[self.in_hole].sum()) - inside) / inside
        return _first_step(lambda step: self.dwell_steps(step) >= dwell, k, guess)

    def steps_until_theorem1(self, k: int) -> int:
        """Steps from k until Theorem 1 first holds (0: it holds at k), while no agent arrives;
        ``FOREVER`` if it cannot (an agent still in transit, or an infinite bound)."""
        if not self._all:
            return FOREVER
        bound = self.bound(k)
        if not math.isfinite(bound):
            return FOREVER
        guess = bound + self._arrived_sum / self.n - 1.0   # (N(k'+1) − Σ arrive^j)/N > bound
        return _first_step(self.theorem1_holds, k, guess)

    def theorem1_holds(self, k: int) -> bool:
        """Every agent arrived and h' > a/(1−a)·h at step k."""
        return self.all_arrived and self.dwell_steps(k) > self.bound(k)

    def close(self, k: int, *, capped: bool = False, complete: bool = True) -> Visit:
        """End the current visit at step k and record it."""
        h, hp = self.transit_steps(k), self.dwell_steps(k)
        bound = theorem1_bound(self.a, h)
        visit = Visit(hole=self.target, cycle=self.cycle, start=self.start, arrive=self.team_arrive,
                      depart=k if complete else None, transit_steps=h, dwell_steps=hp, a=self.a,
                      theorem1_bound=bound, theorem1_ok=bool(self.all_arrived and hp > bound),
                      capped=capped, complete=complete, agent=self.agent)
        self.visits.append(visit)
        return visit


class SplitTracker:
    """A split team: agent j has its own target hole and visits, tracked by its own one-agent
    ``VisitTracker`` (``agents[j]``), so Theorem 1 is per agent. ``target``/``in_hole`` are (N,) arrays."""

    def __init__(self, grid, n_agents: int):
        self.n = n_agents
        self.agents = [VisitTracker(grid, 1, agent=j) for j in range(n_agents)]

    @property
    def target(self) -> np.ndarray:
        return np.array([t.target for t in self.agents], dtype=np.int64)

    @property
    def in_hole(self) -> np.ndarray:
        return np.array([t.in_hole[0] for t in self.agents])

    @property
    def start(self) -> np.ndarray:
        return np.array([t.start for t in self.agents], dtype=np.int64)

    @property
    def all_arrived(self) -> bool:
        return all(t.all_arrived for t in self.agents)

    @property
    def visits(self) -> list[Visit]:
        """Every agent's visits, by start step then agent."""
        return sorted((v for t in self.agents for v in t.visits), key=lambda v: (v.start, v.agent))

    def begin(self, j: int, k: int, hole: int, cycle: int, a: float, positions: np.ndarray) -> None:
        """Agent j starts a visit to ``hole`` at step k (positions: the team's (N, 2))."""
        self.agents[j].begin(k, hole, cycle, a, positions[j:j + 1])

    def observe(self, k: int, positions: np.ndarray, skip=None) -> None:
        """Each agent's ``VisitTracker.observe``; not those ``skip`` (N,) bool marks (on a route: they have
        not begun their transit and cannot arrive)."""
        for j, t in enumerate(self.agents):
            if skip is None or not skip[j]:
                t.observe(k, positions[j:j + 1])

    def close(self, k: int, *, complete: bool = True) -> None:
        """End every agent's current visit at step k (the horizon)."""
        for t in self.agents:
            t.close(k, complete=complete)

    def copy(self) -> "SplitTracker":
        new = object.__new__(SplitTracker)
        new.n, new.agents = self.n, [t.copy() for t in self.agents]
        return new
