"""TeamNLP: the team MPC as one CasADi NLP, built once per run with everything that changes as parameters;
its solvers (sqpmethod + osqp, ipopt as the alternative and the backup), and the pure helpers that encode,
decode and shift solutions for warm starts, and that choose the no-go zones' half-planes.

No-go zones enter as hard LINEAR constraints, linearised per solve (``zone_planes``): the zones are cut
into convex pieces once (``maps.zones.convex_pieces``), and for each agent and stage t the nearest
pieces of the initial guess's step x̄_{t−1} → x̄_t each get a half-plane n·x ≥ c + margin that holds
the whole piece on its other side — the maximum-margin separator through the closest pair of points
(the signed distance's gradient), or the least-penetrating edge normal when the guess touches the
piece. Both ends of the step, x_{t−1} and x_t, are held on the free side of stage t's planes, so the
planned step itself (a segment) misses every constrained piece: a convex piece lies wholly behind a
line both ends clear. Why this form: linear rows are what sqpmethod + osqp solves fastest here (the
speed limit is the only non-linear constraint, MPC_NOTES.md), each QP iterate satisfies them exactly,
and they are parameters of the NLP built once — no rebuild, only the planes change. The trust region
(‖x_t − x̄_t‖ ≤ Δ) keeps every planned step within Δ of the guess's, so a piece further than Δ from the
guess's step cannot be reached and needs no slot; the guess itself is made free first (each stage
clipped to the zones) so that the separators exist. A signed-distance penalty would be smooth but
soft (it trades entry against cost); a full convex decomposition of the free space would need integer
choices. The simulator's clip stays the hard check behind it (``MPCMotion`` counts the steps it
still shortens).
"""
from __future__ import annotations

import copy
import math

import casadi as ca
import numpy as np

from ...io import sigint_held
from .config import MPCConfig
from .jit import compiled

#: ipopt statuses taken as an answer (the point is then checked for feasibility).
_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded",
             "Feasible_Point_Found"}
#: per-point model layout: c̃, ∂x, ∂y, ∂xx, ∂xy, ∂yy, then the same for W, then x̄ (2)
_MODEL = 14


class TeamNLP:
    """The team MPC as one CasADi NLP.

    Decision vector, stage-major: w = [u_1, x_1, …, u_H, x_H], each block (N, 2) flattened agent-major.
    Constraints per stage: dynamics (2N), speed (N), trust region (N), separation (N(N−1)/2); then, with
    K = ``cfg.zone_slots`` > 0, the zone rows n·x − c ≥ 0: stage t's K planes per agent on x_t
    (H·N·K rows, stage-major, agent, slot) and on x_{t−1} for t ≥ 1 ((H−1)·N·K rows).
    Parameters: x_0 (2N), per horizon point the 14-number model (stage-major, agent-minor), hole mean (2),
    the radius of the circle enclosing the hole (1), then the zone planes (H, N, K, 3) as (n_x, n_y, c).

    ``agent_holes`` (default off: the layout above, the NLP the MPC has always solved): each agent has
    a hole of its own, so agents bound for different holes can be steered in one NLP (the centralised
    alternative to ``split.SplitMPCMotion``'s one NLP per group; ``examples/bench_split_central.py``
    measures both). The hole part of p is then the holes' means (2N, agent-major: agent j's mean at
    2j, 2j+1), then their enclosing radii (N), then the planes as above; each agent's transit term
    reads its own hole. Everything else — the models, the separation pairs between all agents, the
    overlap terms between all horizon points, the constraints and the decision vector — is as above.

    ``v_max``: the team's, or (N,) each agent's (a mixed team): agent j's speed row ‖u_j‖² ≤ v_j², its
    box |u_j| ≤ v_j, its control cost ‖u_j‖²/v_j² and its transit term 2·dist/v_j (fixed at the build:
    an NLP is built for one team's speeds).
    """

    def __init__(self, cfg: MPCConfig, n_agents: int, v_max: float, resolution: float,
                 lower: np.ndarray, upper: np.ndarray, mass_cov: np.ndarray, *, agent_holes: bool = False):
        self.cfg, self.N, self.H = cfg, int(n_agents), cfg.horizon
        self.agent_holes = bool(agent_holes)
        #: (N,) each agent's v_max when they differ (a mixed team), else None and ``v_max`` is everyone's
        self.v_maxes = None if np.ndim(v_max) == 0 else np.asarray(v_max, dtype=float).reshape(self.N)
        if self.v_maxes is not None and np.all(self.v_maxes == self.v_maxes[0]):
            self.v_maxes = None
        self.v_max = float(v_max) if self.v_maxes is None else float(self.v_maxes.min())
        self.res = float(resolution)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.pairs = [(i, j) for i in range(self.N) for j in range(i + 1, self.N)]
        self.block = 4 * self.N
        self.gblock = 4 * self.N + (len(self.pairs) if cfg.separation > 0 else 0)
        self.K = int(cfg.zone_slots)
        self.n_zone_g = self.K * self.N * (2 * self.H - 1)
        self.n_w, self.n_g = self.block * self.H, self.gblock * self.H + self.n_zone_g
        self._p_hole = 2 * self.N + _MODEL * self.N * self.H          # mean (2), radius (1), then the planes
        self._p_planes = self._p_hole + (3 * self.N if self.agent_holes else 3)   # per agent: 2N means, N radii
        self.n_p = self._p_planes + 3 * self.H * self.N * self.K
        self._build(np.asarray(mass_cov, float))

    # -- assembly (symbolic, once) ------------------------------------------------------------------
    def _build(self, mass_cov: np.ndarray) -> None:
        N, H, cfg = self.N, self.H, self.cfg
        w = ca.SX.sym("w", self.n_w)
        p = ca.SX.sym("p", self.n_p)
        x0 = ca.reshape(p[:2 * N], 2, N)
        models = ca.reshape(p[2 * N:2 * N + _MODEL * N * H], _MODEL, N * H)
        if self.agent_holes:
            means = ca.reshape(p[self._p_hole:self._p_hole + 2 * N], 2, N)
            radii = p[self._p_hole + 2 * N:self._p_planes]
        else:
            mean = p[self._p_hole:self._p_hole + 2]
            radius = p[self._p_hole + 2]
        cov2_inv = np.linalg.inv(2.0 * mass_cov)
        n2_0 = 1.0 / (2.0 * math.pi * math.sqrt(np.linalg.det(2.0 * mass_cov)))     # N(0; 0, 2Σ^R)

        def quad(m, o, d):  # value + gᵀd + ½dᵀHd of the model block at offset o
            return (m[o] + m[o + 1] * d[0] + m[o + 2] * d[1]
                    + 0.5 * m[o + 3] * d[0] ** 2 + m[o + 4] * d[0] * d[1] + 0.5 * m[o + 5] * d[1] ** 2)

        J = 0
        g = []
        pts, Ws = [], []
        states = [x0]
        prev = x0
        v2 = self.v_max ** 2
        for t in range(H):
            blk = w[t * self.block:(t + 1) * self.block]
            u = ca.reshape(blk[:2 * N], 2, N)
            x = ca.reshape(blk[2 * N:], 2, N)
            g.append(ca.vec(x - prev - u))                                       # dynamics
            g.append(ca.sum1(u * u).T)                                           # ‖u‖² ≤ v_max²
            tr = []
            for j in range(N):
                m = models[:, t * N + j]
                d = x[:, j] - m[12:14]
                tr.append(ca.dot(d, d))                                          # ‖x − x̄‖² ≤ Δ²
                c = ca.fmin(ca.fmax(quad(m, 0, d), -1.0), 1.0)                   # c̃(x_a)
                # the POS objective: a stage's sweep has area W·‖u‖, so its detection is c̃_pos (a
                # full-speed sweep's) times ‖u‖²/v_j² — exact at full speed, nothing at rest
                vj2 = v2 if self.v_maxes is None else float(self.v_maxes[j]) ** 2
                J += c * ca.sumsqr(u[:, j]) / vj2 if cfg.objective == "pos" else c
                Ws.append(ca.fmax(quad(m, 6, d), 0.0))                           # W(x_a) ≥ 0
                pts.append(x[:, j])
            g.append(ca.vertcat(*tr))
            if cfg.separation > 0:
                for i, j in self.pairs:
                    d = x[:, i] - x[:, j]
                    g.append(ca.dot(d, d))
            if self.v_maxes is None:
                J += cfg.control_weight * ca.sumsqr(u) / v2
            else:   # each agent's control relative to its own speed
                J += cfg.control_weight * sum(ca.sumsqr(u[:, j]) / float(self.v_maxes[j]) ** 2 for j in range(N))
            prev = x
            states.append(x)
        for a in range(len(pts)):                                                # Σ_{a≠b}: the overlaps
            for b in range(a + 1, len(pts)):
                d = pts[a] - pts[b]
                q = cov2_inv[0, 0] * d[0] ** 2 + 2 * cov2_inv[0, 1] * d[0] * d[1] + cov2_inv[1, 1] * d[1] ** 2
                J += n2_0 * ca.exp(-0.5 * q) * (Ws[a] + Ws[b])
        eps = self.res
        for j in range(N):                                                       # transit: 2·dist/v_max
            if self.agent_holes:
                mean, radius = means[:, j], radii[j]
            d = prev[:, j] - mean
            beyond = ca.sqrt(ca.dot(d, d) + eps ** 2) - radius
            v_j = self.v_max if self.v_maxes is None else float(self.v_maxes[j])
            J += 2.0 / v_j * 0.5 * (beyond + ca.sqrt(beyond ** 2 + eps ** 2))
        if self.K:                                                               # zone half-planes
            planes = ca.reshape(p[self._p_planes:], 3, H * N * self.K)

            def side(t, j, slot, x):     # n·x − c of stage t's plane ``slot`` of agent j
                c = planes[:, (t * N + j) * self.K + slot]
                return c[0] * x[0, j] + c[1] * x[1, j] - c[2]

            g.append(ca.vertcat(*[side(t, j, s, states[t + 1]) for t in range(H) for j in range(N)
                                  for s in range(self.K)]))
            if H > 1:
                g.append(ca.vertcat(*[side(t, j, s, states[t]) for t in range(1, H) for j in range(N)
                                      for s in range(self.K)]))
        g = ca.vertcat(*g)

        # the objective and sqpmethod's functions compiled (``jit``: the same numbers, bit for bit);
        # ipopt, the backup, interpreted
        graph = ca.Function("nlp", [w, p], [J, g]).serialize()
        self.objective, how_j = compiled("mpc_objective", lambda o: ca.Function("J", [w, p], [J], o), (graph,))
        nlp = {"x": w, "p": p, "f": J, "g": g}
        self._nlp = nlp
        # ipopt, the backup, is made at its first use (``ipopt``): a third of a build. Held in a list that
        # ``fork``'s copies share, so that the forks of one build make it once between them
        self._ipopt_made: list = []
        self.sqp = None
        self.jit = how_j
        if cfg.solver == "sqp":
            # 'regularize', not 'eigen-clip': with eigen-clip osqp's first update fails on this Hessian
            opts = {"qpsol": "osqp", "print_time": False, "print_header": False, "print_iteration": False,
                    "print_status": False, "error_on_fail": False, "max_iter": cfg.warm_iter,
                    "convexify_strategy": "regularize", "convexify_margin": 1e-4,
                    "qpsol_options": {"error_on_fail": False, "warm_start_primal": True, "warm_start_dual": True,
                                      "osqp": {"verbose": False, "eps_abs": 1e-5, "eps_rel": 1e-5,
                                               "max_iter": 400, "polishing": cfg.polish}}}
            self.sqp, how = compiled("mpc_sqp", lambda o: ca.nlpsol("team_mpc_sqp", "sqpmethod", nlp, {**opts, **o}),
                                     (graph, repr(sorted(opts.items()))))
            self.jit = how_j if how_j.startswith("interpreted") else how

        lbx = np.empty((H, 2, N, 2))
        ubx = np.empty((H, 2, N, 2))
        if self.v_maxes is None:
            lbx[:, 0], ubx[:, 0] = -self.v_max, self.v_max                       # u: the disc's box
        else:                                                                    # each agent's own
            lbx[:, 0], ubx[:, 0] = -self.v_maxes[:, None], self.v_maxes[:, None]
        lbx[:, 1], ubx[:, 1] = self.lower, self.upper
        self.lbx, self.ubx = lbx.reshape(-1), ubx.reshape(-1)
        lbg = np.zeros((H, self.gblock))
        ubg = np.zeros((H, self.gblock))
        lbg[:, 2 * N:4 * N] = -np.inf
        ubg[:, 2 * N:3 * N] = v2 if self.v_maxes is None else self.v_maxes ** 2
        ubg[:, 3 * N:4 * N] = cfg.trust_radius ** 2
        if cfg.separation > 0:
            lbg[:, 4 * N:], ubg[:, 4 * N:] = cfg.separation ** 2, np.inf
        self.lbg = np.concatenate([lbg.reshape(-1), np.zeros(self.n_zone_g)])
        self.ubg = np.concatenate([ubg.reshape(-1), np.full(self.n_zone_g, np.inf)])
        self._memories()

    @property
    def ipopt(self) -> ca.Function:
        """The ipopt nlpsol of this NLP (the sqp solver's backup, or the solver), made at its first use: most
        runs never fall back to it, and making it took about a third of a build (N = 3: 0.05 of 0.16 s)."""
        if not self._ipopt_made:
            cfg = self.cfg
            self._ipopt_made.append(ca.nlpsol("team_mpc", "ipopt", self._nlp, {
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "error_on_fail": False,
                "ipopt.max_iter": cfg.max_iter if cfg.solver == "ipopt" else 30, "ipopt.tol": 1e-6,
                "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 3, "ipopt.constr_viol_tol": 1e-7,
                "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6}))
        return self._ipopt_made[0]

    def _memories(self) -> None:
        """Fresh solver memories: a solve's result depends on the memory's earlier solves (the QP
        solver's state), so every user of the NLP solves in its own (ipopt's made with its first solve)."""
        self._objective = _InPlace(self.objective)
        self._ipopt = None
        self._sqp = None if self.sqp is None else _InPlace(self.sqp)

    def fork(self) -> "TeamNLP":
        """The same NLP and solvers (not rebuilt) with memories of its own."""
        new = copy.copy(self)
        new._memories()
        return new

    # -- parameters, decoding and warm starts (pure) ------------------------------------------------
    def parameters(self, x0: np.ndarray, models: np.ndarray, centres: np.ndarray, mean, radius,
                   planes: np.ndarray | None = None) -> np.ndarray:
        """p from x_0 (N, 2), the (H·N, 12) models taken at ``centres`` (H, N, 2), the hole, and with zone
        slots the planes (H, N, K, 3) of ``zone_planes``. With ``agent_holes`` the hole is per agent:
        ``mean`` (N, 2) and ``radius`` (N,)."""
        m = np.concatenate([models, np.asarray(centres, float).reshape(-1, 2)], axis=1)
        if self.agent_holes:
            mean = np.broadcast_to(np.asarray(mean, float), (self.N, 2)).ravel()
            radius = np.broadcast_to(np.asarray(radius, float), (self.N,))
        else:
            radius = [radius]
        parts = [np.asarray(x0, float).ravel(), m.ravel(), np.asarray(mean, float), radius]
        if self.K:
            parts.append(np.asarray(planes, float).reshape(-1))
        return np.concatenate(parts)

    def planes(self, p: np.ndarray) -> np.ndarray:
        """The zone planes (H, N, K, 3) held in ``p``."""
        return np.asarray(p, float)[self._p_planes:].reshape(self.H, self.N, self.K, 3)

    def encode(self, u: np.ndarray, x: np.ndarray) -> np.ndarray:
        """w from u, x of shape (H, N, 2)."""
        return np.concatenate([u.reshape(self.H, -1), x.reshape(self.H, -1)], axis=1).ravel()

    def decode(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """u, x of shape (H, N, 2) from w."""
        blk = np.asarray(w, float).reshape(self.H, self.block)
        return blk[:, :2 * self.N].reshape(self.H, self.N, 2), blk[:, 2 * self.N:].reshape(self.H, self.N, 2)

    def shift(self, w: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray):
        """The previous solution one stage on: the last stage repeats its state with u = 0."""
        u, x = self.decode(w)
        u = np.concatenate([u[1:], np.zeros((1, self.N, 2))])
        x = np.concatenate([x[1:], x[-1:]])
        lx = np.asarray(lam_x, float).reshape(self.H, self.block)
        lam_g = np.asarray(lam_g, float)
        lg = lam_g[:self.gblock * self.H].reshape(self.H, self.gblock)
        shifted = [np.concatenate([lg[1:], lg[-1:]]).ravel()]
        if self.K:
            on = self.H * self.N * self.K                 # rows on x_t, then on x_{t−1} (t ≥ 1)
            for rows in (lam_g[self.gblock * self.H:self.gblock * self.H + on],
                         lam_g[self.gblock * self.H + on:]):
                if rows.size:
                    r = rows.reshape(-1, self.N * self.K)
                    shifted.append(np.concatenate([r[1:], r[-1:]]).ravel())
        return self.encode(u, x), np.concatenate([lx[1:], lx[-1:]]).ravel(), np.concatenate(shifted)

    def gather(self, groups) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The problems of disjoint groups of agents as this NLP's one problem (``agent_holes``):
        ``groups`` are (nlp, agents, p, w, lam_x, lam_g) — a group's TeamNLP (this one's settings, any
        ``agent_holes``), the (n,) places of its agents among this NLP's N (together each place once),
        and its parameters, primal and dual vectors. Returns (p, w, lam_x, lam_g): each agent's x_0,
        models, hole and zone planes, its blocks of w and lam_x and its constraint rows' multipliers,
        interleaved per stage in this NLP's agent order; the multipliers of separation pairs across
        groups are 0 (at a group's own solution, inactive when the groups are far apart)."""
        if not self.agent_holes:
            raise ValueError("gather needs a TeamNLP built with agent_holes=True")
        N, H, K = self.N, self.H, self.K
        x0, models = np.empty((N, 2)), np.empty((H, N, _MODEL))
        means, radii = np.empty((N, 2)), np.empty(N)
        planes = np.empty((H, N, K, 3))
        U, X, LU, LX = (np.empty((H, N, 2)) for _ in range(4))
        dyn, speed, trust = np.empty((H, N, 2)), np.empty((H, N)), np.empty((H, N))
        sep = np.zeros((H, len(self.pairs)))
        pair_row = {pair: r for r, pair in enumerate(self.pairs)}
        zone_on, zone_prev = np.empty((H, N, K)), np.empty((max(H - 1, 0), N, K))
        seen = np.zeros(N, dtype=int)
        for nlp, agents, p, w, lam_x, lam_g in groups:
            if nlp.cfg != self.cfg or nlp.H != H:
                raise ValueError("a group's NLP has other settings than this one")
            a = np.asarray(agents, dtype=int).reshape(-1)
            n = nlp.N
            if len(a) != n:
                raise ValueError(f"a group of {n} agents was given {len(a)} places")
            seen[a] += 1
            p = np.asarray(p, float)
            x0[a] = p[:2 * n].reshape(n, 2)
            models[:, a] = p[2 * n:nlp._p_hole].reshape(H, n, _MODEL)
            if nlp.agent_holes:
                means[a] = p[nlp._p_hole:nlp._p_hole + 2 * n].reshape(n, 2)
                radii[a] = p[nlp._p_hole + 2 * n:nlp._p_planes]
            else:
                means[a] = p[nlp._p_hole:nlp._p_hole + 2]
                radii[a] = p[nlp._p_hole + 2]
            planes[:, a] = nlp.planes(p)
            U[:, a], X[:, a] = nlp.decode(w)
            LU[:, a], LX[:, a] = nlp.decode(lam_x)
            lam_g = np.asarray(lam_g, float)
            lg = lam_g[:nlp.gblock * H].reshape(H, nlp.gblock)
            dyn[:, a] = lg[:, :2 * n].reshape(H, n, 2)
            speed[:, a], trust[:, a] = lg[:, 2 * n:3 * n], lg[:, 3 * n:4 * n]
            for r, (i, j) in enumerate(nlp.pairs if self.gblock > 4 * N else ()):
                sep[:, pair_row[tuple(sorted((int(a[i]), int(a[j]))))]] = lg[:, 4 * n + r]
            if K:
                on = H * n * K
                zone_on[:, a] = lam_g[nlp.gblock * H:nlp.gblock * H + on].reshape(H, n, K)
                zone_prev[:, a] = lam_g[nlp.gblock * H + on:].reshape(H - 1, n, K)
        if not np.all(seen == 1):
            raise ValueError("the groups must hold each of this NLP's agents once")
        p = np.concatenate([x0.ravel(), models.ravel(), means.ravel(), radii, planes.ravel()])
        lam_g = [np.concatenate([dyn.reshape(H, -1), speed, trust, sep[:, :self.gblock - 4 * N]], axis=1).ravel()]
        if K:
            lam_g += [zone_on.ravel(), zone_prev.ravel()]
        return p, self.encode(U, X), self.encode(LU, LX), np.concatenate(lam_g)

    def violation(self, w: np.ndarray, x0: np.ndarray, p: np.ndarray | None = None) -> float:
        """Largest violation, relative to v_max, of the motion constraints by the step that is applied —
        the first stage: speed, bounds, separation, and (given ``p``, with zone slots) the first
        stage's zone planes. (The later stages are only a warm start; the trust region belongs to the
        model, not to the motion.)"""
        u, x = self.decode(w)
        x1 = np.asarray(x0, float) + u[0]
        if self.v_maxes is None:
            speed = np.linalg.norm(u[0], axis=1).max() - self.v_max
        else:   # each agent against its own limit, in the team's slowest v_max
            speed = float(((np.linalg.norm(u[0], axis=1) - self.v_maxes) / self.v_maxes).max()) * self.v_max
        worst = [speed, (self.lower - x1).max(), (x1 - self.upper).max()]
        if self.cfg.separation > 0 and self.pairs:
            i, j = np.array(self.pairs).T
            worst.append(self.cfg.separation - np.linalg.norm(x1[i] - x1[j], axis=1).min())
        if self.K and p is not None:
            pl = self.planes(p)[0]                                               # (N, K, 3)
            worst.append(float((pl[..., 2] - np.einsum("jki,ji->jk", pl[..., :2], x1)).max()))
        return float(max(worst) / self.v_max)

    # -- solving ------------------------------------------------------------------------------------
    def score(self, w: np.ndarray, p: np.ndarray) -> float:
        """The objective J(w; p), as ``objective`` gives it."""
        return float(self._objective(w, p)[0][0])

    def solve(self, p: np.ndarray, w0: np.ndarray, lam_x0: np.ndarray, lam_g0: np.ndarray, warm: bool = False):
        """One solve: (w, lam_x, lam_g, ok, status). sqp: ``cfg.warm_iter`` iterations from a ``warm`` start
        (the shifted previous solution), else ``cfg.max_iter`` (in calls of ``warm_iter`` iterations, each
        from the last one's point and multipliers, until one converges)."""
        args = (w0, p, self.lbx, self.ubx, self.lbg, self.ubg, lam_x0, lam_g0)
        if self._sqp is not None:
            calls = 1 if warm else -(-self.cfg.max_iter // self.cfg.warm_iter)
            x, lam_x, lam_g = w0, lam_x0, lam_g0
            for _ in range(calls):
                with sigint_held():   # its QPs are OSQP's, which would take a Ctrl-C itself and fail the call
                    x, _, _, lam_x, lam_g, _ = self._sqp(x, p, self.lbx, self.ubx, self.lbg, self.ubg, lam_x, lam_g)
                try:
                    status = "sqp:" + str(self._sqp.stats().get("return_status", ""))
                except RuntimeError:   # casadi 3.8: stats() fails when sqpmethod stopped without a status
                    status = "sqp:no_status"
                if status != "sqp:Maximum_Iterations_Exceeded":
                    break
            if status in ("sqp:Solve_Succeeded", "sqp:Maximum_Iterations_Exceeded"):
                return x, lam_x, lam_g, True, status
        if self._ipopt is None:
            self._ipopt = _InPlace(self.ipopt)
        x, _, _, lam_x, lam_g, _ = self._ipopt(*args)   # Ipopt leaves SIGINT to Python
        status = self._ipopt.stats().get("return_status", "")
        return x, lam_x, lam_g, status in _IPOPT_OK, status


class _InPlace:
    """A CasADi Function evaluated on numpy arrays in place (``Function.buffer``): the same evaluation as
    a call, without converting every input and output to and from DM (which costs more than a small
    function's evaluation). Inputs and outputs are dense vectors; each call returns new output arrays."""

    def __init__(self, f: ca.Function):
        self._buf, self._eval = f.buffer()
        self._n_in = [f.nnz_in(i) for i in range(f.n_in())]
        self._n_out = [f.nnz_out(i) for i in range(f.n_out())]

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        held = [np.ascontiguousarray(a, dtype=float).reshape(-1) for a in args]   # alive through the call
        for i, (a, n) in enumerate(zip(held, self._n_in)):
            if a.size != n:
                raise ValueError(f"input {i} has {a.size} entries, expected {n}")
            self._buf.set_arg(i, memoryview(a))
        out = [np.empty(n) for n in self._n_out]
        for i, o in enumerate(out):
            self._buf.set_res(i, memoryview(o))
        self._eval()
        return out

    def stats(self) -> dict:
        return self._buf.stats()



# -- zone half-planes (pure) -------------------------------------------------------------------------
class ZonePieces:
    """The no-go zones' convex pieces (each (n, 2) counter-clockwise, world units) with their bounding
    boxes, for ``zone_planes``."""

    def __init__(self, pieces):
        self.pieces = [np.asarray(q, float) for q in pieces]
        self.bbox = (np.array([[*q.min(axis=0), *q.max(axis=0)] for q in self.pieces])
                     if self.pieces else np.zeros((0, 4)))

    def __len__(self) -> int:
        return len(self.pieces)


def zone_planes(x0: np.ndarray, x: np.ndarray, pieces: ZonePieces, slots: int, reach: float,
                margin: float) -> np.ndarray:
    """(H, N, slots, 3) planes (n_x, n_y, c): stage t's step of agent j, x̄_{t−1} → x̄_t (x̄_{−1} = x_0;
    ``x`` (H, N, 2) the guess), against its ``slots`` nearest convex pieces within ``reach`` (grid units:
    the trust radius — a piece further from the guess's step cannot be met). Each plane holds its
    piece on the far side: n·v ≤ c − margin for every vertex v (c includes the margin), n a unit vector.
    Unused slots are (0, 0, −1), always satisfied. At stage 0 the plane must leave x_0 itself strictly
    free (x_0 is not a variable): the margin there is at most half x_0's clearance, and a piece x_0
    does not clear gets no plane."""
    x0 = np.asarray(x0, float)
    x = np.asarray(x, float)
    H, N = x.shape[:2]
    out = np.zeros((H, N, slots, 3))
    out[..., 2] = -1.0
    if not len(pieces) or slots == 0:
        return out
    s0 = np.concatenate([x0[None], x[:-1]]).reshape(-1, 2)                    # (H·N, 2) step starts
    s1 = x.reshape(-1, 2)
    lo, hi = np.minimum(s0, s1) - reach, np.maximum(s0, s1) + reach
    b = pieces.bbox
    near = ((hi[:, None, 0] >= b[None, :, 0]) & (lo[:, None, 0] <= b[None, :, 2])
            & (hi[:, None, 1] >= b[None, :, 1]) & (lo[:, None, 1] <= b[None, :, 3]))
    found = [[] for _ in range(len(s0))]
    for k in np.flatnonzero(near.any(axis=0)):
        rows = np.flatnonzero(near[:, k])
        dist, n, c = _separators(s0[rows], s1[rows], pieces.pieces[k], hard=rows < N)
        for r, d, nn, cc in zip(rows, dist, n, c):
            if d <= reach and np.isfinite(cc):
                found[r].append((d, nn, cc))
    for r, cands in enumerate(found):
        t, j = divmod(r, N)
        for slot, (d, nn, cc) in enumerate(sorted(cands, key=lambda e: e[0])[:slots]):
            m = margin
            if t == 0:
                m = min(margin, 0.5 * (float(nn @ x0[j]) - cc))
            out[t, j, slot] = (nn[0], nn[1], cc + m)
    return out


def _separators(s0: np.ndarray, s1: np.ndarray, piece: np.ndarray, hard: np.ndarray):
    """For each segment s0[i]–s1[i] and one convex piece: (distance, unit normal n, c = max_v n·v)
    of the separating line — through the closest pair when they are apart (distance > 0), else the
    candidate (edge normals, the segment's normals) leaving the segment least inside (distance ≤ 0:
    minus that penetration). Where ``hard``, the segment's start must be strictly on the free side
    (n·s0 > c): no such candidate gives c = nan."""
    V = piece
    A, B = V, np.roll(V, -1, axis=0)
    E = B - A
    d = s1 - s0
    dd = np.maximum(np.einsum("si,si->s", d, d), 1e-300)
    # vertices to the segment
    t = np.clip(np.einsum("svi,si->sv", V[None] - s0[:, None], d) / dd[:, None], 0.0, 1.0)
    on_seg = s0[:, None] + t[..., None] * d[:, None]                              # (S, v, 2)
    pairs_a, pairs_b = [on_seg], [np.broadcast_to(V[None], on_seg.shape)]
    # segment ends to the edges
    EE = np.maximum(np.einsum("ei,ei->e", E, E), 1e-300)
    for e in (s0, s1):
        te = np.clip(np.einsum("sei,ei->se", e[:, None] - A[None], E) / EE[None], 0.0, 1.0)
        q = A[None] + te[..., None] * E[None]
        pairs_a.append(np.broadcast_to(e[:, None], q.shape))
        pairs_b.append(q)
    a = np.concatenate(pairs_a, axis=1)
    bq = np.concatenate(pairs_b, axis=1)
    gap = np.hypot(*(a - bq).transpose(2, 0, 1))                                   # (S, ·)
    best = np.argmin(gap, axis=1)
    rows = np.arange(len(s0))
    dist = gap[rows, best]
    # does the segment meet the piece? (an end inside, or a crossing of an edge)
    normals = np.stack([E[:, 1], -E[:, 0]], axis=1) / np.sqrt(EE)[:, None]         # outward (counter-clockwise)
    offsets = np.einsum("ei,ei->e", normals, A)
    from ...maps.nogo import segments_intersect
    meets = np.zeros(len(s0), dtype=bool)
    for e in (s0, s1):
        meets |= np.all(e @ normals.T - offsets[None] <= 0.0, axis=1)
    meets |= segments_intersect(s0[:, None], s1[:, None], A[None], B[None]).any(axis=1)
    apart = (dist > 0) & ~meets
    n = np.zeros((len(s0), 2))
    c = np.full(len(s0), np.nan)
    if apart.any():
        diff = a[rows, best] - bq[rows, best]
        n[apart] = diff[apart] / dist[apart, None]
        c[apart] = (n[apart] @ V.T).max(axis=1)
    for i in np.flatnonzero(~apart):
        seg_n = np.array([-d[i, 1], d[i, 0]]) / math.sqrt(dd[i]) if dd[i] > 1e-300 else np.zeros((0, 2))
        cands = np.vstack([normals, np.reshape(seg_n, (-1, 2)), -np.reshape(seg_n, (-1, 2))])
        cs = (cands @ V.T).max(axis=1)
        sep = np.minimum(cands @ s0[i], cands @ s1[i]) - cs
        if hard[i]:
            sep = np.where(cands @ s0[i] - cs > 0.0, sep, -np.inf)
        k = int(np.argmax(sep))
        if np.isfinite(sep[k]):
            n[i], c[i], dist[i] = cands[k], cs[k], sep[k]
    if hard.any():                                    # the start must clear the plane strictly
        bad = hard & apart & ~(np.einsum("si,si->s", n, s0) - c > 0.0)
        c[bad] = np.nan
    return dist, n, c
