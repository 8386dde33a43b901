"""The paper's motion laws (eqs. 10–14): hand-built cases and invariants."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.paper import PaperMotion


@pytest.fixture
def grid(tiny_problem):
    return Grid.from_problem(tiny_problem)


def _ledger(grid, positions):
    ledger = DensityLedger(grid, len(positions))
    ledger.deposit(np.asarray(positions, float))
    return ledger


def test_transit_goes_straight_at_the_hole_at_v_max_and_never_past_it(tiny_problem, grid):
    mover = PaperMotion(grid, 3.0, "combined")
    pos = np.array([[30.0, 35.0], [15.5, 21.0]])  # far from hole 1; 1.1 from its mean
    ledger = _ledger(grid, pos)
    new = mover.step(ledger, pos, np.array([False, False]), 1)
    d = np.array([15.0, 20.0]) - pos[0]
    np.testing.assert_allclose(new[0], pos[0] + 3.0 * d / np.linalg.norm(d))
    np.testing.assert_allclose(new[1], [15.0, 20.0])  # within one step: lands on the mean


def test_nearest_law_heads_for_the_nearest_deficit_cell_of_the_target_hole(grid):
    mover = PaperMotion(grid, 1.0, "nearest")
    agent = np.array([[15.5, 20.5]])  # a cell centre inside hole 1
    ledger = DensityLedger(grid, 1)
    for _ in range(50):  # pile mass on the agent's own spot: φ > 0 around it
        ledger.deposit(agent)
    phi = ledger.phi().ravel()
    cells = grid.hole_cell_indices(1)
    xs, ys = grid.centres()
    ny = grid.shape[1]
    deficit = cells[phi[cells] < 0]
    centres = np.column_stack([xs[deficit // ny], ys[deficit % ny]])
    g = centres[np.argmin(np.linalg.norm(centres - agent[0], axis=1))]
    new = mover.step(ledger, agent, np.array([True]), 1)
    expected = agent[0] + (g - agent[0]) / np.linalg.norm(g - agent[0])
    np.testing.assert_allclose(new[0], expected, atol=1e-12)


def test_gradient_law_descends_phi(grid):
    mover = PaperMotion(grid, 0.5, "gradient")
    agent = np.array([[12.0, 18.0]])
    ledger = _ledger(grid, [[40.0, 35.0]])  # mass far away: near hole 1, φ ≈ −ρ*
    grad = ledger.grad_phi_at(agent)[0]
    new = mover.step(ledger, agent, np.array([True]), 1)
    np.testing.assert_allclose(new[0], agent[0] - 0.5 * grad / np.linalg.norm(grad), atol=1e-12)
    assert ledger.phi_at(new)[0] < ledger.phi_at(agent)[0]


def test_combined_law_blends_with_r_of_eq_14(grid):
    agent = np.array([[14.3, 19.2]])
    ledger = DensityLedger(grid, 1)
    for p in ([14.0, 19.0], [16.0, 21.0], [13.0, 22.0]):
        ledger.deposit(np.array([p]))
    rho, rho_star = ledger.rho_at(agent)[0], ledger.rho_star_at(agent)[0]
    r = rho / (rho + rho_star)
    near = PaperMotion(grid, 2.0, "nearest").step(ledger, agent, np.array([True]), 1)[0] - agent[0]
    grad = PaperMotion(grid, 2.0, "gradient").step(ledger, agent, np.array([True]), 1)[0] - agent[0]
    comb = PaperMotion(grid, 2.0, "combined").step(ledger, agent, np.array([True]), 1)[0] - agent[0]
    np.testing.assert_allclose(comb, r * near + (1 - r) * grad, atol=1e-12)
    assert 0 < r < 1


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 60), st.floats(0, 40)), min_size=3, max_size=3),
       st.sampled_from(["nearest", "gradient", "combined"]), st.integers(1, 2),
       st.lists(st.booleans(), min_size=3, max_size=3), st.floats(0.1, 25.0))
def test_no_step_longer_than_v_max_and_agents_stay_inside(tiny_grid, pts, law, hole, flags, v_max):
    pos = np.array(pts, dtype=float)
    ledger = DensityLedger(tiny_grid, 3)
    ledger.deposit(pos)
    new = PaperMotion(tiny_grid, v_max, law).step(ledger, pos, np.array(flags), hole)
    assert np.all(np.linalg.norm(new - pos, axis=1) <= v_max * (1 + 1e-12))
    assert np.all((new >= [0, 0]) & (new <= [60, 40]))


@pytest.fixture(scope="module")
def tiny_grid():
    from conftest import TINY_TOML
    from ergoplan.problem import parse_problem
    return Grid.from_problem(parse_problem(TINY_TOML, "tiny.toml"))


def test_unknown_law_is_refused(grid):
    with pytest.raises(ValueError, match="law"):
        PaperMotion(grid, 1.0, "teleport")


SHAVE_SCRIPT = """
import types
import numpy as np
from ergoplan.density.grid import read_only as ro   # as a run passes rho* and the hole's arrays: no compile
from ergoplan.maps.zones import TransitGuide
from ergoplan.motion.mpc.motion import MPCMotion
from ergoplan.motion.paper import paper_step

# v_max = 422.6 ulps of x = 100: a step of v_max along x lands 423 ulps on, 1e-3 of v_max too far, which
# shaves of 1e-15 (the MPC's 1e-12) of the step at a time take ~1e12 (1e9) tries to undo
v = 422.6 * float(np.spacing(100.0))
p = np.array([[100.0, 100.0]])
out = np.empty((1, 2))
paper_step(np.zeros(4), ro(np.zeros(4)), 1.0, p, np.array([False]), ro(np.array([200.0, 100.0])),
           ro(np.zeros(0, dtype=np.int64)), 2, np.array([v]), 0.0, 0.0, 400.0, 400.0, 1.0, 2, 2, out)
ns = types.SimpleNamespace(grid=types.SimpleNamespace(lower=np.zeros(2), upper=np.full(2, 400.0)), v_max=v,
                           clipped=0)
mpc = MPCMotion._guard(ns, p, p + np.array([[1.01 * v, 0.0]]))
zone = TransitGuide._within_v_max(types.SimpleNamespace(v_max=v), p[0], p[0] + np.array([v, 0.0]))
print(*(float(np.hypot(*(q - p[0])) / v) for q in (out[0], mpc[0], zone)))
"""


def test_a_step_of_a_tiny_v_max_is_shortened_within_it_and_quickly():
    # each guard shortens a step whose rounding lands past v_max; where an ulp of the position is a large
    # share of v_max, fixed 1e-15 shaves would take hours (found as a greedy run of 50 steps taking minutes
    # at v_max 1e-8). Oracle: every move ≤ v_max, and not shortened by much more than those ulps.
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", SHAVE_SCRIPT], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    ratios = [float(r) for r in done.stdout.split()]
    assert len(ratios) == 3 and all(0.99 < r <= 1.0 for r in ratios), ratios
