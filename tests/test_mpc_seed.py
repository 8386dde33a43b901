"""The MPC's deficit seed values its lattice's cells on demand (``motion.mpc.motion._SeedValues``): the cells
no agent reaches within the horizon score by their distance alone unless useless, so they are valued only
when no cell of known score beats them; those within reach are valued only while their bound (the models'
floor of c̃) could beat a valued one. The choice must be the one of valuing every cell — here against the
seed written eagerly (every cell valued, as before), on a small map whose holes' lattices reach past the
agents, bit for bit, in states where the reachable cells have deficits and where they are all full."""
from __future__ import annotations

import numpy as np
import pytest

from ergoplan import libm
from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.mpc import MPCMotion
from ergoplan.problem import load_problem

from test_diagnose import MAP, _raster


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    d = tmp_path_factory.mktemp("seed")
    np.save(d / "map.npy", _raster())
    (d / "p.toml").write_text(MAP.replace("v_max = 3.0", "v_max = 1.0"))   # the horizon's reach: 6 cells
    return load_problem(d / "p.toml")


def _eager_seed(motion, ledger, x0, in_hole, target, counts, weights):
    """The seed with every lattice cell valued at once (the oracle)."""
    H = motion.cfg.horizon
    cells, pts = motion._seed_points(target)
    maps = motion.models.at_cells(ledger, cells, counts, weights)
    per_step, W = maps[:, 0].copy(), maps[:, 1]
    x = np.zeros((H, motion.N, 2))
    for j in range(motion.N):
        v_j = motion.v_max
        n = np.ceil(np.linalg.norm(pts - x0[j], axis=1) / v_j - 1e-9)
        travel = 0.0 if in_hole[j] else 1.0
        score = np.where(n >= H, H * travel + 2.0 * (n - H), n * travel + (H - n) * per_step)
        score[per_step >= motion._useless] = np.inf
        i = int(np.argmin(score))
        if np.isinf(score[i]):
            tgt, stay = (x0[j] if in_hole[j] else motion.grid.means[target - 1]), 0
        else:
            tgt, stay = pts[i], max(H - int(n[i]), 0)
        d = tgt - x0[j]
        L = float(np.linalg.norm(d))
        reach = np.minimum(v_j * np.arange(1, H + 1), L)
        x[:, j] = x0[j] + (np.outer(reach / L, d) if L > 0 else 0.0)
        if stay:
            dd = pts - tgt
            q = np.einsum("pi,ij,pj->p", dd, motion._n2_inv, dd)
            per_step += stay * motion._n2_0 * libm.exp(-0.5 * q) * (W + W[i])
    return x - np.concatenate([x0[None], x[:-1]]), x


def test_the_seed_valued_on_demand_is_the_eager_seed(problem):
    rng = np.random.default_rng(3)
    grid = Grid.from_problem(problem)
    motion = MPCMotion(problem, grid, 2)
    valued: list[int] = []
    at_cells = motion.models.at_cells

    def counting(ledger, cells, *a):
        valued.append(len(cells))
        return at_cells(ledger, cells, *a)

    motion.models.at_cells = counting
    saved = fell_back = bounded = 0
    for trial in range(16):
        ledger = DensityLedger(grid, 2, max_steps=4000)
        target = 1 + trial % grid.n_holes
        mean = grid.means[target - 1]
        # agents in or near the hole, a short walk made; from trial 8 on every cell they reach within the
        # horizon is filled far past ρ* (deposits all over the discs round them): nothing there to seed
        x0 = np.clip(mean + rng.normal(0.0, 4.0, size=(2, 2)), 0.5, 79.5)
        if trial >= 8:   # on the faint ground round the hole, where a few deposits already exceed ρ*
            pts = motion._seed_points(target)[1]
            ring = pts[np.abs(np.linalg.norm(pts - mean, axis=1) - 14.0) < 2.0]
            x0 = ring[rng.choice(len(ring), 2, replace=False)]
            if trial >= 12:   # the first agent back at the hole: it stays on a deficit, the second values late
                x0[0] = mean
        if trial < 8:
            walk = x0 + np.cumsum(rng.normal(0.0, 0.7, size=(40, 2, 2)), axis=0)
        else:
            r, a = 9.0 * np.sqrt(rng.uniform(size=(1500, 2))), rng.uniform(0.0, 2.0 * np.pi, size=(1500, 2))
            walk = x0 + np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)
            if trial >= 12:
                walk[:, 0] = x0[1]
        for p in np.clip(walk, 0.5, 79.5):
            ledger.deposit(p)
        in_hole = np.array([True, trial % 3 != 0])
        counts, weights = motion._counts(ledger, target)
        valued.clear()
        u, x = motion._seed(ledger, x0, in_hole, target, counts[0], weights)
        cells, pts = motion._seed_points(target)
        lazy, n_cells = list(valued), len(cells)
        assert sum(lazy) <= n_cells   # no cell valued twice
        saved += sum(lazy) < n_cells
        reached = (np.stack([np.ceil(np.linalg.norm(pts - p, axis=1) / motion.v_max - 1e-9) for p in x0])
                   < motion.cfg.horizon).any(axis=0)
        bounded += sum(lazy) < int(reached.sum())   # cells within reach left unvalued: the floor's bound
        fell_back += len(lazy) > 1
        u0, x_0 = _eager_seed(motion, ledger, x0, in_hole, target, counts[0], weights)
        assert np.array_equal(x, x_0) and np.array_equal(u, u0), trial
    assert saved >= 4 and fell_back >= 2 and bounded >= 4   # every path taken


def test_cells_valued_late_get_the_earlier_stays_overlaps_in_order(problem):
    """``_SeedValues``: cells valued after agents' stays hold base c̃ + the stays' overlap terms added in the
    order the stays came — the very numbers of valuing every cell first (bit for bit), and W untouched."""
    from ergoplan.motion.mpc.motion import _SeedValues

    rng = np.random.default_rng(5)
    grid = Grid.from_problem(problem)
    motion = MPCMotion(problem, grid, 2)
    ledger = DensityLedger(grid, 2, max_steps=400)
    for p in np.clip(grid.means[0] + rng.normal(0.0, 5.0, size=(300, 2, 2)), 0.5, 79.5):
        ledger.deposit(p)
    counts, weights = motion._counts(ledger, 1)
    cells, pts = motion._seed_points(1)
    first = rng.uniform(size=len(cells)) < 0.3
    values = _SeedValues(motion, ledger, cells, pts, counts[0], weights, first)
    stays = [(pts[7], 4, float(values.W[7])), (pts[20], 2, 0.37)]
    values.stay(*stays[0])
    values.value(rng.uniform(size=len(cells)) < 0.5)
    values.stay(*stays[1])
    values.value(np.ones(len(cells), dtype=bool))
    maps = motion.models.at_cells(ledger, cells, counts[0], weights)
    per_step, W = maps[:, 0].copy(), maps[:, 1]
    for tgt, stay, Wi in stays:
        dd = pts - tgt
        q = np.einsum("pi,ij,pj->p", dd, motion._n2_inv, dd)
        per_step += stay * motion._n2_0 * libm.exp(-0.5 * q) * (W + Wi)
    assert values.known.all()
    assert np.array_equal(values.per_step, per_step) and np.array_equal(values.W, W)


@pytest.mark.parametrize("objective", ["ergodic", "pos"])
def test_the_floor_bounds_every_cells_value_from_below(problem, objective):
    """``floor`` is a lower bound of c̃ (and c̃_pos) at every cell centre, the look-ahead's counts included,
    against every cell of the grid, valued; and for c̃ not a loose one: within 1 % of the least value one
    deposit can reach, −Σ of its window's kernel (a deposit wholly on deficit: an empty ledger's first).
    (c̃_pos's is the value at a window all of the peak ρ*, which this map does not hold.)"""
    import dataclasses

    rng = np.random.default_rng(11)
    p = dataclasses.replace(problem, mpc=dataclasses.replace(problem.mpc, objective=objective))
    grid = Grid.from_problem(p)
    motion = MPCMotion(p, grid, 2)
    ledger = DensityLedger(grid, 2, max_steps=4000)
    cells = np.arange(grid.shape[0] * grid.shape[1])
    least = []
    for burst in range(3):
        counts, weights = motion._counts(ledger, 1)
        values = motion.models.at_cells(ledger, cells, counts[0], weights)[:, 0]
        floor = motion.models.floor(weights)
        assert values.min() >= floor
        least.append(values.min())
        for q in np.clip(grid.means[burst % grid.n_holes] + rng.normal(0.0, 6.0, size=(400, 2, 2)), 0.5, 79.5):
            ledger.deposit(q)
    if objective == "ergodic":
        assert min(least) <= 0.99 * floor   # the first burst's empty ledger: a deposit wholly on deficit
