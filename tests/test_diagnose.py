"""The per-hole accounting of ``ergoplan.diagnose`` (issue 36) against an independent recomputation from
trace.npz: the deposits summed as Gaussians cell by cell in numpy (not through the ledger), the holes'
cells from the grid's masks, the agents' counts from the trace's phases."""
from __future__ import annotations

import numpy as np
import pytest

from ergoplan import libm
from ergoplan.density import Grid
from ergoplan.diagnose import account, diagnose
from ergoplan.problem import load_problem
from ergoplan.sim import simulate
from ergoplan.trace import write_run

MAP = """
name = "diag-map"
[domain]
lower = [0.0, 0.0]
upper = [80.0, 80.0]
resolution = 1.0
[reference]
file = "map.npy"
[holes]
mass = 0.8
[[nogo]]
points = [[38.0, 20.0], [42.0, 20.0], [42.0, 60.0], [38.0, 60.0]]
[agents]
start = [[20.0, 40.0], [60.0, 40.0]]
v_max = 3.0
mass_cov = [[2.0, 0.0], [0.0, 2.0]]
[run]
steps = 250
"""


def _raster(n=40) -> np.ndarray:
    r, c = np.mgrid[0:n, 0:n]
    y = n - 1 - r
    out = 0.02 * np.ones((n, n))   # a faint background: Ω_1 holds part of ρ*
    for cx, cy, s in ((10, 12, 3.0), (30, 28, 4.0), (28, 8, 2.5)):
        out += libm.exp(-0.5 * ((c - cx) ** 2 + (y - cy) ** 2) / s ** 2)
    return out


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("diag")
    np.save(d / "map.npy", _raster())
    (d / "p.toml").write_text(MAP)
    problem = load_problem(d / "p.toml")
    trace = simulate(problem, schedule="greedy", split=True, progress=False)
    write_run(trace, d / "run", waypoints=False)
    return problem, d / "run"


def _oracle(grid: Grid, positions, agent_target, agent_phase, swept_fraction):
    """ρ_k per hole and Ω_1, |φ_k| per region, swept shares, V_k, waste — by direct Gaussian sums."""
    nx, ny = grid.shape
    res, lo = grid.resolution, grid.lower
    xs = lo[0] + (np.arange(nx) + 0.5) * res
    ys = lo[1] + (np.arange(ny) + 0.5) * res
    inv = grid.mass_inv_cov
    wx, wy = grid.window
    m = grid.n_holes
    holes = [grid.hole_mask_2d(i) for i in range(1, m + 1)]
    omega1 = ~np.any(holes, axis=0)
    rs = grid.rho_star
    dA = res * res

    def f_at(p):
        cx = min(max(int(np.floor((p[0] - lo[0]) / res)), 0), nx - 1)
        cy = min(max(int(np.floor((p[1] - lo[1]) / res)), 0), ny - 1)
        f = np.zeros((nx, ny))
        for ix in range(max(cx - wx, 0), min(cx + wx, nx - 1) + 1):
            for iy in range(max(cy - wy, 0), min(cy + wy, ny - 1) + 1):
                d = np.array([xs[ix] - p[0], ys[iy] - p[1]])
                f[ix, iy] = np.exp(-0.5 * d @ inv @ d)
        return f / (f.sum() * dA)

    K1, N = positions.shape[:2]
    S = np.zeros((nx, ny))
    out = {"V": [], "mass": [], "absphi": [], "swept": [], "omega1": []}
    waste = np.zeros((N, m))
    count = np.zeros((N, m))
    for k in range(K1):
        M_before = N * k
        for j in range(N):
            f = f_at(positions[k, j])
            h = agent_target[k, j]
            if k > 0 and agent_phase[k, j] == 1:
                over = S >= M_before * rs
                waste[j, h - 1] += (f * over).sum() * dA
                count[j, h - 1] += 1
            f_all = f if j == 0 else f_all + f
        S += f_all
        rho = S / (N * (k + 1))
        phi = np.abs(rho - rs) * dA
        out["V"].append(phi.sum())
        out["mass"].append([rho[h].sum() * dA for h in holes])
        out["absphi"].append([phi[h].sum() for h in holes])
        out["omega1"].append(phi[omega1].sum())
        out["swept"].append([np.mean(rho[h & (rs > 0)] >= swept_fraction * rs[h & (rs > 0)]) for h in holes])
    out = {k: np.array(v) for k, v in out.items()}
    out["waste"] = waste / np.maximum(count, 1)
    return out


def test_accounting_matches_an_independent_recomputation(small_run):
    problem, folder = small_run
    acc = diagnose(folder, problem, every=1, swept_fraction=0.5)
    grid = Grid.from_problem(problem)
    with np.load(folder / "trace.npz") as z:
        pos, tg, ph, V = z["positions"], z["agent_target"], z["agent_phase"], z["V"]
    assert grid.n_holes >= 2 and acc["K"] == 250 and acc["N"] == 2
    ref = _oracle(grid, pos, tg, ph, 0.5)

    np.testing.assert_allclose(acc["V"], V, rtol=1e-9, atol=1e-12)          # the replay is the run's
    np.testing.assert_allclose(acc["V"], ref["V"], rtol=1e-7, atol=1e-10)   # and the oracle's
    np.testing.assert_allclose(acc["mass"], ref["mass"], rtol=1e-7, atol=1e-12)
    t = np.array([grid.rho_star[grid.hole_mask_2d(i)].sum() for i in range(1, grid.n_holes + 1)])
    np.testing.assert_allclose(acc["target"], t, rtol=1e-12)
    region = np.abs(ref["mass"] - t)
    np.testing.assert_allclose(acc["V_region"], region, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(acc["V_shape"], ref["absphi"] - region, rtol=1e-6, atol=1e-10)
    assert np.all(acc["V_shape"] >= -1e-12)
    np.testing.assert_allclose(acc["V_omega1"], ref["omega1"], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(acc["swept"], ref["swept"], atol=1e-12)
    # ΣV's parts add up to ΣV (every step counted once)
    total = acc["sum_V_omega1"] + acc["sum_V_region"].sum() + acc["sum_V_shape"].sum()
    assert total == pytest.approx(V.sum(), rel=1e-7)
    assert acc["sum_V"] == pytest.approx(V.sum(), rel=1e-12)
    np.testing.assert_allclose(acc["agent_waste"], ref["waste"], rtol=1e-7, atol=1e-12)


def test_agent_time_counts_match_the_trace(small_run):
    problem, folder = small_run
    acc = diagnose(folder, problem, every=25)
    grid = Grid.from_problem(problem)
    with np.load(folder / "trace.npz") as z:
        pos, tg, ph = z["positions"], z["agent_target"], z["agent_phase"]
    K1, N = ph.shape
    assert np.array_equal(acc["k"], np.arange(0, 251, 25))
    for j in range(N):
        assert acc["agent_transit"][j] == np.sum(ph[:, j] == 0)
        for h in range(1, grid.n_holes + 1):
            mask = grid.hole_mask_2d(h)
            here = [k for k in range(K1) if ph[k, j] == 1 and tg[k, j] == h]
            assert acc["agent_in_hole"][j, h - 1] == len(here)
            cells = np.floor((pos[here, j] - grid.lower) / grid.resolution).astype(int)
            outside = sum(not mask[ix, iy] for ix, iy in cells)
            assert acc["agent_outside"][j, h - 1] == outside
    assert acc["agent_transit"].sum() + acc["agent_in_hole"].sum() == K1 * N
    # near a zone: within v_max of a blocked cell centre, counted by brute force
    blocked = np.argwhere(np.asarray(grid.zones.blocked))
    centres = grid.lower + (blocked + 0.5) * grid.resolution
    for j in range(N):
        cells = np.floor((pos[:, j] - grid.lower) / grid.resolution).astype(int)
        me = grid.lower + (cells + 0.5) * grid.resolution
        d = np.min(np.linalg.norm(me[:, None, :] - centres[None], axis=2), axis=1)
        assert acc["agent_near_zone"][j] == np.sum(d <= problem.agents.v_max + 1e-9)


def test_account_sums_by_checkpoint_weights(small_run):
    """With ``every`` > 1 each checkpoint stands for the steps up to the next: the weights cover K+1 steps."""
    problem, folder = small_run
    grid = Grid.from_problem(problem)
    with np.load(folder / "trace.npz") as z:
        pos, tg, ph, V = z["positions"], z["agent_target"], z["agent_phase"], z["V"]
    acc = account(grid, pos, tg, ph, every=10)
    assert acc["weights"].sum() == 251
    assert acc["sum_V"] == pytest.approx(float((V[acc["k"]] * acc["weights"]).sum()), rel=1e-9)


# ---------------------------------------------------------------------------------------------
# The cause found on sar_map: ρ* mass outside every hole (a raster's faint background) that the in-hole
# motion never reaches, so every hole ends over its share t_i·M. The planned split's floaters only moved to
# a hole under t_i·M: none ever was, they froze where they stood and one hole took far more than its share.
BACKGROUND = MAP.replace("[[nogo]]\npoints = [[38.0, 20.0], [42.0, 20.0], [42.0, 60.0], [38.0, 60.0]]\n", "") \
    .replace("start = [[20.0, 40.0], [60.0, 40.0]]", "start = [[40.0, 40.0], [45.0, 45.0]]") \
    .replace("steps = 250", "steps = 600")


def _hole_masses_oracle(grid: Grid, positions) -> np.ndarray:
    """∫_{X_i} ρ_K per hole by direct Gaussian sums of every deposit (no ledger)."""
    nx, ny = grid.shape
    res, lo = grid.resolution, grid.lower
    xs = lo[0] + (np.arange(nx) + 0.5) * res
    ys = lo[1] + (np.arange(ny) + 0.5) * res
    inv = grid.mass_inv_cov
    wx, wy = grid.window
    S = np.zeros((nx, ny))
    for p in positions.reshape(-1, 2):
        cx = min(max(int(np.floor((p[0] - lo[0]) / res)), 0), nx - 1)
        cy = min(max(int(np.floor((p[1] - lo[1]) / res)), 0), ny - 1)
        ix = np.arange(max(cx - wx, 0), min(cx + wx, nx - 1) + 1)
        iy = np.arange(max(cy - wy, 0), min(cy + wy, ny - 1) + 1)
        d = np.stack(np.meshgrid(xs[ix] - p[0], ys[iy] - p[1], indexing="ij"), axis=-1)
        f = np.exp(-0.5 * np.einsum("abi,ij,abj->ab", d, inv, d))
        S[ix[0]:ix[-1] + 1, iy[0]:iy[-1] + 1] += f / (f.sum() * res * res)
    rho = S / positions.shape[0] / positions.shape[1]
    return np.array([rho[grid.hole_mask_2d(i)].sum() * res * res for i in range(1, grid.n_holes + 1)])


def _two_holes(n=40) -> np.ndarray:
    """Two blobs whose holes (mass 0.8) hold t = (0.446, 0.354) over a faint background: the allocation is
    1.1 + 0.9 agents, one agent based in hole 1 and a floater over holes 1 and 2. Hole 1 alone with its base
    agent already gets half the deposits, over its share t_1 = 0.446 — never under it."""
    r, c = np.mgrid[0:n, 0:n]
    y = n - 1 - r
    out = 0.02 * np.ones((n, n))
    for cx, cy, a in ((10, 12, 1.0), (30, 28, 0.8)):
        out += a * libm.exp(-0.5 * ((c - cx) ** 2 + (y - cy) ** 2) / 16.0)
    return out


def test_planned_split_floaters_follow_the_holes_fill_when_all_are_over_their_share(tmp_path):
    np.save(tmp_path / "map.npy", _two_holes())
    (tmp_path / "p.toml").write_text(BACKGROUND)
    problem = load_problem(tmp_path / "p.toml")
    grid = Grid.from_problem(problem)
    assert grid.n_holes == 2 and grid.omega2_target < 0.81   # Ω_1 holds ρ* the holes never get
    # the floaters' rule alone: no sweeps of Ω1 (``schedule.sweeps``, on by default for a map)
    trace = simulate(problem, schedule="planned", split=True, look_ahead=False, progress=False,
                     schedule_options={"sweeps": False})
    s = trace.summary()
    assert s["plan_split_base"] == [1, 0] and s["plan_split_floaters"] == [[1, 2]] and s["plan_split_sweeps"] == 0
    fill = _hole_masses_oracle(grid, np.asarray(trace.positions)) / grid.hole_target
    assert fill.min() > 1.0                   # every hole over its share t_i: the case of sar_map
    # the two holes filled alike; before the fix the floater froze in hole 2 after one move (fill 1.06, 1.24)
    assert fill.max() / fill.min() < 1.10, fill
