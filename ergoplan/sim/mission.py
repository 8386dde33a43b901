"""The mission state one step of the flow changes, and the step itself (the only code that deposits)."""
from __future__ import annotations

import numpy as np

from ..density import Grid
from ..maps import compiled as zone_geometry
from ..problem import Problem
from ..motion.paper import MAY_ARRIVE, STEP_BY_STEP
from . import zone_kernels
from .visits import SplitTracker, VisitTracker

MAX_RUN = 1000   # steps in one compiled call at most: a Ctrl-C is taken between calls


class Mission:
    """The state one step of the flow changes: the ledger, the positions and the visit tracker.

    A whole team (the paper) has one target hole and one ``VisitTracker``; a split team (``split``) a
    ``SplitTracker`` with a target per agent, and its schedule's departures are ``{agent: Departure}``.

    ``advance(leave)`` is the whole step k → k+1 (apply the schedule's departure, move, deposit,
    classify); ``simulate`` drives it and records the trace, and a schedule that looks ahead runs
    ``clone()``s of it — so a look-ahead is the very same computation as the run it predicts.

    No-go zones (``grid.zones``) are enforced here, the one place every step passes: an agent in
    transit follows its shortest free path at v_max (``guide``; the motion still decides in-hole
    steps), and every step, whichever motion proposed it, is checked against the zones and a blocked
    one shortened to just before the boundary (``zones.constrain``). No step ends in or crosses a zone.

    ``advance_decided(schedule)`` asks the schedule first: where it promises to stay for a number of
    steps (``stay``, a ``schedule.base.Stay``) and the motion can make them in one compiled call (the
    paper's laws, a whole team, no zones or exact polygons only: ``PaperMotion.steps``,
    ``sim.zone_kernels.mission_steps``), they are made so — the same arithmetic in the same order as that
    many ``advance(None)`` — else one step is made by its ``decide``.
    """

    __slots__ = ("ledger", "mover", "tracker", "pos", "k", "V", "V_sum", "scheduled", "interrupt", "zones", "guide",
                 "compiled", "sorties", "routes")

    def __init__(self, ledger, mover, tracker, pos, k, V, V_sum, scheduled, interrupt=None, zones=None, guide=None,
                 sorties=None):
        self.ledger, self.mover, self.tracker, self.pos = ledger, mover, tracker, pos
        self.k, self.V, self.V_sum, self.scheduled = k, V, V_sum, scheduled
        self.interrupt = interrupt   # the run's Ctrl-C flag, for loops that simulate clones
        self.zones, self.guide = zones, guide   # maps.zones.Zones / TransitGuide, None without zones
        # several steps in one compiled call: a whole team, no zones, a motion and a ledger that offer it
        # (with zones: the exact polygons, whose check and clip the zone kernels repeat); not with sorties
        self.compiled = (isinstance(tracker, VisitTracker) and (zones is None or zone_geometry.supports(zones))
                         and hasattr(mover, "steps") and hasattr(ledger, "deposit_state") and sorties is None)
        self.sorties = sorties   # sim.sorties.SortieState with agents.endurance, else None
        #: split: agent → (route (L, 2), next index) of a departure ``via`` a route (a sweep of Ω1)
        self.routes: dict[int, tuple] = {}

    def check_interrupt(self) -> None:
        if self.interrupt is not None and self.interrupt.requested:
            raise KeyboardInterrupt

    @classmethod
    def begin(cls, problem: Problem, grid: Grid, ledger, sched, mover, n_agents: int,
              split: bool = False, steps: int | None = None) -> "Mission":
        """Step 0: deposit the starts; the schedule (if any) picks the first hole (each agent's, split)."""
        pos = problem.starts(n_agents).copy()
        V0 = ledger.deposit(pos)
        zones = getattr(grid, "zones", None)
        guide = None
        if zones is not None and sched is not None:
            from ..maps.zones import TransitGuide
            guide = TransitGuide(zones, grid, problem.agents.v_max_of(n_agents) if problem.agents.mixed_speed(n_agents)
                                  else problem.agents.v_max)
        tracker = SplitTracker(grid, n_agents) if split else VisitTracker(grid, n_agents)
        sorties = None
        if getattr(problem, "sorties", None) is not None:
            from .sorties import make_state
            sorties = make_state(problem, grid, n_agents, steps if steps is not None else problem.run.steps, split)
            sorties.schedule = sched
            hook = getattr(sched, "use_sorties", None)
            if hook is not None:   # the planners forecast who is in the air when
                hook(sorties)
        mission = cls(ledger, mover, tracker, pos, 0, V0, V0, sched is not None, zones=zones, guide=guide,
                      sorties=sorties)
        if sched is not None:
            mission.first_visit(sched.first_hole(ledger, pos))
        return mission

    def first_visit(self, hole) -> None:
        """(Re)start the mission's first visit, at step 0, for ``hole`` (a hole per agent, split)."""
        a = self.ledger.omega2_mass()
        if isinstance(self.tracker, SplitTracker):
            for j, h in enumerate(hole):
                self.tracker.begin(j, 0, int(h), 0, a, self.pos)
        else:
            self.tracker.begin(0, hole, 0, a, self.pos)

    def advance(self, leave) -> float:
        """One step: leave for ``leave.hole`` first if given (split: ``{agent: Departure}``), move,
        deposit; returns V_{k+1}."""
        tracker = self.tracker
        sorties = self.sorties
        if sorties is not None:   # the agents due turn for home; no departure for those not flying
            from . import sorties as sortie_hooks
            leave = sortie_hooks.begin_returns(self, leave)
        if leave:
            a = self.ledger.omega2_mass()
            if isinstance(tracker, SplitTracker):
                for j, dep in leave.items():
                    tracker.agents[j].close(self.k, capped=dep.capped)
                    tracker.begin(j, self.k, dep.hole, dep.cycle, a, self.pos)
                    route = dep.via(self.ledger, self.pos[j]) if callable(dep.via) else dep.via
                    if route is not None and len(route):
                        self.routes[j] = (route, 0)
                    else:
                        self.routes.pop(j, None)
            else:
                tracker.close(self.k, capped=leave.capped)
                tracker.begin(self.k, leave.hole, leave.cycle, a, self.pos)
        if sorties is not None:
            if hasattr(self.mover, "hold"):   # a motion that reads them (smc, lawnmower)
                self.mover.airborne, self.mover.hold = sorties.airborne, ~sorties.flying
        pos = self.mover.step(self.ledger, self.pos, tracker.in_hole, tracker.target)
        routed = None
        if self.routes:   # agents on a route fly it; their transit proper begins where it ends
            pos, routed = self._fly_routes(pos)
        if self.zones is not None and self.guide is not None:   # transit: the free path (Theorem 1's h steps)
            in_hole = tracker.in_hole if sorties is None else tracker.in_hole | ~sorties.flying
            if routed is not None:
                in_hole = in_hole | routed
            pos = self.guide.step(self.pos, pos, in_hole, tracker.target, tracker.start)
        if sorties is not None:   # the walk home, the ground
            pos = sorties.override(self.pos, pos)
        if self.zones is not None:
            pos = self.zones.constrain(self.pos, pos)   # the hard check, for every motion
        self.pos = pos
        if sorties is None:
            self.V = self.ledger.deposit(self.pos)
        else:   # landings and takeoffs at k+1, then the deposits of the agents airborne there
            landed, took = sorties.transition(self.k + 1)
            self.V = self.ledger.deposit_airborne(self.pos, sorties.airborne)
        self.k += 1
        self.V_sum += self.V
        if sorties is not None:
            sortie_hooks.after_step(self, landed, took)
            if self.scheduled:
                sortie_hooks.observe(self)
        elif self.scheduled:
            if routed is None:
                tracker.observe(self.k, self.pos)
            else:   # an agent on its route has not begun its transit: it cannot arrive yet
                tracker.observe(self.k, self.pos, skip=routed)
        return self.V

    def _fly_routes(self, proposed):
        """``proposed`` with each routed agent at its route's next position; (positions, (N,) bool routed
        this step). A route used up is dropped."""
        out = np.array(proposed, dtype=float, copy=True)
        routed = np.zeros(len(out), dtype=bool)
        for j, (route, i) in list(self.routes.items()):
            out[j] = route[i]
            routed[j] = True
            if i + 1 < len(route):
                self.routes[j] = (route, i + 1)
            else:
                del self.routes[j]
        return out, routed

    def advance_decided(self, schedule, horizon: int, record=None) -> int:
        """Advance by the schedule's decisions, never past step ``horizon``: the steps it promises to stay
        (``schedule.stay``, where it has one) in one compiled call if ``compiled``, else one step by
        ``schedule.decide``.
        ``record`` = (V, positions) arrays indexed by step get the steps made. Returns how many."""
        k0, tracker = self.k, self.tracker
        n = 0
        if self.compiled and hasattr(schedule, "stay"):
            stay = schedule.stay(k0, self.ledger, tracker)
            n = min(stay.steps, horizon - k0, MAX_RUN)
        if n > 0:
            out = None if record is None else (record[0][k0 + 1:k0 + 1 + n], record[1][k0 + 1:k0 + 1 + n])
            if self.zones is None:
                self.pos, made, why, self.V_sum = self.mover.steps(self.ledger, self.pos, tracker.in_hole,
                                                                   tracker.target, n, stay.deficit_above, self.V_sum, out)
            else:   # the law, the guide's transit and the zones' check in one compiled call
                self.pos, made, why, self.V_sum = zone_kernels.mission_steps(
                    self.mover, self.guide, self.zones, self.ledger, self.pos, tracker, n, stay.deficit_above,
                    self.V_sum, out)
            self.k += made
            if made:
                self.V = self.ledger.V
            if why == MAY_ARRIVE:   # the tracker classifies the last step
                tracker.observe(self.k, self.pos)
                return made
            if why != STEP_BY_STEP and made > 0:
                return made
            # a step the kernel leaves to ``advance`` (past the ledger's horizon, or one that does not
            # deposit: it raises), still within the promise; or the deficit stop at once: the schedule decides
        if n > 0 and why == STEP_BY_STEP or (self.sorties is not None and self.sorties.team
                                              and not self.sorties.team_flying):
            leave = None   # (a whole team on its way home or on the ground: no departure to decide)
        else:
            leave = schedule.decide(self.k, self.ledger, tracker)
        self.advance(leave)
        if record is not None:
            record[0][self.k], record[1][self.k] = self.V, self.pos
        return self.k - k0

    def clone(self) -> "Mission":
        """An independent copy (the grid and the motion model are shared; a stateful motion cannot
        be cloned and says so)."""
        if self.mover.stateful:
            raise TypeError(f"motion {self.mover.name!r} keeps state between steps and cannot be cloned")
        new = Mission(self.ledger.copy(), self.mover, self.tracker.copy(), self.pos.copy(), self.k,
                      self.V, self.V_sum, self.scheduled, self.interrupt, self.zones,
                      None if self.guide is None else self.guide.copy(),
                      None if self.sorties is None else self.sorties.copy())
        new.routes = dict(self.routes)
        return new

    def close(self, horizon: int) -> None:
        """The horizon: close the visits still open (incomplete) and, with sorties, record them."""
        if self.sorties is None:
            if self.scheduled:
                self.tracker.close(horizon, complete=False)
            return
        from .sorties import close
        close(self, horizon)
