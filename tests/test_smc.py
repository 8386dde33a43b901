"""The SMC peer (Mathew & Mezić 2011) against closed forms and an independent, loop-by-loop
re-implementation of its equations."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ergoplan import simulate
from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.smc import CosineBasis, SMCMotion, _reflect
from ergoplan.problem import problem_from_dict


def tiny_doc(modes=6, **over):
    doc = {
        "name": "tiny-smc",
        "domain": {"lower": [0.0, 0.0], "upper": [60.0, 50.0], "resolution": 1.0},
        "components": [
            {"weight": 0.6, "mean": [18.0, 30.0], "cov": [[9.0, 0.0], [0.0, 6.0]]},
            {"weight": 0.4, "mean": [42.0, 15.0], "cov": [[6.0, 1.0], [1.0, 8.0]]},
        ],
        "agents": {"start": [[30.0, 25.0], [10.0, 10.0], [50.0, 40.0]], "v_max": 2.0,
                   "mass_cov": [[1.5, 0.0], [0.0, 1.5]]},
        "smc": {"modes": modes},
        "run": {"steps": 200},
    }
    doc.update(over)
    return doc


@pytest.fixture
def tiny():
    return problem_from_dict(tiny_doc(), "tiny")


# -- the oracle: Mathew & Mezić's formulas written out term by term ---------------------------------
def f_oracle(k1, k2, x, lower, L):
    """f_k(x) = (1/h_k) cos(k1 π (x1−l1)/L1) cos(k2 π (x2−l2)/L2), h_k² = ∫ cos² cos²."""
    h = math.sqrt(L[0] * (1.0 if k1 == 0 else 0.5) * L[1] * (1.0 if k2 == 0 else 0.5))
    return (math.cos(k1 * math.pi * (x[0] - lower[0]) / L[0])
            * math.cos(k2 * math.pi * (x[1] - lower[1]) / L[1]) / h)


def coefficients_oracle(points, modes, lower, L):
    """Σ over points of f_k, explicit loops, (modes, modes)."""
    C = np.zeros((modes, modes))
    for x in points:
        for a in range(modes):
            for b in range(modes):
                C[a, b] += f_oracle(a, b, x, lower, L)
    return C


def lam(a, b):
    return (1.0 + a * a + b * b) ** -1.5


# ---------------------------------------------------------------------------------------------
def test_reference_coefficients_match_single_gaussian_closed_form():
    # One Gaussian far (≥ 10σ) from every wall: ⟨N(μ, Σ), f_k⟩ over the plane is
    # (1/2h_k) Σ_± cos(ω±·μ − θ±) exp(−½ ω±ᵀ Σ ω±), ω± = (k1π/L1, ±k2π/L2), θ± = ω±·l.
    mean, cov = np.array([47.0, 36.0]), np.array([[16.0, 3.0], [3.0, 9.0]])
    doc = tiny_doc(modes=12)
    doc["domain"] = {"lower": [5.0, -4.0], "upper": [95.0, 76.0], "resolution": 0.5}
    doc["components"] = [{"weight": 1.0, "mean": mean.tolist(), "cov": cov.tolist()}]
    doc["agents"]["start"] = [[30.0, 30.0]]
    problem = problem_from_dict(doc, "gauss")
    grid = Grid.from_problem(problem)
    motion = SMCMotion(problem, grid, 1)
    lower, L = np.array([5.0, -4.0]), np.array([90.0, 80.0])
    expected = np.zeros((12, 12))
    for a in range(12):
        for b in range(12):
            h = math.sqrt(L[0] * (1.0 if a == 0 else 0.5) * L[1] * (1.0 if b == 0 else 0.5))
            total = 0.0
            for sign in (1.0, -1.0):
                w = np.array([a * math.pi / L[0], sign * b * math.pi / L[1]])
                total += math.cos(w @ mean - w @ lower) * math.exp(-0.5 * w @ cov @ w)
            expected[a, b] = total / (2.0 * h)
    assert np.max(np.abs(motion.phi - expected)) < 1e-12 / math.sqrt(L[0] * L[1])
    assert motion.phi[0, 0] == pytest.approx(1.0 / math.sqrt(L[0] * L[1]), rel=1e-12)


def test_basis_is_orthonormal_on_the_cell_centres():
    # midpoint rule on cell centres integrates cos·cos exactly below the Nyquist mode (DCT-II)
    b = CosineBasis([0.0, 0.0], [30.0, 20.0], 7)
    xs, ys = (np.arange(30) + 0.5), (np.arange(20) + 0.5)
    pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    F = b.values(pts).reshape(len(pts), -1)
    gram = F.T @ F  # dA = 1
    assert np.allclose(gram, np.eye(49), atol=1e-12)
    for (a, c) in [(0, 0), (3, 0), (2, 5), (6, 6)]:
        assert b.values([[4.3, 17.1]])[0, a, c] == pytest.approx(f_oracle(a, c, (4.3, 17.1), (0, 0), (30, 20)))
        assert b.weights[a, c] == lam(a, c)


def test_each_step_is_the_feedback_law_of_an_independent_reimplementation(tiny):
    # Drive the motion as the simulator does (deposit, then step with the deposited positions), and
    # check each step against: S_k = Σ_{i≤t} Σ_j f_k(x_j^i) − N(t+1) φ_k from the history,
    # B_j = ∇_x Σ_k Λ_k S_k f_k(x) by central differences, x ← fold(x − v_max B/|B|).
    grid = Grid.from_problem(tiny)
    N, modes = 3, tiny.smc.modes
    motion = SMCMotion(tiny, grid, N)
    ledger = DensityLedger(grid, N)
    lower, L = grid.lower, grid.upper - grid.lower
    xs, ys = grid.centres()
    phi = np.zeros((modes, modes))
    for ix, x in enumerate(xs):
        for iy, y in enumerate(ys):
            if grid.rho_star[ix, iy] > 1e-300:
                for a in range(modes):
                    for b in range(modes):
                        phi[a, b] += grid.rho_star[ix, iy] * f_oracle(a, b, (x, y), lower, L)
    assert np.allclose(motion.phi, phi, atol=1e-14)

    pos = tiny.starts(N).copy()
    history = []
    for t in range(12):
        ledger.deposit(pos)
        history.append(pos.copy())
        new = motion.step(ledger, pos, np.zeros(N, bool), 1)
        S = coefficients_oracle(np.concatenate(history), modes, lower, L) - N * (t + 1) * phi

        def E(x):
            return sum(lam(a, b) * S[a, b] * f_oracle(a, b, x, lower, L)
                       for a in range(modes) for b in range(modes))

        eps = 1e-5
        for j in range(N):
            B = np.array([(E(pos[j] + e) - E(pos[j] - e)) / (2 * eps) for e in (np.array([eps, 0]), np.array([0, eps]))])
            assert np.allclose(motion.direction(pos[j:j + 1])[0], B, rtol=1e-6, atol=1e-9 * np.abs(B).max())
            want = pos[j] - tiny.agents.v_max * B / np.linalg.norm(B)
            want = np.where(want < lower, 2 * lower - want, want)
            want = np.where(want > grid.upper, 2 * grid.upper - want, want)
            assert np.allclose(new[j], want, atol=1e-9)
        pos = new
    assert np.allclose(motion.C, coefficients_oracle(np.concatenate(history), modes, lower, L), atol=1e-12)


def test_coefficient_sums_hold_exactly_the_ledgers_deposits(tiny):
    grid = Grid.from_problem(tiny)
    motion = SMCMotion(tiny, grid, 3)
    ledger = DensityLedger(grid, 3)
    pos = tiny.starts(3)
    ledger.deposit(pos)
    pos = motion.step(ledger, pos)
    with pytest.raises(RuntimeError, match="deposits per agent"):
        motion.step(ledger, pos)  # no deposit in between: the sums would run ahead of the ledger


def test_smc_run_on_the_ledger_scores_and_reports_its_metric(tiny):
    K = 300
    trace = simulate(tiny, motion="smc", schedule="greedy", law="nearest", steps=K, progress=False)
    s = trace.summary()
    assert (s["schedule"], s["motion"], s["law"]) == ("none", "smc", None)
    assert s["visits"] == [] and s["first_hole"] is None and not trace.target.any()
    steps = np.linalg.norm(np.diff(trace.positions, axis=0), axis=2)
    assert steps.max() <= tiny.agents.v_max
    # at v_max except where a wall folds the step, which it can only if the step starts within v_max of it
    # (how short a fold leaves the step depends on where the agent meets the wall: 0.36·v_max has been seen)
    start = trace.positions[:-1]
    to_wall = np.minimum(start - np.array(tiny.domain.lower), np.array(tiny.domain.upper) - start).min(axis=2)
    short = steps < tiny.agents.v_max * (1 - 1e-9)
    assert np.all(to_wall[short] < tiny.agents.v_max) and short.mean() < 0.05
    assert np.all(trace.positions >= 0.0) and np.all(trace.positions[..., 0] <= 60.0)
    assert np.all(trace.positions[..., 1] <= 50.0)
    # Φ over positions[0..K] (the start and the last step included), recomputed term by term
    grid = Grid.from_problem(tiny)
    lower, L = grid.lower, grid.upper - grid.lower
    phi = SMCMotion(tiny, grid, 3).phi
    c = coefficients_oracle(trace.positions.reshape(-1, 2), 6, lower, L) / (3 * (K + 1))
    metric = sum(lam(a, b) * (c[a, b] - phi[a, b]) ** 2 for a in range(6) for b in range(6))
    assert s["smc_metric"] == pytest.approx(metric, rel=1e-9)
    assert s["smc_modes"] == 6
    # and the ledger scored it: V_k from the positions, independently of the incremental value
    ledger = DensityLedger(grid, 3)
    for k in range(K + 1):
        ledger.deposit(trace.positions[k])
    assert ledger.recompute_V() == pytest.approx(trace.V[-1], abs=1e-9)


def test_the_ergodic_metric_decays():
    # Mathew & Mezić: under the feedback law Φ(t) → 0. Recompute Φ(t) from the trace at a few t.
    problem = problem_from_dict(tiny_doc(modes=8), "tiny8")
    K = 1500
    trace = simulate(problem, motion="smc", steps=K, progress=False)
    grid = Grid.from_problem(problem)
    basis = CosineBasis(grid.lower, grid.upper, 8)
    phi = SMCMotion(problem, grid, 3).phi
    C = np.cumsum([basis.sum_values(x) for x in trace.positions], axis=0)
    metric = {t: basis.metric(C[t] / (3 * (t + 1)), phi) for t in (0, 50, 500, K)}
    # not monotone step by step (discrete time, v_max steps), but down by orders of magnitude
    assert metric[K] < 1e-2 * metric[0]
    assert max(metric[500], metric[K]) < 0.2 * metric[50]
    assert trace.V[-1] < 0.5 * trace.V[0]


def test_one_mode_means_no_motion():
    # With only k = (0, 0) the basis is constant: ∇f = 0, B = 0, every agent holds.
    problem = problem_from_dict(tiny_doc(modes=1), "tiny1")
    trace = simulate(problem, motion="smc", steps=20, progress=False)
    assert np.array_equal(trace.positions, np.broadcast_to(trace.positions[0], trace.positions.shape))


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 60), st.floats(0, 50), st.floats(0, 2 * math.pi), st.floats(0, 5))
def test_fold_keeps_points_inside_and_never_lengthens_a_step(x, y, angle, length):
    lower, upper = np.array([0.0, 0.0]), np.array([60.0, 50.0])
    p = np.array([[x, y]])
    q = p + length * np.array([[math.cos(angle), math.sin(angle)]])
    r = _reflect(q, lower, upper)
    assert np.all(r >= lower) and np.all(r <= upper)
    assert np.linalg.norm(r - p) <= np.linalg.norm(q - p) + 1e-12
    if np.all(q >= lower) and np.all(q <= upper):
        assert np.array_equal(r, q)
