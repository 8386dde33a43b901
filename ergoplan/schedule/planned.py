"""Planned schedules: the cyclic hole order and every visit's dwell time solved up front as a small
optimisation (OSQP), under Theorem 1 (eq. 9) for every visit (``mode="theorem1"``) or without it
(``mode="free"``), then followed on the real ledger as a receding-horizon schedule.

The model, its assembly and its decoding are the pure functions of ``plan_model``; this module drives
OSQP (set up once per pattern, then ``update`` + warm start across the sequential-QP iterations, the
visit-count search, the order search and every re-plan) and executes the plan:

- ``solve_plan`` — the up-front plan (order search, then the number of visits, then the dwell times);
- ``PlannedSchedule`` — the schedule interface (``first_hole``, ``decide``, ``stats``). At every departure
  it calibrates the model on the measured ledger (per-hole fill efficiency η_i, the spill ζ of the first
  transit steps, the measured transit times) and re-solves the rest of the plan from the measured
  state. A visit ends when the team-mean dwell reaches the planned one and (``theorem1``) Theorem 1 holds
  with the *measured* a — so every visit the tracker records meets the bound. With a motion that keeps
  no state (the paper's laws) the executor also looks ahead by exact simulation: at step 0 it simulates
  Algorithm 1's rule on every candidate order and keeps the best, and at each arrival it simulates the
  candidate departures (the planned h′, Theorem 1's least dwell + offsets, the rule's own) to the
  horizon on clones of the run and takes the lowest Σ V_k (see ``PlanSettings``);
- ``plan_command`` — ``ergoplan plan``: writes schedule.json, or exits 2 with one line when infeasible.
"""
from __future__ import annotations

import functools
import itertools
import math
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import FlagError, SolverError
from ..parallel import fork_workers, run_tasks
from . import plan_model as pm
from .base import Departure, first_hole_eq15, nearest_neighbour_tour
from .greedy import GreedySchedule

MODES = ("theorem1", "free")
RULES = ("dwell", "mass", "error")


@dataclass(frozen=True)
class PlanSettings:
    """Solver and execution settings of the planned schedule (``schedule_options`` of ``simulate``).

    Solver: ``quad`` dwell sub-intervals per visit in the QP's quadrature; ``eps`` OSQP's eps_abs =
    eps_rel for final solves, ``search_eps`` while searching orders and visit counts; ``prox`` the
    proximal weight of the sequential QP (per step², objective in steps × mass); ``sqp_iterations`` /
    ``search_iterations`` the most sequential-QP iterations for the final plan / per search candidate;
    ``stall`` stop once an iteration gains less than this fraction of the objective; ``margin`` Theorem
    1 is planned as h′ ≥ bound + margin (steps); ``max_visits`` the most visits a plan may hold.

    Model: ``eta_prior_weight`` steps of pseudo-observation behind the geometric prior of the fill
    efficiency η_i. ``shape`` (off): the two-branch in-hole error model with slope and floor fitted on
    each dwell (``shape_memory`` the weight of the previous fit, ``shape_slope`` off keeps slope 1).
    ``overfill_weight`` c (0 = off) and ``overfill_share`` δ: price a departure above (1+δ)·share at
    c·ln((K+1)/(k+1)) per unit of excess. Both are measured options, off by default: with the paper's
    in-hole law they lost (see the planner notes in the report); with a filling motion the overfill
    price wins.

    Execution: ``rule`` the in-run departure rule — ``"dwell"`` leave when the team-mean dwell reaches
    the planned h′; ``"mass"`` when the measured hole mass reaches the planned mass at departure;
    ``"error"`` at the planned h′ or once the hole's measured ∫|φ| has not improved for ``patience``
    steps — always only once Theorem 1 holds with the measured a (``mode="theorem1"``). ``replan``
    re-solve the rest of the plan at every departure. ``cap``: a visit longer than its planned dwell +
    cap steps is cut and flagged ``capped``.

    Look-ahead (``rollout``, on by default; only with a motion that keeps no state between steps, i.e.
    the paper's laws). At step 0 Algorithm 1's rule is simulated to the horizon on every candidate order
    and the best order kept. When the team has arrived in a hole, candidate departures are each
    simulated to the horizon on a clone of the run (the same ledger arithmetic and motion): the last
    choice's own continuation, Algorithm 1's rule, Theorem 1's least dwell + each of
    ``rollout_offsets`` steps followed by the rule (in free mode also each of
    ``rollout_free_fractions`` of that least dwell: shorter than the bound allows), and
    (``rollout_plan``) the current plan's dwells followed open loop, and also with every dwell scaled by
    each of ``rollout_plan_scales`` (a shorter or longer cycle than the model's: on the four benchmark
    problems (0.8, 1.25) moved theorem1 mode's Σ V_k by −6.6, −3.1, +0.3 and −2.3 %), and Algorithm 1's
    rule with each β of ``rollout_betas`` (none by default: on the paper scenario four extra β moved
    Σ V_k by −0.7 % for +27 % time); the visit ends as the lowest
    simulated Σ V_k says (the last choice's continuation is not simulated again: its value is the last
    prediction; ``rollout_verify`` simulates it anyway and records the difference). Because the last choice's
    continuation is always a candidate, the value never rises from one decision to the next and the
    run ends exactly on the last prediction; Algorithm 1 itself is a candidate at step 0, so a planned
    run is never worse than greedy on the same ledger. Cost: one simulation per candidate per visit,
    spread over ``rollout_workers`` forked processes (None: one per core; serial where forking is unsafe
    or the cores are already taken, see ``simulator.fork_workers``) — the same numbers either way.
    """

    quad: int = 1
    eps: float = 1e-5
    search_eps: float = 1e-4
    prox: float = 1e-3
    sqp_iterations: int = 12
    search_iterations: int = 2
    stall: float = 1e-3
    margin: float = 1.0
    max_visits: int = 64
    rule: str = "dwell"
    replan: bool = True
    eta_prior_weight: float = 20.0
    cap: int = 2000
    patience: int = 30
    shape: bool = False
    shape_memory: float = 0.5
    shape_slope: bool = True
    overfill_share: float = 0.05
    overfill_weight: float = 0.0
    rollout: bool = True
    rollout_plan: bool = True
    rollout_plan_scales: tuple = (0.8, 1.25)
    rollout_betas: tuple = ()
    rollout_verify: bool = False
    rollout_offsets: tuple = (0, 15, 30, 60, 100, 150, 220, 320, 450)
    rollout_free_fractions: tuple = (0.0, 0.5)
    rollout_workers: int | None = None

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"rule must be one of {', '.join(RULES)}, got {self.rule!r}")
        if self.quad < 1 or self.sqp_iterations < 1 or self.search_iterations < 1 or self.max_visits < 1:
            raise ValueError("quad, sqp_iterations, search_iterations and max_visits must be >= 1")


# ---------------------------------------------------------------------------------------------
# OSQP driver
# ---------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    """The best decoded schedule the sequential QP found for one order and one visit count."""

    decoded: pm.Decoded | None   # None when no iterate was feasible
    D: np.ndarray                # (size,) the last QP solution (steps), for warm starts
    status: str                  # OSQP's status of the last solve
    iterations: int              # sequential-QP iterations run
    n_visits: int
    inputs: pm.PlanInputs | None = None

    @property
    def score(self) -> float:
        return self.decoded.objective if self.decoded is not None and self.decoded.feasible else math.inf


class PlanSolver:
    """OSQP for the plan QP: one instance per pattern size (the number of visits V), set up the first
    time that size is solved, then only ``update`` (q, l, u, A's values) + warm start — across the
    sequential-QP iterations, the order search and every re-plan with the same number of visits."""

    def __init__(self, m: int, settings: PlanSettings | None = None):
        self.settings = settings or PlanSettings()
        self.m = int(m)
        self._cache: dict[int, list] = {}
        self.setups = 0
        self.qp_solves = 0
        self.osqp_seconds = 0.0

    def pattern(self, size: int) -> pm.Pattern:
        if size not in self._cache:
            self._cache[size] = [pm.make_pattern(size, self.m, self.settings.quad), None]
        return self._cache[size][0]

    def _solve_qp(self, size: int, qp: pm.QPData, x0: np.ndarray | None, eps: float):
        import osqp

        t0 = time.perf_counter()
        entry = self._cache[size]
        try:
            if entry[1] is None:
                entry[1] = osqp.OSQP()
                entry[1].setup(qp.P, qp.q, qp.A(entry[0]), qp.l, qp.u, verbose=False, eps_abs=eps,
                               eps_rel=eps, polishing=True, max_iter=20000, warm_starting=True)
                entry.append(eps)
                self.setups += 1
            else:
                entry[1].update(q=qp.q, l=qp.l, u=qp.u, Ax=qp.A_data, Px=qp.P.data)
                if entry[2] != eps:
                    entry[1].update_settings(eps_abs=eps, eps_rel=eps)
                    entry[2] = eps
            if x0 is not None:
                entry[1].warm_start(x=x0)
            res = entry[1].solve(raise_error=False)
        except (ValueError, TypeError, RuntimeError) as exc:
            raise SolverError(f"OSQP failed on the plan QP ({size} visits, {self.m} holes): {exc}; hint: "
                              f"check the problem's transit times and targets are finite, or lower "
                              f"PlanSettings.max_visits") from exc
        self.qp_solves += 1
        self.osqp_seconds += time.perf_counter() - t0
        return res

    def solve(self, inputs: pm.PlanInputs, n_visits: int, D0: np.ndarray | None = None,
              iterations: int | None = None, final: bool = False) -> Outcome:
        """Sequential QP for ``n_visits`` visits (a proximal trust-region method on the exact model).

        Each iteration freezes the quadrature weights (first-order in D) and linearises Theorem 1 at
        the current dwell times, solves the QP, and decodes the step (integer steps, Theorem 1
        re-checked). A step that lowers the exact model score of the decoded schedule is accepted and
        the proximal weight relaxed; otherwise the half step is tried, then the proximal weight is
        raised (a smaller trust region). Stops after ``iterations`` QPs or when a step gains less than
        ``stall`` of the score."""
        import osqp

        iterations = iterations or self.settings.sqp_iterations
        eps = self.settings.eps if final else self.settings.search_eps
        pattern = self.pattern(n_visits)
        slots = pm.make_slots(inputs, n_visits, n_visits)
        D = pm.initial_dwell(inputs, slots) if D0 is None else _fit(D0, slots)
        start = pm.decode(inputs, slots, D)
        best: pm.Decoded | None = start if start.feasible else None
        prox = self.settings.prox
        status = "unsolved"
        ok = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
              osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
        it = 0
        for it in range(1, iterations + 1):
            qp = pm.assemble(inputs, pattern, slots, D, prox=prox)
            x0 = pm.primal_guess(inputs, pattern, slots, D) if it == 1 else None
            res = self._solve_qp(n_visits, qp, x0, eps)
            status = res.info.status
            if res.info.status_val not in ok:
                break
            D_qp = np.maximum(res.x[:n_visits], 0.0)
            accepted = False
            for alpha in (1.0, 0.5):
                D_try = D + alpha * (D_qp - D)
                dec = pm.decode(inputs, slots, D_try)
                if dec.feasible and (best is None or dec.objective < best.objective):
                    gain = math.inf if best is None else best.objective - dec.objective
                    best, D, accepted = dec, D_try, True
                    break
            if accepted:
                prox = max(prox * 0.5, self.settings.prox * 0.25)
                if gain < self.settings.stall * best.objective:
                    break
            else:
                prox *= 4.0
                if best is None:        # nothing feasible yet: follow the QP anyway
                    D = D_qp
        return Outcome(best, D, status, it, n_visits, inputs)


def _fit(D0: np.ndarray, slots: pm.Slots) -> np.ndarray:
    """A warm-start dwell vector of the slots' size: D0 truncated or padded, zero on inactive slots."""
    D = np.zeros(slots.size)
    n = min(len(D0), slots.size)
    D[:n] = D0[:n]
    pad = slots.active & (D <= 0)
    if pad.any():
        D[pad] = max(float(np.mean(D0[D0 > 0])) if np.any(D0 > 0) else 1.0, 1.0)
    return np.where(slots.active, D, 0.0)


def visit_bounds(inputs: pm.PlanInputs, size: int) -> tuple[int, int]:
    """Fewest and most visits worth trying: 1, and as many as fit the remaining steps with a
    transit and a step of dwell each (at most ``size``); a single hole is visited once."""
    if inputs.n_holes == 1:
        return 1, 1
    off = inputs.transit[~np.eye(inputs.n_holes, dtype=bool)]
    shortest = max(float(off.min()) if off.size else 1.0, 1.0)
    most = int((inputs.remaining - inputs.transit_first) // (shortest + inputs.dwell_min)) + 1
    return 1, int(max(1, min(size, most)))


def visit_guess(inputs: pm.PlanInputs) -> int:
    """A first guess of the number of visits: m per doubling of the horizon beyond one tour of
    transits (Theorem 1 makes dwell times grow roughly geometrically)."""
    m = inputs.n_holes
    if m == 1:
        return 1
    cycle = pm.tour_length(inputs.tour, inputs.transit)
    return int(max(m, round(m * math.log2(max(inputs.remaining / max(cycle, 1.0), 2.0)))))


def search_visits(solver: PlanSolver, inputs: pm.PlanInputs, guess: int | None = None, *,
                  iterations: int | None = None, D0: np.ndarray | None = None, step: int | None = None,
                  tried: dict | None = None, final: bool = False) -> Outcome:
    """The best number of visits by pattern search on the integers: from ``guess``, compare the
    neighbours ``step`` away, move while it improves, halve the step (each count solved by the
    sequential QP, warm-started from the nearest count already solved)."""
    v_lo, v_hi = visit_bounds(inputs, solver.settings.max_visits)
    guess = visit_guess(inputs) if guess is None else guess
    guess = int(min(max(guess, v_lo), v_hi))
    step = max(1, guess // 4) if step is None else step
    tried = {} if tried is None else tried

    def run(V: int) -> Outcome:
        # cold starts (``initial_dwell``) rank the counts better than warm starts from another count;
        # ``D0`` (a previous plan shifted by one visit) seeds its own count only
        if V not in tried:
            start = D0 if D0 is not None and len(D0) == V else None
            tried[V] = solver.solve(inputs, V, start, iterations, final)
        return tried[V]

    best = run(guess)
    while step >= 1:
        moved = False
        for V in (best.n_visits - step, best.n_visits + step):
            if v_lo <= V <= v_hi:
                o = run(V)
                if o.score < best.score - 1e-9:
                    best, moved = o, True
                    break
        if not moved:
            step //= 2
    return best


def map_dwell(D: np.ndarray, tour_from: tuple[int, ...], tour_to: tuple[int, ...]) -> np.ndarray:
    """A warm start for another order: visit n of ``tour_to`` takes the dwell of the same hole in the
    same pass of ``tour_from`` (the nearest pass when it has fewer)."""
    m = len(tour_from)
    V = len(D)
    where = {(n // m, tour_from[n % m]): n for n in range(V)}
    out = np.zeros(V)
    for n in range(V):
        key = (n // m, tour_to[n % m])
        out[n] = D[where.get(key, min(V - 1, n))]
    return out


# ---------------------------------------------------------------------------------------------
# the problem → plan inputs (measured state, geometry, calibration)
# ---------------------------------------------------------------------------------------------
def region_targets(grid) -> tuple[np.ndarray, np.ndarray]:
    """(labels (cells,), t (m+1,)): disjoint region of each cell and ρ* mass of each region."""
    labels = grid.region_labels()
    t = np.bincount(labels, grid.rho_star.ravel() * grid.cell_area, grid.n_holes + 1)
    return labels, t


def region_masses(ledger, labels: np.ndarray) -> np.ndarray:
    """(m+1,) team-step masses Z_r = (k+1)·∫_r ρ_k of the measured ledger (O(grid))."""
    g = ledger.grid
    S = np.asarray(ledger.deposits).ravel()
    return np.bincount(labels, S * g.cell_area / ledger.n_agents, g.n_holes + 1)


def fill_efficiency_prior(grid, mass_cov) -> np.ndarray:
    """(m,) geometric prior of η_i: the share of a deposit N(x, Σ^R) that lands in X_i when x is drawn
    from ρ* on X_i (the best an in-hole law spreading mass like ρ* could do)."""
    from scipy.ndimage import gaussian_filter

    sig = np.sqrt(np.diag(np.asarray(mass_cov, dtype=float))) / grid.resolution
    rs = grid.rho_star.ravel()
    eta = np.zeros(grid.n_holes)
    for i in range(1, grid.n_holes + 1):
        ind = np.zeros(grid.n_cells)
        cells = grid.hole_cell_indices(i)
        ind[cells] = 1.0
        blurred = gaussian_filter(ind.reshape(grid.shape), sigma=sig, mode="constant").ravel()
        w = rs[cells]
        eta[i - 1] = float((blurred[cells] * w).sum() / max(w.sum(), 1e-300))
    return np.clip(eta, 0.05, 1.0)


@dataclass
class Calibration:
    """What the measured ledger says about the model: fill efficiency per hole (pooled ratio of hole
    mass gained to team dwell steps, behind a prior), ζ, and measured transit times per hole pair."""

    eta_prior: np.ndarray
    prior_weight: float
    transit_geometry: np.ndarray
    gained: np.ndarray = None      # (m,) Σ hole mass gained in dwell (team-step units)
    dwelt: np.ndarray = None       # (m,) Σ team-mean dwell steps
    left: float = 0.0              # Σ mass the transits left in the hole being left
    transited: float = 0.0         # Σ team-mean transit steps that left a hole
    transit_sum: np.ndarray = None
    transit_n: np.ndarray = None
    slope: np.ndarray = None       # (m,) over-target slope σ_i of the in-hole error (1 until measured)
    floor: np.ndarray = None       # (m,) error floor β_i at the target mass (0 until measured)
    memory: float = 0.5            # weight of the previous estimate when a visit is fitted

    def __post_init__(self):
        m = len(self.eta_prior)
        self.slope = np.ones(m) if self.slope is None else self.slope
        self.floor = np.zeros(m) if self.floor is None else self.floor
        self.gained = np.zeros(m) if self.gained is None else self.gained
        self.dwelt = np.zeros(m) if self.dwelt is None else self.dwelt
        self.transit_sum = np.zeros((m, m)) if self.transit_sum is None else self.transit_sum
        self.transit_n = np.zeros((m, m)) if self.transit_n is None else self.transit_n

    @property
    def eta(self) -> np.ndarray:
        w = self.prior_weight
        return np.clip((self.eta_prior * w + self.gained) / (w + self.dwelt), 0.05, 1.0)

    @property
    def zeta(self) -> float:
        return float(np.clip(self.left / self.transited, 0.0, 0.5)) if self.transited > 0 else 0.0

    @property
    def transit(self) -> np.ndarray:
        measured = self.transit_sum / np.maximum(self.transit_n, 1)
        return np.where(self.transit_n > 0, measured, self.transit_geometry)

    def observe(self, hole: int, previous: int, transit: float, dwell: float, dZ: np.ndarray) -> None:
        """One finished visit to ``hole`` (from ``previous``, 0 = the starts): team-mean transit and
        dwell steps and the change of every region's team-step mass over the visit."""
        if dwell > 0:
            left = self.zeta * transit if previous == hole else 0.0
            self.gained[hole - 1] += max(dZ[hole] - left, 0.0)
            self.dwelt[hole - 1] += dwell
        if previous > 0 and previous != hole and transit > 0:
            self.left += max(dZ[previous], 0.0)
            self.transited += transit
            self.transit_sum[previous - 1, hole - 1] += transit
            self.transit_n[previous - 1, hole - 1] += 1

    def observe_shape(self, hole: int, fill: np.ndarray, error: np.ndarray) -> None:
        """Fit the in-hole error model on one dwell: ``fill`` = hole mass / target and ``error`` =
        ∫_X|φ| / target at its steps. The over-target branch goes through the dwell's least error with
        the slope measured after it (clipped to [0.05, 1])."""
        if len(fill) < 5:
            return
        i = int(np.argmin(error))
        x_min, e_min = float(fill[i]), float(error[i])
        slope = self.slope[hole - 1]
        after_x, after_e = fill[i:], error[i:]
        if len(after_x) >= 5 and after_x.max() - after_x.min() > 0.02:
            slope = float(np.clip(np.polyfit(after_x, after_e, 1)[0], 0.05, 1.0))
        floor = max(e_min + slope * (1.0 - x_min), 0.0)
        w = self.memory if self.floor[hole - 1] > 0 else 0.0
        self.slope[hole - 1] = w * self.slope[hole - 1] + (1 - w) * slope
        self.floor[hole - 1] = w * self.floor[hole - 1] + (1 - w) * floor

    def to_json(self, shape: bool = False) -> dict:
        out = {"eta": [float(x) for x in self.eta], "eta_prior": [float(x) for x in self.eta_prior],
               "zeta": self.zeta}
        if shape:
            out.update(slope=[float(x) for x in self.slope], floor=[float(x) for x in self.floor])
        return out


def _starts_transit(grid, points, hole: int, v_max: float) -> float:
    return pm.transit_deposits(points, grid.means[hole - 1], grid.hole_inv_cov[hole - 1], grid.radius, v_max)


# ---------------------------------------------------------------------------------------------
# the up-front plan
# ---------------------------------------------------------------------------------------------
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
    predicted_V_integral: float | None
    solver: dict
    calibration: dict = field(default_factory=dict)
    decoded: pm.Decoded | None = None
    inputs: pm.PlanInputs | None = None

    @property
    def feasible(self) -> bool:
        return self.status == "solved"

    def to_json(self) -> dict:
        return {
            "problem": self.problem, "mode": self.mode, "steps": self.steps, "agents": self.agents,
            "status": self.status, "message": self.message, "order": list(self.order),
            "predicted_V_integral": self.predicted_V_integral, "visits": self.visits,
            "solver": self.solver, "calibration": self.calibration,
            "model": "region-mass (Omega_1 and each hole); V_integral predicted as the sum over k of the "
                     "region lower bound on V_k",
        }


def _visits_json(dec: pm.Decoded, tour: tuple[int, ...], first_cycle: int = 0) -> list[dict]:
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
        if mode not in MODES:
            raise FlagError("--mode", f"found {mode!r}, expected one of {', '.join(MODES)}")
        self.problem, self.grid, self.n_agents, self.steps, self.mode = problem, grid, int(n_agents), int(steps), mode
        self.settings = settings or PlanSettings()
        self.labels, self.targets = region_targets(grid)
        v_max = problem.agents.v_max
        self.v_max = v_max
        geometry = pm.transit_matrix(grid.means, grid.hole_inv_cov, grid.radius, v_max)
        self.calibration = Calibration(fill_efficiency_prior(grid, problem.agents.mass_cov),
                                       self.settings.eta_prior_weight, geometry,
                                       memory=self.settings.shape_memory)
        self.solver: PlanSolver | None = None
        self.solve_seconds = 0.0

    def inputs(self, k0: int, Z0: np.ndarray, tour: tuple[int, ...], transit_first: float, leaving: int,
               first_dwell_min: float = 1.0) -> pm.PlanInputs:
        c = self.calibration
        return pm.PlanInputs(targets=self.targets, Z0=Z0, k0=int(k0), horizon=self.steps, tour=tuple(tour),
                             transit_first=float(transit_first), transit=c.transit, leaving=int(leaving),
                             eta=c.eta, zeta=c.zeta, theorem1=self.mode == "theorem1",
                             margin=self.settings.margin, first_dwell_min=first_dwell_min,
                             slope=c.slope if self.settings.shape and self.settings.shape_slope else None,
                             floor=c.floor if self.settings.shape else None,
                             overfill_share=self.settings.overfill_share,
                             overfill_weight=self.settings.overfill_weight)

    def _solver_for(self, inputs: pm.PlanInputs) -> PlanSolver:
        if self.solver is None:
            self.solver = PlanSolver(inputs.n_holes, self.settings)
        return self.solver

    def initial(self, ledger, positions: np.ndarray) -> tuple[tuple[int, ...], Outcome, dict]:
        """Order search and the full plan from the measured state at step ``ledger.k`` (the starts).

        1. the shortest cycle (Held–Karp, exact for m ≤ 8; nearest neighbour + 2-opt beyond) from the
           starting hole with the shortest first transit: its best number of visits;
        2. every candidate order (both directions of the shortest cycle from every starting hole; every
           cyclic order for m ≤ 4 whose cycle is within 5 % of the shortest) scored by its solved plan
           at that number of visits;
        3. the winner re-searched over the number of visits with the full sequential QP."""
        t0 = time.perf_counter()
        Z0 = region_masses(ledger, self.labels)
        T = self.calibration.transit
        first_transit = {i: _starts_transit(self.grid, positions, i, self.v_max)
                         for i in range(1, self.grid.n_holes + 1)}
        shortest = min(pm.tour_length(t, T) for t in pm.candidate_tours(T))
        tours = [t for t in pm.candidate_tours(T) if pm.tour_length(t, T) <= 1.05 * shortest + 1e-9]
        base = min(tours, key=lambda t: (pm.tour_length(t, T) + first_transit[t[0]], t))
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
        inp = self.inputs(ledger.k, region_masses(ledger, self.labels), tour,
                          _starts_transit(self.grid, positions, tour[0], self.v_max), 0)
        solver = self._solver_for(inp)
        won = search_visits(solver, inp, iterations=self.settings.search_iterations)
        best = solver.solve(inp, won.n_visits, won.D, self.settings.sqp_iterations, final=True)
        self.solve_seconds += time.perf_counter() - t0
        return best if best.score <= won.score else won

    def replan(self, k0: int, ledger, tour: tuple[int, ...], leaving: int, previous: Outcome | None) -> Outcome:
        """The rest of the plan from the measured state at ``k0``, the team leaving ``leaving`` for
        ``tour[0]``; warm-started from the previous plan shifted by one visit."""
        t0 = time.perf_counter()
        Z0 = region_masses(ledger, self.labels)
        R0 = float(self.calibration.transit[leaving - 1, tour[0] - 1]) if leaving else 0.0
        inp = self.inputs(k0, Z0, tour, R0, leaving)
        solver = self._solver_for(inp)
        guess = D0 = None
        if previous is not None:
            guess = max(previous.n_visits - 1, 1)
            D0 = previous.D[1:] if len(previous.D) > 1 else previous.D
        out = search_visits(solver, inp, guess, iterations=self.settings.search_iterations, D0=D0, step=1)
        self.solve_seconds += time.perf_counter() - t0
        return out


def solve_plan(problem, steps: int | None = None, agents: int | None = None, mode: str = "theorem1",
               settings: PlanSettings | None = None) -> PlanResult:
    """The up-front plan for ``problem`` over K = ``steps`` with the first N = ``agents`` starts."""
    from ..density import DensityLedger, Grid
    from ..resources import check_resources, resolve_agents, resolve_steps

    K = resolve_steps(problem, steps)
    N = resolve_agents(problem, agents)
    if mode not in MODES:
        raise FlagError("--mode", f"found {mode!r}, expected one of {', '.join(MODES)}")
    check_resources(problem, 1, N)
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, N)
    starts = problem.starts(N)
    ledger.deposit(starts)
    planner = Planner(problem, grid, N, K, mode, settings)
    t0 = time.perf_counter()
    tour, best, info = planner.initial(ledger, starts)
    seconds = time.perf_counter() - t0
    s = planner.solver
    solver = {"name": "osqp", "status": best.status, "solve_seconds": seconds, "osqp_seconds": s.osqp_seconds,
              "qp_solves": s.qp_solves, "setups": s.setups, "orders_scored": info["orders_scored"],
              "n_visits": best.n_visits}
    common = dict(problem=problem.name, mode=mode, steps=K, agents=N, order=tour, solver=solver,
                  calibration=planner.calibration.to_json(planner.settings.shape), inputs=info["inputs"])
    if best.decoded is None or not best.decoded.feasible:
        nearest = min(info["first_transit"].values())
        need = "reach the nearest hole and dwell there" if mode == "free" else \
            "reach the nearest hole and dwell as Theorem 1 requires"
        msg = (f"infeasible: {K} steps are too few to {need} (its transit is ≈ {nearest:.1f} steps)"
               + (", raise the horizon" if mode == "free" else ", raise the horizon or use --mode free"))
        return PlanResult(status="infeasible", message=msg, visits=[], predicted_V_integral=None, **common)
    dec = best.decoded
    return PlanResult(status="solved", message=f"{len(dec.holes)} visits", visits=_visits_json(dec, tour),
                      predicted_V_integral=float(dec.V_model), decoded=dec, **common)


def plan_command(problem, steps: int | None, agents: int | None, mode: str, out) -> int:
    """``ergoplan plan``: solve, write ``out`` (schedule.json) atomically; 2 without writing when infeasible."""
    from ..io import check_writable, write_json_atomic

    check_writable(out, folder=False)
    result = solve_plan(problem, steps, agents, mode)
    if not result.feasible:
        where = f"--steps {steps}" if steps is not None else f"{problem.source}: run.steps"
        print(f"ergoplan: {where}: {result.message} (problem {problem.source}, N={result.agents})",
              file=sys.stderr)
        return 2
    write_json_atomic(out, result.to_json())
    s = result.solver
    print(f"plan/{mode}: N={result.agents} K={result.steps} order={'-'.join(map(str, result.order))} "
          f"visits={len(result.visits)} predicted V_integral={result.predicted_V_integral:.1f} "
          f"solver={s['name']} {s['status']} in {s['solve_seconds']:.2f}s -> {out}")
    return 0


# ---------------------------------------------------------------------------------------------
# executing a plan on the real ledger
# ---------------------------------------------------------------------------------------------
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


class _DwellPolicy:
    """A look-ahead continuation: the given team-mean dwells for the visits it is handed, in order
    (Theorem 1 kept in theorem1 mode), then Algorithm 1's rule."""

    def __init__(self, owner: "PlannedSchedule", dwells: tuple):
        self.owner, self.dwells = owner, tuple(dwells)
        self.rule = owner._rule()
        self._visit, self._index, self._decide = None, -1, None

    def decide(self, k: int, ledger, tracker):
        if tracker.start != self._visit:   # a new visit: its dwell, or the rule once they run out
            self._visit, self._index = tracker.start, self._index + 1
            self._decide = (self.owner._dwell_rule(self.dwells[self._index]) if self._index < len(self.dwells)
                            else self.rule.decide)
        return self._decide(k, ledger, tracker)


class PlannedSchedule:
    """The schedule interface over a receding-horizon plan (see the module docstring)."""

    name = "planned"

    def __init__(self, problem, grid, n_agents: int, steps: int, mode: str = "theorem1",
                 settings: PlanSettings | None = None):
        self.planner = Planner(problem, grid, n_agents, steps, mode, settings)
        self.settings = self.planner.settings
        self.mode = mode
        self.grid = grid
        self.tour: tuple[int, ...] = ()
        self.plan: Outcome | None = None
        self.initial_plan: Outcome | None = None
        self.initial_seconds = 0.0
        self.replans = 0
        self.replan_seconds = 0.0
        self.infeasible_replans = 0
        self._Z_start: np.ndarray | None = None
        self._err_visit = -1
        self._shape_visit = -1
        self._shape_fill: list[float] = []
        self._shape_err: list[float] = []
        self._err_best = math.inf
        self._err_k = 0
        self._previous = 0
        self._planned_mass = math.inf
        self._mission = None          # set by attach(): look-ahead by simulation
        self._choice_visit = -1
        self._choice = None
        self._incumbent = ("rule", None)   # the continuation the last choice was simulated with
        self._workers = None          # forked look-ahead workers, decided at the first look-ahead
        self.rollout_runs = self.rollout_steps = self.rollout_tours = 0
        self.rollout_seconds = 0.0
        self.rollout_verify_error = 0.0   # largest |re-simulated incumbent − its prediction| (rollout_verify)
        self.rollout_predicted: list[float] = []
        self.rollout_choices: list = []

    @classmethod
    def from_problem(cls, problem, grid, n_agents: int, steps: int, mode: str = "theorem1",
                     **options) -> "PlannedSchedule":
        settings = replace(PlanSettings(), **options) if options else None   # the Planner checks the mode
        return cls(problem, grid, n_agents, steps, mode, settings)

    # -- the plan's current visit ---------------------------------------------------------------
    @property
    def planned_dwell(self) -> float:
        """Team-mean dwell h′ the plan gives the current visit (steps)."""
        dec = self.plan.decoded if self.plan is not None else None
        return float(dec.dwell[0]) if dec is not None else math.inf

    @property
    def is_last(self) -> bool:
        dec = self.plan.decoded if self.plan is not None else None
        return dec is None or len(dec.holes) <= 1

    def _set_plan(self, out: Outcome) -> None:
        self.plan = out
        dec = out.decoded
        if dec is not None and out.inputs is not None:
            Z = pm.visit_start_masses(out.inputs, dec.holes[:1], dec.transit[:1], dec.depart[:1])
            self._planned_mass = float(Z[1, dec.holes[0]] / (dec.depart[0] + 1.0))

    def first_hole(self, ledger, positions: np.ndarray) -> int:
        t0 = time.perf_counter()
        self.tour, out, info = self.planner.initial(ledger, positions)
        self._Z_start = region_masses(ledger, self.planner.labels)
        self.initial_seconds = time.perf_counter() - t0
        self.initial_plan = out
        self._set_plan(out)
        return self.tour[0]

    def decide(self, k: int, ledger, tracker) -> Departure | None:
        if not tracker.all_arrived or len(self.tour) == 1:
            return None
        if self._mission is not None:
            return self._decide_by_rollout(k, ledger, tracker)
        if self.is_last:
            return None
        hole = tracker.target
        dwell = tracker.dwell_steps(k)
        err = self._hole_error(ledger, hole) if self.settings.shape or self.settings.rule == "error" else 0.0
        if self.settings.shape:
            if tracker.start != self._shape_visit:
                self._shape_visit = tracker.start
                self._shape_fill, self._shape_err = [], []
            t_hole = self.grid.hole_target[hole - 1]
            self._shape_fill.append(ledger.hole_masses()[hole - 1] / t_hole)
            self._shape_err.append(err / t_hole)
        if self.settings.rule == "error":
            if tracker.start != self._err_visit:
                self._err_visit, self._err_best, self._err_k = tracker.start, err, k
            elif err < self._err_best:
                self._err_best, self._err_k = err, k
            reached = dwell >= self.planned_dwell or k - self._err_k >= self.settings.patience
        elif self.settings.rule == "mass":
            reached = ledger.hole_masses()[hole - 1] >= self._planned_mass or dwell >= 2 * self.planned_dwell
        else:
            reached = dwell >= self.planned_dwell
        capped = dwell >= self.planned_dwell + self.settings.cap
        if not capped:
            if not reached:
                return None
            if self.mode == "theorem1" and not tracker.theorem1_holds(k):
                return None
        return self._depart(k, ledger, tracker, replace(self._next(tracker), capped=capped and not reached))

    def _next(self, tracker) -> Departure:
        """Leave the current hole for the next one of the planned order."""
        i = self.tour.index(tracker.target)
        nxt = self.tour[(i + 1) % len(self.tour)]
        return Departure(nxt, tracker.cycle + (nxt == self.tour[0]))

    def _depart(self, k: int, ledger, tracker, leave: Departure) -> Departure:
        """Leave now as ``leave`` says: calibrate on the visit just made, then re-plan the rest from the
        measured state."""
        hole = tracker.target
        dwell = tracker.dwell_steps(k)
        Z = region_masses(ledger, self.planner.labels)
        if self._Z_start is not None:
            self.planner.calibration.observe(hole, self._previous, tracker.transit_steps(k), dwell, Z - self._Z_start)
        if self.settings.shape:
            self.planner.calibration.observe_shape(hole, np.array(self._shape_fill), np.array(self._shape_err))
        j = self.tour.index(leave.hole)
        rotated = self.tour[j:] + self.tour[:j]
        self._previous = hole
        self._Z_start = Z
        if self.settings.replan:
            t0 = time.perf_counter()
            out = self.planner.replan(k, ledger, rotated, hole, self.plan)
            self.replan_seconds += time.perf_counter() - t0
            self.replans += 1
            if out.decoded is None or not out.decoded.feasible:
                self.infeasible_replans += 1
                out = self._shifted(self.plan)
            self._set_plan(out)
        else:
            self._set_plan(self._shifted(self.plan))
        return leave

    # -- look-ahead by simulation -----------------------------------------------------------------
    def attach(self, mission) -> None:
        """The simulator hands over its Mission at step 0: with ``rollout`` on and a motion that keeps
        no state, the order and then every departure are chosen by simulating clones of it."""
        stateless = not getattr(mission.mover, "stateful", False)
        self._mission = mission if self.settings.rollout and stateless and len(self.tour) > 1 else None
        if self._mission is not None:
            self._choose_tour(mission)

    def _choose_tour(self, mission) -> None:
        """Step 0: simulate Algorithm 1's rule to the horizon on each candidate order — the plan's, the
        order search's candidates (every cyclic order from every hole for m ≤ 4, else the shortest cycle
        from every hole both ways) and Algorithm 1's own (eq. 15 + nearest neighbour) — and keep the
        best; the plan is re-solved for it."""
        t0 = time.perf_counter()
        grid, problem = self.grid, self.planner.problem
        tours = pm.candidate_tours(self.planner.calibration.transit)
        first = first_hole_eq15(grid.means, problem.weights, mission.pos)
        tours = [self.tour, tuple(nearest_neighbour_tour(grid.means, first))] + tours
        tours = list(dict.fromkeys(tours))   # unique, the plan's first: it wins ties
        values = self._evaluate([functools.partial(self._simulate_tour, mission, t) for t in tours])
        scores = dict(zip(tours, values))
        best = min(tours, key=scores.__getitem__)   # the first of equals: the plan's order wins ties
        self.rollout_tours = len(scores)
        self.rollout_predicted.append(scores[best])
        self.rollout_choices.append("order " + "-".join(map(str, best)))
        if best != self.tour:
            self.tour = best
            mission.first_visit(best[0])
            out = self.planner.plan_for(mission.ledger, mission.pos, best)
            self.initial_plan = out
            self._set_plan(out)
        self.rollout_seconds += time.perf_counter() - t0

    def _simulate_tour(self, mission, tour: tuple[int, ...]) -> tuple[float, int]:
        """Σ V_k of Algorithm 1's rule on ``tour`` from step 0 (a clone of the run, re-begun)."""
        m = mission.clone()
        m.first_visit(tour[0])
        rule = self._rule(tour=tour)
        return self._run_clone(m, rule.decide, rule)

    def _evaluate(self, tasks: list) -> list[float]:
        """Run the simulations ``tasks`` (each → (Σ V_k, steps)) on ``rollout_workers`` forked processes
        where that is safe (``fork_workers``), else serially — the same numbers either way — and count
        them. (Threads do not pay: the Python part of a step holds the GIL; two threads took 89.5 s for
        the paper scenario's 93.6 s.)"""
        if self._workers is None:
            self._workers = fork_workers(self.settings.rollout_workers)
        results = run_tasks(tasks, self._workers, self._mission.interrupt)
        self.rollout_runs += len(results)
        self.rollout_steps += sum(steps for _, steps in results)
        return [value for value, _ in results]

    def _rule(self, beta: float | None = None, tour: tuple[int, ...] | None = None):
        """Algorithm 1's departure rule (eq. 16 and Theorem 1, the problem's γ and dwell cap; its β unless
        given) on the planned order — in both modes: in free mode it is one allowed policy of many."""
        g = self.planner.problem.greedy
        rule = GreedySchedule(self.grid, self.planner.problem.weights, g.beta if beta is None else beta,
                              g.gamma, g.max_dwell)
        rule.tour = list(self.tour if tour is None else tour)
        return rule

    def _dwell_rule(self, d: float):
        """Leave once the team-mean dwell reaches d (steps) and, in theorem1 mode, Theorem 1 holds."""
        theorem1 = self.mode == "theorem1"

        def decide(k, ledger, tracker):
            if tracker.dwell_steps(k) >= d and (not theorem1 or tracker.theorem1_holds(k)):
                return self._next(tracker)
            return None
        return decide

    def _policy(self, spec: tuple):
        """A fresh continuation: ``("rule", β)`` Algorithm 1's rule (β None: the problem's);
        ``("dwells", (h′₀, h′₁, …))`` the given team-mean dwells for the visits it is handed (Theorem 1
        still kept in theorem1 mode), then the rule."""
        return self._rule(spec[1]) if spec[0] == "rule" else _DwellPolicy(self, spec[1])

    @staticmethod
    def _shift(spec: tuple) -> tuple:
        """The continuation ``spec`` left for the visits after the one it decided."""
        if spec[0] == "rule":
            return spec
        rest = spec[1][1:]
        return ("dwells", rest) if rest else ("rule", None)

    def _simulate(self, first: float | None, spec: tuple) -> tuple[float, int]:
        """Σ_{k=0..K} V_k of a clone of the run: this visit left at dwell ``first`` (None: by the
        continuation itself), the rest by the continuation ``spec``."""
        policy = self._policy(spec)
        decide = policy.decide if first is None else self._dwell_rule(first)
        return self._run_clone(self._mission.clone(), decide, policy)

    def _run_clone(self, m, first, rule) -> tuple[float, int]:
        """Run the clone ``m`` to the horizon: its current visit by ``first``, the rest by ``rule``."""
        K, start, k0 = self.planner.steps, m.tracker.start, m.k
        while m.k < K:
            if (m.k - k0) % 256 == 0:
                m.check_interrupt()
            tracker = m.tracker
            decide = first if tracker.start == start else rule.decide
            m.advance(decide(m.k, m.ledger, tracker))
        return m.V_sum, m.k - k0

    def _choose(self, k: int, tracker) -> None:
        """Simulate every candidate departure of the visit the team has just completed arriving at:
        the previous choice's own continuation (so the value never rises), the rule, Theorem 1's least
        dwell + each offset then the rule (free mode: also shorter dwells), and the current plan followed
        open loop, as solved and rescaled."""
        t0 = time.perf_counter()
        dwells = candidate_dwells(tracker.bound(k), self.planned_dwell, self.mode, self.settings.rollout_offsets,
                                  self.settings.rollout_free_fractions)
        rule = ("rule", None)
        candidates = [(None, self._incumbent), (None, rule)] + [(d, rule) for d in dwells]
        candidates += [(None, ("rule", float(b))) for b in self.settings.rollout_betas]
        dec = self.plan.decoded if self.plan is not None else None
        if self.settings.rollout_plan and dec is not None and len(dec.dwell):
            scales = self.settings.rollout_plan_scales
            candidates += [(None, ("dwells", d)) for d in plan_continuations(dec.dwell, scales)]
        candidates = list(dict.fromkeys(candidates))   # unique, in order: the incumbent wins ties
        # The incumbent continues the run the last prediction simulated, so its value is that
        # prediction: simulated again only with ``rollout_verify`` (which records the difference).
        known = self.rollout_predicted[-1]
        skip = 0 if self.settings.rollout_verify else 1
        values = [known] * skip + self._evaluate([functools.partial(self._simulate, *c) for c in candidates[skip:]])
        if not skip:
            self.rollout_verify_error = max(self.rollout_verify_error, abs(values[0] - known))
        best_value, best = math.inf, None
        for cand, value in zip(candidates, values):
            if value < best_value:
                best_value, best = value, cand
        first, spec = best
        self._choice = self._policy(spec).decide if first is None else self._dwell_rule(first)   # fresh, as simulated
        self._incumbent = self._shift(spec) if first is None else spec
        self.rollout_predicted.append(best_value)
        self.rollout_choices.append(("by " + spec[0]) if first is None else first)
        self.rollout_seconds += time.perf_counter() - t0

    def _decide_by_rollout(self, k: int, ledger, tracker) -> Departure | None:
        if tracker.start != self._choice_visit:   # the team has just arrived: choose by simulation
            self._choice_visit = tracker.start
            self._choose(k, tracker)
        leave = self._choice(k, ledger, tracker)
        return None if leave is None else self._depart(k, ledger, tracker, leave)

    def _hole_error(self, ledger, hole: int) -> float:
        """∫_{X_hole} |φ_k| dx (mass), from the hole's cells only."""
        cells = self.grid.hole_cell_indices(hole)
        S = np.asarray(ledger.deposits).ravel()[cells]
        return float(np.abs(S / ledger.M - self.grid.rho_star.ravel()[cells]).sum() * self.grid.cell_area)

    def _shifted(self, out: Outcome | None) -> Outcome | None:
        """The previous plan without its first visit (when a re-plan is off or found nothing)."""
        if out is None or out.decoded is None:
            return out
        d = out.decoded
        cut = lambda a: a[1:] if len(a) > 1 else a
        dec = pm.Decoded(cut(d.holes), cut(d.transit), cut(d.depart), cut(d.dwell), cut(d.arrive), cut(d.a),
                         cut(d.bound), cut(d.theorem1_ok), d.feasible, d.V_model)
        return Outcome(dec, np.concatenate([out.D[1:], [0.0]]), out.status, 0, max(out.n_visits - 1, 1), None)

    def stats(self) -> dict:
        init = self.initial_plan
        dec = init.decoded if init is not None else None
        return {
            "plan_mode": self.mode,
            "plan_rule": self.settings.rule,
            "plan_order": list(self.tour),
            "plan_status": "solved" if dec is not None and dec.feasible else "infeasible",
            "plan_predicted_V_integral": float(dec.V_model) if dec is not None else None,
            "plan_initial_visits": int(len(dec.holes)) if dec is not None else 0,
            "plan_solve_seconds": self.initial_seconds,
            "plan_replans": self.replans,
            "plan_replan_seconds": self.replan_seconds,
            "plan_infeasible_replans": self.infeasible_replans,
            "plan_calibration": self.planner.calibration.to_json(self.settings.shape),
            "plan_rollout": self._mission is not None,
            "plan_rollout_decisions": len(self.rollout_predicted),
            "plan_rollout_orders": self.rollout_tours,
            "plan_rollout_runs": self.rollout_runs,
            "plan_rollout_workers": self._workers if self._workers is not None else 0,
            "plan_rollout_steps": self.rollout_steps,
            "plan_rollout_seconds": self.rollout_seconds,
            "plan_rollout_predicted": self.rollout_predicted,
            "plan_rollout_verify_error": self.rollout_verify_error if self.settings.rollout_verify else None,
            "plan_rollout_choices": self.rollout_choices,
        }
