"""The MPC's deficit seed values its lattice's cells on demand (``motion.mpc.cost.seed_plan``): the cells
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
        before = motion.seed_valued.copy()
        u, x = motion._seed(ledger, x0, in_hole, target, counts[0], weights)
        cells, pts = motion._seed_points(target)
        valued, rounds = motion.seed_valued - before      # cells valued, valuations made
        n_cells = len(cells)
        assert valued <= n_cells   # no cell valued twice
        saved += valued < n_cells
        reached = (np.stack([np.ceil(np.linalg.norm(pts - p, axis=1) / motion.v_max - 1e-9) for p in x0])
                   < motion.cfg.horizon).any(axis=0)
        bounded += valued < int(reached.sum())   # cells within reach left unvalued: the floor's bound
        fell_back += rounds > 1
        u0, x_0 = _eager_seed(motion, ledger, x0, in_hole, target, counts[0], weights)
        assert np.array_equal(x, x_0) and np.array_equal(u, u0), trial
    assert saved >= 4 and fell_back >= 2 and bounded >= 4   # every path taken


def test_cells_valued_late_get_the_earlier_stays_overlaps_in_order(problem):
    """``seed_value_at`` and ``seed_stay``: cells valued after agents' stays hold base c̃ + the stays' overlap
    terms added in the order the stays came, and W untouched — against the models' ``at_cells`` and numpy's
    einsum over the same rows (those valued together: numpy sums dᵀA d pairwise on one or two rows, one
    term after another on more, and ``overlap_quad`` follows it), bit for bit."""
    from ergoplan.motion.mpc.cost import seed_stay, seed_value_at

    rng = np.random.default_rng(5)
    grid = Grid.from_problem(problem)
    motion = MPCMotion(problem, grid, 2)
    ledger = DensityLedger(grid, 2, max_steps=400)
    for p in np.clip(grid.means[0] + rng.normal(0.0, 5.0, size=(300, 2, 2)), 0.5, 79.5):
        ledger.deposit(p)
    counts, weights = motion._counts(ledger, 1)
    search, S, rs, Ms, w, f_max, kernel_c, kernel_w = motion.models.valuation(ledger, counts[0], weights)
    cells, pts = motion._seed_points(1)
    P = len(cells)
    base = motion.models.at_cells(ledger, cells, counts[0], weights)
    per_step, W, known = np.zeros(P), np.zeros(P), np.zeros(P, dtype=bool)
    stays = np.zeros((2, 4))
    g = grid

    def value(idx, n_stays):
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        seed_value_at(idx, len(idx), cells, pts, per_step, W, known, stays, n_stays, motion._n2_inv, motion._n2_0,
                      search, S, rs, Ms, w, f_max, g.shape[1], g.shape[0], g.window[0], g.window[1], kernel_c,
                      kernel_w, g.cell_area)

    def overlap(rows, tgt, stay, Wi):
        dd = pts[rows] - tgt
        q = np.einsum("pi,ij,pj->p", dd, motion._n2_inv, dd)
        return stay * motion._n2_0 * libm.exp(-0.5 * q) * (base[rows, 1] + Wi)

    order = rng.permutation(P)
    first, single, pair, rest = order[:40], order[40:41], order[41:43], order[43:]
    value(first, 0)
    stays[0] = (*pts[7], 4, base[7, 1])
    seed_stay(pts[7, 0], pts[7, 1], 4.0, base[7, 1], pts, per_step, W, known, motion._n2_inv, motion._n2_0)
    value(single, 1)   # one row, then two: numpy's pairwise sums
    value(pair, 1)
    stays[1] = (*pts[20], 2, 0.37)
    seed_stay(pts[20, 0], pts[20, 1], 2.0, 0.37, pts, per_step, W, known, motion._n2_inv, motion._n2_0)
    value(rest, 2)
    expect = base[:, 0].copy()
    expect[first] += overlap(first, pts[7], 4, base[7, 1])   # valued first: the stay on all valued rows
    for rows in (single, pair, rest):                        # valued after it: with the rows valued together
        expect[rows] += overlap(rows, pts[7], 4, base[7, 1])
    held = np.concatenate([first, single, pair])
    kept = np.zeros(P, dtype=bool)
    kept[held] = True
    rows = np.flatnonzero(kept)
    expect[rows] += overlap(rows, pts[20], 2, 0.37)           # the second stay: on every row valued by then
    expect[rest] += overlap(rest, pts[20], 2, 0.37)
    assert known.all()
    assert np.array_equal(W, base[:, 1]) and np.array_equal(per_step, expect)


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


def _best_step_oracle(motion, ledger, x0, in_hole, target, counts, weights):
    """The best single step's choice of the agents in the hole, written with numpy (as it was interpreted):
    each agent in turn, its position and disc cells scored by c̃ (× ‖u‖²/v_max² under POS) plus the overlap
    N(d; 0, 2Σ^R)(W + W_p) with each earlier agent's choice, the first least taken."""
    first = motion._straight(x0, motion.grid.means[target - 1])
    inside = np.flatnonzero(in_hole)
    here = motion.models(ledger, x0[inside], np.broadcast_to(counts, (len(inside), len(counts))), weights)
    count, pts, vals = motion.models.on_discs(ledger, x0[inside], motion._disc, motion.v_max, counts, weights)
    chosen = []
    for r, j in enumerate(inside):
        m = count[r]
        P = np.concatenate([x0[j][None], pts[r, :m]])
        score = np.concatenate([[here[r, 0]], vals[r, :m, 0]])
        W = np.concatenate([[here[r, 6]], vals[r, :m, 1]])
        if motion.cfg.objective == "pos":
            score *= ((P - x0[j]) ** 2).sum(axis=1) / motion.v_max ** 2
        for p, Wp in chosen:
            dd = P - p
            score += motion._n2_0 * libm.exp(-0.5 * np.einsum("pi,ij,pj->p", dd, motion._n2_inv, dd)) * (W + Wp)
        i = int(np.argmin(score))
        first[j] = P[i]
        chosen.append((P[i], W[i]))
    return first


@pytest.mark.parametrize("objective", ["ergodic", "pos"])
@pytest.mark.parametrize("v_max", [0.6, 3.0])
def test_the_compiled_best_step_is_numpys(problem, objective, v_max):
    """``cost.best_steps`` (the best single step's choice, compiled) against the numpy loop it replaced, bit for
    bit: three agents in and round the hole on ledgers of growing deposits, discs of one or two cells
    (v_max 0.6: numpy's pairwise sums) and of dozens."""
    import dataclasses

    rng = np.random.default_rng(17)
    p = dataclasses.replace(problem, mpc=dataclasses.replace(problem.mpc, objective=objective),
                            agents=dataclasses.replace(problem.agents, v_max=v_max))
    grid = Grid.from_problem(p)
    motion = MPCMotion(p, grid, 3)
    ledger = DensityLedger(grid, 3, max_steps=4000)
    few = 0
    for trial in range(12):
        target = 1 + trial % grid.n_holes
        mean = grid.means[target - 1]
        for q in np.clip(mean + rng.normal(0.0, 4.0, size=(60, 3, 2)), 0.5, 79.5):
            ledger.deposit(q)
        x0 = np.clip(mean + rng.normal(0.0, 3.0, size=(3, 2)), 0.3, 79.7)
        if trial % 4 == 3:
            x0[1] = x0[0]                 # two agents on one point: their overlap at its largest
        in_hole = np.array([True, trial % 3 != 1, True])
        counts, weights = motion._counts(ledger, target)
        _, x = motion._best_step(ledger, x0, in_hole, target, counts[0], weights)
        expect = _best_step_oracle(motion, ledger, x0, in_hole, target, counts[0], weights)
        assert np.array_equal(x[0], expect), trial
        count = motion.models.on_discs(ledger, x0[in_hole], motion._disc, motion.v_max, counts[0], weights)[0]
        few += int((count <= 1).any())
    assert (few > 0) == (v_max < 1.0)   # the pairwise case taken where the disc holds a cell or two
