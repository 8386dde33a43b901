"""The MPC's POS objective (``[mpc] objective = "pos"``): its cell values against the marginal detection
p·e^{−z} by hand and its local models against brute-force sums over the grid and finite differences,
the default objective left the paper's, the key's validation, and a run's POS_final recomputed from
its trace by the search oracle of test_search."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from conftest import ONE_HOLE_TOML, assert_one_line_error
from ergoplan.density import DensityLedger, Grid
from ergoplan.density.search import sweep_widths
from ergoplan.motion.mpc import MPCMotion
from ergoplan.motion.mpc.cost import LocalModels, SearchModels
from ergoplan.problem import parse_problem, problem_from_dict
from ergoplan.sim import simulate
from test_search import deposit_oracle, doc, search_oracle


def _pos(problem):
    return dataclasses.replace(problem, mpc=dataclasses.replace(problem.mpc, objective="pos"))


def _effort_oracle(grid, positions, widths):
    """z_c from the positions (DESIGN.md "Search metrics": z += W_j |p_{k+1} − p_k| f_{k+1}^j), plain numpy."""
    z = np.zeros(grid.shape)
    for k in range(1, len(positions)):
        for j in range(positions.shape[1]):
            z += widths[j] * np.linalg.norm(positions[k, j] - positions[k - 1, j]) * deposit_oracle(grid, positions[k, j])
    return z


def _swept(grid, widths, positions):
    ledger = DensityLedger(grid, positions.shape[1], max_steps=len(positions))
    ledger.track_search(widths)
    for p in positions:
        ledger.deposit(p)
    return ledger


def _gauss(grid, p, cov):
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    inv = np.linalg.inv(cov)
    dx, dy = X - p[0], Y - p[1]
    q = inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
    return np.exp(-0.5 * q) / (2 * math.pi * math.sqrt(np.linalg.det(cov)))


def _brute(grid, z, mass_cov, a, p):
    """[c̃_pos, W_pos] at p from their definitions over every cell: −Σ ρ* e^{−z}(1 − e^{−a f})dA/(a ρ*_max)
    and (a/(2ρ*_max)) Σ ρ* e^{−z} N(x_c − p; Σ/2) dA."""
    m = grid.rho_star * np.exp(-z)
    peak = grid.rho_star.max()
    f = _gauss(grid, p, mass_cov)
    value = -(m * -np.expm1(-a * f)).sum() * grid.cell_area / (a * peak)
    W = a / (2 * peak) * (m * _gauss(grid, p, 0.5 * mass_cov)).sum() * grid.cell_area
    return np.array([value, W])


# -- the cell values by hand ---------------------------------------------------------------------------
def test_with_a_one_cell_kernel_the_cell_values_are_p_times_the_miss_probability_by_hand():
    # σ = 0.05 cell: a deposit lands in its own cell (to ~e^{-200}), and the model's kernel at a cell
    # centre is f_0 = N(0; 0, Σ^R) there alone; c̃_pos there is −p_c e^{−z_c}(1 − e^{−a f_0})/(a ρ*_max dA):
    # the marginal detection p·e^{−z}, in the objective's scale
    problem = problem_from_dict(doc(mass_cov=((0.0025, 0.0), (0.0, 0.0025))), "hand")
    grid = Grid.from_problem(problem)
    W = 0.3
    # one agent crosses cells (10, 17) and (11, 17) in steps of 0.25, then stops
    track = np.array([[[10.1 + 0.25 * k, 17.5]] for k in range(8)] + [[[11.85, 17.5]]] * 3)
    ledger = _swept(grid, [W], track)
    z = np.zeros(grid.shape)                          # by hand: W·step in the cell the step ends in
    for k in range(1, len(track)):
        cell = tuple(np.floor(track[k, 0] - grid.lower).astype(int))
        z[cell] += W * np.linalg.norm(track[k, 0] - track[k - 1, 0]) / grid.cell_area
    assert z[10, 17] > 0 and z[11, 17] > 0
    a = 0.004                                         # a full-speed sweep's area: a·f_0 ≈ 0.25
    models = SearchModels(grid, np.array(problem.agents.mass_cov), a)
    cells = np.array([10 * grid.shape[1] + 17, 11 * grid.shape[1] + 17, 12 * grid.shape[1] + 17,
                      30 * grid.shape[1] + 10, 0])
    got = models.at_cells(ledger, cells)[:, 0]
    p = (grid.rho_star * grid.cell_area).ravel()[cells]
    q = np.exp(-z.ravel()[cells])
    f0 = 1.0 / (2 * math.pi * math.sqrt(np.linalg.det(np.array(problem.agents.mass_cov))))
    hand = -p * q * (1.0 - math.exp(-a * f0)) / (a * grid.rho_star.max() * grid.cell_area)
    np.testing.assert_allclose(got, hand, rtol=1e-12, atol=1e-300)
    # the cells ranked by p·e^{−z}: a swept cell is worth less than its fresh neighbour of similar ρ*
    assert np.argsort(got).tolist() == np.argsort(-p * q).tolist()


def test_the_local_models_match_brute_force_sums_and_finite_differences(rng):
    problem = problem_from_dict(doc(), "tiny")
    grid = Grid.from_problem(problem)
    widths = sweep_widths(problem, 2)
    track = np.array([[[12.0, 18.0], [30.0, 10.0]]]) + np.cumsum(rng.normal(0, 1.2, (25, 2, 2)), axis=0)
    ledger = _swept(grid, widths, track)
    z = _effort_oracle(grid, track, widths)
    np.testing.assert_allclose(ledger.search_miss().reshape(grid.shape), np.exp(-z), rtol=1e-11)
    mass_cov = np.array(problem.agents.mass_cov)
    a = widths[0] * problem.agents.v_max
    models = SearchModels(grid, mass_cov, a)
    pts = np.array([[12.3, 17.6], [14.1, 19.2], [29.4, 10.7], [3.2, 4.1]])
    got = models(ledger, pts)
    for p, row in zip(pts, got):
        np.testing.assert_allclose(row[[0, 6]], _brute(grid, z, mass_cov, a, p), rtol=1e-6, atol=1e-9)
    h = 1e-4                                          # gradients and Hessians by central differences
    for block in (0, 6):
        for axis, (g_col, h_cols) in enumerate(((1, (3, 4)), (2, (4, 5)))):
            e = np.zeros(2)
            e[axis] = h
            up, down = models(ledger, pts + e), models(ledger, pts - e)
            np.testing.assert_allclose(got[:, block + g_col], (up[:, block] - down[:, block]) / (2 * h),
                                       rtol=1e-5, atol=1e-9)
            for k, col in enumerate(h_cols):
                np.testing.assert_allclose(got[:, block + col],
                                           (up[:, block + 1 + k] - down[:, block + 1 + k]) / (2 * h),
                                           rtol=1e-5, atol=1e-9)
    # the cell values (tabulated kernels) are the local models at the cell centres; the discs' the cells'
    cells = np.array([12 * grid.shape[1] + 17, 29 * grid.shape[1] + 10])
    xs, ys = grid.centres()
    centres = np.stack([xs[cells // grid.shape[1]], ys[cells % grid.shape[1]]], axis=1)
    np.testing.assert_allclose(models.at_cells(ledger, cells), models(ledger, centres)[:, [0, 6]], rtol=1e-12)
    disc = np.array([[0, 0], [1, 0], [0, -2], [5, 5]])
    count, where, vals = models.on_discs(ledger, pts[:2], disc, 2.5)
    assert count.tolist() == [3, 3]
    for r in range(2):
        np.testing.assert_allclose(vals[r, :3], models(ledger, where[r, :3])[:, [0, 6]], rtol=1e-12)


def test_without_search_tracking_nothing_counts_as_found(rng):
    problem = problem_from_dict(doc(), "tiny")
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, 1)
    ledger.deposit(np.array([[12.0, 18.0]]))
    models = SearchModels(grid, np.array(problem.agents.mass_cov), 6.0)
    np.testing.assert_allclose(models(ledger, np.array([[12.5, 18.5]]))[0, [0, 6]],
                               _brute(grid, np.zeros(grid.shape), np.array(problem.agents.mass_cov), 6.0,
                                      [12.5, 18.5]), rtol=1e-6)


# -- the objective in the NLP, and the default ----------------------------------------------------------
def test_the_default_is_the_ergodic_objective_and_pos_scales_each_stage_by_its_speed():
    ergodic = dataclasses.replace(parse_problem(ONE_HOLE_TOML, "one-hole.toml"), mpc=dataclasses.replace(
        parse_problem(ONE_HOLE_TOML, "one-hole.toml").mpc, control_weight=0.0))
    assert ergodic.mpc.objective == "ergodic"
    grid = Grid.from_problem(ergodic)
    erg, pos = MPCMotion(ergodic, grid, 2), MPCMotion(_pos(ergodic), grid, 2)
    assert erg.cfg.objective == "ergodic" and type(erg.models) is LocalModels
    assert pos.cfg.objective == "pos" and type(pos.models) is SearchModels
    assert pos.models.sweep_area == sweep_widths(ergodic, 1)[0] * ergodic.agents.v_max
    n_erg, n_pos = erg._solver(), pos._solver()
    H, v = erg.cfg.horizon, ergodic.agents.v_max
    x0 = np.array([[25.0, 25.0], [20.0, 28.0]])
    x = x0[None] + np.cumsum(np.full((H, 2, 2), 0.6 * v / math.sqrt(2)), axis=0)
    rng = np.random.default_rng(7)
    models = np.concatenate([rng.uniform(-0.9, -0.1, (H * 2, 1)), rng.normal(0, 0.05, (H * 2, 5)),
                             rng.uniform(0.0, 0.2, (H * 2, 1)), rng.normal(0, 0.01, (H * 2, 5))], axis=1)
    models[:, 3] = models[:, 5] = 0.0                 # a flat model: the value at x̄ is the stage's c̃
    p = n_erg.parameters(x0, models, x, grid.means[0], erg._enclosing[0])
    unit = np.array([1.0, 0.0])
    full = np.broadcast_to(v * unit, (H, 2, 2))
    rest, half = np.zeros((H, 2, 2)), 0.5 * full
    J = {name: (n_erg.score(n_erg.encode(u, x), p), n_pos.score(n_pos.encode(u, x), p))
         for name, u in (("full", full), ("half", half), ("rest", rest))}
    # the ergodic objective (no control weight) does not see u; the POS one scales each stage's value by
    # ‖u‖²/v_max²: equal at full speed, the stage terms gone at rest, a quarter of them at half speed
    assert J["full"][0] == J["half"][0] == J["rest"][0]
    stages = models[:, 0].sum()
    assert J["full"][1] == pytest.approx(J["full"][0], rel=1e-12, abs=1e-12)
    assert J["rest"][1] == pytest.approx(J["full"][0] - stages, rel=1e-12, abs=1e-12)
    assert J["half"][1] == pytest.approx(J["full"][0] - 0.75 * stages, rel=1e-12, abs=1e-12)


def test_the_default_mpc_inputs_are_the_ergodic_formula(rng):
    problem = parse_problem(ONE_HOLE_TOML, "one-hole.toml")
    grid = Grid.from_problem(problem)
    mover = MPCMotion(problem, grid, 2)
    ledger = DensityLedger(grid, 2)
    ledger.track_search(sweep_widths(problem, 2))
    for _ in range(20):
        ledger.deposit(np.array([25.0, 25.0]) + rng.normal(0, 3.0, (2, 2)))
    pts = np.array([[24.0, 26.0], [28.5, 22.0]])
    mass_cov = np.array(problem.agents.mass_cov)
    count = ledger.M + ledger.n_agents
    e = np.asarray(ledger.deposits) - count * grid.rho_star
    for p, row in zip(pts, mover.models(ledger, pts, np.full((2, 1), count), np.ones(1))):
        c = (np.abs(e + _gauss(grid, p, mass_cov)) - np.abs(e)).sum() * grid.cell_area
        assert row[0] == pytest.approx(c, rel=1e-5, abs=1e-8)   # the deposit window's truncation


# -- the key -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("value", ['"fast"', "1", '"POS"'])
def test_a_bad_objective_is_exit_2_naming_the_file_and_field(tmp_path, capsys, problem_file, value):
    from ergoplan.cli import main
    path = problem_file("bad.toml", ONE_HOLE_TOML, edits={"horizon = 4": f"horizon = 4\nobjective = {value}"})
    code = main(["run", str(path), "--motion", "mpc", "--steps", "3", "--quiet", "--out", str(tmp_path / "o")])
    line = assert_one_line_error(code, capsys.readouterr().err, "bad.toml", "mpc.objective", "ergodic, pos")
    assert value.strip('"') in line


# -- a run ---------------------------------------------------------------------------------------------
def test_a_pos_run_s_pos_final_is_recomputed_from_its_trace(tmp_path, problem_file):
    from ergoplan.cli import main
    path = problem_file("pos.toml", ONE_HOLE_TOML, edits={"horizon = 4": 'horizon = 4\nobjective = "pos"'})
    assert main(["run", str(path), "--motion", "mpc", "--steps", "40", "--quiet", "--out", str(tmp_path / "o")]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    trace = np.load(tmp_path / "o" / "trace.npz")
    problem = parse_problem(path.read_text(), str(path))
    grid = Grid.from_problem(problem)
    POS, _ = search_oracle(grid, trace["positions"], sweep_widths(problem, 2))
    assert summary["mpc_objective"] == "pos"
    assert summary["POS_final"] == pytest.approx(POS[-1], rel=1e-11)
    np.testing.assert_allclose(trace["POS"], POS, rtol=1e-11, atol=1e-14)
    steps = np.linalg.norm(np.diff(trace["positions"], axis=0), axis=2)
    assert steps.max() <= problem.agents.v_max * (1 + 1e-12)
    # it sweeps: no agent rests in the hole (a resting stage finds nothing, and a guess that rests there
    # had no gradient to leave by: the agents once parked for good)
    assert steps.min() > 0.1 * problem.agents.v_max


def test_split_workers_read_the_parent_s_search(tiny_problem):
    # the split MPC's workers read q_c where the parent's ledger writes it: the same run in one process
    problem = _pos(tiny_problem)
    runs = [simulate(problem, schedule="greedy", motion="mpc", split=True, steps=40, agents=2, progress=False,
                     motion_options={"workers": w}) for w in (1, 2)]
    assert runs[1].extra["mpc_objective"] == "pos"
    np.testing.assert_array_equal(runs[0].positions, runs[1].positions)


def test_shared_deposits_share_the_search_s_miss_probabilities_with_a_forked_process():
    # the oracle: an unshared ledger given the same deposits; the child reads q_c after the parent sweeps
    import multiprocessing as mp

    grid = Grid.from_problem(problem_from_dict(doc(), "tiny"))
    ledger, plain = DensityLedger(grid, 1), DensityLedger(grid, 1)
    for led in (ledger, plain):
        led.track_search([2.0])
        led.deposit(np.array([[12.0, 18.0]]))
    ledger.share_deposits()
    assert np.array_equal(ledger.search_miss(), plain.search_miss())
    assert ledger.copy().search_miss() is None        # a look-ahead copy keeps no search
    ctx = mp.get_context("fork")
    mine, theirs = ctx.Pipe()

    def child(conn):
        conn.recv()                                   # the parent has swept again
        conn.send(ledger.search_miss().copy())

    proc = ctx.Process(target=child, args=(theirs,))
    proc.start()
    for led in (ledger, plain):
        led.deposit(np.array([[13.5, 18.0]]))
    mine.send("go")
    seen = mine.recv()
    proc.join(timeout=30)
    assert np.array_equal(seen, plain.search_miss()) and seen.min() < 1.0
    assert ledger.search.POS(2).tolist() == plain.search.POS(2).tolist()
