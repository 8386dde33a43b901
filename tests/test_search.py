"""The search metrics (DESIGN.md "Search metrics") against hand computations and an independent,
plain-numpy recomputation from the positions; Stone's bound against water-filling by hand and by
bisection on λ; the spectral metric against the SMC peer's own coefficients."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ergoplan import simulate
from ergoplan.density import DensityLedger, Grid
from ergoplan.density.search import StoneBound, steps_to, sweep_widths
from ergoplan.motion.smc import SMCMotion
from ergoplan.problem import problem_from_dict
from ergoplan.trace import summarize, trace_arrays


def doc(mass_cov=((1.5, 0.0), (0.0, 1.5)), **over):
    d = {
        "name": "tiny-search",
        "domain": {"lower": [0.0, 0.0], "upper": [40.0, 30.0], "resolution": 1.0},
        "components": [
            {"weight": 0.6, "mean": [12.0, 18.0], "cov": [[9.0, 2.0], [2.0, 6.0]]},
            {"weight": 0.4, "mean": [30.0, 10.0], "cov": [[6.0, 0.0], [0.0, 8.0]]},
        ],
        "agents": {"start": [[20.0, 25.0], [5.0, 5.0], [35.0, 25.0]], "v_max": 2.0,
                   "mass_cov": [list(r) for r in mass_cov]},
        "smc": {"modes": 6},
        "run": {"steps": 120},
    }
    d.update(over)
    return d


@pytest.fixture(scope="module")
def tiny():
    return problem_from_dict(doc(), "tiny")


# -- the oracle: z_c and POS from the positions, plain numpy ---------------------------------------
def deposit_oracle(grid: Grid, point) -> np.ndarray:
    """f at ``point`` on the whole grid, windowed (±window cells of the point's cell) and normalised to
    unit mass: the discretisation of DESIGN.md written out again."""
    nx, ny = grid.shape
    xs, ys = grid.centres()
    cx = min(max(int(math.floor((point[0] - grid.lower[0]) / grid.resolution)), 0), nx - 1)
    cy = min(max(int(math.floor((point[1] - grid.lower[1]) / grid.resolution)), 0), ny - 1)
    wx, wy = grid.window
    f = np.zeros((nx, ny))
    inv = grid.mass_inv_cov
    for i in range(max(cx - wx, 0), min(cx + wx, nx - 1) + 1):
        for j in range(max(cy - wy, 0), min(cy + wy, ny - 1) + 1):
            d = np.array([xs[i] - point[0], ys[j] - point[1]])
            f[i, j] = math.exp(-0.5 * d @ inv @ d)
    return f / (f.sum() * grid.cell_area)


def search_oracle(grid: Grid, positions: np.ndarray, widths, airborne=None):
    """(POS_k, Z_k) for k = 0..K: z += W_j |p_{k+1} − p_k| f_{k+1}^j, POS = Σ ρ* dA (1 − e^{−z})."""
    z = np.zeros(grid.shape)
    p = grid.rho_star * grid.cell_area
    POS, Z = [0.0], [0.0]
    total = 0.0
    for k in range(1, len(positions)):
        for j in range(positions.shape[1]):
            if airborne is not None and not airborne[k, j]:
                continue
            a = widths[j] * float(np.linalg.norm(positions[k, j] - positions[k - 1, j]))
            z += a * deposit_oracle(grid, positions[k, j])
            total += a
        POS.append(float((p * -np.expm1(-z)).sum()))
        Z.append(total)
    return np.array(POS), np.array(Z)


def bound_by_bisection(p, cell_area, Z) -> float:
    """max Σ p_c (1 − e^{−x_c}) s.t. Σ x_c dA = Z: x_c = max(0, ln(p_c/(λ dA))), λ by bisection on log λ."""
    p = np.asarray(p, dtype=float)
    p = p[p > 0]
    if Z <= 0:
        return 0.0

    def area(log_mu):
        return cell_area * np.maximum(0.0, np.log(p) - log_mu).sum()

    lo, hi = math.log(p.min()) - Z / cell_area - 1.0, math.log(p.max())   # area(lo) > Z ≥ area(hi) = 0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if area(mid) > Z:
            lo = mid
        else:
            hi = mid
    x = np.maximum(0.0, np.log(p) - 0.5 * (lo + hi))
    return float((p * -np.expm1(-x)).sum())


def tracked(grid, n, steps, widths):
    ledger = DensityLedger(grid, n, max_steps=steps)
    ledger.track_search(widths)
    return ledger


# -- by hand ------------------------------------------------------------------------------------------
def test_a_straight_track_across_one_cell_sweeps_its_length_times_the_width_there():
    # σ = 0.05 cell: f is the point's cell to ~e^{-200}; the agent crosses cell (10, 7) in 4 steps of 0.2
    problem = problem_from_dict(doc(mass_cov=((0.0025, 0.0), (0.0, 0.0025))), "hand")
    grid = Grid.from_problem(problem)
    W = float(sweep_widths(problem, 1)[0])
    assert W == pytest.approx(4 * 0.05)
    track = np.array([[[10.1 + 0.2 * i, 7.5]] for i in range(5)])     # x = 10.1 … 10.9, one cell
    ledger = tracked(grid, 1, 4, [W])
    for p in track:
        ledger.deposit(p)
    c = 10 * grid.shape[1] + 7
    z_cell = W * 0.8 / grid.cell_area                                  # four steps of 0.2, one cell
    p_cell = grid.rho_star.ravel()[c] * grid.cell_area
    POS = ledger.search.POS(5)
    assert POS[0] == 0.0
    assert POS[-1] == pytest.approx(p_cell * (1 - math.exp(-z_cell)), rel=1e-12)
    assert POS[2] == pytest.approx(p_cell * (1 - math.exp(-W * 0.4)), rel=1e-12)
    np.testing.assert_allclose(ledger.search.Z(5), W * 0.2 * np.arange(5), rtol=1e-14)
    effort = ledger.search.effort()
    assert effort[c] == pytest.approx(z_cell, rel=1e-12)
    assert np.delete(effort, c).max() < 1e-80                          # nothing swept elsewhere


def test_water_filling_on_two_cells_by_hand():
    p1, p2, dA = 0.6, 0.15, 2.0
    bound = StoneBound([p2, 0.0, p1], dA)                              # order and empty cells do not matter
    B = dA * math.log(p1 / p2)                                         # cell 2 joins at this swept area
    for Z in (0.3, 1.0, B):                                            # only the richer cell searched
        assert bound(Z) == pytest.approx(p1 * (1 - math.exp(-Z / dA)), rel=1e-13)
    for Z in (B + 0.1, 5.0, 40.0):                                     # x1 − x2 = ln(p1/p2), x1 + x2 = Z/dA
        mu = math.sqrt(p1 * p2) * math.exp(-Z / (2 * dA))
        assert bound(Z) == pytest.approx(p1 + p2 - 2 * mu, rel=1e-13)
    assert bound(0.0) == 0.0
    assert bound(1e4) == pytest.approx(p1 + p2, rel=1e-13)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(1e-6, 1.0), min_size=1, max_size=30), st.floats(1e-3, 200.0), st.floats(0.1, 4.0))
def test_stone_bound_is_the_water_filling_optimum(p, Z, dA):
    p = np.array(p) / (2 * sum(p))
    assert StoneBound(p, dA)(np.array([Z]))[0] == pytest.approx(bound_by_bisection(p, dA, Z), abs=1e-12)


def test_steps_to_pos_is_the_first_step_at_the_level():
    POS = np.array([0.0, 0.2, 0.5, 0.49, 0.81, 0.9])
    assert steps_to(POS, 0.5) == 2 and steps_to(POS, 0.8) == 4 and steps_to(POS, 0.95) is None


# -- against the oracle ----------------------------------------------------------------------------
@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 3))
def test_pos_matches_the_recomputation_and_never_beats_stones_bound(seed, n):
    problem = problem_from_dict(doc(), "tiny")
    grid = Grid.from_problem(problem)
    rng = np.random.default_rng(seed)
    steps = 25
    positions = np.clip(rng.uniform([5, 5], [35, 25], (1, n, 2)) + np.cumsum(rng.normal(0, 1.5, (steps + 1, n, 2)), 0),
                        grid.lower, grid.upper)
    airborne = rng.random((steps + 1, n)) < 0.8
    widths = rng.uniform(0.5, 5.0, n)
    ledger = tracked(grid, n, steps, widths)
    for k, p in enumerate(positions):
        ledger.deposit(p, airborne[k])
    POS, Z = ledger.search.POS(steps + 1), ledger.search.Z(steps + 1)
    POS_o, Z_o = search_oracle(grid, positions, widths, airborne)
    np.testing.assert_allclose(POS, POS_o, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(Z, Z_o, rtol=1e-12, atol=1e-14)
    bound = StoneBound(grid.rho_star.ravel() * grid.cell_area, grid.cell_area)(Z)
    assert np.all(POS <= bound + 1e-12)
    assert np.all(np.diff(POS) >= -1e-15) and np.all(np.diff(bound) >= -1e-15)


def test_a_run_records_the_metrics_and_its_compiled_steps_agree_with_the_oracle(tiny):
    trace = simulate(tiny, steps=60, agents=2, progress=False)
    grid = Grid.from_problem(tiny)
    widths = sweep_widths(tiny, 2)
    POS_o, Z_o = search_oracle(grid, trace.positions, widths)
    np.testing.assert_allclose(trace.POS, POS_o, rtol=1e-11, atol=1e-14)
    bound = np.array([bound_by_bisection(grid.rho_star.ravel() * grid.cell_area, grid.cell_area, z) for z in Z_o])
    np.testing.assert_allclose(trace.POS_bound, bound, atol=1e-12)
    assert np.all(trace.POS <= trace.POS_bound + 1e-12)
    arrays = trace_arrays(trace)
    for name in ("POS", "POS_bound", "ergodic_metric"):
        assert arrays[name].shape == (61,)
    s = summarize(trace)
    assert s["POS_final"] == trace.POS[-1] and s["POS_bound_final"] == trace.POS_bound[-1]
    assert s["ergodic_metric_final"] == trace.ergodic_metric[-1]
    assert s["steps_to_POS"] == {"0.5": steps_to(POS_o, 0.5), "0.8": steps_to(POS_o, 0.8)}


def test_a_look_ahead_copy_keeps_no_search_and_leaves_the_run_s_untouched(tiny):
    grid = Grid.from_problem(tiny)
    ledger = tracked(grid, 1, 5, [2.0])
    ledger.deposit(np.array([[10.0, 10.0]]))
    ledger.deposit(np.array([[12.0, 10.0]]))
    twin = ledger.copy()
    twin.deposit(np.array([[14.0, 10.0]]))
    assert twin.search is None
    before = ledger.search.POS(2)
    ledger.deposit(np.array([[14.0, 10.0]]))
    assert ledger.search.POS(2).tolist() == before.tolist() and ledger.search.POS(3)[2] > before[1]
    with pytest.raises(RuntimeError):
        ledger.track_search([2.0])


def test_the_search_record_grows_past_the_announced_horizon(tiny):
    grid = Grid.from_problem(tiny)
    ledger = DensityLedger(grid, 1)          # no horizon: the record starts small and grows
    ledger.track_search([1.0])
    positions = np.array([[[5.0 + 0.01 * k, 10.0]] for k in range(1500)])
    for p in positions:
        ledger.deposit(p)
    POS = ledger.search.POS(1500)
    assert np.all(np.isfinite(POS)) and np.all(np.diff(POS) > 0)


# -- the spectral metric ----------------------------------------------------------------------------
def test_the_ergodic_metric_is_the_smc_peer_s_own(tiny):
    steps = 40
    trace = simulate(tiny, motion="smc", steps=steps, agents=3, progress=False)
    grid = Grid.from_problem(tiny)
    smc = SMCMotion(tiny, grid, 3)                  # its basis, Λ_k and φ_k, step by step
    expected = []
    C = np.zeros_like(smc.phi)
    for k in range(steps + 1):
        C += smc.basis.sum_values(trace.positions[k])
        expected.append(smc.basis.metric(C / (3 * (k + 1)), smc.phi))
    np.testing.assert_allclose(trace.ergodic_metric, expected, rtol=1e-10)
    assert trace.ergodic_metric[-1] == pytest.approx(trace.extra["smc_metric"], rel=1e-10)
    greedy = simulate(tiny, steps=steps, agents=3, progress=False)   # every run has it, the same φ_k
    C = np.zeros_like(smc.phi)
    for k in range(steps + 1):
        C += smc.basis.sum_values(greedy.positions[k])
    assert greedy.ergodic_metric[-1] == pytest.approx(smc.basis.metric(C / (3 * (steps + 1)), smc.phi), rel=1e-10)


@pytest.mark.parametrize("ledger_name", ["NumpyLedger", "NaiveLedger"])
def test_the_benchmark_s_numpy_ledgers_keep_the_search_as_the_oracle_does(tiny, ledger_name):
    """`make bench` times its numpy baselines on the same work as a run's ledger, V_k and the search
    metrics: their POS_k and Z_k are the oracle's (the full-grid one's kernel keeps its tails, ~1e-4 of a
    deposit, and its V_k differ by as much), the windowed one's V_k the ledger's."""
    from ergoplan import bench

    grid = Grid.from_problem(tiny)
    rng = np.random.default_rng(5)
    positions = np.clip(rng.uniform([5, 5], [35, 25], (1, 3, 2)) + np.cumsum(rng.normal(0, 1.5, (31, 3, 2)), 0),
                        grid.lower, grid.upper)
    widths = rng.uniform(0.5, 5.0, 3)
    V, POS = bench._replay(getattr(bench, ledger_name), grid, positions, widths)
    POS_o, _ = search_oracle(grid, positions, widths)
    ledger = tracked(grid, 3, 31, widths)
    V_ledger = np.array([ledger.deposit(p) for p in positions])
    if ledger_name == "NumpyLedger":
        np.testing.assert_allclose(POS, POS_o, rtol=1e-11, atol=1e-14)
        np.testing.assert_allclose(V, V_ledger, rtol=0, atol=1e-12)
    else:
        np.testing.assert_allclose(POS, POS_o, rtol=1e-3, atol=1e-6)
        np.testing.assert_allclose(V, V_ledger, rtol=0, atol=1e-3)
        assert np.abs(POS - POS_o).max() > 0.0   # the tails are there: not the windowed kernel again
    assert POS[-1] > 0.02 and np.all(np.diff(POS) >= -1e-15)
