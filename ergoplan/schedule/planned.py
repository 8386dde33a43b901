"""The planned schedule: the plan (``schedule.plan``) followed on the real ledger as a receding-horizon
schedule. A visit ends when the team-mean dwell reaches the planned h′ and (``mode="theorem1"``)
Theorem 1 (eq. 9) holds with the *measured* a, so every visit the tracker records meets the bound; at
every departure the model is calibrated on the visit just made and the rest of the plan re-solved
from the measured state. With a motion that keeps no state (the paper's laws) the look-ahead
(``schedule.rollout``) chooses the order at step 0 and every departure instead, by simulation.
A mixed team (unlike speeds) moves here as one team: the plan's transit times are at its slowest member's
v_max, since a visit's dwell counts from the team's arrival (``plan.planner``); each agent still moves at
its own speed and Theorem 1 is checked on the measured team-mean h."""
from __future__ import annotations

import math
import time
from dataclasses import fields

import numpy as np

from ..options import FOREVER
from .base import Departure, Stay, first_hole_eq15, next_departure
from .plan import Decoded, Outcome, Planner, PlanSettings
from .rollout import Continuations, DwellPolicy, LookAhead, LookAheadSettings, run_to_horizon
from .tours import candidate_tours, nearest_neighbour_tour

_PLAN_FIELDS = frozenset(f.name for f in fields(PlanSettings))


class PlannedSchedule:
    """The schedule interface (``first_hole``, ``attach``, ``decide``, ``stats``) over a receding-horizon
    plan. ``settings`` are the planner's, ``look_ahead`` the look-ahead's."""

    name = "planned"

    def __init__(self, problem, grid, n_agents: int, steps: int, mode: str = "theorem1",
                 settings: PlanSettings | None = None, look_ahead: LookAheadSettings | None = None):
        self.planner = Planner(problem, grid, n_agents, steps, mode, settings)
        self.look_ahead = LookAhead(look_ahead or LookAheadSettings(), mode, steps)
        self.tour: tuple[int, ...] = ()
        self.plan: Outcome | None = None          # the rest of the plan, its first visit the current one
        self.initial_plan: Outcome | None = None
        self.initial_seconds = self.replan_seconds = 0.0
        self.replans = self.infeasible_replans = self.horizon_replans = 0
        self._visit_start_masses: np.ndarray | None = None   # region team-step masses at the last departure
        self._previous = 0                        # hole the current visit came from (0: the starts)
        self._continuations: Continuations | None = None
        self.sortie_choices: list[list] = []      # with sorties: [step, "resume" | "on"] at each return
        self._flown: float | None = None          # Σ V_k of the step-0 plan flown on a clone (``_fly_plan``)
        self._flown_seconds = 0.0

    @classmethod
    def from_problem(cls, problem, grid, n_agents: int, steps: int, mode: str = "theorem1",
                     **options) -> "PlannedSchedule":
        """``options``: fields of ``PlanSettings`` and of ``LookAheadSettings`` (a TypeError names any other)."""
        plan = {k: v for k, v in options.items() if k in _PLAN_FIELDS}
        look = {k: v for k, v in options.items() if k not in _PLAN_FIELDS}
        return cls(problem, grid, n_agents, steps, mode, PlanSettings(**plan) if plan else None,
                   LookAheadSettings(**look) if look else None)

    @property
    def mode(self) -> str:
        return self.planner.mode

    @property
    def settings(self) -> PlanSettings:
        return self.planner.settings

    @property
    def planned_dwell(self) -> float:
        """Team-mean dwell h′ the plan gives the current visit (steps)."""
        dec = self._decoded()
        return float(dec.dwell[0]) if dec is not None else math.inf

    def _decoded(self) -> Decoded | None:
        return self.plan.decoded if self.plan is not None else None

    # -- the schedule interface ----------------------------------------------------------------
    def first_hole(self, ledger, positions: np.ndarray) -> int:
        t0 = time.perf_counter()
        self.tour, out, _ = self.planner.initial(ledger, positions)
        self._visit_start_masses = ledger.region_team_steps()
        self.initial_seconds = time.perf_counter() - t0
        self.initial_plan = self.plan = out
        return self.tour[0]

    def attach(self, mission) -> None:
        """The simulator hands over its Mission at step 0: with the look-ahead on and a motion that keeps
        no state, the order and then every departure are chosen by simulating clones of it; on such a
        motion the plan of the order chosen is also flown once for the prediction (``_fly_plan``)."""
        if self.look_ahead.attach(mission, len(self.tour)):
            self._choose_tour(mission)
        if self.look_ahead.settings.predict_by_flight and not mission.mover.stateful:
            self._fly_plan(mission)   # the plan of the order chosen

    def decide(self, k: int, ledger, tracker) -> Departure | None:
        if not tracker.all_arrived or len(self.tour) == 1:
            return None
        if self.look_ahead.active:
            return self._decide_by_look_ahead(k, ledger, tracker)
        dec = self._decoded()
        if dec is None or len(dec.holes) <= 1:   # the plan's last visit runs to the horizon
            return None
        if tracker.dwell_steps(k) < self.planned_dwell:
            return None
        if self.mode == "theorem1" and not tracker.theorem1_holds(k):
            return None
        return self._depart(k, ledger, tracker, next_departure(self.tour, tracker.target, tracker.cycle))

    def use_sorties(self, state) -> None:
        """The run's sortie state: the plan's model then runs on the team's forecast airborne clock."""
        self.planner.use_sorties(state)

    def sortie_return(self, k: int, ledger, tracker) -> Departure | None:
        """Sorties: the team turns for home at step k (its airborne time is what the return needs). A visit
        under way ends there as a departure would: the model is calibrated on it, and the rest of the plan
        is re-solved from the measured state for both ways the next sortie can begin — back to the hole
        just left (its visit resumed) or on to the tour's next hole —, each on the forecast airborne clock
        with the way out from the landing points as the first transit (``Planner._clock``); the team takes
        off for the one of lower model score (ties: on), or with the look-ahead active the one of lower
        simulated Σ V_k (``LookAhead.choose_after_return``). Returns that hole's Departure, or None to resume the hole left
        (and a team still in transit resumes its transit)."""
        if not tracker.all_arrived or len(self.tour) == 1:
            return None
        hole = tracker.target
        on = next_departure(self.tour, hole, tracker.cycle)
        i = self.tour.index(hole)
        self._observe(k, ledger, tracker, hole)
        t0 = time.perf_counter()
        on_out = self.planner.replan(k, ledger, self.tour[i + 1:] + self.tour[:i + 1], 0, self.plan, after_return=True)
        again_out = self.planner.replan(k, ledger, self.tour[i:] + self.tour[:i], 0, self.plan, after_return=True)
        self.replan_seconds += time.perf_counter() - t0
        self.replans += 1
        if self.look_ahead.active:   # by simulation, as every other choice of the look-ahead
            resume = self.look_ahead.choose_after_return(self._continuations, on)
        else:
            resume = again_out.score < on_out.score
        self.sortie_choices.append([int(k), "resume" if resume else "on"])
        out = again_out if resume else on_out
        self.horizon_replans += out.status == "horizon"
        if out.decoded is None or not out.decoded.feasible:
            self.infeasible_replans += 1
            out = self.plan if resume else _shifted(self.plan)
        self.plan = out
        self._previous = 0   # the next visit's transit is from the landing point
        return None if resume else on

    def stay(self, k: int, ledger, tracker) -> Stay:
        """How long ``decide`` is sure to stay from step k (see ``Stay``): while the team is arriving,
        then (look-ahead off) until the planned h′ and, in theorem1 mode, Theorem 1 are reached."""
        if not tracker.all_arrived or len(self.tour) == 1:
            return Stay(FOREVER)
        if self.look_ahead.active:
            return self.look_ahead.stay(k, ledger, tracker)
        dec = self._decoded()
        if dec is None or len(dec.holes) <= 1:
            return Stay(FOREVER)
        dwell = self.planned_dwell
        steps = 0 if math.isnan(dwell) else tracker.steps_until_dwell(k, dwell)   # decide: not h′ < NaN
        if self.mode == "theorem1":
            steps = max(steps, tracker.steps_until_theorem1(k))
        return Stay(steps)

    def _observe(self, k: int, ledger, tracker, hole: int) -> None:
        """Calibrate the model on the visit to ``hole`` that ends at step k."""
        Z = ledger.region_team_steps()
        self.planner.calibration.observe(hole, self._previous, tracker.transit_steps(k), tracker.dwell_steps(k),
                                         Z - self._visit_start_masses)
        self._previous = hole
        self._visit_start_masses = Z

    def _depart(self, k: int, ledger, tracker, leave: Departure) -> Departure:
        """Leave now as ``leave`` says: calibrate on the visit just made, then re-plan the rest from the
        measured state (the previous plan less its first visit when the re-plan finds nothing)."""
        hole = tracker.target
        self._observe(k, ledger, tracker, hole)
        j = self.tour.index(leave.hole)
        rotated = self.tour[j:] + self.tour[:j]
        t0 = time.perf_counter()
        out = self.planner.replan(k, ledger, rotated, hole, self.plan)
        self.replan_seconds += time.perf_counter() - t0
        self.replans += 1
        self.horizon_replans += out.status == "horizon"
        if out.decoded is None or not out.decoded.feasible:
            self.infeasible_replans += 1
            out = _shifted(self.plan)
        self.plan = out
        return leave

    # -- look-ahead by simulation --------------------------------------------------------------
    def _choose_tour(self, mission) -> None:
        """Step 0: the candidate orders — the plan's, the order search's (every cyclic order from every
        hole for m ≤ 4, else the shortest cycle from every hole both ways) and Algorithm 1's own (eq. 15 +
        nearest neighbour) — simulated by Algorithm 1's rule; the plan is re-solved for the best."""
        grid, problem, holes = self.planner.grid, self.planner.problem, self.planner.holes
        first = first_hole_eq15(grid.means, problem.weights, mission.pos, holes)
        tours = [self.tour, tuple(nearest_neighbour_tour(grid.means, first, holes))]
        tours = list(dict.fromkeys(tours + candidate_tours(self.planner.calibration.transit, holes=holes)))  # the plan's first: it wins ties
        best = self.look_ahead.choose_order(Continuations(problem, grid, self.mode, self.tour), tours)
        if best != self.tour:
            self.tour = best
            mission.first_visit(best[0])
            self.initial_plan = self.plan = self.planner.plan_for(mission.ledger, mission.pos, best)
        self._continuations = Continuations(problem, grid, self.mode, self.tour)

    def _decide_by_look_ahead(self, k: int, ledger, tracker) -> Departure | None:
        dec = self._decoded()
        leave = self.look_ahead.departure(k, ledger, tracker, self._continuations, self.planned_dwell,
                                          dec.dwell if dec is not None else None)
        return None if leave is None else self._depart(k, ledger, tracker, leave)

    def _fly_plan(self, mission) -> None:
        """A prediction on a motion that keeps no state (with the look-ahead on or off): the step-0 plan flown
        once on a clone of the run to the horizon — each visit left at its planned dwell h′ once Theorem 1 holds
        (theorem1 mode), open loop (no re-plan), Algorithm 1's rule if the visits run out."""
        dec = self._decoded()
        if dec is None:
            return
        t0 = time.perf_counter()
        fly = Continuations(self.planner.problem, self.planner.grid, self.mode, self.tour).decider(
            DwellPolicy(tuple(float(h) for h in dec.dwell)))
        self._flown = float(run_to_horizon(mission.clone(), fly, fly, self.look_ahead.horizon)[0])
        self._flown_seconds = time.perf_counter() - t0

    def _prediction(self, dec, shape: float | None) -> tuple[float | None, str | None]:
        """(Σ V_k predicted before the run, how), the lower of the simulations made at step 0 on a motion that
        keeps no state: "look-ahead" (the chosen order flown by Algorithm 1's rule) or "flown" (the step-0 plan
        flown by its dwells, ``_fly_plan``); else "model" (the region model and its shape term, where the
        motion cannot be cloned: the MPC; ``shape`` its Σ over the initial plan)."""
        la = self.look_ahead
        if la.active and la.choices and str(la.choices[0]).startswith("order "):
            if self._flown is None or la.predicted[0] <= self._flown:
                return float(la.predicted[0]), "look-ahead"
        if self._flown is not None:
            return self._flown, "flown"
        if dec is None:
            return None, None
        return float(dec.V_model) + shape, "model"

    def stats(self) -> dict:
        dec = self.initial_plan.decoded if self.initial_plan is not None else None
        shape = self.planner.shape_V_sum(self.initial_plan)
        predicted, how = self._prediction(dec, shape)
        return {
            "plan_mode": self.mode,
            "plan_rule": "dwell",
            "plan_order": list(self.tour),
            "plan_status": "solved" if dec is not None and dec.feasible else "infeasible",
            # the planner's prediction before the run (``_prediction``): the lower of the step-0 simulations on
            # the run's own motion and ledger (the chosen order by Algorithm 1's rule, with the look-ahead; the
            # plan flown by its dwells); for a motion that cannot be cloned the region model plus its shape term
            "plan_predicted_V_integral": predicted,
            "plan_prediction": how,
            # the region model's Σ_k Σ_r |mass_r(ρ_k) − mass_r(ρ*)|: below V_k at every step on its masses
            "plan_model_V_integral": float(dec.V_model) if dec is not None else None,
            # what the region bound misses where deposits land in their regions as at random (model.model_shape_V)
            "plan_shape_V_integral": shape,
            "plan_flown_V_integral": self._flown,   # the step-0 plan flown by its dwells (None: not flown)
            "plan_flight_seconds": self._flown_seconds,
            "plan_initial_visits": int(len(dec.holes)) if dec is not None else 0,
            "plan_solve_seconds": self.initial_seconds,
            "plan_replans": self.replans,
            "plan_replan_seconds": self.replan_seconds,
            "plan_infeasible_replans": self.infeasible_replans,
            # re-plans where no departure fits the steps left: the horizon ends the visit (``horizon_visit``)
            "plan_horizon_replans": self.horizon_replans,
            "plan_calibration": self.planner.calibration.to_json(),
            **({"plan_sortie_choices": self.sortie_choices} if self.sortie_choices else {}),
            **self.look_ahead.stats(),
        }


def _shifted(out: Outcome | None) -> Outcome | None:
    """The plan ``out`` without its first visit."""
    if out is None or out.decoded is None:
        return out
    d = out.decoded
    cut = lambda a: a[1:] if len(a) > 1 else a
    dec = Decoded(cut(d.holes), cut(d.transit), cut(d.depart), cut(d.dwell), cut(d.arrive), cut(d.a),
                  cut(d.bound), cut(d.theorem1_ok), d.feasible, d.V_model)
    return Outcome(dec, np.concatenate([out.D[1:], [0.0]]), out.status, 0, max(out.n_visits - 1, 1), None)
