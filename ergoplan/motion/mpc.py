"""One centralised MPC over the whole team, for transit and in-hole motion, with hard speed limits.

Model (H stages, N agents, unit time step): x_{t+1}^j = x_t^j + u_t^j, ‖u_t^j‖² ≤ v_max² (hard),
lower ≤ x_t^j ≤ upper, optionally ‖x_t^i − x_t^j‖² ≥ separation². The first control is applied.

Objective: the change of V that the horizon's deposits cause, read from the ledger, in units of one
deposit. With e_c = S_c − M′ρ*_c (= M′φ at the deposit count M′; M_t = N(k+1+t) when stage t's deposits
land) and n_a = N(x_c − x_a; Σ^R) for the horizon's deposits a = (t, j), Proposition 1 gives, dropping what
does not depend on x:

    (1) M′·ΔV ≐ Σ_c g_c(Σ_a n_a)·dA,  g_c(n) = |e_c + n| − |e_c|, convex, −n + 2(n − |e_c|)₊ on a deficit;
    (2) g(Σ_a n_a) = Σ_a g(n_a) + overlaps; on a deep deficit (|e| ≥ f_max/4) g(n) ≤ −n + n²/(2|e|) prices
        them at Σ_{a≠b} n_a n_b/(2|e|); elsewhere one deposit already fills the cell: the overlap is dropped;
    (3) n_a n_b = N(x_a − x_b; 0, 2Σ^R)·N(x_c − (x_a + x_b)/2; 0, Σ^R/2), so with W taken at both ends
        J_V = Σ_a c̃(x_a) + Σ_{a<b} N(x_a − x_b; 0, 2Σ^R)·(W(x_a) + W(x_b)),

where c̃(x) = Σ_c g_c(n_x)·dA ∈ [−1, 1] is the exact change of one deposit at x — to first order
M·c(x) with c(x) = (sign(φ_k) ∗ N(0, Σ^R))(x)/(N(k+1)), and still informative early in a run, when one
deposit overfills ρ* — and W(x) = Σ_c w_c N(x_c − x; 0, Σ^R/2)·dA, w_c = 1/(2|e_c|) on deep deficits
(grid units², W ≥ 0). The overlaps count the horizon's own deposits: a spot is worth filling only until
it is full, so agents spread over the deficit instead of piling onto one point. A deposit that spills
over the rim lands on surplus (c̃ > 0), so the MPC slows down there rather than overshoot.

A deposit stays in ρ until the end, and V between visits decays cell by cell as M grows: a hole filled
in proportion to ρ* drains evenly, one with spots filled past ρ* shows both signs of φ (V above its region
bound) once its mass has fallen back. So c̃ is valued over the deposit's memory until the hole's next
visit, not at M_t alone: the trapezoid average of g at M_t, M_t + NT/2, M_t + NT, weighted by 1/M′
(V = Σ|e|dA/M′), T the hole's last measured absence (``MPCMotion._counts``; ``lookahead=False`` turns it
off). The overlaps stay at M_t.

Both maps are smooth; each solve gets, per horizon point, their value, gradient and Hessian at the
initial guess x̄_a (exact sums over the ledger's cells, numba) and uses that quadratic model inside a
trust region ‖x_a − x̄_a‖ ≤ Δ: sequential convex programming, one model update per step (real-time
iteration); the shifted plan carries the iteration on to the next step.

Transit: a step of delay replaces a deposit in the hole (c̃ ≈ −1) by one outside (c̃ = +1), so the terminal
cost is 2·dist(x_H^j)/v_max per agent, dist = distance beyond the circle enclosing the target hole
(smoothed): agents run at full speed toward the hole and c̃ takes over near it. When every agent is too far
to reach the hole within H steps (and separation holds), that optimum is the straight full-speed step,
taken without calling the solver (``mpc_transit_steps``). A control penalty λ·Σ‖u‖²/v_max² (λ =
``mpc.control_weight``, in units of one deposit) regularises resting agents.

The NLP (lifted: states and controls are variables) is built once per run; its parameters are the team
positions, the per-point models and the hole. The initial guess is the lowest-objective of the shifted
previous solution (primal and dual warm start), the best single step (each agent's point within v_max of
lowest c̃, then hold) and, when needed, a seed that sends each agent toward the reachable cell of lowest
horizon cost. sqpmethod + osqp runs a few iterations per step (ipopt as the alternative and as its
backup). A failed solve or an infeasible answer takes the paper's law for that step (``mpc_fallbacks``).
No step is longer than v_max: an answer up to 1e-3·v_max over is scaled back onto the limit
(``mpc_clipped``); a larger violation is solved on once more, then treated as infeasible.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numba import njit
from scipy.signal import fftconvolve

from .paper import PaperMotion

#: ipopt statuses taken as an answer (the point is then checked for feasibility).
_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded",
             "Feasible_Point_Found"}
#: constraint violation accepted from the solver, relative to v_max (then clipped onto the limits).
_VIOLATION_TOL = 1e-3
#: per-point model layout: c̃, ∂x, ∂y, ∂xx, ∂xy, ∂yy, then the same for W, then x̄ (2)
_MODEL = 14


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MPCConfig:
    """Everything the NLP's structure depends on.

    horizon: H (steps); separation: minimum distance between agents (grid units, 0 = off);
    control_weight: λ (units of one deposit's cost); trust_radius: Δ (grid units); seed_radius: the seed's
    candidate cells lie within this distance of the target hole's mean (grid units; 0 = the circle
    enclosing the hole plus the deposit window, ``[mpc] window`` of the problem); solver: "sqp"
    (sqpmethod + osqp, ipopt when it fails) or "ipopt"; max_iter: solver iterations per solve; seed_every:
    try the deficit seed at least every this many steps (0 = only when the plan needs it); shortcut: skip
    the solver in far transit; lookahead: value deposits over their memory until the hole's next visit
    (see ``MPCMotion._counts``), not only at the horizon's counts.
    """

    horizon: int
    separation: float
    control_weight: float
    trust_radius: float
    seed_radius: float = 0.0
    solver: str = "sqp"
    max_iter: int = 3
    seed_every: int = 10
    shortcut: bool = True
    lookahead: bool = True

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.separation < 0 or self.control_weight < 0:
            raise ValueError("separation and control_weight must be >= 0")
        if not self.trust_radius > 0:
            raise ValueError(f"trust_radius must be > 0, got {self.trust_radius}")
        if self.seed_radius < 0:
            raise ValueError(f"seed_radius must be >= 0, got {self.seed_radius}")
        if self.solver not in ("ipopt", "sqp"):
            raise ValueError(f"solver must be 'ipopt' or 'sqp', got {self.solver!r}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if self.seed_every < 0:
            raise ValueError(f"seed_every must be >= 0, got {self.seed_every}")


# ---------------------------------------------------------------------------------------------
# the ledger's cost maps (pure numpy)
# ---------------------------------------------------------------------------------------------
def deposit_peak(grid) -> float:
    """f_max: the ledger's deposit f at its own centre cell (grid units⁻²), Σ f·dA = 1."""
    wx, wy = grid.window
    res = grid.resolution
    ox, oy = np.meshgrid(np.arange(-wx, wx + 1) * res, np.arange(-wy, wy + 1) * res, indexing="ij")
    inv = grid.mass_inv_cov
    q = inv[0, 0] * ox * ox + (inv[0, 1] + inv[1, 0]) * ox * oy + inv[1, 1] * oy * oy
    return float(1.0 / (np.exp(-0.5 * q).sum() * grid.cell_area))


def classify(S: np.ndarray, rho_star: np.ndarray, M: float, f_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 of the module docstring per cell: s = −1 on deep deficits (M|φ| ≥ f_max/4, φ < 0), else +1;
    w = 1/(2M|φ|) on deep deficits (grid units²), else 0."""
    e = S - M * rho_star
    deep = -e >= 0.25 * f_max
    s = np.where(deep, -1.0, 1.0)
    w = np.zeros_like(e)
    w[deep] = 0.5 / (-e[deep])
    return s, w


@njit(cache=True, nogil=True)
def _local_models(S, rs, Ms, weights, f_max, pts, lx, ly, res, nx, ny, wx, wy, inv_c, norm_c, inv_w, norm_w,
                  out):
    """Kernel of LocalModels: per point, sums over the cells within the deposit window of the exact
    one-deposit change (averaged over the counts ``Ms[n, :]`` with ``weights``) and of w·N(x_c − x; Σ^R/2)
    (times dA, w at the first count), with gradients and Hessians in x."""
    area = res * res
    inv_area = 1.0 / area
    for n in range(pts.shape[0]):
        px, py = pts[n, 0], pts[n, 1]
        cx = int(math.floor((px - lx) / res))
        cy = int(math.floor((py - ly) / res))
        for o in range(12):
            out[n, o] = 0.0
        for ix in range(cx - wx, cx + wx + 1):
            if ix < 0 or ix >= nx:
                continue
            dx = lx + (ix + 0.5) * res - px
            for iy in range(cy - wy, cy + wy + 1):
                if iy < 0 or iy >= ny:
                    continue
                dy = ly + (iy + 0.5) * res - py
                c = ix * ny + iy
                # block 0: the exact change of one deposit, Σ_c (|e + n| − |e|)·dA, n = N(x_c − x; Σ^R)
                a, b, d = inv_c[0, 0], inv_c[0, 1], inv_c[1, 1]
                ax = a * dx + b * dy
                ay = b * dx + d * dy
                n_c = norm_c * math.exp(-0.5 * (ax * dx + ay * dy))
                k = 0.0                                                 # Σ_i w_i sign(e_i + n)·n, times dA
                for i in range(Ms.shape[1]):
                    e = S[c] - Ms[n, i] * rs[c]
                    out[n, 0] += weights[i] * (abs(e + n_c * inv_area) - abs(e)) * area
                    k += weights[i] * (n_c if e + n_c * inv_area >= 0.0 else -n_c)
                e = S[c] - Ms[n, 0] * rs[c]
                deep = -e >= 0.25 * f_max
                out[n, 1] += k * ax                                     # ∇_x N = N Σ⁻¹(x_c − x)
                out[n, 2] += k * ay
                out[n, 3] += k * (ax * ax - a)                          # N(Σ⁻¹d dᵀΣ⁻¹ − Σ⁻¹)
                out[n, 4] += k * (ax * ay - b)
                out[n, 5] += k * (ay * ay - d)
                if not deep:
                    continue
                # block 1: W = Σ_c w_c N(x_c − x; Σ^R/2)·dA, w = 1/(2|e|) on deep deficits
                a, b, d = inv_w[0, 0], inv_w[0, 1], inv_w[1, 1]
                ax = a * dx + b * dy
                ay = b * dx + d * dy
                k = 0.5 / (-e) * norm_w * math.exp(-0.5 * (ax * dx + ay * dy))
                out[n, 6] += k
                out[n, 7] += k * ax
                out[n, 8] += k * ay
                out[n, 9] += k * (ax * ax - a)
                out[n, 10] += k * (ax * ay - b)
                out[n, 11] += k * (ay * ay - d)
    return out


@njit(cache=True, nogil=True)
def _cell_values(S, rs, Ms, weights, f_max, cells, ny, nx, wx, wy, kernel_c, kernel_w, area, out):
    """c̃ and W (no derivatives) at the centres of ``cells`` (flat indices) with the window kernels;
    c̃ averaged over the counts ``Ms`` with ``weights``, W at the first count."""
    inv_area = 1.0 / area
    for n in range(cells.shape[0]):
        cx, cy = cells[n] // ny, cells[n] % ny
        c_sum, w_sum = 0.0, 0.0
        for i in range(-wx, wx + 1):
            ix = cx + i
            if ix < 0 or ix >= nx:
                continue
            for j in range(-wy, wy + 1):
                iy = cy + j
                if iy < 0 or iy >= ny:
                    continue
                c = ix * ny + iy
                dep = kernel_c[i + wx, j + wy] * inv_area
                for m in range(Ms.shape[0]):
                    e = S[c] - Ms[m] * rs[c]
                    c_sum += weights[m] * (abs(e + dep) - abs(e)) * area
                e = S[c] - Ms[0] * rs[c]
                if -e >= 0.25 * f_max:
                    w_sum += 0.5 / (-e) * kernel_w[i + wx, j + wy]
        out[n, 0] = c_sum
        out[n, 1] = w_sum
    return out


class LocalModels:
    """Value, gradient and Hessian of c̃ and W at points, as exact Gaussian sums over the ledger's cells
    within the deposit window (cells outside the grid contribute nothing)."""

    def __init__(self, grid, mass_cov: np.ndarray):
        self.grid = grid
        self.f_max = deposit_peak(grid)
        self.inv_c = np.linalg.inv(mass_cov)
        self.inv_w = np.linalg.inv(0.5 * mass_cov)
        self.norm_c = grid.cell_area / (2 * math.pi * math.sqrt(np.linalg.det(mass_cov)))
        self.norm_w = grid.cell_area / (2 * math.pi * math.sqrt(np.linalg.det(0.5 * mass_cov)))
        wx, wy = grid.window
        ox, oy = np.meshgrid(np.arange(-wx, wx + 1) * grid.resolution, np.arange(-wy, wy + 1) * grid.resolution,
                             indexing="ij")
        d = np.stack([ox, oy], axis=-1)
        #: the two kernels on the deposit window's offsets, times dA (for convolutions on cell centres)
        self.kernel_c = self.norm_c * np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, self.inv_c, d))
        self.kernel_w = self.norm_w * np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, self.inv_w, d))

    def __call__(self, ledger, points: np.ndarray, counts=None, weights=None) -> np.ndarray:
        """(n, 12) rows [c̃, c̃_x, c̃_y, c̃_xx, c̃_xy, c̃_yy, W, W_x, …, W_yy] at ``points`` (n, 2).

        ``counts`` (n,) or (n, K): the deposit count(s) at which each point's deposit is valued (default
        M + N, the next step's; e = S − count·ρ*); c̃ is the ``weights`` (K,) average over them, W is taken
        at the first."""
        g = self.grid
        pts = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2))
        counts, weights = self._counts(ledger, counts, weights, len(pts))
        out = np.empty((len(pts), 12))
        return _local_models(ledger._S, g.rho_star.ravel(), counts, weights, self.f_max, pts,
                             g.lower[0], g.lower[1], g.resolution, g.shape[0], g.shape[1],
                             g.window[0], g.window[1], self.inv_c, self.norm_c, self.inv_w, self.norm_w, out)

    def at_cells(self, ledger, cells: np.ndarray, counts=None, weights=None) -> np.ndarray:
        """(n, 2) [c̃, W] at the centres of ``cells`` (flat indices) — the same sums as ``__call__`` with the
        kernels tabulated once (no exp per cell); ``counts`` (K,) shared by all cells."""
        g = self.grid
        counts, weights = self._counts(ledger, counts, weights, 1)
        cells = np.ascontiguousarray(cells, dtype=np.int64)
        out = np.empty((len(cells), 2))
        return _cell_values(ledger._S, g.rho_star.ravel(), counts[0], weights, self.f_max, cells, g.shape[1],
                            g.shape[0], g.window[0], g.window[1], self.kernel_c, self.kernel_w, g.cell_area, out)

    @staticmethod
    def _counts(ledger, counts, weights, n):
        if counts is None:
            counts = ledger.M + ledger.n_agents
        counts = np.asarray(counts, dtype=float)
        counts = counts.reshape(-1, 1) if counts.ndim == 1 and n > 1 else np.atleast_2d(counts)
        counts = np.ascontiguousarray(np.broadcast_to(counts, (n, counts.shape[1])))
        k = counts.shape[1]
        weights = np.full(k, 1.0 / k) if weights is None else np.asarray(weights, float)
        if weights.shape != (counts.shape[1],):
            raise ValueError(f"weights must have shape ({counts.shape[1]},), got {weights.shape}")
        return counts, np.ascontiguousarray(weights)


@dataclass(frozen=True)
class CostWindow:
    """The first-order map c and W at the cell centres of the (2hx+1) × (2hy+1) cells around a hole.

    origin: centre of window cell [0, 0] (grid units); inside: window cells on the grid.
    """

    origin: np.ndarray
    c: np.ndarray
    W: np.ndarray
    inside: np.ndarray


def cost_window(ledger, hole: int, half_cells: tuple[int, int], models: LocalModels,
                count: float | None = None) -> CostWindow:
    """The first-order map (sign φ ∗ N(0, Σ^R), shallow deficits counted +1: step 2 of the module docstring)
    and W on the cell centres around ``hole`` (1-based), by convolution, for deposits landing at
    ``count`` (default M + N). For the benchmark's deficit-seeking motion."""
    count = ledger.M + ledger.n_agents if count is None else float(count)
    g = ledger.grid
    nx, ny = g.shape
    wx, wy = g.window
    hx, hy = half_cells
    mean_cell = np.floor((g.means[hole - 1] - g.lower) / g.resolution).astype(int)
    ix0, iy0 = int(mean_cell[0]) - hx, int(mean_cell[1]) - hy
    ex0, ey0, ex1, ey1 = ix0 - wx, iy0 - wy, ix0 + 2 * hx + 1 + wx, iy0 + 2 * hy + 1 + wy
    s = np.zeros((ex1 - ex0, ey1 - ey0))
    w = np.zeros_like(s)
    inside = np.zeros(s.shape, dtype=bool)
    cx0, cx1, cy0, cy1 = max(ex0, 0), min(ex1, nx), max(ey0, 0), min(ey1, ny)
    if cx1 > cx0 and cy1 > cy0:
        sl = (slice(cx0 - ex0, cx1 - ex0), slice(cy0 - ey0, cy1 - ey0))
        s[sl], w[sl] = classify(ledger.deposits[cx0:cx1, cy0:cy1], g.rho_star[cx0:cx1, cy0:cy1],
                                count, models.f_max)
        inside[sl] = True
    core = (slice(wx, wx + 2 * hx + 1), slice(wy, wy + 2 * hy + 1))
    return CostWindow(origin=g.lower + (np.array([ix0, iy0]) + 0.5) * g.resolution,
                      c=np.clip(fftconvolve(s, models.kernel_c, mode="valid"), -1.0, 1.0),
                      W=np.maximum(fftconvolve(w, models.kernel_w, mode="valid"), 0.0), inside=inside[core])


# ---------------------------------------------------------------------------------------------
# the NLP: built once, solved every step
# ---------------------------------------------------------------------------------------------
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
            # eigen-clip made osqp's first update fail on this Hessian; 'regularize' works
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


# ---------------------------------------------------------------------------------------------
# the motion model
# ---------------------------------------------------------------------------------------------
class MPCMotion:
    """``step(ledger, positions, in_hole, target)`` by the team MPC; the paper's ``law`` when it fails.

    Options: solver ("ipopt" | "sqp"), max_iter, trust_radius (grid units, default 2σ of Σ^R),
    seed_every, shortcut (see MPCConfig).
    """

    name = "mpc"
    stateful = True   # warm starts and look-ahead memory: a Mission with this motion cannot be cloned

    def __init__(self, problem, grid, n_agents: int, law: str = "combined", *, solver: str = "sqp",
                 max_iter: int | None = None, trust_radius: float | None = None, seed_every: int = 10,
                 shortcut: bool = True, lookahead: bool = True):
        s = problem.mpc
        self.grid = grid
        self.N = int(n_agents)
        self.v_max = float(problem.agents.v_max)
        self.mass_cov = np.array(problem.agents.mass_cov, dtype=float)
        sigma = math.sqrt(np.linalg.eigvalsh(self.mass_cov).max())
        if max_iter is None:
            max_iter = 3 if solver == "sqp" else 30
        self.cfg = MPCConfig(horizon=s.horizon, separation=s.separation, control_weight=s.control_weight,
                             trust_radius=2.0 * sigma if trust_radius is None else float(trust_radius),
                             seed_radius=s.window, solver=solver, max_iter=int(max_iter),
                             seed_every=int(seed_every), shortcut=bool(shortcut), lookahead=bool(lookahead))
        self.fallback = PaperMotion(grid, self.v_max, law)
        self.models = LocalModels(grid, self.mass_cov)
        covs = np.linalg.inv(grid.hole_inv_cov)
        self._enclosing = np.array([grid.radius * math.sqrt(np.linalg.eigvalsh(c).max()) for c in covs])
        self._nlp: TeamNLP | None = None
        self._warm = None          # (w, lam_x, lam_g) of the last accepted solve
        self._warm_target = 0
        self._target = 0
        self._left: dict[int, int] = {}       # step at which the team last left each hole
        self._absence: dict[int, int] = {}    # steps between the last departure from and the return to a hole
        self._since_seed = 0
        self._lattices: dict[int, np.ndarray] = {}
        #: cell offsets of the best-step lattice: stride ≈ v_max/5, out to v_max + one cell
        stride = max(1, int(round(self.v_max / (5.0 * grid.resolution))))
        reach = int(math.ceil(self.v_max / grid.resolution)) + 1
        off = np.arange(-(reach // stride) * stride, reach + 1, stride)
        self._disc = np.stack(np.meshgrid(off, off, indexing="ij"), axis=-1).reshape(-1, 2)
        self.guesses = [0, 0, 0]     # chosen initial guesses: shifted, best step, seed
        self.builds = self.solves = self.resolves = self.fallbacks = self.transit_steps = 0
        self.clipped = 0
        self.fallback_steps: list[int] = []   # ledger step k of each fallback (its move is positions[k+1])
        self.solve_ms: list[float] = []
        self.statuses: dict[str, int] = {}

    # -- the one entry point ------------------------------------------------------------------------
    def step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target: int) -> np.ndarray:
        """Next (N, 2) positions; no agent moves more than v_max."""
        x0 = np.asarray(positions, dtype=float)
        mean = self.grid.means[target - 1]
        if target != self._target:                       # the hole's absence, for the look-ahead
            if self._target:
                self._left[self._target] = ledger.k
            if target in self._left:
                self._absence[target] = ledger.k - self._left[target]
            self._target = target
        if self.cfg.shortcut and self._far_transit(x0, mean):
            self.transit_steps += 1
            self._warm = None
            return self._guard(x0, self._straight(x0, mean))
        nlp = self._solver()
        radius = self._enclosing[target - 1]
        p, w0, lx0, lg0 = self._initial_guess(nlp, ledger, x0, mean, radius, in_hole, target)
        t0 = time.perf_counter()
        w, lam_x, lam_g, ok, status = nlp.solve(p, w0, lx0, lg0)
        if ok and np.all(np.isfinite(w)) and nlp.violation(w, x0) > _VIOLATION_TOL:
            # not converged far enough for the applied step (a cold start, typically): carry on once
            self.resolves += 1
            w, lam_x, lam_g, ok, status = nlp.solve(p, w, lam_x, lam_g)
        self.solve_ms.append(1e3 * (time.perf_counter() - t0))
        self.solves += 1
        self.statuses[status] = self.statuses.get(status, 0) + 1
        if ok and np.all(np.isfinite(w)) and nlp.violation(w, x0) <= _VIOLATION_TOL:
            self._warm, self._warm_target = (w, lam_x, lam_g), target
            u, _ = nlp.decode(w)
            return self._guard(x0, x0 + u[0])
        self.fallbacks += 1
        self.fallback_steps.append(ledger.k)
        self._warm = None
        return self._guard(x0, self.fallback.step(ledger, x0, in_hole, target))

    def stats(self) -> dict:
        ms = np.array(self.solve_ms) if self.solve_ms else np.array([np.nan])
        return {"mpc_solve_ms_median": float(np.median(ms)), "mpc_solve_ms_p95": float(np.percentile(ms, 95)),
                "mpc_fallbacks": self.fallbacks, "mpc_builds": self.builds, "mpc_solves": self.solves,
                "mpc_resolves": self.resolves,
                "mpc_transit_steps": self.transit_steps, "mpc_guess_shifted": self.guesses[0],
                "mpc_guess_best_step": self.guesses[1], "mpc_guess_seed": self.guesses[2],
                "mpc_clipped": self.clipped, "mpc_horizon": self.cfg.horizon, "mpc_solver": self.cfg.solver,
                "mpc_statuses": dict(self.statuses)}

    # -- pieces ---------------------------------------------------------------------------------------
    def _solver(self) -> TeamNLP:
        if self._nlp is None:
            g = self.grid
            self._nlp = TeamNLP(self.cfg, self.N, self.v_max, g.resolution, g.lower, g.upper, self.mass_cov)
            self.builds += 1
        return self._nlp

    def _far_transit(self, x0: np.ndarray, mean: np.ndarray) -> bool:
        """Every agent further than (H + 1)·v_max + the enclosing radius + the deposit reach from the hole."""
        g = self.grid
        reach = ((self.cfg.horizon + 1) * self.v_max + self._enclosing.max()
                 + (max(g.window) + 1) * g.resolution + self.cfg.trust_radius)
        if not np.all(np.linalg.norm(x0 - mean, axis=1) > reach):
            return False
        if self.cfg.separation > 0 and self.N > 1:
            nxt = self._straight(x0, mean)
            d = np.linalg.norm(nxt[:, None] - nxt[None], axis=2) + np.eye(self.N) * 1e300
            return bool(d.min() >= self.cfg.separation)
        return True

    def _straight(self, x0: np.ndarray, mean: np.ndarray) -> np.ndarray:
        d = mean - x0
        dist = np.linalg.norm(d, axis=1, keepdims=True)
        return x0 + np.minimum(self.v_max, dist) * d / np.maximum(dist, 1e-300)

    def _guard(self, x0: np.ndarray, new: np.ndarray) -> np.ndarray:
        """Clip to the domain, then make sure no step is longer than v_max in floating point."""
        g = self.grid
        new = np.minimum(np.maximum(new, g.lower), g.upper)
        step = new - x0
        norm = np.linalg.norm(step, axis=1)
        over = norm > self.v_max
        if over.any():
            self.clipped += int(over.sum())
            step[over] *= (self.v_max / norm[over])[:, None]
            new = x0 + step
            while np.any(np.linalg.norm(new - x0, axis=1) > self.v_max):   # rounding: shave a hair
                step *= 1.0 - 1e-12
                new = x0 + step
        return new

    def _initial_guess(self, nlp: TeamNLP, ledger, x0, mean, radius, in_hole, target):
        """Parameters and initial guess, the models taken at the guess: the lowest objective among the
        shifted previous solution, the best single step (then hold) and — when there is no previous
        solution, when it deposits into surplus (c̃ > 0: an agent may sit on a plateau its local model
        cannot see past), or every ``seed_every`` steps — the deficit seed."""
        counts, weights = self._counts(ledger, target)
        candidates = []

        def add(w, lx, lg):
            _, x = nlp.decode(w)
            models = self.models(ledger, x, counts, weights)
            candidates.append((nlp.parameters(x0, models, x, mean, radius), w, lx, lg))
            return models

        zeros = (np.zeros(nlp.n_w), np.zeros(nlp.n_g))
        seed = True
        if self._warm is not None and self._warm_target == target:
            models = add(*nlp.shift(*self._warm))
            self._since_seed += 1
            every = self.cfg.seed_every
            seed = models[:, 0].max() > 0.0 or bool(every and self._since_seed >= every)
        add(nlp.encode(*self._best_step(ledger, x0, in_hole, target, counts[0], weights)), *zeros)
        if seed:
            self._since_seed = 0
            add(nlp.encode(*self._seed(ledger, x0, in_hole, target, counts[0], weights)), *zeros)
        scores = [float(nlp.objective(c[1], c[0])) for c in candidates]
        best = int(np.argmin(scores))
        self.guesses[best if self._warm is not None and self._warm_target == target else best + 1] += 1
        return candidates[best]

    def _best_step(self, ledger, x0: np.ndarray, in_hole: np.ndarray, target: int, counts, weights):
        """The best single step, then hold: each agent in the hole takes, among its position and the cell
        centres within v_max (a lattice of stride ≈ v_max/5), the point of lowest c̃ plus its overlap with
        the earlier agents' choices; an agent in transit steps straight at the hole. (u, x), (H, N, 2)."""
        H, g = self.cfg.horizon, self.grid
        mean = g.means[target - 1]
        first = self._straight(x0, mean)
        inside = np.flatnonzero(in_hole)
        if len(inside):
            n2_inv = np.linalg.inv(2.0 * self.mass_cov)
            n2_0 = 1.0 / (2.0 * math.pi * math.sqrt(np.linalg.det(2.0 * self.mass_cov)))
            here = self.models(ledger, x0[inside], np.broadcast_to(counts, (len(inside), len(counts))), weights)
            chosen = []
            for r, j in enumerate(inside):
                cells, pts = self._disc_cells(x0[j])
                vals = self.models.at_cells(ledger, cells, counts, weights)
                pts = np.concatenate([x0[j][None], pts])
                c = np.concatenate([[here[r, 0]], vals[:, 0]])
                W = np.concatenate([[here[r, 6]], vals[:, 1]])
                score = c.copy()
                for p, Wp in chosen:
                    dd = pts - p
                    score += n2_0 * np.exp(-0.5 * np.einsum("pi,ij,pj->p", dd, n2_inv, dd)) * (W + Wp)
                i = int(np.argmin(score))
                first[j] = pts[i]
                chosen.append((pts[i], W[i]))
        x = np.empty((H, self.N, 2))
        x[0] = first
        for t in range(1, H):
            x[t] = np.where(in_hole[:, None], first, self._straight(x[t - 1], mean))
        return x - np.concatenate([x0[None], x[:-1]]), x

    def _disc_cells(self, centre: np.ndarray):
        """Flat indices and centres of the lattice cells whose centre is within v_max of ``centre``."""
        g = self.grid
        cell = np.floor((centre - g.lower) / g.resolution).astype(np.int64)
        ix = cell[0] + self._disc[:, 0]
        iy = cell[1] + self._disc[:, 1]
        pts = g.lower + (np.stack([ix, iy], axis=1) + 0.5) * g.resolution
        ok = ((ix >= 0) & (ix < g.shape[0]) & (iy >= 0) & (iy < g.shape[1])
              & (np.linalg.norm(pts - centre, axis=1) <= self.v_max))
        return ix[ok] * g.shape[1] + iy[ok], pts[ok]

    def _counts(self, ledger, target: int) -> tuple[np.ndarray, np.ndarray]:
        """Counts (H·N, 3) and weights (3,) at which the horizon's deposits are valued (stage-major).

        Stage t's deposits land at M_t = M + N·t. Without look-ahead that is the only count. With it, a
        deposit is valued over its memory until the hole's next visit, T steps on: the trapezoid average of
        the one-deposit change at M_t, M_t + NT/2, M_t + NT with the 1/M′ of V = Σ|e|dA/M′, normalised to
        unit weight. T is the hole's last absence (steps from the team's departure to its return), the
        mean over the other holes before its first return, and 0 — no look-ahead — before any."""
        M_t = ledger.M + self.N * np.arange(1, self.cfg.horizon + 1, dtype=float)
        if not self.cfg.lookahead:
            return np.repeat(M_t, self.N)[:, None], np.ones(1)
        seen = list(self._absence.values())
        dM = self.N * self._absence.get(target, float(np.mean(seen)) if seen else 0.0)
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
            reach = self.cfg.seed_radius or self._enclosing[target - 1] + max(g.window) * g.resolution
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
        an agent holds (in the hole) or heads for the hole's mean (in transit)."""
        H = self.cfg.horizon
        cells, pts = self._seed_points(target)
        maps = self.models.at_cells(ledger, cells, counts, weights)
        per_step, W = maps[:, 0].copy(), maps[:, 1]
        n2_inv = np.linalg.inv(2.0 * self.mass_cov)
        n2_0 = 1.0 / (2.0 * math.pi * math.sqrt(np.linalg.det(2.0 * self.mass_cov)))
        x = np.zeros((H, self.N, 2))
        for j in range(self.N):
            n = np.ceil(np.linalg.norm(pts - x0[j], axis=1) / self.v_max - 1e-9)
            travel = 0.0 if in_hole[j] else 1.0
            score = np.where(n >= H, H * travel + 2.0 * (n - H), n * travel + (H - n) * per_step)
            score[per_step >= 1.0 - 1e-9] = np.inf      # c̃ = 1: no ρ* within reach of the deposit
            i = int(np.argmin(score))
            if np.isinf(score[i]):
                tgt, stay = (x0[j] if in_hole[j] else self.grid.means[target - 1]), 0
            else:
                tgt, stay = pts[i], max(H - int(n[i]), 0)
            d = tgt - x0[j]
            L = float(np.linalg.norm(d))
            reach = np.minimum(self.v_max * np.arange(1, H + 1), L)
            x[:, j] = x0[j] + (np.outer(reach / L, d) if L > 0 else 0.0)
            if stay:                                      # the overlap terms of this agent's stay at tgt
                dd = pts - tgt
                q = np.einsum("pi,ij,pj->p", dd, n2_inv, dd)
                per_step += stay * n2_0 * np.exp(-0.5 * q) * (W + W[i])
        u = x - np.concatenate([x0[None], x[:-1]])
        return u, x
