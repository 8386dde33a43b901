"""The lawnmower peer: boustrophedon strips over the holes, the search pattern users pick by default.

- Holes are taken in decreasing ρ* mass per area (``hole_target`` over the hole's cell area).
- Agents are shared over the holes by mass (largest-remainder apportionment of N over the hole masses);
  a hole that gets no agent of its own goes to the group of the hole before it in that order (cyclically),
  so every group sweeps a circuit: its own hole, then the holes attached to it, then again.
- Each hole is covered by parallel strips W apart along the longer side of its cells' bounding box
  (W = the group's smallest sweep width, ``density.search.sweep_widths``: in a mixed group the narrowest
  swath still covers its strip and a wider one overlaps its neighbours), centred on the box; along a
  strip the pattern visits the hole's cells of the row (column) the strip runs in, from the centre of a
  run's first cell to that of its last. Strip pieces that meet a zone are removed (zone cells belong to
  no hole, and a piece between two cell centres that meets a zone's polygon is dropped). The g agents
  of a group take interleaved strips (agent r of the group: strips r, r + g, …), each in alternating
  directions (boustrophedon).
- Between pieces the agent goes straight where that is free, else by the shortest free path
  (``maps.zones``); every step is at most the agent's own v_max (the last step of each leg may be
  shorter; a mixed team's agents each walk at theirs), and the pattern repeats when done.

The whole route is planned at construction (``routes``): ``step`` reads the next position of each
agent's route, so the motion ignores the ledger, ``in_hole`` and ``target``. ``labels()`` gives each
agent's hole (the one swept, or the one the transit goes to) and phase (1 sweeping: along a strip; 0
in transit, the turns between strips included) for the position last returned, the trace's
``agent_target`` / ``agent_phase``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..density.search import sweep_widths

SWEEP, TRANSIT = 1, 0


@dataclass(frozen=True)
class Route:
    """One agent's plan: positions after each step (grid units), with the hole and phase of each step.
    Steps ``[0, lead)`` are the way from the start to the circuit, run once; ``[lead, len)`` the circuit,
    repeated."""

    positions: np.ndarray   # (L, 2)
    hole: np.ndarray        # (L,) 1-based
    phase: np.ndarray       # (L,) SWEEP | TRANSIT
    lead: int

    def at(self, i: int) -> int:
        """The route index of step i (0-based) of the agent's motion."""
        if i < self.lead:
            return i
        return self.lead + (i - self.lead) % (len(self.positions) - self.lead)


def apportion(masses, n_agents: int) -> np.ndarray:
    """Largest-remainder apportionment of ``n_agents`` over ``masses`` (ties to the earlier): (m,) ints."""
    m = np.asarray(masses, dtype=float)
    quota = n_agents * m / m.sum()
    seats = np.floor(quota).astype(int)
    rest = n_agents - int(seats.sum())
    order = sorted(range(len(m)), key=lambda i: (-(quota[i] - seats[i]), i))
    for i in order[:rest]:
        seats[i] += 1
    return seats


def hole_order(grid) -> list[int]:
    """The holes (1-based) in decreasing ρ* mass per area (ties: the lower number first)."""
    density = [grid.hole_target[i - 1] / (grid.hole_mask_2d(i).sum() * grid.cell_area)
               for i in range(1, grid.n_holes + 1)]
    return sorted(range(1, grid.n_holes + 1), key=lambda i: (-density[i - 1], i))


def groups(grid, n_agents: int) -> list[tuple[list[int], list[int]]]:
    """[(agents, circuit)] per group: the agents (0-based) a hole got by mass and the holes (1-based) they
    sweep in turn, theirs first, in decreasing mass per area."""
    order = hole_order(grid)
    seats = apportion(grid.hole_target, n_agents)
    owned = [h for h in order if seats[h - 1] > 0]
    first = order.index(owned[0])
    cyclic = order[first:] + order[:first]            # begin at an owned hole: each hole follows an owner
    out, agent = [], 0
    for h in cyclic:
        if seats[h - 1] > 0:
            out.append((list(range(agent, agent + seats[h - 1])), [h]))
            agent += seats[h - 1]
        else:
            out[-1][1].append(h)
    return out


def strips(grid, hole: int, width: float) -> tuple[int, np.ndarray, list[list[np.ndarray]]]:
    """Hole ``hole``'s strips W = ``width`` apart: (axis the strips run along, (S,) their offsets across
    it (grid units), per strip its pieces as (2, 2) [start, end] arrays in increasing coordinate)."""
    mask = grid.hole_mask_2d(hole)
    ix, iy = np.nonzero(mask)
    res = grid.resolution
    ext = (ix.max() - ix.min() + 1, iy.max() - iy.min() + 1)
    along = 0 if ext[0] >= ext[1] else 1
    across = 1 - along
    idx = (ix, iy)[across]
    lo = grid.lower[across] + idx.min() * res
    hi = grid.lower[across] + (idx.max() + 1) * res
    n = max(1, math.ceil((hi - lo) / width - 1e-9))
    offsets = lo + 0.5 * (hi - lo - (n - 1) * width) + width * np.arange(n)
    xs, ys = grid.centres()
    centres_along = (xs, ys)[along]
    zones = grid.zones
    pieces = []
    for off in offsets:
        line = min(max(int(math.floor((off - grid.lower[across]) / res)), int(idx.min())), int(idx.max()))
        row = mask[:, line] if across == 1 else mask[line, :]
        runs = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        strip = []
        for a, b in zip(runs[::2], runs[1::2]):        # cells a..b−1 of the hole in this row
            pts = np.empty((b - a, 2))
            pts[:, along], pts[:, across] = centres_along[a:b], off
            strip.extend(_free_pieces(pts, zones))
        pieces.append(strip)
    return along, offsets, pieces


def _free_pieces(pts: np.ndarray, zones) -> list[np.ndarray]:
    """The polyline through ``pts`` (n, 2) without its legs that meet a zone: [start, end] pieces."""
    if zones is None or len(pts) < 2:
        return [np.array([pts[0], pts[-1]])]
    free = ~zones.segments_blocked(pts[:-1], pts[1:])
    out, start = [], 0
    for i, ok in enumerate(free):
        if not ok:
            if not zones.contains(pts[start:start + 1])[0]:
                out.append(np.array([pts[start], pts[i]]))
            start = i + 1
    if not zones.contains(pts[start:start + 1])[0]:
        out.append(np.array([pts[start], pts[-1]]))
    return out


class LawnmowerMotion:
    """The lawnmower as a motion model (module docstring): ``step(ledger, positions, …)`` walks the routes
    planned at construction. No schedule; the simulator runs it with schedule "none" and law None."""

    name = "lawnmower"
    stateful = True
    airborne = None   # sorties: (N,) bool, set by the Mission (unused here)
    hold = None       # sorties: (N,) bool, the agents the Mission moves itself (home, ground): their routes wait

    def __init__(self, problem, grid, n_agents: int):
        self.grid = grid
        self.n_agents = int(n_agents)
        self.v_max = float(problem.agents.v_max)
        self.v_maxes = problem.agents.v_max_of(self.n_agents)   # each agent's own (grid units / step)
        self.widths = sweep_widths(problem, self.n_agents)
        self.groups = groups(grid, self.n_agents)
        starts = problem.starts(self.n_agents)
        self.routes: list[Route] = [None] * self.n_agents
        for agents, circuit in self.groups:
            width = float(self.widths[agents].min())
            plans = {h: strips(grid, h, width) for h in circuit}
            for r, j in enumerate(agents):
                self.routes[j] = self._route(starts[j], circuit, plans, r, len(agents), j)
        self.t = 0                                    # steps made
        self.tj: np.ndarray | None = None             # sorties: route steps made by each agent
        self.rejoin: dict = {}                        # sorties: agent → (walk from its landing point, next index)
        self._labels = (np.array([r.hole[0] for r in self.routes]), np.zeros(self.n_agents, dtype=np.int8))

    # -- planning -----------------------------------------------------------------------------------
    def _route(self, start, circuit, plans, rank: int, size: int, j: int) -> Route:
        """The route of the group's agent ``rank`` (of ``size``; agent j of the team) from ``start`` over
        ``circuit``."""
        sweep = []                                    # (pieces in visiting order, hole)
        for h in circuit:
            _, _, pieces = plans[h]
            mine = list(range(rank, len(pieces), size)) or [rank % len(pieces)]
            order = []
            for n, s in enumerate(mine):
                ps = list(pieces[s])
                if n % 2:                             # boustrophedon: every other strip backwards
                    ps = [p[::-1] for p in ps[::-1]]
                order.extend(ps)
            if order:                                 # a strip wholly in a zone has no piece
                sweep.append((order, h))
        start = np.asarray(start, dtype=float)
        if not sweep:                                 # nothing this agent can sweep: hold at the start
            return Route(start[None].copy(), np.array([circuit[0]], dtype=np.int64), np.array([TRANSIT], dtype=np.int8), 0)
        pts, holes, phases = [], [], []

        def leg(a, b, hole, phase):
            for q in self._walk(a, b, j):
                pts.append(q)
                holes.append(hole)
                phases.append(phase)

        first = sweep[0][0][0][0]
        leg(start, first, sweep[0][1], TRANSIT)
        lead = len(pts)
        at = first
        for order, h in sweep:
            for piece in order:
                leg(at, piece[0], h, TRANSIT)         # the turn (or the way in): transit
                leg(piece[0], piece[1], h, SWEEP)
                at = piece[1]
        leg(at, first, sweep[0][1], TRANSIT)          # back to the circuit's beginning
        if len(pts) == lead:                          # a single point to sweep: hold there
            pts.append(first)
            holes.append(sweep[0][1])
            phases.append(SWEEP)
        return Route(np.array(pts).reshape(-1, 2), np.array(holes, dtype=np.int64), np.array(phases, dtype=np.int8),
                     lead)

    def _walk(self, a, b, j: int) -> np.ndarray:
        """Agent j's positions after each step from a to b (grid units) at its v_max: straight if free, else
        by the free path."""
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        length = float(np.hypot(*(b - a)))
        if length == 0.0:
            return np.zeros((0, 2))
        zones = self.grid.zones
        path = np.array([a, b])
        if zones is not None and zones.segments_blocked(a[None], b[None])[0]:
            path = self._free_path(a, b)
        from ..maps.nogo import waypoints
        pull = zones is not None and zones.nogo is not None and zones.raster_blocked is None
        return waypoints(path, float(self.v_maxes[j]), zones, pull=pull and len(path) > 2).reshape(-1, 2)

    def _free_path(self, a, b) -> np.ndarray:
        """The shortest free path a → b (b a free cell centre), as a polyline (n, 2)."""
        g = self.grid
        cell = tuple(int(min(max(math.floor((b[d] - g.lower[d]) / g.resolution), 0), g.shape[d] - 1)) for d in (0, 1))
        mask = np.zeros(g.shape, dtype=bool)
        mask[cell] = True
        path = g.zones.space.path(a, mask, key=("lawnmower", cell))
        if path is None:
            raise ValueError(f"the lawnmower found no free path from {a.tolist()} to {b.tolist()}")
        pts = np.asarray(path.points, dtype=float)
        return pts if np.array_equal(pts[-1], b) else np.vstack([pts, b])

    def _within_v_max(self, p, q, j: int) -> np.ndarray:
        """q, shortened along p → q by a relative 1e-15 at a time (doubling) until |q − p| ≤ agent j's v_max
        as the rounded positions measure it: the route's steps are v_max long only up to rounding."""
        d = q - p
        out, shave = q, 1e-15
        v_max = float(self.v_maxes[j])
        while max(math.hypot(*(out - p)), math.sqrt(float((out - p) @ (out - p)))) > v_max:
            d = d * (1.0 - shave)
            out = p + d
            shave = min(2.0 * shave, 0.5)
        return out

    # -- the motion ---------------------------------------------------------------------------------
    def step(self, ledger, positions: np.ndarray, in_hole=None, target=None) -> np.ndarray:
        """positions[k+1] (N, 2): the next step of every agent's route (from ``positions``, the agents'
        last, shortened by rounding's ulps where the route's step measures above v_max from there)."""
        positions = np.asarray(positions, dtype=float)
        if self.hold is not None:
            return self._step_sorties(positions)
        out = np.empty((self.n_agents, 2))
        holes, phases = np.empty(self.n_agents, dtype=np.int64), np.empty(self.n_agents, dtype=np.int8)
        for j, route in enumerate(self.routes):
            i = route.at(self.t)
            out[j] = self._within_v_max(positions[j], route.positions[i], j)
            holes[j], phases[j] = route.hole[i], route.phase[i]
        self.t += 1
        self._labels = (holes, phases)
        return out

    def _step_sorties(self, positions: np.ndarray) -> np.ndarray:
        """``step`` with sorties: an agent the Mission holds (``hold``: on its way home or on the ground) keeps
        its place on the route; after a takeoff (``take_off``) it walks back to the route first."""
        if self.tj is None:
            self.tj = np.full(self.n_agents, self.t, dtype=np.int64)
        out = np.array(positions, dtype=float, copy=True)
        holes, phases = self._labels[0].copy(), self._labels[1].copy()
        for j, route in enumerate(self.routes):
            if self.hold[j]:
                continue
            back = self.rejoin.get(j)
            if back is not None:
                wps, i = back
                out[j] = self._within_v_max(positions[j], wps[i], j)
                holes[j], phases[j] = route.hole[route.at(int(self.tj[j]))], TRANSIT
                if i + 1 < len(wps):
                    self.rejoin[j] = (wps, i + 1)
                else:
                    del self.rejoin[j]
                    self.tj[j] += 1
                continue
            i = route.at(int(self.tj[j]))
            out[j] = self._within_v_max(positions[j], route.positions[i], j)
            holes[j], phases[j] = route.hole[i], route.phase[i]
            self.tj[j] += 1
        self.t += 1
        self._labels = (holes, phases)
        return out

    def take_off(self, j: int, position) -> None:
        """Agent j took off from ``position`` (its landing point): walk back to where its route goes next."""
        if self.tj is None:
            self.tj = np.full(self.n_agents, self.t, dtype=np.int64)
        route = self.routes[j]
        wps = self._walk(position, route.positions[route.at(int(self.tj[j]))], j)
        if len(wps):
            self.rejoin[j] = (wps, 0)

    def labels(self) -> tuple[np.ndarray, np.ndarray]:
        """(N,) each agent's hole and (N,) phase (1 sweeping, 0 in transit) at the last position returned
        (at the start: its first hole, in transit)."""
        return self._labels[0].copy(), self._labels[1].copy()

    def stats(self) -> dict:
        return {"lawnmower_circuit_steps": [int(len(r.positions) - r.lead) for r in self.routes]}
