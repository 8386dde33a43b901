"""The team MPC (ergoplan.motion.mpc): its cost maps against brute-force sums over the grid, its objective
against the exact change of V, and the run-level promises of issue 4 (speed limit on every step, faster
V decrease than the combined law, counted fallbacks, one build per run)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.mpc import MPCMotion
from ergoplan.motion.mpc import nlp as team_nlp
from ergoplan.motion.mpc.cost import LocalModels, classify, cost_window, deposit_peak
from ergoplan.problem import parse_problem
from ergoplan.sim import simulate
from conftest import ONE_HOLE_TOML, TINY_TOML  # noqa: E402

ONE_HOLE = ONE_HOLE_TOML


def _with_mpc(problem, **fields):
    return dataclasses.replace(problem, mpc=dataclasses.replace(problem.mpc, **fields))


def _mixed_ledger(grid, rng, centre, n_steps=30, spread=3.0, n_agents=2):
    """A ledger with surplus near ``centre`` and deep and shallow deficits around it."""
    ledger = DensityLedger(grid, n_agents)
    for _ in range(n_steps):
        ledger.deposit(np.asarray(centre) + rng.normal(0.0, spread, (n_agents, 2)))
    return ledger


def _brute_maps(grid, ledger, mass_cov, p, count=None):
    """c̃ and W at point p from their definitions, summed over every cell of the grid (count M + N)."""
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    count = ledger.M + ledger.n_agents if count is None else count
    e = np.asarray(ledger.deposits) - count * grid.rho_star
    deep = -e >= 0.25 * deposit_peak(grid)
    w = np.where(deep, 0.5 / np.where(deep, -e, 1.0), 0.0)

    def gauss(cov):
        inv = np.linalg.inv(cov)
        dx, dy = X - p[0], Y - p[1]
        q = inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
        return np.exp(-0.5 * q) / (2 * math.pi * math.sqrt(np.linalg.det(cov)))

    c = (np.abs(e + gauss(mass_cov)) - np.abs(e)).sum() * grid.cell_area
    W = (w * gauss(0.5 * mass_cov)).sum() * grid.cell_area
    return np.array([c, W])


# ---------------------------------------------------------------------------------------------
# the cost maps
# ---------------------------------------------------------------------------------------------
def test_classify_follows_the_two_majorisers():
    f_max = 0.4
    S = np.array([0.0, 1.0, 1.0, 1.0])
    rho_star = np.array([0.0, 0.1, 1.0 / 10 + 0.09 / 10, 0.5])  # M = 10: e = 0, 0, −0.09, −4
    s, w = classify(S, rho_star, 10.0, f_max)
    np.testing.assert_array_equal(s, [1.0, 1.0, 1.0, -1.0])  # |e| = 0.09 < f_max/4 = 0.1: shallow → +1
    np.testing.assert_allclose(w, [0.0, 0.0, 0.0, 0.5 / 4.0])


def test_local_models_match_brute_force_sums_and_finite_differences(tiny_problem, rng):
    grid = Grid.from_problem(tiny_problem)
    cov = np.array(tiny_problem.agents.mass_cov)
    ledger = _mixed_ledger(grid, rng, grid.means[0])
    models = LocalModels(grid, cov)
    points = grid.means[0] + rng.uniform(-6.0, 6.0, (6, 2))
    got = models(ledger, points)
    h = 1e-3
    for p, row in zip(points, got):
        v = _brute_maps(grid, ledger, cov, p)
        gx = (_brute_maps(grid, ledger, cov, p + [h, 0]) - _brute_maps(grid, ledger, cov, p - [h, 0])) / (2 * h)
        gy = (_brute_maps(grid, ledger, cov, p + [0, h]) - _brute_maps(grid, ledger, cov, p - [0, h])) / (2 * h)
        hxx = (_brute_maps(grid, ledger, cov, p + [h, 0]) - 2 * v + _brute_maps(grid, ledger, cov, p - [h, 0])) / h**2
        hxy = (_brute_maps(grid, ledger, cov, p + [h, h]) - _brute_maps(grid, ledger, cov, p + [h, -h])
               - _brute_maps(grid, ledger, cov, p + [-h, h]) + _brute_maps(grid, ledger, cov, p - [h, h])) / (4 * h * h)
        scale = np.array([1.0, max(1.0, v[1])])
        # the kernel sums stop at the deposit window (±4σ): a truncation of ~1e-4 of the mass
        np.testing.assert_allclose(row[[0, 6]], v, atol=2e-3 * scale.max())
        np.testing.assert_allclose(row[[1, 7]], gx, atol=2e-3 * scale.max())
        np.testing.assert_allclose(row[[2, 8]], gy, atol=2e-3 * scale.max())
        np.testing.assert_allclose(row[[3, 9]], hxx, atol=5e-3 * scale.max())
        np.testing.assert_allclose(row[[4, 10]], hxy, atol=5e-3 * scale.max())
    assert got[:, 0].min() >= -1.0 - 1e-9 and got[:, 0].max() <= 1.0 + 1e-9


def _deep_and_mixed_ledger(grid, rng):
    """Mass piled far from hole 1 (a deep deficit there) and a filled patch in hole 2."""
    ledger = DensityLedger(grid, 1)
    for _ in range(60):
        ledger.deposit(np.array([[30.0, 35.0]]))
    for _ in range(40):
        ledger.deposit(grid.means[1][None] + rng.normal(0, 1.0, (1, 2)))
    return ledger


def test_local_models_average_over_lookahead_counts(tiny_problem, rng):
    grid = Grid.from_problem(tiny_problem)
    cov = np.array(tiny_problem.agents.mass_cov)
    ledger = _mixed_ledger(grid, rng, grid.means[0], n_steps=80)
    models = LocalModels(grid, cov)
    counts = np.array([ledger.M + 2, ledger.M + 60, ledger.M + 120])
    weights = np.array([0.2, 0.5, 0.3])
    points = grid.means[0] + rng.uniform(-5.0, 5.0, (4, 2))
    got = models(ledger, points, np.tile(counts, (4, 1)), weights)
    for p, row in zip(points, got):
        want = sum(w * _brute_maps(grid, ledger, cov, p, m)[0] for w, m in zip(weights, counts))
        assert row[0] == pytest.approx(want, abs=2e-3)
        assert row[6] == pytest.approx(_brute_maps(grid, ledger, cov, p, counts[0])[1], rel=2e-3, abs=2e-3)
    # the tabulated-kernel path gives the same values at cell centres
    flat = np.array([int(np.floor(q[0])) * grid.shape[1] + int(np.floor(q[1])) for q in points])
    centres = np.stack([flat // grid.shape[1], flat % grid.shape[1]], axis=1) + 0.5
    at = models.at_cells(ledger, flat, counts, weights)
    direct = models(ledger, centres, np.tile(counts, (4, 1)), weights)
    np.testing.assert_allclose(at, direct[:, [0, 6]], rtol=1e-9, atol=1e-12)


def test_repeated_points_and_cells_give_each_rows_own_sums(tiny_problem, rng):
    """A point repeated at other counts (a guess holding its position) and a batch of cells: every row is
    exactly what the point or cell alone gives, and the cells with on-grid windows match the pointwise
    sums at their centres to rounding."""
    grid = Grid.from_problem(tiny_problem)
    models = LocalModels(grid, np.array(tiny_problem.agents.mass_cov))
    ledger = _mixed_ledger(grid, rng, grid.means[0], n_steps=80)
    weights = np.array([0.25, 0.5, 0.25])
    p = grid.means[0] + rng.uniform(-3.0, 3.0, 2)
    q = grid.means[0] + rng.uniform(-3.0, 3.0, 2)
    points = np.array([p, q, p, p, q])
    counts = ledger.M + np.array([[2.0, 40.0, 80.0], [4.0, 40.0, 80.0], [6.0, 50.0, 90.0],
                                  [8.0, 60.0, 100.0], [10.0, 70.0, 110.0]])
    got = models(ledger, points, counts, weights)
    for r in range(len(points)):
        np.testing.assert_array_equal(got[r], models(ledger, points[r:r + 1], counts[r:r + 1], weights)[0])
    cells = (np.floor((grid.means[0] - grid.lower) / grid.resolution).astype(int)
             + rng.integers(-4, 5, (11, 2)))
    flat = cells[:, 0] * grid.shape[1] + cells[:, 1]
    batch = models.at_cells(ledger, flat, counts[0], weights)
    for r in range(len(flat)):
        np.testing.assert_array_equal(batch[r], models.at_cells(ledger, flat[r:r + 1], counts[0], weights)[0])
    centres = grid.lower + (cells + 0.5) * grid.resolution
    direct = models(ledger, centres, np.tile(counts[0], (len(flat), 1)), weights)
    np.testing.assert_allclose(batch, direct[:, [0, 6]], rtol=1e-9, atol=1e-12)


def test_disc_values_are_the_cells_within_reach_each_valued_alone(tiny_problem, rng):
    # oracle: the cells at the offsets, kept by a direct distance test, in offset order, and each cell's
    # values from at_cells alone — discs that overlap each other and the grid's edge
    grid = Grid.from_problem(tiny_problem)
    models = LocalModels(grid, np.array(tiny_problem.agents.mass_cov))
    ledger = _mixed_ledger(grid, rng, grid.means[0], n_steps=80)
    weights = np.array([0.25, 0.5, 0.25])
    counts = ledger.M + np.array([2.0, 40.0, 80.0])
    off = np.arange(-4, 5, 2)
    disc = np.stack(np.meshgrid(off, off, indexing="ij"), axis=-1).reshape(-1, 2)
    centres = np.array([grid.means[0] + [0.3, -0.2], grid.means[0] + [1.7, 0.9], grid.lower + [0.6, 1.2]])
    count, pts, vals = models.on_discs(ledger, centres, disc, 3.5, counts, weights)
    for r, x in enumerate(centres):
        cell = np.floor((x - grid.lower) / grid.resolution).astype(int) + disc
        on = np.all((cell >= 0) & (cell < np.array(grid.shape)), axis=1)
        centre = grid.lower + (cell + 0.5) * grid.resolution
        keep = on & (np.hypot(*(centre - x).T) <= 3.5)
        assert count[r] == keep.sum() > 0
        np.testing.assert_array_equal(pts[r, :count[r]], centre[keep])
        flat = cell[keep, 0] * grid.shape[1] + cell[keep, 1]
        for m, c in enumerate(flat):
            np.testing.assert_array_equal(vals[r, m], models.at_cells(ledger, np.array([c]), counts, weights)[0])
    assert count[2] < count[0]                       # the corner's disc is cut by the grid's edge


def test_cost_window_is_the_first_order_map(tiny_problem, rng):
    """The convolution map: sign(φ) ∗ N(0, Σ^R) with shallow deficits as +1, summed over the grid by hand;
    its W equals the pointwise models' W."""
    grid = Grid.from_problem(tiny_problem)
    cov = np.array(tiny_problem.agents.mass_cov)
    models = LocalModels(grid, cov)
    ledger = _deep_and_mixed_ledger(grid, rng)
    win = cost_window(ledger, 1, (16, 16), models)
    s, _ = classify(np.asarray(ledger.deposits), grid.rho_star, ledger.M + ledger.n_agents, models.f_max)
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    inv = np.linalg.inv(cov)
    ii, jj = np.nonzero(win.inside)
    pick = rng.choice(len(ii), 25, replace=False)
    centres = win.origin + np.stack([ii[pick], jj[pick]], axis=1) * grid.resolution
    for (i, j), p in zip(zip(ii[pick], jj[pick]), centres):
        dx, dy = X - p[0], Y - p[1]
        k = np.exp(-0.5 * (inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy))
        assert win.c[i, j] == pytest.approx((s * k).sum() / (2 * math.pi * math.sqrt(np.linalg.det(cov))), abs=1e-3)
    np.testing.assert_allclose(win.W[ii[pick], jj[pick]], models(ledger, centres)[:, 6], rtol=1e-9, atol=1e-9)
    assert win.c.min() < 0.0 < win.c.max()


def test_one_deposit_cost_is_the_exact_change_of_V(tiny_problem, rng, oracle_for):
    """c̃(x) + const = M'·V_{k+1} for one agent depositing at x (M' = M + 1), read off real ledger copies."""
    grid = Grid.from_problem(tiny_problem)
    oracle = oracle_for(tiny_problem)
    models = LocalModels(grid, np.array(tiny_problem.agents.mass_cov))
    ledger = _deep_and_mixed_ledger(grid, rng)
    M1 = ledger.M + 1
    points = np.concatenate([grid.means[0] + rng.uniform(-5, 5, (4, 2)), grid.means[1] + rng.uniform(-4, 4, (4, 2)),
                             [[55.0, 5.0]]])
    c = models(ledger, points)[:, 0]                         # default count: M + N
    offsets = []
    e = np.asarray(ledger.deposits) - M1 * grid.rho_star
    for p, cp in zip(points, c):
        after = ledger.copy()
        offsets.append(M1 * after.deposit(p[None]) - cp)
        exact = (np.abs(e + oracle.deposit(p)) - np.abs(e)).sum() * grid.cell_area
        assert cp == pytest.approx(exact, abs=2e-3)
    assert np.ptp(offsets) < 5e-3                            # the same constant for every x
    assert c.min() < -0.9 and c.max() > 0.9                  # deep deficit and pure surplus both seen


def test_overlaps_bring_a_piles_cost_toward_the_exact_change(tiny_problem, rng, oracle_for):
    """Steps (2)–(3): n deposits on one deep-deficit spot cost J = n·c̃ + n(n−1)·N(0; 2Σ^R)·W: at least the
    linear n·c̃ and the exact change, near the latter while the spot is deep, and of the overfill's size
    once the spot overfills."""
    grid = Grid.from_problem(tiny_problem)
    cov = np.array(tiny_problem.agents.mass_cov)
    oracle = oracle_for(tiny_problem)
    models = LocalModels(grid, cov)
    n2_0 = 1.0 / (2 * math.pi * math.sqrt(np.linalg.det(2 * cov)))
    ledger = _deep_and_mixed_ledger(grid, rng)
    e = np.asarray(ledger.deposits) - (ledger.M + 1) * grid.rho_star
    for p in grid.means[0] + np.array([[0.0, 0.0], [2.0, 1.0], [-1.5, 2.0]]):
        m = models(ledger, p[None])[0]
        assert m[0] == pytest.approx(-1.0, abs=1e-3) and m[6] > 0.0   # deep deficit
        for n in (2, 5, 10, 20, 40):
            exact = (np.abs(e + n * oracle.deposit(p)) - np.abs(e)).sum() * grid.cell_area
            lin, J = n * m[0], n * m[0] + n * (n - 1) * n2_0 * m[6]
            assert lin <= J and exact <= J + 1e-3                # never cheaper than the truth here
            if n == 2:
                assert J - exact < 0.1 * n                       # second order: small while the spot is deep
            if n >= 20:
                over = exact - lin
                assert over > 1.0                                # the spot overfills ...
                assert 0.5 * over <= J - lin <= 3.0 * over       # ... and the overlaps price it


def test_objective_counts_the_horizons_own_deposits(tiny_problem):
    """The NLP's objective at a plan rises when the plan piles its deposits on one deep-deficit spot."""
    problem = _with_mpc(tiny_problem, horizon=3)
    grid = Grid.from_problem(problem)
    mover = MPCMotion(problem, grid, 2)
    nlp = mover._solver()
    ledger = DensityLedger(grid, 2)
    for _ in range(200):                                # mass far away: hole 1 is one deep deficit
        ledger.deposit(np.array([[30.0, 35.0], [5.0, 5.0]]))
    x0 = np.array([grid.means[0], grid.means[0] + [0.5, 0.0]])
    spread = x0[None] + np.array([[[-2.0, 0.0], [2.0, 0.0]], [[-2.0, 2.0], [2.0, 2.0]], [[-2.0, -2.0], [2.0, -2.0]]])
    piled = np.repeat(x0[None], 3, axis=0)
    J = {}
    for name, x in (("spread", spread), ("piled", piled)):
        u = x - np.concatenate([x0[None], x[:-1]])
        p = nlp.parameters(x0, mover.models(ledger, x, *mover._counts(ledger, 1)), x, grid.means[0], mover._enclosing[0])
        J[name] = float(nlp.objective(nlp.encode(u, x), p))
    assert J["spread"] < -5.0                           # six deposits into deep deficit, ≈ −1 each
    assert J["piled"] > J["spread"] + 0.05


def _solve_state(tiny_problem):
    """(problem with H = 3, grid, ledger, x0): two agents by hole 1 after 40 steps of deposits beside it."""
    problem = _with_mpc(tiny_problem, horizon=3)
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, 2)
    for _ in range(40):
        ledger.deposit(grid.means[0] + np.array([[1.0, 0.5], [-1.0, -0.5]]))
    return problem, grid, ledger, grid.means[0] + np.array([[2.0, 1.0], [-2.0, 0.0]])


def test_a_forked_nlp_solves_as_a_build_of_its_own(tiny_problem):
    """Solves depend on the solver memory's earlier solves; a fork of a used NLP (its own memories) gives,
    solve for solve, what a fresh build gives, and its first solve what CasADi's own call gives."""
    problem, grid, ledger, x0 = _solve_state(tiny_problem)
    in_hole = np.array([True, True])

    def chain(mover, nlp, n=3):
        (p, w, lx, lg), _ = mover._initial_guess(nlp, ledger, x0, grid.means[0], mover._enclosing[0], in_hole, 1)
        out = []
        for _ in range(n):
            w, lx, lg, ok, status = nlp.solve(p, w, lx, lg)
            out.append((w, lx, lg, status))
        return p, out

    used = MPCMotion(problem, grid, 2)
    chain(used, used._solver(), 4)                      # history in the first build's memory
    fork = used._solver().fork()
    fresh_mover = MPCMotion(problem, grid, 2)
    fresh = fresh_mover._solver()
    p, want = chain(fresh_mover, fresh)
    _, got = chain(MPCMotion(problem, grid, 2), fork)
    for (w1, lx1, lg1, s1), (w2, lx2, lg2, s2) in zip(got, want):
        assert s1 == s2
        for a, b in ((w1, w2), (lx1, lx2), (lg1, lg2)):
            np.testing.assert_array_equal(a, b)
    first = MPCMotion(problem, grid, 2)
    nlp = first._solver()
    (p, w, lx, lg), _ = first._initial_guess(nlp, ledger, x0, grid.means[0], first._enclosing[0], in_hole, 1)
    assert nlp.score(w, p) == float(nlp.objective(w, p))
    for _ in range(3):          # a fresh guess: max_iter = 3 iterations, as three chained one-iteration calls
        sol = nlp.sqp(x0=w, p=p, lbx=nlp.lbx, ubx=nlp.ubx, lbg=nlp.lbg, ubg=nlp.ubg, lam_x0=lx, lam_g0=lg)
        w, lx, lg = (np.array(sol[k]).ravel() for k in ("x", "lam_x", "lam_g"))
        if nlp.sqp.stats()["return_status"] != "Maximum_Iterations_Exceeded":
            break
    np.testing.assert_array_equal(want[0][0], w)
    np.testing.assert_array_equal(want[0][2], lg)


def _solve_setup(tiny_problem, **options):
    """A built NLP and its chosen initial guess (p, w, lam_x, lam_g) at ``_solve_state``."""
    problem, grid, ledger, x0 = _solve_state(tiny_problem)
    mover = MPCMotion(problem, grid, 2, **options)
    nlp = mover._solver()
    guess, _ = mover._initial_guess(nlp, ledger, x0, grid.means[0], mover._enclosing[0], np.array([True, True]), 1)
    return nlp, guess


def _iterations(nlp, monkeypatch):
    """Wrap the NLP's sqp memory so that every call's SQP iterations (CasADi's own count) are recorded."""
    counts = []
    real = nlp._sqp

    class Counted:
        def __call__(self, *args):
            out = real(*args)
            counts.append(int(real.stats()["iter_count"]))
            return out

        def stats(self):
            return real.stats()

    monkeypatch.setattr(nlp, "_sqp", Counted())
    return counts


def test_a_warm_start_gets_warm_iter_iterations_a_fresh_guess_max_iter(tiny_problem, monkeypatch):
    """The iteration schedule, counted by sqpmethod itself: one SQP iteration from the shifted previous
    solution (warm), three after a fresh guess (three calls of one, each from the last one's point and
    multipliers); with warm_iter = max_iter = 3 one call of three either way — the schedule before it."""
    nlp, (p, w, lx, lg) = _solve_setup(tiny_problem)
    counts = _iterations(nlp, monkeypatch)
    w1, lx1, lg1, ok, status = nlp.solve(p, w, lx, lg)
    assert ok and counts == [1, 1, 1] and status == "sqp:Maximum_Iterations_Exceeded"
    counts.clear()
    nlp.solve(p, w1, lx1, lg1, warm=True)
    assert counts == [1]

    nlp3, (p, w, lx, lg) = _solve_setup(tiny_problem, warm_iter=3, polish=True)
    counts = _iterations(nlp3, monkeypatch)
    nlp3.solve(p, w, lx, lg)
    nlp3.solve(p, w, lx, lg, warm=True)
    assert counts == [3, 3]


def test_one_warm_iteration_keeps_the_applied_step_feasible_along_a_run(tiny_problem):
    """With one SQP iteration after most steps' warm start, every applied step is still within v_max
    (the trace, recomputed), a quarter of the solves and more were warm (the schedule is exercised) and few fell
    back to the paper law."""
    problem = _with_mpc(tiny_problem, horizon=3)
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=150, agents=2, progress=False)
    steps = np.linalg.norm(np.diff(trace.positions, axis=0), axis=2)
    assert steps.max() <= problem.agents.v_max * (1 + 1e-12)
    assert trace.extra["mpc_guess_shifted"] > trace.extra["mpc_solves"] / 4
    assert trace.extra["mpc_fallbacks"] <= trace.extra["mpc_solves"] // 20


@pytest.mark.parametrize("every", [False, True])
def test_the_best_step_is_tried_with_the_seed_or_at_every_solve(tiny_problem, monkeypatch, every):
    """``best_every_step`` off: the best single step is built exactly at the solves that try the seed (no
    shifted plan, surplus ahead, or the seed's period), and a solve with the shifted plan alone takes it as
    its warm start; on: at every solve. Counted by wrapping the two builders, against the run's own
    solve and guess counts."""
    calls = {"best": 0, "seed": 0}
    for name, key in (("_best_step", "best"), ("_seed", "seed")):
        real = getattr(MPCMotion, name)

        def counted(self, *args, _real=real, _key=key):
            calls[_key] += 1
            return _real(self, *args)

        monkeypatch.setattr(MPCMotion, name, counted)
    problem = _with_mpc(tiny_problem, horizon=3)
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=150, agents=2, progress=False,
                     motion_options={"best_every_step": every})
    x = trace.extra
    guesses = x["mpc_guess_shifted"] + x["mpc_guess_best_step"] + x["mpc_guess_seed"]
    assert guesses == x["mpc_solves"] > 0
    assert calls["best"] == (x["mpc_solves"] if every else calls["seed"])
    assert 0 < calls["seed"] < x["mpc_solves"]          # both kinds of solve happened
    if not every:   # a solve without the seed has the shifted plan alone
        assert x["mpc_guess_shifted"] >= x["mpc_solves"] - calls["seed"]


def test_solve_every_other_step_flies_the_plan_open_loop_between(tiny_problem, monkeypatch):
    """``solve_every=2``: a step without a solve is the last accepted solve's next control from where the
    agents are (the plan's u, read off the solver's answer here), flown at most one step after each solve;
    the counts add up; no step exceeds v_max; the default (1) solves at every step, as ``solve_every=1``."""
    from ergoplan.motion.mpc.nlp import TeamNLP

    plans, flown = [], []
    real_solve, real_step = TeamNLP.solve, MPCMotion._step

    def solve(self, *args, **kwargs):
        out = real_solve(self, *args, **kwargs)
        plans.append(self.decode(out[0])[0].copy())
        return out

    def step(self, ledger, positions, in_hole, target):
        solves, walked = self.solves, self.open_loop_steps
        new = real_step(self, ledger, positions, in_hole, target)
        if self.open_loop_steps > walked:
            assert self.solves == solves and flown_after[-1] == "solve"   # one open-loop step a solve
            x0 = np.asarray(positions, float)
            # the plan's next control, scaled back onto v_max where the solver overshot it (the guard)
            u = np.clip(x0 + plans[-1][1], self.grid.lower, self.grid.upper) - x0
            norm = np.linalg.norm(u, axis=1, keepdims=True)
            u = np.where(norm > self.v_max, u * self.v_max / np.maximum(norm, 1e-300), u)
            np.testing.assert_allclose(new, x0 + u, rtol=0, atol=1e-9 * self.v_max)
            flown_after.append("open")
        elif self.solves > solves:
            flown_after.append("solve")
        else:
            flown_after.append("other")
        flown.append(self.open_loop_steps - walked)
        return new

    flown_after = ["start"]
    monkeypatch.setattr(TeamNLP, "solve", solve)
    monkeypatch.setattr(MPCMotion, "_step", step)
    problem = _with_mpc(tiny_problem, horizon=3)
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=150, agents=2, progress=False,
                     motion_options={"solve_every": 2})
    x = trace.extra
    assert x["mpc_open_loop_steps"] == sum(flown) == flown_after.count("open") > 40
    assert flown_after.count("solve") + x["mpc_open_loop_steps"] + flown_after.count("other") == 150
    assert x["mpc_solves"] == flown_after.count("solve")
    steps = np.linalg.norm(np.diff(trace.positions, axis=0), axis=2)
    assert steps.max() <= problem.agents.v_max * (1 + 1e-12)
    # MPCMotion's own default, where the loop sets nothing (greedy's split): a solve at every step
    default = simulate(problem, schedule="greedy", motion="mpc", split=True, steps=60, agents=2, progress=False)
    once = simulate(problem, schedule="greedy", motion="mpc", split=True, steps=60, agents=2, progress=False,
                    motion_options={"solve_every": 1})
    assert default.extra["mpc_open_loop_steps"] == 0 and np.array_equal(default.positions, once.positions)


@pytest.mark.parametrize("every", [0, 4])
def test_solve_every_outside_one_to_the_horizon_is_refused(tiny_problem, every):
    problem = _with_mpc(tiny_problem, horizon=3)
    with pytest.raises(ValueError, match="solve_every"):
        simulate(problem, schedule="greedy", motion="mpc", steps=5, agents=2, progress=False,
                 motion_options={"solve_every": every})


def test_the_whole_team_solves_every_other_step_where_that_was_measured(tiny_problem):
    """The loop's MPC settings (``sim.loop.PLANNED_WHOLE_TEAM_MPC`` and ``GREEDY_WHOLE_TEAM_MPC``, measured on
    paired start sets): on a mixture without zones or sorties, with the ergodic objective, the planned
    schedule's whole team solves every other step and tries the best step only with the seed, greedy's solves
    every other step with the SQP's full iterations from the warm start (not when the solver or its cap is
    given); an option given is kept. The splits, the POS objective, a horizon of 1 and a problem with a no-go
    zone keep the MPC's own defaults. A run's summary says which it flew, and the steps it flew open loop are
    there."""
    from ergoplan.sim.loop import GREEDY_WHOLE_TEAM_MPC, PLANNED_WHOLE_TEAM_MPC, make_schedule, motion_options_for

    assert PLANNED_WHOLE_TEAM_MPC == {"solve_every": 2, "best_every_step": False}
    assert GREEDY_WHOLE_TEAM_MPC == {"solve_every": 2, "warm_iter": 3}
    grid = Grid.from_problem(tiny_problem)

    def options(problem, name="planned", split=False, given=None):
        sched = make_schedule(name, problem, Grid.from_problem(problem), 2, 100, split=split)
        return motion_options_for("mpc", sched, problem, given)

    assert options(tiny_problem) == {"solve_every": 2, "best_every_step": False}
    assert options(tiny_problem, given={"solve_every": 1}) == {"solve_every": 1, "best_every_step": False}
    planned = make_schedule("planned", tiny_problem, grid, 2, 100)
    assert motion_options_for("paper", planned, tiny_problem) == {}
    assert options(tiny_problem, "greedy") == {"solve_every": 2, "warm_iter": 3}
    assert options(tiny_problem, "greedy", given={"warm_iter": 1}) == {"solve_every": 2, "warm_iter": 1}
    assert options(tiny_problem, "greedy", given={"max_iter": 5}) == {"solve_every": 2, "max_iter": 5}
    assert options(tiny_problem, "greedy", given={"solver": "ipopt"}) == {"solve_every": 2, "solver": "ipopt"}
    for name in ("planned", "greedy"):
        assert options(tiny_problem, name, split=True) == {}
        assert options(_with_mpc(tiny_problem, objective="pos"), name) == {}
        assert options(_with_mpc(tiny_problem, horizon=1), name) == {}
    walled = parse_problem(TINY_TOML.replace("[agents]", "[[nogo]]\npoints = [[28.0, 0.0], [32.0, 0.0], "
                                                          "[32.0, 12.0], [28.0, 12.0]]\n[agents]"), "walled.toml")
    assert walled.nogo and options(walled) == {} and options(walled, "greedy") == {}

    problem = _with_mpc(tiny_problem, horizon=3)
    fast = simulate(problem, schedule="planned", motion="mpc", steps=120, agents=2, progress=False).extra
    greedy = simulate(problem, schedule="greedy", motion="mpc", steps=120, agents=2, progress=False).extra
    own = simulate(problem, schedule="greedy", motion="mpc", split=True, steps=120, agents=2, progress=False).extra
    assert (fast["mpc_solve_every"], fast["mpc_best_every_step"], fast["mpc_warm_iter"]) == (2, False, 1)
    assert fast["mpc_open_loop_steps"] > 0
    assert (greedy["mpc_solve_every"], greedy["mpc_best_every_step"], greedy["mpc_warm_iter"]) == (2, True, 3)
    assert greedy["mpc_open_loop_steps"] > 0
    assert (own["mpc_solve_every"], own["mpc_best_every_step"], own["mpc_warm_iter"]) == (1, True, 1)
    assert own["mpc_open_loop_steps"] == 0


def test_lookahead_counts_follow_the_holes_measured_absence(tiny_problem, monkeypatch):
    """The look-ahead values deposits at M_t, M_t + NT/2, M_t + NT with T the hole's last absence, read
    here independently off the trace's target switches."""
    import ergoplan.sim.loop as sim
    movers = []
    real = sim.make_motion

    def capture(*args, **kwargs):
        movers.append(real(*args, **kwargs))
        return movers[-1]

    monkeypatch.setattr(sim, "make_motion", capture)
    problem = _with_mpc(tiny_problem, horizon=3)
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=200, agents=2, progress=False)
    mover = movers[0]
    switches = [i for i in range(1, len(trace.target)) if trace.target[i] != trace.target[i - 1]]
    left, absence = {}, {}
    for i in switches:
        left[int(trace.target[i - 1])] = i
        if int(trace.target[i]) in left:
            absence[int(trace.target[i])] = i - left[int(trace.target[i])]
    assert absence and mover._absence == absence
    ledger = DensityLedger(mover.grid, 2)
    ledger.deposit(problem.starts(2))
    hole = next(iter(absence))
    counts, weights = mover._counts(ledger, hole)
    T = absence[hole]
    M1 = ledger.M + 2
    np.testing.assert_allclose(counts[0], [M1, M1 + T, M1 + 2 * T])     # N = 2 agents
    np.testing.assert_allclose(counts[-1], counts[0] + 2 * 2)            # stage H = 3
    raw = np.array([0.5, 1.0, 0.5]) / counts[0]
    np.testing.assert_allclose(weights, raw / raw.sum())
    off = MPCMotion(problem, mover.grid, 2, lookahead=False)
    counts, weights = off._counts(ledger, hole)
    np.testing.assert_allclose(counts[:, 0], np.repeat(M1 + 2 * np.arange(3), 2))
    np.testing.assert_allclose(weights, [1.0])


# ---------------------------------------------------------------------------------------------
# the run-level promises
# ---------------------------------------------------------------------------------------------
def test_velocity_limit_holds_on_every_step_of_a_trace(tiny_problem):
    problem = _with_mpc(tiny_problem, horizon=4)
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=160, agents=3, progress=False)
    steps = np.linalg.norm(np.diff(trace.positions, axis=0), axis=2)
    v_max = problem.agents.v_max
    assert steps.max() <= v_max                       # exactly, no tolerance
    assert steps.max() > 0.9 * v_max                  # and it does move (transit at full speed)
    assert np.all(trace.positions >= 0.0) and np.all(trace.positions[..., 0] <= 60.0)
    assert np.all(trace.positions[..., 1] <= 40.0)
    s = trace.summary()
    assert s["max_step"] <= v_max
    for key in ("mpc_solve_ms_median", "mpc_solve_ms_p95", "mpc_fallbacks", "mpc_builds", "mpc_solves"):
        assert key in s
    # the paper's law flies at most 5 % of the steps the MPC drives (a solve, or its plan flown open loop)
    assert s["mpc_solves"] > 50 and s["mpc_fallbacks"] <= 0.05 * (s["mpc_solves"] + s["mpc_open_loop_steps"])
    assert len(trace.visits) >= 2                     # both holes visited: targets changed mid-run


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_single_agent_in_a_single_hole_lowers_V_faster_than_the_combined_law(solver):
    problem = parse_problem(ONE_HOLE, "one-hole.toml")
    K = 120
    paper = simulate(problem, schedule="greedy", motion="paper", law="combined", steps=K, agents=1, progress=False)
    ours = simulate(problem, schedule="greedy", motion="mpc", steps=K, agents=1, progress=False,
                    motion_options={"solver": solver})
    assert ours.extra["mpc_fallbacks"] <= 0.05 * ours.extra["mpc_solves"]
    assert ours.V[-1] < paper.V[-1]
    assert ours.V[1:].sum() < paper.V[1:].sum()
    # faster at every stage of the fill, not only at the end
    for k in (30, 60, 90):
        assert ours.V[k] < paper.V[k], k


def test_minimum_separation_holds_on_every_mpc_step(tiny_problem, monkeypatch):
    """With ``mpc.separation`` on, every step the MPC takes keeps the agents apart (to the 1e-3·v_max the
    solver answer may be off before it is clipped); only a fallback step — the paper's law — may not."""
    import ergoplan.sim.loop as sim
    movers = []
    real = sim.make_motion
    monkeypatch.setattr(sim, "make_motion", lambda *a, **k: movers.append(real(*a, **k)) or movers[-1])
    problem = _with_mpc(tiny_problem, horizon=4, separation=3.0)
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=150, agents=3, progress=False)
    P = trace.positions
    gaps = np.min([np.linalg.norm(P[:, i] - P[:, j], axis=1) for i in range(3) for j in range(i + 1, 3)], axis=0)
    fallback_moves = {k + 1 for k in movers[0].fallback_steps}
    mpc_moves = [k for k in range(1, len(P)) if k not in fallback_moves]
    assert len(fallback_moves) <= 0.05 * len(P)
    assert gaps[mpc_moves].min() >= 3.0 - 1e-3 * problem.agents.v_max
    free = simulate(_with_mpc(problem, separation=0.0), schedule="greedy", motion="mpc", steps=150, agents=3,
                    progress=False)
    Q = free.positions
    assert np.min([np.linalg.norm(Q[:, i] - Q[:, j], axis=1) for i in range(3) for j in range(i + 1, 3)]) < 3.0


def test_solver_failure_falls_back_to_the_paper_law_and_is_counted(tiny_problem):
    """An impossible separation (more than the domain's diagonal) makes every solve infeasible: each step
    is then the paper's combined step, so the run equals the paper law's run."""
    problem = _with_mpc(tiny_problem, horizon=3, separation=500.0)
    K = 25
    ours = simulate(problem, schedule="greedy", motion="mpc", steps=K, agents=2, progress=False)
    paper = simulate(problem, schedule="greedy", motion="paper", law="combined", steps=K, agents=2, progress=False)
    assert ours.extra["mpc_solves"] == K
    assert ours.extra["mpc_fallbacks"] == K
    np.testing.assert_allclose(ours.positions, paper.positions, atol=1e-12)
    np.testing.assert_allclose(ours.V, paper.V, atol=1e-12)


@pytest.fixture
def nlpsol_calls(monkeypatch) -> list:
    """The plugin of every CasADi nlpsol made from here on (``ca.nlpsol`` counted, then called)."""
    calls = []
    real = team_nlp.ca.nlpsol

    def counting(name, plugin, *args, **kwargs):
        calls.append(plugin)
        return real(name, plugin, *args, **kwargs)

    monkeypatch.setattr(team_nlp.ca, "nlpsol", counting)
    return calls


def test_the_solver_is_built_once_per_run(tiny_problem, nlpsol_calls):
    calls = nlpsol_calls
    problem = _with_mpc(tiny_problem, horizon=3)
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=120, agents=2, progress=False,
                     motion_options={"solver": "sqp"})
    assert len({v.hole for v in trace.visits}) == 2      # the target hole changed during the run
    assert trace.extra["mpc_builds"] == 1
    assert trace.extra["mpc_solves"] > 60
    # one NLP, its sqp solver once; ipopt, the backup, is made only at its first solve, if any
    assert calls.count("sqpmethod") == 1 and calls.count("ipopt") <= 1
    assert set(calls) <= {"ipopt", "sqpmethod"}


def test_the_backup_solver_is_made_at_its_first_solve_and_once(tiny_problem, nlpsol_calls):
    """ipopt (the sqp solver's backup, or the solver) is not made with the NLP but at its first solve, and
    once — also for the NLP's forks (a split's groups of one size), made before it: a run with
    ``solver = "ipopt"`` solves at every step and makes it one time."""
    calls = nlpsol_calls
    problem = _with_mpc(tiny_problem, horizon=3)
    grid = Grid.from_problem(problem)
    motion = MPCMotion(problem, grid, 2)
    nlp = team_nlp.TeamNLP(motion.cfg, 2, 1.0, grid.resolution, grid.lower, grid.upper, np.eye(2))
    assert calls == ["sqpmethod"]
    forked = nlp.fork()                               # a split group's copy, made before any ipopt solve
    assert nlp.ipopt is nlp.ipopt and calls == ["sqpmethod", "ipopt"]
    assert forked.ipopt is nlp.ipopt and calls == ["sqpmethod", "ipopt"]   # the forks share the one made
    calls.clear()
    trace = simulate(problem, schedule="greedy", motion="mpc", steps=40, agents=2, progress=False,
                     motion_options={"solver": "ipopt"})
    assert trace.extra["mpc_solves"] > 20 and trace.extra["mpc_builds"] == 1
    assert calls == ["ipopt"]


def test_options_are_validated(tiny_problem):
    grid = Grid.from_problem(tiny_problem)
    with pytest.raises(ValueError, match="solver"):
        MPCMotion(tiny_problem, grid, 2, solver="qpoases")
    with pytest.raises(ValueError, match="trust_radius"):
        MPCMotion(tiny_problem, grid, 2, trust_radius=0.0)
    for bad in (0, 4):
        with pytest.raises(ValueError, match="warm_iter"):
            MPCMotion(tiny_problem, grid, 2, warm_iter=bad)
    with pytest.raises(TypeError):
        MPCMotion(tiny_problem, grid, 2, horizon=3)      # problem settings come from [mpc], not options


# ---------------------------------------------------------------------------------------------
# the paper scenario (slow)
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_paper_scenario_greedy_mpc_beats_the_deficit_seeking_reference(paper_problem):
    trace = simulate(paper_problem, schedule="greedy", motion="mpc", steps=10000, agents=3, progress=False)
    s = trace.summary()
    assert s["max_step"] <= paper_problem.agents.v_max
    assert s["mpc_builds"] == 1
    assert s["V_integral"] < 3090.0                       # PLANNER_NOTES: greedy + deficit-seeking
    assert s["mpc_fallbacks"] <= 0.01 * s["mpc_solves"]


@pytest.mark.slow
def test_paper_scenario_planned_mpc_reaches_the_issue_numbers(paper_problem):
    pytest.importorskip("ergoplan.schedule.planned")
    trace = simulate(paper_problem, schedule="planned", motion="mpc", steps=10000, agents=3, progress=False)
    s = trace.summary()
    assert s["max_step"] <= paper_problem.agents.v_max
    assert s["V_integral"] <= 2500.0
    assert s["V_final"] <= 0.15


@pytest.mark.parametrize("split", [False, True])
def test_an_mpc_run_of_transit_steps_only_writes_its_solve_times_as_null(tmp_path, split):
    # two steps from fig2's starts reach no hole: no NLP is solved, and the median of no solve time was a
    # NaN that summary.json (strict JSON) refused — the run failed as an internal error
    import json
    from pathlib import Path

    from ergoplan.problem import load_problem
    from ergoplan.trace import write_run

    problem = load_problem(Path(__file__).resolve().parents[1] / "problems" / "fig2_3holes.toml")
    trace = simulate(problem, motion="mpc", steps=2, split=split, progress=False,
                     schedule="planned" if split else "greedy")
    assert trace.extra.get("mpc_solves", 0) == 0
    write_run(trace, tmp_path / "run")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary.get("mpc_solve_ms_median") is None and summary.get("mpc_solve_ms_p95") is None
