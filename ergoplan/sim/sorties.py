"""Sorties: endurance, the planned return and the ground (DESIGN "Round 3 → Endurance, sorties and landing").

Each agent flies sorties. Counting in steps (``units.Sorties``): B_j = ⌊(endurance − reserve)·60/step_seconds⌋
the most airborne steps of a sortie, G_j = ⌈turnaround·60/step_seconds⌉ (at least 1) the fewest steps on
the ground. A sortie takes off at step t0 (its position the landing point, the start for the first) and
lands at step t1, the first step its position is back at the landing point; its deposits are those of
steps t0 … t1−1 and its airborne time (t1 − t0) steps ≤ B_j. Steps t1 … t0'−1 are on the ground (phase
3, no deposit), t0' − t1 ≥ G_j.

The return is planned: R(p) is the number of steps the walk home from p takes (``maps.nogo.waypoints`` of
the free path to the landing point at the agent's own v_max — the very walk the return then makes). Before the step
k → k+1 an airborne agent whose gap = min(t0 + B − k, K − k) − R(p_k) is at most ``slack`` (1; 2 with
zones, whose walks are Lipschitz only up to a corner) turns for home: it lands at k + R(p_k). Each step
moves at most v_max, so R grows by at most one a step, the gap falls by at most two, and a gap ≥ 0 is
kept to the landing: every sortie stays within B and ends by the horizon K. A whole team (not split)
turns for home together when its first member is due, and takes off together once every member has
been on the ground G steps. An agent (a team) takes off again only while a useful sortie fits before
K: reach the nearest hole, deposit there, come back (``need`` steps).

``SortieState`` is part of the Mission (copied with a clone, so a look-ahead simulates the returns).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ProblemError
from ..maps.nogo import waypoints

FLY, RETURN, GROUND = 0, 2, 3   # the agent_phase codes of returning and on the ground (0/1 in flight)


class SortiePlan:
    """What does not change during a run: landing points, budgets, turnaround, the useful-sortie length,
    and the return walk R(p). Checks the problem against the grid (ProblemError naming the key)."""

    def __init__(self, problem, grid, n_agents: int, steps: int):
        s = problem.sorties
        self.n, self.K = int(n_agents), int(steps)
        self.source = problem.source
        self.step_seconds = float(s.step_seconds)
        self.land = np.array(s.land[:self.n], dtype=float).reshape(-1, 2)
        self.budget = np.array([s.budget_steps(j) for j in range(self.n)], dtype=np.int64)
        self.ground = np.array([s.ground_steps(j) for j in range(self.n)], dtype=np.int64)
        self.endurance = np.array(s.endurance[:self.n], dtype=float)
        self.reserve = np.array(s.reserve[:self.n], dtype=float)
        self.vs = problem.agents.v_max_of(self.n)   # each agent's own v_max: its return walk's step
        self.zones = getattr(grid, "zones", None)
        self.grid = grid
        self.slack = 1 if self.zones is None else 2
        self.pull = self.zones is not None and self.zones.nogo is not None and self.zones.raster_blocked is None
        self._check_land()
        from_land, _ = grid.transit_lengths(self.land)   # (N, m) free-path lengths, landing point → hole
        self.need = self._useful_steps(from_land)
        self.leg = self._leg_steps(from_land)

    # -- checks ----------------------------------------------------------------------------------
    def _check_land(self) -> None:
        if self.zones is None:
            return
        inside = self.zones.contains(self.land)
        if inside.any():
            j = int(np.flatnonzero(inside)[0])
            raise ProblemError(self.source, f"agents.land[{j + 1}]", f"found the landing point "
                               f"{[round(float(v), 3) for v in self.land[j]]} inside a no-go zone, expected a point "
                               f"outside every zone")

    def _useful_steps(self, from_land: np.ndarray) -> np.ndarray:
        """(N,) the fewest steps of a useful sortie from each landing point (``from_land`` (N, m) the free
        path's length to each hole): to the nearest hole, one deposit there, back, and the return rule's
        slack; ProblemError if the endurance is shorter or the landing point reaches no hole."""
        need = np.zeros(self.n, dtype=np.int64)
        for j in range(self.n):
            d = float(np.min(from_land[j])) if from_land.shape[1] else math.inf
            if not math.isfinite(d):
                raise ProblemError(self.source, f"agents.land[{j + 1}]", f"found the landing point "
                                   f"{[round(float(v), 3) for v in self.land[j]]} cut off by the no-go zones from "
                                   f"every hole, expected a landing point a free path joins to a hole")
            reach = math.ceil(d / self.vs[j] - 1e-9) + 1   # the walk's last partial step, and the string-pulling's
            need[j] = 2 * reach + 1 + self.slack
            if need[j] > self.budget[j]:
                minutes = need[j] * self.step_seconds / 60.0 + self.reserve[j]
                raise ProblemError(self.source, f"agents.endurance[{j + 1}]",
                                   f"found {self.endurance[j]:g} minutes (reserve {self.reserve[j]:g}), too short "
                                   f"to reach the nearest hole ({d:.6g} away), deposit there and return: it would "
                                   f"need at least {minutes:.4g} minutes")
        return need

    def _leg_steps(self, from_land: np.ndarray) -> np.ndarray:
        """(N,) the steps of one leg between each landing point and the holes (``from_land``, the free
        path's length to each hole, at the agent's own v_max, weighted by the holes' shares of ρ*): a
        sortie's way out, and its way home, as the planners' forecast counts them (``SortieState.forecast``)."""
        t = np.asarray(self.grid.hole_target, dtype=float)
        d = np.where(np.isfinite(from_land), from_land, np.nan)
        w = np.where(np.isfinite(from_land), t[None, :], 0.0)
        mean = np.nansum(d * w, axis=1) / np.maximum(w.sum(axis=1), 1e-300)
        return np.ceil(mean / self.vs - 1e-9)

    # -- the return walk -------------------------------------------------------------------------
    def walk_home(self, j: int, p) -> np.ndarray:
        """Positions after each step (R, 2) from ``p`` to agent j's landing point at v_max by the shortest
        free path (straight where that is free); R = 0 when already there."""
        p = np.asarray(p, dtype=float)
        land = self.land[j]
        if float(np.hypot(*(land - p))) == 0.0:
            return np.zeros((0, 2))
        path = np.array([p, land])
        zones = self.zones
        if zones is not None and zones.segments_blocked(p[None], land[None])[0]:
            g = self.grid
            cell = tuple(int(min(max(math.floor((land[d] - g.lower[d]) / g.resolution), 0), g.shape[d] - 1))
                         for d in (0, 1))
            mask = np.zeros(g.shape, dtype=bool)
            mask[cell] = True
            free = zones.space.path(p, mask, key=("land", cell))
            if free is not None:
                pts = np.asarray(free.points, dtype=float)
                path = pts if np.array_equal(pts[-1], land) else np.vstack([pts, land])
        return waypoints(path, float(self.vs[j]), zones, pull=self.pull and len(path) > 2).reshape(-1, 2)

    def return_steps(self, j: int, p) -> int:
        return len(self.walk_home(j, p))


def _within_v_max(p, q, v: float) -> np.ndarray:
    """q, shortened along p → q by a relative 1e-15 at a time (doubling) until |q − p| ≤ v as rounding measures it."""
    d = q - p
    out, shave = np.array(q, dtype=float), 1e-15
    while max(math.hypot(*(out - p)), math.sqrt(float((out - p) @ (out - p)))) > v:
        d = d * (1.0 - shave)
        out = p + d
        shave = min(2.0 * shave, 0.5)
    return out


class SortieState:
    """The sorties of one mission (see the module docstring). ``mode`` (N,): FLY, RETURN or GROUND;
    ``takeoff``/``landed`` the steps of the current sortie's takeoff and the last landing; ``records`` the
    finished sorties (summary.json ``sorties``); ``returns`` the return visits under way."""

    def __init__(self, plan: SortiePlan, team: bool):
        n = plan.n
        self.plan, self.team = plan, bool(team)
        self.mode = np.zeros(n, dtype=np.int8)
        self.takeoff = np.zeros(n, dtype=np.int64)
        self.landed = np.full(n, -1, dtype=np.int64)
        self.sortie = np.ones(n, dtype=np.int64)
        self.legs: dict = {}                                  # agent → (waypoints, next index)
        self.cache = np.full((n, 2), -1, dtype=np.int64)      # agent → (step, R) of the last exact R
        self.records: list[dict] = []
        self.schedule = None                                  # the run's schedule (not a clone's): its hook
        self.pending: dict = {}                               # agents → (step, hole, a) of a return under way
        self.resume = None                                    # a team's Departure to take after the ground

    def copy(self) -> "SortieState":
        new = object.__new__(SortieState)
        new.__dict__.update(self.__dict__)
        for name in ("mode", "takeoff", "landed", "sortie", "cache"):
            setattr(new, name, getattr(self, name).copy())
        new.legs, new.records, new.schedule = dict(self.legs), list(self.records), None
        new.pending = dict(self.pending)
        return new

    @property
    def flying(self) -> np.ndarray:
        return self.mode == FLY

    @property
    def airborne(self) -> np.ndarray:
        """(N,) bool: the agents that deposit at the current step (not on the ground)."""
        return self.mode != GROUND

    @property
    def team_flying(self) -> bool:
        return bool((self.mode == FLY).all())

    def phases(self, in_hole) -> np.ndarray:
        """(N,) agent_phase codes: 0/1 (``in_hole``) in flight, 2 returning, 3 on the ground."""
        return np.where(self.mode == FLY, np.asarray(in_hole, dtype=np.int8), self.mode).astype(np.int8)

    # -- the forecast the planners read ----------------------------------------------------------
    def budgets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B, G, need) (N,) as the agents fly them: their own, or a whole team's shortest budget, longest
        turnaround and longest useful sortie for every member (it lands and takes off together). Steps."""
        plan = self.plan
        if not self.team:
            return plan.budget, plan.ground, plan.need
        n = plan.n
        return np.full(n, plan.budget.min()), np.full(n, plan.ground.max()), np.full(n, plan.need.max())

    def forecast(self, k: int, end: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(airborne (N,), overhead (N,)): each agent's forecast deposits over the steps k+1 … ``end``
        (default the horizon K), and how many of them the ways out and home take, from the
        sortie state at step k. The current sortie lands at its takeoff + B (at K at the latest; a return
        under way when its walk ends), the agent stays G on the ground and takes off again while a useful
        sortie fits, each sortie at most B long; a whole team lands and takes off together (its shortest
        budget, its longest turnaround). Each sortie still to fly costs a leg out and a leg home
        (``SortiePlan.leg``), the current one its leg home (what is left of it, when returning). Steps."""
        plan = self.plan
        K = plan.K
        end = K if end is None else min(int(end), K)
        n = plan.n
        (B, G, need), leg = self.budgets(), plan.leg
        air, over = np.zeros(n), np.zeros(n)

        def window(first: int, last: int) -> float:   # the steps first … last inside k+1 … end
            return float(max(0, min(last, end) - max(first, k + 1) + 1))

        for j in range(n):
            if self.mode[j] == FLY:
                land = min(int(self.takeoff[j] + B[j]), K)
                air[j] += window(k + 1, land - 1)
                over[j] += min(float(leg[j]), window(k + 1, land - 1))
            elif self.mode[j] == RETURN:
                wps, i, _ = self.legs[j]
                land = k + len(wps) - i
                air[j] += window(k + 1, land - 1)
                over[j] += window(k + 1, land - 1)
            else:
                land = int(self.landed[j])
            t = max(land + int(G[j]), k)
            while K - t >= need[j] and t < end:
                land = min(t + int(B[j]), K)
                fly = window(t, land - 1)   # a sortie deposits from its takeoff to the step before landing
                air[j] += fly
                over[j] += min(2.0 * float(leg[j]), fly)
                t = land + int(G[j])
        return air, over

    def left_in_sortie(self, k: int) -> np.ndarray:
        """(N,) the steps after k each agent's current sortie has before its forecast way home (0 for an
        agent not flying): the landing at takeoff + B (a team: its shortest budget) less a leg (steps)."""
        land = np.minimum(self.takeoff + self.budgets()[0], self.plan.K)
        return np.where(self.mode == FLY, np.maximum(land - 1 - k - self.plan.leg, 0.0), 0.0)

    # -- the return rule -----------------------------------------------------------------------
    def _due(self, j: int, k: int, p) -> bool:
        plan = self.plan
        remaining = min(int(self.takeoff[j] + plan.budget[j]) - k, plan.K - k)
        s, R = self.cache[j]
        if s >= 0 and remaining - (R + (k - s)) > plan.slack + 2:   # R grows by at most one a step
            return False
        R = plan.return_steps(j, p)
        self.cache[j] = (k, R)
        return remaining - R <= plan.slack

    def due(self, k: int, pos) -> np.ndarray:
        """(N,) the flying agents that turn for home before the step k → k+1 (a team: all, when one is due)."""
        out = np.zeros(self.plan.n, dtype=bool)
        for j in np.flatnonzero(self.mode == FLY):
            out[j] = self._due(int(j), k, pos[j])
        if self.team and out.any():
            out = self.mode == FLY
        return out

    def start_return(self, j: int, k: int, p) -> None:
        self.mode[j] = RETURN
        self.legs[j] = (self.plan.walk_home(j, p), 0, k)
        self.cache[j] = (-1, -1)

    # -- the step --------------------------------------------------------------------------------
    def override(self, pos, proposed) -> np.ndarray:
        """``proposed`` with returning agents on their walk home and grounded agents held."""
        out = proposed
        for j in np.flatnonzero(self.mode != FLY):
            if out is proposed:
                out = np.array(proposed, dtype=float, copy=True)
            if self.mode[j] == GROUND:
                out[j] = pos[j]
                continue
            wps, i, k0 = self.legs[j]
            if i < len(wps):
                out[j] = _within_v_max(pos[j], wps[i], float(self.plan.vs[j]))
                self.legs[j] = (wps, i + 1, k0)
            else:
                out[j] = pos[j]
        return out

    def transition(self, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """After the move to step k1: who lands now (walk home done) and who takes off now. Returns
        (landed, took_off) as index arrays."""
        plan = self.plan
        landed = []
        for j in np.flatnonzero(self.mode == RETURN):
            wps, i, k0 = self.legs[j]
            if i >= len(wps):
                self.mode[j] = GROUND
                self.landed[j] = k1
                del self.legs[j]
                air = k1 - int(self.takeoff[j])
                minutes = air * plan.step_seconds / 60.0
                self.records.append({"agent": int(j), "sortie": int(self.sortie[j]), "takeoff": int(self.takeoff[j]),
                                     "land": int(k1), "airborne_minutes": minutes,
                                     "reserve_minutes": float(plan.endurance[j] - minutes)})
                landed.append(int(j))
        ground = self.mode == GROUND
        ready = ground & (k1 - self.landed >= plan.ground) & (plan.K - k1 >= plan.need)
        if self.team:
            ready = ready if (ground.all() and ready.all()) else np.zeros_like(ready)
        took = np.flatnonzero(ready)
        for j in took:
            self.mode[j] = FLY
            self.takeoff[j] = k1
            self.sortie[j] += 1
        return np.array(landed, dtype=np.int64), took

    def finish(self, K: int) -> None:
        """Record the sorties the horizon ends in the air (none, by the return rule, but a run cut short)."""
        for j in np.flatnonzero(self.mode != GROUND):
            air = K - int(self.takeoff[j])
            minutes = air * self.plan.step_seconds / 60.0
            self.records.append({"agent": int(j), "sortie": int(self.sortie[j]), "takeoff": int(self.takeoff[j]),
                                 "land": None, "airborne_minutes": minutes,
                                 "reserve_minutes": float(self.plan.endurance[j] - minutes)})

    def summary(self) -> list[dict]:
        return sorted(self.records, key=lambda r: (r["agent"], r["sortie"]))


# ---------------------------------------------------------------------------------------------
# the Mission's hooks: the visit tracker's side of a return, a landing and a takeoff
# ---------------------------------------------------------------------------------------------
def make_state(problem, grid, n_agents: int, steps: int, split: bool) -> SortieState | None:
    """The sortie state of a mission on ``problem`` (None without ``agents.endurance``)."""
    if getattr(problem, "sorties", None) is None:
        return None
    return SortieState(SortiePlan(problem, grid, n_agents, steps), team=not split)


def _split(tracker) -> bool:
    return hasattr(tracker, "agents")


def begin_returns(mission, leave):
    """Before the step k → k+1: the agents due turn for home (their hole visits closed, a return visit
    begun); returns ``leave`` without the departures of agents not flying (a team: None while away)."""
    st, tracker, k = mission.sorties, mission.tracker, mission.k
    due = st.due(k, mission.pos)
    if due.any():
        a = mission.ledger.omega2_mass()
        if _split(tracker):
            for j in np.flatnonzero(due):
                t = tracker.agents[j]
                if mission.scheduled:
                    if leave and j in leave:   # leaving for a new hole and going home at once: home first
                        t.target, t.cycle = leave[j].hole, leave[j].cycle
                    t.close(k)
                    t.in_hole[:] = False       # not in a hole: no split schedule moves it while away
                    t.arrive_j[:] = -1
                    t._all = False
                st.pending[(int(j),)] = (k, int(t.target), a)
                st.start_return(int(j), k, mission.pos[j])
        else:
            if mission.scheduled and st.team_flying:
                resume = leave or None
                hook = getattr(st.schedule, "sortie_return", None)
                if resume is None and hook is not None:
                    resume = hook(k, mission.ledger, tracker)
                tracker.close(k)
                st.resume = resume
            st.pending[tuple(int(j) for j in np.flatnonzero(due))] = (k, int(tracker.target), a)
            for j in np.flatnonzero(due):
                st.start_return(int(j), k, mission.pos[j])
    if not leave:
        return leave
    if _split(tracker):
        return {j: d for j, d in leave.items() if st.mode[j] == FLY}
    return leave if st.team_flying else None


def after_step(mission, landed, took) -> None:
    """After the deposit of step k1 = mission.k: the return visits of agents (a team) now all landed, and
    the hole visits of agents (the team) that took off."""
    from .visits import Visit

    st, tracker, k1 = mission.sorties, mission.tracker, mission.k
    if len(landed):
        for key, (k0, hole, a) in list(st.pending.items()):
            if all(st.mode[j] == GROUND for j in key):
                land = max(int(st.landed[j]) for j in key)
                steps = float(np.mean([int(st.landed[j]) - k0 for j in key]))
                visit = Visit(hole=hole, cycle=0, start=k0, arrive=land, depart=land, transit_steps=steps,
                              dwell_steps=0.0, a=float(a), theorem1_bound=float("nan"), theorem1_ok=False,
                              complete=True, agent=key[0] if _split(tracker) else list(key), kind="return")
                (tracker.agents[key[0]] if _split(tracker) else tracker).visits.append(visit)
                del st.pending[key]
    if len(took):
        take_off = getattr(mission.mover, "take_off", None)
        if take_off is not None:
            for j in took:
                take_off(int(j), mission.pos[j])
        if mission.scheduled:
            a = mission.ledger.omega2_mass()
            if _split(tracker):
                for j in took:
                    t = tracker.agents[j]
                    tracker.begin(int(j), k1, int(t.target), int(t.cycle), a, mission.pos)
            else:
                resume = st.resume
                hole, cycle = (resume.hole, resume.cycle) if resume else (tracker.target, tracker.cycle)
                tracker.begin(k1, hole, cycle, a, mission.pos)
                st.resume = None


def observe(mission) -> None:
    """The tracker classifies step k's deposits of the agents in flight only."""
    st, tracker = mission.sorties, mission.tracker
    if _split(tracker):
        for j, t in enumerate(tracker.agents):
            if st.mode[j] == FLY:
                t.observe(mission.k, mission.pos[j:j + 1])
    elif st.team_flying:
        tracker.observe(mission.k, mission.pos)


def close(mission, K: int) -> None:
    """The horizon: close the visits still open (agents in flight), record the sorties."""
    st, tracker = mission.sorties, mission.tracker
    if mission.scheduled:
        if _split(tracker):
            for j, t in enumerate(tracker.agents):
                if st.mode[j] == FLY:
                    t.close(K, complete=False)
        elif st.team_flying:
            tracker.close(K, complete=False)
    st.finish(K)
