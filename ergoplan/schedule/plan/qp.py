"""The plan's QP, assembled by pure functions (solved in ``solver``).

With the order fixed, the event times and the region masses at any fixed *fraction* of a visit's
segment are affine in the dwell times D, so sampling each segment at fixed fractions (the trapezoid
rule in k) makes the errors affine in D and the objective an LP in epigraph form. The QP is *lifted*:
the masses and times at every visit start are variables tied by the visit dynamics, as in MPC, so each
row is short and the KKT system sparse (``make_pattern`` fixes the sparsity once per size, ``assemble``
fills the values). What depends on D non-linearly — the 1/(k+1) weights and the dwell segments'
lengths in the quadrature, and Theorem 1 (eq. 9), bilinear as D_n·Z_Ω1(s_n) > R_n·Z_Ω2(s_n) — is
linearised at the current iterate (``weight_gradient``, ``theorem1_linearised``); ``PlanSolver``
iterates. Units: steps for times, team-step mass units for Z.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .model import PlanInputs, Slots, dwell_rates, overfill_price, transit_rates

INF = 1e30  # "no bound" for OSQP (it clips at OSQP_INFTY)


# ---------------------------------------------------------------------------------------------
# the fixed sparsity pattern of the QP (lifted form: masses and times at each slot start are
# variables tied by the visit dynamics, so every row is short and the KKT system stays sparse)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Pattern:
    """Index structure of the QP for ``size`` slots, m holes and Q dwell sub-intervals.

    Variables x = [D (size) | Z (size+1, m+1) | τ (size+1) | s (points, m+1) | o (size)]: dwell steps,
    the team-step masses and the time at every slot start (and at the end), the epigraph s ≥ |e| of the
    errors at the sample points, and each visit's overfill o_n ≥ Z_{n+1,i_n} − (1+δ)·t_{i_n}(τ_{n+1}+1)
    (the visited hole's mass above its share at departure, team-step units). Sample points: per slot n its start (kind 0), its arrival (1) and the
    dwell points a_n + (q/Q)·D_n, q = 1..Q−1 (2); one final point at the horizon (3).

    Rows: epigraph s − e ≥ c and s + e ≥ −c; visit dynamics Z_{n+1} = Z_n + R_n·tr_n + D_n·dw_n and
    τ_{n+1} = τ_n + R_n + D_n; the initial state; the horizon τ_size = K; the box on D; Theorem 1
    the first-order expansion of D_n·Z_{n,Ω1} ≥ R_n·Z_{n,Ω2} + margin; the overfill rows and o ≥ 0. The pattern holds every entry that can
    be non-zero for any order, number of active slots and calibration, so ``update(Ax=…)`` keeps it.
    """

    size: int
    m: int
    Q: int
    point_slot: np.ndarray     # (P,) slot of each point (the final point: size)
    point_kind: np.ndarray     # (P,) 0 start, 1 arrival, 2 dwell interior, 3 final
    point_theta: np.ndarray    # (P,) fraction of the dwell (interior points), else 0
    A_rows: np.ndarray         # (nnz,) COO rows, in the order ``assemble`` produces values
    A_cols: np.ndarray         # (nnz,) COO columns
    A_shape: tuple[int, int]
    A_perm: np.ndarray         # COO entry order → CSC data order
    A_csc_indices: np.ndarray
    A_csc_indptr: np.ndarray

    @property
    def n_points(self) -> int:
        return len(self.point_slot)

    @property
    def n_regions(self) -> int:
        return self.m + 1

    # variable offsets
    @property
    def iZ(self) -> int:
        return self.size

    @property
    def itau(self) -> int:
        return self.size + (self.size + 1) * self.n_regions

    @property
    def i_s(self) -> int:
        return self.itau + self.size + 1

    @property
    def i_o(self) -> int:
        return self.i_s + self.n_points * self.n_regions

    @property
    def n_vars(self) -> int:
        return self.i_o + self.size

    # row offsets
    @property
    def row_blocks(self) -> dict[str, tuple[int, int]]:
        size, R1, nE = self.size, self.n_regions, self.n_points * self.n_regions
        edges = np.cumsum([0, nE, nE, size * R1, size, R1 + 1, 1, size, size, size, size])
        names = ["upper", "lower", "dynZ", "dyntau", "init", "horizon", "box", "theorem1", "overfill", "obox"]
        return {k: (int(edges[i]), int(edges[i + 1])) for i, k in enumerate(names)}


def make_pattern(size: int, m: int, Q: int = 2) -> Pattern:
    """Build the index structure once for ``size`` slots, ``m`` holes and ``Q`` dwell sub-intervals."""
    if size < 1 or m < 1 or Q < 1:
        raise ValueError("make_pattern: size, m and Q must be >= 1")
    slot, kind, theta = [], [], []
    for n in range(size):
        slot += [n, n]
        kind += [0, 1]
        theta += [0.0, 0.0]
        for q in range(1, Q):
            slot.append(n)
            kind.append(2)
            theta.append(q / Q)
    slot.append(size)
    kind.append(3)
    theta.append(0.0)
    point_slot = np.array(slot, dtype=np.int64)
    point_kind = np.array(kind, dtype=np.int64)
    point_theta = np.array(theta)
    pat0 = Pattern(size, m, Q, point_slot, point_kind, point_theta, *([None] * 6))
    rows, cols = _pattern_coo(pat0)
    n_rows = pat0.row_blocks["obox"][1]
    n_vars = pat0.n_vars
    order = np.lexsort((rows, cols))
    indptr = np.zeros(n_vars + 1, dtype=np.int64)
    np.add.at(indptr, cols + 1, 1)
    indptr = np.cumsum(indptr)
    return Pattern(size, m, Q, point_slot, point_kind, point_theta, rows, cols, (n_rows, n_vars), order,
                   rows[order].astype(np.int64), indptr)


def _pattern_coo(pat: Pattern) -> tuple[np.ndarray, np.ndarray]:
    """COO (rows, cols) of A; ``_values`` yields the values in exactly this order."""
    size, R1, P = pat.size, pat.n_regions, pat.n_points
    rb = pat.row_blocks
    p = np.repeat(np.arange(P), R1)
    r = np.tile(np.arange(R1), P)
    n = pat.point_slot[p]
    interior = pat.point_kind[p] == 2
    rows, cols = [], []
    for block, sign in (("upper", 1), ("lower", 1)):
        base = rb[block][0] + p * R1 + r
        rows += [base, base, base, base[interior]]
        cols += [pat.i_s + p * R1 + r, pat.iZ + n * R1 + r, pat.itau + n, n[interior]]
    ns = np.repeat(np.arange(size), R1)
    rs = np.tile(np.arange(R1), size)
    base = rb["dynZ"][0] + ns * R1 + rs
    rows += [base, base, base]
    cols += [pat.iZ + (ns + 1) * R1 + rs, pat.iZ + ns * R1 + rs, ns]
    base = rb["dyntau"][0] + np.arange(size)
    rows += [base, base, base]
    cols += [pat.itau + np.arange(size) + 1, pat.itau + np.arange(size), np.arange(size)]
    rows += [rb["init"][0] + np.arange(R1), [rb["init"][0] + R1]]
    cols += [pat.iZ + np.arange(R1), [pat.itau]]
    rows += [[rb["horizon"][0]]]
    cols += [[pat.itau + size]]
    rows += [rb["box"][0] + np.arange(size)]
    cols += [np.arange(size)]
    nt = np.repeat(np.arange(size), 1 + R1)
    rt = np.tile(np.arange(1 + R1), size)              # 0: D_n, 1 + r: Z_{n,r}
    rows += [rb["theorem1"][0] + nt]
    cols += [np.where(rt == 0, nt, pat.iZ + nt * R1 + rt - 1)]
    no = np.repeat(np.arange(size), pat.m + 2)
    ro = np.tile(np.arange(pat.m + 2), size)           # 0..m−1: Z_{n+1,r+1}, m: τ_{n+1}, m+1: o_n
    rows += [rb["overfill"][0] + no]
    cols += [np.where(ro < pat.m, pat.iZ + (no + 1) * R1 + ro + 1,
                      np.where(ro == pat.m, pat.itau + no + 1, pat.i_o + no))]
    rows += [rb["obox"][0] + np.arange(size)]
    cols += [pat.i_o + np.arange(size)]
    return (np.concatenate([np.asarray(x, dtype=np.int64) for x in rows]),
            np.concatenate([np.asarray(x, dtype=np.int64) for x in cols]))


# ---------------------------------------------------------------------------------------------
# assembly (pure): the QP's values at a reference dwell vector
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class QPData:
    """One QP in OSQP form: min ½xᵀPx + qᵀx s.t. l ≤ Ax ≤ u (A's data in the pattern's CSC order)."""

    P: sp.csc_matrix
    q: np.ndarray
    A_data: np.ndarray
    l: np.ndarray
    u: np.ndarray
    weights: np.ndarray     # (P,) objective weight of each sample point (steps / (k+1))

    def A(self, pattern: Pattern) -> sp.csc_matrix:
        return sp.csc_matrix((self.A_data, pattern.A_csc_indices, pattern.A_csc_indptr),
                             shape=pattern.A_shape)


def point_times(pattern: Pattern, slots: Slots, k0: float, D: np.ndarray) -> np.ndarray:
    """(P,) time of each sample point (steps) for dwell times D."""
    R = slots.transit * slots.active
    D = np.asarray(D, dtype=float) * slots.active
    starts = k0 + np.concatenate([[0.0], np.cumsum(R + D)])  # (size+1,)
    n = pattern.point_slot
    nn = np.minimum(n, pattern.size - 1)
    t = starts[n].copy()
    body = (pattern.point_kind == 1) | (pattern.point_kind == 2)
    t[body] += R[nn[body]]
    inner = pattern.point_kind == 2
    t[inner] += pattern.point_theta[inner] * D[nn[inner]]
    return t


def point_weights(pattern: Pattern, slots: Slots, k0: float, D_ref: np.ndarray) -> np.ndarray:
    """(P,) trapezoid weight / (k+1) of each point: Σ_k f(k) ≈ Σ_p w_p f(p), segments at D_ref."""
    R = slots.transit * slots.active
    D = np.asarray(D_ref, dtype=float) * slots.active
    Q = pattern.Q
    n = pattern.point_slot
    kind = pattern.point_kind
    w = np.zeros(pattern.n_points)
    size = pattern.size
    nn = np.minimum(n, size - 1)
    w[kind == 0] += R[nn[kind == 0]] / 2                  # transit [start, arrival], one interval
    w[kind == 1] += R[nn[kind == 1]] / 2
    w[kind == 1] += D[nn[kind == 1]] / (2 * Q)            # dwell [arrival, next start], Q intervals
    w[kind == 2] += D[nn[kind == 2]] / Q
    prev = n - 1                                          # a slot's start closes the previous dwell
    closing = (kind == 0) & (prev >= 0)
    w[closing] += D[prev[closing]] / (2 * Q)
    w[kind == 3] += D[size - 1] / (2 * Q)
    return w / (point_times(pattern, slots, k0, D) + 1.0)


def slot_states(inputs: PlanInputs, slots: Slots, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Team-step masses Z (size+1, m+1) and times τ (size+1,) at every slot start for dwell D."""
    R = slots.transit * slots.active
    D = np.asarray(D, dtype=float) * slots.active
    tr = transit_rates(inputs, slots.previous)
    dw = dwell_rates(inputs, slots.holes)
    steps = R[:, None] * tr + D[:, None] * dw
    Z = inputs.Z0 + np.concatenate([np.zeros((1, inputs.n_holes + 1)), np.cumsum(steps, axis=0)])
    tau = inputs.k0 + np.concatenate([[0.0], np.cumsum(R + D)])
    return Z, tau


def theorem1_linearised(inputs: PlanInputs, slots: Slots, D_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Theorem 1 (eq. 9) for slot n, D_n·Z_{n,Ω1} > R_n·Z_{n,Ω2}, by its first-order expansion at
    D_ref (exact there, second-order error (D_n − D̄_n)(Z_{n,0} − Z̄_{n,0}) around it), divided by Z̄_{n,0}:

        D_n + (D̄_n / Z̄_{n,0})·Z_{n,0} − (R_n / Z̄_{n,0})·Σ_{r≥1} Z_{n,r} ≥ D̄_n + margin.

    Returns the coefficients on Z_{n,0}, on Z_{n,r≥1} and the right-hand side (each (size,))."""
    Z, _ = slot_states(inputs, slots, D_ref)
    Z1 = np.maximum(Z[:-1, 0], 1e-9)
    D = np.asarray(D_ref, dtype=float) * slots.active
    R = slots.transit * slots.active
    return D / Z1, -R / Z1, D + inputs.margin


def weight_gradient(inputs: PlanInputs, pattern: Pattern, slots: Slots, D_ref: np.ndarray) -> np.ndarray:
    """(size,) ∂/∂D of Σ_p w_p(D)·cost_p(D_ref) at D_ref: how the quadrature weights (dwell lengths and
    the 1/(k+1) factors) move with the dwell times. Added to the QP's linear term, it makes the
    frozen-weight QP a first-order model of the full objective (sequential convex programming)."""
    size, Q = pattern.size, pattern.Q
    D = np.asarray(D_ref, dtype=float) * slots.active
    tau1 = point_times(pattern, slots, inputs.k0, D) + 1.0
    E = inputs.cost(point_errors(inputs, pattern, slots, D), tau1).sum(axis=1)   # (P,)
    w = point_weights(pattern, slots, inputs.k0, D)
    L = w * tau1                                                            # trapezoid lengths
    n = pattern.point_slot
    kind = pattern.point_kind
    g = np.zeros(size + 1)
    # ∂L/∂D: a dwell's points grow with it (arrival 1/2Q, interior 1/Q, the closing point 1/2Q)
    own = np.where(kind == 1, 1 / (2 * Q), np.where(kind == 2, 1 / Q, 0.0))
    np.add.at(g, np.minimum(n, size - 1), E * own / tau1 * (kind != 3))
    closing = ((kind == 0) & (n >= 1)) | (kind == 3)
    np.add.at(g, np.where(kind == 3, size - 1, n - 1)[closing], (E / tau1 / (2 * Q))[closing])
    # ∂τ/∂D: every point after a dwell is later by it (interior points by θ of their own dwell)
    T = E * L / tau1 ** 2
    per_slot = np.bincount(n, T, size + 1)                                  # points of slot n (n = size: final)
    later = np.concatenate([np.cumsum(per_slot[::-1])[::-1][1:], [0.0]])   # Σ over slots > l
    g -= later
    inner = kind == 2
    np.add.at(g, n[inner], -pattern.point_theta[inner] * T[inner])
    return g[:size] * slots.active


def assemble(inputs: PlanInputs, pattern: Pattern, slots: Slots, D_ref: np.ndarray, *,
             prox: float = 1e-4) -> QPData:
    """The QP at the reference dwell D_ref (pure). ``prox`` weighs ½·prox·‖D − D_ref‖² (steps²), a
    trust region for the sequential QP; the objective Σ_p w_p Σ_r s_{p,r} is in steps × mass."""
    if slots.size != pattern.size or inputs.n_holes != pattern.m:
        raise ValueError("assemble: slots and pattern sizes disagree")
    size, R1, P = pattern.size, pattern.n_regions, pattern.n_points
    nE = P * R1
    D_ref = np.asarray(D_ref, dtype=float) * slots.active
    R = slots.transit * slots.active
    t = inputs.targets
    tr = transit_rates(inputs, slots.previous) * slots.active[:, None]
    dw = dwell_rates(inputs, slots.holes) * slots.active[:, None]
    w = point_weights(pattern, slots, inputs.k0, D_ref)

    # the errors at the points: e = Z_{n,r} − t_r·τ_n + θ·(dw_{n,r} − t_r)·D_n + c_p,r
    p = np.repeat(np.arange(P), R1)
    r = np.tile(np.arange(R1), P)
    n = pattern.point_slot[p]
    nn = np.minimum(n, size - 1)
    kind = pattern.point_kind[p]
    body = (kind == 1) | (kind == 2)
    c = np.where(body, R[nn] * (tr[nn, r] - t[r]), 0.0) - t[r]
    interior = kind == 2
    gD = pattern.point_theta[p[interior]] * (dw[nn[interior], r[interior]] - t[r[interior]])
    # over-target branch s ≥ σ·e + β·t·(τ_p + 1)  ⇔  s − σZ_n + (σ − β)t·τ_n − (σ·g − β·t·θ)·D_n ≥ σc + βt·(1 + R·[body])
    sig = inputs.region_slope[r]
    beta = inputs.region_floor[r]
    up_tau = (sig - beta) * t[r]
    up_D = sig[interior] * gD - beta[interior] * t[r[interior]] * pattern.point_theta[p[interior]]
    up_rhs = sig * c + beta * t[r] * (1.0 + np.where(body, R[nn], 0.0))
    vals = [np.ones(nE), -sig, up_tau, -up_D]
    vals += [np.ones(nE), np.ones(nE), -t[r], gD]   # under-target branch: s + e ≥ −c
    ns = np.repeat(np.arange(size), R1)
    rs = np.tile(np.arange(R1), size)
    vals += [np.ones(size * R1), -np.ones(size * R1), -dw[ns, rs]]
    vals += [np.ones(size), -np.ones(size), -slots.active.astype(float)]
    vals += [np.ones(R1), [1.0], [1.0], np.ones(size)]
    c_omega1, c_omega2, t_rhs = theorem1_linearised(inputs, slots, D_ref)
    nt = np.repeat(np.arange(size), 1 + R1)
    rt = np.tile(np.arange(1 + R1), size)
    vals += [np.where(rt == 0, 1.0, np.where(rt == 1, c_omega1[nt], c_omega2[nt]))]
    # overfill: Z_{n+1,i_n} − (1+δ)t_{i_n}·τ_{n+1} − o_n ≤ (1+δ)t_{i_n}
    m = pattern.m
    no = np.repeat(np.arange(size), m + 2)
    ro = np.tile(np.arange(m + 2), size)
    share = (1.0 + inputs.overfill_share) * t[slots.holes]                      # (size,)
    own = (ro < m) & (ro + 1 == slots.holes[no])
    vals += [np.where(ro < m, np.where(own, 1.0, 0.0), np.where(ro == m, -share[no], -1.0))]
    vals += [np.ones(size)]
    A_data = np.concatenate([np.asarray(v, dtype=float) for v in vals])[pattern.A_perm]

    lo = np.where(slots.active, inputs.dwell_min, 0.0)
    if slots.active[0]:
        lo[0] = max(lo[0], inputs.first_dwell_min)
    hi = np.where(slots.active, INF, 0.0)
    if slots.n_visits > 1 and np.isfinite(inputs.first_dwell_max):   # the current sortie ends the first visit
        hi[0] = max(inputs.first_dwell_max, lo[0])
    dyn = (R[:, None] * tr).ravel()
    t1 = np.where(slots.active, t_rhs, -INF) if inputs.theorem1 else np.full(size, -INF)
    l = np.concatenate([up_rhs, -c, dyn, R, inputs.Z0, [inputs.k0], [inputs.horizon], lo, t1,
                        np.full(size, -INF), np.zeros(size)])
    u = np.concatenate([np.full(2 * nE, INF), dyn, R, inputs.Z0, [inputs.k0], [inputs.horizon], hi,
                        np.full(size, INF), np.where(slots.active, share, INF), np.full(size, INF)])
    n_vars = pattern.n_vars
    Pdiag = np.zeros(n_vars)
    Pdiag[:size] = prox
    Pm = sp.csc_matrix((Pdiag[:size], np.arange(size), np.concatenate([np.arange(size + 1),
                        np.full(n_vars - size, size)])), shape=(n_vars, n_vars))
    q = np.zeros(n_vars)
    q[:size] = -prox * D_ref + weight_gradient(inputs, pattern, slots, D_ref)
    q[pattern.i_s:pattern.i_o] = np.repeat(w, R1)
    _, tau = slot_states(inputs, slots, D_ref)
    q[pattern.i_o:] = overfill_price(inputs, tau[1:]) * slots.active
    return QPData(Pm, q, A_data, l, u, w)


def primal_guess(inputs: PlanInputs, pattern: Pattern, slots: Slots, D: np.ndarray) -> np.ndarray:
    """A consistent x for dwell D (states from the dynamics, s = |e|): OSQP's warm start."""
    D = np.asarray(D, dtype=float) * slots.active
    Z, tau = slot_states(inputs, slots, D)
    x = np.zeros(pattern.n_vars)
    x[:pattern.size] = D
    x[pattern.iZ:pattern.itau] = Z.ravel()
    x[pattern.itau:pattern.i_s] = tau
    tau1 = point_times(pattern, slots, inputs.k0, D) + 1.0
    x[pattern.i_s:pattern.i_o] = inputs.cost(point_errors(inputs, pattern, slots, D), tau1).ravel()
    own = Z[1:][np.arange(pattern.size), slots.holes]
    x[pattern.i_o:] = np.maximum(own - (1 + inputs.overfill_share) * inputs.targets[slots.holes] * (tau[1:] + 1), 0)
    return x


def point_errors(inputs: PlanInputs, pattern: Pattern, slots: Slots, D: np.ndarray) -> np.ndarray:
    """(P, m+1) errors Z_r − t_r·(τ+1) at the sample points for dwell D (team-step units)."""
    D = np.asarray(D, dtype=float) * slots.active
    Z, tau = slot_states(inputs, slots, D)
    R = slots.transit * slots.active
    tr = transit_rates(inputs, slots.previous) * slots.active[:, None]
    dw = dwell_rates(inputs, slots.holes) * slots.active[:, None]
    n = pattern.point_slot
    nn = np.minimum(n, pattern.size - 1)
    kind = pattern.point_kind
    body = ((kind == 1) | (kind == 2))[:, None]
    th = pattern.point_theta[:, None]
    Zp = Z[n] + np.where(body, R[nn][:, None] * tr[nn], 0.0) + th * D[nn][:, None] * dw[nn]
    tp = tau[n] + np.where(body[:, 0], R[nn], 0.0) + pattern.point_theta * D[nn]
    return Zp - inputs.targets[None, :] * (tp[:, None] + 1.0)


def initial_dwell(inputs: PlanInputs, slots: Slots) -> np.ndarray:
    """A feasible-looking start for the sequential QP: the remaining time split over the active slots
    in proportion to the hole targets, growing linearly with the visit index (steps)."""
    R = slots.transit * slots.active
    rest = max(inputs.remaining - R.sum(), 0.0)
    share = inputs.targets[slots.holes] * (1.0 + np.arange(slots.size)) * slots.active
    D = rest * share / max(share.sum(), 1e-12)
    return D
