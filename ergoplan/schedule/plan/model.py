"""The planned schedule's region-mass model (this project's, DESIGN.md: "planned: chosen by the
optimiser"), as pure functions: the plan's inputs, the visit slots, the deposit rates, the exact
score of an integer schedule in closed form, the decoding of a dwell vector into one, and the transit
times.

Regions r = 0 (Ω_1) and r = i (hole X_i, cells labelled disjointly, ``Grid.region_labels``). Masses are
kept in *team-step units*: Z_r(k) = (k+1)·∫_r ρ_k, so one step of the whole team adds exactly 1 to
Σ_r Z_r (eq. 4 with M = N(k+1)). A visit n to hole i_n is a transit of R_n steps (team mean h, eq. 9)
followed by a dwell of D_n steps (team mean h′); h + h′ is exactly the visit's length in steps. A dwell
step at hole i adds η_i to Z_i and 1 − η_i to Z_0 (η_i: the fill efficiency); a transit step adds ζ to
the hole being left and 1 − ζ to Z_0. The score is Σ_k Σ_r |Z_r(k) − t_r·(k+1)| / (k+1), Σ_k of the
region lower bound on V_k (``DensityLedger.region_bound``), computed exactly with harmonic numbers
(``model_V_sum``); Theorem 1 (eq. 9) for visit n reads h′ > a/(1−a)·h with a = Z_Ω2/(k+1) at the start
of its transit, and every decoded schedule is re-checked exactly (``check_theorem1``). Transit times are
the straight walk at v_max (``transit_deposits``, ``transit_matrix``), or with no-go zones the walk
along the shortest free path round them (``free_transit_deposits``, ``free_transit_matrix``). Units:
steps for times, team-step mass units for Z (divide by k+1 for mass).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ... import libm


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PlanInputs:
    """Everything a plan depends on, from step ``k0`` to the horizon ``horizon`` (steps).

    ``targets`` (m+1,): ρ* mass of Ω_1 (index 0) and of each hole's disjoint region (mass, sums to 1).
    ``Z0`` (m+1,): measured team-step masses at k0 (mass × (k0+1)).
    ``tour``: the cyclic hole order (1-based), starting with the next hole to visit: every hole, or
    those the whole team can reach (no-go zones may cut a start off from some; the others are
    never visited, their regions only lack mass). Only the transit entries between its holes are read.
    ``transit_first``: team-mean transit steps of the first visit (from the current positions).
    ``transit`` (m, m): team-mean transit steps from hole i to hole j (row i, column j, 0-based).
    ``leaving``: hole being left at k0 (1-based; 0 when the team starts outside every hole).
    ``eta`` (m,): fill efficiency per hole (dimensionless, in (0, 1]); ``zeta``: fraction of a transit
    step's deposit left in the hole being left (dimensionless).
    ``theorem1``: enforce eq. 9 on every visit (``mode="theorem1"``) or not (``"free"``).
    ``margin``: Theorem 1 is imposed as h′ ≥ bound + margin (steps). ``dwell_min``: least dwell (steps).
    ``first_dwell_min``: least dwell of the first visit (e.g. the steps already spent), steps.
    ``first_dwell_max``: most dwell of the first visit when more visits follow (with sorties: what the
    current sortie leaves for the hole before its way home, ``Planner._clock``), steps; inf: none.
    ``slope``, ``floor`` (m,): the in-hole error model. A hole's error is
    max(t_i(k+1) − Z_i, floor_i·t_i(k+1) + slope_i·(Z_i − t_i(k+1))) (team-step units): the deficit
    below the target, and above it a branch of slope σ_i ≤ 1 through the error floor β_i·t_i at the
    target mass — a model of the shape error the in-hole law leaves. slope 1, floor 0 (the default, and
    what the planner uses) is the plain region bound |Z_i − t_i(k+1)|.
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
    first_dwell_max: float = math.inf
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
        if not self.tour or len(set(self.tour)) != len(self.tour) or not set(self.tour) <= set(range(1, m + 1)):
            raise ValueError(f"PlanInputs: tour {self.tour} is not a cyclic order of distinct holes of 1..{m}")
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
    m = len(inputs.tour)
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


def overfill_price(inputs: PlanInputs, depart) -> np.ndarray:
    """c·ln((K+1)/(k+1)) per team-step unit of overfill at departure step(s) k (objective units)."""
    k1 = np.asarray(depart, dtype=float) + 1.0
    return inputs.overfill_weight * libm.log(np.maximum((inputs.horizon + 1.0) / k1, 1.0))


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


def model_masses(inputs: PlanInputs, holes, transit, depart) -> tuple[np.ndarray, np.ndarray]:
    """(Z, k1): the model's team-step masses Z (K − k0 + 1, m+1) of every region at k = k0..K under the
    schedule (``step_rates`` accumulated from Z0), and k1 = k + 1 (K − k0 + 1,)."""
    rates = step_rates(inputs, holes, transit, depart)
    Z = inputs.Z0 + np.concatenate([np.zeros((1, inputs.n_holes + 1)), np.cumsum(rates, axis=0)])
    return Z, inputs.k0 + 1.0 + np.arange(len(Z))


def model_V(inputs: PlanInputs, holes, transit, depart) -> np.ndarray:
    """(K − k0 + 1,) the model's V_k for k = k0..K: Σ_r cost_r(Z_r(k) − t_r(k+1))/(k+1) — the region
    bound Σ_r |Z_r(k) − t_r(k+1)|/(k+1) with the default error model (``PlanInputs.cost``)."""
    Z, k1 = model_masses(inputs, holes, transit, depart)
    return inputs.cost(Z - inputs.targets * k1[:, None], k1).sum(axis=1) / k1


def poisson_spread(lam) -> np.ndarray:
    """E|X − λ|/λ for X ~ Poisson(λ), elementwise (dimensionless): 2·e^(−λ)·λ^⌊λ⌋/⌊λ⌋! (the mean absolute
    deviation of the Poisson law in closed form). 2 at λ → 0 (nothing landed where it is owed, the same
    mass in excess elsewhere), ≈ √(2/(πλ)) for large λ (the counts' noise)."""
    lam = np.asarray(lam, dtype=float)
    pos = np.maximum(lam, 1e-300)
    n = np.floor(pos)
    g = 2.0 * libm.exp(-pos + n * libm.log(pos) - libm.lgamma(n + 1.0))
    return np.where(lam > 0.0, g, 2.0)


def model_shape_V(inputs: PlanInputs, holes, transit, depart, areas: np.ndarray, kernel_area: float,
                  n_agents: int) -> np.ndarray:
    """(K − k0 + 1,) the shape error the region bound does not see, k = k0..K: Σ_r min(m_r, t_r)·g(λ_r) with
    m_r = Z_r(k)/(k+1) the model's mass of region r, g = ``poisson_spread`` and λ_r = N·Z_r(k)·a/A_r the
    deposits region r holds per kernel area — the error of deposits that land as if at random over the
    region: few per kernel area leave most of it bare (g → 2), many leave the counts' noise (g ~ λ^−½).
    ``areas`` (m+1,): each region's effective area A_r = (∫_r ρ*)²/∫_r ρ*² (grid units²; the area of ρ*'s
    spread over the region), ``kernel_area`` a the deposit kernel's, 4π·√det Σ^R (the same measure), N the
    team's deposits per step. A motion that sweeps the region in order does better than at random, one that
    returns to the same ground worse."""
    Z, k1 = model_masses(inputs, holes, transit, depart)
    Z = np.maximum(Z, 0.0)
    lam = float(n_agents) * Z * (float(kernel_area) / np.asarray(areas, dtype=float))[None, :]
    owed = np.minimum(Z, inputs.targets[None, :] * k1[:, None])
    return (owed * poisson_spread(lam)).sum(axis=1) / k1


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
# transit times (geometry, pure)
# ---------------------------------------------------------------------------------------------
def transit_deposits(points: np.ndarray, mean: np.ndarray, inv_cov: np.ndarray, radius: float,
                     v_max: float) -> float:
    """Team-mean transit steps h (eq. 9) of agents at ``points`` (N, 2) going straight at ``mean`` at
    ``v_max`` (grid units per step) until inside the ellipse (x−μ)ᵀΣ⁻¹(x−μ) ≤ r²: the deposits made
    before arriving, O(N) whatever the distance.

    After n steps an agent at distance d is at x_n = p + min(n·v_max, d)·u (u the unit direction), and
    (x_n−μ)ᵀΣ⁻¹(x_n−μ) = (d − n·v_max)²·uᵀΣ⁻¹u, so the first step inside is n* = ⌈(d − ρ)/v_max⌉ with
    ρ = r/√(uᵀΣ⁻¹u) the ellipse's reach along u. n* is then settled by the same floating-point test a
    step-by-step walk makes (``_inside``), from two steps below it: the count is the walk's exactly."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    h = []
    for p in points:
        d = mean - p
        dist = float(np.hypot(*d))
        if _inside(p, mean, inv_cov, radius):
            h.append(0.0)
            continue
        u = d / dist
        reach = radius / math.sqrt(float(u @ inv_cov @ u))
        n = max(1, math.ceil((dist - reach) / v_max) - 2)
        while not _inside(p + min(n * v_max, dist) * u, mean, inv_cov, radius):
            n += 1
        h.append(float(n - 1))
    return float(np.mean(h))


def _inside(x: np.ndarray, mean: np.ndarray, inv_cov: np.ndarray, radius: float) -> bool:
    """Whether x lies in the hole's ellipse (x−μ)ᵀΣ⁻¹(x−μ) ≤ r² (the test of ``transit_deposits``)."""
    return float((x - mean) @ inv_cov @ (x - mean)) <= radius * radius


def transit_matrix(means: np.ndarray, inv_covs: np.ndarray, radius: float, v_max: float) -> np.ndarray:
    """(m, m) team-mean transit steps from hole i (agents at its centre) to hole j; 0 on the diagonal."""
    m = len(means)
    T = np.zeros((m, m))
    for i in range(m):
        for j in range(m):
            if i != j:
                T[i, j] = transit_deposits(means[i][None], means[j], inv_covs[j], radius, v_max)
    return T


# -- round no-go zones ----------------------------------------------------------------------------
def free_transit_deposits(grid, points: np.ndarray, hole: int, v_max: float) -> float:
    """Team-mean transit steps h (eq. 9) of agents at ``points`` (N, 2) walking the shortest free path
    round the no-go zones to hole ``hole`` (1-based) at ``v_max`` — the walk the simulator makes
    (``maps.zones.TransitGuide``: the string-pulled free path cut into steps of at most v_max), counted
    as the tracker counts: the deposits before the first position inside the hole (0 for an agent
    already inside; inf for one the zones cut off). Its distance is the free path's length, so h is
    that length / v_max, whole steps (a step that would cut a zone's corner stops at it)."""
    mask = grid.hole_mask_2d(hole)
    h = []
    for p in np.atleast_2d(np.asarray(points, dtype=float)):
        if grid.in_hole(p[None], hole)[0]:
            h.append(0.0)
            continue
        wps = grid.zones.transit_waypoints(p, mask, hole, v_max)
        if wps is None:
            h.append(math.inf)
            continue
        inside = np.flatnonzero(grid.in_hole(wps, hole))
        h.append(float(inside[0]) if inside.size else float(len(wps)))
    return float(np.mean(h))


def free_transit_matrix(grid, v_max: float) -> np.ndarray:
    """(m, m) ``transit_matrix`` round the no-go zones: transit steps along the free path from hole i
    to hole j (``free_transit_deposits``), 0 on the diagonal; computed once per hole pair (the free
    space caches one Dijkstra per target hole). Agents leave from hole i's centre, as in
    ``transit_matrix``: its mean if that lies in one of the hole's free cells, else the centre of the
    hole's cell nearest to it. When the zones cut that point off from hole j (a zone splits hole i),
    they leave from the free cell of hole i nearest to it that reaches hole j; inf only when no cell
    of hole i reaches hole j (no agent can make that transit: a whole team only tours holes all its
    agents reach, ``base.team_holes``, and every agent's part of each of them reaches the others)."""
    m = grid.n_holes
    xs, ys = grid.centres()
    T = np.zeros((m, m))
    for i in range(1, m + 1):
        mean = grid.means[i - 1]
        start = mean
        ix, iy = np.nonzero(grid.hole_mask_2d(i))
        cells = np.stack([xs[ix], ys[iy]], axis=1)
        if not grid.in_hole(mean[None], i)[0] or grid.zones.contains(mean[None])[0]:
            start = cells[np.argmin(np.hypot(*(cells - mean).T))]
        for j in range(1, m + 1):
            if j != i:
                T[i - 1, j - 1] = free_transit_deposits(grid, start[None], j, v_max)
                if math.isinf(T[i - 1, j - 1]):
                    T[i - 1, j - 1] = _free_transit_from_reaching_cell(grid, cells, mean, j, v_max)
    return T


def _free_transit_from_reaching_cell(grid, cells: np.ndarray, mean: np.ndarray, hole: int, v_max: float) -> float:
    """``free_transit_deposits`` from the cell of ``cells`` (a hole's cell centres) nearest to ``mean``
    whose free-space cell has a free path to ``hole``; inf if none has."""
    space = grid.zones.space
    dist, _ = space.distances(grid.hole_mask_2d(hole), key=("hole", hole))
    q = np.floor((cells - space.lower) / space.cell).astype(np.int64)
    q = np.minimum(np.maximum(q, 0), np.array(space.shape) - 1)
    ok = np.isfinite(dist[q[:, 0] * space.shape[1] + q[:, 1]]) & ~grid.zones.contains(cells)
    for c in cells[ok][np.argsort(np.hypot(*(cells[ok] - mean).T), kind="stable")][:8]:
        h = free_transit_deposits(grid, c[None], hole, v_max)
        if math.isfinite(h):
            return h
    return math.inf
