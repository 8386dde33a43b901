"""MPCMotion: the team MPC's per-step driver — the far-transit shortcut, the initial guesses (shifted plan,
best single step, deficit seed), one solve, the paper's law as the fallback, the step guard, stats.

With no-go zones (``grid.zones``) every initial guess is first made free (each stage's step clipped to
the zones) and the NLP carries the zones' half-planes for that guess (``nlp.zone_planes``); a solve whose
first step breaks them is not taken. Every step this motion returns is still checked against the exact
zones: ``mpc_zone_clips`` counts the steps of agents in their hole that end in or cross one — the
steps the simulator's clip shortens (an agent in transit walks the free path instead).

A mixed team: every agent's step is bounded by its own v_max (the NLP's speed rows and boxes, the guard,
the straight transit, the best-step lattice, the seed's travel); the cost model's deposits are those of
the first start's Σ^R (``agents.mass_cov``'s first entry, ``Grid.mass_inv_cov``), a prediction only —
the ledger deposits each agent's own kernel and scores the run.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ...density.search import sweep_widths
from ...options import SHAVES_BEFORE_DOUBLING
from ..paper import PaperMotion
from .config import MPCConfig
from .cost import LocalModels, SearchModels, best_steps, seed_plan
from .nlp import TeamNLP, ZonePieces, zone_planes

#: constraint violation accepted from the solver, relative to v_max (then clipped onto the limits).
_VIOLATION_TOL = 1e-3
#: convex zone pieces constrained per agent and stage (the nearest ones within the trust radius)
_ZONE_SLOTS = 2
#: The POS objective's plateau: a planned stage finding less than this share of a fresh sweep at the
#: peak density (c̃_pos above −this) calls for the seed, as a deposit into surplus does for the ergodic one.
_POS_PLATEAU = 0.05
#: the MPCConfig fields a run's summary reports (``MPCMotion.settings``; the split MPC: its first group's)
_SETTINGS = ("horizon", "solver", "objective", "solve_every", "best_every_step", "max_iter", "warm_iter")


class MPCMotion:
    """``step(ledger, positions, in_hole, target)`` by the team MPC; the paper's ``law`` when it fails.

    Options: solver ("ipopt" | "sqp"), max_iter, warm_iter and polish (default: 1 and off, with no-go zones
    max_iter and on), best_every_step (default on; off, the best single step only where the seed is tried or
    there is no shifted plan: about half the time, Σ V +0.7 % for greedy + MPC, docs/mpc.md), trust_radius
    (grid units, default 2σ of Σ^R),
    seed_every, solve_every (default 1; 2: a solve every other step, the plan flown open loop between —
    about 40 % less time, Σ V +0.5 % for greedy + MPC, docs/mpc.md; on a mixture the loop sets both for the
    planned schedule's whole team, ``sim.loop.PLANNED_WHOLE_TEAM_MPC``, and solve_every with warm_iter = 3 for
    greedy's, ``GREEDY_WHOLE_TEAM_MPC``), shortcut (see MPCConfig); ``v_max``
    (n_agents,): the agents' own speed limits (a split group of a mixed team), default the first n_agents
    starts'.
    """

    name = "mpc"
    stateful = True   # warm starts and look-ahead memory: a Mission with this motion cannot be cloned

    def __init__(self, problem, grid, n_agents: int, law: str = "combined", *, solver: str = "sqp",
                 max_iter: int | None = None, warm_iter: int | None = None, polish: bool | None = None,
                 best_every_step: bool = True, trust_radius: float | None = None, seed_every: int = 10,
                 solve_every: int = 1, shortcut: bool = True, lookahead: bool = True, nlps: dict | None = None,
                 v_max=None, hole_edge: bool = False):
        s = problem.mpc
        self.grid = grid
        self.N = int(n_agents)
        vs = problem.agents.v_max_of(self.N) if v_max is None else np.asarray(v_max, dtype=float)
        #: (N, 1) each agent's v_max when they differ (a mixed team), else None: ``v_max`` is everyone's
        self.v_maxes = None if np.all(vs == vs[0]) else vs[:, None]
        self.v_max = float(problem.agents.v_max) if v_max is None and self.v_maxes is None else float(vs.min())
        self.mass_cov = np.array(problem.agents.mass_cov, dtype=float)
        sigma = math.sqrt(np.linalg.eigvalsh(self.mass_cov).max())
        if max_iter is None:
            max_iter = 3 if solver == "sqp" else 30
        self.zones = getattr(grid, "zones", None)       # maps.zones.Zones or None
        # the iteration schedule (MPCConfig): one SQP iteration after the shifted warm start, no polishing —
        # but with no-go zones, whose half-planes are re-linearised at every guess, the warm start is not
        # near enough: there every solve runs max_iter iterations, polished (measured, docs/mpc.md)
        if warm_iter is None:
            warm_iter = 1 if self.zones is None else max_iter
        if polish is None:
            polish = self.zones is not None
        self._pieces = None
        self.leash = None                               # maps.zones.Leash: the way back round a zone
        zone = {}
        if self.zones is not None:
            from ...maps.zones import Leash, convex_pieces
            self._pieces = ZonePieces(convex_pieces(self.zones))
            self.leash = Leash(self.zones, grid, vs if self.v_maxes is not None else float(vs.min()))
            # clear of the zone by more than the solver's accepted violation (_VIOLATION_TOL·v_max)
            zone = dict(zone_slots=_ZONE_SLOTS,
                        zone_margin=max(0.05 * grid.resolution, 4.0 * _VIOLATION_TOL * self.v_max))
        self.cfg = MPCConfig(horizon=s.horizon, separation=s.separation, control_weight=s.control_weight,
                             trust_radius=2.0 * sigma if trust_radius is None else float(trust_radius),
                             seed_radius=s.window, solver=solver, max_iter=int(max_iter),
                             warm_iter=int(warm_iter), polish=bool(polish), best_every_step=bool(best_every_step),
                             seed_every=int(seed_every), solve_every=int(solve_every), shortcut=bool(shortcut),
                             lookahead=bool(lookahead), objective=s.objective, **zone)
        self.fallback = PaperMotion(grid, self.v_max if self.v_maxes is None else self.v_maxes[:, 0], law)
        if self.cfg.objective == "pos":
            # one full-speed sweep's area, W·v_max (the first start's W and the team's v_max: like the
            # ergodic cost model, one kernel for the team)
            self.models = SearchModels(grid, self.mass_cov, float(sweep_widths(problem, 1)[0]) * self.v_max)
        else:
            self.models = LocalModels(grid, self.mass_cov)
        # the widest deposit window (cells), the reach of a deposit: a mixed team's widest kernel
        kw = getattr(grid, "kernel_window", None)
        self._widest = max(grid.window) if kw is None or len(kw) == 1 else int(np.max(kw))
        covs = np.linalg.inv(grid.hole_inv_cov)
        self._enclosing = np.array([grid.radius * math.sqrt(np.linalg.eigvalsh(c).max()) for c in covs])
        #: ``hole_edge`` on a map's holes (masks; the planned split's agents when they sweep Ω1): the
        #: transit term reads each agent's own nearest hole cell, within ``_edge_radius`` (the trust radius
        #: and one σ of Σ^R: where a deposit still lands half in the hole), instead of the circle enclosing
        #: the hole — a raster hole's circle (a valley's, a ridge's) holds much of Ω1, which the agents
        #: then roam, filling the cells round the hole's edge again and again (issue 36). Off, the agents
        #: serve Ω1 so, which is better than nothing where nobody sweeps it: greedy + MPC on sar_map at
        #: K = 2,000 Σ V 1,864.5 off, 2,210.0 on. None: off or a mixture.
        mask = getattr(grid, "hole_kind", "") == "mask"
        self._nearest: dict[int, np.ndarray] | None = {} if hole_edge and mask else None
        self._edge_radius = self.cfg.trust_radius + sigma
        self._useless = 1.0 - 1e-9 if self.cfg.objective == "ergodic" else 0.0
        self._nlp: TeamNLP | None = None
        self._nlps = nlps          # built TeamNLPs by team size, shared with motions of the same settings
        self._warm = None          # (w, lam_x, lam_g) of the last accepted solve
        #: the last solve's plan while it is flown open loop (``_open_loop``; its target is ``_warm_target``):
        #: (u (H, N, 2), the stage next, the in-hole mask, the positions the last step left) or None
        self._open = None
        self._warm_target = 0
        self._target = 0
        self._left: dict[int, int] = {}       # step at which the team last left each hole
        self._absence: dict[int, int] = {}    # steps between the last departure from and the return to a hole
        self._since_seed = 0
        self._lattices: dict[int, np.ndarray] = {}
        #: cell offsets of the best-step lattice: stride ≈ v_max/5, out to v_max + one cell
        fastest = self.v_max if self.v_maxes is None else float(self.v_maxes.max())   # the disc holds the fastest's
        stride = max(1, int(round(fastest / (5.0 * grid.resolution))))
        reach = int(math.ceil(fastest / grid.resolution)) + 1
        off = np.arange(-(reach // stride) * stride, reach + 1, stride)
        self._disc = np.stack(np.meshgrid(off, off, indexing="ij"), axis=-1).reshape(-1, 2)
        #: N(d; 0, 2Σ^R) = n2_0·exp(−½dᵀ n2_inv d): the overlap of two deposits d apart
        self._n2_inv = np.linalg.inv(2.0 * self.mass_cov)
        self._n2_0 = 1.0 / (2.0 * math.pi * math.sqrt(np.linalg.det(2.0 * self.mass_cov)))
        self.guesses = [0, 0, 0]     # chosen initial guesses: shifted, best step, seed
        self.seed_valued = np.zeros(2, dtype=np.int64)   # the seed's lattice cells valued, its valuations
        self.builds = self.solves = self.resolves = self.fallbacks = self.transit_steps = 0
        self.open_loop_steps = 0              # steps flown on the last solve's plan (``solve_every`` > 1)
        self.clipped = 0
        self.zone_clips = 0                   # agent-steps in the hole that still end in or cross a zone
        self.fallback_steps: list[int] = []   # ledger step k of each fallback (its move is positions[k+1])
        self.solve_ms: list[float] = []
        self.statuses: dict[str, int] = {}

    # -- the one entry point ------------------------------------------------------------------------
    def step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target: int) -> np.ndarray:
        """Next (N, 2) positions; no agent moves more than v_max."""
        new = self._step(ledger, positions, in_hole, target)
        if self.leash is not None:   # an agent of the hole cut off from it by a zone walks back
            walked = self.leash.step(np.asarray(positions, float), new, in_hole, target)
            if walked is not new:
                self._warm = None
                new = self._guard(np.asarray(positions, float), walked)
        if self.zones is not None:
            held = np.asarray(in_hole, dtype=bool)
            if held.any():
                self.zone_clips += int(self.zones.segments_blocked(np.asarray(positions, float)[held],
                                                                   new[held]).sum())
        return new

    def _step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target: int) -> np.ndarray:
        x0 = np.asarray(positions, dtype=float)
        mean = self.grid.means[target - 1]
        if target != self._target:                       # the hole's absence, for the look-ahead
            if self._target:
                self._left[self._target] = ledger.k
            if target in self._left:
                self._absence[target] = ledger.k - self._left[target]
            self._target = target
        if self._open is not None:
            new = self._open_loop(x0, in_hole, target)
            if new is not None:
                return new
        if self.cfg.shortcut and self._far_transit(x0, mean):
            self.transit_steps += 1
            self._warm = None
            return self._guard(x0, self._straight(x0, mean))
        nlp = self._solver()
        radius = self._enclosing[target - 1]
        (p, w0, lx0, lg0), shifted = self._initial_guess(nlp, ledger, x0, mean, radius, in_hole, target)
        t0 = time.perf_counter()
        w, lam_x, lam_g, ok, status = nlp.solve(p, w0, lx0, lg0, warm=shifted)
        good = ok and bool(np.all(np.isfinite(w)))
        violation = nlp.violation(w, x0, p) if good else math.inf
        if good and violation > _VIOLATION_TOL:
            # not converged far enough for the applied step (a cold start, typically): carry on once
            self.resolves += 1
            w, lam_x, lam_g, ok, status = nlp.solve(p, w, lam_x, lam_g)
            good = ok and bool(np.all(np.isfinite(w)))
            violation = nlp.violation(w, x0, p) if good else math.inf
        self.solve_ms.append(1e3 * (time.perf_counter() - t0))
        self.solves += 1
        self.statuses[status] = self.statuses.get(status, 0) + 1
        if good and violation <= _VIOLATION_TOL:
            self._warm, self._warm_target = (w, lam_x, lam_g), target
            u, _ = nlp.decode(w)
            new = self._guard(x0, x0 + u[0])
            if self.cfg.solve_every > 1:
                self._open = (u, 1, np.array(in_hole, dtype=bool), new)
            return new
        self.fallbacks += 1
        self.fallback_steps.append(ledger.k)
        self._warm = None
        return self._guard(x0, self.fallback.step(ledger, x0, in_hole, target))

    def _open_loop(self, x0: np.ndarray, in_hole: np.ndarray, target: int) -> np.ndarray | None:
        """The next step on the last solve's plan, open loop (``MPCConfig.solve_every``): x0 + its next
        control, through the guard; the warm start shifted with it, so the next solve starts from the plan's
        stage it has reached. None — solve now — once ``solve_every`` steps have flown since the solve, or
        when the target, the agents in the hole or the warm start (gone after a walk back round a zone)
        changed, or the agents are not where the last step left them."""
        u, stage, held, left = self._open
        self._open = None
        # the plan's target is the warm start's: both are set by the accepted solve that set ``_open``
        if (stage >= self.cfg.solve_every or self._warm is None or self._warm_target != target
                or not np.array_equal(held, np.asarray(in_hole, dtype=bool)) or not np.array_equal(x0, left)):
            return None
        new = self._guard(x0, x0 + u[stage])
        self._warm = self._nlp.shift(*self._warm)
        self.open_loop_steps += 1
        self._open = (u, stage + 1, held, new)
        return new

    def stats(self) -> dict:
        ms = np.array(self.solve_ms)   # no solve at all (a run of transit steps only): null in summary.json
        out = {"mpc_solve_ms_median": float(np.median(ms)) if ms.size else None,
               "mpc_solve_ms_p95": float(np.percentile(ms, 95)) if ms.size else None,
               "mpc_fallbacks": self.fallbacks, "mpc_builds": self.builds, "mpc_solves": self.solves,
               "mpc_resolves": self.resolves, "mpc_open_loop_steps": self.open_loop_steps,
               "mpc_transit_steps": self.transit_steps, "mpc_guess_shifted": self.guesses[0],
               "mpc_guess_best_step": self.guesses[1], "mpc_guess_seed": self.guesses[2],
               "mpc_clipped": self.clipped, **self.settings(),
               "mpc_statuses": dict(self.statuses),
               # "compiled" or "loaded" (from the cache), or "interpreted: <why>"; None: no solve built
               "mpc_jit": None if self._nlp is None else self._nlp.jit}
        if self.zones is not None:
            out["mpc_zone_clips"] = self.zone_clips
            out["mpc_leash_walks"], out["mpc_leash_steps"] = self.leash_walks, self.leash_steps
        return out

    def settings(self) -> dict:
        """summary.json's ``mpc_<name>`` of each of the settings a run flew (``_SETTINGS``)."""
        return {f"mpc_{name}": getattr(self.cfg, name) for name in _SETTINGS}

    @property
    def leash_walks(self) -> int:
        """Walks back round a zone begun (``maps.zones.Leash``)."""
        return 0 if self.leash is None else self.leash.walks

    @property
    def leash_steps(self) -> int:
        """Agent-steps walked back round a zone."""
        return 0 if self.leash is None else self.leash.steps

    # -- pieces ---------------------------------------------------------------------------------------
    def _solver(self) -> TeamNLP:
        if self._nlp is None:
            # a split group: another of its size (and, in a mixed team, its agents' speeds) built it
            key = self.N if self.v_maxes is None else (self.N, tuple(self.v_maxes[:, 0]))
            if self._nlps is not None and key in self._nlps:
                self._nlp = self._nlps[key].fork()
            else:
                g = self.grid
                v = self.v_max if self.v_maxes is None else self.v_maxes[:, 0]
                self._nlp = TeamNLP(self.cfg, self.N, v, g.resolution, g.lower, g.upper, self.mass_cov,
                                    agent_holes=self._nearest is not None)
                self.builds += 1
                if self._nlps is not None:
                    self._nlps[key] = self._nlp
        return self._nlp

    def _nearest_cells(self, target: int, points: np.ndarray) -> np.ndarray:
        """(N, 2): the centre of hole ``target``'s cell nearest to each of ``points`` (N, 2) (a map's hole)."""
        near = self._nearest.get(target)
        g = self.grid
        if near is None:
            from scipy.ndimage import distance_transform_edt

            mask = g.hole_mask_2d(target)
            _, idx = distance_transform_edt(~mask, return_indices=True)
            xs, ys = g.centres()
            near = self._nearest[target] = np.stack([xs[idx[0]], ys[idx[1]]], axis=-1)   # (nx, ny, 2)
        q = g.cell_index(points)
        return near[q[:, 0], q[:, 1]]

    def _far_transit(self, x0: np.ndarray, mean: np.ndarray) -> bool:
        """Every agent further than (H + 1)·v_max + the enclosing radius + the deposit reach from the hole."""
        g = self.grid
        fastest = self.v_max if self.v_maxes is None else float(self.v_maxes.max())
        reach = ((self.cfg.horizon + 1) * fastest + self._enclosing.max()
                 + (self._widest + 1) * g.resolution + self.cfg.trust_radius)
        if not np.all(np.linalg.norm(x0 - mean, axis=1) > reach):
            return False
        if self.cfg.separation > 0 and self.N > 1:
            nxt = self._straight(x0, mean)
            d = np.linalg.norm(nxt[:, None] - nxt[None], axis=2) + np.eye(self.N) * 1e300
            return bool(d.min() >= self.cfg.separation)
        return True

    def _straight(self, x0: np.ndarray, mean: np.ndarray, v=None) -> np.ndarray:
        """x0 (n, 2) one step straight at ``mean``, at most v_max (``v`` (n, 1): these agents' own; default
        the team's)."""
        d = mean - x0
        dist = np.linalg.norm(d, axis=1, keepdims=True)
        if v is None:
            v = self.v_max if self.v_maxes is None else self.v_maxes
        return x0 + np.minimum(v, dist) * d / np.maximum(dist, 1e-300)

    def _guard(self, x0: np.ndarray, new: np.ndarray) -> np.ndarray:
        """Clip to the domain, then make sure no step is longer than (each agent's) v_max in floating point."""
        g = self.grid
        new = np.minimum(np.maximum(new, g.lower), g.upper)
        step = new - x0
        norm = np.linalg.norm(step, axis=1)
        v = self.v_max if getattr(self, "v_maxes", None) is None else self.v_maxes[:, 0]
        over = norm > v
        if over.any():
            self.clipped += int(over.sum())
            step[over] *= ((v if np.ndim(v) == 0 else v[over]) / norm[over])[:, None]
            new = x0 + step
            shave, shaves = 1e-12, 0
            while np.any(np.linalg.norm(new - x0, axis=1) > v):   # rounding: shave a hair
                step *= 1.0 - shave
                new = x0 + step
                shaves += 1
                if shaves >= SHAVES_BEFORE_DOUBLING:   # an ulp of x0 may be a large share of a tiny v_max
                    shave = min(2.0 * shave, 0.5)
        return new

    def _initial_guess(self, nlp: TeamNLP, ledger, x0, mean, radius, in_hole, target):
        """Parameters and initial guess, the models taken at the guess: the lowest objective among the
        shifted previous solution, the best single step (then hold) and the deficit seed. The seed and —
        unless ``best_every_step`` tries it at every solve — the best step are tried when there is no
        previous solution, when it deposits into surplus (c̃ > 0: an agent may sit on a plateau its local
        model cannot see past), or every ``seed_every`` steps; else the shifted solution is the guess.
        Returns (p, w, lam_x, lam_g) of the chosen guess and whether it is the shifted solution (a warm
        start: fewer solver iterations)."""
        counts, weights = self._counts(ledger, target)
        candidates = []

        def add(w, lx, lg):
            planes = None
            if self.cfg.objective == "pos":
                w = self._coast(nlp, x0, w)
            if self.zones is not None:
                w = self._free_guess(nlp, x0, w)
            _, x = nlp.decode(w)
            if self.zones is not None:
                planes = zone_planes(x0, x, self._pieces, self.cfg.zone_slots, self.cfg.trust_radius,
                                     self.cfg.zone_margin)
            models = self.models(ledger, x, counts, weights)
            if self._nearest is not None:   # each agent's nearest hole cell to where the guess ends
                hole_at, edge = self._nearest_cells(target, x[-1]), np.full(self.N, self._edge_radius)
                candidates.append((nlp.parameters(x0, models, x, hole_at, edge, planes), w, lx, lg))
            else:
                candidates.append((nlp.parameters(x0, models, x, mean, radius, planes), w, lx, lg))
            return models

        zeros = (np.zeros(nlp.n_w), np.zeros(nlp.n_g))
        seed = True
        if self._warm is not None and self._warm_target == target:
            models = add(*nlp.shift(*self._warm))
            self._since_seed += 1
            every = self.cfg.seed_every
            plateau = -_POS_PLATEAU if self.cfg.objective == "pos" else 0.0
            seed = models[:, 0].max() > plateau or bool(every and self._since_seed >= every)
        if seed or self.cfg.best_every_step:
            add(nlp.encode(*self._best_step(ledger, x0, in_hole, target, counts[0], weights)), *zeros)
        if seed:
            self._since_seed = 0
            add(nlp.encode(*self._seed(ledger, x0, in_hole, target, counts[0], weights)), *zeros)
        if len(candidates) == 1:     # the shifted solution alone: nothing to compare it with
            best = 0
        else:
            scores = [nlp.score(c[1], c[0]) for c in candidates]
            best = int(np.argmin(scores))
        warm = self._warm is not None and self._warm_target == target
        self.guesses[best if warm else best + 1] += 1
        return candidates[best], warm and best == 0

    def _coast(self, nlp: TeamNLP, x0: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The guess ``w`` with every stage that holds its position (after a first move) carrying on at
        the previous stage's velocity, within the domain: for the POS objective, under which a resting
        stage sweeps nothing and, its cost having no gradient at u = 0, would never leave its rest."""
        u, x = nlp.decode(w)
        g = self.grid
        still = np.linalg.norm(u, axis=2) <= 1e-9 * self.v_max
        if not still[1:].any():
            return w
        x, u = x.copy(), u.copy()
        for t in range(1, len(x)):
            held = np.flatnonzero(still[t])
            x[t, held] = np.minimum(np.maximum(x[t - 1, held] + u[t - 1, held], g.lower), g.upper)
            u[t] = x[t] - x[t - 1]
        return nlp.encode(u, x)

    def _free_guess(self, nlp: TeamNLP, x0: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The guess ``w`` with each stage's step shortened to just before the zones (stage by stage,
        from x_0), so that its steps miss every zone and the half-planes separate them."""
        u, x = nlp.decode(w)
        starts = np.concatenate([np.asarray(x0, float)[None], x[:-1]])
        if not self.zones.segments_blocked(starts.reshape(-1, 2), x.reshape(-1, 2)).any():
            return w          # every stage's step free as it is (the usual guess): one test for them all
        x = x.copy()
        prev = x0
        changed = False
        for t in range(len(x)):
            hit = self.zones.segments_blocked(prev, x[t])
            for j in np.flatnonzero(hit):
                x[t, j] = self.zones.clip(prev[j], x[t, j])
                changed = True
            prev = x[t]
        if not changed:
            return w
        return nlp.encode(x - np.concatenate([x0[None], x[:-1]]), x)

    def _best_step(self, ledger, x0: np.ndarray, in_hole: np.ndarray, target: int, counts, weights):
        """The best single step, then hold: each agent in the hole takes, among its position and the cell
        centres within v_max (a lattice of stride ≈ v_max/5), the point of lowest c̃ plus its overlap with
        the earlier agents' choices; an agent in transit steps straight at the hole. (u, x), (H, N, 2)."""
        H, g = self.cfg.horizon, self.grid
        mean = g.means[target - 1]
        first = self._straight(x0, mean)
        inside = np.flatnonzero(in_hole)
        if len(inside):
            here = self.models(ledger, x0[inside], np.broadcast_to(counts, (len(inside), len(counts))), weights)
            if self.v_maxes is None:
                count, pts, vals = self.models.on_discs(ledger, x0[inside], self._disc, self.v_max, counts, weights)
            else:   # each agent's own disc: the cells within its v_max
                parts = [self.models.on_discs(ledger, x0[[j]], self._disc, float(self.v_maxes[j, 0]), counts,
                                              weights) for j in inside]
                count = np.concatenate([q[0] for q in parts])
                pts = np.concatenate([q[1] for q in parts])
                vals = np.concatenate([q[2] for q in parts])
            best_steps(np.ascontiguousarray(x0, dtype=float), inside, here, count, pts, vals, self._n2_inv,
                       float(self._n2_0), self.cfg.objective == "pos", float(self.v_max ** 2), first)
        x = np.empty((H, self.N, 2))
        x[:] = first
        transit = ~np.asarray(in_hole, dtype=bool)
        if transit.any():                      # agents in transit keep heading at the hole
            for t in range(1, H):
                x[t, transit] = self._straight(x[t - 1, transit], mean,
                                               None if self.v_maxes is None else self.v_maxes[transit])
        return x - np.concatenate([x0[None], x[:-1]]), x

    def _counts(self, ledger, target: int) -> tuple[np.ndarray, np.ndarray]:
        """Counts (H·N, 3) and weights (3,) at which the horizon's deposits are valued (stage-major).

        Stage t's deposits land at M_t = M + N·t, N the whole team (this motion may steer a group of it). Without look-ahead that is the only count. With it, a
        deposit is valued over its memory until the hole's next visit, T steps on: the trapezoid average of
        the one-deposit change at M_t, M_t + NT/2, M_t + NT with the 1/M′ of V = Σ|e|dA/M′, normalised to
        unit weight. T is the hole's last absence (steps from the team's departure to its return), the
        mean over the other holes before its first return, and 0 — no look-ahead — before any."""
        team = ledger.n_agents   # every agent of the team deposits each step, also those of other holes
        M_t = ledger.M + team * np.arange(1, self.cfg.horizon + 1, dtype=float)
        if not self.cfg.lookahead:
            return np.repeat(M_t, self.N)[:, None], np.ones(1)
        seen = list(self._absence.values())
        dM = team * self._absence.get(target, float(np.mean(seen)) if seen else 0.0)
        grid = np.array([0.0, 0.5, 1.0]) * dM
        counts = np.repeat(M_t[:, None] + grid[None], self.N, axis=0)
        w = np.array([0.5, 1.0, 0.5]) * M_t[0] / (M_t[0] + grid)
        return counts, w / w.sum()

    def _seed_points(self, target: int) -> tuple[np.ndarray, np.ndarray]:
        """Candidate cells of the seed, (P,) flat indices and (P, 2) centres: a lattice of stride ≈ σ of Σ^R
        within ``seed_radius`` of the target hole's mean."""
        if target not in self._lattices:
            g = self.grid
            stride = max(1, int(round(math.sqrt(np.linalg.eigvalsh(self.mass_cov).min()) / g.resolution)))
            reach = self.cfg.seed_radius or self._enclosing[target - 1] + self._widest * g.resolution
            xs, ys = g.centres()
            mean = g.means[target - 1]
            IX, IY = np.meshgrid(np.arange(0, g.shape[0], stride), np.arange(0, g.shape[1], stride), indexing="ij")
            keep = np.hypot(xs[IX] - mean[0], ys[IY] - mean[1]) <= reach
            if not keep.any():
                cell = np.floor((mean - g.lower) / g.resolution).astype(np.int64)
                IX, IY, keep = cell[:1, None], cell[1:, None], np.ones((1, 1), bool)
            ix, iy = IX[keep], IY[keep]
            self._lattices[target] = (ix * g.shape[1] + iy, np.stack([xs[ix], ys[iy]], axis=1))
        return self._lattices[target]

    def _seed(self, ledger, x0: np.ndarray, in_hole: np.ndarray, target: int, counts, weights):
        """Each agent heads at ≤ v_max for the candidate cell of lowest horizon cost — travel counted +1 a
        step outside the hole and 0 inside, then the one-deposit change c̃ per step, earlier agents' stays
        adding their overlap terms — and stays there: (u, x) of shape (H, N, 2). With no cell of c̃ < 1
        an agent holds (in the hole) or heads for the hole's mean (in transit).

        One compiled call (``cost.seed_plan``). Cells are valued only where they could win, and the choice is
        the one of valuing
        every cell: a cell n < H steps away scores at least n·travel + (H − n)·floor (the models' lower
        bound of c̃; the stays' overlap terms only add), one no agent reaches within the horizon (n ≥ H from
        each) H·travel + 2(n − H) whatever its c̃, unless it is useless (no ρ* within reach: excluded).
        Each agent takes the least score, lowest index first, once it belongs to a valued cell: no cell
        unvalued can then beat or tie it before it. A hole's lattice holds up to tens of thousands of cells
        on a map, of which an agent in the hole needs those a step or two away. A cell valued late gets the
        earlier stays' overlap terms in the order they came, each dᵀA d summed as numpy's einsum sums it
        over the rows valued with it (``cost.overlap_quad``: pairwise on one or two rows)."""
        H, g = self.cfg.horizon, self.grid
        cells, pts = self._seed_points(target)
        floor = self.models.floor(weights)
        v = (np.full(self.N, self.v_max) if self.v_maxes is None
             else np.ascontiguousarray(self.v_maxes[:, 0], dtype=float))
        x = np.zeros((H, self.N, 2))
        search, S, rs, Ms, w, f_max, kernel_c, kernel_w = self.models.valuation(ledger, counts, weights)
        seed_plan(np.ascontiguousarray(x0, dtype=float), np.ascontiguousarray(in_hole, dtype=np.bool_), v, H,
                  np.ascontiguousarray(g.means[target - 1], dtype=float), cells, pts, float(floor),
                  float(self._useless), self._n2_inv, float(self._n2_0), search, S, rs, Ms, w, float(f_max),
                  int(g.shape[1]), int(g.shape[0]), int(g.window[0]), int(g.window[1]), kernel_c, kernel_w,
                  float(g.cell_area), x, self.seed_valued)
        u = x - np.concatenate([x0[None], x[:-1]])
        return u, x
