"""Planned schedules: the QP's assembly and decoding by hand and by independent recomputation, the
exact model evaluation, the order search, brute force on a tiny instance, the executed schedule, and
``ergoplan plan`` (schedule.json, infeasible horizons exit 2)."""
from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from ergoplan.schedule import tours
from ergoplan.schedule.plan import Calibration, PlanSettings, PlanSolver, model, search_visits, solve_plan
from ergoplan.schedule.plan import qp as assembly
from ergoplan.schedule.planned import PlannedSchedule
from ergoplan.schedule.rollout import candidate_dwells, plan_continuations


# ---------------------------------------------------------------------------------------------
# hand-built inputs
# ---------------------------------------------------------------------------------------------
def two_holes(**kw) -> model.PlanInputs:
    """Ω_1 holds 0.1 of ρ*, hole 1 0.6, hole 2 0.3; the team starts outside (Z0 all in Ω_1)."""
    args = dict(targets=np.array([0.1, 0.6, 0.3]), Z0=np.array([1.0, 0.0, 0.0]), k0=0, horizon=60,
                tour=(1, 2), transit_first=3.0, transit=np.array([[0.0, 4.0], [4.0, 0.0]]))
    args.update(kw)
    return model.PlanInputs(**args)


def exact_states(inputs: model.PlanInputs, holes, transit, depart) -> np.ndarray:
    """Team-step masses Z(k) for k = k0..K by plain step-by-step accumulation (an oracle)."""
    rates = model.step_rates(inputs, holes, transit, depart)
    return inputs.Z0 + np.concatenate([np.zeros((1, inputs.n_holes + 1)), np.cumsum(rates, axis=0)])


def _poisson_mad_by_sum(lam: float) -> float:
    """E|X − λ|/λ for X ~ Poisson(λ), summed term by term from the pmf (an oracle)."""
    x = np.arange(0, int(lam + 40 * math.sqrt(lam) + 60))
    log_pmf = -lam + x * math.log(lam) - np.array([math.lgamma(v + 1.0) for v in x])
    return float((np.abs(x - lam) * np.exp(log_pmf)).sum() / lam)


def test_poisson_spread_is_the_poisson_mean_absolute_deviation():
    lams = [1e-3, 0.3, 0.999, 1.0, 1.5, 2.0, 7.3, 40.0, 1234.5]
    got = model.poisson_spread(np.array(lams))
    np.testing.assert_allclose(got, [_poisson_mad_by_sum(v) for v in lams], rtol=1e-10)
    assert model.poisson_spread(0.0) == 2.0 and model.poisson_spread(1e-12) == pytest.approx(2.0)
    assert model.poisson_spread(1e6) == pytest.approx(math.sqrt(2.0 / (math.pi * 1e6)), rel=1e-3)
    assert np.all(np.diff(model.poisson_spread(np.linspace(0.01, 50.0, 500))) < 0)   # continuous at integers, falling


@pytest.mark.parametrize("n", [30, 300, 3000, 30000])
def test_shape_term_is_the_error_of_deposits_landing_at_random(n):
    """The shape term's claim (``model.model_shape_V``): n unit deposits N(x, Σ^R) at uniform random points of
    a square where ρ* is uniform leave ∫|ρ − ρ*| − |mass − mass*| ≈ g(λ) with λ = n·4π√det Σ^R / area. Measured
    by Monte Carlo on a plain grid (the deposit as cell-centre Gaussian values): within 20 % from λ 0.1 to 100
    (the edge band, where deposits spill out, is what the model leaves out)."""
    rng = np.random.default_rng(7)
    sig, lo, hi, L = math.sqrt(3.0), 10.0, 110.0, 120
    xs = np.arange(L) + 0.5
    inside = (xs >= lo) & (xs <= hi)
    region = np.outer(inside, inside)
    target = region / region.sum()
    errs = []
    for _ in range(3):
        P = rng.uniform(lo, hi, size=(n, 2))
        gx = np.exp(-0.5 * (xs[None, :] - P[:, :1]) ** 2 / sig ** 2)
        gy = np.exp(-0.5 * (xs[None, :] - P[:, 1:]) ** 2 / sig ** 2)
        rho = gx.T @ gy / (2.0 * math.pi * sig ** 2 * n)
        errs.append(np.abs(rho - target)[region].sum() - abs(rho[region].sum() - 1.0))
    lam = n * 4.0 * math.pi * sig ** 2 / region.sum()
    assert float(model.poisson_spread(lam)) == pytest.approx(np.mean(errs), rel=0.2)


def test_shape_term_along_a_plan_by_hand():
    """One visit to hole 1 (transit 3, dwell to K = 60, η = 1): the shape term at every step from the masses
    of ``exact_states`` — Σ_r min(Z_r, t_r(k+1))·g(N·Z_r·a/A_r)/(k+1), g by its pmf sum."""
    inp = two_holes()
    holes, transit, depart = np.array([1]), np.array([3.0]), np.array([60])
    areas, a, N = np.array([500.0, 80.0, 40.0]), 37.7, 3
    got = model.model_shape_V(inp, holes, transit, depart, areas, a, N)
    Z = exact_states(inp, holes, transit, depart)
    assert got.shape == (61,)
    for k in (0, 2, 3, 4, 30, 60):
        want = sum(min(Z[k, r], inp.targets[r] * (k + 1)) * (_poisson_mad_by_sum(N * Z[k, r] * a / areas[r])
                                                          if Z[k, r] > 0 else 2.0) for r in range(3)) / (k + 1)
        assert got[k] == pytest.approx(want, rel=1e-9), k
    # k = 0: only Ω_1 holds mass (Z = 1 against its 0.1), the holes hold none and add nothing
    assert got[0] == pytest.approx(0.1 * _poisson_mad_by_sum(N * a / 500.0), rel=1e-9)


def test_region_areas_of_gaussian_holes_and_the_kernel_area(paper_problem):
    """A Gaussian's effective area (∫ρ)²/∫ρ² is 4π·√det Σ: the paper's holes, cut at the region's edge, within
    3 % of it; the kernel's, 4π·√det Σ^R, exactly."""
    from ergoplan.density import Grid
    from ergoplan.schedule.plan.calibration import region_areas, team_kernel_area

    grid = Grid.from_problem(paper_problem)
    areas = region_areas(grid)
    closed = [4.0 * math.pi * math.sqrt(np.linalg.det(np.array(c.cov))) for c in paper_problem.components]
    np.testing.assert_allclose(areas[1:], closed, rtol=0.03)
    assert np.all(areas[1:] <= np.array(closed))   # the cut-off tails only shrink it
    assert team_kernel_area(paper_problem.agents, 3) == pytest.approx(4.0 * math.pi * 3.0, rel=1e-12)


def test_slots_follow_the_tour_and_the_transit_matrix():
    inp = two_holes(tour=(2, 1), leaving=0, transit=np.array([[0.0, 4.0], [5.0, 0.0]]))
    s = model.make_slots(inp, 3, 5)
    assert s.holes.tolist() == [2, 1, 2, 1, 2]
    assert s.previous.tolist() == [0, 2, 1, 2, 1]
    assert s.transit.tolist() == [3.0, 5.0, 4.0, 0.0, 0.0]     # 2→1 is T[1,0] = 5, 1→2 is 4
    assert s.active.tolist() == [True, True, True, False, False]


def test_deposit_rates_by_hand():
    inp = two_holes(eta=np.array([0.9, 0.8]), zeta=0.1)
    dw = model.dwell_rates(inp, np.array([1, 2]))
    np.testing.assert_allclose(dw, [[0.1, 0.9, 0.0], [0.2, 0.0, 0.8]])
    tr = model.transit_rates(inp, np.array([0, 1]))
    np.testing.assert_allclose(tr, [[1.0, 0.0, 0.0], [0.9, 0.1, 0.0]])   # leaving hole 1 spills ζ back


def test_errors_at_the_sample_points_by_hand():
    """Visit 1 (hole 1): transit 3, dwell 7; visit 2 (hole 2): transit 4, dwell 46 (to K = 60)."""
    inp = two_holes()
    pat = assembly.make_pattern(2, 2, Q=2)
    slots = model.make_slots(inp, 2, 2)
    D = np.array([7.0, 46.0])
    e = assembly.point_errors(inp, pat, slots, D)
    t = inp.targets
    # points: slot 0 start (k=0), arrival (3), mid-dwell (6.5); slot 1 start (10), arrival (14), mid (37); end (60)
    Z = {0: [1, 0, 0], 3: [4, 0, 0], 6.5: [4, 3.5, 0], 10: [4, 7, 0], 14: [8, 7, 0], 37: [8, 7, 23], 60: [8, 7, 46]}
    for p, k in enumerate([0, 3, 6.5, 10, 14, 37, 60]):
        np.testing.assert_allclose(e[p], np.array(Z[k]) - t * (k + 1), atol=1e-12)
    np.testing.assert_allclose(assembly.point_times(pat, slots, 0, D), [0, 3, 6.5, 10, 14, 37, 60])


def affine_errors(inputs: model.PlanInputs, pattern: assembly.Pattern, slots: model.Slots):
    """The errors at the sample points with the states eliminated: e = e0 + G·D, e0 (P·(m+1),) and
    G (P·(m+1), size) dense — an independent re-computation of the lifted QP's errors (an oracle)."""
    R1 = pattern.n_regions
    R = slots.transit * slots.active
    tr = model.transit_rates(inputs, slots.previous) * slots.active[:, None]
    dw = model.dwell_rates(inputs, slots.holes) * slots.active[:, None]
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


def test_eliminated_and_lifted_errors_agree(rng):
    inp = two_holes(tour=(2, 1), eta=np.array([0.8, 0.95]), zeta=0.05, Z0=np.array([3.0, 1.0, 0.5]),
                    k0=4, horizon=200)
    pat = assembly.make_pattern(5, 2, Q=3)
    slots = model.make_slots(inp, 4, 5)
    for _ in range(5):
        D = rng.uniform(1, 40, 5) * slots.active
        e0, G = affine_errors(inp, pat, slots)
        np.testing.assert_allclose((e0 + G @ D).reshape(-1, 3), assembly.point_errors(inp, pat, slots, D), atol=1e-9)


def test_quadrature_weights_integrate_by_the_trapezoid_rule():
    """Σ_p w_p·(τ_p+1)·f(τ_p) is the trapezoid rule of f over [k0, K] on the segment grid."""
    inp = two_holes(horizon=80)
    pat = assembly.make_pattern(3, 2, Q=2)
    slots = model.make_slots(inp, 3, 3)
    D = np.array([5.0, 10.0, 80 - 3 - 4 - 4 - 15.0])
    w = assembly.point_weights(pat, slots, 0, D)
    tau = assembly.point_times(pat, slots, 0, D)
    for f in (lambda k: np.ones_like(k), lambda k: k, lambda k: 3 * k + 2):
        np.testing.assert_allclose((w * (tau + 1) * f(tau)).sum(), np.trapezoid(f(np.unique(tau)), np.unique(tau)))


def test_assembled_qp_holds_at_the_consistent_point():
    """At x = primal_guess(D) every row of the lifted QP is satisfied (dynamics with equality, the
    epigraph tight), and the objective Σ w·s is the quadrature of the model's cost."""
    inp = two_holes(eta=np.array([0.9, 0.85]), zeta=0.05, slope=np.array([0.5, 1.0]), floor=np.array([0.2, 0.0]),
                    horizon=120, theorem1=False)
    pat = assembly.make_pattern(4, 2, Q=2)
    slots = model.make_slots(inp, 4, 4)
    D = np.array([6.0, 9.0, 20.0, 0.0])
    D[-1] = inp.remaining - slots.transit.sum() - D[:-1].sum()
    qp = assembly.assemble(inp, pat, slots, D, prox=0.0)
    x = assembly.primal_guess(inp, pat, slots, D)
    Ax = qp.A(pat) @ x
    assert np.all(Ax >= qp.l - 1e-8) and np.all(Ax <= np.minimum(qp.u, 1e20) + 1e-8)
    rb = pat.row_blocks
    for block in ("dynZ", "dyntau", "init", "horizon"):
        a, b = rb[block]
        np.testing.assert_allclose(Ax[a:b], qp.l[a:b], atol=1e-8)
    # the epigraph is tight: one of the two branches is active for every (point, region)
    a1, b1 = rb["upper"]
    a2, b2 = rb["lower"]
    slack = np.minimum(Ax[a1:b1] - qp.l[a1:b1], Ax[a2:b2] - qp.l[a2:b2])
    np.testing.assert_allclose(slack, 0.0, atol=1e-8)
    tau1 = assembly.point_times(pat, slots, 0, D) + 1
    cost = inp.cost(assembly.point_errors(inp, pat, slots, D), tau1).sum(axis=1)
    np.testing.assert_allclose(qp.q[pat.i_s:pat.i_o] @ x[pat.i_s:pat.i_o], (qp.weights * cost).sum())


def test_overfill_slack_prices_the_excess_at_departure():
    """Hole 1 (share 0.6) dwelt 40 of the first 43 steps is over (1+δ)·share at departure: the slack
    holds the excess Z − (1+δ)·t·(k+1) and the QP prices it at c·ln((K+1)/(k+1)), as the exact term."""
    inp = two_holes(horizon=100, overfill_share=0.05, overfill_weight=2.0, theorem1=False)
    pat = assembly.make_pattern(2, 2, Q=1)
    slots = model.make_slots(inp, 2, 2)
    D = np.array([40.0, 100 - 3 - 4 - 40.0])
    qp = assembly.assemble(inp, pat, slots, D, prox=0.0)
    x = assembly.primal_guess(inp, pat, slots, D)
    excess0 = 40.0 - 1.05 * 0.6 * 44.0                        # Z_1 at k = 43 is 40 (η = 1)
    excess1 = max(53.0 - 1.05 * 0.3 * 101.0, 0.0)             # hole 2 gets the last 53 steps
    np.testing.assert_allclose(x[pat.i_o:], [excess0, excess1])
    Ax = qp.A(pat) @ x
    a, b = pat.row_blocks["overfill"]
    assert np.all(Ax[a:b] <= qp.u[a:b] + 1e-9)
    price = 2.0 * np.log(101.0 / np.array([44.0, 101.0]))
    np.testing.assert_allclose(qp.q[pat.i_o:], price)
    depart = np.array([43, 100])
    assert model.overfill_penalty(inp, slots.holes, slots.transit, depart) == pytest.approx(price @ [excess0, excess1])


def test_weight_gradient_matches_finite_differences(rng):
    inp = two_holes(horizon=150, eta=np.array([0.9, 0.95]))
    pat = assembly.make_pattern(4, 2, Q=2)
    slots = model.make_slots(inp, 4, 4)
    D = np.array([8.0, 15.0, 30.0, 150 - 3 - 12 - 53.0])
    tau1 = assembly.point_times(pat, slots, 0, D) + 1
    E = inp.cost(assembly.point_errors(inp, pat, slots, D), tau1).sum(axis=1)   # frozen at D
    g = assembly.weight_gradient(inp, pat, slots, D)
    for l in range(4):
        h = np.zeros(4)
        h[l] = 1e-4
        fd = ((assembly.point_weights(pat, slots, 0, D + h) - assembly.point_weights(pat, slots, 0, D - h)) @ E) / 2e-4
        assert fd == pytest.approx(g[l], rel=1e-5, abs=1e-9)


def test_theorem1_rows_are_exact_at_the_reference():
    """The linearised row D_n + c1·Z_{n,0} + c2·Σ Z_{n,r≥1} equals D_n·(1 − R_n·a/(1−a)/D_n)-form at D_ref:
    evaluated at the consistent point it gives D_n − R_n·Z_Ω2/Z_Ω1 + D̄_n (eq. 9 rearranged)."""
    inp = two_holes(eta=np.array([0.9, 0.8]), Z0=np.array([2.0, 1.0, 0.5]), k0=3, horizon=90)
    slots = model.make_slots(inp, 3, 3)
    D = np.array([5.0, 7.0, 60.0])
    c1, c2, rhs = assembly.theorem1_linearised(inp, slots, D)
    Z, _ = assembly.slot_states(inp, slots, D)
    lhs = D + c1 * Z[:-1, 0] + c2 * Z[:-1, 1:].sum(axis=1)
    a = Z[:-1, 1:].sum(axis=1) / Z[:-1].sum(axis=1)
    np.testing.assert_allclose(lhs - D, D - slots.transit * a / (1 - a))
    np.testing.assert_allclose(rhs, D + inp.margin)


# ---------------------------------------------------------------------------------------------
# exact evaluation and decoding
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [False, True])
def test_closed_form_sum_equals_the_step_by_step_model(rng, shape):
    for _ in range(6):
        m = 3
        kw = dict(slope=rng.uniform(0.1, 1, m), floor=rng.uniform(0, 0.4, m)) if shape else {}
        inp = model.PlanInputs(targets=rng.dirichlet(np.ones(m + 1)), Z0=rng.random(m + 1) * 5, k0=7, horizon=300,
                            tour=(2, 1, 3), transit_first=3.4, transit=rng.random((m, m)) * 10, leaving=1,
                            eta=rng.uniform(0.7, 1, m), zeta=0.1, **kw)
        holes, tr = np.array([2, 1, 3, 2]), np.array([3.4, 5.5, 2.0, 7.3])
        depart = np.sort(rng.choice(np.arange(20, 300), 3, replace=False)).tolist() + [300]
        Z = exact_states(inp, holes, tr, depart)
        k1 = 8.0 + np.arange(len(Z))
        t = inp.targets
        e = Z - t * k1[:, None]
        sig, flo = inp.region_slope, inp.region_floor
        direct = (np.maximum(-e, sig * e + flo * t * k1[:, None]).sum(axis=1) / k1).sum()
        assert model.model_V_sum(inp, holes, tr, depart) == pytest.approx(direct, rel=1e-12)
        assert model.model_V(inp, holes, tr, depart).sum() == pytest.approx(direct, rel=1e-12)


def test_positive_ratio_sums_by_brute_force(rng):
    c, b = rng.normal(size=80) * 10, rng.normal(size=80)
    u1 = rng.integers(1, 30, 80)
    u2 = u1 + rng.integers(-1, 40, 80)
    ref_pos = [sum(max(b[i] + c[i] / u, 0.0) for u in range(u1[i], u2[i] + 1)) for i in range(80)]
    np.testing.assert_allclose(model._sum_pos_ratio(c, b, u1, u2), ref_pos, atol=1e-10)


def theorem1_oracle(inp, holes, transit, depart):
    """a, bound, ok per visit from the step-by-step masses (independent of check_theorem1)."""
    Z = exact_states(inp, holes, transit, depart)
    starts = [inp.k0] + list(depart[:-1])
    out = []
    for n, s in enumerate(starts):
        z = Z[s - inp.k0]
        a = z[1:].sum() / z.sum()
        bound = 0.0 if transit[n] <= 0 else a / (1 - a) * transit[n]
        out.append((a, bound, depart[n] - s - transit[n] > bound))
    return out


def test_decode_gives_integer_steps_that_meet_theorem1():
    inp = two_holes(horizon=200, eta=np.array([0.9, 0.9]), Z0=np.array([1.0, 3.0, 0.0]), k0=3)   # a = 0.75
    slots = model.make_slots(inp, 5, 5)
    dec = model.decode(inp, slots, np.array([0.0, 0.0, 0.0, 0.0, 100.0]))   # every dwell too short
    assert dec.depart.dtype.kind == "i"
    assert dec.depart[-1] == 200 and np.all(np.diff(dec.depart) > 0)
    starts = np.concatenate([[3], dec.depart[:-1]])
    np.testing.assert_allclose(dec.dwell, dec.depart - starts - slots.transit)
    assert dec.feasible
    for (a, bound, ok), a_, b_ in zip(theorem1_oracle(inp, dec.holes, dec.transit, dec.depart), dec.a, dec.bound):
        assert ok and a == pytest.approx(a_) and bound == pytest.approx(b_)
    # each repaired departure is the first integer step that meets the least dwell and the bound
    for n in range(4):
        tight = dec.depart.copy()
        tight[n] -= 1
        short = tight[n] - starts[n] - slots.transit[n] < inp.dwell_min
        assert short or not theorem1_oracle(inp, dec.holes, dec.transit, tight)[n][2]
    assert np.any(dec.bound[1:4] > 1.0)        # the bound, not the least dwell, decided some of them


def test_decode_reports_an_infeasible_horizon():
    inp = two_holes(horizon=3)            # the first transit alone takes 3 steps
    dec = model.decode(inp, model.make_slots(inp, 1, 1), np.array([0.0]))
    assert not dec.feasible


# ---------------------------------------------------------------------------------------------
# the solver: brute force on a tiny instance, modes, a single hole
# ---------------------------------------------------------------------------------------------
def brute_force(inp: model.PlanInputs, V: int) -> float:
    """Best exact model score over every integer schedule of V visits (feasible under eq. 9)."""
    slots = model.make_slots(inp, V, V)
    R = slots.transit
    best = math.inf
    for cut in itertools.combinations(range(inp.k0 + 1, inp.horizon), V - 1):
        depart = np.array(list(cut) + [inp.horizon])
        starts = np.concatenate([[inp.k0], depart[:-1]])
        dwell = depart - starts - R
        if np.any(dwell < inp.dwell_min):
            continue
        if inp.theorem1 and not model.check_theorem1(inp, slots.holes, R, depart)[2].all():
            continue
        best = min(best, model.model_V_sum(inp, slots.holes, R, depart) + model.overfill_penalty(inp, slots.holes, R, depart))
    return best


@pytest.mark.parametrize("mode,overfill", [("theorem1", 0.0), ("free", 0.0), ("theorem1", 1.0)])
def test_solver_agrees_with_brute_force_on_a_tiny_instance(mode, overfill):
    """Every integer schedule of V visits enumerated and scored exactly; the sequential QP (with a
    fine quadrature, 4 sub-intervals per dwell) lands within 0.5 % of the best, and never below it."""
    inp = two_holes(horizon=48, eta=np.array([0.95, 0.9]), theorem1=mode == "theorem1", overfill_weight=overfill)
    solver = PlanSolver(2, PlanSettings(sqp_iterations=20, eps=1e-6, quad=4))
    refs = {V: brute_force(inp, V) for V in (1, 2, 3, 4)}
    for V in (2, 3, 4):
        ref = refs[V]
        got = solver.solve(inp, V, iterations=20, final=True)
        assert got.decoded is not None and got.decoded.feasible
        assert got.score >= ref - 1e-9                     # nothing beats exhaustive search
        assert got.score <= ref * 1.005 + 1e-9, (V, got.score, ref)
    best_V = min(refs.values())
    found = search_visits(solver, inp, iterations=20, final=True)
    assert found.score <= best_V * 1.005


def test_free_mode_never_scores_worse_than_theorem1():
    for K in (80, 150):
        scores = {}
        for mode in ("theorem1", "free"):
            inp = two_holes(horizon=K, theorem1=mode == "theorem1")
            scores[mode] = search_visits(PlanSolver(2), inp, iterations=6, final=True).score
        assert scores["free"] <= scores["theorem1"] + 1e-6


def test_single_hole_plan_is_one_visit_for_the_whole_horizon(tiny_problem):
    import dataclasses
    one = dataclasses.replace(tiny_problem, components=tiny_problem.components[:1])
    one = dataclasses.replace(one, components=(dataclasses.replace(one.components[0], weight=1.0),))
    r = solve_plan(one, steps=200, agents=2, mode="theorem1")
    assert r.feasible and r.order == (1,)
    assert len(r.visits) == 1
    v = r.visits[0]
    assert v["depart"] == 200 and v["dwell_steps"] == pytest.approx(200 - v["transit_steps"])


def test_tiny_plan_is_consistent_and_meets_theorem1(tiny_problem):
    r = solve_plan(tiny_problem, steps=400, agents=3, mode="theorem1")
    assert r.feasible
    doc = r.to_json()
    json.dumps(doc, allow_nan=False)
    visits = doc["visits"]
    assert visits[-1]["depart"] == 400
    prev = 0
    for v in visits:
        assert v["start"] == prev and v["depart"] > v["start"]
        assert v["dwell_steps"] == pytest.approx(v["depart"] - v["start"] - v["transit_steps"], abs=1e-3)
        assert v["theorem1_ok"] and v["dwell_steps"] > v["theorem1_bound"]
        assert v["theorem1_bound"] == pytest.approx(v["a"] / (1 - v["a"]) * v["transit_steps"], rel=1e-3, abs=1e-3)
        prev = v["depart"]
    assert sorted(doc["order"]) == [1, 2]
    assert doc["predicted_V_integral"] > 0 and doc["solver"]["name"] == "osqp"
    assert doc["predicted_V_integral"] == pytest.approx(doc["model_V_integral"] + doc["shape_V_integral"], rel=1e-12)
    assert doc["shape_V_integral"] > 0


def test_infeasible_horizon_is_a_status(tiny_problem):
    r = solve_plan(tiny_problem, steps=2, agents=3, mode="theorem1")
    assert r.status == "infeasible" and "steps" in r.message and r.visits == []


# ---------------------------------------------------------------------------------------------
# order search
# ---------------------------------------------------------------------------------------------
def test_held_karp_is_the_shortest_cycle(rng):
    for m in (3, 5, 6):
        cost = rng.uniform(1, 10, (m, m))
        tour = tours.held_karp(cost)
        best = min(tours.tour_length((1,) + p, cost) for p in itertools.permutations(range(2, m + 1)))
        assert sorted(tour) == list(range(1, m + 1)) and tours.tour_length(tour, cost) == pytest.approx(best)


def test_two_opt_never_lengthens_and_candidates_cover_starts(rng):
    cost = rng.uniform(1, 10, (9, 9))
    nn = tours.nearest_tour(cost)
    assert tours.tour_length(tours.two_opt(nn, cost), cost) <= tours.tour_length(nn, cost) + 1e-12
    cands = tours.candidate_tours(cost)                        # m = 9 > 8: heuristic, both directions
    assert len(cands) == 18 and {c[0] for c in cands} == set(range(1, 10))
    small = tours.candidate_tours(cost[:4, :4])                # m ≤ 4: every cyclic order
    assert len(small) == 24


def test_transit_steps_count_deposits_outside_the_target():
    inv = np.eye(2) / 4.0                                   # circle of radius 2·3 = 6
    # 30 units from the centre at v_max 5: inside (distance ≤ 6) after 5 steps → 4 transit deposits
    assert model.transit_deposits(np.array([[30.0, 0.0]]), np.zeros(2), inv, 3.0, 5.0) == 4.0
    assert model.transit_deposits(np.array([[1.0, 0.0]]), np.zeros(2), inv, 3.0, 5.0) == 0.0


def transit_walk(points, mean, inv_cov, radius, v_max) -> float:
    """Team-mean transit steps by walking each agent step by step (the oracle of the closed form)."""
    h = []
    for p in np.atleast_2d(points):
        d = mean - p
        dist = float(np.hypot(*d))
        inside = lambda x: float((x - mean) @ inv_cov @ (x - mean)) <= radius * radius
        if inside(p):
            h.append(0.0)
            continue
        n = 1
        while not inside(p + min(n * v_max, dist) * (d / dist)):
            n += 1
        h.append(float(n - 1))
    return float(np.mean(h))


def test_closed_form_transit_count_equals_the_step_by_step_walk(rng):
    inv = np.linalg.inv(np.array([[4.0, 1.0], [1.0, 2.0]]))
    # hand cases: an exact multiple of v_max to the boundary along an axis of a circle (r·2 = 6), and
    # a start on the boundary
    circle = np.eye(2) / 4.0
    assert model.transit_deposits(np.array([[16.0, 0.0]]), np.zeros(2), circle, 3.0, 5.0) == 1.0
    assert transit_walk(np.array([[16.0, 0.0]]), np.zeros(2), circle, 3.0, 5.0) == 1.0
    assert model.transit_deposits(np.array([[0.0, 6.0]]), np.zeros(2), circle, 3.0, 5.0) == 0.0
    for v_max in (0.3, 1.0, 2.5, 7.0, 40.0):
        for _ in range(40):
            points = rng.uniform(-60, 60, (3, 2))
            mean = rng.uniform(-5, 5, 2)
            assert model.transit_deposits(points, mean, inv, 2.5, v_max) == transit_walk(points, mean, inv, 2.5, v_max)
    grid_points = np.stack(np.meshgrid(np.arange(-30.0, 31.0, 3.0), np.arange(-30.0, 31.0, 3.0)), -1).reshape(-1, 2)
    for p in grid_points:   # integer geometry: boundary hits at whole steps
        assert model.transit_deposits(p[None], np.zeros(2), circle, 3.0, 3.0) == transit_walk(p[None], np.zeros(2), circle, 3.0, 3.0)


def test_plan_with_a_tiny_v_max_completes(tmp_path, capsys):
    """v_max = 0.01 makes every transit thousands of steps: the plan still answers (here: infeasible
    theorem1 horizon or a plan), without walking the transits step by step."""
    from pathlib import Path

    from ergoplan.cli import main

    src = tmp_path / "slow.toml"
    src.write_text((Path(__file__).resolve().parents[1] / "problems" / "paper_4holes.toml").read_text().replace("v_max = 10.0", "v_max = 0.01"))
    out = tmp_path / "schedule.json"
    code = main(["plan", str(src), "--mode", "free", "--out", str(out)])
    assert code in (0, 2) and out.exists() == (code == 0)
    text = capsys.readouterr()
    assert ("plan/free" in text.out) if code == 0 else ("infeasible" in text.err)


# ---------------------------------------------------------------------------------------------
# calibration and execution on the real ledger
# ---------------------------------------------------------------------------------------------
def test_calibration_pools_fill_efficiency_behind_its_prior():
    c = Calibration(np.array([1.0, 1.0]), 10.0, np.array([[0.0, 5.0], [5.0, 0.0]]))
    c.observe(1, 0, transit=5.0, dwell=30.0, dZ=np.array([8.0, 27.0, 0.0]))
    assert c.eta[0] == pytest.approx((10 + 27) / 40) and c.eta[1] == 1.0
    c.observe(2, 1, transit=6.0, dwell=10.0, dZ=np.array([1.0, 0.6, 9.0]))
    assert c.zeta == pytest.approx(0.1) and c.transit[0, 1] == 6.0 and c.transit[1, 0] == 5.0


@pytest.mark.parametrize("mode", ["theorem1", "free"])
def test_planned_run_meets_theorem1_with_the_measured_a(tiny_problem, mode):
    from ergoplan.sim import simulate

    trace = simulate(tiny_problem, schedule="planned", steps=400, agents=2, progress=False,
                     mode=mode)
    s = trace.summary()
    assert s["schedule"] == "planned" and s["plan_mode"] == mode and s["plan_status"] == "solved"
    complete = [v for v in s["visits"] if v["complete"]]
    assert len(complete) >= 2
    if mode == "theorem1":
        assert all(v["theorem1_ok"] for v in complete)
        assert s["theorem1_held"] == s["theorem1_checked"]
    holes = [v["hole"] for v in s["visits"]]
    order = s["plan_order"]
    for a, b in zip(holes, holes[1:]):                     # the tour is followed cyclically
        assert order[(order.index(a) + 1) % len(order)] == b


def test_bad_mode_is_a_flag_error(tiny_problem):
    from ergoplan.errors import FlagError
    with pytest.raises(FlagError):
        solve_plan(tiny_problem, steps=100, agents=2, mode="fast")


# ---------------------------------------------------------------------------------------------
# ergoplan plan
# ---------------------------------------------------------------------------------------------
def test_plan_command_writes_schedule_json(tiny_toml, tmp_path, capsys):
    from ergoplan.cli import main

    src = tmp_path / "tiny.toml"
    src.write_text(tiny_toml)
    out = tmp_path / "schedule.json"
    assert main(["plan", str(src), "--steps", "300", "--agents", "2", "--mode", "free", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["status"] == "solved" and doc["mode"] == "free" and doc["steps"] == 300
    for key in ("order", "visits", "predicted_V_integral", "solver"):
        assert key in doc
    assert {"status", "solve_seconds"} <= set(doc["solver"])
    assert "plan/free" in capsys.readouterr().out


def test_plan_cli_exits_2_on_an_infeasible_horizon(tmp_path, tiny_toml):
    src = tmp_path / "tiny.toml"
    src.write_text(tiny_toml)
    out = tmp_path / "schedule.json"
    proc = subprocess.run([sys.executable, "-m", "ergoplan", "plan", str(src), "--steps", "2", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "infeasible" in lines[0] and "tiny.toml" in lines[0]
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# look-ahead by simulation (rollouts on clones of the run)
# ---------------------------------------------------------------------------------------------
def test_candidate_dwells_by_hand():
    """Theorem 1's least whole dwell ⌈bound⌉ + offsets and the plan's ⌈h′⌉; free mode adds fractions of
    the least dwell (below the bound); an infinite bound leaves theorem1 mode only the plan's."""
    offsets, fractions = (0, 10, 50), (0.0, 0.5)
    assert candidate_dwells(120.2, 200.5, "theorem1", offsets, fractions) == [121.0, 131.0, 171.0, 201.0]
    assert candidate_dwells(120.2, 200.5, "free", offsets, fractions) == [0.0, 60.0, 121.0, 131.0, 171.0, 201.0]
    assert candidate_dwells(120.2, math.inf, "theorem1", offsets, fractions) == [121.0, 131.0, 171.0]
    assert candidate_dwells(0.0, 131.0, "theorem1", offsets, fractions) == [0.0, 10.0, 50.0, 131.0]
    assert candidate_dwells(math.inf, 90.2, "theorem1", offsets, fractions) == [91.0]
    assert candidate_dwells(math.inf, math.inf, "free", offsets, fractions) == [0.0, 10.0, 50.0]


def test_plan_continuations_by_hand():
    """The plan's dwells rounded up, then each scaled copy rounded up: same visits, same order."""
    dwell = np.array([120.2, 40.0, 301.5])
    assert plan_continuations(dwell, (0.8, 1.25)) == [(121.0, 40.0, 302.0), (97.0, 32.0, 242.0),
                                                      (151.0, 50.0, 377.0)]
    assert plan_continuations(dwell, ()) == [(121.0, 40.0, 302.0)]


@pytest.mark.parametrize("mode", ["theorem1", "free"])
def test_rollout_is_exact_never_rises_and_never_loses_to_greedy(tiny_problem, mode):
    """Every prediction is a full simulation of a clone, and the candidates include the previous
    decision's continuation: the predicted Σ V never rises and the run ends exactly on the last one.
    Algorithm 1 itself is one of the candidates at step 0, so the independent greedy run bounds it."""
    from ergoplan.sim import simulate

    steps = 500
    verify = mode == "theorem1"   # re-simulate the incumbent, whose value is otherwise taken as known
    s = simulate(tiny_problem, schedule="planned", steps=steps, agents=2, progress=False,
                 mode=mode, schedule_options={"rollout_offsets": (0, 20, 60), "rollout_verify": verify}).summary()
    greedy = simulate(tiny_problem, schedule="greedy", steps=steps, agents=2, progress=False).summary()
    predicted = s["plan_rollout_predicted"]
    assert s["plan_rollout"] and s["plan_rollout_decisions"] == len(predicted) >= 3
    assert s["plan_rollout_orders"] >= 2 and s["plan_rollout_runs"] > s["plan_rollout_orders"]
    assert all(b <= a + 1e-9 for a, b in zip(predicted, predicted[1:]))
    assert s["V_integral"] == pytest.approx(predicted[-1], rel=1e-12)
    assert s["V_integral"] <= greedy["V_integral"] + 1e-9
    assert s["plan_rollout_verify_error"] == (0.0 if verify else None)
    if mode == "theorem1":
        assert all(v["theorem1_ok"] for v in s["visits"] if v["complete"])
    # the planner's prediction (issue 36): the lower of the step-0 simulations — the chosen order by the rule
    # (an upper bound on the run) and the plan flown by its dwells; the region model's own value beside it
    assert predicted[0] >= s["V_integral"] - 1e-9
    flown = s["plan_flown_V_integral"]
    assert s["plan_predicted_V_integral"] == min(predicted[0], flown)
    assert s["plan_prediction"] == ("look-ahead" if predicted[0] <= flown else "flown")
    assert 0 < s["plan_model_V_integral"] != s["plan_predicted_V_integral"]
    off = simulate(tiny_problem, schedule="planned", steps=steps, agents=2, progress=False, mode=mode,
                   look_ahead=False).summary()
    assert off["plan_model_V_integral"] == s["plan_model_V_integral"] and off["plan_prediction"] == "flown"
    unflown = simulate(tiny_problem, schedule="planned", steps=steps, agents=2, progress=False, mode=mode,
                       look_ahead=False, schedule_options={"predict_by_flight": False}).summary()
    assert unflown["V_integral"] == off["V_integral"]   # the flight is a clone's: the run does not move
    assert unflown["plan_prediction"] == "model" and unflown["plan_flown_V_integral"] is None
    assert off["plan_predicted_V_integral"] == off["plan_flown_V_integral"]
    assert unflown["plan_predicted_V_integral"] == pytest.approx(
        unflown["plan_model_V_integral"] + unflown["plan_shape_V_integral"], rel=1e-12)


class _OpenLoop:
    """The oracle of the flown prediction: the plan's tour and dwells followed step by step through
    ``Mission.advance`` (no compiled stays, no clone), each visit left at its planned team-mean dwell once
    Theorem 1 holds."""

    def __init__(self, tour, dwell, theorem1: bool):
        self.tour, self.dwell, self.theorem1, self.visit = tuple(tour), list(dwell), theorem1, 0

    def decide(self, k, ledger, tracker):
        from ergoplan.schedule.base import next_departure

        if not tracker.all_arrived or self.visit >= len(self.dwell) - 1:
            return None
        if tracker.dwell_steps(k) < self.dwell[self.visit] or (self.theorem1 and not tracker.theorem1_holds(k)):
            return None
        self.visit += 1
        return next_departure(self.tour, tracker.target, tracker.cycle)


@pytest.mark.parametrize("mode", ["theorem1", "free"])
def test_flown_prediction_is_the_plan_flown_step_by_step(tiny_problem, mode):
    """Look-ahead off, paper law: the prediction is the step-0 plan flown open loop to the horizon — the same
    Σ V_k as that plan followed step by step on a mission of its own."""
    from ergoplan.density import DensityLedger, Grid
    from ergoplan.sim import simulate
    from ergoplan.sim.loop import make_motion
    from ergoplan.sim.mission import Mission

    steps, n = 500, 2
    s = simulate(tiny_problem, schedule="planned", steps=steps, agents=n, progress=False, mode=mode,
                 look_ahead=False).summary()
    grid = Grid.from_problem(tiny_problem)
    ledger = DensityLedger(grid, n, max_steps=steps)
    sched = PlannedSchedule.from_problem(tiny_problem, grid, n, steps, mode=mode, rollout=False)
    mover = make_motion("paper", tiny_problem, grid, n, "combined")
    mission = Mission.begin(tiny_problem, grid, ledger, sched, mover, n, steps=steps)
    dec = sched.initial_plan.decoded
    assert list(dec.holes[:len(sched.tour)]) == list(sched.tour)
    oracle = _OpenLoop(sched.tour, dec.dwell, mode == "theorem1")
    while mission.k < steps:
        mission.advance(oracle.decide(mission.k, mission.ledger, mission.tracker))
    assert s["plan_prediction"] == "flown"
    assert s["plan_predicted_V_integral"] == pytest.approx(mission.V_sum, rel=1e-12)
    assert oracle.visit >= 2   # the plan's departures were taken


def test_look_ahead_on_forked_workers_gives_the_serial_numbers(tiny_problem):
    """The candidates simulated in two forked processes give the very run the serial look-ahead gives."""
    from ergoplan.parallel import fork_workers
    from ergoplan.sim import simulate

    runs = [simulate(tiny_problem, schedule="planned", steps=400, agents=2, progress=False,
                     schedule_options={"rollout_workers": w, "rollout_offsets": (0, 20, 60)}).summary()
            for w in (1, 2)]
    serial, forked = runs
    assert serial["plan_rollout_workers"] == 1 and forked["plan_rollout_workers"] == fork_workers(2)
    for key in ("V_integral", "V_final", "visits", "plan_rollout_predicted", "plan_rollout_choices",
                "plan_rollout_runs", "plan_rollout_steps"):
        assert serial[key] == forked[key], key


def test_run_tasks_keeps_order_and_is_serial_where_forking_is_unsafe():
    import os
    import threading

    from ergoplan.parallel import fork_workers, run_tasks

    tasks = [lambda i=i: (i * i, os.getpid()) for i in range(7)]
    values = run_tasks(tasks, 2)
    assert [v for v, _ in values] == [i * i for i in range(7)]
    assert os.getpid() not in {pid for _, pid in values}   # they ran in the forked workers
    assert run_tasks(tasks, 1) == [(i * i, os.getpid()) for i in range(7)]
    assert run_tasks(tasks[:1], 2) == [(0, os.getpid())]   # one task: no workers
    assert fork_workers(1) == 1
    seen = []
    worker = threading.Thread(target=lambda: seen.append(fork_workers(2)))
    worker.start()
    worker.join()
    assert seen == [1]   # not from a thread other than the main one


def test_run_tasks_interrupted_while_a_worker_waits_for_a_task_returns():
    """An interrupt while one worker has finished and waits for a task (it holds the task queue's lock)
    and the other still works: run_tasks raises KeyboardInterrupt at once. Killing the workers here used
    to hang for ever (the pool's terminate waited for the lock the killed worker held), which is how a
    SIGTERM to a planned run at the tail of a look-ahead batch went untaken."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import time
        from ergoplan.parallel import run_tasks

        class Late:  # the interrupt flag: set 1 s in, when the short task is long done
            t0 = time.monotonic()

            @property
            def requested(self):
                return time.monotonic() - self.t0 > 1.0

        try:
            run_tasks([lambda: time.sleep(0.1), lambda: time.sleep(60)], 2, interrupt=Late())
        except KeyboardInterrupt:
            print("interrupted")
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert (done.returncode, done.stdout.strip(), done.stderr) == (0, "interrupted", "")


def test_run_tasks_interrupt_noted_before_the_fork_is_one_keyboard_interrupt_without_tracebacks():
    """A SIGTERM noted between the parent's last look at the flag and the pool's fork: the workers
    inherit the set flag and their tasks raise KeyboardInterrupt at their first check. That used to
    escape the pool workers, each printing its traceback on stderr (a user saw them above the one-line
    'interrupted'; CI caught it once in ``compare``). Now the parent raises the one KeyboardInterrupt,
    both when it sees the flag before forking and when only the tasks see it (``Inherited``: False in
    the parent, True in the workers — before, their tasks were lost with them and the run hung)."""
    import textwrap

    code = textwrap.dedent("""
        import os
        from ergoplan.parallel import run_tasks

        class Flag:
            requested = True

        class Inherited:
            @property
            def requested(self):
                return os.getpid() != PARENT

        PARENT = os.getpid()

        def task(flag):
            if flag.requested:          # as Mission.check_interrupt does
                raise KeyboardInterrupt
            return os.getpid()

        for flag in (Flag(), Inherited()):
            try:
                run_tasks([lambda: task(flag), lambda: task(flag)], 2, interrupt=flag)
            except KeyboardInterrupt:
                print("interrupted")
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout.split(), done.stderr) == (0, ["interrupted", "interrupted"], "")


def test_rollout_off_follows_the_plan_and_a_stateful_motion_is_not_cloned(tiny_problem):
    from ergoplan.density import DensityLedger, Grid
    from ergoplan.motion.paper import PaperMotion
    from ergoplan.sim import simulate
    from ergoplan.sim.mission import Mission

    s = simulate(tiny_problem, schedule="planned", steps=300, agents=2, progress=False,
                 schedule_options={"rollout": False}).summary()
    assert s["plan_rollout"] is False and s["plan_rollout_runs"] == 0

    grid = Grid.from_problem(tiny_problem)

    class Stateful(PaperMotion):
        stateful = True

    sched = PlannedSchedule.from_problem(tiny_problem, grid, 2, 300)
    mission = Mission.begin(tiny_problem, grid, DensityLedger(grid, 2, 300), sched,
                            Stateful(grid, tiny_problem.agents.v_max), 2)
    sched.attach(mission)
    assert sched.stats()["plan_rollout"] is False
    with pytest.raises(TypeError, match="cannot be cloned"):
        mission.clone()


def test_a_clone_runs_the_same_numbers_as_the_run(tiny_problem):
    """Mission.clone() is independent of the original and replays it bit for bit."""
    from ergoplan.density import DensityLedger, Grid
    from ergoplan.motion.paper import PaperMotion
    from ergoplan.schedule.greedy import GreedySchedule
    from ergoplan.sim.mission import Mission

    grid = Grid.from_problem(tiny_problem)
    runs = []
    for _ in range(2):
        g = GreedySchedule.from_problem(tiny_problem, grid)
        runs.append((g, Mission.begin(tiny_problem, grid, DensityLedger(grid, 2, 300), g,
                                      PaperMotion(grid, tiny_problem.agents.v_max), 2)))
    (g1, a), (g2, b) = runs
    for _ in range(120):
        a.advance(g1.decide(a.k, a.ledger, a.tracker))
        b.advance(g2.decide(b.k, b.ledger, b.tracker))
    c = a.clone()
    c_sched = GreedySchedule.from_problem(tiny_problem, grid, tour=g1.tour, visit_start=g1.visit_start,
                                          theorem_met=g1.theorem_met, deficit_met=g1.deficit_met)
    Vs_a, Vs_c = [], []
    for _ in range(150):
        Vs_c.append(c.advance(c_sched.decide(c.k, c.ledger, c.tracker)))
    for _ in range(150):
        Vs_a.append(a.advance(g1.decide(a.k, a.ledger, a.tracker)))
        b.advance(g2.decide(b.k, b.ledger, b.tracker))
    assert Vs_a == Vs_c and a.V_sum == c.V_sum == b.V_sum
    assert [v.depart for v in a.tracker.visits] == [v.depart for v in c.tracker.visits]
    assert np.array_equal(a.ledger.deposits, c.ledger.deposits)


def test_run_tasks_with_a_worker_killed_is_an_error_not_a_wait_for_ever():
    """A worker killed mid-task (the OOM killer's SIGKILL) loses its task; a pool that replaces the
    worker would wait for that task for ever (multiprocessing's did; its replacement, forked by the
    pool's worker-handler thread, also hung its terminate). run_tasks names the death instead, within
    its poll, and leaves no worker behind."""
    import textwrap

    code = textwrap.dedent("""
        import multiprocessing as mp, os, signal, time
        from ergoplan.parallel import run_tasks

        def die():
            os.kill(os.getpid(), signal.SIGKILL)

        for _ in range(3):
            t0 = time.monotonic()
            try:
                run_tasks([die, lambda: time.sleep(60)], 2)
            except RuntimeError as exc:
                print(exc)
            print(time.monotonic() - t0 < 10, mp.active_children())
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout.splitlines() == 3 * ["a worker process of the look-ahead died of SIGKILL before its "
                                            "simulation ended (out of memory?)", "True []"]


def test_look_ahead_pruning_keeps_every_choice_and_the_bound_holds_on_a_trace(monkeypatch):
    """A candidate simulation stops once its Σ V_k so far plus ``least_to_come`` exceeds the incumbent's known
    value: the run is the same to the last bit with and without the stop, and the bound is below the true
    tail Σ_{j>k} V_j at every step of a real trace (the oracle: the trace itself)."""
    from conftest import TINY_TOML

    import ergoplan.schedule.rollout as rollout
    from ergoplan.problem import parse_problem
    from ergoplan.sim import simulate

    problem = parse_problem(TINY_TOML, "tiny.toml")
    kw = dict(schedule="planned", steps=400, agents=2, progress=False,
              schedule_options={"rollout_workers": 1, "rollout_offsets": (0, 20, 60, 150)})
    pruned = simulate(problem, **kw)
    original = rollout.run_to_horizon
    monkeypatch.setattr(rollout, "run_to_horizon",
                        lambda mission, first, rest, horizon, stop_above=None: original(mission, first, rest, horizon))
    full = simulate(problem, **kw)
    a, b = pruned.summary(), full.summary()
    for key in ("V_integral", "V_final", "plan_rollout_predicted", "plan_rollout_choices", "plan_rollout_runs"):
        assert a[key] == b[key], key
    assert a["plan_rollout_steps"] < b["plan_rollout_steps"]          # some candidates were stopped early
    V, N = full.V, 2
    for k in range(0, len(V) - 1, 7):
        tail = float(V[k + 1:].sum())
        assert rollout.least_to_come(float(V[k]), N * (k + 1.0), N, len(V) - 1 - k) <= tail
    # and it is not empty: early on (V_k large) it bounds a real part of the tail
    assert rollout.least_to_come(float(V[10]), N * 11.0, N, len(V) - 11) > 0.0


def test_the_options_ensemble_example_pairs_look_ahead_options_on_the_same_start_sets(capsys, monkeypatch):
    """examples/mpc_options_ensemble.py with schedule options (docs/results.md's look-ahead ensembles): each
    arm's printed mean Σ V is that of the ensemble's start sets run through ``simulate`` with that arm's
    options (the oracle: independent runs), the two arms differ, and a paper-law run gets no motion options."""
    import importlib.util
    import re

    from conftest import PROBLEMS, ROOT

    from ergoplan.compare import draw_ensemble, with_starts
    from ergoplan.problem import load_problem
    from ergoplan.sim import simulate

    spec = importlib.util.spec_from_file_location("options_ensemble", ROOT / "examples/mpc_options_ensemble.py")
    example = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "options_ensemble", example)   # its pool's workers find _run by name
    spec.loader.exec_module(example)
    example.main(["--steps", "300", "--sets", "2", "--methods", "planned-theorem1", "--workers", "1",
                  "--schedule-base", "rollout_workers=1", "--schedule-option", "rollout=False"])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    printed = [float(v.replace(",", "")) for v in re.search(r"mean ([\d,.]+) -> ([\d,.]+);", line).groups()]
    problem = load_problem(PROBLEMS / "paper_4holes.toml")
    sets = draw_ensemble(problem, 2)
    means = []
    for extra in ({}, {"rollout": False}):
        means.append(np.mean([simulate(with_starts(problem, s), schedule="planned", steps=300, agents=sets.shape[1],
                                       progress=False, schedule_options={"rollout_workers": 1, **extra}).V.sum()
                              for s in sets]))
    assert abs(means[0] - means[1]) > 0.5                      # the option reaches the second arm's runs
    assert printed == pytest.approx(means, abs=0.051)          # printed to 0.1
