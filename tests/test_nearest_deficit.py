"""The nearest-deficit search (eq. 11) against a plain numpy brute force: the nearest centre of a hole
cell with φ_k < 0, the lowest flat index among equal distances, on random grids, holes, masses and
agent positions inside and outside the grid."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ergoplan.density import Grid
from ergoplan.density.grid import read_only
from ergoplan.density.kernels import nearest_deficit as _nearest_deficit


def nearest_deficit(S, rs, M, cells, px, py, lx, ly, res, ny):
    """The kernel with ρ* and the cells read only, as a run passes them (the type numba has cached: no
    compile of another specialisation in the test)."""
    return _nearest_deficit(S, read_only(rs), M, read_only(cells), px, py, lx, ly, res, ny)


def brute_force(S, rs, M, cells, px, py, lx, ly, res, ny):
    """Every cell of the hole, in numpy: (x, y) of the first cell of least distance with S < M·ρ*."""
    cells = np.asarray(cells)
    deficit = cells[S[cells] < M * rs[cells]]
    if deficit.size == 0:
        return np.nan, np.nan
    cx = lx + (deficit // ny + 0.5) * res
    cy = ly + (deficit % ny + 0.5) * res
    d2 = (cx - px) ** 2 + (cy - py) ** 2
    i = int(np.argmin(d2))   # the first of the least: lowest index, cells being ascending
    return cx[i], cy[i]


@st.composite
def cases(draw):
    side = draw(st.sampled_from([12, 25, 70]))
    nx, ny = draw(st.integers(1, side)), draw(st.integers(1, side))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    res = draw(st.sampled_from([1.0, 0.5, 2.0, 0.3, 7.25]))
    lx, ly = draw(st.sampled_from([(0.0, 0.0), (-13.0, 4.5), (512_345.0, 4_987_654.5)]))
    # a hole: a random blob (a disc, a band, or scattered cells), never empty
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    shape = draw(st.sampled_from(["disc", "band", "scatter", "all"]))
    if shape == "disc":
        r = draw(st.floats(0.5, 40.0))
        inside = (ix - rng.uniform(0, nx)) ** 2 + (iy - rng.uniform(0, ny)) ** 2 <= r * r
    elif shape == "band":
        inside = np.abs(iy - rng.uniform(0, ny) - rng.uniform(-1, 1) * ix) <= rng.uniform(0, 4)
    elif shape == "scatter":
        inside = rng.random((nx, ny)) < draw(st.floats(0.01, 0.9))
    else:
        inside = np.ones((nx, ny), bool)
    cells = np.flatnonzero(inside).astype(np.int64)
    if cells.size == 0:
        cells = np.array([int(rng.integers(nx * ny))], dtype=np.int64)
    # S and ρ*: deficits dense or rare, exact ties S = M ρ* (not a deficit), ρ* = 0 (never one)
    rs = rng.choice([0.0, 0.25, 1.0, rng.random()], size=nx * ny)
    M = float(draw(st.integers(1, 50)))
    share = draw(st.sampled_from([0.0, 0.02, 0.1, 0.5, 1.0]))
    deficit = rng.random(nx * ny) < share
    if share == 0.0:   # one to three deficit cells: the nearest is often just outside a search window
        deficit[rng.choice(cells, size=min(cells.size, int(rng.integers(1, 4))), replace=False)] = True
        rs[deficit] = np.maximum(rs[deficit], 0.25)
    S = rs * M * np.where(deficit, rng.choice([0.0, 0.5], size=nx * ny), rng.choice([1.0, 1.5], size=nx * ny))
    if draw(st.booleans()):
        S[cells] = np.maximum(S[cells], M * rs[cells])   # the hole is satisfied: (nan, nan)
        if draw(st.booleans()):
            c = cells[int(rng.integers(cells.size))]     # but for one cell
            rs[c], S[c] = 1.0, 0.0
    # the agent: inside or outside the grid, often on a centre, an edge or a corner (equal distances)
    where = draw(st.sampled_from(["uniform", "lattice", "far"]))
    if where == "uniform":
        u = rng.uniform(-0.3, 1.3, 2) * (nx, ny)
    elif where == "lattice":
        u = rng.integers(-5, 2 * max(nx, ny) + 5, 2) / 2.0
    else:
        u = rng.choice([-1e6, 1e6, 0.5]) * np.array([1.0, rng.choice([-1.0, 1.0])])
    px, py = lx + u[0] * res, ly + u[1] * res
    return S, rs, M, cells, px, py, lx, ly, res, ny


@settings(max_examples=400, deadline=None)
@given(cases())
def test_nearest_deficit_equals_the_brute_force(case):
    got = nearest_deficit(*case)
    want = brute_force(*case)
    np.testing.assert_array_equal(np.array(got), np.array(want))


@pytest.mark.parametrize("px, py", [(10.0, 10.0), (9.5, 10.5), (0.0, 0.0), (-50.0, 10.0), (10.0, 300.0)])
def test_equal_distances_go_to_the_lowest_index(px, py):
    """A ring of deficit cells around the agent, all at the same distance: the lowest flat index wins."""
    nx = ny = 40
    cells = np.arange(nx * ny, dtype=np.int64)
    ix, iy = cells // ny, cells % ny
    cx, cy = ix + 0.5, iy + 0.5
    d2 = (cx - px) ** 2 + (cy - py) ** 2
    ring = d2 == np.sort(np.unique(d2))[3]          # every cell at the 4th distance, several of them
    S, rs = np.ones(nx * ny), np.zeros(nx * ny)
    rs[ring] = 1.0
    S[ring] = 0.0
    first = cells[ring][0]
    assert nearest_deficit(S, rs, 1.0, cells, px, py, 0.0, 0.0, 1.0, ny) == (first // ny + 0.5, first % ny + 0.5)


@pytest.mark.parametrize("ny", [9, 14])
def test_a_cell_just_outside_the_first_window_beats_one_in_its_corner(ny):
    """Exhaustively: the agent near each edge and corner of a 14-column hole, one deficit cell in the
    first search window (4 cells either side of the agent's) and one just outside it. Whichever side
    bounds the search, the nearer of the two is returned."""
    nx = 14
    cells = np.arange(nx * ny, dtype=np.int64)
    S, rs = np.ones(nx * ny), np.zeros(nx * ny)
    for ax, ay in [(0, 0), (0, ny // 2), (0, ny - 1), (nx // 2, 0), (nx // 2, ny - 1),
                   (nx - 1, 0), (nx - 1, ny // 2), (nx - 1, ny - 1)]:
        near = [(i, j) for i in range(ax - 5, ax + 6) for j in range(ay - 5, ay + 6)
                if 0 <= i < nx and 0 <= j < ny]
        inner = [c for c in near if max(abs(c[0] - ax), abs(c[1] - ay)) <= 4]
        ring = [c for c in near if max(abs(c[0] - ax), abs(c[1] - ay)) == 5]
        for fx, fy in [(0.1, 0.9), (0.9, 0.1), (0.5, 0.5)]:
            px, py = ax + fx, ay + fy
            for p in inner:
                for q in ring:
                    pair = np.array([p[0] * ny + p[1], q[0] * ny + q[1]])
                    rs[pair], S[pair] = 1.0, 0.0
                    got = nearest_deficit(S, rs, 1.0, cells, px, py, 0.0, 0.0, 1.0, ny)
                    want = brute_force(S, rs, 1.0, cells, px, py, 0.0, 0.0, 1.0, ny)
                    rs[pair], S[pair] = 0.0, 1.0
                    assert got == want, (px, py, p, q)


def test_the_grid_keeps_hole_cells_ascending(tiny_problem):
    """The search relies on it (each column's cells are one run, found by binary search)."""
    grid = Grid.from_problem(tiny_problem)
    for hole in range(1, grid.n_holes + 1):
        assert np.all(np.diff(grid.hole_cell_indices(hole)) > 0)
