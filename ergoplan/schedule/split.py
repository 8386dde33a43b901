"""Split teams: each agent its own hole schedule (``--split on``), Theorem 1 per agent.

Greedy split (Algorithm 1 per agent):
- first holes by eq. 15 as an assignment: agent j's cost for hole i is d_ji/α_i, and every hole gets an
  agent before any gets a second (holes are offered in rounds; scipy's linear_sum_assignment);
- agent j leaves its hole once the hole's signed deficit ∫_X (ρ* − ρ_k) ≤ c_N = β·e^{−γ·cycle_j} and its
  own Theorem 1 bound holds (its dwell h′ > a/(1−a)·h, a = ∫_{Ω2} ρ at the start of its transit), or
  at ``max_dwell`` steps after its arrival (``capped``); cycle_j counts its passes through the m holes;
- it goes to the hole of largest value D_i·M/(1 + n_i) − t_ji: the deposits the hole still lacks
  (deficit D_i times the deposit count M = N(k+1)) shared with the n_i other agents there or on the way,
  less the t_i steps (distance between the hole means / v_max_j) agent j spends in transit to it from the
  hole it leaves, which is never chosen.

A mixed team (unlike speeds): every transit time is the agent's own, at its own v_max_j — the greedy
split's t_ji, the first holes' eq. 15 cost (d_ji/(v_j·α_i): time, not distance, when speeds differ), the
planned split's model transits — and Theorem 1's h, h′ are each agent's own steps, so its bound
a/(1−a)·h is in that agent's steps (the tracker measures them; ``solve_split_plan`` predicts them).

No-go zones may cut a start off from some holes: an agent is then only ever sent to the holes its start
reaches (``base.agent_holes``) — its first hole, every next hole, and in the planned split every
slot and floater of the allocation (``AllocationQP`` over classes of agents with the same holes).

The planned split (``PlannedSplitSchedule``) allocates agent-time to holes with OSQP, see its docstring.
"""
from __future__ import annotations

import math

import numpy as np

from .base import Departure, agent_holes
from .plan.solver import solve_osqp


def assign_first_holes(means: np.ndarray, weights: np.ndarray, starts: np.ndarray, reach=None,
                       speeds=None) -> np.ndarray:
    """(N,) 1-based first holes: eq. 15's cost d_ji/α_i minimised as an assignment in which no hole gets a
    second agent while another has none (unless N > m). ``reach`` (N, m) bool: agent j only gets a hole
    it reaches (default every hole); then a hole may get a second agent while one only others reach has none.
    ``speeds`` (N,): a mixed team's v_max_j, the cost then d_ji/(v_j·α_i) (transit steps, not distance)."""
    from scipy.optimize import linear_sum_assignment

    cost = np.linalg.norm(starts[:, None, :] - means[None, :, :], axis=2) / weights[None, :]   # (N, m)
    if speeds is not None:
        cost = cost / np.asarray(speeds, dtype=float)[:, None]
    n, m = cost.shape
    rounds = math.ceil(n / m)
    if reach is not None and not np.all(reach):
        cost = np.where(reach, cost, np.inf)   # never assigned; n rounds: every agent finds a free slot
        rounds = n
    big = 1.0 + cost[np.isfinite(cost)].max() * n   # any assignment with one round less costs less than this
    offered = np.concatenate([cost + r * big for r in range(rounds)], axis=1)   # hole i of round r at r·m + i
    rows, cols = linear_sum_assignment(offered)
    holes = np.empty(n, dtype=np.int64)
    holes[rows] = cols % m + 1
    return holes


def next_hole(deficits: np.ndarray, M: float, others: np.ndarray, transit: np.ndarray, leaving: int,
              reach=None) -> int:
    """The hole an agent leaving ``leaving`` goes to: the largest D_i·M/(1 + n_i) − t_i over the other holes
    (``deficits`` D (m,) mass, ``M`` deposits so far, ``others`` n (m,) agents there or on the way,
    ``transit`` t (m,) steps from ``leaving``) that it reaches (``reach`` (m,) bool, default all); 0 if
    it reaches no other hole."""
    value = deficits * M / (1.0 + others) - transit
    value[leaving - 1] = -np.inf
    if reach is not None:
        value[~np.asarray(reach, dtype=bool)] = -np.inf
        if not np.isfinite(value).any():
            return 0
    return int(np.argmax(value)) + 1


class GreedySplitSchedule:
    """Algorithm 1 per agent (see the module docstring). ``decide`` returns ``{agent: Departure}``."""

    name = "greedy"
    split = True

    def __init__(self, grid, weights, v_max, beta: float = 0.05, gamma: float = 0.3, max_dwell: int = 2000):
        """``v_max``: the team's (grid units / step), or (N,) each agent's (a mixed team)."""
        self.grid = grid
        self.weights = np.asarray(weights, dtype=float)
        self.speeds = None if np.ndim(v_max) == 0 else np.asarray(v_max, dtype=float)   # (N,) a mixed team
        self.v_max = float(v_max) if self.speeds is None else float(self.speeds.min())
        self.beta, self.gamma, self.max_dwell = float(beta), float(gamma), int(max_dwell)
        self.passes: list[int] = []      # visits each agent has begun (its cycle is passes // m)
        self.reach: np.ndarray | None = None   # (N, m) bool: the holes each agent reaches (first_hole)
        d = np.linalg.norm(grid.means[:, None, :] - grid.means[None, :, :], axis=2)
        self.transit = d / self.v_max    # (m, m) steps between hole means
        # a mixed team: (N, m, m) each agent's own steps between hole means
        self.transits = None if self.speeds is None else d[None] / self.speeds[:, None, None]

    @classmethod
    def from_problem(cls, problem, grid, n_agents: int | None = None) -> "GreedySplitSchedule":
        g = problem.greedy
        n = len(problem.agents.start) if n_agents is None else int(n_agents)
        v_max = problem.agents.v_max_of(n) if problem.agents.mixed_speed(n) else problem.agents.v_max
        return cls(grid, problem.weights, v_max, g.beta, g.gamma, g.max_dwell)

    def c_N(self, cycle: int) -> float:
        """Departure threshold of eq. 16 (mass)."""
        return self.beta * math.exp(-self.gamma * cycle)

    def first_hole(self, ledger, positions: np.ndarray) -> np.ndarray:
        self.passes = [1] * len(positions)
        self.reach = agent_holes(self.grid, positions)
        if self.speeds is not None:   # eq. 15 in time: d_ji/(v_j·α_i), a unit distance per agent's step
            return assign_first_holes(self.grid.means, self.weights, positions, self.reach, self.speeds)
        return assign_first_holes(self.grid.means, self.weights, positions, self.reach)

    def attach(self, mission) -> None:
        pass

    def decide(self, k: int, ledger, tracker) -> dict[int, Departure]:
        leaves: dict[int, Departure] = {}
        if self.grid.n_holes == 1:   # a single hole is never left
            return leaves
        targets = tracker.target
        m = self.grid.n_holes
        for j, t in enumerate(tracker.agents):
            if not t.all_arrived:
                continue
            capped = k - t.team_arrive + 1 >= self.max_dwell
            rule = ledger.hole_deficit(t.target) <= self.c_N(t.cycle) and t.theorem1_holds(k)
            if rule or capped:
                others = np.bincount(np.delete(targets, j), minlength=m + 1)[1:]
                reach = None if self.reach is None or self.reach[j].all() else self.reach[j]
                transit = self.transit if self.transits is None else self.transits[j]
                hole = next_hole(ledger.hole_deficits(), ledger.M, others, transit[t.target - 1], t.target, reach)
                if hole == 0:   # it reaches no other hole: like a single hole, never left
                    continue
                leaves[j] = Departure(hole, self.passes[j] // m, capped=capped and not rule)
                self.passes[j] += 1
                targets[j] = hole
        return leaves

    def stats(self) -> dict:
        return {}


def make_split_schedule(name: str, problem, grid, n_agents: int, steps: int, *, mode: str = "theorem1",
                        look_ahead: bool = True, **options):
    """The split team's schedule ``name`` (greedy | planned); ``look_ahead`` (planned, the paper's laws)
    the split look-ahead (``split_rollout``), ``options`` PlannedSplitSchedule's and its settings' fields."""
    if name == "greedy":
        return GreedySplitSchedule.from_problem(problem, grid, n_agents)
    if name == "planned":
        if not look_ahead:
            options = {**options, "rollout": False}
        return PlannedSplitSchedule.from_problem(problem, grid, n_agents, steps, mode=mode, **options)
    from ..errors import FlagError
    raise FlagError("--schedule", f"found {name!r}, expected greedy or planned with --split on")


class AllocationQP:
    """The planned split's allocation of agent-time to holes over a window of T steps, an OSQP problem
    set up once and then updated:

        min_x  Σ_i (Z_i + η_i·T·r_i − t_i·M_T)² / (t_i·M_T),   r_i = Σ_c x_ci,
        s.t.   Σ_i x_ci = n_c,  0 ≤ x_ci ≤ n_c,  x_ci only for the holes class c reaches

    r_i is the number of agents (agent-equivalents, relaxed from integers) hole i should hold over the
    window, Z_i the deposits it holds now, t_i its share of ρ*, η_i the share of an in-hole deposit that
    lands in it, M_T = N(k+T+1) the deposit count at the window's end: the holes' masses at the end of the
    window as close to their shares as the team can bring them. ``classes`` (reach (C, m) bool, counts
    (C,)): the agents grouped by the holes they reach (no-go zones may cut a start off from some), x_ci
    the agents of class c in hole i; default one class of all N agents reaching every hole (then x = r,
    m variables: Σ_i r_i = N, 0 ≤ r_i ≤ N)."""

    def __init__(self, targets: np.ndarray, eta: np.ndarray, n_agents: int, classes=None):
        import osqp
        import scipy.sparse as sp

        self.t = np.asarray(targets, dtype=float)
        self.eta = np.asarray(eta, dtype=float)
        self.N = int(n_agents)
        m = len(self.t)
        if classes is None:
            classes = (np.ones((1, m), dtype=bool), np.array([self.N]))
        reach, counts = np.asarray(classes[0], dtype=bool).reshape(-1, m), np.asarray(classes[1], dtype=np.int64)
        self.reach, self.counts = reach, counts
        self.var_class, self.var_hole = (a.astype(np.int64) for a in np.nonzero(reach))   # one variable per (c, i)
        n = len(self.var_hole)
        self.trivial = len(counts) == 1 and bool(reach.all())   # x is r
        member = np.zeros((len(counts), n))
        member[self.var_class, np.arange(n)] = 1.0
        self.A = sp.csc_matrix(np.vstack([member, np.eye(n)]))
        self.l = np.concatenate([counts.astype(float), np.zeros(n)])
        self.u = np.concatenate([counts.astype(float), counts[self.var_class].astype(float)])
        # the Hessian's upper triangle: x_v, x_w (v ≤ w) of the same hole, column by column
        rows = [np.flatnonzero(self.var_hole[:w + 1] == self.var_hole[w]) for w in range(n)]
        self._P_rows = np.concatenate(rows).astype(np.int64) if n else np.zeros(0, dtype=np.int64)
        self._P_ptr = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
        self._P_hole = self.var_hole[self._P_rows]
        self._setup = (self.t, self.eta, self.N, (reach, counts))
        self.solver = osqp.OSQP()
        P, q = self._objective(np.zeros(m), 1.0, float(self.N))
        self.solver.setup(P, q, self.A, self.l, self.u, verbose=False, eps_abs=1e-7, eps_rel=1e-7,
                          polishing=True, warm_starting=True)
        self.solves = 0
        self.by_class = np.zeros((len(counts), m))   # the last solve's x as (C, m)

    def fresh(self) -> "AllocationQP":
        """A new solver of the same problem, with no warm start or history."""
        return AllocationQP(*self._setup)

    def _objective(self, Z: np.ndarray, T: float, M_T: float):
        import scipy.sparse as sp

        a, s = self.eta * T, np.maximum(self.t * M_T, 1e-12)
        b = self.t * M_T - Z
        h, g = 2.0 * a * a / s, -2.0 * a * b / s          # per hole: ∂²f/∂r_i², ∂f/∂r_i at r = 0
        n = len(self.var_hole)
        return sp.csc_matrix((h[self._P_hole], self._P_rows, self._P_ptr), shape=(n, n)), g[self.var_hole]

    def solve(self, Z: np.ndarray, T: float, M_T: float) -> np.ndarray:
        """r (m,): the relaxed allocation for deposits ``Z`` now, window ``T`` steps, ``M_T`` deposits at its
        end (``by_class`` then holds it per class of agents)."""
        P, q = self._objective(np.asarray(Z, dtype=float), float(T), float(M_T))
        self.solver.update(Px=P.data, q=q)
        res = solve_osqp(self.solver)
        self.solves += 1
        ub = self.counts[self.var_class].astype(float)
        if res.x is not None and np.all(np.isfinite(res.x)):
            x = res.x
        else:   # each class spread evenly over its holes
            x = ub / self.reach.sum(axis=1)[self.var_class]
        x = np.clip(x, 0.0, ub)
        self.by_class = np.zeros_like(self.by_class)
        self.by_class[self.var_class, self.var_hole] = x
        return x if self.trivial else self.by_class.sum(axis=0)


def time_share(r: np.ndarray, means: np.ndarray, snap: float = 0.05) -> tuple[np.ndarray, list[list[int]]]:
    """The relaxed allocation ``r`` (m,) (agents per hole, Σ r = N) rounded in time: floor(r_i) agents stay
    in hole i for the whole mission (``base``), and the fractional parts are wrapped onto floaters —
    McNaughton's wrap-around: lay the parts end to end and cut at every whole agent, so each floater
    serves the holes of one unit of agent-time and every fractional hole is served. The parts are laid in
    the order (first fractional hole fixed; a nearest-neighbour chain beyond 8 of them) that lists the
    fewest holes on the floaters (each one more is switches more), then has their shortest cycles
    (``means`` (m, 2), distances between hole means). A part within ``snap`` of a whole agent is rounded
    to it (r comes from the fill-efficiency prior; a floater for 0.01 of an agent would be churn, not
    planning). Returns (base (m,) ints, floaters [[1-based holes]])."""
    import itertools

    r = np.clip(np.asarray(r, dtype=float), 0.0, None)
    n = int(round(float(r.sum())))
    base = np.floor(r).astype(np.int64)
    frac = r - base
    up = frac > 1.0 - snap
    base[up] += 1
    frac[up | (frac < snap)] = 0.0
    floaters = n - int(base.sum())
    if floaters <= 0 or frac.sum() <= 0.0:   # all snapped: the largest remainders take what is left
        while base.sum() < n:
            base[int(np.argmax(r - base))] += 1
        while base.sum() > n:
            base[int(np.argmax(base - r))] -= 1
        return base, []
    frac *= floaters / frac.sum()            # the snapped bits spread over the parts kept
    holes = [i for i in range(len(r)) if frac[i] > 0.0]
    d = np.linalg.norm(means[:, None, :] - means[None, :, :], axis=2)

    def cost(order) -> tuple[int, float]:   # a hole more on a floater's list is switches more: fewest first
        lists = _wrap(frac, order, snap)
        return (sum(len(fl) for fl in lists),
                sum(sum(d[fl[i] - 1, fl[(i + 1) % len(fl)] - 1] for i in range(len(fl))) for fl in lists))

    if len(holes) > 8:
        order, rest = [holes[0]], set(holes[1:])
        while rest:
            order.append(min(rest, key=lambda i: (d[order[-1], i], i)))
            rest.remove(order[-1])
    else:
        order = min(([holes[0], *p] for p in itertools.permutations(holes[1:])), key=lambda o: (cost(o), o))
    return base, _wrap(frac, order, snap)


def _wrap(frac: np.ndarray, order, snap: float) -> list[list[int]]:
    """McNaughton's wrap of the parts ``frac`` laid in ``order`` (0-based): [[1-based holes] per unit]; a
    cut leaving a floater less than ``snap`` of a hole does not list that hole for it."""
    lists: list[list[int]] = [[]]
    filled = 0.0
    for i in order:
        part = float(frac[i])
        while part > 1e-9:
            if filled >= 1.0 - 1e-9:
                lists.append([])
                filled = 0.0
            take = min(part, 1.0 - filled)
            if take >= snap and (not lists[-1] or lists[-1][-1] != i + 1):
                lists[-1].append(i + 1)
            filled += take
            part -= take
    return [fl for fl in lists if fl]


class PlannedSplitSchedule:
    """The planned split: the allocation of agent-time to holes, in three parts.

    1. The allocation QP (``AllocationQP``, OSQP) gives the relaxed allocation r: agents per hole, Σ r = N.
       Solved over the whole mission for the team's structure, and re-solved from the measured ledger at
       every event (an agent's arrival or departure) and every ``replan_every`` steps over a window of
       T = max(``window``, ``window_fraction``·k) steps.
    2. r is rounded in time (``time_share``): floor(r_i) agents stay in hole i, the fractional parts are
       wrapped onto floaters (in the order giving the fewest holes per floater, then the shortest
       cycles). With r = (2.4, 1.6, 3.2, 0.8), eight agents are 2 + 1 + 3 + 0 that stay and two
       floaters, one time-sharing holes 1 and 2 (0.4 + 0.6), one holes 3 and 4 (0.2 + 0.8).
    3. A floater leaves its hole A once A holds ``hysteresis``·√k deposits more than its share of ρ*
       (Z_A − t_A·M, the measured ledger; the band grows as √k because a late imbalance of a few
       deposits weighs 1/M and a transit costs the same at any k) for the hole of its list the re-solved
       QP wants most (largest r_B − agents there or on the way) that holds less than its share. Any agent
       in A that may leave carries the move (the one there longest) — it has arrived, and in ``theorem1``
       mode its own Theorem 1 bound holds (or ``max_dwell``, ``capped``) — so a floater's move never
       waits for its own long dwell: the agents that stay have dwelt for long. Agents in transit keep
       their target. The first holes are the base slots and each floater's first hole, matched to the
       starts by distance (linear_sum_assignment).

    With no-go zones that cut some starts off from some holes, the agents are grouped into classes by
    the holes they reach: the QP allocates each class's agent-time over its own holes only, each class
    is rounded in time on its own (its base slots and floaters, matched to its own starts), and a
    floater's move is carried only by an agent of its class — no agent is ever given a hole it cannot
    reach.

    With a motion that keeps no state (the paper's laws) the look-ahead (``split_rollout``) then decides,
    by simulating a window ahead, whether the plan's moves are made now or held a while.

    ``hysteresis`` 0.5 (chosen with the MPC on the paper scenario, the README's measured figures): a narrow
    band costs a floater more transits and pays where four holes float; the region-mass model, which fills
    a hole perfectly, prefers a wider one."""

    name = "planned"
    split = True
    agent_class: np.ndarray | None = None   # (N,) each agent's class (agents reaching the same holes)
    sorties = None                          # the run's SortieState (``use_sorties``), with agents.endurance
    floater_class: list[int] = []           # each floater's class: only its agents carry its moves
    sweeper = None                          # schedule.sweeps.BackgroundSweeps: sweeps of Ω1, a map's
    _sweeping: dict = {}                    # agent → the hole it sweeps from (replaced, never mutated here)

    def __init__(self, grid, n_agents: int, steps: int, v_max, mass_cov, mode: str = "theorem1", *,
                 window: int = 400, window_fraction: float = 0.5, replan_every: int = 10,
                 hysteresis: float = 0.5, max_dwell: int = 2000, sweeps: bool | None = None,
                 sweep_max: int = 200, **look_ahead):
        from ..options import MODES, check_choice
        from .plan.calibration import fill_efficiency_prior
        from .split_rollout import SplitLookAhead, SplitLookAheadSettings

        check_choice("--mode", mode, MODES)
        self.grid, self.N, self.K, self.mode = grid, int(n_agents), int(steps), mode
        self.v_max, self.window, self.replan_every, self.max_dwell = v_max, int(window), int(replan_every), int(max_dwell)
        self.window_fraction, self.hysteresis = float(window_fraction), float(hysteresis)
        covs = np.asarray(mass_cov, dtype=float)
        if covs.ndim == 3:   # a mixed team's kernels: the team's mean fill efficiency (one deposit each a step)
            eta = np.mean([fill_efficiency_prior(grid, c) for c in covs], axis=0)
        else:
            eta = fill_efficiency_prior(grid, mass_cov)
        self.qp = AllocationQP(grid.hole_target, eta, n_agents)
        self.agent_class = np.zeros(self.N, dtype=np.int64)
        self.floater_class = []
        self.look_ahead = SplitLookAhead(SplitLookAheadSettings(**look_ahead), steps)
        self.base = np.zeros(grid.n_holes, dtype=np.int64)
        self.floaters: list[list[int]] = []
        self.at: list[int] = []  # each floater's hole (its last move's destination)
        self.passes: list[int] = []
        self._events = None      # (targets, in_hole) at the last solve
        self._last = -1
        self.allocations: list[dict] = []
        # sweeps of Ω1 (``schedule.sweeps``): by default on a map's holes (a raster's background), off for
        # a mixture, whose Ω1 is its components' tails round the holes, which the in-hole motions reach
        if sweeps is None:
            sweeps = getattr(grid, "hole_kind", "") == "mask"
        self.t_omega1 = max(0.0, 1.0 - float(np.sum(grid.hole_target)))
        self.sweeper = None
        if sweeps and self.t_omega1 > 0.0:
            from .sweeps import BackgroundSweeps
            sigma = float(np.sqrt(np.linalg.eigvalsh(covs if covs.ndim == 2 else covs[0]).max()))
            self.sweeper = BackgroundSweeps(grid, float(np.min(v_max)), sigma, self.N * (self.K + 1))
        self.sweep_max = int(sweep_max)
        self._sweeping: dict[int, int] = {}   # agent → the hole it sweeps from and returns to

    @classmethod
    def from_problem(cls, problem, grid, n_agents: int, steps: int, mode: str = "theorem1", **options):
        a = problem.agents
        return cls(grid, n_agents, steps, a.v_max_of(n_agents) if a.mixed_speed(n_agents) else a.v_max,
                   a.mass_cov_of(n_agents) if a.mixed_kernel(n_agents) else a.mass_cov, mode,
                   max_dwell=problem.greedy.max_dwell, **options)

    def attach(self, mission) -> None:
        self.look_ahead.attach(mission, bool(self.floaters))

    def use_sorties(self, state) -> None:
        """The run's sortie state (``sim.sorties.SortieState``): the allocation then sees who is in the air when.
        No sweeps of Ω1 with sorties: a sweep's route and a walk home would both steer the agent (not built)."""
        self.sorties = state
        self.sweeper = None

    def allocation(self, Z: np.ndarray, k: int, T: int | None = None, M: float | None = None) -> np.ndarray:
        """r (m,): the allocation QP at step k for the deposits ``Z`` each hole holds, over ``T`` steps
        (default the window T = max(window, window_fraction·k), at most what is left of the horizon).

        With sorties the window's agent-time is the forecast one (``SortieState.forecast``): each agent
        deposits only while airborne, and its ways out and home deposit outside the holes, so an agent in a
        hole adds η_i per step over the mean of its airborne steps less those legs, and the deposit count
        at the window's end is the ``M`` made so far plus every agent's forecast airborne steps."""
        if T is None:
            T = min(max(self.window, int(self.window_fraction * k)), self.K - k)
        T = max(1, int(T))
        if self.sorties is None:
            return self.qp.solve(Z, T, self.N * (k + T + 1))
        air, over = self.sorties.forecast(k, k + T)
        M = self.N * (k + 1) if M is None else float(M)
        return self.qp.solve(Z, max(float(np.mean(air - over)), 1.0), M + float(air.sum()))

    def first_hole(self, ledger, positions: np.ndarray) -> np.ndarray:
        from scipy.optimize import linear_sum_assignment

        reach = agent_holes(self.grid, positions)
        if not reach.all():   # agents grouped by the holes they reach: each class its own slots and floaters
            rows, self.agent_class, counts = np.unique(reach, axis=0, return_inverse=True, return_counts=True)
            self.agent_class = np.asarray(self.agent_class, dtype=np.int64).ravel()
            self.qp = AllocationQP(self.qp.t, self.qp.eta, self.N, classes=(rows, counts))
        r = self.allocation(ledger.hole_masses() * ledger.M, 0, T=self.K, M=ledger.M)
        self.base = np.zeros(self.grid.n_holes, dtype=np.int64)
        self.floaters, self.floater_class = [], []
        holes = np.empty(self.N, dtype=np.int64)
        for c, x in enumerate(self.qp.by_class if not self.qp.trivial else [r]):
            base, floaters = time_share(x, self.grid.means)
            self.base += base
            self.floaters += floaters
            self.floater_class += [c] * len(floaters)
            slots = np.concatenate([np.repeat(np.arange(1, self.grid.n_holes + 1), base),
                                    np.array([fl[0] for fl in floaters], dtype=np.int64)]).astype(np.int64)
            members = np.flatnonzero(self.agent_class == c)
            cost = np.linalg.norm(positions[members][:, None, :] - self.grid.means[slots - 1][None, :, :], axis=2)
            if np.ndim(self.v_max) == 1:   # a mixed team: matched by transit steps at each agent's v_max
                cost = cost / np.asarray(self.v_max, dtype=float)[members][:, None]
            rows, cols = linear_sum_assignment(cost)
            holes[members[rows]] = slots[cols]
        self.at = [fl[0] for fl in self.floaters]
        self.passes = [1] * self.N
        self.allocations.append({"k": 0, "r": [float(x) for x in r], "base": [int(x) for x in self.base],
                                 "floaters": [list(fl) for fl in self.floaters]})
        return holes

    def decide(self, k: int, ledger, tracker) -> dict[int, Departure]:
        """``{agent: Departure}`` at step k: the plan's moves, through the look-ahead where it is active."""
        if self.look_ahead.active:
            return self.look_ahead.decide(self, k, ledger, tracker)
        return self.plan(k, ledger, tracker)

    def state(self) -> tuple:
        """What ``plan`` changes (the floaters' holes, the passes, the last event, the agents sweeping),
        for ``restore``."""
        return (tuple(self.at), tuple(self.passes), self._events, self._last, len(self.allocations),
                tuple(self._sweeping.items()))

    def restore(self, state: tuple) -> None:
        """Back to ``state`` (of ``state()``): a plan the look-ahead held is undone."""
        at, passes, self._events, self._last, n, sweeping = state
        self.at, self.passes, self._sweeping = list(at), list(passes), dict(sweeping)
        del self.allocations[n:]

    def plain(self, state: tuple) -> "PlannedSplitSchedule":
        """A copy of this plan at ``state``, without the look-ahead, with its own fresh allocation QP (so
        the run's solver and its warm start are never touched by a simulation), recording nothing."""
        import copy

        from .split_rollout import SplitLookAhead, SplitLookAheadSettings

        new = copy.copy(self)
        new.qp = self.qp.fresh()
        new.look_ahead = SplitLookAhead(SplitLookAheadSettings(rollout=False), self.K)
        new.allocations = []
        new.restore(state[:4] + (0,) + state[5:])
        return new

    def plan(self, k: int, ledger, tracker) -> dict[int, Departure]:
        """The plan's own moves at step k (see the class docstring); records the allocation."""
        targets, in_hole = tracker.target, tracker.in_hole
        event = (tuple(targets), tuple(in_hole))
        if (not self.floaters and self.sweeper is None) or k == 0 or (
                event == self._events and k - self._last < self.replan_every):
            return {}
        self._events, self._last = event, k
        Z = ledger.hole_masses() * ledger.M            # deposits each hole holds
        band = self.hysteresis * math.sqrt(k)
        if not self.floaters:
            return self._sweeps(k, ledger, tracker, {}, Z, band)
        r = self.allocation(Z, k, M=ledger.M)
        m = self.grid.n_holes
        have = np.bincount(targets, minlength=m + 1)[1:].astype(float)
        surplus = Z - self.grid.hole_target * ledger.M * self.fill_level(Z, ledger.M)   # over each hole's share
        leaves: dict[int, Departure] = {}
        for f, holes in enumerate(self.floaters):
            A = self.at[f]
            if len(holes) < 2 or surplus[A - 1] < band:
                continue
            wanting = [h for h in holes if h != A and surplus[h - 1] < 0.0]
            if not wanting:
                continue
            B = max(wanting, key=lambda h: (r[h - 1] - have[h - 1], -h))
            carrier = self._carrier(k, tracker, A, leaves, self.floater_class[f] if self.floater_class else 0)
            if carrier is None:
                continue
            j, capped = carrier
            leaves[j] = Departure(B, self.passes[j] // m, capped=capped)
            self.passes[j] += 1
            self.at[f] = B
            have[A - 1] -= 1
            have[B - 1] += 1
        if leaves:
            self.allocations.append({"k": k, "r": [float(x) for x in r],
                                     "moves": [[j, d.hole] for j, d in leaves.items()]})
        if self.sweeper is not None:
            leaves = self._sweeps(k, ledger, tracker, leaves, Z, band)
        return leaves

    def _sweeps(self, k: int, ledger, tracker, leaves: dict, Z: np.ndarray, band: float) -> dict:
        """``leaves`` and at most one sweep of Ω1 begun at step k (``schedule.sweeps``): while Ω1 holds
        ``hysteresis``·√k deposits less than its share t_0·M of ρ*, an agent of the hole most over its
        own share t_A·M (by at least as much) that may leave (arrived; its Theorem 1 bound holds in
        theorem1 mode, or the dwell cap) flies a sweep of at most ``sweep_max`` steps and returns to that
        hole; every agent may be on one at once (on sar_map, one at a time gave ΣV 2,688 against 2,675).
        ``Z``: the deposits each hole holds, ``band`` = hysteresis·√k (the replan's)."""
        M = ledger.M
        short = self.t_omega1 * M - (M - float(Z.sum()))      # Ω1's deficit of deposits
        # an agent sweeps from its departure until it is back in its hole
        self._sweeping = {j: A for j, A in self._sweeping.items()
                          if not (tracker.agents[j].all_arrived and int(tracker.agents[j].target) == A)}
        if short <= band:
            return leaves
        over = (Z - self.grid.hole_target * M) / np.maximum(self.grid.hole_target * M, 1e-300)
        best = None
        for j, t in enumerate(tracker.agents):
            if j in leaves or j in self._sweeping or not t.all_arrived:
                continue
            A = int(t.target)
            if Z[A - 1] - self.grid.hole_target[A - 1] * M < band:
                continue
            may, capped = self._may_leave(t, k)
            if may:
                key = (-over[A - 1], capped, t.team_arrive, j)
                if best is None or key < best[0]:
                    best = (key, j, A, capped)
        if best is None:
            return leaves
        _, j, A, capped = best
        sweeper, back, v, most = self.sweeper, self.grid.means[A - 1], self._agent_v(j), min(self.sweep_max, int(short))

        def via(ledger, position):   # the route from where the agent is when it leaves (``Mission.advance``)
            return sweeper.route(ledger, position, back, v, max_steps=most)

        leaves = dict(leaves)
        leaves[j] = Departure(A, self.passes[j] // self.grid.n_holes, capped=capped, via=via)
        self.passes[j] += 1
        self._sweeping[j] = A
        self.allocations.append({"k": k, "sweep": [j, A]})
        return leaves

    def _agent_v(self, j: int) -> float:
        """Agent j's v_max (grid units / step)."""
        return float(self.v_max) if np.ndim(self.v_max) == 0 else float(np.asarray(self.v_max)[j])

    def fill_level(self, Z: np.ndarray, M: float) -> float:
        """λ ≥ 1: the holes' share of ρ* scaled up to what they jointly hold, when they hold more than
        their share Σt_i of the M deposits. Where ρ* has mass outside every hole that the in-hole motion
        does not reach (a raster's background: sar_map's holes hold 80 % of ρ*), every hole ends over its
        share t_i·M; measured against t_i·M alone no hole is ever below it and the floaters never move
        (issue 36). Against λ·t_i·M the holes are compared with each other, as the QP's allocation does."""
        held, share = float(np.sum(Z)), float(self.grid.hole_target.sum()) * M
        return max(1.0, held / share) if share > 0.0 else 1.0

    def _carrier(self, k: int, tracker, hole: int, taken, cls: int = 0) -> tuple[int, bool] | None:
        """(agent, capped) to carry a floater's move out of ``hole``: of the agents there of the floater's
        class ``cls`` (they reach its holes) that may leave (arrived; Theorem 1's bound holds in theorem1
        mode, or the dwell cap), the one there longest."""
        best = None
        for j, t in enumerate(tracker.agents):
            if j in taken or t.target != hole or not t.all_arrived or (
                    self.agent_class is not None and self.agent_class[j] != cls):
                continue
            may, capped = self._may_leave(t, k)
            if may:
                key = (capped, t.team_arrive, j)
                if best is None or key < best[0]:
                    best = (key, (j, capped))
        return None if best is None else best[1]

    def _may_leave(self, t, k: int) -> tuple[bool, bool]:
        """(may, capped): whether the arrived agent of tracker ``t`` may leave its hole at step k — free
        mode, or its Theorem 1 bound holds, or (``capped``) it has dwelt ``max_dwell`` steps."""
        free = self.mode == "free" or t.theorem1_holds(k)
        capped = not free and k - t.team_arrive + 1 >= self.max_dwell
        return free or capped, capped

    def stats(self) -> dict:
        return {"plan_split_base": [int(x) for x in self.base], "plan_split_floaters": self.floaters,
                "plan_split_solves": self.qp.solves, "plan_split_moves": sum(self.passes) - self.N,
                "plan_split_sweeps": sum(1 for a in self.allocations if "sweep" in a),
                "plan_mode": self.mode, **self.look_ahead.stats()}


# ---------------------------------------------------------------------------------------------
# ``ergoplan plan --split on``: the planned split decided on the region-mass model, per agent
# ---------------------------------------------------------------------------------------------
class _ModelLedger:
    """The region-mass model in the ledger's place: deposits Z_i per hole (an in-hole deposit lands in
    its hole with share η_i, the rest, and every transit deposit, in Ω_1)."""

    def __init__(self, hole_target: np.ndarray):
        self.target = np.asarray(hole_target, dtype=float)
        self.Z = np.zeros(len(self.target))
        self.M = 0.0

    def hole_masses(self) -> np.ndarray:
        return self.Z / self.M

    def omega2_mass(self) -> float:
        return float(self.Z.sum() / self.M)

class _ModelAgent:
    """One agent's visit on the model, with the tracker's interface the schedule reads."""

    def __init__(self, hole: int, start: int, transit: int, a: float):
        self.target, self.start, self.transit, self.a = hole, start, int(transit), a
        self.team_arrive = start + self.transit + 1 if start > 0 else self.transit   # first step inside
        self._k = start

    @property
    def all_arrived(self) -> bool:
        return self._k >= self.team_arrive

    def at(self, k: int) -> "_ModelAgent":
        self._k = k
        return self

    def bound(self) -> float:
        h = self.transit
        return 0.0 if h <= 0 else (math.inf if self.a >= 1 else self.a / (1 - self.a) * h)

    def theorem1_holds(self, k: int) -> bool:
        return k >= self.team_arrive and (k - self.team_arrive + 1) > self.bound()


class _ModelTracker:
    def __init__(self, agents: list[_ModelAgent]):
        self.agents = agents

    @property
    def target(self) -> np.ndarray:
        return np.array([a.target for a in self.agents], dtype=np.int64)

    @property
    def in_hole(self) -> np.ndarray:
        return np.array([a.all_arrived for a in self.agents])


def solve_split_plan(problem, grid, n_agents: int, steps: int, mode: str = "theorem1") -> dict:
    """The planned split decided up front on the region-mass model: every agent's visits (hole, start,
    arrive, depart, transit h, dwell h′, a, Theorem 1's bound and verdict), and the model's V_integral
    (Σ_k of the region lower bound Σ_r |mass_r(ρ_k) − mass_r(ρ*)|). The decisions are the executor's own
    (``PlannedSplitSchedule``); transit takes the steps straight from the hole left (or the start) to the
    next hole at the agent's own v_max_j (``plan.model.transit_deposits``), so that a mixed team's h and
    Theorem 1's bound are each agent's own steps. The executed run re-solves from the measured ledger at
    every event instead, and on a map sweeps Ω1 (``schedule.sweeps``), which this model does not plan."""
    from .plan.model import transit_deposits

    v_maxes, starts = problem.agents.v_max_of(n_agents), problem.starts(n_agents)
    # the model has no ground to sweep (Ω1 is one number in it): the run's sweeps of Ω1 are not planned here
    sched = PlannedSplitSchedule.from_problem(problem, grid, n_agents, steps, mode=mode, sweeps=False)
    m = grid.n_holes

    def transit(point, hole: int, j: int) -> int:
        return int(round(transit_deposits(np.asarray(point)[None], grid.means[hole - 1],
                                          grid.hole_inv_cov[hole - 1], grid.radius, float(v_maxes[j]))))

    model = _ModelLedger(grid.hole_target)
    model.M = float(n_agents)
    first = sched.first_hole(_FirstLedger(grid), starts)
    agents = [_ModelAgent(int(h), 0, transit(starts[j], int(h), j), 0.0) for j, h in enumerate(first)]
    visits: list[dict] = []
    t_region = grid.hole_target
    t_omega1 = 1.0 - float(t_region.sum())
    eta = sched.qp.eta
    V_sum = 0.0
    for k in range(steps + 1):
        tracker = _ModelTracker([a.at(k) for a in agents])
        if k > 0:
            for a in agents:   # deposits of step k
                if a.all_arrived:
                    model.Z[a.target - 1] += eta[a.target - 1]
            model.M += n_agents
        masses = model.Z / model.M
        V_sum += float(np.abs(masses - t_region).sum() + abs(1.0 - masses.sum() - t_omega1))
        if k == steps:
            break
        for j, dep in sched.decide(k, model, tracker).items():
            a = agents[j]
            visits.append(_model_visit(j, a, k))
            agents[j] = _ModelAgent(dep.hole, k, transit(grid.means[a.target - 1], dep.hole, j), model.omega2_mass())
    visits += [_model_visit(j, a, None) for j, a in enumerate(agents)]
    visits.sort(key=lambda v: (v["start"], v["agent"]))
    return {"mode": mode, "split": True, "steps": int(steps), "agents": int(n_agents),
            "first_holes": [int(h) for h in first], "visits": visits,
            "allocations": sched.allocations, "predicted_V_integral": V_sum,
            "solver": {"name": "osqp", "solves": sched.qp.solves},
            "model": "region-mass (Omega_1 and each hole), per agent; V_integral predicted as the sum over k "
                     "of the region lower bound on V_k"}


class _FirstLedger:
    """Step 0 on the model: the starts' deposits counted in no hole (the allocation then follows ρ*)."""

    def __init__(self, grid):
        self.M = 0.0
        self.grid = grid

    def hole_masses(self) -> np.ndarray:
        return np.zeros(self.grid.n_holes)


def _model_visit(j: int, a: _ModelAgent, depart: int | None) -> dict:
    complete = depart is not None
    dwell = max(0, (depart if complete else a._k) - a.team_arrive + 1)
    bound = a.bound()
    return {"agent": j, "hole": a.target, "start": a.start, "arrive": a.team_arrive, "depart": depart,
            "transit_steps": a.transit, "dwell_steps": dwell, "a": a.a,
            "theorem1_bound": None if math.isinf(bound) else bound,
            "theorem1_ok": bool(dwell > bound), "complete": complete}
