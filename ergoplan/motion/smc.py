"""The SMC peer: Spectral Multiscale Coverage of Mathew & Mezić (2011), "Metrics for ergodicity and
design of ergodic dynamics for multi-agent systems", first-order (kinematic) case.

On the rectangle U = [l, u] (the grid's extent, side lengths L = u − l) the basis is the Neumann
cosine family

    f_k(x) = (1/h_k) · cos(k_1 π (x_1 − l_1)/L_1) · cos(k_2 π (x_2 − l_2)/L_2),   k ∈ {0..K−1}²,
    h_k    = (∫_U cos²(k_1 π x_1/L_1) cos²(k_2 π x_2/L_2) dx)^{1/2} = (L_1 L_2 e_{k_1} e_{k_2})^{1/2},
             e_0 = 1, e_{k>0} = 1/2                                             (so ‖f_k‖ = 1),

with K = ``problem.smc.modes`` modes per axis. The pieces of the paper, in discrete time
(t = the number of deposits per agent, unit time step):

    φ_k   = ⟨ρ*, f_k⟩                          reference coefficients (paper's μ_k). Computed from the
                                               project's grid ρ* (``grid.rho_star``, cell-centre quadrature,
                                               Σρ*·dA = 1) — the very density the ledger scores against;
    c_k   = (1/(N t)) Σ_{i<t} Σ_j f_k(x_j^i)   team- and time-averaged trajectory coefficients;
    Λ_k   = (1 + ‖k‖²)^{−3/2}                  Sobolev weights, s = (n+1)/2 with n = 2;
    Φ     = Σ_k Λ_k (c_k − φ_k)²               the ergodic metric (reported as ``smc_metric``);
    S_k   = C_k − N t φ_k = N t (c_k − φ_k)    C_k = Σ_{i<t} Σ_j f_k(x_j^i), kept incrementally;
    B_j   = Σ_k Λ_k S_k ∇f_k(x_j)
    x_j  ← x_j − v_max_j · B_j/‖B_j‖           the feedback law (u_j = −u_max B_j/‖B_j‖), held when B_j = 0
                                               (v_max less a few ulps, so |Δx| ≤ v_max in floating point).

(Writing S_k = t(c_k − φ_k) instead changes S_k by the factor N, which the normalisation of B_j
removes.)

The trajectory enters as point samples f_k(x_j) (the paper's delta trajectories), not through the
ledger's Gaussian deposit; the ledger still scores the run (V_k), so the comparison is direct.

Step-0 convention: the simulator deposits positions[0] itself and then calls ``step`` with the
positions it has just deposited. ``step`` therefore first adds those positions to C_k, so C_k always
holds exactly the positions the ledger holds (checked against ``ledger.M`` every step), then moves.

Walls: ∇f_k has no normal component on ∂U, so an agent clipped onto a wall would have B_j's normal
component exactly 0 there and could never leave it. A step that would cross a wall is instead folded
back (reflected) — the mirror image under which the cosine basis is even. Reflection only shortens
the displacement (|step| ≤ v_max) and keeps x ∈ U.

No-go zones (``grid.zones``) are walls too: a step p → q that would end in or cross a zone is folded
back off the boundary where it first meets it (q mirrored in the line through the contact point c with
the boundary's normal n, q ← q − 2((q − c)·n)n, then the domain walls again), up to ``_BOUNCES`` times;
for a convex zone one fold already clears it (p and the mirrored q lie on the free side of the edge's
line). A fold never lengthens the step (|q' − p| ≤ |c − p| + |q − c|). A step still blocked after the
folds (a corner of a concave zone, say) is shortened to just before the zone (``zones.clip``), the same
guard the simulator applies to every motion; ``stats`` counts both (``smc_zone_reflections``,
``smc_zone_clips``).

Cost per step: O(K²·N) numpy, no BLAS (einsum without ``optimize``), so results do not depend on the
BLAS thread count of the process (a Dask worker and the CLI give bit-identical runs).
"""
from __future__ import annotations

import math

import numpy as np

from .. import libm

#: folds off no-go zones tried per blocked step before it is shortened instead
_BOUNCES = 4


class CosineBasis:
    """The normalised cosine basis f_k on the rectangle [lower, upper] with ``modes`` modes per axis.

    ``k`` runs over 0..modes−1 on each axis; arrays over the mode grid are indexed ``[k_1, k_2]``.
    """

    def __init__(self, lower, upper, modes: int):
        if isinstance(modes, bool) or not isinstance(modes, (int, np.integer)) or modes < 1:
            raise ValueError(f"modes must be an integer >= 1, got {modes!r}")
        self.lower = np.array(lower, dtype=float)
        self.upper = np.array(upper, dtype=float)
        self.length = self.upper - self.lower                      # L, grid units
        if not np.all(self.length > 0):
            raise ValueError(f"empty domain {self.lower.tolist()}..{self.upper.tolist()}")
        self.modes = int(modes)
        k = np.arange(self.modes, dtype=float)
        self.k = k
        self.omega = np.stack([k * math.pi / self.length[0], k * math.pi / self.length[1]])  # (2, K) rad/unit
        e = np.where(k == 0, 1.0, 0.5)
        self.h = np.sqrt(self.length[0] * self.length[1] * np.outer(e, e))   # (K, K)
        self.inv_h = 1.0 / self.h
        self.weights = libm.power(1.0 + k[:, None] ** 2 + k[None, :] ** 2, -1.5)    # Λ_k, (K, K)

    # -- per-axis factors ---------------------------------------------------------------------------
    def _phase(self, points: np.ndarray, axis: int) -> np.ndarray:
        """(n, K) k π (x − l)/L for the points' ``axis`` coordinate."""
        return np.multiply.outer(points[:, axis] - self.lower[axis], self.omega[axis])

    def values(self, points) -> np.ndarray:
        """f_k at ``points`` (n, 2): (n, K, K)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        cx, cy = libm.cos(self._phase(pts, 0)), libm.cos(self._phase(pts, 1))
        return np.einsum("ja,jb->jab", cx, cy) * self.inv_h

    def sum_values(self, points) -> np.ndarray:
        """Σ_j f_k(x_j) over ``points`` (n, 2): (K, K)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        cx, cy = libm.cos(self._phase(pts, 0)), libm.cos(self._phase(pts, 1))
        return np.einsum("ja,jb->ab", cx, cy) * self.inv_h

    def axis_values(self, x, axis: int) -> np.ndarray:
        """cos(k π (x − l)/L) along ``axis`` for coordinates ``x`` (any shape): shape + (K,). f_k(x) is
        the product of the two axes' values times 1/h_k."""
        return libm.cos(np.multiply.outer(np.asarray(x, dtype=float) - self.lower[axis], self.omega[axis]))

    def separable_coefficients(self, values: np.ndarray, xs: np.ndarray, ys: np.ndarray, cell_area: float) -> np.ndarray:
        """``grid_coefficients`` summed one axis at a time (O(cells·K), not O(cells·K²); equal to rounding)."""
        cx, cy = self.axis_values(xs, 0), self.axis_values(ys, 1)
        half = np.einsum("xa,xy->ay", cx, np.asarray(values, dtype=float))
        return np.einsum("ay,yb->ab", half, cy) * self.inv_h * cell_area

    def weighted_gradient(self, W: np.ndarray, points) -> np.ndarray:
        """Σ_k W_k ∇f_k(x_j) for each point (n, 2) → (n, 2); W is (K, K)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        px, py = self._phase(pts, 0), self._phase(pts, 1)
        cx, cy, sx, sy = libm.cos(px), libm.cos(py), libm.sin(px), libm.sin(py)
        Wh = W * self.inv_h
        gx = -np.einsum("ja,ab,jb->j", sx * self.omega[0], Wh, cy)
        gy = -np.einsum("ja,ab,jb->j", cx, Wh, sy * self.omega[1])
        return np.stack([gx, gy], axis=1)

    # -- coefficients of a density on a grid ------------------------------------------------------
    def grid_coefficients(self, values: np.ndarray, xs: np.ndarray, ys: np.ndarray, cell_area: float) -> np.ndarray:
        """⟨g, f_k⟩ ≈ Σ_c g(x_c) f_k(x_c) dA for ``values`` (nx, ny) at cell centres ``xs`` × ``ys``: (K, K)."""
        cx = libm.cos(np.multiply.outer(np.asarray(xs, dtype=float) - self.lower[0], self.omega[0]))   # (nx, K)
        cy = libm.cos(np.multiply.outer(np.asarray(ys, dtype=float) - self.lower[1], self.omega[1]))   # (ny, K)
        return np.einsum("xa,xy,yb->ab", cx, np.asarray(values, dtype=float), cy) * self.inv_h * cell_area

    def metric(self, c: np.ndarray, phi: np.ndarray) -> float:
        """Φ = Σ_k Λ_k (c_k − φ_k)² (dimensionless·area⁻¹)."""
        return float((self.weights * (c - phi) ** 2).sum())


def reference_coefficients(grid, modes: int, separable: bool = False) -> tuple[CosineBasis, np.ndarray]:
    """The basis on ``grid``'s rectangle with ``modes`` modes per axis and ρ*'s coefficients φ_k = ⟨ρ*, f_k⟩
    (cell-centre quadrature): the SMC's (``grid_coefficients``), or summed one axis at a time
    (``separable``: the ergodic metric of every run, equal to rounding and far cheaper on large grids)."""
    basis = CosineBasis(grid.lower, grid.upper, modes)
    xs, ys = grid.centres()
    coefficients = basis.separable_coefficients if separable else basis.grid_coefficients
    return basis, coefficients(grid.rho_star, xs, ys, grid.cell_area)


class SMCMotion:
    """Mathew & Mezić's first-order SMC feedback as a motion model: ``step(ledger, positions, …)``.

    It ignores holes and the schedule (``in_hole`` and ``target`` are unused); the simulator runs it
    with schedule "none" and law None. State: C_k (K, K) and the number of deposits per agent t.
    """

    name = "smc"
    stateful = True
    airborne = None   # sorties: (N,) bool, the agents that deposited at the latest step (the Mission sets it)
    hold = None       # sorties: (N,) bool, the agents the Mission moves itself (home, ground)

    def __init__(self, problem, grid, n_agents: int):
        self.grid = grid
        self.deposits = 0                  # sorties: the deposits included in C (N·t without)
        self.n_agents = int(n_agents)
        self.v_max = float(problem.agents.v_max)
        # a few ulps under v_max, so that the rounding of x + step never measures above v_max
        margin = 8.0 * float(np.spacing(max(np.abs(grid.lower).max(), np.abs(grid.upper).max(), self.v_max)))
        self._step_len = max(self.v_max - margin, 0.5 * self.v_max)
        if problem.agents.mixed_speed(self.n_agents):   # a mixed team: each agent its own v_max (N, 1)
            vs = problem.agents.v_max_of(self.n_agents)
            margins = 8.0 * np.spacing(np.maximum(max(np.abs(grid.lower).max(), np.abs(grid.upper).max()), vs))
            self._step_len = np.maximum(vs - margins, 0.5 * vs)[:, None]
        self.basis, self.phi = reference_coefficients(grid, problem.smc.modes)   # f_k, φ_k
        self.C = np.zeros_like(self.phi)   # Σ_{i<t} Σ_j f_k(x_j^i)
        self.t = 0                         # deposits per agent included in C
        self._last: np.ndarray | None = None
        self.zones = getattr(grid, "zones", None)   # maps.zones.Zones or None
        self.zone_reflections = 0          # agent-steps folded back off a zone
        self.zone_clips = 0                # agent-steps the folds could not free: shortened to the zone

    @property
    def coefficients(self) -> np.ndarray:
        """c_k = C_k/(N t), the team- and time-averaged trajectory coefficients."""
        return self.C / self._count()

    def _count(self):
        """The deposits C holds: N·t, or the airborne agents' with sorties."""
        return self.n_agents * self.t if self.airborne is None else self.deposits

    def direction(self, positions: np.ndarray) -> np.ndarray:
        """B_j = Σ_k Λ_k S_k ∇f_k(x_j) for the current C_k (n, 2)."""
        S = self.C - self._count() * self.phi
        return self.basis.weighted_gradient(self.basis.weights * S, positions)

    def step(self, ledger, positions: np.ndarray, in_hole=None, target=None) -> np.ndarray:
        """Next (N, 2) positions: include ``positions`` (the ledger's latest deposit) in C_k, then
        move every agent v_max against B_j (held where B_j = 0), folded back at the walls."""
        positions = np.asarray(positions, dtype=float)
        if positions.shape != (self.n_agents, 2):
            raise ValueError(f"positions must have shape ({self.n_agents}, 2), got {positions.shape}")
        if self.airborne is None:
            self.C += self.basis.sum_values(positions)
        else:   # sorties: an agent on the ground deposited nothing
            mask = np.asarray(self.airborne, dtype=bool)
            if mask.any():
                self.C += self.basis.sum_values(positions[mask])
            self.deposits += int(mask.sum())
        self.t += 1
        if ledger is not None and ledger.M != self._count():
            raise RuntimeError(f"SMC coefficient sums hold {self.t} deposits per agent but the ledger holds "
                               f"{ledger.M / self.n_agents:g}: call step once after every deposit")
        B = self.direction(positions)
        norm = np.sqrt((B * B).sum(axis=1))
        move = np.zeros_like(B)
        live = norm > 0.0
        step_len = self._step_len if np.ndim(self._step_len) == 0 else self._step_len[live]
        move[live] = -step_len * B[live] / norm[live, None]
        out = _reflect(positions + move, self.grid.lower, self.grid.upper)
        if self.zones is not None:
            out = self._off_zones(positions, out)
        self._last = out
        return out

    def _off_zones(self, positions: np.ndarray, proposed: np.ndarray) -> np.ndarray:
        """``proposed`` with every step that ends in or crosses a zone folded back off it (module
        docstring), or shortened to just before it when the folds do not free it."""
        zones, lower, upper = self.zones, self.grid.lower, self.grid.upper
        blocked = zones.segments_blocked(positions, proposed)
        if not blocked.any():
            return proposed
        out = proposed.copy()
        for j in np.flatnonzero(blocked):
            p, q = positions[j], out[j]
            self.zone_reflections += 1
            for _ in range(_BOUNCES):
                hit = zones.first_contact(p, q)
                if hit is None:
                    break
                t, n = hit
                c = p + t * (q - p)
                q = _reflect((q - 2.0 * float((q - c) @ n) * n)[None], lower, upper)[0]
            else:
                if zones.segments_blocked(p[None], q[None])[0]:
                    self.zone_clips += 1
                    q = zones.clip(p, q)
            out[j] = q
        return out

    def stats(self) -> dict:
        """Mode count and Φ over every deposit of the run (positions[0..K], the last step's output included)."""
        out = {"smc_modes": self.basis.modes}
        if self.t:
            C, t = self.C, self.t
            if self._last is not None:
                C, t = C + self.basis.sum_values(self._last), t + 1
            out["smc_metric"] = self.basis.metric(C / (self.n_agents * t), self.phi)
        if self.zones is not None:
            out["smc_zone_reflections"] = self.zone_reflections
            out["smc_zone_clips"] = self.zone_clips
        return out


def _reflect(points: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Fold points that crossed a wall back inside [lower, upper] (one reflection per wall; a final
    clip covers steps longer than the domain and rounding). Never lengthens a displacement."""
    p = np.where(points < lower, 2.0 * lower - points, points)
    p = np.where(p > upper, 2.0 * upper - p, p)
    return np.minimum(np.maximum(p, lower), upper)
