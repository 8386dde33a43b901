"""The planned schedule's look-ahead: candidate continuations of the run, each simulated to the horizon
on a clone of the mission (the same ledger arithmetic and motion), and the one of lowest Σ_k V_k taken.
A continuation is a named policy — ``RulePolicy(β)`` Algorithm 1's rule, ``DwellPolicy(dwells)`` given
team-mean dwells then the rule — optionally with the current visit left at a given dwell
(``Candidate``); ``Continuations`` turns policies into deciders on a fixed cyclic order (objects with
the schedule's ``decide`` and ``stay``), ``run_to_horizon`` simulates a clone, and ``LookAhead`` makes
the choices of one run. Clones are
``ergoplan.sim.mission.Mission`` objects handed over by the loop; this module never imports the loop."""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import ClassVar, Union

from ..parallel import fork_workers, run_tasks
from .base import Departure, Stay, next_departure
from .greedy import GreedySchedule


@dataclass(frozen=True)
class LookAheadSettings:
    """The look-ahead's settings (``schedule_options`` of ``simulate``, with the planner's).

    ``rollout`` on/off (it runs only with a motion that keeps no state between steps, i.e. the paper's
    laws). The candidates at each arrival: the last choice's own continuation, Algorithm 1's rule,
    Theorem 1's least whole dwell + each of ``rollout_offsets`` (steps) then the rule (free mode: also
    each of ``rollout_free_fractions`` of that least dwell, shorter than the bound allows), with
    ``rollout_plan`` the current plan's dwells followed open loop, as solved and scaled by each of
    ``rollout_plan_scales``, and Algorithm 1's rule with each β (mass) of ``rollout_betas``.
    ``rollout_verify`` simulates the last choice's continuation again (its value is otherwise the last
    prediction) and records the difference. ``rollout_workers`` forked processes (None: one per core;
    serial where forking is unsafe, see ``parallel.fork_workers``) — the same numbers either way.
    ``predict_by_flight``: on a motion that keeps no state, the planned schedule's step-0 plan is flown once on
    a clone to the horizon (one run's steps more) for its prediction — the lower of that and, with the
    look-ahead on, the chosen order's simulated value; off, without the look-ahead the model's.
    """

    rollout: bool = True
    rollout_plan: bool = True
    rollout_plan_scales: tuple = (0.8, 1.25)
    rollout_betas: tuple = ()
    rollout_verify: bool = False
    rollout_offsets: tuple = (0, 15, 30, 60, 100, 150, 220, 320, 450)
    rollout_free_fractions: tuple = (0.0, 0.5)
    rollout_workers: int | None = None
    predict_by_flight: bool = True

    def __post_init__(self):
        if self.rollout_workers is not None and self.rollout_workers < 1:
            raise ValueError(f"rollout_workers must be None or >= 1, got {self.rollout_workers}")


# ---------------------------------------------------------------------------------------------
# continuations
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RulePolicy:
    """Algorithm 1's departure rule (eq. 16 and Theorem 1, the problem's γ and dwell cap) with β
    (mass; None: the problem's), for every visit it is handed."""

    beta: float | None = None
    kind: ClassVar[str] = "rule"

    def after_visit(self) -> "Policy":
        """The policy left for the visits after the one it decided."""
        return self


@dataclass(frozen=True)
class DwellPolicy:
    """The given team-mean dwells (steps), one per visit it is handed in order (Theorem 1 still kept
    in theorem1 mode), then Algorithm 1's rule."""

    dwells: tuple
    kind: ClassVar[str] = "dwells"

    def __post_init__(self):
        object.__setattr__(self, "dwells", tuple(self.dwells))

    def after_visit(self) -> "Policy":
        rest = self.dwells[1:]
        return DwellPolicy(rest) if rest else RulePolicy()


Policy = Union[RulePolicy, DwellPolicy]


@dataclass(frozen=True)
class Candidate:
    """One look-ahead candidate: the current visit left at team-mean dwell ``first`` (steps; None: as
    ``then`` says), the visits after it by the policy ``then``."""

    first: float | None
    then: Policy

    @property
    def label(self):
        """How the choice is recorded: the dwell, or ``"by rule"`` / ``"by dwells"``."""
        return ("by " + self.then.kind) if self.first is None else self.first

    def after_visit(self) -> Policy:
        """The continuation left for the visits after the current one."""
        return self.then.after_visit() if self.first is None else self.then


class LeaveAt:
    """The decider that leaves once the team-mean dwell reaches ``dwell`` (steps) and, with ``theorem1``,
    Theorem 1 holds; for the next hole of the cyclic ``tour``."""

    def __init__(self, tour: tuple, dwell: float, theorem1: bool):
        self.tour, self.dwell, self.theorem1 = tour, dwell, theorem1

    def decide(self, k: int, ledger, tracker) -> Departure | None:
        if tracker.dwell_steps(k) >= self.dwell and (not self.theorem1 or tracker.theorem1_holds(k)):
            return next_departure(self.tour, tracker.target, tracker.cycle)
        return None

    def stay(self, k: int, ledger, tracker) -> Stay:
        """Both conditions only become true as steps pass: stay until the later of the two holds."""
        steps = tracker.steps_until_dwell(k, self.dwell)
        if self.theorem1:
            steps = max(steps, tracker.steps_until_theorem1(k))
        return Stay(steps)


class Continuations:
    """Deciders (``decide(k, ledger, tracker) -> Departure | None`` and ``stay``, as a schedule's) for the
    look-ahead's policies on the cyclic order ``tour`` (1-based holes), in ``mode`` ("theorem1" keeps
    Theorem 1 on every dwell)."""

    def __init__(self, problem, grid, mode: str, tour):
        self.problem, self.grid, self.mode, self.tour = problem, grid, mode, tuple(tour)

    def rule(self, beta: float | None = None, tour=None) -> GreedySchedule:
        """Algorithm 1's rule on ``tour`` (default: this order) — in both modes: in free mode it is one
        allowed policy of many."""
        g = self.problem.greedy
        return GreedySchedule(self.grid, self.problem.weights, g.beta if beta is None else beta, g.gamma,
                              g.max_dwell, tour=self.tour if tour is None else tour)

    def leave_at(self, dwell: float) -> LeaveAt:
        """Leave once the team-mean dwell reaches ``dwell`` (steps) and, in theorem1 mode, Theorem 1
        holds; for the next hole of the order."""
        return LeaveAt(self.tour, dwell, self.mode == "theorem1")

    def decider(self, policy: Policy):
        """A fresh decider of ``policy`` (its own visit count and rule state)."""
        if isinstance(policy, RulePolicy):
            return self.rule(policy.beta)
        return _DwellDecider(self, policy.dwells)


class _DwellDecider:
    """State of a running ``DwellPolicy``: which visit it is on."""

    def __init__(self, continuations: Continuations, dwells: tuple):
        self.continuations, self.dwells = continuations, dwells
        self.rule = continuations.rule()
        self._visit, self._index, self._decider = None, -1, None

    def _current(self, tracker):
        if tracker.start != self._visit:   # a new visit: its dwell, or the rule once they run out
            self._visit, self._index = tracker.start, self._index + 1
            self._decider = (self.continuations.leave_at(self.dwells[self._index])
                             if self._index < len(self.dwells) else self.rule)
        return self._decider

    def decide(self, k: int, ledger, tracker):
        return self._current(tracker).decide(k, ledger, tracker)

    def stay(self, k: int, ledger, tracker) -> Stay:
        return self._current(tracker).stay(k, ledger, tracker)


def run_to_horizon(mission, first, rest, horizon: int, stop_above: float | None = None) -> tuple[float, int]:
    """Advance ``mission`` (a clone) to step ``horizon``: its current visit by the decider ``first``,
    the visits after it by ``rest``. Returns (Σ_{k=0..K} V_k, steps simulated). With ``stop_above`` the
    simulation stops once its Σ V_k so far plus the least the rest can add (``least_to_come``) exceeds
    it: it cannot end at or below ``stop_above``, and +inf is returned as its value."""
    start, k0 = mission.tracker.start, mission.k
    while mission.k < horizon:
        mission.check_interrupt()
        mission.advance_decided(first if mission.tracker.start == start else rest, horizon)
        if stop_above is not None and mission.k < horizon and mission.V_sum + least_to_come(
                mission.V, mission.ledger.M, mission.ledger.n_agents, horizon - mission.k) > stop_above:
            return math.inf, mission.k - k0
    return mission.V_sum, mission.k - k0


def least_to_come(V: float, M: float, n_agents: int, steps: int) -> float:
    """A lower bound on Σ_{j=1..steps} V_{k+j} from V = V_k with M deposits made (each step at most
    ``n_agents`` more). A deposit has unit mass, so it changes ∫|S − Mρ*| by at most 2:
    M_{k+j}·V_{k+j} ≥ M·V − 2(M_{k+j} − M), hence V_{k+j} ≥ (M·V + 2M)/(M + N·j) − 2 (smallest when all N
    deposit), summed over the j where it is positive with harmonic numbers (digamma). Shaved by a relative
    1e-9 and 1e-9 absolute so the ledger's rounding cannot make a true Σ fall under it."""
    from scipy.special import digamma

    A, N = float(M) * float(V), float(n_agents)
    J = min(int(steps), int(math.floor(A / (2.0 * N))))
    if J <= 0 or M <= 0:
        return 0.0
    c = M / N
    total = -2.0 * J + (A + 2.0 * M) / N * float(digamma(c + J + 1.0) - digamma(c + 1.0))
    return max(0.0, total * (1.0 - 1e-9) - 1e-9)


def candidate_dwells(bound: float, planned: float, mode: str, offsets: tuple, fractions: tuple) -> list[float]:
    """The team-mean dwells (steps) the look-ahead tries for one visit, sorted: Theorem 1's least whole
    dwell ⌈bound⌉ + each offset, the plan's ⌈h′⌉ (if finite), and in free mode also ⌊f·⌈bound⌉⌋ for each
    fraction f — shorter than the bound allows. With an infinite bound (a = 1: no dwell meets Theorem 1)
    theorem1 mode has only the plan's, and free mode takes the offsets from 0."""
    least = math.ceil(bound) if math.isfinite(bound) else None
    dwells = {float(least + o) for o in offsets} if least is not None else set()
    if mode == "free":
        dwells |= ({float(math.floor(f * least)) for f in fractions} if least is not None
                   else {float(o) for o in offsets})
    if math.isfinite(planned):
        dwells.add(float(math.ceil(planned)))
    return sorted(dwells)


def plan_continuations(dwell, scales: tuple) -> list[tuple]:
    """The open-loop continuations the look-ahead tries from a plan's team-mean dwells h′ (steps): the
    plan's own ⌈h′⌉, then ⌈s·h′⌉ for each scale s (the same order and visit count, a shorter or longer
    cycle)."""
    return [tuple(float(math.ceil(s * h)) for h in dwell) for s in (1.0,) + tuple(scales)]


# ---------------------------------------------------------------------------------------------
# the look-ahead of one run
# ---------------------------------------------------------------------------------------------
class Simulations:
    """A look-ahead's candidate simulations over one run, counted (``runs``, ``steps``), on ``workers``
    forked processes decided at the first call (``requested``: None, one per core; see
    ``parallel.fork_workers``). Shared by the whole team's look-ahead and the split's."""

    def __init__(self, requested: int | None):
        self.requested = requested
        self.workers: int | None = None
        self.runs = self.steps = 0

    def evaluate(self, tasks: list, interrupt) -> list[float]:
        """Run the simulations ``tasks`` (each → (Σ V_k, steps)) on the forked workers where that is safe,
        else serially — the same numbers either way — and count them; a Ctrl-C noted on ``interrupt``
        ends them. (Threads do not pay: the Python part of a step holds the GIL.)"""
        if self.workers is None:
            self.workers = fork_workers(self.requested)
        results = run_tasks(tasks, self.workers, interrupt)
        self.runs += len(results)
        self.steps += sum(steps for _, steps in results)
        return [value for value, _ in results]

    def stats(self, prefix: str) -> dict:
        """``{prefix}_runs``, ``_workers`` (0 before any simulation) and ``_steps``."""
        return {f"{prefix}_runs": self.runs, f"{prefix}_workers": self.workers or 0, f"{prefix}_steps": self.steps}


class LookAhead:
    """The look-ahead's choices over one run. At step 0 (``choose_order``) Algorithm 1's rule is
    simulated on every candidate order; at each arrival (``choose``) every candidate departure. Because
    the last choice's continuation is always a candidate, the predicted Σ V_k never rises from one
    decision to the next and the run ends exactly on the last prediction; Algorithm 1 itself is a
    candidate at step 0, so a planned run is never worse than greedy on the same ledger."""

    def __init__(self, settings: LookAheadSettings, mode: str, horizon: int):
        self.settings, self.mode, self.horizon = settings, mode, int(horizon)
        self.mission = None              # the run's Mission, once ``attach`` found it can be cloned
        self.simulations = Simulations(settings.rollout_workers)
        self.incumbent: Policy = RulePolicy()   # the continuation the last choice was simulated with
        self._visit = -1                 # tracker.start of the visit the last choice is for
        self._choice = None              # the chosen decider of that visit (``decide`` and ``stay``)
        self.orders = 0
        self.seconds = 0.0
        self.verify_error = 0.0          # largest |re-simulated incumbent − its prediction|
        self.predicted: list[float] = []
        self.choices: list = []

    @property
    def active(self) -> bool:
        return self.mission is not None

    def attach(self, mission, n_holes: int) -> bool:
        """Use ``mission`` if the look-ahead is on, its motion keeps no state and there is a choice."""
        stateless = not mission.mover.stateful
        self.mission = mission if self.settings.rollout and stateless and n_holes > 1 else None
        return self.active

    def _evaluate(self, tasks: list) -> list[float]:
        return self.simulations.evaluate(tasks, self.mission.interrupt)

    def _simulate_order(self, continuations: Continuations, tour: tuple) -> tuple[float, int]:
        """Σ V_k of Algorithm 1's rule on ``tour`` from step 0 (a clone of the run, re-begun)."""
        m = self.mission.clone()
        m.first_visit(tour[0])
        rule = continuations.rule(tour=tour)
        return run_to_horizon(m, rule, rule, self.horizon)

    def choose_order(self, continuations: Continuations, tours: list) -> tuple:
        """The best of the candidate ``tours`` (unique; the first wins ties) by Algorithm 1's rule."""
        t0 = time.perf_counter()
        values = self._evaluate([functools.partial(self._simulate_order, continuations, t) for t in tours])
        scores = dict(zip(tours, values))
        best = min(tours, key=scores.__getitem__)
        self.orders = len(scores)
        self.predicted.append(scores[best])
        self.choices.append("order " + "-".join(map(str, best)))
        self.seconds += time.perf_counter() - t0
        return best

    def _simulate(self, continuations: Continuations, candidate: Candidate,
                  stop_above: float | None = None) -> tuple[float, int]:
        """Σ_{k=0..K} V_k of a clone of the run continued by ``candidate`` (+inf once it cannot end at or
        below ``stop_above``, see ``run_to_horizon``)."""
        rest = continuations.decider(candidate.then)
        first = rest if candidate.first is None else continuations.leave_at(candidate.first)
        return run_to_horizon(self.mission.clone(), first, rest, self.horizon, stop_above)

    def choose(self, continuations: Continuations, bound: float, planned_dwell: float, plan_dwells) -> None:
        """Simulate every candidate departure of the visit the team has just completed arriving at —
        the incumbent, the rule, Theorem 1's least dwell ``bound`` (steps) + each offset then the rule,
        the plan's dwells ``plan_dwells`` open loop as solved and rescaled — and keep the best."""
        t0 = time.perf_counter()
        s = self.settings
        dwells = candidate_dwells(bound, planned_dwell, self.mode, s.rollout_offsets, s.rollout_free_fractions)
        rule = RulePolicy()
        candidates = [Candidate(None, self.incumbent), Candidate(None, rule)] + [Candidate(d, rule) for d in dwells]
        candidates += [Candidate(None, RulePolicy(float(b))) for b in s.rollout_betas]
        if s.rollout_plan and plan_dwells is not None and len(plan_dwells):
            candidates += [Candidate(None, DwellPolicy(d)) for d in plan_continuations(plan_dwells, s.rollout_plan_scales)]
        candidates = list(dict.fromkeys(candidates))   # unique, in order: the incumbent wins ties
        # The incumbent continues the run the last prediction simulated, so its value is that
        # prediction: simulated again only with ``rollout_verify`` (which records the difference).
        known = self.predicted[-1]
        skip = 0 if s.rollout_verify else 1
        # a candidate that cannot end at or below the incumbent's known value cannot be chosen (the
        # incumbent wins ties): its simulation stops there (its value +inf), the choice the same
        stop = None if s.rollout_verify else known
        values = [known] * skip + self._evaluate([functools.partial(self._simulate, continuations, c, stop)
                                                  for c in candidates[skip:]])
        if not skip:
            self.verify_error = max(self.verify_error, abs(values[0] - known))
        best_value, best = math.inf, None
        for cand, value in zip(candidates, values):
            if value < best_value:
                best_value, best = value, cand
        self._choice = (continuations.decider(best.then) if best.first is None
                        else continuations.leave_at(best.first))   # fresh, as simulated
        self.incumbent = best.after_visit()
        self.predicted.append(best_value)
        self.choices.append(best.label)
        self.seconds += time.perf_counter() - t0

    def choose_after_return(self, continuations: Continuations, on: Departure) -> bool:
        """Sorties: the team turns for home now. Simulate the next sortie begun at the hole just left and
        at ``on`` (the tour's next hole), each continued by the incumbent (the returns after it resume
        their hole, as in every simulation); True when resuming is lower (ties: on)."""
        t0 = time.perf_counter()
        values = self._evaluate([functools.partial(self._simulate_return, continuations, leave)
                                 for leave in (on, None)])
        resume = values[1] < values[0]
        self.predicted.append(min(values))
        self.choices.append("sortie: resume" if resume else "sortie: on")
        self.seconds += time.perf_counter() - t0
        return resume

    def _simulate_return(self, continuations: Continuations, leave: Departure | None) -> tuple[float, int]:
        """Σ_{k=0..K} V_k of a clone of the run whose team, turning for home now, takes off for ``leave``
        (None: the hole it leaves), continued by the incumbent."""
        mission = self.mission.clone()
        mission.sorties.schedule = _ReturnTo(leave)
        return run_to_horizon(mission, _Returning(), continuations.decider(self.incumbent), self.horizon)

    def departure(self, k: int, ledger, tracker, continuations: Continuations, planned_dwell: float,
                  plan_dwells) -> Departure | None:
        """At step k of a visit the team has completed arriving at: the chosen decider's answer, choosing
        by simulation first when the visit is new (``planned_dwell``, ``plan_dwells``: the plan's h′ for
        it and for the rest, steps)."""
        if tracker.start != self._visit:
            self._visit = tracker.start
            self.choose(continuations, tracker.bound(k), planned_dwell, plan_dwells)
        return self._choice.decide(k, ledger, tracker)

    def stay(self, k: int, ledger, tracker) -> Stay:
        """How long ``departure`` is sure to stay from step k: nothing promised at a new visit (it
        chooses first), else the chosen decider's promise."""
        if tracker.start != self._visit:
            return Stay(0)
        return self._choice.stay(k, ledger, tracker)

    def stats(self) -> dict:
        return {
            "plan_rollout": self.active,
            "plan_rollout_decisions": len(self.predicted),
            "plan_rollout_orders": self.orders,
            **self.simulations.stats("plan_rollout"),
            "plan_rollout_seconds": self.seconds,
            "plan_rollout_predicted": self.predicted,
            "plan_rollout_verify_error": self.verify_error if self.settings.rollout_verify else None,
            "plan_rollout_choices": self.choices,
        }


class _Returning:
    """The decider of the visit a return ends: it never leaves (the return does)."""

    def decide(self, k: int, ledger, tracker) -> None:
        return None

    def stay(self, k: int, ledger, tracker) -> Stay:
        return Stay(0)


class _ReturnTo:
    """A clone's sortie hook: the first return takes off for ``leave`` (None: the hole left), later ones
    resume their hole."""

    def __init__(self, leave: Departure | None):
        self.leave = leave

    def sortie_return(self, k: int, ledger, tracker) -> Departure | None:
        leave, self.leave = self.leave, None
        return leave
