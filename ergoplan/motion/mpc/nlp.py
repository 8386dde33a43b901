"""TeamNLP: the team MPC as one CasADi NLP, built once per run with everything that changes as parameters;
its solvers (sqpmethod + osqp, ipopt as the alternative and the backup), and the pure helpers that encode,
decode and shift solutions for warm starts."""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .config import MPCConfig

#: ipopt statuses taken as an answer (the point is then checked for feasibility).
_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded",
             "Feasible_Point_Found"}
#: per-point model layout: c̃, ∂x, ∂y, ∂xx, ∂xy, ∂yy, then the same for W, then x̄ (2)
_MODEL = 14


class TeamNLP:
    """The team MPC as one CasADi NLP.

    Decision vector, stage-major: w = [u_1, x_1, …, u_H, x_H], each block (N, 2) flattened agent-major.
    Constraints per stage: dynamics (2N), speed (N), trust region (N), separation (N(N−1)/2).
    Parameters: x_0 (2N), per horizon point the 14-number model (stage-major, agent-minor), hole mean (2),
    the radius of the circle enclosing the hole (1).
    """

    def __init__(self, cfg: MPCConfig, n_agents: int, v_max: float, resolution: float,
                 lower: np.ndarray, upper: np.ndarray, mass_cov: np.ndarray):
        self.cfg, self.N, self.H = cfg, int(n_agents), cfg.horizon
        self.v_max, self.res = float(v_max), float(resolution)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.pairs = [(i, j) for i in range(self.N) for j in range(i + 1, self.N)]
        self.block = 4 * self.N
        self.gblock = 4 * self.N + (len(self.pairs) if cfg.separation > 0 else 0)
        self.n_w, self.n_g = self.block * self.H, self.gblock * self.H
        self.n_p = 2 * self.N + _MODEL * self.N * self.H + 3
        self._build(np.asarray(mass_cov, float))

    # -- assembly (symbolic, once) ------------------------------------------------------------------
    def _build(self, mass_cov: np.ndarray) -> None:
        N, H, cfg = self.N, self.H, self.cfg
        w = ca.SX.sym("w", self.n_w)
        p = ca.SX.sym("p", self.n_p)
        x0 = ca.reshape(p[:2 * N], 2, N)
        models = ca.reshape(p[2 * N:2 * N + _MODEL * N * H], _MODEL, N * H)
        mean = p[self.n_p - 3:self.n_p - 1]
        radius = p[self.n_p - 1]
        cov2_inv = np.linalg.inv(2.0 * mass_cov)
        n2_0 = 1.0 / (2.0 * math.pi * math.sqrt(np.linalg.det(2.0 * mass_cov)))     # N(0; 0, 2Σ^R)

        def quad(m, o, d):  # value + gᵀd + ½dᵀHd of the model block at offset o
            return (m[o] + m[o + 1] * d[0] + m[o + 2] * d[1]
                    + 0.5 * m[o + 3] * d[0] ** 2 + m[o + 4] * d[0] * d[1] + 0.5 * m[o + 5] * d[1] ** 2)

        J = 0
        g = []
        pts, Ws = [], []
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
                J += ca.fmin(ca.fmax(quad(m, 0, d), -1.0), 1.0)                 # c̃(x_a)
                Ws.append(ca.fmax(quad(m, 6, d), 0.0))                           # W(x_a) ≥ 0
                pts.append(x[:, j])
            g.append(ca.vertcat(*tr))
            if cfg.separation > 0:
                for i, j in self.pairs:
                    d = x[:, i] - x[:, j]
                    g.append(ca.dot(d, d))
            J += cfg.control_weight * ca.sumsqr(u) / v2
            prev = x
        for a in range(len(pts)):                                                # Σ_{a≠b}: the overlaps
            for b in range(a + 1, len(pts)):
                d = pts[a] - pts[b]
                q = cov2_inv[0, 0] * d[0] ** 2 + 2 * cov2_inv[0, 1] * d[0] * d[1] + cov2_inv[1, 1] * d[1] ** 2
                J += n2_0 * ca.exp(-0.5 * q) * (Ws[a] + Ws[b])
        eps = self.res
        for j in range(N):                                                       # transit: 2·dist/v_max
            d = prev[:, j] - mean
            beyond = ca.sqrt(ca.dot(d, d) + eps ** 2) - radius
            J += 2.0 / self.v_max * 0.5 * (beyond + ca.sqrt(beyond ** 2 + eps ** 2))
        g = ca.vertcat(*g)

        self.objective = ca.Function("J", [w, p], [J])
        nlp = {"x": w, "p": p, "f": J, "g": g}
        self.ipopt = ca.nlpsol("team_mpc", "ipopt", nlp, {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "error_on_fail": False,
            "ipopt.max_iter": cfg.max_iter if cfg.solver == "ipopt" else 30, "ipopt.tol": 1e-6,
            "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 3, "ipopt.constr_viol_tol": 1e-7,
            "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
            "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.warm_start_slack_bound_push": 1e-6})
        self.sqp = None
        if cfg.solver == "sqp":
            # 'regularize', not 'eigen-clip': with eigen-clip osqp's first update fails on this Hessian
            self.sqp = ca.nlpsol("team_mpc_sqp", "sqpmethod", nlp, {
                "qpsol": "osqp", "print_time": False, "print_header": False, "print_iteration": False,
                "print_status": False, "error_on_fail": False, "max_iter": cfg.max_iter,
                "convexify_strategy": "regularize", "convexify_margin": 1e-4,
                "qpsol_options": {"error_on_fail": False, "warm_start_primal": True, "warm_start_dual": True,
                                  "osqp": {"verbose": False, "eps_abs": 1e-5, "eps_rel": 1e-5,
                                           "max_iter": 400, "polishing": True}}})

        lbx = np.empty((H, 2, N, 2))
        ubx = np.empty((H, 2, N, 2))
        lbx[:, 0], ubx[:, 0] = -self.v_max, self.v_max                           # u: the disc's box
        lbx[:, 1], ubx[:, 1] = self.lower, self.upper
        self.lbx, self.ubx = lbx.reshape(-1), ubx.reshape(-1)
        lbg = np.zeros((H, self.gblock))
        ubg = np.zeros((H, self.gblock))
        lbg[:, 2 * N:4 * N] = -np.inf
        ubg[:, 2 * N:3 * N] = v2
        ubg[:, 3 * N:4 * N] = cfg.trust_radius ** 2
        if cfg.separation > 0:
            lbg[:, 4 * N:], ubg[:, 4 * N:] = cfg.separation ** 2, np.inf
        self.lbg, self.ubg = lbg.reshape(-1), ubg.reshape(-1)

    # -- parameters, decoding and warm starts (pure) ------------------------------------------------
    def parameters(self, x0: np.ndarray, models: np.ndarray, centres: np.ndarray, mean, radius) -> np.ndarray:
        """p from x_0 (N, 2), the (H·N, 12) models taken at ``centres`` (H, N, 2), the hole."""
        m = np.concatenate([models, np.asarray(centres, float).reshape(-1, 2)], axis=1)
        return np.concatenate([np.asarray(x0, float).ravel(), m.ravel(), np.asarray(mean, float), [radius]])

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
        lg = np.asarray(lam_g, float).reshape(self.H, self.gblock)
        return (self.encode(u, x), np.concatenate([lx[1:], lx[-1:]]).ravel(),
                np.concatenate([lg[1:], lg[-1:]]).ravel())

    def violation(self, w: np.ndarray, x0: np.ndarray) -> float:
        """Largest violation, relative to v_max, of the motion constraints by the step that is applied —
        the first stage: speed, bounds, separation. (The later stages are only a warm start; the trust
        region belongs to the model, not to the motion.)"""
        u, x = self.decode(w)
        x1 = np.asarray(x0, float) + u[0]
        worst = [np.linalg.norm(u[0], axis=1).max() - self.v_max, (self.lower - x1).max(), (x1 - self.upper).max()]
        if self.cfg.separation > 0 and self.pairs:
            i, j = np.array(self.pairs).T
            worst.append(self.cfg.separation - np.linalg.norm(x1[i] - x1[j], axis=1).min())
        return float(max(worst) / self.v_max)

    # -- solving ------------------------------------------------------------------------------------
    def solve(self, p: np.ndarray, w0: np.ndarray, lam_x0: np.ndarray, lam_g0: np.ndarray):
        """One solve: (w, lam_x, lam_g, ok, status)."""
        args = dict(x0=w0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg,
                    lam_x0=lam_x0, lam_g0=lam_g0)
        if self.sqp is not None:
            sol = self.sqp(**args)
            try:
                status = "sqp:" + str(self.sqp.stats().get("return_status", ""))
            except RuntimeError:   # casadi 3.8: stats() fails when sqpmethod stopped without a status
                status = "sqp:no_status"
            if status in ("sqp:Solve_Succeeded", "sqp:Maximum_Iterations_Exceeded"):
                return (np.array(sol["x"]).ravel(), np.array(sol["lam_x"]).ravel(),
                        np.array(sol["lam_g"]).ravel(), True, status)
        sol = self.ipopt(**args)
        status = self.ipopt.stats().get("return_status", "")
        return (np.array(sol["x"]).ravel(), np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel(),
                status in _IPOPT_OK, status)

