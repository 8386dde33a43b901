"""The density ledger against oracles: unit-mass deposits, the independent recomputation of
ρ_k and V_k, Proposition 1's identity, region masses, and hypothesis properties."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ergoplan.density import DensityLedger, Grid


@pytest.fixture
def grid(tiny_problem):
    return Grid.from_problem(tiny_problem)


def test_rho_star_matches_the_mixture_and_has_unit_mass(tiny_problem, grid, oracle_for):
    oracle = oracle_for(tiny_problem)
    np.testing.assert_allclose(grid.rho_star, oracle.rho_star, rtol=1e-13, atol=1e-16)
    assert grid.rho_star.sum() * grid.cell_area == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("point", [(30.2, 17.7), (0.0, 0.0), (59.99, 39.5), (0.4, 20.0)])
def test_a_deposit_has_unit_mass_and_the_designed_shape(tiny_problem, grid, oracle_for, point):
    ledger = DensityLedger(grid, 1)
    ledger.deposit(np.array([point]))
    rho = ledger.rho()
    assert rho.sum() * grid.cell_area == pytest.approx(1.0, abs=1e-13)
    np.testing.assert_allclose(rho, oracle_for(tiny_problem).deposit(point), rtol=1e-12, atol=1e-15)


def test_V_equals_an_independent_recomputation_at_every_step(tiny_problem, grid, oracle_for, rng):
    N, K = 3, 150
    positions = np.empty((K + 1, N, 2))
    positions[0] = tiny_problem.starts(N)
    for k in range(K):  # a random walk that crosses both holes and the boundary
        positions[k + 1] = np.clip(positions[k] + rng.normal(0, 3, (N, 2)), [0, 0], [60, 40])
    ledger = DensityLedger(grid, N)
    V = np.array([ledger.deposit(p) for p in positions])
    np.testing.assert_allclose(V, oracle_for(tiny_problem).V_series(positions), rtol=0, atol=1e-12)
    assert np.all((V >= 0) & (V <= 2))
    assert ledger.recompute_V() == pytest.approx(V[-1], abs=1e-12)


def test_proposition_1_identity(grid, rng):
    """ρ_{k+h} − ρ_k = (1/(k+h+1))·((1/N)Σ_{i=k+1..k+h}Σ_j f_i^j − h·ρ_k)."""
    N, k, h = 2, 30, 17
    ledger = DensityLedger(grid, N)
    steps = rng.uniform([0, 0], [60, 40], (k + h + 1, N, 2))
    for p in steps[:k + 1]:
        ledger.deposit(p)
    rho_k = ledger.rho()
    fresh = DensityLedger(grid, 1)  # Σ f over the h later steps, from an independent ledger
    for p in steps[k + 1:].reshape(-1, 2):
        fresh.deposit(p[None])
    sum_f = fresh.rho() * fresh.M
    for p in steps[k + 1:]:
        ledger.deposit(p)
    predicted = (sum_f / N - h * rho_k) / (k + h + 1)
    np.testing.assert_allclose(ledger.rho() - rho_k, predicted, rtol=0, atol=1e-12)


def test_hole_and_omega2_masses_match_masks(tiny_problem, grid, oracle_for, rng):
    oracle = oracle_for(tiny_problem)
    ledger = DensityLedger(grid, 2)
    for _ in range(60):
        ledger.deposit(np.array([[15, 20], [45, 15]]) + rng.normal(0, 3, (2, 2)))
    rho = ledger.rho()
    for i, mask in enumerate(oracle.hole_masks):
        assert ledger.hole_masses()[i] == pytest.approx(rho[mask].sum() * oracle.dA, abs=1e-12)
        assert grid.hole_target[i] == pytest.approx(oracle.rho_star[mask].sum() * oracle.dA, abs=1e-12)
    union = np.logical_or.reduce(oracle.hole_masks)
    assert ledger.omega2_mass() == pytest.approx(rho[union].sum() * oracle.dA, abs=1e-12)
    np.testing.assert_allclose(ledger.hole_deficits(), grid.hole_target - ledger.hole_masses())
    # the region bound is a lower bound on V
    assert ledger.region_bound() <= ledger.V + 1e-12


def test_point_values_and_gradient(grid, rng):
    ledger = DensityLedger(grid, 1)
    for _ in range(40):
        ledger.deposit(rng.uniform([10, 10], [50, 30], (1, 2)))
    xs, ys = grid.centres()
    phi = ledger.phi()
    # at a cell centre the bilinear value is the cell's value
    assert ledger.phi_at([[xs[7], ys[9]]])[0] == pytest.approx(phi[7, 9], abs=1e-15)
    assert ledger.rho_star_at([[xs[7], ys[9]]])[0] == pytest.approx(grid.rho_star[7, 9], abs=1e-15)
    # midway between two centres it is their mean
    mid = ledger.rho_at([[xs[7], (ys[9] + ys[10]) / 2]])[0]
    assert mid == pytest.approx((ledger.rho()[7, 9] + ledger.rho()[7, 10]) / 2, abs=1e-15)
    # at a centre the gradient is the central difference of φ
    g = ledger.grad_phi_at([[xs[7], ys[9]]])[0]
    assert g[0] == pytest.approx((phi[8, 9] - phi[6, 9]) / 2, abs=1e-15)
    assert g[1] == pytest.approx((phi[7, 10] - phi[7, 8]) / 2, abs=1e-15)


def test_gradient_of_a_smooth_field_approaches_the_analytic_one():
    """A single deposit on a fine grid: ∇φ ≈ ∇f/M − ∇ρ*, with f the Gaussian of Σ^R."""
    from ergoplan.problem import parse_problem
    p = parse_problem("""
[domain]
lower = [0.0, 0.0]
upper = [40.0, 40.0]
resolution = 0.1
[[components]]
weight = 1.0
mean = [10.0, 10.0]
cov = [[4.0, 0.0], [0.0, 4.0]]
[agents]
start = [[20.0, 20.0]]
v_max = 1.0
mass_cov = [[2.0, 0.0], [0.0, 2.0]]
""", "fine.toml")
    grid = Grid.from_problem(p)
    ledger = DensityLedger(grid, 1)
    ledger.deposit(np.array([[20.05, 20.05]]))
    x = np.array([21.0, 19.5])
    d = x - 20.05
    f = np.exp(-0.5 * d @ d / 2.0) / (2 * np.pi * 2.0)
    analytic = -d / 2.0 * f  # ρ* is ~e^-25 here
    # central differences and the bilinear blend at h = 0.1 cost ~0.5 % (O(h²) terms)
    np.testing.assert_allclose(ledger.grad_phi_at([x])[0], analytic, rtol=1e-2)


def test_copy_is_independent(grid):
    ledger = DensityLedger(grid, 1)
    ledger.deposit(np.array([[15.0, 20.0]]))
    twin = ledger.copy()
    twin.deposit(np.array([[45.0, 15.0]]))
    assert ledger.k == 0 and twin.k == 1
    assert ledger.recompute_V() == pytest.approx(ledger.V, abs=1e-13)
    assert twin.recompute_V() == pytest.approx(twin.V, abs=1e-13)


def test_shared_deposits_keep_their_values_and_a_forked_process_reads_later_deposits(grid):
    # the oracle: an unshared ledger given the same deposits; the child reads S after the parent deposits
    import multiprocessing as mp

    ledger, plain = DensityLedger(grid, 1), DensityLedger(grid, 1)
    for led in (ledger, plain):
        led.deposit(np.array([[15.0, 20.0]]))
    ledger.share_deposits()
    assert np.array_equal(ledger.deposits, plain.deposits)
    twin = ledger.copy()                              # a copy's S is private
    ctx = mp.get_context("fork")
    mine, theirs = ctx.Pipe()

    def child(conn):
        conn.recv()                                   # the parent has deposited again
        conn.send(float(ledger.kernel_view().S.sum()))

    proc = ctx.Process(target=child, args=(theirs,))
    proc.start()
    for led in (ledger, plain):
        led.deposit(np.array([[45.0, 15.0]]))
    mine.send("go")
    seen = mine.recv()
    proc.join(timeout=30)
    assert seen == float(plain.kernel_view().S.sum()) == pytest.approx(2.0 / grid.cell_area, rel=1e-12)
    assert np.array_equal(ledger.deposits, plain.deposits) and ledger.V == plain.V
    assert twin.k == 0 and twin.deposits.sum() == pytest.approx(1.0 / grid.cell_area, rel=1e-12)


def test_a_non_finite_position_is_refused_and_leaves_the_ledger_intact(grid):
    ledger = DensityLedger(grid, 1)
    ledger.deposit(np.array([[15.0, 20.0]]))
    V = ledger.V
    with pytest.raises(FloatingPointError, match="non-finite"):
        ledger.deposit(np.array([[np.nan, 3.0]]))
    assert ledger.k == 0 and ledger.M == 1 and ledger.V == V


def test_past_the_announced_horizon_the_ledger_stays_exact(grid, rng):
    bounded, free = DensityLedger(grid, 2, max_steps=20), DensityLedger(grid, 2)
    for _ in range(80):
        p = rng.uniform([0, 0], [60, 40], (2, 2))
        assert bounded.deposit(p) == pytest.approx(free.deposit(p), abs=1e-12)
    assert bounded.recompute_V() == pytest.approx(bounded.V, abs=1e-12)


points = st.tuples(st.floats(0, 60, allow_nan=False), st.floats(0, 40, allow_nan=False))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(points, min_size=2, max_size=2), min_size=1, max_size=25))
def test_mass_is_conserved_and_V_in_range(tiny_grid_cache, steps):
    ledger = DensityLedger(tiny_grid_cache, 2)
    for p in steps:
        V = ledger.deposit(np.array(p))
        assert 0.0 <= V <= 2.0
    assert ledger.rho().sum() * tiny_grid_cache.cell_area == pytest.approx(1.0, abs=1e-12)
    assert ledger.recompute_V() == pytest.approx(ledger.V, abs=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.lists(points, min_size=2, max_size=30), st.randoms(use_true_random=False))
def test_deposit_order_is_irrelevant(tiny_grid_cache, pts, random):
    a, b = DensityLedger(tiny_grid_cache, 1), DensityLedger(tiny_grid_cache, 1)
    shuffled = list(pts)
    random.shuffle(shuffled)
    for p, q in zip(pts, shuffled):
        a.deposit(np.array([p]))
        b.deposit(np.array([q]))
    np.testing.assert_allclose(a.rho(), b.rho(), rtol=0, atol=1e-13)
    assert a.V == pytest.approx(b.V, abs=1e-12)
    assert np.allclose(a.hole_masses(), b.hole_masses(), atol=1e-13)


@pytest.fixture(scope="module")
def tiny_grid_cache():
    from conftest import TINY_TOML
    from ergoplan.problem import parse_problem
    return Grid.from_problem(parse_problem(TINY_TOML, "tiny.toml"))


def test_benchmark_runs_and_its_baselines_agree_with_the_ledger():
    """`python -m ergoplan.bench` end to end on a short horizon: the numpy baselines are drop-in
    ledgers, so a missing method shows here and not only when someone benchmarks."""
    import subprocess
    import sys

    from conftest import ROOT
    r = subprocess.run([sys.executable, "-m", "ergoplan.bench", "--steps", "300", "--baseline-steps", "60",
                        "--repeat", "1"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "steps/s" in r.stdout


def test_shape_and_mass_split_v_into_region_masses_and_the_rest(tiny_grid_cache):
    """examples/shape_and_mass.py (the README's split-team diagnosis): the mass part is Σ_r |∫_r ρ_k − ∫_r ρ*|
    summed cell by cell over the disjoint regions, the shape part the rest of V_k, ≥ 0 in each region."""
    import sys

    from conftest import ROOT
    sys.path.insert(0, str(ROOT / "examples"))
    from shape_and_mass import shape_and_mass

    grid = tiny_grid_cache
    rng = np.random.default_rng(3)
    positions = rng.uniform(grid.lower, grid.upper, size=(41, 2, 2))
    rows = shape_and_mass(grid, positions, [5, 40])
    assert [r["k"] for r in rows] == [5, 40]
    labels = grid.region_labels()
    for row in rows:
        S = np.zeros(grid.n_cells)
        for pos in positions[: row["k"] + 1]:   # eq. 4 again, through a ledger of its own per step
            one = DensityLedger(grid, 2)
            one.deposit(pos)
            S += one.deposits.ravel()
        rho = S / (2 * (row["k"] + 1))
        phi = (rho - grid.rho_star.ravel()) * grid.cell_area
        mass = sum(abs(phi[labels == r].sum()) for r in range(grid.n_holes + 1))
        V = np.abs(phi).sum()
        assert row["V"] == pytest.approx(V, abs=1e-10)
        assert row["mass"] == pytest.approx(mass, abs=1e-10)
        assert row["shape"] == pytest.approx(V - mass, abs=1e-10)
        assert np.all(row["shape_by_region"] >= -1e-12) and row["shape"] > 0.0
