"""The planner: the problem and a measured ledger → the plan's inputs → a solved plan. ``Planner`` keeps
the calibration and one ``PlanSolver`` for a whole run (the up-front plan, the plan for another order,
every re-plan); ``solve_plan`` is the up-front plan ``ergoplan plan`` writes, as a ``PlanResult`` — an
infeasible horizon is its status, not an error. Nothing here prints.

A mixed team (unlike speeds) moving as a whole team: its visit's transit lasts until its slowest member
arrives (the dwell counts from the team's arrival), so the model's transit times are at the team's
slowest v_max (``Agents.team_v_max``). Theorem 1 then reads h′ > a/(1−a)·h with h at that speed, never
below the team mean of the agents' own transit steps the tracker measures: the bound the plan keeps is
the measured one or stricter. A mixed team's fill-efficiency prior is the mean over its agents' kernels."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ...errors import FlagError
from ..base import team_holes
from ..tours import candidate_tours, tour_length
from .calibration import Calibration, region_areas, region_targets, team_fill_efficiency_prior, team_kernel_area
from .model import (Decoded, PlanInputs, decode, free_transit_deposits, free_transit_matrix, make_slots, model_shape_V,
                    transit_deposits, transit_matrix)
from .settings import PlanSettings
from .solver import Outcome, PlanSolver, map_dwell, search_visits

MODES = ("theorem1", "free")


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise FlagError("--mode", f"found {mode!r}, expected one of {', '.join(MODES)}")


@dataclass
class PlanResult:
    """The solved plan (or the reason there is none), as written to schedule.json."""

    problem: str
    mode: str
    steps: int
    agents: int
    status: str                        # "solved" | "infeasible"
    message: str
    order: tuple[int, ...]
    visits: list[dict]
    predicted_V_integral: float | None  # the region model's Σ V_k plus its shape term (``Planner.shape_V_sum``)
    solver: dict
    calibration: dict = field(default_factory=dict)
    decoded: Decoded | None = None
    inputs: PlanInputs | None = None
    clock: str = "mission"             # "airborne" with sorties: the visits' steps count team deposits
    model_V_integral: float | None = None   # the region model's part of the prediction
    shape_V_integral: float | None = None   # the shape term's part

    @property
    def feasible(self) -> bool:
        return self.status == "solved"

    def to_json(self) -> dict:
        return {
            "problem": self.problem, "mode": self.mode, "steps": self.steps, "agents": self.agents,
            "status": self.status, "message": self.message, "order": list(self.order),
            "predicted_V_integral": self.predicted_V_integral, "model_V_integral": self.model_V_integral,
            "shape_V_integral": self.shape_V_integral, "visits": self.visits,
            "solver": self.solver, "calibration": self.calibration, "clock": self.clock,
            "model": "region-mass (Omega_1 and each hole); V_integral predicted as the sum over k of the "
                     "region lower bound on V_k (model_V_integral) and of the shape error of deposits landing in "
                     "their regions as at random (shape_V_integral)" + (
                         "; with sorties on the team's airborne clock: a step is a team deposit, the ground "
                         "is not counted and the sorties' ways out and home are counted in Omega_1 up front"
                         if self.clock == "airborne" else ""),
        }


def _visits_json(dec: Decoded, tour: tuple[int, ...], first_cycle: int = 0) -> list[dict]:
    out = []
    cycle = first_cycle
    starts = np.concatenate([[dec.arrive[0] - dec.transit[0]], dec.depart[:-1]])
    for n, hole in enumerate(dec.holes):
        if n > 0 and hole == tour[0]:
            cycle += 1
        bound = float(dec.bound[n])
        out.append({
            "hole": int(hole), "cycle": cycle, "start": int(round(starts[n])),
            "arrive": float(round(dec.arrive[n], 3)), "depart": int(dec.depart[n]),
            "transit_steps": float(round(dec.transit[n], 3)), "dwell_steps": float(round(dec.dwell[n], 3)),
            "a": float(round(dec.a[n], 6)),
            "theorem1_bound": None if not math.isfinite(bound) else float(round(bound, 3)),
            "theorem1_ok": bool(dec.theorem1_ok[n]),
        })
    return out


class Planner:
    """Builds plan inputs from a problem and a measured ledger, and solves them with one PlanSolver."""

    def __init__(self, problem, grid, n_agents: int, steps: int, mode: str = "theorem1",
                 settings: PlanSettings | None = None):
        _check_mode(mode)
        self.problem, self.grid, self.n_agents, self.steps, self.mode = problem, grid, int(n_agents), int(steps), mode
        self.settings = settings or PlanSettings()
        self.targets = region_targets(grid)
        self.areas = region_areas(grid)                              # for the shape term (``shape_V_sum``)
        self.kernel_area = team_kernel_area(problem.agents, self.n_agents)
        # the whole team's transit: at its slowest member's v_max (the one v_max of a uniform team)
        v_max = problem.agents.team_v_max(n_agents) if problem.agents.mixed_speed(n_agents) else problem.agents.v_max
        self.v_max = v_max
        self.zones = getattr(grid, "zones", None)
        if self.zones is None:
            geometry = transit_matrix(grid.means, grid.hole_inv_cov, grid.radius, v_max)
        else:   # round the no-go zones, along the free path the mission walks
            geometry = free_transit_matrix(grid, v_max)
        self._free_first: dict = {}
        self.holes = tuple(range(1, grid.n_holes + 1))   # the holes the team can reach (set by ``initial``)
        self.calibration = Calibration(team_fill_efficiency_prior(grid, problem.agents, self.n_agents),
                                       self.settings.eta_prior_weight, geometry)
        self.solver: PlanSolver | None = None
        self.solve_seconds = 0.0
        self.sorties = None   # with agents.endurance: the SortieState whose forecast sets the model's clock

    def use_sorties(self, state) -> None:
        """The run's sortie state (``sim.sorties.SortieState``): every plan from then on is on its forecast."""
        self.sorties = state

    def _clock(self, k0: int, Z0: np.ndarray, after_return: bool = False) -> tuple[int, np.ndarray, int, float]:
        """(k0, Z0, horizon, first_dwell_max) of the model at the measured step ``k0``. Without sorties the
        mission's own (and no most dwell).

        With sorties the model runs on the team's airborne clock: on the ground the team deposits nothing
        and ρ_k holds, so the model's step is a team deposit (Σ_r Z_r = M/N = its k+1), and the horizon is
        the forecast airborne steps (``SortieState.forecast``: the current sortie, then one after each
        turnaround while a useful one fits). The forecast ways out to the holes and home deposit outside
        them: they are counted in Ω_1 at once (Z_Ω1 and k0 both raised by their steps), so the visits the
        plan places share only the time in the air that is left for the holes. The first visit ends by the
        current sortie's way home: its dwell is at most what the sortie leaves after its transit.
        ``after_return``: the team turns for home at k0 and the plan begins with the next sortie — its way
        out is the first visit's transit (not a leg of the forecast), and the first visit has that sortie."""
        if self.sorties is None:
            if getattr(self.problem, "sorties", None) is not None:   # never the mission's clock by mistake
                raise ValueError("Planner: a problem with agents.endurance needs its sortie state (use_sorties)")
            return int(k0), Z0, self.steps, math.inf
        air, over = self.sorties.forecast(int(k0))
        leg = float(np.mean(self.sorties.plan.leg))
        if after_return:   # the next sortie's way out is the first transit (none when no sortie fits)
            over = np.maximum(over - leg, 0.0)
        O = int(round(float(np.mean(over))))
        U = int(round(float(np.mean(air)))) - O
        Z = np.array(Z0, dtype=float)
        Z[0] += O
        k = int(round(float(Z.sum()))) - 1
        # the members of a team land a few steps apart, so M/N may be fractional: Ω_1 takes the fraction
        # (less than a team step) that keeps the balance Σ_r Z_r = k + 1 exact
        Z[0] = max(Z[0] + (k + 1) - float(Z.sum()), 0.0)
        if after_return:   # the next sortie, less its way home
            return k, Z, k + max(U, 0), float(self.sorties.budgets()[0].min() - 1 - leg)
        return k, Z, k + max(U, 0), float(np.mean(self.sorties.left_in_sortie(int(k0))))

    def inputs(self, k0: int, Z0: np.ndarray, tour: tuple[int, ...], transit_first: float, leaving: int,
               first_dwell_min: float = 1.0, after_return: bool = False) -> PlanInputs:
        c = self.calibration
        k0, Z0, horizon, most = self._clock(k0, Z0, after_return)
        if math.isfinite(most):   # the sortie's time left, less the first transit; not below the least dwell
            most = max(most - float(transit_first), float(first_dwell_min))
        return PlanInputs(targets=self.targets, Z0=Z0, k0=int(k0), horizon=horizon, tour=tuple(tour),
                          transit_first=float(transit_first), transit=c.transit, leaving=int(leaving),
                          eta=c.eta, zeta=c.zeta, theorem1=self.mode == "theorem1",
                          margin=self.settings.margin, first_dwell_min=first_dwell_min, first_dwell_max=most,
                          overfill_share=self.settings.overfill_share,
                          overfill_weight=self.settings.overfill_weight)

    def _first_transit(self, positions: np.ndarray, hole: int) -> float:
        """Team-mean transit steps from ``positions`` (N, 2) to ``hole`` (along the free path round
        no-go zones, cached per positions and hole)."""
        g = self.grid
        if self.zones is not None:
            key = (np.asarray(positions, dtype=float).tobytes(), int(hole))
            if key not in self._free_first:
                self._free_first[key] = free_transit_deposits(g, positions, hole, self.v_max)
            return self._free_first[key]
        return transit_deposits(positions, g.means[hole - 1], g.hole_inv_cov[hole - 1], g.radius, self.v_max)

    def _solver_for(self, inputs: PlanInputs) -> PlanSolver:
        if self.solver is None:
            self.solver = PlanSolver(inputs.n_holes, self.settings)
        return self.solver

    def shape_V_sum(self, out: Outcome | None) -> float | None:
        """Σ_{k=k0..K} of the shape term (``model.model_shape_V``) along the plan ``out`` (None without one or
        its inputs): what the region bound misses of V where the deposits land in their regions as at random."""
        if out is None or out.decoded is None or out.inputs is None:
            return None
        d = out.decoded
        return float(model_shape_V(out.inputs, d.holes, d.transit, d.depart, self.areas, self.kernel_area,
                                   self.n_agents).sum())

    def initial(self, ledger, positions: np.ndarray) -> tuple[tuple[int, ...], Outcome, dict]:
        """Order search and the full plan from the measured state at step ``ledger.k`` (the starts).

        1. the shortest cycle (Held–Karp, exact for m ≤ 8; nearest neighbour + 2-opt beyond) from the
           starting hole with the shortest first transit: its best number of visits;
        2. every candidate order (both directions of the shortest cycle from every starting hole; every
           cyclic order for m ≤ 4 whose cycle is within 5 % of the shortest) scored by its solved plan
           at that number of visits;
        3. the winner re-searched over the number of visits with the full sequential QP.

        Orders tour only the holes every agent at ``positions`` can reach (``base.team_holes``)."""
        t0 = time.perf_counter()
        Z0 = ledger.region_team_steps()
        T = self.calibration.transit
        self.holes = team_holes(self.grid, positions, self.problem.source)
        first_transit = {i: self._first_transit(positions, i) for i in self.holes}
        candidates = candidate_tours(T, holes=self.holes)
        shortest = min(tour_length(t, T) for t in candidates)
        tours = [t for t in candidates if tour_length(t, T) <= 1.05 * shortest + 1e-9]
        base = min(tours, key=lambda t: (tour_length(t, T) + first_transit[t[0]], t))
        make = lambda tour: self.inputs(ledger.k, Z0, tour, first_transit[tour[0]], 0)
        solver = self._solver_for(make(base))
        it_search = self.settings.search_iterations
        first = search_visits(solver, make(base), iterations=it_search)
        scored = {base: first}
        for tour in tours:
            if tour not in scored:
                scored[tour] = solver.solve(make(tour), first.n_visits, map_dwell(first.D, base, tour), 1)
        tour = min(scored, key=lambda t: (scored[t].score, t != base, t))   # ties (e.g. none feasible): base
        won = scored[tour]
        if tour != base:   # the visit count may move with the order
            won = search_visits(solver, make(tour), won.n_visits, iterations=it_search, D0=won.D, step=1,
                                tried={won.n_visits: won})
        best = solver.solve(make(tour), won.n_visits, won.D, self.settings.sqp_iterations, final=True)
        if best.score > won.score:
            best = won
        seconds = time.perf_counter() - t0
        self.solve_seconds += seconds
        info = {"orders_scored": len(scored), "seconds": seconds, "inputs": make(tour),
                "first_transit": first_transit}
        return tour, best, info

    def plan_for(self, ledger, positions: np.ndarray, tour: tuple[int, ...]) -> Outcome:
        """The full plan from the starts (step ``ledger.k``) for a given order."""
        t0 = time.perf_counter()
        inp = self.inputs(ledger.k, ledger.region_team_steps(), tour,
                          self._first_transit(positions, tour[0]), 0)
        solver = self._solver_for(inp)
        won = search_visits(solver, inp, iterations=self.settings.search_iterations)
        best = solver.solve(inp, won.n_visits, won.D, self.settings.sqp_iterations, final=True)
        self.solve_seconds += time.perf_counter() - t0
        return best if best.score <= won.score else won

    def replan(self, k0: int, ledger, tour: tuple[int, ...], leaving: int, previous: Outcome | None,
               after_return: bool = False) -> Outcome:
        """The rest of the plan from the measured state at ``k0``, the team leaving ``leaving`` for
        ``tour[0]``; warm-started from the previous plan shifted by one visit. ``after_return`` (sorties):
        the team turns for home at k0, and the first visit's transit is the way out from the landing
        points to ``tour[0]`` after the ground (``_clock``)."""
        t0 = time.perf_counter()
        Z0 = ledger.region_team_steps()
        if after_return:
            R0 = self._first_transit(self.sorties.plan.land, tour[0])
            leaving = 0
        else:
            R0 = float(self.calibration.transit[leaving - 1, tour[0] - 1]) if leaving else 0.0
        inp = self.inputs(k0, Z0, tour, R0, leaving, after_return=after_return)
        solver = self._solver_for(inp)
        guess = D0 = None
        if previous is not None:
            guess = max(previous.n_visits - 1, 1)
            D0 = previous.D[1:] if len(previous.D) > 1 else previous.D
        out = search_visits(solver, inp, guess, iterations=self.settings.search_iterations, D0=D0, step=1)
        if not math.isfinite(out.score):
            out = horizon_visit(inp)
        self.solve_seconds += time.perf_counter() - t0
        return out


def horizon_visit(inputs: PlanInputs) -> Outcome:
    """The re-plan when no plan with a departure fits the steps left: the team goes to ``tour[0]`` and the
    horizon ends the visit (status "horizon"). A plan of one visit is judged as a visit that ends in a
    departure — least dwell, Theorem 1 — and ``search_visits`` found none (its fewest visits is one): near
    the horizon, a transit and the dwell Theorem 1 asks of it no longer fit, or Theorem 1 cannot hold
    (a ≥ 1). Its visit never departs, so neither binds it; the decoded dwell may be short (or, if the
    transit outlasts the horizon, the team ends in transit: dwell 0)."""
    slots = make_slots(inputs, 1)
    dec = decode(inputs, slots, np.array([max(float(inputs.remaining) - float(slots.transit[0]), 0.0)]))
    dec = replace(dec, dwell=np.maximum(dec.dwell, 0.0), feasible=True)
    return Outcome(dec, np.array([float(dec.dwell[0])]), "horizon", 0, 1, inputs)


def solve_plan(problem, steps: int | None = None, agents: int | None = None, mode: str = "theorem1",
               settings: PlanSettings | None = None, sortie_state=None) -> PlanResult:
    """The up-front plan for ``problem`` over K = ``steps`` with the first N = ``agents`` starts.
    ``sortie_state(grid, n_agents, steps)``: with ``agents.endurance``, the sortie state of a mission's step 0
    (``sim.sorties.make_state``, handed in by the caller: the simulator is a layer above the schedules)."""
    from ...density import DensityLedger, Grid
    from ...resources import check_resources, resolve_agents, resolve_steps

    K = resolve_steps(problem, steps)
    N = resolve_agents(problem, agents)
    _check_mode(mode)
    check_resources(problem, 1, N)
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, N)
    starts = problem.starts(N)
    ledger.deposit(starts)
    planner = Planner(problem, grid, N, K, mode, settings)
    if getattr(problem, "sorties", None) is not None:
        if sortie_state is None:
            raise ValueError("solve_plan: a problem with agents.endurance needs sortie_state")
        planner.use_sorties(sortie_state(grid, N, K))
    t0 = time.perf_counter()
    tour, best, info = planner.initial(ledger, starts)
    seconds = time.perf_counter() - t0
    s = planner.solver
    solver = {"name": "osqp", "status": best.status, "solve_seconds": seconds, "osqp_seconds": s.osqp_seconds,
              "qp_solves": s.qp_solves, "setups": s.setups, "orders_scored": info["orders_scored"],
              "n_visits": best.n_visits}
    common = dict(problem=problem.name, mode=mode, steps=K, agents=N, order=tour, solver=solver,
                  calibration=planner.calibration.to_json(), inputs=info["inputs"],
                  clock="mission" if planner.sorties is None else "airborne")
    if best.decoded is None or not best.decoded.feasible:
        nearest = min(info["first_transit"].values())
        need = "reach the nearest hole and dwell there" if mode == "free" else \
            "reach the nearest hole and dwell as Theorem 1 requires"
        msg = (f"infeasible: {K} steps are too few to {need} (its transit is ≈ {nearest:.1f} steps)"
               + (", raise the horizon" if mode == "free" else ", raise the horizon or use --mode free"))
        return PlanResult(status="infeasible", message=msg, visits=[], predicted_V_integral=None, **common)
    dec = best.decoded
    shape = planner.shape_V_sum(best)
    return PlanResult(status="solved", message=f"{len(dec.holes)} visits", visits=_visits_json(dec, tour),
                      predicted_V_integral=float(dec.V_model) + shape, decoded=dec,
                      model_V_integral=float(dec.V_model), shape_V_integral=shape, **common)
