"""The planned schedule's optimisation as pure functions: assembly of the QP, decoding of its
solution into an integer schedule, exact evaluation of a schedule on the region-mass model, and the
order search. No solver is called here (``planned.py`` drives OSQP), so every piece is testable by hand.

The region-mass model (this project's, DESIGN.md: "planned: chosen by the optimiser")
-------------------------------------------------------------------------------------
Regions r = 0 (Ω_1) and r = i (hole X_i, cells labelled disjointly, ``Grid.region_labels``). Masses are
kept in *team-step units*: Z_r(k) = (k+1)·∫_r ρ_k, so one step of the whole team adds exactly 1 to
Σ_r Z_r (eq. 4 with M = N(k+1)). A visit n to hole i_n is a transit of R_n steps (team mean h, eq. 9)
followed by a dwell of D_n steps (team mean h′); h + h′ is exactly the visit's length in steps.

- a dwell step at hole i adds η_i to Z_i and 1 − η_i to Z_0 (η_i: the fill efficiency, the fraction of
  the team's deposit that lands in the hole — calibrated from the measured ledger as the run goes);
- a transit step adds ζ to the hole being left (the first steps out are still inside it) and 1 − ζ to Z_0.

The objective is Σ_k Σ_r |Z_r(k) − t_r·(k+1)| / (k+1): Σ_k of the region lower bound on V_k (DESIGN's
``region_bound``); ``PlanInputs`` also carries two measured, optional refinements (an in-hole error
model and an overfill price), off by default. With the order fixed, the event times and the masses at
any fixed *fraction* of a segment are affine in the dwell times D, so sampling each segment at fixed
fractions (the trapezoid rule in k) gives errors that are affine in D, and the objective is an LP in
epigraph form. The QP is *lifted* (the masses and times at every visit start are variables tied by
the visit dynamics, as in MPC), so each row is short and the KKT system sparse.

What depends on D non-linearly — the 1/(k+1) weights and the dwell segments' lengths in the
quadrature, and Theorem 1 — is linearised at the current iterate: the weights are frozen with their
first-order term added to the linear cost (``weight_gradient``), Theorem 1 by its first-order
expansion. ``planned.PlanSolver`` iterates (a proximal trust-region method on the exact score).

Theorem 1 (eq. 9) for visit n reads h′ > a/(1−a)·h with a = Z_Ω2/(k+1) at the start of the transit,
i.e. D_n·Z_Ω1(s_n) > R_n·Z_Ω2(s_n) — bilinear in D once spill is modelled (``theorem1_linearised``).
Every decoded integer schedule is re-checked exactly (``decode``, ``check_theorem1``) and scored
exactly in closed form (``model_V_sum``: harmonic numbers on each constant-rate piece).

Units: steps for times, team-step mass units for Z (divide by k+1 for mass).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .base import nearest_tour

INF = 1e30  # "no bound" for OSQP (it clips at OSQP_INFTY)


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PlanInputs:
    """Everything a plan depends on, from step ``k0`` to the horizon ``horizon`` (steps).

    ``targets`` (m+1,): ρ* mass of Ω_1 (index 0) and of each hole's disjoint region (mass, sums to 1).
    ``Z0`` (m+1,): measured team-step masses at k0 (mass × (k0+1)).
    ``tour``: the cyclic hole order (1-based), starting with the next hole to visit.
    ``transit_first``: team-mean transit steps of the first visit (from the current positions).
    ``transit`` (m, m): team-mean transit steps from hole i to hole j (row i, column j, 0-based).
    ``leaving``: hole being left at k0 (1-based; 0 when the team starts outside every hole).
    ``eta`` (m,): fill efficiency per hole (dimensionless, in (0, 1]); ``zeta``: fraction of a transit
    step's deposit left in the hole being left (dimensionless).
    ``theorem1``: enforce eq. 9 on every visit (``mode="theorem1"``) or not (``"free"``).
    ``margin``: Theorem 1 is imposed as h′ ≥ bound + margin (steps). ``dwell_min``: least dwell (steps).
    ``first_dwell_min``: least dwell of the first visit (e.g. the steps already spent), steps.
    ``slope``, ``floor`` (m,): the in-hole error model. A hole's error is
    max(t_i(k+1) − Z_i, floor_i·t_i(k+1) + slope_i·(Z_i − t_i(k+1))) (team-step units): the deficit
    below the target, and above it a branch of slope σ_i ≤ 1 through the error floor β_i·t_i at the
    target mass — the shape error the in-hole law leaves (calibrated on the ledger). slope 1, floor 0
    is the plain region bound |Z_i − t_i(k+1)|.
    ``overfill_share`` δ, ``overfill_weight`` c: a visit that leaves its hole above (1+δ)·its share
    pays c·ln((K+1)/(k+1)) per unit of excess (team-step units) at departure step k — the excess
    the in-hole law spreads unlike ρ*, which stays as shape error for the rest of the horizon
    (the region bound does not see it). c = 0 turns it off.
    """

    targets: np.ndarray
    Z0: np.ndarray
    k0: int
    horizon: int
    tour: tuple[int, ...]
    transit_first: float
    transit: np.ndarray
    leaving: int = 0
    eta: np.ndarray | None = None
    zeta: float = 0.0
    theorem1: bool = True
    margin: float = 1.0
    dwell_min: float = 1.0
    first_dwell_min: float = 1.0
    slope: np.ndarray | None = None
    floor: np.ndarray | None = None
    overfill_share: float = 0.05
    overfill_weight: float = 0.0

    def __post_init__(self):
        m = len(self.targets) - 1
        eta = np.ones(m) if self.eta is None else np.asarray(self.eta, dtype=float)
        object.__setattr__(self, "eta", eta)
        slope = np.ones(m) if self.slope is None else np.asarray(self.slope, dtype=float)
        floor = np.zeros(m) if self.floor is None else np.asarray(self.floor, dtype=float)
        if slope.shape != (m,) or floor.shape != (m,) or np.any(slope <= 0) or np.any(slope > 1) \
                or np.any(floor < 0):
            raise ValueError("PlanInputs: slope must lie in (0, 1] and floor be >= 0, one per hole")
        object.__setattr__(self, "slope", slope)
        object.__setattr__(self, "floor", floor)
        object.__setattr__(self, "targets", np.asarray(self.targets, dtype=float))
        object.__setattr__(self, "Z0", np.asarray(self.Z0, dtype=float))
        object.__setattr__(self, "transit", np.asarray(self.transit, dtype=float))
        if eta.shape != (m,) or self.Z0.shape != (m + 1,) or self.transit.shape != (m, m):
            raise ValueError("PlanInputs: targets (m+1,), Z0 (m+1,), eta (m,), transit (m, m) disagree")
        if sorted(self.tour) != list(range(1, m + 1)):
            raise ValueError(f"PlanInputs: tour {self.tour} is not a permutation of holes 1..{m}")
        if not np.all((eta > 0) & (eta <= 1)):
            raise ValueError(f"PlanInputs: eta must lie in (0, 1], got {eta}")

    @property
    def n_holes(self) -> int:
        return len(self.targets) - 1

    @property
    def region_slope(self) -> np.ndarray:
        """(m+1,) σ_r of the over-target branch (1 for Ω_1)."""
        return np.concatenate([[1.0], self.slope])

    @property
    def region_floor(self) -> np.ndarray:
        """(m+1,) β_r of the over-target branch (0 for Ω_1)."""
        return np.concatenate([[0.0], self.floor])

    def cost(self, e: np.ndarray, k1: np.ndarray) -> np.ndarray:
        """Per-region error cost of errors e (..., m+1) at k+1 = ``k1`` (...,): |e| for Ω_1, the
        two-branch model for the holes (team-step units)."""
        sig, flo = self.region_slope, self.region_floor
        return np.maximum(-e, sig * e + flo * self.targets * np.asarray(k1)[..., None])

    @property
    def remaining(self) -> int:
        """Steps left to plan, K − k0."""
        return int(self.horizon - self.k0)


@dataclass(frozen=True, eq=False)
class Slots:
    """The visit sequence for a given number of visits V (padded with inactive slots to ``size``)."""

    holes: np.ndarray      # (size,) 1-based hole of each slot (inactive slots repeat the tour)
    transit: np.ndarray    # (size,) R_n, steps (0 for inactive slots)
    previous: np.ndarray   # (size,) hole being left at the start of slot n (0 = none)
    active: np.ndarray     # (size,) bool
    n_visits: int

    @property
    def size(self) -> int:
        return len(self.holes)


def make_slots(inputs: PlanInputs, n_visits: int, size: int | None = None) -> Slots:
    """Slots of ``n_visits`` visits following ``inputs.tour`` cyclically, padded to ``size``."""
    size = n_visits if size is None else size
    if not 1 <= n_visits <= size:
        raise ValueError(f"n_visits must be in 1..{size}, got {n_visits}")
    m = inputs.n_holes
    holes = np.array([inputs.tour[n % m] for n in range(size)], dtype=np.int64)
    previous = np.concatenate([[inputs.leaving], holes[:-1]]).astype(np.int64)
    R = np.zeros(size)
    R[0] = inputs.transit_first
    for n in range(1, n_visits):
        R[n] = inputs.transit[holes[n - 1] - 1, holes[n] - 1]
    active = np.arange(size) < n_visits
    return Slots(holes, R, previous, active, n_visits)


# ---------------------------------------------------------------------------------------------
# deposit rates of the model
# ---------------------------------------------------------------------------------------------
def dwell_rates(inputs: PlanInputs, holes: np.ndarray) -> np.ndarray:
    """(size, m+1): team-step mass added to each region by one dwell step of each slot."""
    rates = np.zeros((len(holes), inputs.n_holes + 1))
    eta = inputs.eta[holes - 1]
    rates[np.arange(len(holes)), holes] = eta
    rates[:, 0] += 1.0 - eta
    return rates


def transit_rates(inputs: PlanInputs, previous: np.ndarray) -> np.ndarray:
    """(size, m+1): team-step mass added to each region by one transit step of each slot."""
    rates = np.zeros((len(previous), inputs.n_holes + 1))
    rates[:, 0] = 1.0
    left = previous > 0
    rates[np.flatnonzero(left), previous[left]] += inputs.zeta
    rates[left, 0] -= inputs.zeta
    return rates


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


def affine_errors(inputs: PlanInputs, pattern: Pattern, slots: Slots) -> tuple[np.ndarray, np.ndarray]:
    """The errors at the sample points with the states eliminated: e = e0 + G·D, e0 (P·(m+1),) and
    G (P·(m+1), size) dense. An independent check of the lifted QP (tests), not used to solve."""
    R1 = pattern.n_regions
    R = slots.transit * slots.active
    tr = transit_rates(inputs, slots.previous) * slots.active[:, None]
    dw = dwell_rates(inputs, slots.holes) * slots.active[:, None]
    t = inputs.targets
    n = pattern.point_slot
    kind = pattern.point_kind
    nn = np.minimum(n, pattern.size - 1)
    Zs = inputs.Z0 + np.concatenate([np.zeros((1, R1)), np.cumsum(R[:, None] * tr, axis=0)])
    ts = inputs.k0 + np.concatenate([[0.0], np.cumsum(R)])
    body = (kind == 1) | (kind == 2)
    Z = Zs[n] + np.where(body[:, None], R[nn][:, None] * tr[nn], 0.0)
    tau = ts[n] + np.where(body, R[nn], 0.0)
    e0 = (Z - t[None, :] * (tau[:, None] + 1.0)).ravel()
    G = np.zeros((pattern.n_points, R1, pattern.size))
    for p in range(pattern.n_points):
        for l in range(min(n[p], pattern.size)):
            G[p, :, l] = dw[l] - t
        if kind[p] == 2:
            G[p, :, n[p]] = pattern.point_theta[p] * (dw[n[p]] - t)
    return e0, G.reshape(pattern.n_points * R1, pattern.size)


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


def overfill_price(inputs: PlanInputs, depart) -> np.ndarray:
    """c·ln((K+1)/(k+1)) per team-step unit of overfill at departure step(s) k (objective units)."""
    k1 = np.asarray(depart, dtype=float) + 1.0
    return inputs.overfill_weight * np.log(np.maximum((inputs.horizon + 1.0) / k1, 1.0))


def overfill_penalty(inputs: PlanInputs, holes, transit, depart) -> float:
    """The overfill term of the objective for an integer schedule (exact, at its departures)."""
    if inputs.overfill_weight <= 0:
        return 0.0
    holes = np.asarray(holes, dtype=np.int64)
    depart = np.asarray(depart, dtype=float)
    Z = visit_start_masses(inputs, holes, transit, depart)[1:]
    t = inputs.targets[holes]
    excess = np.maximum(Z[np.arange(len(holes)), holes] - (1.0 + inputs.overfill_share) * t * (depart + 1.0), 0.0)
    return float((overfill_price(inputs, depart) * excess).sum())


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


# ---------------------------------------------------------------------------------------------
# exact model evaluation and decoding (pure)
# ---------------------------------------------------------------------------------------------
def step_rates(inputs: PlanInputs, holes, transit, depart) -> np.ndarray:
    """(K − k0, m+1): team-step mass each step k0+1..K adds to each region under the schedule whose
    visit n (hole ``holes[n]``, team-mean transit ``transit[n]`` steps) ends at integer step
    ``depart[n]`` (the last one at K). A fractional transit shares its last step between the phases."""
    holes = np.asarray(holes, dtype=np.int64)
    transit = np.asarray(transit, dtype=float)
    depart = np.asarray(depart, dtype=np.int64)
    T = inputs.remaining
    out = np.zeros((T, inputs.n_holes + 1))
    previous = np.concatenate([[inputs.leaving], holes[:-1]])
    tr = transit_rates(inputs, previous)
    dw = dwell_rates(inputs, holes)
    start = inputs.k0
    for n in range(len(holes)):
        end = min(int(depart[n]), inputs.horizon)
        L = end - start
        if L > 0:
            j = np.arange(L)
            frac = np.clip(transit[n] - j, 0.0, 1.0)[:, None]   # share of step j spent in transit
            out[start - inputs.k0:end - inputs.k0] = frac * tr[n] + (1.0 - frac) * dw[n]
        start = end
    return out


def model_V(inputs: PlanInputs, holes, transit, depart) -> np.ndarray:
    """(K − k0 + 1,) the model's V_k for k = k0..K: Σ_r cost_r(Z_r(k) − t_r(k+1))/(k+1) — the region
    bound Σ_r |Z_r(k) − t_r(k+1)|/(k+1) with the default error model (``PlanInputs.cost``)."""
    rates = step_rates(inputs, holes, transit, depart)
    Z = inputs.Z0 + np.concatenate([np.zeros((1, inputs.n_holes + 1)), np.cumsum(rates, axis=0)])
    k1 = inputs.k0 + 1.0 + np.arange(len(Z))
    return inputs.cost(Z - inputs.targets * k1[:, None], k1).sum(axis=1) / k1


def visit_start_masses(inputs: PlanInputs, holes, transit, depart) -> np.ndarray:
    """(V+1, m+1) exact team-step masses at k0 and at every departure step (closed form: a visit
    adds R·(transit rates) + (L − R)·(dwell rates), L its length in steps)."""
    holes = np.asarray(holes, dtype=np.int64)
    transit = np.asarray(transit, dtype=float)
    depart = np.asarray(depart, dtype=float)
    previous = np.concatenate([[inputs.leaving], holes[:-1]])
    starts = np.concatenate([[inputs.k0], depart[:-1]])
    L = depart - starts
    R = np.minimum(transit, L)
    add = R[:, None] * transit_rates(inputs, previous) + (L - R)[:, None] * dwell_rates(inputs, holes)
    return inputs.Z0 + np.concatenate([np.zeros((1, inputs.n_holes + 1)), np.cumsum(add, axis=0)])


def check_theorem1(inputs: PlanInputs, holes, transit, depart) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every visit: the model's a = ∫_{Ω2} ρ at the start of its transit, the bound a/(1−a)·h
    (eq. 9, steps) and whether its dwell h′ exceeds it (the last visit included)."""
    transit = np.asarray(transit, dtype=float)
    depart = np.asarray(depart, dtype=np.int64)
    Z = visit_start_masses(inputs, holes, transit, depart)[:-1]
    starts = np.concatenate([[inputs.k0], depart[:-1]])
    a = Z[:, 1:].sum(axis=1) / (starts + 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(transit <= 0.0, 0.0, np.where(a < 1.0, a / (1.0 - a) * transit, np.inf))
    dwell = depart - starts - transit
    return a, bound, dwell > bound


def _harmonic(n):
    """H(n) = Σ_{u=1..n} 1/u for real n ≥ 0 (H(0) = 0)."""
    from scipy.special import digamma
    return digamma(np.asarray(n, dtype=float) + 1.0) + np.euler_gamma


def _sum_pos_ratio(c, beta, u1, u2):
    """Σ_{u=u1..u2} (β + c/u)^+ for integer 1 ≤ u1 ≤ u2 (0 when u2 < u1), vectorised; exact."""
    c, beta = np.asarray(c, dtype=float), np.asarray(beta, dtype=float)
    u1, u2 = np.asarray(u1, dtype=float), np.asarray(u2, dtype=float)
    n = np.maximum(u2 - u1 + 1.0, 0.0)
    signed = lambda a, b: beta * (b - a + 1.0) + c * (_harmonic(b) - _harmonic(a - 1.0))
    # β + c/u is monotone in u and changes sign at most once, at u* = −c/β
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.where(beta != 0.0, -c / beta, np.inf)
    at = lambda u: beta + c / u
    first_pos = at(u1) > 0
    split = (n > 0) & np.isfinite(root) & (root > u1) & (root < u2 + 1.0)
    cut = np.floor(np.where(split, root, u1))            # last u on the first side of the root
    part1 = np.where(split, signed(u1, np.maximum(cut, u1 - 1.0)), 0.0)
    part2 = np.where(split, signed(cut + 1.0, u2), 0.0)
    whole = signed(u1, u2)
    out = np.where(split, np.where(first_pos, part1, part2), np.where(first_pos, whole, 0.0))
    # a term exactly at the root contributes 0 either way; guard the sides' signs against rounding
    return np.where(n > 0, np.maximum(out, 0.0), 0.0)


def _sum_abs_ratio(c, beta, u1, u2):
    """Σ_{u=u1..u2} |β + c/u| (= 2·Σ(·)^+ − Σ(·)), vectorised; exact."""
    c, beta = np.asarray(c, dtype=float), np.asarray(beta, dtype=float)
    u1, u2 = np.asarray(u1, dtype=float), np.asarray(u2, dtype=float)
    n = np.maximum(u2 - u1 + 1.0, 0.0)
    signed = beta * n + c * (_harmonic(u2) - _harmonic(u1 - 1.0))
    return np.where(n > 0, 2.0 * _sum_pos_ratio(c, beta, u1, u2) - signed, 0.0)


def model_V_sum(inputs: PlanInputs, holes, transit, depart) -> float:
    """Σ_{k=k0..K} of ``model_V`` in closed form (harmonic numbers), O(visits·regions).

    Each visit splits into at most three pieces with constant deposit rates — whole transit steps,
    the one step a fractional transit shares, whole dwell steps — on which every region's error is
    affine in k."""
    holes = np.asarray(holes, dtype=np.int64)
    transit = np.asarray(transit, dtype=float)
    depart = np.asarray(depart, dtype=float)
    t = inputs.targets
    previous = np.concatenate([[inputs.leaving], holes[:-1]])
    tr, dw = transit_rates(inputs, previous), dwell_rates(inputs, holes)
    Z = visit_start_masses(inputs, holes, transit, depart)[:-1]
    s = np.concatenate([[float(inputs.k0)], depart[:-1]])
    e = depart
    R = np.clip(np.minimum(transit, e - s), 0.0, None)
    whole = np.floor(R)
    f = R - whole
    mixed = (f > 0) & (s + whole + 1 <= e)
    # piece 1: steps s+1 .. s+whole at the transit rates
    k1a, k2a, Za, ra = s + 1, s + whole, Z, tr
    # piece 2: the shared step s+whole+1
    rb = f[:, None] * tr + (1 - f)[:, None] * dw
    k1b = s + whole + 1
    k2b = np.where(mixed, k1b, k1b - 1)
    Zb = Z + whole[:, None] * tr
    # piece 3: the dwell steps after it
    k1c = np.where(mixed, k1b + 1, k1b)
    k2c = e
    Zc = Zb + np.where(mixed, 1.0, 0.0)[:, None] * rb
    k1 = np.concatenate([k1a, k1b, k1c])
    k2 = np.concatenate([k2a, k2b, k2c])
    Zs = np.concatenate([Za, Zb, Zc])
    rate = np.concatenate([ra, rb, dw])
    # e_r(k) = Zs + rate·(k − k1 + 1) − t·(k+1) = c + β·u with u = k + 1; the cost per region is
    # max(−e, σe + b·t·u) = −e + ((σ+1)e + b·t·u)^+, summed over u with weight 1/u
    beta = rate - t
    c = Zs - rate * k1[:, None]
    u1 = np.repeat((k1 + 1)[:, None], len(t), axis=1)
    u2 = np.repeat((k2 + 1)[:, None], len(t), axis=1)
    n = np.maximum(u2 - u1 + 1.0, 0.0)
    sig, flo = inputs.region_slope, inputs.region_floor
    neg = -(beta * n + c * (_harmonic(u2) - _harmonic(u1 - 1.0)))
    pos = _sum_pos_ratio((sig + 1.0) * c, (sig + 1.0) * beta + flo * t, u1, u2)
    body = float(np.where(n > 0, neg + pos, 0.0).sum())
    k1_0 = inputs.k0 + 1.0
    return body + float(inputs.cost(inputs.Z0 - t * k1_0, k1_0).sum() / k1_0)


@dataclass
class Decoded:
    """An integer schedule decoded from a QP solution."""

    holes: np.ndarray          # (V,) 1-based
    transit: np.ndarray        # (V,) predicted team-mean transit steps
    depart: np.ndarray         # (V,) integer departure steps (the last = K)
    dwell: np.ndarray          # (V,) team-mean dwell steps h′ = depart − start − transit
    arrive: np.ndarray         # (V,) predicted (fractional) arrival steps
    a: np.ndarray              # (V,) predicted ∫_{Ω2} ρ at the start of each transit
    bound: np.ndarray          # (V,) Theorem 1 bound (steps)
    theorem1_ok: np.ndarray    # (V,) bool
    feasible: bool
    V_model: float             # predicted Σ_{k=k0..K} of the model's V_k (the region bound by default)
    penalty: float = 0.0       # the overfill term of the objective

    @property
    def objective(self) -> float:
        return self.V_model + self.penalty


def decode(inputs: PlanInputs, slots: Slots, D: np.ndarray) -> Decoded:
    """Round the QP's dwell times to integer departure steps (the last at K), then repair the least
    dwell and Theorem 1 visit by visit, delaying a departure to the first integer step at which the
    model's h′ exceeds the bound (later visits start later; the last one absorbs it)."""
    V = slots.n_visits
    holes = slots.holes[:V]
    R = slots.transit[:V].astype(float)
    D = np.maximum(np.asarray(D, dtype=float)[:V], 0.0)
    depart = np.round(inputs.k0 + np.cumsum(R + D)).astype(np.int64)
    depart[-1] = inputs.horizon
    depart = np.maximum.accumulate(np.minimum(depart, inputs.horizon))
    previous = np.concatenate([[inputs.leaving], holes[:-1]])
    tr, dw = transit_rates(inputs, previous), dwell_rates(inputs, holes)
    Z = inputs.Z0.astype(float).copy()
    start = int(inputs.k0)
    for n in range(V - 1):
        lo = inputs.first_dwell_min if n == 0 else inputs.dwell_min
        need = math.ceil(start + R[n] + lo - 1e-9)             # least dwell
        if inputs.theorem1 and R[n] > 0:                       # h′ > a/(1−a)·h, strictly (eq. 9)
            a = Z[1:].sum() / (start + 1.0)
            if a >= 1.0:
                break
            need = max(need, math.floor(start + R[n] + a / (1.0 - a) * R[n]) + 1)
        if need > inputs.horizon:
            break
        # delay only this departure: the next visit's dwell absorbs it (it usually has slack)
        depart[n] = max(depart[n], need)
        depart[n + 1:] = np.maximum(depart[n + 1:], depart[n])
        L = depart[n] - start
        Rn = min(R[n], L)
        Z += Rn * tr[n] + (L - Rn) * dw[n]
        start = int(depart[n])
    starts = np.concatenate([[inputs.k0], depart[:-1]])
    dwell = depart - starts - R
    a, bound, ok = check_theorem1(inputs, holes, R, depart)
    least = np.where(np.arange(V) == 0, inputs.first_dwell_min, inputs.dwell_min)
    feasible = bool(np.all(dwell >= least - 1e-9) and (ok.all() or not inputs.theorem1))
    V_model = model_V_sum(inputs, holes, R, depart)
    penalty = overfill_penalty(inputs, holes, R, depart)
    return Decoded(holes, R, depart, dwell, starts + R, a, bound, ok, feasible, V_model, penalty)


# ---------------------------------------------------------------------------------------------
# transit times (geometry) and the order search (pure)
# ---------------------------------------------------------------------------------------------
def transit_deposits(points: np.ndarray, mean: np.ndarray, inv_cov: np.ndarray, radius: float,
                     v_max: float) -> float:
    """Team-mean transit steps h (eq. 9) of agents at ``points`` (N, 2) going straight at ``mean`` at
    v_max until inside the ellipse (x−μ)ᵀΣ⁻¹(x−μ) ≤ r²: the deposits made before arriving."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    h = []
    for p in points:
        d = mean - p
        dist = float(np.hypot(*d))
        inside = lambda x: float((x - mean) @ inv_cov @ (x - mean)) <= radius * radius
        if inside(p):
            h.append(0.0)
            continue
        u = d / dist
        n = 1
        while True:
            x = p + min(n * v_max, dist) * u
            if inside(x):
                break
            n += 1
        h.append(float(n - 1))
    return float(np.mean(h))


def transit_matrix(means: np.ndarray, inv_covs: np.ndarray, radius: float, v_max: float) -> np.ndarray:
    """(m, m) team-mean transit steps from hole i (agents at its centre) to hole j; 0 on the diagonal."""
    m = len(means)
    T = np.zeros((m, m))
    for i in range(m):
        for j in range(m):
            if i != j:
                T[i, j] = transit_deposits(means[i][None], means[j], inv_covs[j], radius, v_max)
    return T


def tour_length(tour, cost: np.ndarray) -> float:
    """Σ of cost[i, j] round the cycle (1-based holes)."""
    return float(sum(cost[a - 1, b - 1] for a, b in zip(tour, tour[1:] + tuple(tour[:1]))))


def held_karp(cost: np.ndarray) -> tuple[int, ...]:
    """Exact shortest cyclic tour (1-based, starting at hole 1) of the (m, m) cost matrix, O(2^m m²)."""
    m = len(cost)
    if m <= 2:
        return tuple(range(1, m + 1))
    best = {(1 << j, j): (cost[0, j], 0) for j in range(1, m)}
    for size in range(2, m):
        for subset in itertools.combinations(range(1, m), size):
            mask = sum(1 << j for j in subset)
            for j in subset:
                prev_mask = mask & ~(1 << j)
                best[(mask, j)] = min((best[(prev_mask, i)][0] + cost[i, j], i) for i in subset if i != j)
    full = (1 << m) - 2
    _, last = min((best[(full, j)][0] + cost[j, 0], j) for j in range(1, m))
    tour, mask, j = [], full, last
    while j != 0:
        tour.append(j)
        _, i = best[(mask, j)]
        mask &= ~(1 << j)
        j = i
    return tuple([1] + [t + 1 for t in reversed(tour)])


def two_opt(tour: tuple[int, ...], cost: np.ndarray) -> tuple[int, ...]:
    """2-opt improvement of a cyclic tour (1-based) on a symmetric-ish cost matrix."""
    best = list(tour)
    best_len = tour_length(tuple(best), cost)
    improved = True
    while improved:
        improved = False
        for i in range(1, len(best) - 1):
            for j in range(i + 1, len(best)):
                cand = best[:i] + best[i:j + 1][::-1] + best[j + 1:]
                length = tour_length(tuple(cand), cost)
                if length < best_len - 1e-9:
                    best, best_len, improved = cand, length, True
    return tuple(best)


def candidate_tours(cost: np.ndarray, exact_limit: int = 8) -> list[tuple[int, ...]]:
    """The order candidates to score by a solved plan: the exact shortest cycle (Held–Karp) for
    m ≤ exact_limit, else nearest neighbour + 2-opt; in both directions and from every starting hole.
    For m ≤ 4 every cyclic order is a candidate (all of them are scored)."""
    m = len(cost)
    if m <= 4:
        cycles = [(1,) + p for p in itertools.permutations(range(2, m + 1))]
    else:
        base = held_karp(cost) if m <= exact_limit else two_opt(nearest_tour(cost), cost)
        cycles = [base, (base[0],) + tuple(reversed(base[1:]))]
    out, seen = [], set()
    for c in cycles:
        for s in range(m):
            t = c[s:] + c[:s]
            if t not in seen:
                seen.add(t)
                out.append(t)
    return out
